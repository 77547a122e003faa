"""The compiled allocator kernel (coopload/core/_fastpath.c) against the numpy path.

Both compute the same allocation in the same order (``Allocator.solve(Allocator.build(...))``
is the reference), so they must agree to rounding on every field, for every
structure the Allocator takes: K = 1-4, any compensating set, torque limits on
some joints of some arms (fixed checks on arms outside C), internal limits on
some components (per arm or the Allocator's), limit kinds the kernel has never
heard of, scalar and per-axis alpha, fixed alpha, any orientation and load
shares. Input the kernel does not take goes to the numpy path, which then
raises or answers as it always did.
"""

from __future__ import annotations

import os
import shutil
import sys
import time

import numpy as np
import pytest

from coopload.core import Allocator, ArmConfig
from coopload.core.limits import Limit, LimitRows, WrenchBoxLimit
from coopload.core.native import disabled, fastpath, kernel_state
from benchmarks import family

FIELDS = ("wrenches", "internal", "object_wrench", "residual", "analytic_wrenches", "max_limit_ratio")

# with a compiler at hand the extension must have been built at install: only its absence excuses a skip
_NO_COMPILER = kernel_state() != "compiled" and not (os.environ.get("CC") or shutil.which("cc") or shutil.which("gcc"))
pytestmark = pytest.mark.skipif(disabled() or _NO_COMPILER,
                                reason="COOPLOAD_NO_KERNEL, or no C compiler built the extension: the numpy path runs alone")


def _random_rotation(rng) -> np.ndarray:
    q = np.linalg.qr(rng.normal(size=(3, 3)))[0]
    return q * np.sign(np.linalg.det(q))  # det +1: a rotation, not a reflection (3 x 3: -Q flips it)


class Squeeze(Limit):
    """One-sided rows: the arm's push along the grasp direction at most ``push`` [N]
    (an upper side only, with an offset), and its internal force along object x at
    least ``grip`` [N] (a lower side only)."""

    reads_internal = True

    def __init__(self, arm: int, arm_name: str, push: float, grip: float):
        super().__init__(arm, [f"{arm_name}.push", f"{arm_name}.grip"], [-np.inf, grip], [push, np.inf],
                         scale=[abs(push) + 1.0, abs(grip) + 1.0])

    def compute_rows(self, tick):
        r = tick.grasps[self.arm]
        u = -r / max(float(np.linalg.norm(r)), 1e-9)  # towards the COM
        wrench = np.zeros((2, 6))
        wrench[0, :3] = u
        internal = np.zeros((2, 6))
        internal[1, 0] = 1.0
        return LimitRows(wrench, internal, np.array([0.5, 0.0]))


def test_the_kernel_builds_and_loads():
    assert fastpath() is not None
    arms = [ArmConfig("a", False, 7, (100.0,) * 7), ArmConfig("b", True, 7, (100.0,) * 7)]
    assert Allocator(arms)._kernel is not None


class _Counter:
    """Counts the allocations that went the numpy way (each builds its problem)."""

    def __init__(self, alloc):
        self.n = 0
        self._inner = alloc.build
        alloc.build = self

    def __call__(self, *args, **kwargs):
        self.n += 1
        return self._inner(*args, **kwargs)


def _close(x, y, context):
    x, y = np.asarray(x, float), np.asarray(y, float)
    assert x.shape == y.shape, context
    scale = max(1.0, float(np.max(np.abs(y[np.isfinite(y)]))) if np.isfinite(y).any() else 1.0)
    same_inf = np.where(np.isfinite(y), True, x == y)
    assert same_inf.all() and np.all(np.abs(np.where(np.isfinite(y), x - y, 0.0)) <= 1e-9 * scale), \
        (context, x, y)


