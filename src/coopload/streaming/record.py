"""Records of streaming sessions and simulation runs: MCAP files with ROS 2 message schemas.

A record holds, per tick (every message of tick k carries MCAP sequence number k):

| topic | schema | fields |
|---|---|---|
| ``/coopload/<arm>/joint_states`` | ``sensor_msgs/msg/JointState`` | position q, velocity dq, effort tau (measured) |
| ``/coopload/<arm>/joint_command`` | ``sensor_msgs/msg/JointState`` | effort: the torque to command, J^T F + b |
| ``/coopload/<arm>/wrench`` | ``geometry_msgs/msg/WrenchStamped`` | F_i to command (world axes, at the grasp point) |
| ``/coopload/<arm>/external_wrench`` | ``geometry_msgs/msg/WrenchStamped`` | F_i^ext, the estimated disturbance |
| ``/coopload/<arm>/wrist_wrench`` | ``geometry_msgs/msg/WrenchStamped`` | the measured wrist wrench (ticks that gave one) |
| ``/coopload/object/wrench`` | ``geometry_msgs/msg/WrenchStamped`` | G (F + F^ext) at the COM |
| ``/coopload/object/desired_wrench`` | ``geometry_msgs/msg/WrenchStamped`` | F_o^d, the tick's |
| ``/coopload/object/pose`` | ``geometry_msgs/msg/PoseStamped`` | the tick's object position and orientation |
| ``/coopload/allocation`` | ``coopload_msgs/msg/Allocation`` | seq, t, status, alpha, binding limits, warnings |

Wrenches have ``frame_id`` "world" (world axes); stamps are the tick's ``t``. The metadata record
``coopload`` holds the kind ("session" or "simulation"), the arms (name, topic name, joint names)
and, for a session, its open (``session_open``, JSON): what ``replay`` re-runs. The closing
metadata ``coopload.summary`` says how many ticks were recorded and how many were not (the size
limit, ``COOPLOAD_RECORD_MAX_MB``, or a writer that fell behind).

The step only queues its tick's arrays (``Recorder.record``); a background thread encodes them
(CDR, written here for these fixed messages: mcap-ros2's generic encoder costs ~60 us a message)
and writes the file (mcap, zstd chunks). ``read`` gives a record back as numpy arrays.
"""

from __future__ import annotations

import atexit
import json
import math
import os
import queue
import re
import struct
import threading
import time
import weakref
from dataclasses import dataclass, field

import numpy as np

from coopload import settings

# ROS 2 message definitions in the concatenated form rosbag2 writes ("ros2msg" schema encoding)
_SEP = "\n" + "=" * 80 + "\n"
_HEADER = "MSG: std_msgs/Header\nbuiltin_interfaces/Time stamp\nstring frame_id"
_TIME = "MSG: builtin_interfaces/Time\nint32 sec\nuint32 nanosec"
_VECTOR3 = "MSG: geometry_msgs/Vector3\nfloat64 x\nfloat64 y\nfloat64 z"
JOINT_STATE, WRENCH_STAMPED = "sensor_msgs/msg/JointState", "geometry_msgs/msg/WrenchStamped"
POSE_STAMPED, ALLOCATION = "geometry_msgs/msg/PoseStamped", "coopload_msgs/msg/Allocation"
ALLOCATION_MSG = """# One tick's allocation: a coopload session's answer (docs/ros2.md)
std_msgs/Header header
uint64 seq                 # the tick's seq
float64 t                  # the tick's t [s], as the tick gave it
string status              # optimal, alpha_reduced, infeasible, ...
float64[] alpha            # one entry (alpha_mode scalar), six (per_axis), none (infeasible)
string[] binding_limits    # the limits at their bound (optimal) or in conflict (infeasible)
string[] warnings
float64 compute_us         # the step's time [us]
uint32 skipped             # ticks the transport replaced by this one"""
SCHEMAS = {
    JOINT_STATE: _SEP.join(["std_msgs/Header header\nstring[] name\nfloat64[] position\nfloat64[] velocity\n"
                            "float64[] effort", _HEADER, _TIME]),
    WRENCH_STAMPED: _SEP.join(["std_msgs/Header header\ngeometry_msgs/Wrench wrench", _HEADER, _TIME,
                               "MSG: geometry_msgs/Wrench\ngeometry_msgs/Vector3 force\ngeometry_msgs/Vector3 torque",
                               _VECTOR3]),
    POSE_STAMPED: _SEP.join(["std_msgs/Header header\ngeometry_msgs/Pose pose", _HEADER, _TIME,
                             "MSG: geometry_msgs/Pose\ngeometry_msgs/Point position\ngeometry_msgs/Quaternion "
                             "orientation", "MSG: geometry_msgs/Point\nfloat64 x\nfloat64 y\nfloat64 z",
                             "MSG: geometry_msgs/Quaternion\nfloat64 x 0\nfloat64 y 0\nfloat64 z 0\nfloat64 w 1"]),
    ALLOCATION: _SEP.join([ALLOCATION_MSG, _HEADER, _TIME]),
}
WORLD = "world"
MAX_PENDING = 20000  # ticks queued for the writer; more are counted as not recorded (the step never waits)
MB = 1 << 20
YIELD_S = 20e-6  # the writer's pause after each tick [s]


