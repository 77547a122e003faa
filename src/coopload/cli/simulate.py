"""``coopload simulate SCENARIO --out DIR``: the MuJoCo validation scenarios."""

from __future__ import annotations

import typer


def register(app: typer.Typer) -> None:
    @app.command()
    def simulate(
        *,
        scenario: str = typer.Argument(..., help="paper | link | limits | fragile | plate | squeeze | ..."),
        out: str = typer.Option(..., "--out", help="Output directory (metrics.json, errors.png, frames/, "
                                "results.csv)."),
        runs: str = typer.Option(None, "--runs", help="Comma-separated subset of the scenario's runs, "
                                 "e.g. none,qp (default: all)."),
        duration: float = typer.Option(None, "--duration", help="Simulated time [s] (default 120; the push "
                                       "ends at min(90, duration))."),
        solver: str = typer.Option("daqp", "--solver", help="QP backend for the qp runs."),
        robots: str = typer.Option(None, "--robots", help="One library robot per arm, comma-separated, e.g. "
                                   "panda,panda or panda,ur5 (bundled or registered; `coopload robots list`). "
                                   "Default: the scenario's own (two iiwa14; plate: three)."),
        frames: bool = typer.Option(True, "--frames/--no-frames", help="Offscreen renders (MUJOCO_GL=egl)."),
        figures: bool = typer.Option(False, "--figures", help="Also the Fig. 2 montage of the frames "
                                     "(frames/fig2.png and .pdf)."),
        video: bool = typer.Option(False, "--video", help="MP4 per run and the runs side by side, under "
                                   "OUT/video/ (offscreen, imageio-ffmpeg's ffmpeg)."),
        video_speedup: float = typer.Option(4.0, "--video-speedup", help="Simulated seconds per video "
                                            "second (1: real time)."),
        video_size: str = typer.Option("480x360", "--video-size", help="One run's panel, WIDTHxHEIGHT px."),
        service: str = typer.Option(None, "--service", help="Observer and allocation on this service, through a "
                                    "streaming session (WebSocket /v1/sessions), e.g. http://127.0.0.1:8000; "
                                    "the in-process Session run too, and their difference (coopload/sim/remote.py)."),
        local_service: bool = typer.Option(False, "--local-service", help="--service on a `coopload serve` "
                                           "started on a free loopback port."),
        session: bool = typer.Option(False, "--session", help="Observer and allocation in an in-process "
                                     "Session (what --service is compared with)."),
        record: bool = typer.Option(False, "--record", help="One MCAP record per run, OUT/<run>.mcap (ROS 2 "
                                    "message schemas; docs/ros2.md); with --service the service records each "
                                    "session under its data dir and the runs say where."),
    ):
        """Run a validation scenario in MuJoCo (by default two iiwa14 arms holding a rod, 1 kHz)."""
        import os

        # offscreen rendering: MuJoCo reads MUJOCO_GL when it is first imported
        os.environ.setdefault("MUJOCO_GL", "egl")
        from coopload.core.solvers import SOLVER_NAMES

        from coopload.sim.experiment import RunOptions, ScenarioError, run
        if solver not in SOLVER_NAMES:
            _fail(f"--solver: unknown solver {solver!r}; available: {', '.join(SOLVER_NAMES)}")
        run_list = tuple(r.strip() for r in runs.split(",") if r.strip()) if runs else None
        team = _team(robots)
        if service or local_service or session:  # issue 11: through a streaming session
            from coopload.sim.remote import cli_run
            raise typer.Exit(cli_run(scenario, out, run_list, duration, solver, service, local_service, team,
                                     record=record))
        vs = _video_settings(video_speedup, video_size) if video else None
        try:
            metrics = run(scenario, out, RunOptions(runs=run_list, duration=duration, solver=solver, frames=frames,
                                                    figures=figures, video=vs, robots=team, record=record))
        except ScenarioError as exc:
            _fail(str(exc))
        except OSError as exc:
            _fail(f"--out: {out}: {exc.strerror or exc}")
        _report(out, metrics)


def _fail(message: str):
    typer.echo(f"error: {message}", err=True)
    raise typer.Exit(2)


def _team(robots: str | None) -> tuple[str, ...] | None:
    """--robots as one name per arm (None: the scenario's own team)."""
    if robots is None:
        return None
    team = tuple(r.strip() for r in robots.split(","))
    if not all(team):
        _fail("--robots: give one robot name per arm, comma-separated (e.g. panda,panda)")
    return team


def _video_settings(speedup: float, size: str):
    from coopload.sim.video import settings
    try:
        return settings(speedup, size)
    except ValueError as exc:
        _fail(str(exc))


def _report(out: str, metrics: dict) -> None:
    """One line per run, the files written, and the video's."""
    for name, m in metrics["runs"].items():
        e = m["max_abs_error"]
        ratio = max(m["max_torque_ratio"].values())
        typer.echo(f"{name:9s} max|err| z {e['z']:.3e} m  pitch {e['pitch']:.3e} rad  "
                   f"alpha {m['alpha']['mean']:.3f}  max tau ratio {ratio:.3f}  "
                   f"{m['real_time_factor']:.1f}x real time")
    typer.echo(f"wrote {out}/metrics.json, results.csv, figures: "
               + ", ".join(f for v in metrics["figures"].values() for f in v["files"]))
    recs = {name: m["record"] for name, m in metrics["runs"].items() if "record" in m}
    if recs:
        typer.echo("records: " + ", ".join(f"{out}/{r['file']} ({r['ticks']} ticks"
                                           + (f", {r['not_recorded']} not recorded: {r['stopped']}" if r["not_recorded"]
                                              else "") + ")" for r in recs.values()))
    if "video" in metrics:
        v = metrics["video"]
        typer.echo(f"video: {out}/{v['files']['side_by_side']} ({v['frames_per_run']} frames, "
                   f"{v['speedup']:g}x real time), per run: {', '.join(v['files']['runs'].values())}; "
                   f"{v['wall_s']:.1f} s wall, {v['wall_s_per_simulated_s']:.2f} s per simulated s")