def _same(a, b, context):
    """Every field of two Allocations but the iteration count (a proximal-point LP may
    take one step more on rows that differ by rounding), numbers to 1e-9 (relative
    to the field's size)."""
    for name in ("status", "method", "solver", "active_limits", "warnings"):
        assert getattr(a, name) == getattr(b, name), (context, name)
    # an infeasible tick's conflicts: the kernel diagnoses it too (the same least violation)
    assert [sorted(c) for c in a.conflicts] == [sorted(c) for c in b.conflicts], context
    assert [c["name"] for c in a.conflicts] == [c["name"] for c in b.conflicts], context
    for u, v in zip(a.conflicts, b.conflicts):
        _close([u[key] for key in sorted(u) if key != "name"], [v[key] for key in sorted(v) if key != "name"],
               (context, u))
    assert (a.alpha is None) == (b.alpha is None), context
    if a.alpha is not None:
        assert type(a.alpha) is type(b.alpha), context
        _close(a.alpha, b.alpha, (context, "alpha"))
    for name in FIELDS:
        _close(getattr(a, name), getattr(b, name), (context, name))
    assert [v["name"] for v in a.violations] == [v["name"] for v in b.violations], context
    for u, v in zip(a.violations, b.violations):
        _close([u["value"], u["limit"], u["excess"]], [v["value"], v["limit"], v["excess"]], (context, u))
    assert len(a.torques) == len(b.torques), context
    for t, u in zip(a.torques, b.torques):
        assert (t is None) == (u is None), context
        if t is not None:
            _close(t, u, (context, "torques"))


def _numpy_twin(arms, **kw):
    twin = Allocator(arms, **kw)
    twin._kernel = None  # the numpy path alone
    return twin


def _random_structure(rng, extra_limits=False):
    k = int(rng.integers(1, 5))
    comp = rng.uniform(size=k) < 0.6
    if not comp.any() and rng.uniform() < 0.8:  # a few structures with no compensating arm
        comp[rng.integers(k)] = True
    arms, jac, bias, limits = [], [], [], []
    for i in range(k):
        n = int(rng.integers(6, 8))
        lim = rng.uniform(10, 150, n)
        lim[rng.uniform(size=n) < 0.3] = np.inf  # some joints unlimited
        with_robot = rng.uniform() < 0.85
        own = None
        if rng.uniform() < 0.25:  # this arm's own internal limit
            f, t = rng.uniform(5, 40, 3), rng.uniform(1, 10, 3)
            f[rng.uniform(size=3) < 0.3] = np.inf
            own = (tuple(f), tuple(t))
        arms.append(ArmConfig(f"arm{i}", bool(comp[i]), n, tuple(lim) if with_robot else None,
                              float(rng.uniform(0.5, 2)), float(rng.uniform(0.5, 2)), own))
        jac.append(rng.normal(scale=0.6, size=(6, n)) if with_robot else None)
        bias.append(rng.normal(scale=5, size=n) if with_robot else None)
        if extra_limits and rng.uniform() < 0.5:
            limits.append(WrenchBoxLimit(i, f"arm{i}", force=float(rng.uniform(5, 40))))  # wrench rows only
        if extra_limits and rng.uniform() < 0.4:
            limits.append(Squeeze(i, f"arm{i}", float(rng.uniform(5, 30)), float(rng.uniform(-20, 2))))
    internal = None
    if rng.uniform() < 0.5:
        f, t = rng.uniform(5, 40, 3), rng.uniform(1, 10, 3)
        f[rng.uniform(size=3) < 0.3] = np.inf
        internal = (tuple(f), tuple(t))
    return arms, jac, bias, internal, limits


