"""Regenerate the committed outputs under docs/sim/ (README figures and metrics).

    MUJOCO_GL=egl .venv/bin/python -m coopload.sim.docs [--out docs/sim] [--no-video] [scenario ...]

Runs each scenario in full (``coopload simulate``), keeps metrics.json and the
figures (PNG and PDF); for ``paper`` also the frames of its Fig. 2 montage
(frames/fig2.png, .pdf) and, from its side-by-side video, the still
(video/still.png) with the command that makes the video (video/README.md).
The other teams (``TEAMS``: the Panda pair in ``paper`` and ``limits``, the K = 3
``plate``) go to their own directories, with the montage but no video.
Drops results.csv (~11 MB a scenario), the MP4s (``coopload simulate --video``
writes them; git ignores them) and the frames the montage does not use.
"""

from __future__ import annotations

import argparse
import json
import os
import shutil

from coopload.sim.experiment import RunOptions, run
from coopload.sim.scenarios import SCENARIOS

VIDEO_SCENARIO = "paper"
# docs/sim/<dir>: (scenario, robots, frames and the Fig. 2 montage) for the other teams; no videos
TEAMS = {"panda": ("paper", ("panda", "panda"), True),
         "panda_limits": ("limits", ("panda", "panda"), False),
         "plate": ("plate", None, True),
         "squeeze": ("squeeze", None, True)}


def _video_readme(out: str, name: str, metrics: dict) -> None:
    v = metrics["video"]
    # the command as a user runs it: into out/, not over docs/
    cmd = v["command"].replace(f"--out {out}", f"--out out/{name}")
    v["command"] = cmd
    still = metrics["figures"]["video_still"]
    still["caption"] = still["caption"].rsplit("Made by: ", 1)[0] + f"Made by: {cmd}"
    with open(os.path.join(out, "metrics.json"), "w") as fh:
        json.dump(metrics, fh, indent=2)
    text = f"""# {name}: video

![still]({os.path.basename(still['files'][0])})

{still['caption']}

```bash
{cmd}
```

writes `out/{name}/{v['files']['side_by_side']}` (the runs side by side, {v['side_by_side_size_px'][0]} x
{v['side_by_side_size_px'][1]} px) and one MP4 per run ({', '.join(f'`{f}`' for f in v['files']['runs'].values())}),
{v['frames_per_run']} frames at {v['fps']} fps, {v['speedup']:g}x real time. The MP4s are not committed.
When this still was made, the video took {v['wall_s']:.0f} s of wall time for {v['simulated_s']:.0f} s simulated
({v['wall_s_per_simulated_s']:.2f} s per simulated second: rendering {v['render_in_loop_s']:.0f} s, compose
and encode {v['compose_s']:.0f} s; ffmpeg {v['ffmpeg_cpu_s']:.0f} s CPU), load average
{', '.join(f'{x:.2f}' for x in v['load_average'])}.
"""
    with open(os.path.join(out, "video", "README.md"), "w") as fh:
        fh.write(text)


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--out", default=os.path.join("docs", "sim"))
    ap.add_argument("--no-video", action="store_true", help=f"skip {VIDEO_SCENARIO}'s video (and its still)")
    ap.add_argument("scenarios", nargs="*", default=list(dict.fromkeys(list(SCENARIOS) + list(TEAMS))),
                    help=f"scenarios, or team directories: {', '.join(TEAMS)}")
    a = ap.parse_args(argv)
    for name in a.scenarios:
        out = os.path.join(a.out, name)
        if os.path.isdir(out):
            shutil.rmtree(out)
        video = None
        if name == VIDEO_SCENARIO and not a.no_video:
            from coopload.sim.video import settings
            video = settings()
        scenario, robots, first = TEAMS.get(name, (name, None, name == VIDEO_SCENARIO))
        metrics = run(scenario, out, RunOptions(frames=first, figures=first, video=video,
                                                robots=tuple(robots) if robots else None))
        os.remove(os.path.join(out, "results.csv"))
        frames = os.path.join(out, "frames")
        if os.path.isdir(frames):
            fig2 = metrics["figures"].get("fig2", {})
            keep = {os.path.basename(f) for f in fig2.get("files", []) + fig2.get("frames", [])}
            for f in os.listdir(frames):
                if f not in keep:
                    os.remove(os.path.join(frames, f))
        vdir = os.path.join(out, "video")
        if os.path.isdir(vdir):
            for f in os.listdir(vdir):
                if f.endswith(".mp4"):
                    os.remove(os.path.join(vdir, f))
            _video_readme(out, name, metrics)
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
