"""coopload sweep (and the other commands that read files) at the edges: what a spec may name,
what a document may hold, the caps, and an output directory with links planted in it. Each repro
runs the real CLI in a subprocess: exit 2, one ``error:`` line naming the field or file, no
traceback, nothing of a file's content, and bounded memory (ru_maxrss of the child)."""

from __future__ import annotations

import json
import os
import signal
import subprocess
import sys
import tempfile
import threading
from dataclasses import dataclass
from pathlib import Path

import pytest

pytest.importorskip("ray")
pytest.importorskip("pyarrow")
pytest.importorskip("yaml")

from coopload.cli.input import MAX_DEPTH, MAX_INPUT_BYTES  # noqa: E402
from coopload.sweep.spec import DEFAULT_MAX_CELLS, MAX_CELLS, SpecError, load_spec  # noqa: E402

ROOT = Path(__file__).resolve().parent.parent
IIWA = ROOT / "examples" / "paper_iiwa_limits.json"
#: a hang is a failure, not a wait: the child is killed after this (it exits in seconds)
HANG_S = 60
#: the child's peak memory; `request: /dev/zero` once reached 17 GB
RSS_CAP_MIB = 1024
SECRET = "root:$6$SECRETSALT$0123456789:19000:0:99999:7:::\ndaemon:*:19000:0:99999:7:::\ntoken: SECRET-TOKEN\n"


@dataclass
class Run:
    rc: int
    stdout: str
    stderr: str
    rss_mib: float

    def refused(self, start: str, word: str = "") -> None:
        """Exit 2 with exactly one ``error:`` line, starting ``start`` and holding ``word``."""
        assert self.rc == 2, (self.rc, self.stderr[-2000:])
        assert "Traceback" not in self.stderr + self.stdout, self.stderr[-2000:]
        lines = self.stderr.strip().splitlines()
        assert len(lines) == 1 and lines[0].startswith(start) and word in lines[0], self.stderr[-2000:]
        assert "SECRET" not in self.stderr + self.stdout
        assert self.rss_mib < RSS_CAP_MIB, self.rss_mib


#: Runs argv[2:] and writes its peak RSS [KiB] to the file argv[1]. A child's ru_maxrss counts what its
#: forked parent held before exec, so the measured command is forked from this small process, not from
#: the test process (which grows to a GiB over the suite).
_MEASURE = ("import resource, subprocess, sys; code = subprocess.call(sys.argv[2:]); "
            "open(sys.argv[1], 'w').write(str(resource.getrusage(resource.RUSAGE_CHILDREN).ru_maxrss)); "
            "sys.exit(code)")


def cli(*args, cwd: Path, stdin=subprocess.DEVNULL) -> Run:
    """``coopload ARGS`` in a subprocess; its exit code, output and peak RSS."""
    with tempfile.TemporaryFile() as out, tempfile.TemporaryFile() as err, \
            tempfile.NamedTemporaryFile("r") as rss:
        proc = subprocess.Popen([sys.executable, "-c", _MEASURE, rss.name, sys.executable, "-m", "coopload.cli.main",
                                 *map(str, args)], cwd=cwd, stdin=stdin, stdout=out, stderr=err,
                                start_new_session=True)
        timer = threading.Timer(HANG_S, lambda: os.killpg(proc.pid, signal.SIGKILL))
        timer.start()
        try:
            proc.wait()
        finally:
            timer.cancel()
        out.seek(0)
        err.seek(0)
        peak = rss.read().strip()
        return Run(proc.returncode, out.read().decode(errors="replace"), err.read().decode(errors="replace"),
                   int(peak) / 1024 if peak else float("inf"))


def spec_doc(request="iiwa.json", **extra) -> dict:
    return {"request": request, "grid": {"object_position": {"x": [-0.05, 0.0, 0.05]}},
            "directions": {"fibonacci": 8}, "disturbance_magnitude": 25.0, **extra}