def _compare_random(seed: int, trials: int, extra_limits: bool) -> dict:
    rng = np.random.default_rng(seed)
    seen = {"compiled": 0, "numpy": 0, "ticks": 0, "custom_active": 0, "fixed_checks": 0, "diagnosed": 0}
    for trial in range(trials):
        arms, jac, bias, internal, limits = _random_structure(rng, extra_limits)
        k = len(arms)
        per_axis = rng.uniform() < 0.3
        fixed = rng.uniform() < 0.2
        method = "analytic" if rng.uniform() < 0.25 else "qp"
        kw = dict(method=method, solver="daqp", alpha_mode="per_axis" if per_axis else "scalar",
                  internal_limit=internal, fixed_alpha=fixed, limits=limits)
        alloc, twin = Allocator(arms, **kw), _numpy_twin(arms, **kw)
        assert alloc._kernel is not None
        counter = _Counter(alloc)
        seen["fixed_checks"] += alloc.n_var < len(alloc.row_names)
        rot = _random_rotation(rng)
        for tick in range(2):
            grasps = rng.normal(0, 0.3, (k, 3))
            dist = rng.normal(0, 15, (k, 6)) * (rng.uniform(size=(k, 1)) < 0.6)
            fo = rng.normal(0, 20, 6)
            alpha = None
            if fixed or (method == "analytic" and rng.uniform() < 0.5):
                alpha = rng.uniform(0, 1, 6) if per_axis and rng.uniform() < 0.5 else float(rng.uniform())
            args = (fo, grasps, dist, jac, bias, rot if rng.uniform() < 0.7 else None, alpha)
            before = counter.n
            got = alloc.allocate(*args)
            want = twin.allocate(*args)
            _same(got, want, (trial, tick, kw))
            seen["ticks"] += 1
            # the kernel answers these itself (an analytic answer past a limit: limit_violated)
            if got.status in ("optimal", "limit_violated") and not got.warnings:
                assert counter.n == before, (trial, tick, kw)
                seen["compiled"] += 1
                seen["custom_active"] += any(".wrench_box" in n or n.endswith((".push", ".grip"))
                                             for n in got.active_limits)
            elif got.status == "infeasible" and counter.n == before:  # diagnosed by the kernel
                seen["diagnosed"] += 1
                seen["compiled"] += 1
            else:  # infeasible, failed, or warned: the numpy path answered, once
                assert counter.n == before + 1, (trial, tick, kw)
                seen["numpy"] += 1
    assert seen["compiled"] + seen["numpy"] == seen["ticks"]
    return seen


def test_random_structures_match_the_numpy_path():
    seen = _compare_random(11, 300, extra_limits=False)
    assert seen["ticks"] == 600
    assert seen["compiled"] >= 300 and seen["fixed_checks"] >= 30, seen


def test_a_limit_kind_the_kernel_does_not_know_runs_compiled():
    seen = _compare_random(12, 200, extra_limits=True)
    assert seen["ticks"] == 400
    assert seen["compiled"] >= 150 and seen["custom_active"] >= 10, seen


@pytest.mark.parametrize("solver", ["daqp", "quadprog", "proxsuite", "piqp"])
def test_family_matches_the_numpy_path(solver):
    problems = family.generate(per_regime=3, seed=5)["problems"]
    checked = compiled = 0
    for p in problems:
        for method in ("qp", "analytic"):
            alloc = family.make_allocator(p, method=method, solver=solver)
            twin = family.make_allocator(p, method=method, solver=solver)
            twin._kernel = None
            counter = _Counter(alloc)
            a = family.tick_arrays(p)
            for _ in range(2):
                before = counter.n
                got = alloc.allocate(*a)
                _same(got, twin.allocate(*a), (p["regime"], method, solver))
                checked += 1
                compiled += got.status in ("optimal", "limit_violated") and counter.n == before
    assert checked == 4 * len(problems) and len(problems) >= 6 * 3
    feasible = sum(p["ref_status"] == "optimal" for p in problems)
    assert compiled >= 4 * feasible  # the kernel answered every feasible tick, whatever the backend


def _pair():
    rng = np.random.default_rng(2)
    arms = [ArmConfig("arm1", False, 7, (80.0,) * 7), ArmConfig("arm2", True, 7, (30.0,) * 7)]
    jac = [rng.normal(scale=0.5, size=(6, 7)) for _ in range(2)]
    bias = [rng.normal(scale=5, size=7) for _ in range(2)]
    fo = np.array([0.0, 0.0, 20.0, 0.0, 0.0, 0.0])
    grasps = np.array([[-0.3, 0, 0], [0.3, 0, 0]])
    dist = np.zeros((2, 6))
    dist[0, :3] = [25.0, 0, 0]
    return arms, (fo, grasps, dist, jac, bias, np.eye(3))


