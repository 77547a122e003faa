"""``coopload replay``: a recorded session (``streaming.record``) re-run offline, tick by tick, and
where the new answers differ from the recorded ones.

The session is opened again from the record's ``session_open`` (``method`` and ``solver`` replaced
when given) and stepped with every recorded tick's inputs: joint states, wrist wrenches where the
tick gave them, the object's pose and desired wrench, its ``t`` (so the observers integrate over the
same dt). A tick differs when its status differs, its alpha by more than ``tol``, or a commanded
wrench component by more than ``tol`` [N, N*m].
"""

from __future__ import annotations

import json
from dataclasses import dataclass

import numpy as np

from coopload.errors import RequestError
from coopload.streaming import record as records
from coopload.streaming.session import Session, SessionError

TOL = 1e-9  # [-, N, N*m]


@dataclass
class Comparison:
    """Recorded against replayed, per tick (arrays of length ``ticks``) and in sum."""

    method: str
    solver: str
    recorded_method: str
    recorded_solver: str
    t: np.ndarray
    alpha_recorded: np.ndarray  # (n, m): m = 1 (scalar) or 6 (per_axis); NaN: infeasible
    alpha_replayed: np.ndarray
    wrench_diff: np.ndarray  # (n,) the largest |F_new - F_recorded| component over the arms [N, N*m]
    status_recorded: list
    status_replayed: list
    differs: np.ndarray  # (n,) bool
    tol: float = TOL

    @property
    def ticks(self) -> int:
        return len(self.t)

    @property
    def first(self) -> int | None:
        """Index of the first tick that differs (None: none)."""
        idx = np.flatnonzero(self.differs)
        return int(idx[0]) if idx.size else None

    def lines(self) -> list[str]:
        """What ``coopload replay`` prints."""
        n, first = self.ticks, self.first
        out = [f"replayed {n} ticks with method {self.method}, solver {self.solver} (recorded: "
               f"{self.recorded_method}, {self.recorded_solver})"]
        if first is None:
            out.append(f"no difference: every status, alpha and commanded wrench within {self.tol:g}")
            return out
        da = _alpha_diff(self.alpha_recorded, self.alpha_replayed)
        status = sum(a != b for a, b in zip(self.status_recorded, self.status_replayed))
        k = int(np.nanargmax(self.wrench_diff)) if np.isfinite(self.wrench_diff).any() else first
        out += [f"{int(self.differs.sum())} of {n} ticks differ; the first: tick {first} (t = {self.t[first]:.6g} s): "
                f"status {self.status_recorded[first]} -> {self.status_replayed[first]}, alpha "
                f"{_fmt(self.alpha_recorded[first])} -> {_fmt(self.alpha_replayed[first])}",
                f"alpha: largest difference {_finite_max(da) or 0.0:.6g} where both have one"
                f" ({int((np.isfinite(da) & (da > self.tol)).sum())} ticks differ), and "
                f"{int(np.isinf(da).sum())} ticks infeasible (no alpha) on one side only",
                f"status: {status} ticks differ",
                f"commanded wrench: largest difference {self.wrench_diff[k]:.6g} N or N*m at tick {k} "
                f"(t = {self.t[k]:.6g} s)"]
        return out

    def to_dict(self) -> dict:
        da = _alpha_diff(self.alpha_recorded, self.alpha_replayed)
        return {"ticks": self.ticks, "differing_ticks": int(self.differs.sum()), "first_differing_tick": self.first,
                "max_alpha_diff": _finite_max(da), "max_wrench_diff": _finite_max(self.wrench_diff),
                "status_differs": int(sum(a != b for a, b in zip(self.status_recorded, self.status_replayed))),
                "method": self.method, "solver": self.solver}


def _fmt(a: np.ndarray) -> str:
    if np.isnan(a).all():
        return "none"
    return f"{a[0]:.6g}" if a.size == 1 else "[" + ", ".join(f"{x:.4g}" for x in a) + "]"


def _finite_max(a: np.ndarray) -> float | None:
    a = a[np.isfinite(a)]
    return float(a.max()) if a.size else None


def _alpha_diff(a: np.ndarray, b: np.ndarray) -> np.ndarray:
    """Per tick: max |a - b|; inf where one side is infeasible (NaN) and the other not."""
    d = np.abs(a - b)
    one = np.isnan(a) != np.isnan(b)
    d = np.where(np.isnan(d), 0.0, d)
    return np.where(one.any(axis=1), np.inf, d.max(axis=1))


def _alpha_row(alpha, m: int) -> np.ndarray:
    if alpha is None:
        return np.full(m, np.nan)
    return np.broadcast_to(np.asarray(alpha, dtype=float), (m,)).astype(float)