@pytest.fixture
def tree(tmp_path):
    """tmp/secret (outside), tmp/specs/ (a spec's directory: the request, a FIFO, links out)."""
    (tmp_path / "secret").write_text(SECRET)
    arms = [{"grasp": [0, 0, 0], "SECRET-ARM": 2}]
    (tmp_path / "secret.json").write_text(json.dumps({"SECRET-KEY": 1, "arms": arms}))
    specs = tmp_path / "specs"
    (specs / "sub").mkdir(parents=True)
    (specs / "iiwa.json").write_text(IIWA.read_text())
    (specs / "sub" / "iiwa.json").write_text(IIWA.read_text())
    os.mkfifo(specs / "fifo.json")
    os.symlink(tmp_path / "secret", specs / "link.yaml")
    os.symlink(specs / "sub", specs / "linkdir")
    return tmp_path


def write_spec(tree: Path, doc: dict, name: str = "spec.json") -> Path:
    path = tree / "specs" / name
    path.write_text(json.dumps(doc))
    return path


# -- what a spec may name -------------------------------------------------------------------------


NAMED = [("/dev/zero", "outside the directory"), ("/dev/stdin", "outside the directory"),
         ("../../../../etc/shadow", "outside the directory"), ("../secret", "outside the directory"),
         ("sub/../../secret", "outside the directory"), ("fifo.json", "not a regular file (a pipe)"),
         ("link.yaml", "a symbolic link (not followed)"), ("linkdir/iiwa.json", "symbolic link, not followed"),
         (".", "names a directory"), ("sub", "not a regular file (a directory)"),
         ("no/such.json", "No such file"), ("a\u0000b", "NUL byte")]


def test_a_spec_names_only_regular_files_inside_its_directory(tree):
    out = tree / "out"
    read, keep_open = os.pipe()  # /dev/stdin: a pipe nobody writes to or closes
    checked = 0
    try:
        for name, word in NAMED:
            spec = write_spec(tree, spec_doc(name))
            r = cli("sweep", spec, "--engine", "local", "--out", out, cwd=tree, stdin=read)
            r.refused("error: request: ", word)
            assert name.split("\u0000")[0] in r.stderr  # the file is named
            checked += 1
    finally:
        os.close(read)
        os.close(keep_open)
    assert checked == len(NAMED) and not out.exists()
    # a subdirectory is fine; so is an absolute path that lies inside
    for name in ("sub/iiwa.json", str(tree / "specs" / "sub" / "iiwa.json")):
        assert load_spec(write_spec(tree, spec_doc(name))).request.arms[0].robot == "iiwa14"


def test_allow_outside_reads_a_regular_file_and_still_quotes_none_of_it(tree):
    out = tree / "out"
    r = cli("sweep", write_spec(tree, spec_doc("../secret")), "--allow-outside", "--out", out, cwd=tree)
    assert r.rc == 2 and "Traceback" not in r.stderr and "SECRET" not in r.stderr, r.stderr
    assert "error: request: unknown key (the keys of ../secret are not quoted)" in r.stderr.splitlines()
    r = cli("sweep", write_spec(tree, spec_doc("../secret.json")), "--allow-outside", "--out", out, cwd=tree)
    assert r.rc == 2 and "SECRET" not in r.stderr, r.stderr
    assert "error: request.arms.0: unknown key (the keys of ../secret.json are not quoted)" in r.stderr
    read, keep_open = os.pipe()
    try:
        for name, word in (("/dev/zero", "a character device"), ("/dev/stdin", "not a regular file")):
            r = cli("sweep", write_spec(tree, spec_doc(name)), "--allow-outside", "--out", out, cwd=tree, stdin=read)
            r.refused(f"error: request: {name}: ", word)
    finally:
        os.close(read)
        os.close(keep_open)
    r = cli("sweep", write_spec(tree, spec_doc(str(IIWA))), "--allow-outside", "--engine", "local", "--out", out,
            "--no-plots", "--no-progress", cwd=tree)
    assert r.rc == 0 and "3 cells" in r.stdout, r.stderr


def test_over_the_size_cap_is_refused_unread(tree):
    huge = tree / "specs" / "huge.json"
    with open(huge, "wb") as f:  # sparse: 1 GB that is never read
        f.truncate(1 << 30)
    r = cli("sweep", write_spec(tree, spec_doc("huge.json")), "--out", tree / "out", cwd=tree)
    r.refused("error: request: huge.json: ", f"over {MAX_INPUT_BYTES} bytes")
    r = cli("sweep", huge, "--out", tree / "out", cwd=tree)
    r.refused(f"error: {huge}: ", f"over {MAX_INPUT_BYTES} bytes")
    for path in ("/dev/zero", "/dev/stdin"):
        r = cli("sweep", path, "--out", tree / "out", cwd=tree)
        r.refused(f"error: {path}: ", "not a regular file")