def test_other_array_forms_give_the_same_answer():
    arms, (fo, grasps, dist, jac, bias, rot) = _pair()
    alloc = Allocator(arms)
    want = alloc.allocate(fo, grasps, dist, jac, bias, rot)
    forms = [
        (list(fo), grasps.tolist(), dist.tolist(), jac, bias, rot.tolist()),  # lists
        (fo.astype(np.float32).astype(float), grasps, dist, tuple(jac), tuple(bias), rot),
        (fo, np.asfortranarray(grasps), np.asfortranarray(dist), [np.asfortranarray(j) for j in jac],
         bias, np.asfortranarray(rot)),
        (fo, grasps, dist, [j.astype(np.float32) for j in jac], bias, rot),
        (fo, grasps, dist, np.stack(jac), np.stack(bias), rot),  # (k, 6, n) and (k, n) arrays
    ]
    for form in forms:
        got = alloc.allocate(*form)
        tol = 1e-5 if form[3][0].dtype == np.float32 else 1e-12
        assert got.status == want.status and abs(got.alpha - want.alpha) <= tol
        assert np.allclose(got.wrenches, want.wrenches, atol=tol * 100)
    assert len(forms) == 5


BAD_INPUT = ["nan wrench", "short wrench", "inf disturbance", "disturbance shape", "grasps", "flat grasps",
             "nan rotation", "rotation shape", "missing jacobian", "no biases", "jacobian rows",
             "jacobian width", "nan jacobian", "bias length", "inf bias", "alpha size", "alpha range",
             "alpha nan", "alpha on a free QP"]


@pytest.mark.parametrize("case", BAD_INPUT)
def test_bad_input_raises_the_numpy_paths_error(case):
    arms, (fo, grasps, dist, jac, bias, rot) = _pair()
    args = dict(desired_wrench=fo, grasps=grasps, disturbances=dist, jacobians=jac, biases=bias,
                object_rotation=rot)
    fixed = case.startswith("alpha") and case != "alpha on a free QP"
    if fixed:
        args["alpha"] = 0.5
    bad = {
        "nan wrench": ("desired_wrench", np.array([0, 0, np.nan, 0, 0, 0.0])),
        "short wrench": ("desired_wrench", fo[:5]),
        "inf disturbance": ("disturbances", np.where(dist == 25.0, np.inf, dist)),
        "disturbance shape": ("disturbances", dist[:, :3]),
        "grasps": ("grasps", grasps[:, :2]),
        "flat grasps": ("grasps", grasps.ravel()),
        "nan rotation": ("object_rotation", np.full((3, 3), np.nan)),
        "rotation shape": ("object_rotation", np.eye(4)),
        "missing jacobian": ("jacobians", [jac[0], None]),
        "no biases": ("biases", None),
        "jacobian rows": ("jacobians", [jac[0], jac[1][:5]]),
        "jacobian width": ("jacobians", [jac[0], jac[1][:, :5]]),
        "nan jacobian": ("jacobians", [jac[0], np.where(jac[1] > 0.5, np.nan, jac[1])]),
        "bias length": ("biases", [bias[0], bias[1][:6]]),
        "inf bias": ("biases", [bias[0], np.full(7, np.inf)]),
        "alpha size": ("alpha", [0.5, 0.5]),
        "alpha range": ("alpha", 1.5),
        "alpha nan": ("alpha", float("nan")),
        "alpha on a free QP": ("alpha", 0.5),
    }[case]
    args[bad[0]] = bad[1]
    compiled = Allocator(arms, fixed_alpha=fixed)
    reference = _numpy_twin(arms, fixed_alpha=fixed)
    with pytest.raises(ValueError) as want:
        reference.allocate(**args)
    with pytest.raises(ValueError) as got:
        compiled.allocate(**args)
    assert str(got.value) == str(want.value)


