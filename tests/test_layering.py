"""The packages import one way (issue 20). Every module of effvla_jax, mjx_tasks and perturbations is read
with `ast` (imports inside functions and `if TYPE_CHECKING:` blocks included, relative imports resolved)
and each import of a project module is an edge between two files. Asserted:

    effvla_jax          imports nothing of the project outside itself (directly or through another file)
    mjx_tasks.assets    imports nothing of the project outside itself
    mjx_tasks.sim       imports only assets
    mjx_tasks.expert    imports only assets and sim
    mjx_tasks.fidelity  imports only assets, sim and expert
    perturbations       imports only mjx_tasks.assets and mjx_tasks.sim
    mjx_tasks.eval      the top: assets, sim, expert, perturbations, effvla_jax (the effvla policy adapter)
and only mjx_tasks.eval imports perturbations; every mjx_tasks module lives in one of those subpackages;
no import cycle between files, nor between packages; and a function-local import of a project module is
one listed in LOCAL_IMPORTS with the heavy or optional dependency it defers (none today; a local import
hides no cycle from this test, whose cycle check reads them too). The scripts (train.py, eval.py, bench/,
tools/) may import anything.
"""
from __future__ import annotations

import ast
from collections import defaultdict
from pathlib import Path

ROOT = Path(__file__).resolve().parents[1]
PACKAGES = ("effvla_jax", "mjx_tasks", "perturbations")

# Module prefix -> layer (the longest matching prefix wins), and the layers each layer may import.
LAYERS = {
    "effvla_jax": "effvla_jax",
    "mjx_tasks.assets": "assets",
    "mjx_tasks.sim": "sim",
    "mjx_tasks.expert": "expert",
    "mjx_tasks.fidelity": "fidelity",
    "mjx_tasks.eval": "eval",
    "perturbations": "perturbations",
}
ALLOWED = {
    "effvla_jax": {"effvla_jax"},
    "assets": {"assets"},
    "sim": {"assets", "sim"},
    "expert": {"assets", "sim", "expert"},
    "fidelity": {"assets", "sim", "expert", "fidelity"},
    "perturbations": {"assets", "sim", "perturbations"},
    "eval": {"assets", "sim", "expert", "perturbations", "eval", "effvla_jax"},
}
# `mjx_tasks/__init__.py` (Warp's log level) sits above the layers and imports none of them.
ROOT_PACKAGE = "mjx_tasks"

# Function-local imports of project modules allowed, (importer, imported) -> the heavy or optional dependency
# the import defers. None today: the modules that wrap optional packages (rerun_log, video, reference) import
# those inside their own functions, so importing the modules themselves costs nothing.
LOCAL_IMPORTS: dict[tuple[str, str], str] = {}


# ----------------------------------------------------------------------------- the import graph

def module_files(root: Path = ROOT) -> dict[str, Path]:
    """Module name -> file, for every .py file of the three packages."""
    out = {}
    for pkg in PACKAGES:
        for f in sorted((root / pkg).rglob("*.py")):
            parts = f.relative_to(root).with_suffix("").parts
            if parts[-1] == "__init__":
                parts = parts[:-1]
            out[".".join(parts)] = f
    return out


def _known(name: str, modules: dict[str, Path]) -> str | None:
    """The longest prefix of `name` that is a project module (None: not a project import)."""
    parts = name.split(".")
    for i in range(len(parts), 0, -1):
        if ".".join(parts[:i]) in modules:
            return ".".join(parts[:i])
    return None


def _local_nodes(tree: ast.AST) -> set[int]:
    """ids of the import nodes inside a function or lambda body."""
    local = set()
    for fn in ast.walk(tree):
        if isinstance(fn, (ast.FunctionDef, ast.AsyncFunctionDef, ast.Lambda)):
            for n in ast.walk(fn):
                if isinstance(n, (ast.Import, ast.ImportFrom)):
                    local.add(id(n))
    return local