def open_spec(rec: records.Record, method: str | None, solver: str | None) -> dict:
    """The record's session open, with ``method`` and ``solver`` replaced when given."""
    spec = rec.meta.get("session_open")
    if rec.meta.get("kind") != "session" or spec is None:
        raise records.RecordError(
            f"this record is of a {rec.meta.get('kind', 'unknown')} run, not of a session: replay re-runs the "
            "session records (\"record\": true at a session's open, record_session in process, or "
            "coopload simulate SCENARIO --session --record)")
    spec = json.loads(spec) if isinstance(spec, str) else json.loads(json.dumps(spec))  # a copy
    if method is not None:
        spec["method"] = method
    if solver is not None:
        spec["solver"] = solver
    return spec


def replay(rec: records.Record | str, method: str | None = None, solver: str | None = None,
           tol: float = TOL) -> Comparison:
    """Re-run the recorded session ``rec`` (a Record or its path); SessionError naming a bad method or
    solver, RecordError for a record that is not a session's."""
    rec = records.read(rec) if isinstance(rec, str) else rec
    spec = open_spec(rec, method, solver)
    session = Session(spec)
    m = max([1] + [len(k.alpha) for k in rec.ticks if isinstance(k.alpha, list)])
    n = len(rec.ticks)
    t, wdiff = np.zeros(n), np.zeros(n)
    a_rec, a_new = np.zeros((n, m)), np.zeros((n, m))
    s_rec, s_new = [], []
    for i, k in enumerate(rec.ticks):
        t[i], a_rec[i] = k.t, _alpha_row(k.alpha, m)
        s_rec.append(k.status)
        try:
            r = session.step(records.session_tick(k), k.skipped)
        except (SessionError, RequestError) as exc:
            s_new.append(f"error: {exc.field}: {exc.message}")
            a_new[i], wdiff[i] = np.nan, np.inf
            continue
        s_new.append(r.status)
        a_new[i] = _alpha_row(r.alpha, m)
        wdiff[i] = max(float(np.abs(a.wrench - w).max()) for a, w in zip(r.arms, k.wrenches))
    differs = (np.array([a != b for a, b in zip(s_rec, s_new)], dtype=bool) | (_alpha_diff(a_rec, a_new) > tol)
               | ~(wdiff <= tol))
    recorded = rec.meta["session_open"]
    recorded = recorded if isinstance(recorded, dict) else json.loads(recorded)
    return Comparison(session.request.method, session.request.solver, recorded.get("method", "qp"),
                      recorded.get("solver", ""), t, a_rec, a_new, wdiff, s_rec, s_new, differs, tol)


def figure(c: Comparison, path: str) -> str:
    """Recorded and replayed alpha over t, and the largest commanded-wrench difference, into ``path``."""
    import matplotlib
    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    fig, (ax1, ax2) = plt.subplots(2, 1, figsize=(8, 5.5), sharex=True)
    for j in range(c.alpha_recorded.shape[1]):
        suffix = f" {j}" if c.alpha_recorded.shape[1] > 1 else ""
        ax1.plot(c.t, c.alpha_recorded[:, j], lw=2.5, alpha=0.5, label=f"recorded ({c.recorded_method}){suffix}")
        ax1.plot(c.t, c.alpha_replayed[:, j], lw=1, ls="--", label=f"replayed ({c.method}, {c.solver}){suffix}")
    for a, label, y, mark in ((c.alpha_recorded, "recorded", -0.06, "x"), (c.alpha_replayed, "replayed", -0.12, "+")):
        none = np.isnan(a).all(axis=1)
        if none.any():  # infeasible (or refused) ticks have no alpha: marked below the axis
            ax1.plot(c.t[none], np.full(none.sum(), y), mark, ms=4, label=f"{label}: no alpha (infeasible)")
    ax1.set_ylabel("alpha")
    ax1.legend(loc="best", fontsize=8)
    ax1.grid(alpha=0.3)
    wd = np.where(np.isfinite(c.wrench_diff), c.wrench_diff, np.nan)
    ax2.plot(c.t, wd, color="C3")
    ax2.set_ylabel("max |F replayed - F recorded|\n[N, N*m]")
    ax2.set_xlabel("t [s]")
    ax2.grid(alpha=0.3)
    if c.first is not None:
        for ax in (ax1, ax2):
            ax.axvline(c.t[c.first], color="k", lw=0.8, ls=":")
    ax1.set_title(f"replay: {int(c.differs.sum())} of {c.ticks} ticks differ" if c.first is not None
                  else f"replay: no difference over {c.ticks} ticks (tol {c.tol:g})")
    fig.tight_layout()
    fig.savefig(path, dpi=110)
    plt.close(fig)
    return path