class RecordError(ValueError):
    """A file that is not a coopload record, or a record that cannot be replayed: one line saying why."""


# -- CDR (little endian, XCDR1): alignment counts from after the 4-byte encapsulation header --------

class _Cdr:
    __slots__ = ("b",)

    def __init__(self):
        self.b = bytearray(b"\x00\x01\x00\x00")

    def _align(self, n: int) -> None:
        pad = -(len(self.b) - 4) % n
        if pad:
            self.b += b"\x00" * pad

    def stamp(self, t: float, frame: bytes) -> None:
        sec = math.floor(t)
        self.b += struct.pack("<iI", sec, min(int(round((t - sec) * 1e9)), 999_999_999))
        self.string(frame)

    def string(self, s: bytes) -> None:
        self._align(4)
        self.b += struct.pack("<I", len(s) + 1) + s + b"\x00"

    def strings(self, items) -> None:
        self._align(4)
        self.b += struct.pack("<I", len(items))
        for s in items:
            self.string(s.encode())

    def doubles(self, v) -> int:  # a float64[] sequence; returns where its numbers start
        v = np.ascontiguousarray(v, dtype="<f8")
        self._align(4)
        self.b += struct.pack("<I", v.size)
        if v.size:
            self._align(8)
        at = len(self.b)
        self.b += v.tobytes()
        return at

    def fixed(self, v) -> int:  # float64 fields in a row; returns where they start
        self._align(8)
        at = len(self.b)
        self.b += np.ascontiguousarray(v, dtype="<f8").tobytes()
        return at

    def u64(self, x: int) -> None:
        self._align(8)
        self.b += struct.pack("<Q", x)

    def u32(self, x: int) -> None:
        self._align(4)
        self.b += struct.pack("<I", x)


class _Layout:
    """A message whose layout is fixed per topic (names, lengths, frame): its bytes with zeros, and where
    the stamp and each float64 block go, so a tick's message is a join of slices (the writer's hot path)."""

    def __init__(self, c: _Cdr, blocks: list[tuple[int, int]]):
        b = bytes(c.b)
        self.head, self.gaps, self.sizes = b[:4], [], [n for _, n in blocks]
        at = 12  # after the stamp
        for start, n in blocks:
            self.gaps.append(b[at:start])
            at = start + 8 * n
        self.tail = b[at:]

    def __call__(self, t: float, *arrays) -> bytes:
        sec = math.floor(t)
        parts = [self.head, struct.pack("<iI", sec, min(int(round((t - sec) * 1e9)), 999_999_999))]
        for gap, n, a in zip(self.gaps, self.sizes, arrays):
            a = np.ascontiguousarray(a, dtype="<f8")
            if a.size != n:
                raise ValueError(f"{a.size} numbers where the record's layout has {n}")
            parts += [gap, a.tobytes()]
        parts.append(self.tail)
        return b"".join(parts)


