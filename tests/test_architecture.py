"""The layers' arrows (README, "Layout"): who may import whom, and a torch-free core."""

from __future__ import annotations

import ast
import subprocess
import sys
from pathlib import Path

ROOT = Path(__file__).resolve().parents[1]
TORCH_ALLOWED = ("ohio_opt/rl/", "solvers/torch_layers.py")


def imports(path: Path) -> list[str]:
    tree = ast.parse(path.read_text(), filename=str(path))
    out = []
    for node in ast.walk(tree):
        if isinstance(node, ast.Import):
            out.extend(a.name for a in node.names)
        elif isinstance(node, ast.ImportFrom):
            prefix = "." * node.level
            out.append(prefix + (node.module or ""))
    return out


def py_files(folder: str) -> list[Path]:
    return sorted((ROOT / folder).rglob("*.py"))


def test_solvers_import_nothing_else_of_ours():
    for f in py_files("solvers"):
        for name in imports(f):
            if name.startswith("ohio_opt"):
                assert name.startswith("ohio_opt.solvers"), f"{f}: imports {name}"
            assert not name.startswith(".."), f"{f}: relative import out of solvers: {name}"


def test_core_does_not_reach_up_into_models_or_problems():
    for f in py_files("ohio_opt"):
        for name in imports(f):
            assert not name.startswith(("ohio_opt.models", "ohio_opt.problems")), f"{f}: {name}"
            assert not name.startswith(("..models", "..problems", ".models", ".problems")), (
                f"{f}: {name}"
            )


def test_models_do_not_import_problems():
    for f in py_files("models"):
        for name in imports(f):
            assert not name.startswith("ohio_opt.problems"), f"{f}: {name}"


def test_torch_only_where_allowed():
    for folder in ("ohio_opt", "solvers", "models", "problems"):
        for f in py_files(folder):
            rel = f.relative_to(ROOT).as_posix()
            if rel.startswith(TORCH_ALLOWED):
                continue
            for name in imports(f):
                assert name.split(".")[0] != "torch", f"{rel} imports torch"


def test_import_ohio_opt_is_torch_free():
    code = "import sys, ohio_opt, ohio_opt.solvers; print('torch' in sys.modules)"
    out = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True,
                         timeout=60, check=True)
    assert out.stdout.strip() == "False"


def test_one_namespace_is_installed():
    import ohio_opt.models
    import ohio_opt.problems
    import ohio_opt.solvers

    assert Path(ohio_opt.solvers.__file__).parent.name == "solvers"
    assert Path(ohio_opt.models.__file__).parent.name == "models"
    assert Path(ohio_opt.problems.__file__).parent.name == "problems"


# ------------------------------------------------------------------ no import loops

# Packages as the installed distribution maps them (pyproject's package-dir).
PACKAGES = {"ohio_opt": "ohio_opt", "ohio_opt.solvers": "solvers", "ohio_opt.models": "models",
            "ohio_opt.problems": "problems"}

# Known loops, each still to be removed; the test fails once one is gone, so the entry
# does not outlive it.
KNOWN_LOOPS: set[tuple[str, str]] = set()


def module_files() -> dict[str, Path]:
    out = {}
    for pkg, folder in PACKAGES.items():
        for f in py_files(folder):
            parts = list(f.relative_to(ROOT / folder).with_suffix("").parts)
            if parts[-1] == "__init__":
                parts = parts[:-1]
            out[".".join([pkg, *parts])] = f
    return out


def import_graph() -> dict[str, set[str]]:
    """Module -> the package modules it imports: at the top, inside functions, and under
    ``if TYPE_CHECKING:`` (an annotation is a dependency too: the arrows point one way)."""
    files = module_files()
    graph: dict[str, set[str]] = {}
    for name, path in files.items():
        is_pkg = path.name == "__init__.py"
        base = name.split(".") if is_pkg else name.split(".")[:-1]
        edges = set()
        for node in ast.walk(ast.parse(path.read_text(), filename=str(path))):
            if isinstance(node, ast.Import):
                targets = [a.name for a in node.names]
            elif isinstance(node, ast.ImportFrom):
                if node.level:
                    anchor = base[: len(base) - (node.level - 1)]
                    mod = ".".join(anchor + ([node.module] if node.module else []))
                else:
                    mod = node.module or ""
                # ``from pkg import submodule`` imports the submodule.
                subs = [f"{mod}.{a.name}" for a in node.names if f"{mod}.{a.name}" in files]
                targets = subs if subs and len(subs) == len(node.names) else [mod, *subs]
            else:
                continue
            for t in targets:
                while t and t not in files:  # ``import a.b.c`` of a non-module name
                    t = t.rpartition(".")[0]
                if t and t != name:
                    edges.add(t)
        graph[name] = edges
    return graph


def find_cycle(graph: dict[str, set[str]]) -> list[str] | None:
    colour: dict[str, int] = {}
    stack: list[str] = []

    def visit(n: str) -> list[str] | None:
        colour[n] = 1
        stack.append(n)
        for m in sorted(graph.get(n, ())):
            if colour.get(m) == 1:
                return stack[stack.index(m):] + [m]
            if m not in colour:
                found = visit(m)
                if found:
                    return found
        stack.pop()
        colour[n] = 2
        return None

    for n in sorted(graph):
        if n not in colour:
            found = visit(n)
            if found:
                return found
    return None


