"""Run a scenario end to end: every run, metrics.json, results.csv, figures, frames, videos."""

from __future__ import annotations

import csv
import json
import os
import time
from dataclasses import replace

import numpy as np

from coopload.sim import plots
from coopload.sim.metrics import run_metrics, reduction
from coopload.sim.scenarios import Scenario, get

CSV_STEP = 10  # results.csv at 100 Hz


class ScenarioError(ValueError):
    """Bad scenario, run or duration (the CLI turns it into exit status 2)."""


def configure(name: str, runs=None, duration=None, robots=None) -> Scenario:
    """Scenario ``name`` with the CLI's options; ``robots``: one library robot per arm (None: its own)."""
    from coopload.sim.scene import SceneError
    try:
        sc = get(name, robots)
    except KeyError:
        from coopload.sim.scenarios import SCENARIOS
        raise ScenarioError(f"unknown scenario {name!r}; available: {', '.join(SCENARIOS)}") from None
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


def video_command(sc: Scenario, out: str, runs, duration, solver: str, vs) -> str:
    """The ``coopload simulate`` command that makes this scenario's video."""
    cmd = f"MUJOCO_GL=egl coopload simulate {sc.name} --out {out}"
    if runs:
        cmd += f" --runs {','.join(runs)}"
    if duration is not None:
        cmd += f" --duration {duration:g}"
    if solver != "daqp":
        cmd += f" --solver {solver}"
    return cmd + f" --no-frames --video --video-speedup {vs.speedup:g} --video-size {vs.size[0]}x{vs.size[1]}"