def joint_state_layout(names, with_state: bool = True) -> _Layout:
    """JointState with these joint names: position, velocity, effort (``with_state`` False: effort only)."""
    n = len(names)
    c = _Cdr()
    c.stamp(0.0, b"")
    c.strings(names)
    blocks = [(c.doubles(np.zeros(n if with_state else 0)), n if with_state else 0) for _ in range(2)]
    blocks.append((c.doubles(np.zeros(n)), n))
    return _Layout(c, [b for b in blocks if b[1]])


def _stamped_layout(n: int, frame: bytes) -> _Layout:
    c = _Cdr()
    c.stamp(0.0, frame)
    return _Layout(c, [(c.fixed(np.zeros(n)), n)])


WRENCH_LAYOUT = _stamped_layout(6, WORLD.encode())  # WrenchStamped: force x y z, torque x y z
POSE_LAYOUT = _stamped_layout(7, WORLD.encode())  # PoseStamped: position x y z, orientation x y z w


def wrench_stamped(t: float, w) -> bytes:
    return WRENCH_LAYOUT(t, w)


def pose_stamped(t: float, position, quat_wxyz) -> bytes:
    w, x, y, z = quat_wxyz
    return POSE_LAYOUT(t, [*position, x, y, z, w])


def allocation(seq: int, t: float, status: str, alpha, binding, warnings, compute_us: float, skipped: int) -> bytes:
    c = _Cdr()
    c.stamp(t, WORLD.encode())
    c.u64(seq)
    c.fixed([t])
    c.string(status.encode())
    c.doubles([] if alpha is None else np.atleast_1d(np.asarray(alpha, dtype=float)))
    c.strings(list(binding))
    c.strings(list(warnings))
    c.fixed([compute_us])
    c.u32(skipped)
    return bytes(c.b)


class _Read:
    """The reading side of ``_Cdr`` (these messages only; mcap-ros2's generic decoder reads them too, slower)."""

    __slots__ = ("b", "o")

    def __init__(self, data: bytes):
        if data[:4] != b"\x00\x01\x00\x00":
            raise RecordError("a message that is not little-endian CDR")
        self.b, self.o = memoryview(data), 4

    def _align(self, n: int) -> None:
        self.o += -(self.o - 4) % n

    def u32(self) -> int:
        self._align(4)
        (x,) = struct.unpack_from("<I", self.b, self.o)
        self.o += 4
        return x

    def u64(self) -> int:
        self._align(8)
        (x,) = struct.unpack_from("<Q", self.b, self.o)
        self.o += 8
        return x

    def string(self) -> str:
        n = self.u32()
        s = bytes(self.b[self.o: self.o + n - 1]).decode()
        self.o += n
        return s

    def strings(self) -> list[str]:
        return [self.string() for _ in range(self.u32())]

    def fixed(self, n: int) -> np.ndarray:
        self._align(8)
        v = np.frombuffer(self.b, dtype="<f8", count=n, offset=self.o).astype(float)
        self.o += 8 * n
        return v

    def doubles(self) -> np.ndarray:
        n = self.u32()
        return self.fixed(n) if n else np.zeros(0)

    def stamp(self) -> str:
        self.o += 8
        return self.string()


def read_joint_state(data: bytes) -> tuple[list[str], np.ndarray, np.ndarray, np.ndarray]:
    r = _Read(data)
    r.stamp()
    names = r.strings()
    return names, r.doubles(), r.doubles(), r.doubles()


def read_wrench(data: bytes) -> np.ndarray:
    r = _Read(data)
    r.stamp()
    return r.fixed(6)


def read_pose(data: bytes) -> tuple[np.ndarray, list]:
    r = _Read(data)
    r.stamp()
    p = r.fixed(7)
    return p[:3], [float(p[6]), float(p[3]), float(p[4]), float(p[5])]  # w, x, y, z


