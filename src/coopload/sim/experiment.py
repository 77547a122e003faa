"""Run a scenario end to end: every run, metrics.json, results.csv, figures, frames, videos."""

from __future__ import annotations

import csv
import json
import os
import time
from dataclasses import dataclass, replace
from typing import TYPE_CHECKING

import numpy as np

from coopload.sim import plots
from coopload.sim.metrics import reduction, run_metrics
from coopload.sim.scenario import Scenario
from coopload.sim.scenarios import REGISTRY, get
from coopload.sim.scene import SceneError

if TYPE_CHECKING:
    from coopload.sim.video import VideoSettings

CSV_STEP = 10  # results.csv at 100 Hz


class ScenarioError(ValueError):
    """Bad scenario, run or duration (the CLI turns it into exit status 2)."""


def configure(name: str, runs=None, duration=None, robots=None) -> Scenario:
    """Scenario ``name`` with the CLI's options; ``robots``: one library robot per arm (None: its own)."""
    try:
        sc = get(name, robots)
    except KeyError:
        raise ScenarioError(f"unknown scenario {name!r}; available: {', '.join(REGISTRY)}") from None
    except SceneError as exc:
        raise ScenarioError(f"--{exc}") from None
    if runs:
        known = {r.name: r for r in sc.runs}
        bad = [r for r in runs if r not in known]
        if bad:
            raise ScenarioError(f"unknown run {bad[0]!r} for scenario {name!r}; available: {', '.join(known)}")
        sc = replace(sc, runs=[known[r] for r in runs])
    if duration is not None:
        if not np.isfinite(duration) or duration <= sc.push_start + 1.0:
            raise ScenarioError(f"--duration must be a number above {sc.push_start + 1.0:g} s "
                                f"(push starts at {sc.push_start:g} s; the window at {sc.push_start + 1:g} s)")
        sc = replace(sc, duration=float(duration), push_end=min(sc.push_end, float(duration)))
    return sc


def frame_times(sc: Scenario) -> dict:
    """Tick times [s] of the still frames: 2 s before the push and the middle of the push."""
    before = max(sc.push_start - 2.0, 0.0)
    during = min(sc.push_start + 0.5 * (sc.push_end - sc.push_start), sc.duration - 0.01)
    return {"before": round(before, 3), "during": round(during, 3)}


def video_command(sc: Scenario, out: str, runs, duration, solver: str, vs, source: str | None = None) -> str:
    """The ``coopload simulate`` command that makes this scenario's video (``source``: what replaces the
    scenario's name, e.g. a cell's ``--request FILE --push ...``)."""
    cmd = f"MUJOCO_GL=egl coopload simulate {source or sc.name} --out {out}"
    if runs:
        cmd += f" --runs {','.join(runs)}"
    if duration is not None:
        cmd += f" --duration {duration:g}"
    if solver != "daqp":
        cmd += f" --solver {solver}"
    return cmd + f" --no-frames --video --video-speedup {vs.speedup:g} --video-size {vs.size[0]}x{vs.size[1]}"


@dataclass(frozen=True)
class RunOptions:
    """What ``run`` does beside the scenario (``coopload simulate``'s options).

    runs: a subset of the scenario's runs by name (None: all); duration [s] (None: the scenario's);
    solver: the QP backend; frames: the still frames (offscreen); progress: a progress bar;
    figures: also the Fig. 2 montage (frames/fig2.png, .pdf; needs ``frames``); video: a
    ``sim.video.VideoSettings`` for MP4s under ``out/video/`` (coopload/sim/video.py), or None;
    robots: one library robot per arm (None: the scenario's own team); source: see the field.
    """

    runs: tuple[str, ...] | None = None
    duration: float | None = None
    solver: str = "daqp"
    frames: bool = True
    progress: bool = True
    figures: bool = False
    video: VideoSettings | None = None
    robots: tuple[str, ...] | None = None
    source: str | None = None  # the command's words in place of the scenario name (a cell's --request ...)
    record: bool = False  # one MCAP record per run, out/<run>.mcap (coopload/sim/record.py)