def imports(root: Path = ROOT) -> list[tuple[str, str, int, bool]]:
    """Every import of a project module: (importer, imported module, line, function-local)."""
    modules = module_files(root)
    edges = []
    for mod, f in modules.items():
        tree = ast.parse(f.read_text(), str(f))
        local = _local_nodes(tree)
        is_pkg = f.name == "__init__.py"
        for n in ast.walk(tree):
            targets = []
            if isinstance(n, ast.Import):
                targets = [_known(a.name, modules) for a in n.names]
            elif isinstance(n, ast.ImportFrom):
                base = n.module or ""
                if n.level:                                   # relative: from the importer's package
                    pkg = mod.split(".") if is_pkg else mod.split(".")[:-1]
                    pkg = pkg[:len(pkg) - (n.level - 1)]
                    base = ".".join(pkg + ([base] if base else []))
                for a in n.names:                             # `from pkg import module` names the module
                    sub = f"{base}.{a.name}"
                    targets.append(sub if sub in modules else _known(base, modules))
            for t in targets:
                if t is not None and t != mod:
                    edges.append((mod, t, n.lineno, id(n) in local))
    return sorted(set(edges))


def layer(module: str) -> str | None:
    best = None
    for prefix, name in LAYERS.items():
        if (module == prefix or module.startswith(prefix + ".")) and (best is None or len(prefix) > len(best[0])):
            best = (prefix, name)
    return best[1] if best else None


def _fmt(edges) -> str:
    return "\n  ".join(f"{a} -> {b} (line {line}{', in a function' if loc else ''})" for a, b, line, loc in edges)


def _broken(importer_layer: str, root: Path = ROOT) -> list[tuple[str, str, int, bool]]:
    """Edges from modules of `importer_layer` to a project module outside the layers it may import."""
    return [e for e in imports(root) if layer(e[0]) == importer_layer and layer(e[1]) not in ALLOWED[importer_layer]]


def _cycles(graph: dict[str, set[str]]) -> list[list[str]]:
    """Strongly connected components with more than one node (Tarjan)."""
    index, low, stack, on, out, counter = {}, {}, [], set(), [], [0]

    def visit(v):
        index[v] = low[v] = counter[0]
        counter[0] += 1
        stack.append(v)
        on.add(v)
        for w in sorted(graph.get(v, ())):
            if w not in index:
                visit(w)
                low[v] = min(low[v], low[w])
            elif w in on:
                low[v] = min(low[v], index[w])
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

    for v in sorted(graph):
        if v not in index:
            visit(v)
    return out


# ----------------------------------------------------------------------------- the rules

def test_the_walk_sees_the_packages():
    modules = module_files()
    assert {"effvla_jax.policy", "perturbations.cells", ROOT_PACKAGE} <= set(modules)
    assert len(imports()) > 100


def test_the_walk_resolves_relative_and_function_local_imports(tmp_path):
    files = {"effvla_jax/__init__.py": "", "effvla_jax/m.py": "def f():\n    from mjx_tasks.sim import env\n",
             "mjx_tasks/__init__.py": "", "mjx_tasks/assets/__init__.py": "",
             "mjx_tasks/assets/a.py": "from ..sim import env\nfrom .. import eval as e\n",
             "mjx_tasks/sim/__init__.py": "", "mjx_tasks/sim/env.py": "from . import other\nfrom .other import X\n",
             "mjx_tasks/sim/other.py": "import mjx_tasks.sim.env\nX = 1\n", "mjx_tasks/eval/__init__.py": "",
             "perturbations/__init__.py": ""}
    for name, text in files.items():
        (tmp_path / name).parent.mkdir(parents=True, exist_ok=True)
        (tmp_path / name).write_text(text)
    assert {(a, b, loc) for a, b, _, loc in imports(tmp_path)} == {
        ("effvla_jax.m", "mjx_tasks.sim.env", True), ("mjx_tasks.assets.a", "mjx_tasks.sim.env", False),
        ("mjx_tasks.assets.a", "mjx_tasks.eval", False), ("mjx_tasks.sim.env", "mjx_tasks.sim.other", False),
        ("mjx_tasks.sim.other", "mjx_tasks.sim.env", False)}
    assert [e[:2] for e in _broken("assets", tmp_path)] == [("mjx_tasks.assets.a", "mjx_tasks.eval"),
                                                            ("mjx_tasks.assets.a", "mjx_tasks.sim.env")]
    graph = defaultdict(set)
    for a, b, _, _ in imports(tmp_path):
        graph[a].add(b)
    assert _cycles(graph) == [["mjx_tasks.sim.env", "mjx_tasks.sim.other"]]