def read_allocation(data: bytes) -> dict:
    r = _Read(data)
    r.stamp()
    seq = r.u64()
    t = float(r.fixed(1)[0])
    status = r.string()
    alpha = r.doubles().tolist()
    binding, warnings = r.strings(), r.strings()
    compute_us = float(r.fixed(1)[0])
    return {"seq": seq, "t": t, "status": status, "alpha": None if not alpha else alpha[0] if len(alpha) == 1
            else alpha, "binding": binding, "warnings": warnings, "compute_us": compute_us, "skipped": r.u32()}


# -- writing ----------------------------------------------------------------------------------

@dataclass
class Tick:
    """One tick as a record holds it. Per arm: ``joints`` (3, n) rows q, dq, tau; ``wrists`` the
    measured wrist wrench or None; ``wrenches``, ``external`` (6,) each; ``torques`` (n,)."""

    seq: int
    t: float
    joints: list
    wrists: list
    torques: list
    wrenches: list
    external: list
    desired: np.ndarray
    position: np.ndarray
    quat: list  # w, x, y, z (unit)
    object_wrench: np.ndarray
    status: str
    alpha: float | list | None
    binding: list
    warnings: list = field(default_factory=list)
    compute_us: float = 0.0
    skipped: int = 0


def topic_names(names: list[str]) -> list[str]:
    """A ROS 2 topic token per arm name (letters, digits, '_'; not starting with a digit; unique)."""
    out = []
    for i, name in enumerate(names):
        tok = re.sub(r"[^A-Za-z0-9_]", "_", name)[:64] or f"arm{i}"
        if tok[0].isdigit():
            tok = "arm_" + tok
        while tok in out:
            tok = f"{tok}_{i}"
        out.append(tok)
    return out


def max_bytes() -> int:
    """The size limit of one record [bytes] (``COOPLOAD_RECORD_MAX_MB``), counted on its messages before compression."""
    return int(settings.get(settings.RECORD_MAX_MB) * MB)


