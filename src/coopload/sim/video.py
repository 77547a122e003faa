"""MP4 videos of a scenario's runs (``coopload simulate ... --video``).

Two passes, so that memory stays small and every frame can carry the run's
alpha (known only after the run):

1. while each run executes, ``RunRecorder`` renders the "front" camera (the push
   drawn as an arrow) every ``speedup / fps`` simulated seconds and streams the
   frames to an intermediate ``video/.<run>.raw.mp4`` (near-lossless);
2. ``compose`` reads the runs' intermediates back in step, writes the run's
   name, t, alpha and pose error on every frame, and encodes ``video/<run>.mp4``
   per run and ``video/<scenario>.mp4`` with the runs side by side, plus a still
   (``video/still.png``, mid-push); the intermediates are then deleted.

The encoder is imageio-ffmpeg's own ffmpeg binary (libx264, yuv420p). Nothing
is written outside the output directory.
"""

from __future__ import annotations

import math
import os
import time
from dataclasses import dataclass

import numpy as np

from coopload.sim.render import RenderUnavailable, add_arrow, annotate, format_alpha, make_renderer

FPS = 30  # video frames per second
RAW_QUALITY = 9  # imageio-ffmpeg quality 9: x264 crf 5 (near-lossless intermediate)
QUALITY = 7  # crf 15
SHADOW_PX = 1024  # shadow map for the video's context
MAX_SIZE = (640, 480)  # the scene's offscreen buffer (coopload/sim/scene.py: visual.global offwidth/offheight)


@dataclass(frozen=True)
class VideoSettings:
    """``speedup``: simulated seconds per video second (1: real time); ``size``: one panel, (width, height) px."""

    speedup: float = 4.0
    size: tuple = (480, 360)
    fps: int = FPS
    camera: str = "front"


def parse_size(text: str) -> tuple[int, int]:
    """'480x360' -> (480, 360); ValueError naming --video-size otherwise."""
    try:
        w, h = (int(v) for v in str(text).lower().split("x"))
    except ValueError:
        raise ValueError(f"--video-size: {text!r} is not WIDTHxHEIGHT in pixels, e.g. 480x360") from None
    if not (16 <= w <= MAX_SIZE[0] and 16 <= h <= MAX_SIZE[1]) or w % 2 or h % 2:
        raise ValueError(f"--video-size: {w}x{h}: width and height must be even, 16-{MAX_SIZE[0]} x "
                         f"16-{MAX_SIZE[1]} px (the scene's offscreen buffer)")
    return w, h


def settings(speedup: float = 4.0, size="480x360") -> VideoSettings:
    if not (isinstance(speedup, (int, float)) and math.isfinite(speedup) and 0.01 <= speedup <= 1000):
        raise ValueError(f"--video-speedup: {speedup!r}: must be a number from 0.01 to 1000 "
                         "(simulated seconds per video second; 1 is real time)")
    try:
        import imageio_ffmpeg  # noqa: F401
    except ImportError:
        raise ValueError("--video needs imageio-ffmpeg (its own ffmpeg binary): pip install 'coopload[sim]'") \
            from None
    return VideoSettings(speedup=float(speedup), size=parse_size(size) if isinstance(size, str) else tuple(size))


def frame_ticks(duration: float, dt: float, vs: VideoSettings) -> np.ndarray:
    """Tick index of each video frame: frame i shows the state after tick round(i * speedup / (fps dt))."""
    n_ticks = int(round(duration / dt))
    n = int(math.floor(duration * vs.fps / vs.speedup + 1e-9))
    ticks = np.rint(np.arange(n) * vs.speedup / (vs.fps * dt)).astype(int)
    return ticks[ticks < n_ticks]


def _writer(path, size, fps, quality):
    import imageio_ffmpeg

    w = imageio_ffmpeg.write_frames(path, size, fps=fps, quality=quality, macro_block_size=2,
                                    ffmpeg_log_level="error")
    w.send(None)  # starts ffmpeg
    return w


class RunRecorder:
    """Called once per tick as ``rec(t, data)``; renders and streams the frames of ``frame_ticks``.

    Raises ``RenderUnavailable`` when made if there is no offscreen GL context.
    """

    def __init__(self, model, path: str, dt: float, duration: float, vs: VideoSettings, push=None):
        self.path, self.dt, self.vs, self.push = path, dt, vs, push
        self.ticks = frame_ticks(duration, dt, vs)
        w, h = vs.size
        self.renderer = make_renderer(model, h, w, shadowsize=SHADOW_PX)
        self.writer = _writer(path, (w, h), vs.fps, RAW_QUALITY)
        self.n = 0
        self.render_s = 0.0  # rendering + handing the frame to ffmpeg, inside the loop [s]
        self._next_t = self._t_of(0)

    def _t_of(self, i):
        return (self.ticks[i] - 0.5) * self.dt if i < len(self.ticks) else math.inf

    def __call__(self, t, data):
        if t < self._next_t:
            return
        t0 = time.perf_counter()
        r = self.renderer
        r.update_scene(data, camera=self.vs.camera)
        arrow = self.push(data) if self.push is not None else None
        if arrow is not None:
            add_arrow(r.scene, *arrow)
        self.writer.send(r.render())
        self.n += 1
        self._next_t = self._t_of(self.n)
        self.render_s += time.perf_counter() - t0

    def close(self) -> float:
        """Finish the intermediate file; returns the seconds spent waiting for ffmpeg."""
        t0 = time.perf_counter()
        if self.writer is not None:
            self.writer.close()
            self.writer = None
        if self.renderer is not None:
            self.renderer.close()
            self.renderer = None
        return time.perf_counter() - t0