class _Video:
    """The MP4s of a run of ``run``: one raw recording per run, composed after the last."""

    def __init__(self, out: str, settings: VideoSettings):
        import resource

        self.settings, self.dir = settings, os.path.join(out, "video")
        os.makedirs(self.dir, exist_ok=True)
        self.child0 = resource.getrusage(resource.RUSAGE_CHILDREN)
        self.recorders, self.raw, self.close_s = [], [], 0.0

    def recorder(self, sim, run_name: str):
        from coopload.sim import video as vid

        path = os.path.join(self.dir, f".{run_name}.raw.mp4")
        try:
            rec = vid.record(sim, path, self.settings)
        except vid.RenderUnavailable as exc:
            raise ScenarioError(f"--video: offscreen rendering is unavailable ({exc}); "
                                "set MUJOCO_GL=egl or osmesa") from None
        self.recorders.append(rec)
        self.raw.append(path)
        return rec

    def metrics(self, sc: Scenario, out: str, results, sim_s: float, command: str) -> dict:
        """Compose the side-by-side video; metrics.json's ``video`` entry."""
        import resource

        from coopload.sim import video as vid

        vs = self.settings
        info = vid.compose(self.dir, sc, results, self.raw, [rec.n for rec in self.recorders], vs,
                           still_t=frame_times(sc)["during"])
        child1 = resource.getrusage(resource.RUSAGE_CHILDREN)
        render_s = sum(rec.render_s for rec in self.recorders)
        wall = render_s + self.close_s + info["compose_s"]
        rel = {k: os.path.relpath(v, out) for k, v in info["files"].items() if isinstance(v, str)}
        rel["runs"] = {k: os.path.relpath(v, out) for k, v in info["files"]["runs"].items()}
        return {
            "command": command,
            "files": rel, "intermediates": "deleted (video/.<run>.raw.mp4, near-lossless)",
            "fps": vs.fps, "speedup": vs.speedup, "camera": vs.camera,
            "panel_size_px": list(vs.size), "side_by_side_size_px": list(info["side_by_side_size_px"]),
            "frames_per_run": info["frames"], "video_duration_s": info["frames"] / vs.fps,
            "overlay": "run name, method, t, alpha, z and pitch error; the push as a red arrow while it acts",
            "render_in_loop_s": render_s, "encoder_wait_s": self.close_s, "compose_s": info["compose_s"],
            "wall_s": wall, "ffmpeg_cpu_s": ((child1.ru_utime + child1.ru_stime)
                                             - (self.child0.ru_utime + self.child0.ru_stime)),
            "simulated_s": sim_s, "wall_s_per_simulated_s": wall / sim_s if sim_s else None,
            "load_average": list(os.getloadavg()),
        }


def run(name: str, out: str, options: RunOptions | None = None) -> dict:
    """Run scenario ``name`` into directory ``out`` with ``options``; returns the metrics dict (also
    written to metrics.json, beside results.csv and the figures)."""
    opts = options or RunOptions()
    return run_scenario(configure(name, opts.runs, opts.duration, opts.robots), out, opts)


def run_scenario(sc: Scenario, out: str, opts: RunOptions) -> dict:
    """``run`` for a configured scenario (``configure``, or coopload.sim.request.scenario: a cell's own)."""
    if opts.figures and not opts.frames:
        raise ScenarioError("--figures needs the frames: drop --no-frames")
    os.makedirs(out, exist_ok=True)
    video = _Video(out, opts.video) if opts.video is not None else None
    bar = _progress_bar(sc) if opts.progress else None
    try:
        sims, results, frames = _simulate(sc, out, opts, video, bar)
    finally:
        if bar is not None:
            bar.close()
    metrics = _metrics(sc, sims, results, opts.solver)
    figs, extra = _figures(sc, sims, results, out, montage=opts.figures and frames)
    metrics.update(extra)
    metrics["figures"] = {k: v for k, v in figs.items() if v is not None}
    if video is not None:
        m = metrics["runs"]
        metrics["video"] = video.metrics(sc, out, results, sum(mm["sim_time_s"] for mm in m.values()),
                                         video_command(sc, out, opts.runs, opts.duration, opts.solver, video.settings,
                                                       opts.source))
        _video_still(sc, results, metrics)
    metrics["generated"] = time.strftime("%Y-%m-%dT%H:%M:%SZ", time.gmtime())
    with open(os.path.join(out, "metrics.json"), "w") as fh:
        json.dump(metrics, fh, indent=2)
    _csv(os.path.join(out, "results.csv"), results, sc.torque_limits)
    return metrics


def _progress_bar(sc: Scenario):
    from tqdm import tqdm
    return tqdm(total=sc.duration * len(sc.runs), unit="sim s", desc=f"{sc.name}",
                bar_format="{l_bar}{bar}| {n:.0f}/{total:.0f} sim s [{elapsed}<{remaining}]")


