"""Build and load sim/_kernel.c (ctypes), the compiled per-tick arithmetic.

Compiled once per source version by allocator.native (the system C compiler,
``cc`` or $CC, into the temp directory); when no compiler is there, ``load()`` returns None and
the loop runs the numpy path (sim/hotpath.py), which computes the same numbers
(tests/test_sim_hotpath.py) about 3x slower.
"""

from __future__ import annotations

import ctypes
from importlib import resources

import numpy as np

from allocator.native import compile_c
from allocator.native import disabled as native_disabled

# Buffer layout: name -> length (doubles), in order.
FIELDS = [
    ("qadr1", 1), ("qadr2", 1), ("dadr1", 1), ("dadr2", 1), ("rod_dadr", 1),
    ("t", 1), ("t_move", 1), ("p_start", 3), ("delta", 3), ("mass", 1), ("inertia", 3),
    ("kp_lin", 1), ("kd_lin", 1), ("kp_rot", 3), ("kd_rot", 3), ("null_kp", 1), ("null_kd", 1),
    ("qpost1", 7), ("qpost2", 7), ("tq_bound", 7), ("in_bound", 6),
    ("use_tau_ext", 1), ("f1_in", 6),
    ("obs_on", 1), ("obs_gain", 7), ("dt", 1), ("obs_init", 1), ("obs_r", 7), ("obs_p0", 7),
    ("obs_int", 7), ("obs_beta", 7), ("M1", 49), ("C1", 49), ("g1", 7),
    ("J1", 42), ("J2", 42), ("nle1", 7), ("nle2", 7), ("p1", 3), ("p2", 3), ("site1", 1), ("site2", 1),
    ("err", 6), ("f_o", 6), ("b1", 7), ("b2", 7), ("f1_used", 6), ("f0", 12), ("b2v", 6),
    ("i0o", 12), ("iao", 12), ("tau2_0", 7), ("tau2_a", 7), ("tau1", 7),
    ("A_rows", 38), ("h_rows", 38), ("rec", 46),
]
# Record row written by tick_post: what the loop keeps per tick.
REC = {"ERR": 0, "ALPHA": 6, "TAU": 7, "INT": 21, "F1": 33, "OBS": 39}
REC_LEN = 46

OFFSETS = {}
_o = 0
for _name, _n in FIELDS:
    OFFSETS[_name] = (_o, _n)
    _o += _n
BUFFER_LEN = _o


def _header() -> str:
    lines = [f"#define OFF_{k} {o}" for k, (o, _) in OFFSETS.items()]
    lines += [f"#define REC_{k} {v}" for k, v in REC.items()]
    return "\n".join(lines) + "\n"


_LIB = None
_TRIED = False


def load():
    """The loaded kernel library, or None (no C compiler; the numpy path is used)."""
    global _LIB, _TRIED
    if _TRIED:
        return _LIB
    _TRIED = True
    if native_disabled():
        return None
    try:  # package data: pyproject's [tool.setuptools.package-data] must list sim/_kernel.c for wheels
        src = _header() + (resources.files("sim") / "_kernel.c").read_text()
    except OSError:
        return None
    so = compile_c(src, "kernel")
    if so is None:
        return None
    lib = ctypes.CDLL(so)
    lib.tick_pre.argtypes = [ctypes.c_void_p] * 8
    lib.tick_pre.restype = ctypes.c_int
    lib.tick_post.argtypes = [ctypes.c_void_p, ctypes.c_double, ctypes.c_void_p]
    lib.tick_post.restype = None
    _LIB = lib
    return lib


class KernelBuffer:
    """The kernel's double buffer with named numpy views (``buf.J1`` is 6 x 7, ...)."""

    SHAPES = {"J1": (6, 7), "J2": (6, 7), "M1": (7, 7), "C1": (7, 7)}

    def __init__(self):
        self.data = np.zeros(BUFFER_LEN)
        self.addr = self.data.ctypes.data
        for name, (o, n) in OFFSETS.items():
            v = self.data[o : o + n]
            if name in self.SHAPES:
                v = v.reshape(self.SHAPES[name])
            setattr(self, name, v)

    def set(self, name, value):
        getattr(self, name)[...] = value