def _panel_lines(name, method, t, a, err, pushing, push_text):
    lines = [f"{name}  ({method})", f"t = {t:6.2f} s", format_alpha(a),
             f"z err {err[2]:+.2e} m  pitch err {err[4]:+.2e} rad"]
    colors = [(255, 255, 255)] * 4
    if pushing:
        lines.append(push_text)
        colors.append((255, 90, 90))
    return lines, colors


def compose(out_dir: str, sc, results, raw_paths, counts, vs: VideoSettings, still_t: float | None = None) -> dict:
    """Second pass (see the module's docstring): ``counts``, the frames each intermediate holds (the
    recorders' ``n``); returns the files written and the time it took."""
    import imageio_ffmpeg
    from PIL import Image

    t0 = time.perf_counter()
    w, h = vs.size
    dt = float(results[0].t[1] - results[0].t[0])
    ticks = frame_ticks(sc.duration, dt, vs)
    n = min(len(ticks), *counts)
    readers = []
    for p in raw_paths:
        rd = imageio_ffmpeg.read_frames(p)
        meta = next(rd)
        if tuple(meta["size"]) != (w, h):
            raise RuntimeError(f"{p}: size {meta['size']}, expected {(w, h)}")
        readers.append(rd)
    head_h = max(16, h // 14)
    head_h += head_h % 2  # yuv420p: even sizes
    side_size = (w * len(results), h + head_h)
    files = {"runs": {}, "side_by_side": os.path.join(out_dir, f"{sc.name}.mp4")}
    writers = []
    for r in results:
        p = os.path.join(out_dir, f"{r.spec.name}.mp4")
        files["runs"][r.spec.name] = p
        writers.append(_writer(p, (w, h), vs.fps, QUALITY))
    side = _writer(files["side_by_side"], side_size, vs.fps, QUALITY)
    f = sc.push_force
    push_text = f"push {np.linalg.norm(f):g} N on arm1 ({'elbow' if sc.push_at == 'link4' else 'flange'})"
    title = (f"{sc.name}: {', '.join(r.spec.name for r in results)}  |  {vs.speedup:g}x real time  |  "
             f"push t = {sc.push_start:g}-{sc.push_end:g} s (red arrow)")
    header = np.zeros((head_h, side_size[0], 3), np.uint8)
    header = annotate(header, [title], size=max(9, int(head_h * 0.6)))
    still_i = None if still_t is None else int(np.argmin(np.abs((ticks[:n] + 1) * dt - still_t)))
    try:
        for i in range(n):
            k = int(ticks[i])
            t = (k + 1) * dt  # the state after tick k
            pushing = sc.push_start <= t < sc.push_end
            panels = []
            for r, rd, wr in zip(results, readers, writers):
                img = np.frombuffer(next(rd), np.uint8).reshape(h, w, 3)
                method = "QP" if r.spec.method == "qp" else f"analytic, α fixed {r.spec.alpha:g}"
                lines, colors = _panel_lines(r.spec.name, method, t, r.alpha[k], r.error[k], pushing, push_text)
                img = annotate(img, lines, colors=colors)
                wr.send(img)
                panels.append(img)
            frame = np.vstack([header, np.hstack(panels)])
            side.send(frame)
            if i == still_i:
                files["still"] = os.path.join(out_dir, "still.png")
                Image.fromarray(frame).save(files["still"], dpi=(150, 150))
    finally:
        for g in readers:
            g.close()
        for wr in writers:
            wr.close()
        side.close()
    for p in raw_paths:
        os.remove(p)
    return {"files": files, "frames": n, "compose_s": time.perf_counter() - t0, "side_by_side_size_px": side_size}


def record(sim, path: str, vs: VideoSettings):
    """A ``RunRecorder`` for ``sim`` (a ``Simulation``) with its push drawn while it acts."""
    sc = sim.scenario
    return RunRecorder(sim.scene.model, path, sim.scene.model.opt.timestep, sc.duration, vs, push=sim.acting_push)


__all__ = ["FPS", "RenderUnavailable", "RunRecorder", "VideoSettings", "compose", "frame_ticks", "record",
           "settings"]
