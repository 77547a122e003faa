"""The package's import graph (static, every ``import`` in src/coopload, module-level and inside
functions): no circles, and imports go one way, core at the ground.

Layers, lowest first (a module imports its own layer or lower ones, never a sibling of its rank):

    0  settings, bounds, errors   standard library only
    1  core               the allocator math: numpy/scipy and the QP backends, nothing else of coopload
    2  robots             descriptions, the sanitiser, the store, kinematics (Pinocchio, SQLAlchemy)
    3  service            the pydantic layer: schemas, request -> Allocator -> response
    4  capacity, streaming  built on the service's request resolution (the same arms, the same checks)
    5  http               FastAPI
    6  client
    7  sim, sweep         behind their extras
    8  cli

``coopload/__init__.py`` (the public API) re-exports from every layer and is imported by none.

Capacity and streaming sit above the service, not below it (issue 20 drew them below): a capacity
query and a session open are allocation requests, validated and resolved exactly as POST
/v1/allocate resolves one (``service.resolve``, ``allocator_for``, ``run_allocator``, the
schemas' bounds), so that their arms, limits and errors are the allocation's; below the service
they would need a second resolver. What the service layer owns is every pydantic model
(service/schemas/: allocation, capacity, robots, sessions).
"""

from __future__ import annotations

import ast
import subprocess
import sys
from pathlib import Path

import pytest

SRC = Path(__file__).resolve().parents[1] / "src" / "coopload"

RANK = {"settings": 0, "bounds": 0, "errors": 0, "documents": 0, "core": 1, "robots": 2, "service": 3, "capacity": 4, "streaming": 4,
        "http": 5, "client": 6, "sim": 7, "sweep": 7, "cli": 8}

#: Third-party packages the core never imports (transport, store, schema, robot-model libraries).
NOT_IN_CORE = ("pydantic", "pydantic_core", "pydantic_settings", "sqlalchemy", "pinocchio", "fastapi",
               "starlette", "uvicorn", "httpx", "websockets", "ormsgpack", "msgpack", "defusedxml", "mujoco",
               "ray", "typer", "orjson", "msgspec")

#: Circles inside these packages that are still allowed, each with why (none: a new entry must say who
#: removes it; the test fails on a stale one).
PENDING_CYCLES_IN: dict[str, str] = {}
#: Imports against the layer order that are still allowed, (importer, imported) module pairs (none; as above).
PENDING_LAYER_EDGES: dict[tuple[str, str], str] = {}


def _module_name(path: Path) -> str:
    parts = list(path.relative_to(SRC.parent).with_suffix("").parts)
    return ".".join(parts[:-1] if parts[-1] == "__init__" else parts)


def _modules() -> dict[str, Path]:
    return {_module_name(p): p for p in sorted(SRC.rglob("*.py"))}


def _imports(name: str, path: Path, modules) -> list[tuple[str, int]]:
    """(imported module, line) for every import statement in the file, at any depth."""
    is_package = path.name == "__init__.py"
    out = []
    for node in ast.walk(ast.parse(path.read_text(), str(path))):
        if isinstance(node, ast.Import):
            out += [(a.name, node.lineno) for a in node.names]
        elif isinstance(node, ast.ImportFrom):
            if node.level:  # relative: from the package (or the module's package)
                base = name.split(".") if is_package else name.split(".")[:-1]
                base = base[:len(base) - node.level + 1]
                target = ".".join(base + ([node.module] if node.module else []))
            else:
                target = node.module
            for a in node.names:  # "from pkg import module" imports the module
                sub = f"{target}.{a.name}"
                out.append((sub if sub in modules else target, node.lineno))
    return out


def _graph():
    modules = _modules()
    edges = {m: _imports(m, p, modules) for m, p in modules.items()}
    return modules, edges


def _internal(target: str, modules) -> str | None:
    """The package module an import names (its deepest existing prefix), or None for third party."""
    if target != "coopload" and not target.startswith("coopload."):
        return None
    while target not in modules:
        target = target.rsplit(".", 1)[0]
    return target


