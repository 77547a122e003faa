"""An observed run: the simulation loop with the observer and the allocation in a streaming ``Session``,
in process (``coopload.streaming.session.Session``) or on a server (``step`` of a client session,
coopload/sim/remote.py).

Each tick the controller computes F_o^d and every arm's null-space posture term (its law), and
its allocation step (``SessionSimulation.allocation_step``, a ``Controller`` AllocationStep) sends
the tick to the session: per arm q, dq, the torque the motors applied over the last step
(``qfrc_actuator``) and the wrist wrench, F_wrist = -(J^T)^+ qfrc_constraint (the weld's force
on the arm, as a wrist F/T sensor reads it); the object's pose and F_o^d. The session's
observers detect and isolate the collision, its allocation gives each arm's torque J^T F + b,
and the loop commands that plus the arm's null-space term. The session compensates only while
an arm is detected as hit: some |tau_coll,j| above THRESHOLD (scaled by the scenario's
``push_scale``), until all are below RELEASE times it.
"""

from __future__ import annotations

import math
import time

import mujoco
import numpy as np

from coopload.sim.simulation import Simulation

# [N*m] detection threshold per joint for push_scale 1: the link push reaches ~3.3 N*m on the iiwa14,
# the residual before it stays below 0.02 N*m (tests/test_sim_observer.py)
THRESHOLD = 0.5
RELEASE = 0.5  # a detection ends when every |tau_coll,j| < RELEASE * threshold


def session_spec(sim: Simulation, threshold: float | None = None, release: float = RELEASE,
                 encoding: str = "json", solver: str = "daqp") -> dict:
    """The SessionOpen of a run: the scene's robots on their bases, the run's method and limits
    (``threshold`` [N*m], None: THRESHOLD times the scenario's push_scale)."""
    sc, run = sim.scenario, sim.run
    if threshold is None:
        threshold = THRESHOLD * sc.push_scale
    arms = []
    for a in sim.scene.arms:
        arms.append({"name": a.name, "robot": a.robot,
                     "base": {"position": np.asarray(a.base, dtype=float).tolist(), "orientation": list(a.base_quat)},
                     "torque_limit": np.asarray(a.torque_limit, dtype=float).tolist()})
    spec = {"type": "open", "encoding": encoding, "method": run.method, "solver": solver, "arms": arms,
            "observer": {"gain": sc.observer_gain, "threshold": threshold, "release": release}}
    if run.method == "analytic":
        spec["alpha"] = run.alpha
    if sc.internal_limit is not None:
        spec["internal_limit"] = {k: [None if not math.isfinite(x) else float(x) for x in v]
                                  for k, v in zip(("force", "torque"), sc.internal_limit)}
    return spec


class _Answer:
    """What the loop reads of an allocation: torques, alpha, status, internal."""

    __slots__ = ("torques", "alpha", "status", "internal")

    def __init__(self, torques, alpha, status, internal):
        self.torques, self.alpha, self.status, self.internal = torques, alpha, status, internal


class SessionSimulation(Simulation):
    """One run of a scenario with the observer and the allocation in a session.

    step: ``callable(tick dict) -> TickResult``: ``Session.step`` or a client session's ``step``
    (None: an in-process Session made here from ``session_spec``). ``sc.simulation(...)`` of an
    observed scenario makes one of these with the defaults.
    """

    def __init__(self, scenario, run, solver: str = "daqp", scene=None, compiled=None, *, step=None,
                 threshold: float | None = None, release: float = RELEASE):
        super().__init__(scenario, run, solver=solver, scene=scene, compiled=compiled)
        self.spec = session_spec(self, threshold, release, solver=solver)
        if step is None:
            from coopload.streaming.session import Session
            step = Session(self.spec).step
        self.step = step
        s = self.scene
        d = s.data
        # the session's sensors: views of MjData's state (fixed buffers that mj_step overwrites)
        self._dofs = [np.arange(a.dadr, a.dadr + len(a.torque_limit)) for a in s.arms]
        self._qs = [d.qpos[a.qadr : a.qadr + len(a.torque_limit)] for a in s.arms]
        self._dqs = [d.qvel[a.dadr : a.dadr + len(a.torque_limit)] for a in s.arms]
        self._pos = d.xpos[s.rod_body]
        self._quat = np.zeros(4)
        self.tau_ext, self.round_trip_us, self.compute_us, self.hits = [], [], [], []
        self._k = 0

    def allocation_step(self):
        return self._in_session

    def _tick(self, t, f_o, rot) -> dict:
        """The session's tick message: every arm's joint state, applied torque and wrist wrench, the object."""
        d, jacs = self.scene.data, self.ctrl.jacobians
        mujoco.mju_mat2Quat(self._quat, np.ascontiguousarray(rot).reshape(9))
        arms = []
        for i, dofs in enumerate(self._dofs):
            wrist = -np.linalg.lstsq(jacs[i].T, d.qfrc_constraint[dofs], rcond=None)[0]
            arms.append({"q": np.asarray(self._qs[i], dtype=float).tolist(),
                         "dq": np.asarray(self._dqs[i], dtype=float).tolist(),
                         "tau": d.qfrc_actuator[dofs].tolist(),
                         "wrist_wrench": {"force": wrist[:3].tolist(), "torque": wrist[3:].tolist()}})
        return {"type": "tick", "seq": self._k, "t": float(t), "desired_wrench": {"force": f_o[:3].tolist(),
                "torque": f_o[3:].tolist()}, "object_position": np.asarray(self._pos, dtype=float).tolist(),
                "object_orientation": self._quat.tolist(), "arms": arms}

    def _in_session(self, ctrl, t, f_o, grasps, f_ext, rot):
        """The controller's AllocationStep: the tick through the session; the loop commands the session's
        torque plus each arm's null-space term (in the controller's biases beside C dq + g)."""
        # F_o^d is the controller's f_o itself: an allocation's object wrench less its residual gives it
        # back to rounding (residual = object wrench - F_o^d), so no local allocation runs per tick
        tick = self._tick(t, np.asarray(f_o, dtype=float), rot)
        self._k += 1
        t0 = time.perf_counter()
        r = self.step(tick)
        self.round_trip_us.append((time.perf_counter() - t0) * 1e6)
        self.compute_us.append(r.compute_us)
        self.tau_ext.append(r.arms[self.observed_arm].tau_ext)
        self.hits.append([a.hit for a in r.arms])
        torques = [a.torque + (ctrl.biases[i] - ctrl.nles[i]) for i, a in enumerate(r.arms)]
        internal = np.array([a.internal_wrench for a in r.arms])
        dist = np.array([a.disturbance for a in r.arms])
        return _Answer(torques, r.alpha, r.status, internal), dist

    def execute(self, duration=None, progress=None, render=None):
        result = super().execute(duration, progress, render)
        if result.tau_ext_true is not None:
            result.tau_ext_est = np.array(self.tau_ext).reshape(len(result.t), -1)
        return result