def test_import_graph_finds_a_loop():
    # The checker itself: a loop through a function-level import is found.
    assert find_cycle({"a": {"b"}, "b": {"c"}, "c": {"a"}}) == ["a", "b", "c", "a"]
    assert find_cycle({"a": {"b"}, "b": set()}) is None
    graph = import_graph()
    assert "ohio_opt.inverse.base" in graph["ohio_opt.inverse.derive"]
    assert "ohio_opt.solvers" in graph["ohio_opt.inverse.implicit"]
    # Function-level imports count, in every package (relabel's Ray path, a domain's).
    assert "ohio_opt._sharding" in graph["ohio_opt.relabel"]
    assert "ohio_opt.problems.reacher.train_experts" in graph[
        "ohio_opt.problems.reacher.experiment"]
    # So do the imports for annotations only.
    for src, dst in _type_checking_edges():
        assert dst in graph[src], (src, dst)


def _type_checking_edges() -> list[tuple[str, str]]:
    """``(module, imported module)`` for the ``if TYPE_CHECKING:`` imports of the tree."""
    files = module_files()
    out = []
    for name, path in files.items():
        for node in ast.walk(ast.parse(path.read_text(), filename=str(path))):
            if not (isinstance(node, ast.If) and "TYPE_CHECKING" in ast.unparse(node.test)):
                continue
            for stmt in node.body:
                if isinstance(stmt, ast.ImportFrom) and stmt.level == 1 and stmt.module:
                    base = name.split(".") if path.name == "__init__.py" else name.split(
                        ".")[:-1]
                    target = ".".join([*base, stmt.module])
                    if target in files:
                        out.append((name, target))
    return out


def test_the_core_never_imports_the_experiment_layer():
    """relabel, evaluate and the rest of the core use helpers below them (Ray sharding in
    ``ohio_opt._sharding``); only the experiment layer itself and the ``ohio`` command
    (a front end) import ``ohio_opt.experiments``."""
    graph = import_graph()
    front = ("ohio_opt.experiments", "ohio_opt.cli")
    core = [m for m in graph
            if m.startswith("ohio_opt") and not m.startswith(
                (*front, "ohio_opt.models", "ohio_opt.problems", "ohio_opt.solvers"))]
    assert "ohio_opt.relabel" in core and "ohio_opt.evaluate" in core
    for m in core:
        up = sorted(t for t in graph[m] if t.startswith("ohio_opt.experiments"))
        assert not up, f"{m} imports {up}"


def test_no_package_module_imports_one_that_imports_it_back():
    graph = import_graph()
    for src, dst in KNOWN_LOOPS:
        assert dst in graph[src], f"{src} -> {dst} is gone: drop it from KNOWN_LOOPS"
        graph[src] = graph[src] - {dst}
    cycle = find_cycle(graph)
    assert cycle is None, "import loop: " + " -> ".join(cycle or [])


def test_every_module_imports():
    import importlib

    for name in module_files():
        if not name.startswith(("ohio_opt.models", "ohio_opt.problems")):  # optional deps
            importlib.import_module(name)


# ------------------------------------------------------------------ the public surface

PUBLIC = [
    "Dynamics", "ExplicitPolicy", "ImplicitPolicy", "derive_inverse", "Hierarchy", "Inverse",
    "InverseResult", "METHODS", "Trajectories", "HighLevelDataset", "relabel",
    "calibrate", "CalibrationResult",
    "ActionSupport", "HierarchicalAgent", "EndToEndAgent", "evaluate", "normalised_score",
    "EvaluationResult", "OhioError", "DeclarationError", "InverseError",
    "MethodNotApplicableError", "InputError", "DatasetError", "IdentifiabilityWarning",
    "__version__",
]


def test_public_surface_is_exactly_the_listed_names():
    import ohio_opt

    assert sorted(ohio_opt.__all__) == sorted(PUBLIC)
    assert len(set(ohio_opt.__all__)) == len(ohio_opt.__all__)
    for name in PUBLIC:
        assert hasattr(ohio_opt, name), name
    public = {n for n in vars(ohio_opt) if not n.startswith("_")}
    # Everything else on the package is a submodule (no stray re-exports).
    import types

    extra = {n for n in public - set(PUBLIC)
             if not isinstance(getattr(ohio_opt, n), types.ModuleType)}
    assert not extra, extra


def test_import_ohio_opt_leaves_out_gymnasium_and_the_implicit_methods():
    code = ("import sys, ohio_opt; print(sorted(m for m in ('torch', 'gymnasium', "
            "'scipy.sparse', 'cvxpy', 'ohio_opt.inverse.implicit') if m in sys.modules))")
    out = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True,
                         timeout=60, check=True)
    assert out.stdout.strip() == "[]"


def test_the_method_table_names_match_METHODS():
    from ohio_opt.inverse import METHODS, registry

    assert METHODS == ("auto", *dict.fromkeys(m.name for m in registry()))
    for m in registry():
        assert m.controllers in ("explicit", "implicit")
        assert callable(m.applies_to) and m.Settings is not None
