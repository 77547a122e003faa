"""The compiled kernel's diagnosis of an infeasible tick (coopload/core/_fastpath.c, diagnose) against
the numpy path (Allocator._infeasible through coopload.core.diagnose).

The kernel tries the working sets the Allocator's Diagnosis kept from the previous tick and keeps
an answer only when it passes the KKT check, so every answer must be the numpy path's least
violation (the same wrenches to 1e-9, the same conflicts), whether the kernel settled the tick or
handed it to the numpy path (no memory yet, a changed working set, a wrong guess).
"""

from __future__ import annotations

import numpy as np
import pytest

from coopload.core import Allocator
from benchmarks import family

from .test_fastpath import _Counter, _same, pytestmark  # noqa: F401 - the same skip condition


@pytest.fixture(scope="module")
def problems():
    return family.generate(per_regime=20, seed=3, regimes=("infeasible",))["problems"]


def _pair(p, **kw):
    alloc = family.make_allocator(p) if not kw else _allocator(p, **kw)
    twin = family.make_allocator(p) if not kw else _allocator(p, **kw)
    twin._kernel = None  # the numpy path alone
    assert alloc._kernel is not None
    return alloc, twin, _Counter(alloc)


def _allocator(p, **kw):
    base = family.make_allocator(p)
    il = p.get("internal_limit")
    return Allocator(base.arms, solver="daqp", alpha_mode=p["alpha_mode"],
                     internal_limit=None if il is None else (tuple(il[0]), tuple(il[1])), **kw)


def test_repeated_infeasible_ticks_are_diagnosed_by_the_kernel(problems):
    fixed = diagnosed = 0
    for p in problems:
        alloc, twin, counter = _pair(p)
        args = family.tick_arrays(p)
        for tick in range(4):
            before = counter.n
            got = alloc.allocate(*args)
            _same(got, twin.allocate(*args), (p["name"] if "name" in p else p["regime"], tick))
            assert got.status == "infeasible" and got.alpha is None and got.conflicts
            assert got.active_limits == [c["name"] for c in got.conflicts]
            # the first tick has no working set yet (the numpy path); the rest: the kernel's
            assert counter.n == before + (tick == 0), tick
            diagnosed += tick > 0
        fixed += any("value" in c for c in got.conflicts)
    assert diagnosed == 3 * len(problems) and len(problems) >= 15
    assert 0 < fixed < len(problems)  # both kinds: a fixed arm already over, and the LP's refusal


def test_drifting_infeasible_ticks_equal_the_numpy_path(problems):
    rng = np.random.default_rng(4)
    ticks = diagnosed = 0
    for p in problems:
        alloc, twin, counter = _pair(p)
        fo, grasps, dist, jac, bias, rot = family.tick_arrays(p)
        for tick in range(8):  # a 1 kHz loop: the wrench and the disturbances move a little each tick
            fo = fo * (1 + 2e-3 * rng.normal(size=6))
            dist = dist + 0.05 * rng.normal(size=dist.shape)
            before = counter.n
            got = alloc.allocate(fo, grasps, dist, jac, bias, rot)
            _same(got, twin.allocate(fo, grasps, dist, jac, bias, rot), (tick,))
            ticks += 1
            diagnosed += counter.n == before
    assert diagnosed >= 0.6 * ticks, (diagnosed, ticks)


def test_fixed_alpha_infeasible_ticks(problems):
    diagnosed = 0
    for p in problems[:8]:
        alloc, twin, counter = _pair(p, fixed_alpha=True)
        args = family.tick_arrays(p)
        for tick in range(3):
            before = counter.n
            got = alloc.allocate(*args, alpha=0.4)
            _same(got, twin.allocate(*args, alpha=0.4), (tick,))
            assert got.status == "infeasible"
            diagnosed += counter.n == before
    assert diagnosed >= 8


def test_a_wrong_or_forgotten_working_set_goes_the_numpy_way(problems):
    shapes = {}
    for p in problems:
        shapes.setdefault((p["k"], tuple(p["compensates"])), []).append(p)
    pairs = [ps for ps in shapes.values() if len(ps) >= 2]
    assert pairs
    rejected = 0
    for ps in pairs:
        first, second = ps[0], ps[1]
        donor, _, _ = _pair(first)
        donor.allocate(*family.tick_arrays(first))
        alloc, twin, counter = _pair(second)
        args = family.tick_arrays(second)
        alloc.allocate(*args)
        alloc._diagnose.memory.update(donor._diagnose.memory)  # another problem's working sets
        before = counter.n
        _same(alloc.allocate(*args), twin.allocate(*args), "donor")
        rejected += counter.n == before + 1
        alloc._diagnose.forget()
        before = counter.n
        _same(alloc.allocate(*args), twin.allocate(*args), "forgotten")
        assert counter.n == before + 1  # nothing to try: the numpy path, which remembers again
        before = counter.n
        _same(alloc.allocate(*args), twin.allocate(*args), "again")
        assert counter.n == before
    assert rejected >= 1  # some donated set was wrong, and was not kept