def _simulate(sc: Scenario, out: str, opts: RunOptions, video: _Video | None, bar) -> tuple[list, list, bool]:
    """Every run of ``sc``: (simulations, results, whether the frames were rendered)."""
    sims, results, frames = [], [], opts.frames
    for spec in sc.runs:
        sim = sc.simulation(spec, solver=opts.solver)
        grab = _frame_grabber(sc, sim, out) if frames else None
        rec = video.recorder(sim, spec.name) if video is not None else None
        if bar is not None:
            bar.set_postfix_str(spec.name)
        log = _record(sim, out, spec.name) if opts.record else None
        try:
            r = sim.execute(progress=bar, render=_render([c for c in (grab, rec) if c is not None]))
        finally:
            if rec is not None:
                video.close_s += rec.close()
            if log is not None:
                r_log = log.close()
        # the loop's time without the rendering done inside it
        in_loop = (grab.render_s if grab is not None else 0.0) + (rec.render_s if rec is not None else 0.0)
        r = replace(r, wall_time_s=r.wall_time_s - in_loop)
        r.render_s = in_loop
        if log is not None:
            r.record = r_log
        if grab is not None:
            frames = _save_frames(grab, r)
        results.append(r)
        sims.append(sim)
    return sims, results, frames


def _record(sim, out: str, run_name: str):
    from coopload.sim import record

    path = os.path.join(out, f"{run_name}.mcap")
    if os.path.exists(path):
        os.remove(path)  # a rerun into the same folder replaces the run's record, as it does the figures
    return record.attach(sim, path)


def _frame_grabber(sc: Scenario, sim, out: str):
    from coopload.sim.render import FrameGrabber
    # the run's own pushes (squeeze's rest run has none)
    return FrameGrabber(sim.scene.model, os.path.join(out, "frames"), sim.run.name, frame_times(sc),
                        push=sim.acting_push)


def _render(callbacks: list):
    """One ``render(t, data)`` for the loop from the frame grabber and the video recorder (None: neither)."""
    if len(callbacks) <= 1:
        return callbacks[0] if callbacks else None

    def render(t, d, cbs=tuple(callbacks)):
        for cb in cbs:
            cb(t, d)
    return render


def _save_frames(grab, r) -> bool:
    """Write the run's still frames (r.frames: name -> path); False when offscreen rendering failed."""
    ok = True
    if grab.error:
        import warnings
        warnings.warn(f"no frames: offscreen rendering failed ({grab.error}); "
                      "set MUJOCO_GL=egl or osmesa", stacklevel=4)  # the caller of run
        ok = False
    dt = r.t[1] - r.t[0]

    def lines(t, r=r, dt=dt):
        from coopload.sim.render import format_alpha
        k = min(int(round(t / dt)), len(r.t) - 1)
        return [r.spec.name, f"t = {t + dt:.2f} s", format_alpha(r.alpha[k])]
    grab.save(lines)
    grab.close()
    r.frames = {os.path.basename(p): p for p in grab.saved}
    return ok


def _metrics(sc: Scenario, sims: list, results: list, solver: str) -> dict:
    """metrics.json's scenario, runs and reductions (figures and video are added by ``run``)."""
    scene = sims[0].scene
    metrics = {"scenario": sc.params(scene.cfg) | {"solver": solver, "runs": [r.name for r in sc.runs],
                                                   "robots": [a.robot for a in scene.arms],
                                                   "bases_m": [a.base.tolist() for a in scene.arms],
                                                   "base_yaws_rad": list(scene.layout.yaws),
                                                   "base_orientations_wxyz": [list(q) for q in scene.layout.quats()],
                                                   "placement": _placement(scene)},
               "runs": {r.spec.name: run_metrics(sc, r, sc.torque_limits) | {"render_in_loop_s": r.render_s}
                        | _record_entry(r) for r in results}}
    if sc.push_at == "link4" and (scene.arms[0].robot != "iiwa14" or sc.pushes):
        metrics["scenario"]["push"]["applied_at"] = f"{scene.model.body(sims[0].push_body).name} (body origin)"
    m = metrics["runs"]
    if "none" in m:
        metrics["reduction_vs_none"] = {
            k: {ax: reduction(m["none"], v, ax) for ax in ("z", "pitch")} for k, v in m.items() if k != "none"}
    return metrics


def _placement(scene) -> str:
    if scene.cfg.q is not None:
        return "the request's (its bases and q)"
    return "the rule of coopload/sim/scene.py" if scene.layout.placed_by_rule else "the paper's"


def _record_entry(r) -> dict:
    """metrics.json's ``record`` of a recorded run: its file (relative to out), ticks, not recorded."""
    rec = getattr(r, "record", None)
    if rec is None:
        return {}
    return {"record": {"file": os.path.basename(rec["path"]), "ticks": rec["ticks"],
                       "not_recorded": rec["not_recorded"], "stopped": rec["stopped"]}}