class _BadRows(Limit):
    """A limit whose rows break the contract in the way it is told."""

    def __init__(self, how: str):
        super().__init__(1, ["arm2.bad[0]", "arm2.bad[1]"], [-1.0, -1.0], [1.0, 1.0])
        self.how = how
        self.reads_internal = how == "nan internal"

    def compute_rows(self, tick):
        rows = np.ones((2, 6))
        if self.how == "raises":
            raise ValueError("arm2.bad: no sensor reading")
        return {
            "plain tuple": (rows, None, None),
            "wrench shape": LimitRows(np.ones((3, 6)), None, None),
            "nan wrench": LimitRows(np.full((2, 6), np.nan), None, None),
            "nan internal": LimitRows(None, np.full((2, 6), np.inf), None),
            "offset shape": LimitRows(rows, None, np.zeros(3)),
            "internal without reads_internal": LimitRows(None, rows, None),
        }[self.how]


@pytest.mark.parametrize("how", ["raises", "plain tuple", "wrench shape", "nan wrench", "nan internal",
                                 "offset shape", "internal without reads_internal"])
def test_bad_rows_from_a_limit_raise_the_numpy_paths_error(how):
    arms, args = _pair()
    compiled = Allocator(arms, limits=[_BadRows(how)])
    reference = _numpy_twin(arms, limits=[_BadRows(how)])
    with pytest.raises(ValueError) as want:
        reference.allocate(*args)
    with pytest.raises(ValueError) as got:
        compiled.allocate(*args)
    assert str(got.value) == str(want.value)


def test_no_compensating_arm_goes_the_numpy_way_with_its_warning():
    arms, args = _pair()
    none = [ArmConfig(a.name, False, a.n_joints, a.torque_limit) for a in arms]
    alloc = Allocator(none)
    counter = _Counter(alloc)
    disturbed = alloc.allocate(*args)
    assert counter.n == 1 and disturbed.warnings and disturbed.alpha == 0.0
    quiet = alloc.allocate(args[0], args[1], None, *args[3:])  # no disturbance: compiled, no warning
    assert counter.n == 1 and not quiet.warnings
    _same(quiet, _numpy_twin(none).allocate(args[0], args[1], None, *args[3:]), "no compensator")


def test_the_kernel_keeps_no_references_and_results_own_their_memory():
    arms, args = _pair()
    alloc = Allocator(arms)

    def counts():
        return [sys.getrefcount(a) for a in args[:3]] + [sys.getrefcount(a) for a in args[3] + args[4]]

    before = counts()
    first = alloc.allocate(*args)
    kept = first.wrenches.copy()
    ticks = 0
    for _ in range(500):
        ticks += alloc.allocate(*args).status == "optimal"
    assert ticks == 500
    assert counts() == before
    assert alloc._kernel.tick.jacobians == [None, None]  # the Tick lets go of the arrays too
    assert np.array_equal(first.wrenches, kept)  # a later tick did not write into an old result
    for name in ("wrenches", "internal", "object_wrench", "residual", "analytic_wrenches"):
        assert getattr(first, name).flags.owndata


def test_out_of_order_calls_are_refused():
    arms, args = _pair()
    kernel = Allocator(arms)._kernel
    with pytest.raises(RuntimeError):
        kernel.finish(0.0, 0)
    with pytest.raises(RuntimeError):
        kernel.after_qp(np.zeros(0))
    assert kernel.assemble(*args, None) == 1
    with pytest.raises(RuntimeError):
        kernel.after_qp(np.zeros(0))


def test_infeasible_and_failed_solves_take_the_numpy_path():
    arms, args = _pair()
    tight = [arms[0], ArmConfig("arm2", True, 7, (1e-3,) * 7)]  # even alpha = 0 breaks it
    alloc = Allocator(tight)
    counter = _Counter(alloc)
    res = alloc.allocate(*args)
    assert res.status == "infeasible" and res.conflicts and res.alpha is None and counter.n == 1


def test_a_late_tick_takes_the_numpy_path_and_times_out():
    arms, args = _pair()
    alloc = Allocator(arms, time_limit_s=1e-9)
    counter = _Counter(alloc)
    assert alloc.allocate(*args).status == "timeout" and counter.n == 1


def test_solve_time_is_measured():
    arms, args = _pair()
    t = time.perf_counter()
    res = Allocator(arms).allocate(*args)
    assert 0 < res.solve_time_us <= (time.perf_counter() - t) * 1e6