def test_every_mjx_tasks_module_is_in_a_subpackage():
    stray = [m for m in module_files() if m.startswith(ROOT_PACKAGE + ".") and layer(m) is None]
    assert not stray, f"mjx_tasks modules outside assets / sim / expert / fidelity / eval: {stray}"


def test_mjx_tasks_init_imports_nothing_of_the_project():
    bad = [e for e in imports() if e[0] == ROOT_PACKAGE]
    assert not bad, "mjx_tasks/__init__.py imports:\n  " + _fmt(bad)


def test_effvla_jax_imports_nothing_of_the_project():
    edges = imports()
    direct = [e for e in edges if layer(e[0]) == "effvla_jax" and layer(e[1]) != "effvla_jax"]
    # ... nor through another file: what each effvla_jax module reaches.
    graph = defaultdict(set)
    for a, b, _, _ in edges:
        graph[a].add(b)
    reach_out = {}
    for m in [m for m in module_files() if layer(m) == "effvla_jax"]:
        seen, todo = set(), [m]
        while todo:
            for n in graph[todo.pop()] - seen:
                seen.add(n)
                todo.append(n)
        if any(layer(n) != "effvla_jax" for n in seen):
            reach_out[m] = sorted(n for n in seen if layer(n) != "effvla_jax")
    assert not direct and not reach_out, ("effvla_jax imports the simulator side:\n  " + _fmt(direct) +
                                          f"\neffvla_jax modules that reach project modules outside it: {reach_out}")


def test_assets_imports_nothing_of_the_project_outside_itself():
    bad = _broken("assets")
    assert not bad, "mjx_tasks.assets imports:\n  " + _fmt(bad)


def test_sim_imports_only_assets():
    bad = _broken("sim")
    assert not bad, "mjx_tasks.sim imports:\n  " + _fmt(bad)


def test_expert_imports_only_assets_and_sim():
    bad = _broken("expert")
    assert not bad, "mjx_tasks.expert imports:\n  " + _fmt(bad)


def test_fidelity_imports_only_assets_sim_and_expert():
    bad = _broken("fidelity")
    assert not bad, "mjx_tasks.fidelity imports:\n  " + _fmt(bad)


def test_perturbations_imports_only_assets_and_sim():
    bad = _broken("perturbations")
    assert not bad, "perturbations imports:\n  " + _fmt(bad)


def test_eval_imports_only_the_layers_below_it():
    bad = _broken("eval")
    assert not bad, "mjx_tasks.eval imports:\n  " + _fmt(bad)


def test_only_eval_imports_perturbations():
    bad = [e for e in imports() if layer(e[1]) == "perturbations" and layer(e[0]) not in ("perturbations", "eval")]
    assert not bad, "imports of perturbations from outside mjx_tasks.eval:\n  " + _fmt(bad)


def test_no_import_cycle_between_files():
    graph = defaultdict(set)
    for a, b, _, _ in imports():
        graph[a].add(b)
    cycles = _cycles(graph)
    assert not cycles, f"import cycles between files: {cycles}"


def test_no_import_cycle_between_packages():
    def package(m: str) -> str:
        return layer(m) or (ROOT_PACKAGE if m.split(".")[0] == ROOT_PACKAGE else m.split(".")[0])

    graph = defaultdict(set)
    for a, b, _, _ in imports():
        if package(a) != package(b):
            graph[package(a)].add(package(b))
    cycles = _cycles(graph)
    assert not cycles, f"import cycles between packages: {cycles}"


def test_function_local_imports_are_the_listed_ones():
    local = {(a, b) for a, b, _, loc in imports() if loc}
    unlisted = sorted(local - set(LOCAL_IMPORTS))
    assert not unlisted, ("function-local imports of project modules (hoist them, or list them with the heavy or "
                          "optional dependency they defer):\n  " + "\n  ".join(f"{a} -> {b}" for a, b in unlisted))
    stale = sorted(set(LOCAL_IMPORTS) - local)
    assert not stale, f"LOCAL_IMPORTS lists imports that are no longer function-local: {stale}"
