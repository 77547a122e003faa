"""The README and the docs site: the site builds with ``mkdocs build --strict``, the README fits a
screen and its first Python block runs as written, and every code block the docs mark to run runs.

The convention (docs/contributing.md): a fenced block preceded by ``<!-- run -->`` runs as it is,
``<!-- run: service -->`` runs against a fresh ``coopload serve`` (its address replaces
``http://127.0.0.1:8000``), and every ``python`` block in docs/ carries one of those or
``<!-- norun: why -->``. Python blocks run in a subprocess with the repository root as working
directory; bash blocks in a temporary directory that links the repository's ``examples`` and
``docs``, with ``.venv/bin/`` meaning this interpreter's bin directory. Every run has
``COOPLOAD_DATA_DIR`` set to a temporary directory, so nothing touches the user's robot store.
"""

from __future__ import annotations

import ast
import importlib
import os
import re
import shutil
import subprocess
import sys
from dataclasses import dataclass
from pathlib import Path

import pytest

ROOT = Path(__file__).resolve().parents[1]
DOCS = ROOT / "docs"
README = ROOT / "README.md"
BIN = Path(sys.executable).parent
DEFAULT_URL = "http://127.0.0.1:8000"
README_MAX_LINES = 200

FENCE = re.compile(r"^```(\w*)[^\n]*\n(.*?)^```[ \t]*$", re.S | re.M)
MARKER = re.compile(r"<!--\s*(run(?::\s*service)?|norun:[^>]*?)\s*-->\s*$")


@dataclass(frozen=True)
class Block:
    path: Path
    line: int
    lang: str
    code: str
    marker: str | None  # "run", "run: service", "norun: ..." or None

    @property
    def where(self) -> str:
        return f"{self.path.relative_to(ROOT)}:{self.line}"

    @property
    def runs(self) -> bool:
        return self.marker == "run"

    @property
    def service(self) -> bool:
        return self.marker is not None and self.marker.replace(" ", "") == "run:service"


def blocks(path: Path) -> list[Block]:
    """The fenced blocks of a markdown file, each with the marker on the last non-blank line before it."""
    text = path.read_text()
    out = []
    for m in FENCE.finditer(text):
        before = [ln for ln in text[:m.start()].splitlines() if ln.strip()]
        mark = MARKER.search(before[-1]) if before else None
        out.append(Block(path, text.count("\n", 0, m.start()) + 1, m.group(1), m.group(2),
                         re.sub(r"\s+", " ", mark.group(1)) if mark else None))
    return out


def doc_pages() -> list[Path]:
    return sorted(DOCS.rglob("*.md"))


def all_blocks() -> list[Block]:
    return [b for p in [README, *doc_pages()] for b in blocks(p)]


def _env(tmp: Path) -> dict:
    env = {k: v for k, v in os.environ.items() if k != "COOPLOAD_TOKEN"}
    env.update(COOPLOAD_DATA_DIR=str(tmp / "data"), PATH=f"{BIN}{os.pathsep}{env.get('PATH', '')}",
               MPLBACKEND="Agg")
    return env


def run_block(b: Block, tmp: Path, url: str | None = None, timeout: float = 300) -> subprocess.CompletedProcess:
    code = b.code if url is None else b.code.replace(DEFAULT_URL, url)
    if b.lang == "python":
        cmd, cwd = [sys.executable, "-c", code], ROOT
    elif b.lang in ("bash", "sh"):
        work = tmp / "work"
        work.mkdir(exist_ok=True)
        for name in ("examples", "docs"):
            if not (work / name).exists():
                (work / name).symlink_to(ROOT / name)
        for tool in ("curl", "jq"):
            if re.search(rf"\b{tool}\b", code) and shutil.which(tool) is None:
                pytest.fail(f"{b.where} needs {tool}, which is not installed (scripts/setup.sh installs it)")
        # curl -f: an HTTP error fails the block, as a 4xx or 5xx would fail a reader's expectation
        code = code.replace(".venv/bin/", f"{BIN}/").replace("curl -s ", "curl -sf ")
        cmd, cwd = ["bash", "-euo", "pipefail", "-c", code], work
    else:
        pytest.fail(f"{b.where}: a {b.lang or 'plain'} block is marked to run; only python and bash run")
    res = subprocess.run(cmd, cwd=cwd, env=_env(tmp), capture_output=True, text=True, timeout=timeout)
    assert res.returncode == 0, f"{b.where} exited {res.returncode}:\n{res.stdout[-3000:]}\n{res.stderr[-3000:]}"
    return res


# -- the README ------------------------------------------------------------------------------------


def test_readme_fits_a_screen():
    n = len(README.read_text().splitlines())
    assert n <= README_MAX_LINES, f"README.md has {n} lines; at most {README_MAX_LINES} (the rest goes to docs/)"


def test_readme_first_python_block_runs_as_written(tmp_path):
    first = next(b for b in blocks(README) if b.lang == "python")
    out = run_block(first, tmp_path).stdout
    # what the README says it prints
    assert "optimal 1.0" in out and "-8.05" in out and "-12.5" in out, out
    assert "optimal 0.4711 ['arm1.internal.force[2]', 'arm2.internal.force[2]']" in out, out


def test_readme_keeps_the_two_commands_and_they_exist():
    text = README.read_text()
    for command in ("bash scripts/run.sh", "bash scripts/test.sh"):
        assert command in text, command
        assert (ROOT / command.split()[1]).is_file(), command


def test_readme_links_resolve():
    missing = [t for t in re.findall(r"\]\(([^)#\s]+)[^)]*\)", README.read_text())
               if "://" not in t and not (ROOT / t).exists()]
    assert not missing, f"README.md links to missing files: {missing}"


