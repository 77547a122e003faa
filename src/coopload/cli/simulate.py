"""``coopload simulate SCENARIO --out DIR``: the MuJoCo validation scenarios; ``coopload simulate --request
FILE --push ARM:fx,fy,fz[@t0-t1[~ramp]][:link=NAME] --out DIR``: a lab's own cell (coopload/sim/request.py)."""

from __future__ import annotations

import typer


def register(app: typer.Typer) -> None:
    @app.command()
    def simulate(
        *,
        scenario: str = typer.Argument(None, help="paper | link | limits | fragile | plate | squeeze | ... "
                                       "(or --request FILE)."),
        out: str = typer.Option(..., "--out", help="Output directory (metrics.json, errors.png, frames/, "
                                "results.csv)."),
        runs: str = typer.Option(None, "--runs", help="Comma-separated subset of the scenario's runs, "
                                 "e.g. none,qp (default: all)."),
        duration: float = typer.Option(None, "--duration", help="Simulated time [s] (default 120; the push "
                                       "ends at min(90, duration)). With --request: default settling + the last "
                                       "push's end + 1 s; pushes are cut at it."),
        request: str = typer.Option(None, "--request", help="Simulate this allocation request's own cell (JSON, "
                                    "as `coopload place` prints it; arms without q are placed first): its "
                                    "robots, bases, q, object (mass, inertia, shape) and torque limits."),
        push: list[str] = typer.Option(None, "--push", help="With --request, several allowed: "
                                       "ARM:fx,fy,fz[@t0-t1[~ramp]][:link=NAME], N world axes, s after "
                                       "settling (default arm1:0,0,10@2-5); ~ramp: linear rise and fall [s]; "
                                       ":link=NAME: on that link, observed (else at the flange, told)."),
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

        from coopload.sim.experiment import RunOptions, ScenarioError, run, run_scenario
        if solver not in SOLVER_NAMES:
            _fail(f"--solver: unknown solver {solver!r}; available: {', '.join(SOLVER_NAMES)}")
        run_list = tuple(r.strip() for r in runs.split(",") if r.strip()) if runs else None
        if (scenario is None) == (request is None):
            _fail("scenario: give a scenario name or --request FILE (one of the two)")
        if request is not None:
            if robots or service or local_service or session:
                _fail("--request: the cell's robots come from the request; --robots, --service, --local-service "
                      "and --session take a canned scenario")
            sc = _request_scenario(request, push, run_list, duration)
        elif push:
            _fail("--push: only with --request FILE (a canned scenario has its own push)")
        team = _team(robots)
        if service or local_service or session:  # issue 11: through a streaming session
            from coopload.sim.remote import cli_run
            raise typer.Exit(cli_run(scenario, out, run_list, duration, solver, service, local_service, team,
                                     record=record))
        vs = _video_settings(video_speedup, video_size) if video else None
        opts = RunOptions(runs=run_list, duration=duration, solver=solver, frames=frames, figures=figures, video=vs,
                          robots=team, source=None if request is None else _request_words(request, sc), record=record)
        try:
            metrics = run(scenario, out, opts) if request is None else run_scenario(sc, out, opts)
        except ScenarioError as exc:
            _fail(str(exc))
        except OSError as exc:
            _fail(f"--out: {out}: {exc.strerror or exc}")
        _report(out, metrics)


def _fail(message: str):
    typer.echo(f"error: {message}", err=True)
    raise typer.Exit(2)


def _request_scenario(path: str, pushes, runs, duration):
    """The cell of the request in ``path`` as a scenario (coopload/sim/request.py), arms without q placed
    first (coopload place's IK); ``error: <field>: ...``, exit 2, for a bad file, field or push."""
    import re
    from pathlib import Path

    from coopload.cli.input import fail, read_json, validated
    from coopload.errors import RequestError
    from coopload.service.schemas.allocation import AllocationRequest
    from coopload.sim.request import RequestSceneError, scenario

    data = read_json(path)
    if not isinstance(data, dict):
        fail("(request)", "one allocation request (a JSON object) expected")
    arms = data.get("arms")
    unplaced = [isinstance(a, dict) and "q" not in a for a in arms] if isinstance(arms, list) else []
    if any(unplaced):
        if not all(unplaced):
            fail("arms", "give q for every arm, or for none (simulate then places them as coopload place does)")
        from coopload.service.placement import placed
        from coopload.service.schemas.placement import PlacementRequest
        validated(PlacementRequest, data)
        try:
            data = placed(data)
        except RequestError as exc:
            fail(exc.field, exc.message)
    req = validated(AllocationRequest, data)
    stem = Path(path).stem if path != "-" else "request"
    name = stem if re.fullmatch(r"[A-Za-z0-9_.-]{1,64}", stem) else "request"
    try:
        return scenario(req, list(pushes or []), runs, duration, name=name)
    except RequestSceneError as exc:
        fail(exc.field, exc.message)


def _request_words(path: str, sc) -> str:
    from coopload.sim.request import command
    return command(path, sc)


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
