"""``coopload simulate --record``: one MCAP record per run (coopload/streaming/record.py's format).

A run whose allocation is an in-process ``Session`` (the observed scenarios, ``--session``) is
recorded by that session's own hook: a session record, which ``coopload replay`` re-runs. Any
other run (the controller's own Allocator, the disturbance told) is recorded by wrapping the
controller's allocation step: per tick the arms' joint states (q, dq, and the torque the motors
applied over the last step, as the observed runs' ticks carry it), the allocation's wrenches,
the disturbance used, the object's pose and F_o^d; kind "simulation" (not replayable: no session).
"""

from __future__ import annotations

import mujoco
import numpy as np

from coopload.streaming import record as records
from coopload.streaming.session import Session


def attach(sim, path: str) -> records.Recorder:
    """Record ``sim`` (a ``sim.simulation.Simulation`` before its ``execute``) into ``path``."""
    meta = {"scenario": sim.scenario.name, "run": sim.run.name, "method": sim.run.method}
    session = getattr(getattr(sim, "step", None), "__self__", None)
    if isinstance(session, Session):
        return records.record_session(session, path, meta=meta)
    arms = [(a.name, [a.model.names[j] for j in range(1, a.model.njoints)]) for a in sim.scene.arms]
    rec = records.Recorder(path, arms, {**meta, "kind": "simulation",
                                        "disturbance": "told to the controller (the scenario's push)"})
    sim.ctrl.allocation = _RecordingStep(sim, rec, sim.ctrl.allocation)
    return rec


def _own(ctrl, t, f_o, grasps, f_ext, rot):
    return ctrl.allocate(f_o, grasps, f_ext, rot), f_ext


class _RecordingStep:
    """An AllocationStep (coopload/sim/controller.py) that allocates as ``inner`` does and records the tick."""

    def __init__(self, sim, rec: records.Recorder, inner=None):
        s = sim.scene
        d = s.data
        self.rec, self.inner, self.seq = rec, inner or _own, 0
        n = [len(a.torque_limit) for a in s.arms]
        self.q = [d.qpos[a.qadr: a.qadr + k] for a, k in zip(s.arms, n)]
        self.dq = [d.qvel[a.dadr: a.dadr + k] for a, k in zip(s.arms, n)]
        self.tau = [d.qfrc_actuator[a.dadr: a.dadr + k] for a, k in zip(s.arms, n)]
        self.pos = d.xpos[s.rod_body]
        self.k = len(n)

    def __call__(self, ctrl, t, f_o, grasps, f_ext, rot):
        res, used = self.inner(ctrl, t, f_o, grasps, f_ext, rot)
        quat = np.zeros(4)
        mujoco.mju_mat2Quat(quat, np.ascontiguousarray(rot, dtype=float).reshape(9))
        wrenches = np.array(res.wrenches, dtype=float)
        ext = np.array(used, dtype=float).reshape(self.k, 6)
        torques = [np.zeros(len(q)) if tq is None else np.array(tq, dtype=float) for q, tq in zip(self.q, res.torques)]
        self.rec.record(records.Tick(
            self.seq, float(t), [np.array((q, dq, tau)) for q, dq, tau in zip(self.q, self.dq, self.tau)],
            [None] * self.k, torques, list(wrenches), list(ext), np.array(f_o, dtype=float), self.pos.copy(),
            quat.tolist(), np.array(res.object_wrench, dtype=float), res.status, _alpha(res.alpha),
            list(res.active_limits)))
        self.seq += 1
        return res, used


def _alpha(a):
    if a is None:
        return None
    return float(a) if np.ndim(a) == 0 else np.asarray(a, dtype=float).tolist()
