"""The compiled kernel's warm answers: a stage (the rest grip, stage 1, stage 2) answered on the
previous tick's certified working set without a backend call, and stage 1 over alpha alone
answered by its ratio test (coopload/core/_fastpath.c warm_answer, alpha_alone).

A certified answer is the stage's optimum, so every tick must equal the numpy path's (which calls
the backend each tick): on ticks that drift as a control loop's do, where the working set mostly
holds and sometimes changes (the backend then solves, as before).
"""

from __future__ import annotations

import numpy as np
import pytest

from coopload.core.solvers import daqp_backend
from benchmarks import family

from .test_fastpath import _same, pytestmark  # noqa: F401 - the same skip condition


@pytest.fixture(scope="module")
def problems():
    return family.generate(per_regime=6, seed=8, regimes=family.FEASIBLE_REGIMES)["problems"]


@pytest.fixture
def backend_calls(monkeypatch):
    """The DAQP backend's solves through the kernel (solve_bound), counted."""
    calls = []
    real = daqp_backend.DaqpBackend.solve_bound

    def counted(self, *args):
        calls.append(1)
        return real(self, *args)

    monkeypatch.setattr(daqp_backend.DaqpBackend, "solve_bound", counted)
    return calls


def _drifting(p, ticks, seed, step=1e-3):
    rng = np.random.default_rng(seed)
    fo, grasps, dist, jac, bias, rot = family.tick_arrays(p)
    scale = max(1.0, float(np.abs(dist).max()))
    for _ in range(ticks):
        yield fo, grasps, dist, jac, bias, rot
        fo = fo * (1 + step * rng.normal(size=6))
        dist = dist + step * scale * rng.normal(size=dist.shape)


@pytest.mark.parametrize("step", [0.0, 1e-3, 3e-2])
def test_warm_ticks_equal_the_numpy_path(problems, backend_calls, step):
    ticks = 0
    for seed, p in enumerate(problems):
        alloc, twin = family.make_allocator(p), family.make_allocator(p)
        twin._kernel = None  # the numpy path alone: the backend on every stage, every tick
        for tick, args in enumerate(_drifting(p, 8, seed, step)):
            _same(alloc.allocate(*args), twin.allocate(*args), (p["regime"], seed, tick, step))
            ticks += 1
    assert ticks == 8 * len(problems) and len(problems) >= 30


def test_held_working_sets_spare_the_backend(problems, backend_calls):
    spared = {}
    for seed, p in enumerate(problems):
        alloc = family.make_allocator(p)
        before = None
        for tick, args in enumerate(_drifting(p, 8, seed)):
            if tick == 1:
                before = len(backend_calls)  # the first tick solved (nothing kept yet)
            assert alloc.allocate(*args).status == "optimal"
        spared.setdefault(p["regime"], []).append(len(backend_calls) == before)
    for regime, flags in spared.items():  # most problems: no solve after the first tick
        assert sum(flags) >= len(flags) // 2, (regime, flags)
    # alpha alone (K = 2, one compensator, scalar alpha): no solve at all, ratio test only
    assert all(spared["unbound"]) and all(spared["torque"])
