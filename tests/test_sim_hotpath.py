"""The loop's fast paths give the numbers of allocator.Allocator.allocate.

Three implementations of the same tick: the compiled kernel (sim/_kernel.c), the
numpy hot path (sim/hotpath.py) and the reference (Allocator.allocate every tick).
"""

import numpy as np
import pytest

from sim import kernel
from sim.hotpath import TwoArmAllocation
from sim.scenarios import Simulation, get, shortened

from allocator import Allocator, ArmConfig


def _compare(a, b, tol_tau=1e-8):
    assert np.max(np.abs(a.alpha - b.alpha)) < 1e-9
    assert np.max(np.abs(a.torque - b.torque)) < tol_tau
    assert np.max(np.abs(a.internal - b.internal)) < 1e-9
    assert np.max(np.abs(a.error - b.error)) < 1e-12


@pytest.mark.parametrize("name", ["fragile", "limits", "link"])
def test_kernel_and_numpy_paths_match_the_allocator(name):
    sc = shortened(get(name), 0.5, 1.5, 1.6)  # the push lands during the move: alpha varies
    spec = next(r for r in sc.runs if r.method == "qp")
    ref = Simulation(sc, spec, fast=False)
    ref.ctrl.fast = False  # Allocator.allocate every tick
    r_ref = ref._execute_python(sc.duration)
    num = Simulation(sc, spec, fast=True)
    r_num = num._execute_python(sc.duration)  # numpy hot path
    _compare(r_num, r_ref)
    if kernel.load() is None:
        pytest.skip("no C compiler: the compiled kernel is not built")
    ker = Simulation(sc, spec, fast=True)
    r_ker = ker.execute()
    assert ker.used_kernel
    _compare(r_ker, r_ref)
    if r_ref.tau_ext_est is not None:
        assert np.max(np.abs(r_ker.tau_ext_est - r_ref.tau_ext_est)) < 1e-9


def test_two_arm_allocation_matches_allocate_on_random_ticks():
    rng = np.random.default_rng(1)
    lim2 = (320, 320, 176, 176, 7.0, 40, 40)
    internal = ((np.inf, np.inf, 18.0), (np.inf, 8.0, np.inf))
    arms = [ArmConfig("arm1", False, 7, (320, 320, 176, 176, 110, 40, 40)), ArmConfig("arm2", True, 7, lim2)]
    ref = Allocator(arms, method="qp", solver="daqp", internal_limit=internal)
    hot = TwoArmAllocation(lim2, internal, "qp", "daqp")
    for _ in range(50):
        th = rng.normal(scale=0.2, size=3)
        import pinocchio as pin
        rot = pin.exp3(th)
        r1 = rot @ np.array([-0.25, 0, 0]) + rng.normal(scale=1e-3, size=3)
        r2 = rot @ np.array([0.25, 0, 0]) + rng.normal(scale=1e-3, size=3)
        f_o = np.array([0, 0, 33.9, 0, 0, 0]) + rng.normal(size=6)
        f1 = np.array([0, 0, 25.0, 0, 0, 0]) * rng.uniform(0, 1.5) + rng.normal(scale=0.5, size=6)
        j1, j2 = rng.normal(size=(6, 7)), rng.normal(size=(6, 7))
        b1, b2 = rng.normal(size=7), rng.normal(size=7)
        a, _, t1, t2, internal_h, ok = hot.solve(f_o, r1, r2, f1, j1, j2, b1, b2, rot)
        res = ref.allocate(f_o, [r1, r2], [f1, np.zeros(6)], [j1, j2], [b1, b2], rot)
        if res.status != "optimal":
            continue
        assert ok
        assert a == pytest.approx(res.alpha, abs=1e-9)
        assert np.allclose(t1, res.torques[0], atol=1e-8) and np.allclose(t2, res.torques[1], atol=1e-8)
        assert np.allclose(internal_h, res.internal, atol=1e-8)
