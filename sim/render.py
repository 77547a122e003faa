"""Offscreen frames of the scene (the paper's Fig. 2). Needs MUJOCO_GL=egl (or osmesa) set
before mujoco is imported; ``coopload simulate`` sets egl unless told otherwise."""

from __future__ import annotations

import os

import mujoco
import numpy as np

FRAME_SIZE = (360, 480)  # height, width [px]


class FrameGrabber:
    """Saves PNGs of the scene at given times from the named cameras, with the push drawn as an arrow.

    ``times``: {label: t [s]}; called once per tick as ``grab(t, data)``.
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
        self.saved = []
        self.error = None  # set when rendering is unavailable (no EGL/OSMesa): frames are skipped

    def __call__(self, t, data):
        label = self.times.get(round(t, 6))
        if label is None or self.error is not None:
            return
        import matplotlib.pyplot as plt

        if self.renderer is None:
            try:
                self.renderer = mujoco.Renderer(self.model, *FRAME_SIZE)
            except Exception as exc:  # no GL context in this environment
                self.error = f"{type(exc).__name__}: {exc}"
                return
        os.makedirs(self.out_dir, exist_ok=True)
        for cam in self.cameras:
            self.renderer.update_scene(data, camera=cam)
            arrow = self.push(data) if self.push is not None else None
            if arrow is not None:
                self._arrow(*arrow)
            path = os.path.join(self.out_dir, f"{self.prefix}_{label}_{cam}.png")
            plt.imsave(path, self.renderer.render())
            self.saved.append(path)

    def _arrow(self, point, force):
        scn = self.renderer.scene
        if scn.ngeom >= scn.maxgeom:
            return
        g = scn.geoms[scn.ngeom]
        mujoco.mjv_initGeom(g, mujoco.mjtGeom.mjGEOM_ARROW, np.zeros(3), np.zeros(3), np.zeros(9),
                            np.array([1.0, 0.1, 0.1, 1.0], dtype=np.float32))
        # the arrow ends at the push point, 0.01 m per N
        tail = np.asarray(point) - 0.01 * np.asarray(force)
        mujoco.mjv_connector(g, mujoco.mjtGeom.mjGEOM_ARROW, 0.012, tail, np.asarray(point, dtype=float))
        scn.ngeom += 1

    def close(self):
        if self.renderer is not None:
            self.renderer.close()
            self.renderer = None