# -- what a document may hold ---------------------------------------------------------------------


def _deep(fmt: str) -> str:
    nest = "[" * 50_000 + "]" * 50_000
    return (json.dumps({"request": "x"})[:-1] + f', "grid": {nest}}}') if fmt == "json" else f"grid: {nest}\n"


def test_deep_nesting_and_long_numbers_are_clear_errors(tree):
    specs = tree / "specs"
    long = "9" * 5001
    cases = [("deep.json", _deep("json"), "nested deeper than"),
             ("deep.yaml", _deep("yaml"), "nested deeper than"),
             ("deep2.yaml", "a:\n" + "".join(" " * i + "- \n" for i in range(1, MAX_DEPTH + 5)), "nested deeper than"),
             ("long.json", json.dumps(spec_doc())[:-1] + f', "chunk_size": {long}}}', "more than 4300 digits"),
             ("long.yaml", f"request: iiwa.json\nchunk_size: {long}\n", "more than 4300 digits"),
             ("alias.yaml", "a: &x [1, 2]\nb: *x\n", "aliases")]
    checked = 0
    for name, text, word in cases:
        (specs / name).write_text(text)
        cli("sweep", specs / name, "--out", tree / "out", cwd=tree).refused(f"error: {specs / name}: ", word)
        # the same document as the file a spec names
        r = cli("sweep", write_spec(tree, spec_doc(name)), "--out", tree / "out", cwd=tree)
        r.refused(f"error: request: {name}: ", word)
        checked += 1
    assert checked == len(cases)


def test_the_other_commands_read_files_by_the_same_rules(tree):
    specs = tree / "specs"
    (specs / "deep.json").write_text("[" * 50_000 + "]" * 50_000)
    (specs / "long.json").write_text("9" * 5001)
    read, keep_open = os.pipe()
    checked = 0
    try:
        for command in (["allocate"], ["capacity"]):
            for path, word in (("/dev/zero", "not a regular file"), ("/dev/stdin", "not a regular file"),
                               (specs / "fifo.json", "not a regular file (a pipe)"),
                               (specs / "deep.json", "nested deeper than"), (specs / "long.json", "4300 digits")):
                cli(*command, path, cwd=tree, stdin=read).refused(f"error: {path}: ", word)
                checked += 1
        r = cli("robots", "add", "/dev/stdin", "--name", "x", "--end-effector", "tip", "--data-dir", tree / "data",
                cwd=tree, stdin=read)
        r.refused("error: description: /dev/stdin: ", "not a regular file")
    finally:
        os.close(read)
        os.close(keep_open)
    with open(specs / "deep.json", "rb") as f:
        cli("allocate", "-", cwd=tree, stdin=f).refused("error: -: ", "nested deeper than")
    assert checked == 10


# -- the caps the caller sets ---------------------------------------------------------------------


def test_a_spec_max_cells_lowers_the_cap_and_never_raises_it(tree):
    big = {"x": {"start": -0.1, "stop": 0.1, "num": 400}, "z": {"start": 0.0, "stop": 0.1, "num": 300}}
    doc = spec_doc(max_cells=MAX_CELLS)
    doc["grid"]["object_position"] = big  # 120 000 cells: over the default cap
    spec = write_spec(tree, doc)
    r = cli("sweep", spec, "--out", tree / "out", cwd=tree)
    r.refused("error: grid: ", f"120000 cells is more than max_cells = {DEFAULT_MAX_CELLS}")
    r = cli("sweep", spec, "--max-cells", "1000", "--out", tree / "out", cwd=tree)
    r.refused("error: grid: ", "more than max_cells = 1000")
    assert load_spec(spec, max_cells=200_000).spec.max_cells == MAX_CELLS  # the caller's cap lets it through
    small = write_spec(tree, spec_doc(max_cells=2))
    cli("sweep", small, "--max-cells", "500", "--out", tree / "out", cwd=tree).refused(
        "error: grid: ", "3 cells is more than max_cells = 2")
    for value in ("0", str(MAX_CELLS + 1)):
        cli("sweep", small, "--max-cells", value, cwd=tree).refused("error: --max-cells: ", "from 1 to")
    assert not (tree / "out").exists()


