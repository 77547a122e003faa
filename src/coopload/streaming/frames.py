"""A session's answers as data: ``TickResult`` (one tick), ``ArmTick`` (one arm of it) and
``SessionError``, with their frame encodings. Plain dataclasses over NumPy: the server's session
(coopload/streaming/session.py) makes them and the client (coopload/client/) reads them, without
the service's models or the robot models.
"""

from __future__ import annotations

from dataclasses import dataclass, field

import numpy as np
import orjson

from coopload.errors import RequestError


class SessionError(RequestError):
    """A bad open or tick: ``field`` is its path (e.g. 'arms.1.q'), ``errors`` every problem."""

    def __init__(self, errors: list[dict]):
        super().__init__(errors[0]["field"], errors[0]["message"])
        self.errors = errors


@dataclass
class ArmTick:
    """One arm's answer: world axes at its grasp point; joint vectors have n entries."""

    name: str
    wrench: np.ndarray  # (6,) F_i to command [N, N*m]
    torque: np.ndarray  # (n,) J_i^T F_i + b_i [N*m]
    tau_ext: np.ndarray  # (n,) tau_coll, the collision's joint torque: r + J_i^T F_wrist (filtered) [N*m]
    hit: bool
    disturbance: np.ndarray  # (6,) F_i^ext given to the allocation [N, N*m]
    internal_wrench: np.ndarray  # (6,) this arm's internal wrench, object axes [N, N*m]


@dataclass
class TickResult:
    """A tick's answer. ``alpha``: float, a list of 6 (per_axis) or None (infeasible)."""

    seq: int
    t: float  # [s], the tick's
    status: str
    alpha: float | list | None
    arms: list[ArmTick]
    object_wrench: np.ndarray  # (6,) G (F + F^ext) at the COM, world axes
    residual: np.ndarray  # (6,) object_wrench - desired_wrench
    compute_us: float  # server time for the tick [us]
    skipped: int = 0  # newer ticks replaced this many unanswered ones (WebSocket under load)
    warnings: list[str] = field(default_factory=list)
    # where the answer came from (the deadline client, coopload.client.deadline): "service", or
    # "fallback" (a local answer: the service's was late), then with the last service answer's age [ms]
    # (None: there was none); never sent in a frame
    source: str = "service"
    age_ms: float | None = None

    def to_dict(self) -> dict:
        """Plain JSON types (the WebSocket answer frame, 'type': 'result')."""
        return {"type": "result", "seq": self.seq, "t": self.t, "status": self.status, "alpha": self.alpha,
                "arms": [{"name": a.name, "wrench": _wd(a.wrench), "torque": a.torque.tolist(),
                          "tau_ext": a.tau_ext.tolist(), "hit": a.hit, "disturbance": _wd(a.disturbance),
                          "internal_wrench": _wd(a.internal_wrench)} for a in self.arms],
                "object_wrench": _wd(self.object_wrench), "residual": _wd(self.residual),
                "compute_us": self.compute_us, "skipped": self.skipped, "warnings": self.warnings}

    def to_frame(self) -> dict:
        """The answer frame: ``to_dict`` (lists from ``tolist``, which orjson and ormsgpack write
        faster than small numpy arrays)."""
        return self.to_dict()

    @classmethod
    def from_dict(cls, d: dict) -> "TickResult":
        """The inverse of ``to_dict`` (clients)."""
        arms = [ArmTick(a["name"], _wv(a["wrench"]), np.array(a["torque"], dtype=float),
                        np.array(a["tau_ext"], dtype=float), bool(a["hit"]), _wv(a["disturbance"]),
                        _wv(a["internal_wrench"])) for a in d["arms"]]
        return cls(int(d["seq"]), float(d["t"]), d["status"], d["alpha"], arms, _wv(d["object_wrench"]),
                   _wv(d["residual"]), float(d["compute_us"]), int(d.get("skipped", 0)), list(d.get("warnings", [])))


def _wd(v) -> dict:
    v = v.tolist() if type(v) is np.ndarray and v.dtype == np.float64 else np.asarray(v, dtype=float).tolist()
    return {"force": v[:3], "torque": v[3:6]}


def _wv(d: dict) -> np.ndarray:
    return np.array(list(d["force"]) + list(d["torque"]), dtype=float)


def dumps(frame: dict) -> bytes:
    """JSON bytes of a frame (orjson: shortest round-trip floats, so numbers survive exactly)."""
    return orjson.dumps(frame, option=orjson.OPT_SERIALIZE_NUMPY)
