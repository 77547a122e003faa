"""Regenerate the committed outputs under docs/sim/ (README figures and metrics).

    MUJOCO_GL=egl .venv/bin/python -m sim.docs [--out docs/sim] [scenario ...]

Runs each scenario in full (``coopload simulate``), keeps metrics.json and the
plots, the paper's frames and a Fig. 2 montage (frames/fig2.png); drops
results.csv (~11 MB a scenario; ``coopload simulate`` writes it) and the other
scenarios' frames.
"""

from __future__ import annotations

import argparse
import os
import shutil

from .experiment import run
from .scenarios import SCENARIOS

KEEP_FRAMES = ("none_before_front.png", "none_during_front.png", "qp_during_front.png",
               "none_during_side.png", "qp_during_side.png")


def montage(frames_dir: str, path: str) -> None:
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    panels = [("none_before_front.png", "before the push (t = 33 s)"),
              ("none_during_front.png", "push, no compensation (t = 62.5 s)"),
              ("qp_during_front.png", "push, QP compensation (t = 62.5 s)"),
              ("none_during_side.png", "push, no compensation (side)"),
              ("qp_during_side.png", "push, QP compensation (side)")]
    fig, axs = plt.subplots(2, 3, figsize=(12, 6))
    for ax in axs.ravel():
        ax.axis("off")
    for ax, (f, title) in zip(axs.ravel(), panels):
        ax.imshow(plt.imread(os.path.join(frames_dir, f)))
        ax.set_title(title, fontsize=9)
    axs[1, 2].text(0.0, 0.5, "front view from +y: arm-1 (pushed, red arrow)\non the right, arm-2 on the left.\n"
                   "25 N +z at arm-1's flange.", fontsize=9, va="center")
    fig.tight_layout()
    fig.savefig(path, dpi=70)
    plt.close(fig)


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--out", default=os.path.join("docs", "sim"))
    ap.add_argument("scenarios", nargs="*", default=list(SCENARIOS))
    a = ap.parse_args(argv)
    for name in a.scenarios:
        out = os.path.join(a.out, name)
        if os.path.isdir(out):
            shutil.rmtree(out)
        run(name, out, frames=(name == "paper"))
        os.remove(os.path.join(out, "results.csv"))
        frames = os.path.join(out, "frames")
        if os.path.isdir(frames):
            montage(frames, os.path.join(frames, "fig2.png"))
            for f in os.listdir(frames):
                if f not in KEEP_FRAMES and f != "fig2.png":
                    os.remove(os.path.join(frames, f))
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