def test_grid_sizes_that_overflow_int64_are_counted_exactly(tree):
    """Six axes of 4096 values: 2**72 cells, which int64 arithmetic counts as 0."""
    axis = {"start": -0.01, "stop": 0.01, "num": 4096}
    doc = spec_doc()
    doc["grid"] = {"object_position": {"x": axis, "y": axis, "z": axis},
                   "object_orientation": {"rpy": {"roll": axis, "pitch": axis, "yaw": axis}}}
    r = cli("sweep", write_spec(tree, doc), "--out", tree / "out", cwd=tree)
    assert r.rc == 2 and "Traceback" not in r.stderr, r.stderr
    assert r.stderr.startswith(f"error: grid: {4096 ** 6} cells is more than max_cells = {DEFAULT_MAX_CELLS}")


def test_nan_huge_lists_and_long_keys_are_refused_briefly(tree):
    specs = tree / "specs"
    cases = [("nan.json", json.dumps(spec_doc(disturbance_magnitude=float("nan"))), "error: disturbance_magnitude: "),
             ("nan.yaml", "request: iiwa.json\ngrid: {object_position: {x: {start: .nan, stop: 1, num: 2}}}\n"
              "directions: {fibonacci: 8}\ndisturbance_magnitude: 1\n", "error: grid.object_position.x.start: "),
             ("dirs.json", json.dumps(spec_doc(directions=[[0, 0, 1]] * 100_001)), "error: directions: "),
             ("arms.json", json.dumps({**spec_doc(), "grid": {"disturbed": ["arm1"] * 9}}), "error: grid.disturbed: "),
             ("path.json", json.dumps(spec_doc(request="x" * 5000)), "error: request: "),
             ("key.json", json.dumps({**spec_doc(), "grid": {"disturbed": ["k" * 1_000_000]}}),
              "error: grid.disturbed.0: no arm named 'kkk")]
    checked = 0
    for name, text, start in cases:
        (specs / name).write_text(text)
        r = cli("sweep", specs / name, "--out", tree / "out", cwd=tree)
        r.refused(start)
        assert len(r.stderr) < 1000, name
        checked += 1
    # 50 000 zero directions: 20 lines and a count, not 50 000 lines
    r = cli("sweep", write_spec(tree, spec_doc(directions=[[0, 0, 0]] * 50_000)), "--out", tree / "out", cwd=tree)
    lines = r.stderr.strip().splitlines()
    assert r.rc == 2 and len(lines) == 21 and lines[-1] == "error: (spec): 49980 more problems not shown", lines[-3:]
    assert lines[0] == "error: directions.0: a direction must be non-zero"
    assert checked == len(cases) and not (tree / "out").exists()


# -- the output directory -------------------------------------------------------------------------


def _good(tree: Path) -> Path:
    return write_spec(tree, spec_doc(), "good.json")


def test_a_symlinked_out_parts_is_not_followed(tree):
    victim = tree / "victim"
    victim.mkdir()
    out = tree / "out"
    out.mkdir()
    os.symlink(victim, out / "parts")
    r = cli("sweep", _good(tree), "--engine", "local", "--out", out, cwd=tree)
    r.refused(f"error: --out: {out / 'parts'}: ", "a symbolic link (not followed)")
    assert list(victim.iterdir()) == []
    (out / "parts").unlink()
    os.symlink(tree / "secret", out / "manifest.json")
    r = cli("sweep", _good(tree), "--engine", "local", "--out", out, cwd=tree)
    r.refused(f"error: --out: {out / 'manifest.json'} is not a sweep manifest", "symbolic link (not followed)")