# -- the site --------------------------------------------------------------------------------------


def test_mkdocs_build_strict(tmp_path):
    pytest.importorskip("mkdocs", reason="the [docs] extra is not installed")
    res = subprocess.run([sys.executable, "-m", "mkdocs", "build", "--strict", "--site-dir", str(tmp_path / "site")],
                         cwd=ROOT, capture_output=True, text=True, timeout=600,
                         env={**os.environ, "NO_MKDOCS_2_WARNING": "1"})
    assert res.returncode == 0, res.stdout[-4000:] + res.stderr[-6000:]
    site = tmp_path / "site"
    assert (site / "index.html").is_file() and (site / "reference" / "core" / "index.html").is_file()
    # the API reference was rendered from the docstrings, not left as the ::: directive
    core = (site / "reference" / "core" / "index.html").read_text()
    assert "Allocator" in core and ":::" not in core
    # offline: no web fonts, no page pulls a script or a stylesheet from another host
    for page in site.rglob("*.html"):
        html = page.read_text()
        assert "fonts.googleapis" not in html, page
        assert not re.search(r"<(script|link)[^>]+(src|href)=\"https?://", html), page


def test_every_python_block_in_the_docs_says_whether_it_runs():
    unmarked = [b.where for p in doc_pages() for b in blocks(p) if b.lang == "python" and b.marker is None]
    assert not unmarked, ("python blocks without <!-- run -->, <!-- run: service --> or <!-- norun: why --> "
                          f"(docs/contributing.md): {unmarked}")


RUNNABLE = [b for b in all_blocks() if b.runs and b.path != README]


@pytest.mark.timeout(900)
@pytest.mark.parametrize("block", RUNNABLE, ids=[b.where for b in RUNNABLE])
def test_docs_block_runs(block, tmp_path):
    run_block(block, tmp_path)


SERVICE = [b for b in all_blocks() if b.service]


@pytest.mark.timeout(900)
def test_service_blocks_run_against_a_fresh_server(tmp_path):
    pytest.importorskip("fastapi", reason="the [api] extra is not installed")
    from coopload.http.local import server

    assert SERVICE, "no <!-- run: service --> block found"
    env = {"COOPLOAD_DATA_DIR": str(tmp_path / "data"), "COOPLOAD_TOKEN": ""}
    with server(env=env, timeout=60) as running:
        url = f"http://127.0.0.1:{running.port}"
        for b in SERVICE:
            run_block(b, tmp_path, url=url, timeout=300)


def test_runnable_blocks_exist_for_each_kind():
    """The convention is in use: python and bash blocks run, in process and against the service."""
    kinds = {(b.lang, b.service) for b in all_blocks() if b.runs or b.service}
    assert {("python", False), ("bash", False), ("python", True), ("bash", True)} <= kinds, kinds


# -- what the text names exists --------------------------------------------------------------------


def _imports(code: str) -> list[tuple[str, list[str]]]:
    try:
        tree = ast.parse(code)
    except SyntaxError:
        return []
    return [(n.module, [a.name for a in n.names]) for n in ast.walk(tree)
            if isinstance(n, ast.ImportFrom) and n.module and n.module.split(".")[0] == "coopload"]


def test_every_coopload_import_in_a_code_block_resolves():
    """Run or not, a block's `from coopload... import X` names a real module and a real X (the public
    re-exports of `coopload/__init__.py` included, once the docs use them)."""
    bad = []
    for b in all_blocks():
        if b.lang != "python":
            continue
        for module, names in _imports(b.code):
            try:
                mod = importlib.import_module(module)
            except ImportError as exc:
                bad.append(f"{b.where}: {module}: {exc}")
                continue
            bad += [f"{b.where}: {module} has no {n}" for n in names if not hasattr(mod, n)]
    assert not bad, "\n".join(bad)


PATH_IN_TEXT = re.compile(r"(?<![\w/.-])((?:src/coopload|tests|benchmarks|examples|scripts)/[\w./-]*\w)")


def test_paths_named_in_the_docs_exist():
    """A layout change that leaves the docs naming a moved file fails here, with the page and the path."""
    missing = []
    for page in [README, *doc_pages()]:
        for i, line in enumerate(page.read_text().splitlines(), 1):
            for path in PATH_IN_TEXT.findall(line):
                if "*" in path or "NNN" in path:
                    continue
                if not (ROOT / path).exists():
                    missing.append(f"{page.relative_to(ROOT)}:{i}: {path}")
    assert not missing, "paths named in the docs that do not exist:\n" + "\n".join(missing)


def test_every_coopload_variable_is_in_the_settings_table():
    from coopload import settings
    from coopload.http.settings import Settings, env_name

    # every declared variable (the library's and the service's Settings), and any other the product quotes
    used = set(settings.SETTINGS) | {env_name(f) for f in Settings.model_fields}
    for folder in ("src", "scripts", "benchmarks"):
        for f in (ROOT / folder).rglob("*"):
            if f.suffix in (".py", ".sh"):
                used |= set(re.findall(r"\bCOOPLOAD_[A-Z][A-Z0-9_]*[A-Z0-9]\b", f.read_text(errors="replace")))
    service = (DOCS / "service.md").read_text()
    table = service.split("## Settings and environment variables", 1)[1].split("\n## ", 1)[0]
    missing = sorted(v for v in used if f"`{v}`" not in table)
    assert used and not missing, f"COOPLOAD_* variables missing from docs/service.md's settings table: {missing}"