def _layer(module: str) -> str | None:
    parts = module.split(".")
    return parts[1] if len(parts) > 1 else None


def _cycles(modules, edges) -> list[list[str]]:
    """The strongly connected components of more than one module (Tarjan, iterative)."""
    succ = {m: sorted({t for t in (_internal(x, modules) for x, _ in e) if t and t != m}) for m, e in edges.items()}
    index, low, stack, on, out, counter = {}, {}, [], set(), [], [0]
    for root in succ:
        if root in index:
            continue
        work = [(root, iter(succ[root]))]
        index[root] = low[root] = counter[0]
        counter[0] += 1
        stack.append(root)
        on.add(root)
        while work:
            v, it = work[-1]
            for w in it:
                if w not in index:
                    index[w] = low[w] = counter[0]
                    counter[0] += 1
                    stack.append(w)
                    on.add(w)
                    work.append((w, iter(succ[w])))
                    break
                if w in on:
                    low[v] = min(low[v], index[w])
            else:
                work.pop()
                if work:
                    low[work[-1][0]] = min(low[work[-1][0]], low[v])
                if low[v] == index[v]:
                    comp = []
                    while True:
                        w = stack.pop()
                        on.discard(w)
                        comp.append(w)
                        if w == v:
                            break
                    if len(comp) > 1:
                        out.append(sorted(comp))
    return out


def _pending_package(cycle: list[str]) -> str | None:
    return next((p for p in PENDING_CYCLES_IN if all(m.startswith(p + ".") for m in cycle)), None)


def test_graph_sees_the_package():
    modules, edges = _graph()
    assert {"coopload.core.allocator", "coopload.service.allocate", "coopload.streaming.session"} <= set(modules)
    # function-level imports are edges too (the circles this test exists for hid behind them)
    assert "coopload.http.app" in {t for t, _ in edges["coopload.http"]}  # inside its __getattr__
    assert all(_layer(m) in RANK for m in modules if m != "coopload"), \
        sorted({_layer(m) for m in modules} - set(RANK) - {None})


def test_the_finder_finds_a_circle():
    # the detector itself, on a made-up graph: a -> b -> c -> a, and d alone
    mods = {"coopload.a": 0, "coopload.b": 0, "coopload.c": 0, "coopload.d": 0}
    edges = {"coopload.a": [("coopload.b", 1)], "coopload.b": [("coopload.c", 1)],
             "coopload.c": [("coopload.a", 1), ("numpy", 2)], "coopload.d": [("coopload.a", 1)]}
    assert _cycles(mods, edges) == [["coopload.a", "coopload.b", "coopload.c"]]


def test_no_import_cycles():
    modules, edges = _graph()
    cycles = _cycles(modules, edges)
    bad = [c for c in cycles if _pending_package(c) is None]
    assert not bad, "import circles inside coopload:\n" + "\n".join(" <-> ".join(c) for c in bad)
    stale = sorted(set(PENDING_CYCLES_IN) - {_pending_package(c) for c in cycles})
    assert not stale, f"no circle left in {stale}: remove them from PENDING_CYCLES_IN"


def test_imports_go_one_way():
    modules, edges = _graph()
    bad, used = [], set()
    for m, found in edges.items():
        src = _layer(m)
        for target, line in found:
            t = _internal(target, modules)
            dst = None if t is None else _layer(t)
            if t is None or dst is None or dst == src:
                if t == "coopload" and m != "coopload":
                    bad.append(f"{m}:{line} imports coopload/__init__ (the public API, top of the graph)")
                continue
            if src is None:  # coopload/__init__.py: the public API re-exports every layer
                continue
            if RANK[dst] < RANK[src]:
                continue
            if (m, t) in PENDING_LAYER_EDGES:
                used.add((m, t))
                continue
            bad.append(f"{m}:{line} ({src}, rank {RANK[src]}) imports {t} ({dst}, rank {RANK[dst]})")
    assert not bad, "imports against the layer order:\n" + "\n".join(sorted(set(bad)))
    stale = sorted(set(PENDING_LAYER_EDGES) - used)
    assert not stale, f"these imports are gone: remove them from PENDING_LAYER_EDGES: {stale}"