class Recorder:
    """Writes one record (``path``, a new file) from a background thread.

    ``arms``: per arm (name, joint names); ``meta``: the ``coopload`` metadata beside the arms
    (``kind``, ``session_open``). ``record(tick)`` (or ``session_tick``, the Session's hook) only
    queues; ``close()`` finishes the file and returns the summary. Past ``limit`` bytes of messages
    the record stops taking ticks (``full``); a write error stops it too (``error``)."""

    def __init__(self, path: str, arms: list[tuple[str, list[str]]], meta: dict, limit: int | None = None):
        from mcap.well_known import MessageEncoding, Profile, SchemaEncoding
        from mcap.writer import CompressionType, Writer

        self.path = os.fspath(path)
        self.limit = max_bytes() if limit is None else int(limit)
        self._fh = open(self.path, "xb")  # never over an existing file
        self._w = Writer(self._fh, chunk_size=256 * 1024, compression=CompressionType.ZSTD)
        self._w.start(profile=Profile.ROS2, library="coopload")
        names = [a[0] for a in arms]
        self.topics = topic_names(names)
        self.joint_names = [list(a[1]) for a in arms]
        self._states = [joint_state_layout(j) for j in self.joint_names]
        self._commands = [joint_state_layout(j, with_state=False) for j in self.joint_names]
        schema = {n: self._w.register_schema(n, SchemaEncoding.ROS2, SCHEMAS[n].encode()) for n in SCHEMAS}

        def channel(topic, kind):
            return self._w.register_channel(topic, MessageEncoding.CDR, schema[kind])
        self._arm_ch = [{k: channel(f"/coopload/{tok}/{k}", kind) for k, kind in
                         (("joint_states", JOINT_STATE), ("joint_command", JOINT_STATE), ("wrench", WRENCH_STAMPED),
                          ("external_wrench", WRENCH_STAMPED), ("wrist_wrench", WRENCH_STAMPED))}
                        for tok in self.topics]
        self._obj_ch = {k: channel(f"/coopload/object/{k}", kind) for k, kind in
                        (("wrench", WRENCH_STAMPED), ("desired_wrench", WRENCH_STAMPED), ("pose", POSE_STAMPED))}
        self._alloc_ch = channel("/coopload/allocation", ALLOCATION)
        info = {"arms": json.dumps([{"name": n, "topic": tok, "joints": j} for n, tok, j in
                                    zip(names, self.topics, self.joint_names)])}
        info.update({k: v if isinstance(v, str) else json.dumps(v) for k, v in meta.items()})
        self._w.add_metadata("coopload", info)
        self.ticks = self.bytes = 0
        self._refused = self._unwritten = 0  # ticks not recorded: counted by the step's thread, by the writer's
        self.full, self.error, self._told = False, None, False
        self._q: queue.SimpleQueue = queue.SimpleQueue()
        self._closed = False
        self.writer_cpu_s = None
        self._thread = threading.Thread(target=self._run, name=f"coopload-record {os.path.basename(self.path)}",
                                        daemon=True)
        self._thread.start()
        _open.add(self)

    # the hot path: the step's thread
    def record(self, tick: Tick) -> None:
        self._put(tick)

    def session_tick(self, session, samples, desired, position, quat, binding, result) -> None:
        """The Session's hook after each step: its tick's arrays (``samples``: per arm ((3, n) q, dq,
        tau; wrist wrench or None)) and the answer, queued as they are (none is changed after)."""
        self._put((samples, desired, position, quat, binding, result))
        if (self.full or self.error) and not self._told:
            self._told = True
            result.warnings.append(self.stopped_because())

    def stopped_because(self) -> str:
        if self.error:
            return f"the record stopped after {self.ticks} ticks: it could not be written ({self.error})"
        return (f"the record stopped at its size limit ({self.limit / MB:g} MiB, {settings.RECORD_MAX_MB}); "
                "the session goes on unrecorded")

    @property
    def not_recorded(self) -> int:
        """Ticks handed to the recorder that the record does not hold (its size limit, a write error, a
        writer more than MAX_PENDING ticks behind, or after ``close``)."""
        return self._refused + self._unwritten

    def _put(self, item) -> None:
        if self.full or self.error or self._closed or self._q.qsize() >= MAX_PENDING:
            self._refused += 1
            return
        self._q.put(item)

    # the writer thread
    def _run(self) -> None:
        while True:
            item = self._q.get()
            if item is None:
                break
            if self.full or self.error:
                self._unwritten += 1
                continue
            try:
                self._write(item if isinstance(item, Tick) else _from_session(*item))
            except (OSError, ValueError) as exc:  # a full disk; numbers that do not fit the layout
                self.error = getattr(exc, "strerror", None) or str(exc)
            # a real sleep hands the interpreter lock to the step's thread, which otherwise could wait for
            # it up to the switch interval (5 ms) while this thread encodes
            time.sleep(YIELD_S)
        self.writer_cpu_s = time.thread_time()  # this thread's CPU time, encoding and writing
        self._finish()

    def _write(self, k: Tick) -> None:
        t, seq, out = k.t, self.ticks, []
        for i, ch in enumerate(self._arm_ch):
            x = k.joints[i]
            out += [(ch["joint_states"], self._states[i](t, x[0], x[1], x[2])),
                    (ch["joint_command"], self._commands[i](t, k.torques[i])),
                    (ch["wrench"], wrench_stamped(t, k.wrenches[i])),
                    (ch["external_wrench"], wrench_stamped(t, k.external[i]))]
            if k.wrists[i] is not None:
                out.append((ch["wrist_wrench"], wrench_stamped(t, k.wrists[i])))
        out += [(self._obj_ch["wrench"], wrench_stamped(t, k.object_wrench)),
                (self._obj_ch["desired_wrench"], wrench_stamped(t, k.desired)),
                (self._obj_ch["pose"], pose_stamped(t, k.position, k.quat)),
                (self._alloc_ch, allocation(k.seq, t, k.status, k.alpha, k.binding, k.warnings, k.compute_us,
                                            k.skipped))]
        size = sum(len(d) for _, d in out)
        if self.bytes + size > self.limit:
            self.full = True
            self._unwritten += 1
            return
        ns = _ns(t)
        for ch, data in out:
            self._w.add_message(ch, log_time=ns, data=data, publish_time=ns, sequence=seq)
        self.bytes += size
        self.ticks += 1

    def _finish(self) -> None:
        try:
            self._w.add_metadata("coopload.summary", {
                "ticks": str(self.ticks), "not_recorded": str(self.not_recorded), "message_bytes": str(self.bytes),
                "limit_bytes": str(self.limit), "stopped": "size limit" if self.full else (self.error or "")})
            self._w.finish()
        except OSError as exc:
            self.error = self.error or exc.strerror or type(exc).__name__
        finally:
            self._fh.close()

    def close(self, wait: bool = True) -> dict:
        """Finish the file (after the queued ticks); ``wait=False``: in the background (an event loop's
        close). The summary: path, ticks, not_recorded, bytes, stopped."""
        if not self._closed:
            self._closed = True
            self._q.put(None)
        if wait:
            self._thread.join()
        return self.summary()

    def summary(self) -> dict:
        return {"path": self.path, "ticks": self.ticks, "not_recorded": self.not_recorded,
                "message_bytes": self.bytes, "limit_bytes": self.limit,
                "stopped": "size limit" if self.full else self.error, "writer_cpu_s": self.writer_cpu_s}