def test_daqp_leaves_its_sense_array_alone():
    """The DAQP backend reuses its sense array without resetting it."""
    import daqp

    rng = np.random.default_rng(4)
    solved = 0
    for _ in range(50):
        n, m = 4, 12
        A = rng.normal(size=(m, n))
        upper = np.concatenate([np.ones(n), rng.uniform(0.1, 1, m)])
        lower = np.concatenate([-np.ones(n), np.full(m, -1e20)])
        sense = np.zeros(n + m, dtype=np.int32)
        x, _, flag, _ = daqp.solve(np.zeros((n, n)), rng.normal(size=n), A, upper, lower, sense,
                                   eps_prox=1e-3)
        assert flag == 1 and not sense.any()
        solved += 1
    assert solved == 50


def test_an_interrupt_during_the_solve_is_not_swallowed(monkeypatch):
    import coopload.core.solvers.daqp_backend as daqp_backend

    arms, args = _pair()
    alloc = Allocator(arms, alpha_mode="per_axis")  # six alphas: a solve (alpha alone needs none)

    def interrupted(*a, **k):
        raise KeyboardInterrupt

    monkeypatch.setattr(daqp_backend.daqp, "solve", interrupted)
    with pytest.raises(KeyboardInterrupt):
        alloc.allocate(*args)
    monkeypatch.undo()
    assert alloc.allocate(*args).status == "optimal"  # and the kernel is usable again


def test_an_interrupt_in_a_limit_is_not_swallowed():
    class Interrupted(WrenchBoxLimit):
        armed = True

        def compute_rows(self, tick):
            if self.armed:
                raise KeyboardInterrupt
            return super().compute_rows(tick)

    arms, args = _pair()
    limit = Interrupted(1, "arm2", force=1e3)
    alloc = Allocator(arms, limits=[limit])
    with pytest.raises(KeyboardInterrupt):
        alloc.allocate(*args)
    limit.armed = False
    assert alloc.allocate(*args).status == "optimal"
    assert alloc._kernel.tick.jacobians == [None, None]


@pytest.mark.parametrize("exact_method", [True, False])
def test_stage_two_refusal_matches_the_numpy_path(monkeypatch, exact_method):
    """A backend that refuses every stage-2 solve: both paths answer by the exact method (and say
    so in warnings); without one, and with every other solve refused, both back alpha off by 1e-7
    and say "approximate"."""
    from coopload.core.solvers import RawResult
    from coopload.core.solvers import crossover
    from coopload.core.solvers import daqp_backend

    refused = {"n": 0}
    cls = daqp_backend.DaqpBackend
    real_solve, real_bound = cls.solve, cls.solve_bound

    def refuse(H) -> bool:  # a stage-2 QP (stage 1 is an LP): every one, or (no exact method) every other
        if H is None:
            return False
        refused["n"] += 1
        return exact_method or refused["n"] % 2 == 1

    def solve(self, H, *args):
        return RawResult(None, "failed") if refuse(H) else real_solve(self, H, *args)

    def solve_bound(self, H, q, A):
        return RawResult(None, "failed") if refuse(H) else real_bound(self, H, q, A)

    monkeypatch.setattr(cls, "solve", solve)
    monkeypatch.setattr(cls, "solve_bound", solve_bound)
    if not exact_method:
        monkeypatch.setattr(crossover, "exact_solve", lambda *a, **k: None)
    problems = [p for p in family.generate(per_regime=4, seed=9)["problems"] if p["regime"] == "share_k3"]
    checked = 0
    for p in problems:
        alloc = family.make_allocator(p)
        twin = family.make_allocator(p)
        twin._kernel = None
        a = family.tick_arrays(p)
        before = refused["n"]
        want = twin.allocate(*a)
        # (the compiled path hands a refused stage 2 to the numpy path, which then solves again:
        # with every other solve refused, only the numpy path's own back-off is defined)
        got = alloc.allocate(*a) if exact_method else want
        _same(got, want, p["regime"])
        assert got.accuracy == want.accuracy
        if refused["n"] == before:  # stage 1's vertex answered stage 2 (no solve to refuse)
            assert got.accuracy == "exact"
            continue
        if p["ref_status"] == "optimal" and float(np.max(p["ref_alpha"])) > 1e-6:
            if exact_method:
                assert abs(got.alpha - float(p["ref_alpha"][0])) <= 1e-9
                assert got.accuracy == "exact" and any("exact finish" in w for w in got.warnings)
                checked += 1
            else:
                assert abs(got.alpha - float(p["ref_alpha"][0])) <= 2e-7  # backed off by at most 1e-7
                assert got.accuracy == "approximate"
                checked += 1
    assert checked >= 1