def _third_party(found) -> set[str]:
    return {t.split(".")[0] for t, _ in found if not t.startswith("coopload")}


def test_core_imports_nothing_above_it():
    modules, edges = _graph()
    bad = []
    for m, found in edges.items():
        if _layer(m) != "core":
            continue
        for target, line in found:
            t = _internal(target, modules)
            if t is not None and _layer(t) not in ("core", "settings"):
                bad.append(f"{m}:{line} imports {t}")
            if target.split(".")[0] in NOT_IN_CORE:
                bad.append(f"{m}:{line} imports {target}")
    assert not bad, "\n".join(bad)


def _loaded_after(statement: str) -> set[str]:
    code = f"import sys\n{statement}\nprint(' '.join(sorted({{m.split('.')[0] for m in sys.modules}})))"
    out = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True, timeout=120, check=True)
    return set(out.stdout.split())


def test_importing_the_core_loads_no_transport_store_or_schema():
    loaded = _loaded_after("import coopload.core; from coopload.core.allocator import Allocator; "
                           "import coopload.core.diagnose, coopload.core.solvers")
    assert not loaded & set(NOT_IN_CORE), sorted(loaded & set(NOT_IN_CORE))


def test_importing_coopload_is_light():
    # the public API loads FastAPI, MuJoCo, Ray, SQLAlchemy and Pinocchio only when a name needs them
    loaded = _loaded_after("import coopload; coopload.Allocator; coopload.ArmConfig; coopload.Allocation")
    heavy = {"fastapi", "starlette", "uvicorn", "mujoco", "ray", "sqlalchemy", "pinocchio", "pydantic"}
    assert not loaded & heavy, sorted(loaded & heavy)


def test_the_service_loads_the_store_and_the_sanitiser_when_asked():
    # SQLAlchemy and defusedxml: only when a name is not bundled, or a description is registered
    loaded = _loaded_after("import coopload.service.allocate, coopload.streaming.session, coopload.capacity.polytope")
    assert not loaded & {"sqlalchemy", "defusedxml", "fastapi"}, sorted(loaded & {"sqlalchemy", "defusedxml", "fastapi"})


def test_the_allocation_schema_builds_no_robot_model_at_import():
    code = ("import coopload.service.schemas.allocation\n"
            "from coopload.robots import library\n"
            "print(len(library._models))")
    out = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True, timeout=120, check=True)
    assert out.stdout.split()[-1] == "0", out.stdout


def test_public_api_names():
    code = ("import coopload\n"
            "missing = [n for n in coopload.__all__ if getattr(coopload, n, None) is None]\n"
            "print(len(coopload.__all__), missing)")
    out = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True, timeout=300, check=True)
    assert out.stdout.split()[1:] == ["[]"], out.stdout
    import coopload

    for name in ("Allocator", "ArmConfig", "Allocation", "allocate", "AllocationRequest", "Session",
                 "RequestError", "CapacityModel", "Client", "RobotSource"):
        assert name in coopload.__all__ and name in dir(coopload)
    from coopload import Allocator, Session
    from coopload.core.allocator import Allocator as core_allocator
    from coopload.streaming.session import Session as streaming_session

    assert Allocator is core_allocator and Session is streaming_session
    with pytest.raises(AttributeError, match="no attribute 'Nope'"):
        coopload.Nope  # noqa: B018


#: The solver packages: imported by core/solvers/ only (each backend, and direct.py for the code that
#: drives a solver itself), so that solver knowledge lives in one folder.
SOLVER_PACKAGES = ("daqp", "clarabel", "osqp", "proxsuite", "piqp", "quadprog", "casadi", "highspy",
                   "scipy.optimize._highspy")


def test_solver_packages_are_reached_through_core_solvers():
    modules, edges = _graph()
    bad = [f"{m}:{line} imports {target}" for m, found in edges.items()
           if not m.startswith("coopload.core.solvers")
           for target, line in found
           if target.split(".")[0] in SOLVER_PACKAGES or target.startswith("scipy.optimize._highspy")]
    assert not bad, "\n".join(bad)