def test_links_planted_for_output_files_are_replaced_not_written_through(tree):
    out = tree / "out"
    (out / "parts").mkdir(parents=True)
    keep = tree / "keep.txt"
    keep.write_text("untouched")
    os.symlink(keep, out / "sweep.parquet")
    os.symlink(keep, out / "parts" / "chunk-000001.parquet")
    os.symlink(keep, out / "heatmap_pos_x_pos_z.png")
    doc = spec_doc()
    doc["grid"]["object_position"]["z"] = [0.0, 0.05]
    r = cli("sweep", write_spec(tree, doc), "--engine", "local", "--chunk-size", "1", "--out", out, "--no-progress",
            cwd=tree)
    assert r.rc == 0, r.stderr
    assert "skipped 0 finished chunks, computed 6" in r.stdout  # the linked part is not taken as finished
    assert keep.read_text() == "untouched"
    for p in (out / "sweep.parquet", out / "parts" / "chunk-000001.parquet", out / "heatmap_pos_x_pos_z.png"):
        assert p.is_file() and not p.is_symlink(), p


def test_a_temp_name_planted_as_a_link_is_not_followed(tree):
    from coopload.sweep.engine import OutDir

    keep = tree / "keep.txt"
    keep.write_text("untouched")
    out = OutDir(tree / "out")
    try:
        os.symlink(keep, tree / "out" / f".sweep.parquet.{os.getpid()}.tmp")
        out.write("sweep.parquet", b"new")
        assert (tree / "out" / "sweep.parquet").read_bytes() == b"new"
        with pytest.raises(ValueError):
            out.write("../escape", b"x")
    finally:
        out.close()
    assert keep.read_text() == "untouched"


def test_an_arm_name_cannot_steer_a_heatmap_file_out_of_out(tree):
    req = json.loads(IIWA.read_text())
    req["arms"][1]["name"] = "../../evil"
    (tree / "specs" / "named.json").write_text(json.dumps(req))
    base = req["arms"][1]["base"]
    doc = spec_doc("named.json")
    doc["grid"]["base"] = {"../../evil": [base, {**base, "position": [0.46, 0.0, -0.26]}]}
    doc["grid"]["disturbed"] = ["arm1"]
    out = tree / "deep" / "out"
    r = cli("sweep", write_spec(tree, doc), "--engine", "local", "--out", out, "--no-progress", cwd=tree)
    assert r.rc == 0, r.stderr
    assert [p.name for p in out.glob("heatmap_*.png")] == ["heatmap_pos_x_base_______evil.png"]
    assert not list(tree.rglob("evil*"))


def test_load_spec_confines_a_given_base_dir(tree):
    doc = spec_doc("../secret")
    with pytest.raises(SpecError) as exc:
        load_spec(doc, base_dir=tree / "specs")
    assert exc.value.errors[0][0] == "request" and "outside" in exc.value.errors[0][1]
    with pytest.raises(SpecError) as exc:
        load_spec(doc, base_dir=tree / "specs", allow_outside=True)
    assert "SECRET" not in str(exc.value)


def test_a_manifest_edited_to_a_huge_chunk_count_is_refused(tree):
    out = tree / "out"
    r = cli("sweep", _good(tree), "--engine", "local", "--out", out, "--no-plots", "--no-progress", cwd=tree)
    assert r.rc == 0, r.stderr
    manifest = json.loads((out / "manifest.json").read_text())
    for edit in ({"chunks": 10 ** 12}, {"chunk_size": 0}, {"chunk_size": "3"}):
        (out / "manifest.json").write_text(json.dumps({**manifest, **edit}))
        r = cli("sweep", _good(tree), "--engine", "local", "--out", out, cwd=tree)
        r.refused(f"error: --out: {out / 'manifest.json'}", "")


def test_a_spread_past_the_schema_bound_is_a_refused_cell_not_a_computed_one():
    from coopload.sweep.grid import CellBuilder

    req = json.loads((ROOT / "examples" / "paper.json").read_text())
    sweep = load_spec({"request": req, "grid": {"grasp_spread": {"scale": [1.0, 1e5]}},
                       "directions": {"fibonacci": 8}, "disturbance_magnitude": 25.0})
    builder = CellBuilder(sweep)
    ok, far = builder.build(0), builder.build(1)
    assert ok.request is not None and ok.problem is None
    assert far.request is None and far.problem == "arm1: spread grasp outside +-10 m"