def _figures(sc: Scenario, sims: list, results: list, out: str, montage: bool) -> tuple[dict, dict]:
    """The figures (name -> {files, caption} or None), written under ``out``, and the scenario's own
    metrics, which come with its own figures (``Scenario.report``; squeeze: slip, cone)."""
    limits = sc.torque_limits
    figs = {"errors": plots.errors(sc, results, os.path.join(out, "errors.png")),
            "alpha": plots.alpha(sc, results, os.path.join(out, "alpha.png")),
            "torques": plots.torques(sc, results, limits, os.path.join(out, "torques.png")),
            "internal": plots.internal(sc, results, os.path.join(out, "internal.png"))}
    extra_metrics, extra_figs = sc.report(sims, results, out)
    figs.update(extra_figs)
    if sc.push_at == "link4":
        figs["observer"] = plots.observer(sc, results, os.path.join(out, "observer.png"))
    if montage:
        fig2 = _montage(sc, results, out)
        if fig2 is not None:
            figs["fig2"] = fig2
    return figs, extra_metrics


def _montage(sc: Scenario, results: list, out: str):
    """The Fig. 2 montage of the runs' still frames (paths relative to ``out``), or None."""
    shots = {f: p for r in results for f, p in r.frames.items()}
    by = {r.spec.name: r for r in results}

    def alpha_at(run, t):
        r = by[run]
        return float(r.alpha[min(int(round(t / (r.t[1] - r.t[0]))), len(r.t) - 1)])
    fig2 = plots.montage(sc, shots, frame_times(sc), alpha_at, os.path.join(out, "frames", "fig2.png"))
    if fig2 is not None:
        fig2["files"] = [os.path.join("frames", f) for f in fig2["files"]]
        fig2["frames"] = [os.path.join("frames", f) for f in fig2["frames"]]
    return fig2


def _video_still(sc: Scenario, results: list, metrics: dict) -> None:
    """metrics.json's ``video_still`` figure: a frame of the side-by-side video, when it was written."""
    v = metrics["video"]
    if "still" not in v["files"]:
        return
    metrics["figures"]["video_still"] = {
        "files": [v["files"]["still"]],
        "caption": (f"{sc.name}: a frame of the side-by-side video ({', '.join(r.spec.name for r in results)}"
                    f") at t = {frame_times(sc)['during']:g} s, {v['speedup']:g}x real time; each panel "
                    "names its run and shows t, alpha and the pose error, the push drawn as a red arrow. "
                    f"Made by: {v['command']}")}


def _csv(path, results, limits):
    lims = [np.asarray(x, float) for x in limits]
    lim = np.concatenate(lims)
    arms = range(1, len(lims) + 1)
    offs = np.cumsum([0] + [len(x) for x in lims])
    comps = ("fx", "fy", "fz", "tx", "ty", "tz")
    with open(path, "w", newline="") as fh:
        w = csv.writer(fh)
        head = ["run", "t_s", "err_x_m", "err_y_m", "err_z_m", "err_roll_rad", "err_pitch_rad", "err_yaw_rad",
                "alpha"] + [f"tau_arm{a}_j{j}_Nm" for a, x in zip(arms, lims) for j in range(1, len(x) + 1)] + \
               [f"max_torque_ratio_arm{a}" for a in arms] + \
               [f"internal_arm{a}_{c}" for a in arms for c in comps] + \
               [f"internal_measured_arm{a}_{c}" for a in arms for c in comps] + \
               [f"f1_ext_used_{c}" for c in comps]
        has_obs = any(r.tau_ext_true is not None for r in results)
        # the observed arm's joints (arm 1's in ``link``)
        n1 = next((r.tau_ext_true.shape[1] for r in results if r.tau_ext_true is not None), len(lims[0]))
        if has_obs:
            head += [f"tau_ext_true_j{j}_Nm" for j in range(1, n1 + 1)] + \
                [f"tau_ext_est_j{j}_Nm" for j in range(1, n1 + 1)]
        w.writerow(head)
        for r in results:
            idx = np.arange(0, len(r.t), CSV_STEP)
            ratio = np.abs(r.torque[idx]) / lim
            k = len(lims)
            cols = [r.t[idx, None], r.error[idx], r.alpha[idx, None], r.torque[idx]] + \
                [ratio[:, a:b].max(1)[:, None] for a, b in zip(offs[:-1], offs[1:])] + \
                [r.internal[idx].reshape(len(idx), 6 * k), r.internal_measured[idx].reshape(len(idx), 6 * k),
                 r.f_ext_used[idx]]
            if has_obs:
                cols += [r.tau_ext_true[idx], r.tau_ext_est[idx]]
            block = np.hstack(cols)
            for row in block:
                w.writerow([r.spec.name] + [f"{v:.6g}" for v in row])