_open: "weakref.WeakSet[Recorder]" = weakref.WeakSet()


@atexit.register
def _finish_open_records() -> None:
    # the writer threads are daemons (a record never keeps a process alive): finish their files at exit
    for rec in list(_open):
        rec.close()


def _ns(t: float) -> int:
    return max(0, int(round(t * 1e9)))


def _from_session(samples, desired, position, quat, binding, r) -> Tick:
    return Tick(r.seq, r.t, [x for x, _ in samples], [w for _, w in samples], [a.torque for a in r.arms],
                [a.wrench for a in r.arms], [a.disturbance for a in r.arms], desired, position, list(quat),
                r.object_wrench, r.status, r.alpha, list(binding), list(r.warnings), r.compute_us, r.skipped)


def record_session(session, path: str, limit: int | None = None, meta: dict | None = None) -> Recorder:
    """Record ``session`` (a ``streaming.session.Session``) from its next step into ``path``: the
    recorder is set as ``session.recorder``; ``close()`` it when done. ``meta``: more entries of the
    ``coopload`` metadata (a simulation's scenario and run)."""
    arms = [(name, list(a.kin.joint_names)) for name, a in zip(session.names, session._arms)]
    meta = {**(meta or {}), "kind": "session", "session_open": session.spec.model_dump_json(exclude={"record"})}
    rec = Recorder(path, arms, meta, limit)
    session.recorder = rec
    return rec


def recordings_dir() -> str:
    """Where the service keeps session records: ``<data dir>/recordings`` (``COOPLOAD_DATA_DIR``, else
    ``coopload.settings.default_data_dir()``), made when missing."""
    base = settings.get(settings.DATA_DIR) or str(settings.default_data_dir())
    path = os.path.join(os.path.abspath(base), "recordings")
    os.makedirs(path, exist_ok=True)
    return path


def service_record(session, session_id: int) -> Recorder:
    """Record a session the service opened with ``"record": true``: a new file under ``recordings_dir()``
    named from the session's number on this worker, the worker's pid and the time (never from the
    client's input). OSError when the folder cannot be written."""
    stamp = time.strftime("%Y%m%dT%H%M%SZ", time.gmtime())
    path = os.path.join(recordings_dir(), f"session-{stamp}-{os.getpid()}-{int(session_id)}.mcap")
    return record_session(session, path)


# -- reading ----------------------------------------------------------------------------------

@dataclass
class Record:
    """A record read back: ``meta`` (the ``coopload`` metadata, JSON values parsed), ``summary``, the
    ``schemas`` by topic, and ``ticks`` (``Tick``s, in order)."""

    meta: dict
    summary: dict
    schemas: dict
    ticks: list