def run(name: str, out: str, runs=None, duration=None, solver: str = "daqp", frames: bool = True,
        progress: bool = True, figures: bool = False, video=None, robots=None) -> dict:
    """Run scenario ``name`` into directory ``out``; returns the metrics dict (also written).

    ``figures``: also the Fig. 2 montage (frames/fig2.png, .pdf; needs ``frames``).
    ``video``: a ``coopload.sim.video.VideoSettings`` for MP4s under ``out/video/`` (see coopload/sim/video.py), or None.
    """
    sc = configure(name, runs, duration, robots)
    if figures and not frames:
        raise ScenarioError("--figures needs the frames: drop --no-frames")
    os.makedirs(out, exist_ok=True)
    vdir = os.path.join(out, "video")
    if video is not None:
        import resource

        from coopload.sim import video as vid
        os.makedirs(vdir, exist_ok=True)
        child0 = resource.getrusage(resource.RUSAGE_CHILDREN)
    results, sims, recorders, raw = [], [], [], []
    bar = None
    if progress:
        from tqdm import tqdm
        bar = tqdm(total=sc.duration * len(sc.runs), unit="sim s", desc=f"{sc.name}",
                   bar_format="{l_bar}{bar}| {n:.0f}/{total:.0f} sim s [{elapsed}<{remaining}]")
    video_close_s = 0.0
    for spec in sc.runs:
        sim = sc.simulation(spec, solver=solver)
        callbacks = []
        grab = rec = None
        if frames:
            from coopload.sim.render import FrameGrabber
            force = np.array(sim.scenario.push_force)  # the run's own (squeeze's rest run has none)

            def push(d, sim=sim, force=force):
                on = sc.push_start <= d.time < sc.push_end and np.any(force)
                return (sim.push_point(d), force) if on else None
            grab = FrameGrabber(sim.scene.model, os.path.join(out, "frames"), spec.name, frame_times(sc),
                                push=push)
            callbacks.append(grab)
        if video is not None:
            path = os.path.join(vdir, f".{spec.name}.raw.mp4")
            try:
                rec = vid.record(sim, path, video)
            except vid.RenderUnavailable as exc:
                if bar is not None:
                    bar.close()
                raise ScenarioError(f"--video: offscreen rendering is unavailable ({exc}); "
                                    "set MUJOCO_GL=egl or osmesa") from None
            callbacks.append(rec)
            recorders.append(rec)
            raw.append(path)
        render = None
        if len(callbacks) == 1:
            render = callbacks[0]
        elif callbacks:
            def render(t, d, cbs=tuple(callbacks)):
                for cb in cbs:
                    cb(t, d)
        if bar is not None:
            bar.set_postfix_str(spec.name)
        try:
            r = sim.execute(progress=bar, render=render)
        finally:
            if rec is not None:
                video_close_s += rec.close()
        # the loop's time without the rendering done inside it
        in_loop = (grab.render_s if grab is not None else 0.0) + (rec.render_s if rec is not None else 0.0)
        r = replace(r, wall_time_s=r.wall_time_s - in_loop)
        r.render_s = in_loop
        if grab is not None:
            if grab.error:
                import warnings
                warnings.warn(f"no frames: offscreen rendering failed ({grab.error}); "
                              "set MUJOCO_GL=egl or osmesa", stacklevel=2)
                frames = False
            dt = r.t[1] - r.t[0]

            def lines(t, r=r, dt=dt):
                from coopload.sim.render import format_alpha
                k = min(int(round(t / dt)), len(r.t) - 1)
                return [r.spec.name, f"t = {t + dt:.2f} s", format_alpha(r.alpha[k])]
            grab.save(lines)
            grab.close()
            r.frames = {os.path.basename(p): p for p in grab.saved}
        results.append(r)
        sims.append(sim)
    if bar is not None:
        bar.close()
    limits = sc.torque_limits
    scene = sims[0].scene
    metrics = {"scenario": sc.params(scene.cfg) | {"solver": solver, "runs": [r.name for r in sc.runs],
                                                   "robots": [a.robot for a in scene.arms],
                                                   "bases_m": [a.base.tolist() for a in scene.arms],
                                                   "base_yaws_rad": list(scene.layout.yaws),
                                                   "placement": ("the rule of coopload/sim/scene.py"
                                                                 if scene.layout.placed_by_rule else "the paper's")},
               "runs": {r.spec.name: run_metrics(sc, r, limits) | {"render_in_loop_s": r.render_s}
                        for r in results}}
    if sc.push_at == "link4" and scene.arms[0].robot != "iiwa14":
        metrics["scenario"]["push"]["applied_at"] = f"{scene.model.body(sims[0].push_body).name} (body origin)"
    m = metrics["runs"]
    if "none" in m:
        metrics["reduction_vs_none"] = {
            k: {ax: reduction(m["none"], v, ax) for ax in ("z", "pitch")} for k, v in m.items() if k != "none"}
    figs = {"errors": plots.errors(sc, results, os.path.join(out, "errors.png")),
            "alpha": plots.alpha(sc, results, os.path.join(out, "alpha.png")),
            "torques": plots.torques(sc, results, limits, os.path.join(out, "torques.png")),
            "internal": plots.internal(sc, results, os.path.join(out, "internal.png"))}
    extra_metrics, extra_figs = sc.report(sims, results, out)  # a scenario's own (squeeze: slip, cone)
    metrics.update(extra_metrics)
    figs.update(extra_figs)
    if sc.push_at == "link4":
        figs["observer"] = plots.observer(sc, results, os.path.join(out, "observer.png"))
    if figures and frames:
        shots = {f: p for r in results for f, p in r.frames.items()}
        by = {r.spec.name: r for r in results}

        def alpha_at(run, t):
            r = by[run]
            return float(r.alpha[min(int(round(t / (r.t[1] - r.t[0]))), len(r.t) - 1)])
        fig2 = plots.montage(sc, shots, frame_times(sc), alpha_at, os.path.join(out, "frames", "fig2.png"))
        if fig2 is not None:
            fig2["files"] = [os.path.join("frames", f) for f in fig2["files"]]
            fig2["frames"] = [os.path.join("frames", f) for f in fig2["frames"]]
            figs["fig2"] = fig2
    metrics["figures"] = {k: v for k, v in figs.items() if v is not None}
    if video is not None:
        info = vid.compose(vdir, sc, results, raw, [rec.n for rec in recorders], video,
                           still_t=frame_times(sc)["during"])
        child1 = resource.getrusage(resource.RUSAGE_CHILDREN)
        render_s = sum(rec.render_s for rec in recorders)
        sim_s = sum(mm["sim_time_s"] for mm in m.values())
        wall = render_s + video_close_s + info["compose_s"]
        rel = {k: os.path.relpath(v, out) for k, v in info["files"].items() if isinstance(v, str)}
        rel["runs"] = {k: os.path.relpath(v, out) for k, v in info["files"]["runs"].items()}
        metrics["video"] = {
            "command": video_command(sc, out, runs, duration, solver, video),
            "files": rel, "intermediates": "deleted (video/.<run>.raw.mp4, near-lossless)",
            "fps": video.fps, "speedup": video.speedup, "camera": video.camera,
            "panel_size_px": list(video.size), "side_by_side_size_px": list(info["side_by_side_size_px"]),
            "frames_per_run": info["frames"], "video_duration_s": info["frames"] / video.fps,
            "overlay": "run name, method, t, alpha, z and pitch error; the push as a red arrow while it acts",
            "render_in_loop_s": render_s, "encoder_wait_s": video_close_s, "compose_s": info["compose_s"],
            "wall_s": wall, "ffmpeg_cpu_s": (child1.ru_utime + child1.ru_stime) - (child0.ru_utime + child0.ru_stime),
            "simulated_s": sim_s, "wall_s_per_simulated_s": wall / sim_s if sim_s else None,
            "load_average": list(os.getloadavg()),
        }
        if "still" in info["files"]:
            metrics["figures"]["video_still"] = {
                "files": [rel["still"]],
                "caption": (f"{sc.name}: a frame of the side-by-side video ({', '.join(r.spec.name for r in results)}"
                            f") at t = {frame_times(sc)['during']:g} s, {video.speedup:g}x real time; each panel "
                            "names its run and shows t, alpha and the pose error, the push drawn as a red arrow. "
                            f"Made by: {metrics['video']['command']}")}
    metrics["generated"] = time.strftime("%Y-%m-%dT%H:%M:%SZ", time.gmtime())
    with open(os.path.join(out, "metrics.json"), "w") as fh:
        json.dump(metrics, fh, indent=2)
    _csv(os.path.join(out, "results.csv"), results, limits)
    return metrics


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
        n1 = len(lims[0])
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