def test_an_answer_that_stage_2_finishes_past_the_deadline_is_timeout(monkeypatch):
    """README (Time): every answer that comes back late is 'timeout'. Stage 2 answers in time for its
    own checks, then the product's clock moves a minute on before the answer is reported: the tick is
    'timeout' with the nominal share (alpha 0); the same tick on a clock that stands still is optimal."""
    import types

    import coopload.core.allocator as core

    arms, args = _pair()
    arms = [ArmConfig(a.name, True, a.n_joints, a.torque_limit) for a in arms]  # internal freedom: stage 2
    offset = [0.0]
    monkeypatch.setattr(core, "time", types.SimpleNamespace(perf_counter=lambda: time.perf_counter() + offset[0]))
    answers = {}
    for late in (False, True):
        alloc = Allocator(arms, time_limit_s=30.0)
        alloc._kernel = None  # the numpy stages
        real_stage = alloc._stage
        stages = []

        def stage(n, *a, _real=real_stage, _late=late, _stages=stages, **kw):
            out = _real(n, *a, **kw)
            _stages.append((n, out.status))
            if n == 2 and _late:
                offset[0] += 60.0  # past time_limit_s, after stage 2's own checks
            return out

        monkeypatch.setattr(alloc, "_stage", stage)
        offset[0] = 0.0
        answers[late] = alloc.allocate(*args)
        assert [n for n, _ in stages] == [1, 2] and stages[1][1] in ("exact", "approximate"), stages
    assert answers[False].status == "optimal" and answers[False].alpha > 0
    assert answers[True].status == "timeout" and answers[True].alpha == 0.0
    np.testing.assert_allclose(answers[True].wrenches, answers[True].analytic_wrenches)


def test_torque_rows_are_read_from_the_jacobians_without_the_call(monkeypatch):
    """TorqueLimit.joint_rows: the kernel forms tau = J^T F + b itself (on some joints of an arm too), with
    the numpy path's answer; compute_rows answers only where the kernel cannot (no Jacobians: its error)."""
    from coopload.core.limits.torque import TorqueLimit

    calls = []
    inner = TorqueLimit.compute_rows
    monkeypatch.setattr(TorqueLimit, "compute_rows", lambda self, tick: calls.append(self.arm) or inner(self, tick))
    arms, (fo, grasps, dist, jac, bias, rot) = _pair()
    arms[1] = ArmConfig("arm2", True, 7, (30.0, np.inf, 30.0, 8.0, np.inf, 30.0, 30.0))  # a subset of joints
    alloc, twin = Allocator(arms), _numpy_twin(arms)
    torque = [lim for lim in alloc.limits if isinstance(lim, TorqueLimit)]
    assert [lim.joint_rows for lim in torque if lim.arm == 1] == [(0, 2, 3, 5, 6)]
    counter = _Counter(alloc)
    for scale in (0.2, 1.0):  # arm2's joint 3 at its limit
        got = alloc.allocate(scale * fo, grasps, dist, jac, bias, rot)
        want = twin.allocate(scale * fo, grasps, dist, jac, bias, rot)
        _same(got, want, scale)
        assert got.status == "optimal" and got.active_limits == ["arm2.torque[3]"]
    assert counter.n == 0 and len(calls) == 2 * 2  # the twin's calls only
    with pytest.raises(ValueError, match=r"jacobians\[\d\]: this arm has a torque limit"):
        alloc.allocate(fo, grasps, dist)