def read(path: str) -> Record:
    """A coopload record (``Recorder``'s file) as ``Tick``s; RecordError when it is not one. A file
    that was never finished (a killed process) gives the ticks of its complete chunks, and its
    ``summary`` says ``unfinished``."""
    from mcap.exceptions import McapError
    from mcap.records import Channel, Footer, Message, Metadata, Schema
    from mcap.stream_reader import StreamReader

    name = os.path.basename(path)
    meta, summary, schemas, channels, by_seq = {}, {}, {}, {}, {}
    finished = False
    try:
        with open(path, "rb") as fh:  # record by record: also an unfinished file, up to its tail
            for r in StreamReader(fh).records:
                if isinstance(r, Message):
                    by_seq.setdefault(r.sequence, {})[channels[r.channel_id]] = r.data
                elif isinstance(r, Channel):
                    channels[r.id] = r.topic
                    schemas[r.topic] = r.schema_id
                elif isinstance(r, Schema):
                    schemas[r.id] = r.name
                elif isinstance(r, Metadata) and r.name in ("coopload", "coopload.summary"):
                    (meta if r.name == "coopload" else summary).update(r.metadata)
                elif isinstance(r, Footer):
                    finished = True
    except (McapError, struct.error, EOFError, ValueError, KeyError, OSError) as exc:
        if "arms" not in meta:
            raise RecordError(f"{name}: not a readable MCAP file ({type(exc).__name__})") from None
    if "arms" not in meta:
        raise RecordError(f"{name}: not a coopload record (no 'coopload' metadata)")
    meta = {k: _json(v) for k, v in meta.items()}
    topics = [a["topic"] for a in meta["arms"]]
    if not finished:
        summary = {"unfinished": "the file was not finished (its writer stopped): the ticks of its complete chunks"}
        by_seq = {k: v for k, v in by_seq.items() if "/coopload/allocation" in v}
    try:
        ticks = [_tick(by_seq[s], topics) for s in sorted(by_seq)]
    except (KeyError, struct.error, ValueError, UnicodeDecodeError) as exc:
        raise RecordError(f"{name}: a tick's messages are missing or malformed ({type(exc).__name__})") from None
    names = {k: v for k, v in schemas.items() if isinstance(k, int)}
    return Record(meta, summary, {t: names.get(i) for t, i in schemas.items() if isinstance(t, str)}, ticks)


def _json(v: str):
    try:
        return json.loads(v)
    except ValueError:
        return v


def _tick(m: dict, topics: list[str]) -> Tick:
    a = read_allocation(m["/coopload/allocation"])
    position, quat = read_pose(m["/coopload/object/pose"])
    joints, wrists, torques, wrenches, external = [], [], [], [], []
    for tok in topics:
        _, q, dq, tau = read_joint_state(m[f"/coopload/{tok}/joint_states"])
        joints.append(np.array([q, dq, tau]))
        torques.append(read_joint_state(m[f"/coopload/{tok}/joint_command"])[3])
        wrenches.append(read_wrench(m[f"/coopload/{tok}/wrench"]))
        external.append(read_wrench(m[f"/coopload/{tok}/external_wrench"]))
        w = m.get(f"/coopload/{tok}/wrist_wrench")
        wrists.append(None if w is None else read_wrench(w))
    return Tick(a["seq"], a["t"], joints, wrists, torques, wrenches, external,
                read_wrench(m["/coopload/object/desired_wrench"]), position, quat,
                read_wrench(m["/coopload/object/wrench"]), a["status"], a["alpha"], a["binding"], a["warnings"],
                a["compute_us"], a["skipped"])


def session_tick(k: Tick) -> dict:
    """The SessionTick a recorded tick was (its inputs), for ``Session.step``."""
    arms = []
    for x, wrist in zip(k.joints, k.wrists):
        arm = {"q": x[0].tolist(), "dq": x[1].tolist(), "tau": x[2].tolist()}
        if wrist is not None:
            arm["wrist_wrench"] = {"force": wrist[:3].tolist(), "torque": wrist[3:].tolist()}
        arms.append(arm)
    d = np.asarray(k.desired, dtype=float).tolist()
    return {"type": "tick", "seq": int(k.seq), "t": float(k.t), "arms": arms,
            "desired_wrench": {"force": d[:3], "torque": d[3:]},
            "object_position": np.asarray(k.position, dtype=float).tolist(),
            "object_orientation": [float(v) for v in k.quat]}
