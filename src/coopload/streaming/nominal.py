"""The nominal share of a tick, in process: the session's own allocation (the same request, robots,
limits and method a ``Session`` resolves at open) for the tick's q, dq, pose and desired wrench with
no disturbance on any arm, every arm compensating. No observer runs and none is changed: it is the
answer a control loop can fall back on when the service's answer is late
(``coopload.client.deadline``), the load shared as if no collision were detected.
"""

from __future__ import annotations

import time

import numpy as np

from coopload.core.grasp import rotation_from_quaternion
from coopload.service import allocate as service
from coopload.streaming.frames import ArmTick, TickResult
from coopload.streaming.session import Session


WARM_UP = 20  # answers at open: the first calls of a fresh process are several times slower


class NominalShare:
    """``answer(tick)`` -> the TickResult of the nominal share (``hit`` false, zero disturbances).
    One per thread (it owns kinematics data). ``spec``: the session's open."""

    def __init__(self, spec):
        self.session = s = Session(spec)  # the structure, resolved and validated as the service does
        self._configs, self._alloc = s._pattern(tuple(False for _ in s._arms))  # built now, not on a late tick
        self.warm_tick: dict | None = None  # a tick this structure answers (its warm-up's)
        self.warm_us: list[float] = []  # [us] the warm-up answers' costs
        self._warm_up()

    def _warm_up(self) -> None:
        """One answer at mid-range joint positions, so the first one a late tick needs is not the
        first ever (lazy imports, caches); a structure where that pose is refused is left cold."""
        from coopload.errors import RequestError

        arms = []
        for a in self.session._arms:
            m = a.kin.model
            if m.nq != a.n:
                return
            lo, hi = np.asarray(m.lowerPositionLimit, float), np.asarray(m.upperPositionLimit, float)
            q = np.where(np.isfinite(lo) & np.isfinite(hi), (lo + hi) / 2, 0.0).tolist()
            arms.append({"q": q, "dq": [0.0] * a.n, "tau": [0.0] * a.n})
        tick = {"seq": 0, "t": 0.0, "object_position": [0.0, 0.0, 0.0], "arms": arms}
        try:
            for _ in range(WARM_UP):
                self.warm_us.append(self.answer(tick).compute_us)
        except RequestError:
            return
        self.warm_tick = tick

    def _numbers(self, tick):
        # the session's own decoder and checks; its last_t stays None: no time order is asked of ticks here
        return self.session._decoded(tick)

    def answer(self, tick) -> TickResult:
        t0 = time.perf_counter()
        s = self.session
        seq, t, desired, pos, quat, samples = self._numbers(tick)
        s._check_positions(samples)
        obj = np.asarray(pos, dtype=float)
        jacobians, biases, grasps = [], [], []
        for (x, _), a in zip(samples, s._arms):
            jac, bias, position = a.kin.jacobian_bias_position(x[0], x[1])
            jacobians.append(jac)
            biases.append(bias)
            grasps.append(position - obj)
        if quat is not s._quat:
            s._quat, s._rot = quat, rotation_from_quaternion(quat)
        zeros = np.zeros((len(s._arms), 6))
        result = service.run_allocator(s.request, self._alloc, self._configs,
                                       (desired, np.array(grasps), zeros, jacobians, biases, s._rot))
        wrenches = np.array(result.wrenches, dtype=float)
        internal = np.array(result.internal, dtype=float)
        arms = [ArmTick(c.name, wrenches[i], np.asarray(result.torques[i], dtype=float), np.zeros(a.n), False,
                        np.zeros(6), internal[i]) for i, (c, a) in enumerate(zip(self._configs, s._arms))]
        alpha = result.alpha
        if alpha is not None:
            alpha = float(alpha) if np.ndim(alpha) == 0 else np.asarray(alpha, dtype=float).tolist()
        return TickResult(seq, t, result.status, alpha, arms, np.array(result.object_wrench, dtype=float),
                          np.array(result.residual, dtype=float), (time.perf_counter() - t0) * 1e6, 0,
                          list(result.warnings))
