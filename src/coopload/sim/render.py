"""Offscreen frames of the scene (the paper's Fig. 2) and the drawing shared with the videos.

Needs MUJOCO_GL=egl (or osmesa) set before mujoco is imported; ``coopload
simulate`` sets egl unless told otherwise.
"""

from __future__ import annotations

import functools
import os

import mujoco
import numpy as np

FRAME_SIZE = (360, 480)  # height, width [px]
ARROW_M_PER_N = 0.01  # the push arrow's length per newton [m/N]
ARROW_RGBA = (1.0, 0.05, 0.05, 1.0)


class RenderUnavailable(RuntimeError):
    """No offscreen GL context (no EGL/OSMesa, or MUJOCO_GL unset)."""


def make_renderer(model, height: int, width: int, shadowsize: int | None = None) -> mujoco.Renderer:
    """A ``mujoco.Renderer``; ``shadowsize`` [px] replaces the model's shadow map size for this context only
    (the context reads it when it is made; the 4096 default costs most of a frame in software GL)."""
    old = int(model.vis.quality.shadowsize)
    if shadowsize is not None:
        model.vis.quality.shadowsize = int(shadowsize)
    try:
        return mujoco.Renderer(model, height, width)
    except Exception as exc:  # no GL context in this environment
        raise RenderUnavailable(f"{type(exc).__name__}: {exc}") from None
    finally:
        model.vis.quality.shadowsize = old


def add_arrow(scene, point, force, radius: float = 0.012) -> None:
    """The push as an arrow ending at its point of application, ARROW_M_PER_N long per newton."""
    if scene.ngeom >= scene.maxgeom:
        return
    g = scene.geoms[scene.ngeom]
    mujoco.mjv_initGeom(g, mujoco.mjtGeom.mjGEOM_ARROW, np.zeros(3), np.zeros(3), np.zeros(9),
                        np.array(ARROW_RGBA, dtype=np.float32))
    tail = np.asarray(point, dtype=float) - ARROW_M_PER_N * np.asarray(force, dtype=float)
    mujoco.mjv_connector(g, mujoco.mjtGeom.mjGEOM_ARROW, radius, tail, np.asarray(point, dtype=float))
    scene.ngeom += 1


@functools.lru_cache(maxsize=8)
def _font(size: int):
    from matplotlib import font_manager
    from PIL import ImageFont

    # matplotlib ships DejaVu Sans (Greek included): the same font on every machine
    return ImageFont.truetype(font_manager.findfont("DejaVu Sans"), size)


def annotate(img: np.ndarray, lines, size: int | None = None, colors=None) -> np.ndarray:
    """``img`` (H, W, 3 uint8) with ``lines`` of text in its top-left corner on a dark box.

    ``colors``: one RGB tuple per line (white by default). Returns a new array.
    """
    from PIL import Image, ImageDraw

    h = img.shape[0]
    size = size or max(9, h // 22)
    font = _font(size)
    im = Image.fromarray(np.ascontiguousarray(img))
    draw = ImageDraw.Draw(im, "RGBA")
    pad, step = max(2, size // 3), int(size * 1.25)
    width = max((draw.textlength(s, font=font) for s in lines), default=0)
    draw.rectangle([0, 0, int(width) + 2 * pad, len(lines) * step + 2 * pad], fill=(0, 0, 0, 150))
    for i, s in enumerate(lines):
        c = colors[i] if colors is not None else (255, 255, 255)
        draw.text((pad, pad + i * step), s, font=font, fill=tuple(c))
    return np.asarray(im)


def format_alpha(a: float) -> str:
    return "α = –  (infeasible)" if not np.isfinite(a) else f"α = {a:.3f}"


class FrameGrabber:
    """PNGs of the scene at given times from the named cameras, with the push drawn as an arrow.

    ``times``: {label: t [s]}; called once per tick as ``grab(t, data)``. The
    images are kept until ``save(lines)`` writes them with ``lines(t)`` (the
    run's name, t, alpha: known only after the run) in their corner.
    """

    def __init__(self, model, out_dir, prefix, times: dict, cameras=("front", "side"),
                 push=None):
        self.model = model
        self.out_dir = out_dir
        self.prefix = prefix
        self.times = {round(t, 6): label for label, t in times.items()}
        self.cameras = cameras
        self.push = push  # callable(data) -> (point, force) or None
        self.renderer = None
        self.images = []  # (file name, t, image)
        self.saved = []
        self.render_s = 0.0  # time spent rendering inside the loop [s]
        self.error = None  # set when rendering is unavailable (no EGL/OSMesa): frames are skipped

    def __call__(self, t, data):
        label = self.times.get(round(t, 6))
        if label is None or self.error is not None:
            return
        import time

        t0 = time.perf_counter()
        if self.renderer is None:
            try:
                self.renderer = make_renderer(self.model, *FRAME_SIZE)
            except RenderUnavailable as exc:
                self.error = str(exc)
                return
        for cam in self.cameras:
            self.renderer.update_scene(data, camera=cam)
            arrow = self.push(data) if self.push is not None else None
            if arrow is not None:
                add_arrow(self.renderer.scene, *arrow)
            self.images.append((f"{self.prefix}_{label}_{cam}.png", t, self.renderer.render().copy()))
        self.render_s += time.perf_counter() - t0

    def save(self, lines=None) -> list[str]:
        """Write the kept images (``lines(t)``: the text for the frame at tick time t); returns the paths."""
        from PIL import Image

        if self.images:
            os.makedirs(self.out_dir, exist_ok=True)
        for name, t, img in self.images:
            if lines is not None:
                img = annotate(img, lines(t))
            path = os.path.join(self.out_dir, name)
            Image.fromarray(img).save(path, dpi=(150, 150))
            self.saved.append(path)
        self.images = []
        return self.saved

    def close(self):
        if self.renderer is not None:
            self.renderer.close()
            self.renderer = None
