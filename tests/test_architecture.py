"""The layers' arrows (docs/layout.md): who may import whom, and a torch-free core."""

from __future__ import annotations

import ast
import subprocess
import sys
from pathlib import Path

ROOT = Path(__file__).resolve().parents[1]
TORCH_ALLOWED = ("ohio_opt/rl/", "solvers/torch_layers.py")
# Domain modules that run their own torch loop where ``ohio_opt.rl`` has no entry point:
# robosuite's online SAC experts checkpoint SAC's state with ``torch.save``/``torch.load``
# and hand sampled batches to ``SAC.update_sampled`` as tensors. They import torch inside
# functions only, so importing the domain package stays torch-free.
TORCH_INSIDE_FUNCTIONS = ("problems/robosuite/sac_experts.py",)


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


def module_level_imports(path: Path) -> list[str]:
    """The imports ``path`` runs when it is imported: outside every function body."""
    out: list[str] = []

    def visit(node: ast.AST) -> None:
        for child in ast.iter_child_nodes(node):
            if isinstance(child, (ast.FunctionDef, ast.AsyncFunctionDef, ast.Lambda)):
                continue
            if isinstance(child, ast.Import):
                out.extend(a.name for a in child.names)
            elif isinstance(child, ast.ImportFrom):
                out.append("." * child.level + (child.module or ""))
            visit(child)

    visit(ast.parse(path.read_text(), filename=str(path)))
    return out


def test_torch_only_where_allowed():
    for folder in ("ohio_opt", "solvers", "models", "problems"):
        for f in py_files(folder):
            rel = f.relative_to(ROOT).as_posix()
            if rel.startswith(TORCH_ALLOWED):
                continue
            lazy = rel in TORCH_INSIDE_FUNCTIONS
            for name in module_level_imports(f) if lazy else imports(f):
                assert name.split(".")[0] != "torch", f"{rel} imports torch"
    for rel in TORCH_INSIDE_FUNCTIONS:  # each entry still needs its exception
        assert "torch" in {n.split(".")[0] for n in imports(ROOT / rel)}, (
            f"{rel} no longer imports torch: drop it from TORCH_INSIDE_FUNCTIONS")


def test_module_level_imports_skip_function_bodies():
    import tempfile

    with tempfile.TemporaryDirectory() as tmp:
        f = Path(tmp) / "m.py"
        f.write_text("import os\nif True:\n    import json\n"
                     "def g():\n    import torch\nclass C:\n    import re\n")
        assert module_level_imports(f) == ["os", "json", "re"]
        assert "torch" in imports(f)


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
    assert "ohio_opt.inverse.contract" in graph["ohio_opt.inverse.derive"]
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
            "'scipy.sparse', 'cvxpy', 'ohio_opt.inverse.implicit', "
            "'ohio_opt.declarations.forward', 'ohio_opt.declarations.from_cvxpy') "
            "if m in sys.modules))")
    out = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True,
                         timeout=60, check=True)
    assert out.stdout.strip() == "[]"


def test_the_method_table_names_match_METHODS():
    from ohio_opt.inverse import METHODS, registry

    assert METHODS == ("auto", *dict.fromkeys(m.name for m in registry()))
    for m in registry():
        assert m.controllers in ("explicit", "implicit")
        assert callable(m.applies_to) and m.Settings is not None


# ------------------------------------------------------------------ where things live


def test_the_declarations_are_one_subpackage_and_the_old_paths_are_gone():
    import ohio_opt
    from ohio_opt import declarations

    for name in ("Dynamics", "ExplicitPolicy", "ImplicitPolicy"):
        cls = getattr(ohio_opt, name)
        assert cls.__module__.startswith("ohio_opt.declarations."), (name, cls.__module__)
        assert getattr(declarations, name) is cls
    # The boxes of the data flow, one module each.
    for box in ("dynamics", "explicit", "implicit", "from_cvxpy", "forward"):
        assert (ROOT / "ohio_opt" / "declarations" / f"{box}.py").is_file(), box
    # One concept, one file: the former homes hold nothing, not even a re-export.
    for old in ("symbolic.py", "_cvxpy.py", "_implicit.py", "inverse/base.py"):
        assert not (ROOT / "ohio_opt" / old).exists(), old
    old_names = ("ohio_opt.symbolic", "ohio_opt._cvxpy", "ohio_opt._implicit",
                 "ohio_opt.inverse.base")
    users = sorted(
        f"{f.relative_to(ROOT).as_posix()}: {name}"
        for folder in ("ohio_opt", "solvers", "models", "problems", "examples", "benchmarks",
                       "tests")
        for f in py_files(folder) if f.name != "test_architecture.py"
        for name in imports(f)
        if name in old_names or name.startswith(tuple(n + "." for n in old_names)))
    assert users == [], users


def test_inverse_shared_pieces_live_in_one_module_each():
    from ohio_opt.inverse import contract, identifiability, priors, result

    assert result.InverseResult.__module__ == "ohio_opt.inverse.result"
    assert contract.InverseMethod.__module__ == "ohio_opt.inverse.contract"
    assert contract.Batch.__module__ == "ohio_opt.inverse.contract"
    assert identifiability.jacobian_rank.__module__ == "ohio_opt.inverse.identifiability"
    assert priors.goal_uncertainty.__module__ == "ohio_opt.inverse.priors"


def _hand_rolled_int_checks(source: str) -> list[int]:
    """Lines of ``source`` that refuse a value with their own positive-integer check: an ``if``
    whose test combines ``isinstance(x, bool)``, ``isinstance(x, int ...)`` and a comparison
    with a number, and whose body raises (the check ``ohio_opt._validation`` owns)."""
    lines = []
    for node in ast.walk(ast.parse(source)):
        if not (isinstance(node, ast.If) and any(isinstance(s, ast.Raise) for s in node.body)):
            continue
        kinds = set()
        for sub in ast.walk(node.test):
            if (isinstance(sub, ast.Call) and isinstance(sub.func, ast.Name)
                    and sub.func.id == "isinstance" and len(sub.args) == 2):
                text = ast.unparse(sub.args[1])
                if "bool" in text:
                    kinds.add("bool")
                if "int" in text.replace("bool", ""):
                    kinds.add("int")
            elif isinstance(sub, ast.Compare) and any(
                    isinstance(c, ast.Constant) and isinstance(c.value, int)
                    for c in sub.comparators):
                kinds.add("compare")
        if kinds == {"bool", "int", "compare"}:
            lines.append(node.lineno)
    return sorted(set(lines))


# Files that still check integers by hand, each to move to ohio_opt._validation; the test
# fails once one is clean, so the entry does not outlive it.
KNOWN_HAND_ROLLED: set[str] = set()


def test_positive_integer_checks_live_in_one_module():
    # The checker itself: it finds the pattern, and not a type test that refuses nothing.
    bad = "if isinstance(n, bool) or not isinstance(n, int) or n < 1:\n    raise ValueError(n)\n"
    assert _hand_rolled_int_checks(bad) == [1]
    assert _hand_rolled_int_checks(bad.replace("raise ValueError(n)", "n = 1")) == []
    core = [f for f in py_files("ohio_opt") if f.name != "_validation.py"]
    found = {f.relative_to(ROOT).as_posix(): _hand_rolled_int_checks(f.read_text())
             for f in core}
    found = {k: v for k, v in found.items() if v}
    for known in KNOWN_HAND_ROLLED:
        assert known in found, f"{known} is clean: drop it from KNOWN_HAND_ROLLED"
    rest = {k: v for k, v in found.items() if k not in KNOWN_HAND_ROLLED}
    assert not rest, f"hand-rolled integer checks (use ohio_opt._validation): {rest}"


def test_tests_mirror_the_packages():
    # A package of ohio_opt (and models, problems, solvers) has its tests in tests/<name>/,
    # not flat in tests/ under its name.
    packages = [p.name for p in sorted((ROOT / "ohio_opt").iterdir())
                if (p / "__init__.py").is_file()] + list(PACKAGES.values())[1:]
    assert {"declarations", "inverse", "relabel", "rl", "experiments"} <= set(packages)
    for name in packages:
        assert (ROOT / "tests" / name).is_dir(), f"tests/{name}/ is missing"
        flat = sorted(f.name for f in (ROOT / "tests").glob(f"test_{name}*.py"))
        assert not flat, f"move {flat} into tests/{name}/"


def _algorithm_comparisons(source: str) -> list[int]:
    """Lines of ``source`` that compare an ``algo`` / ``algorithm`` (a name or an attribute
    such as ``cell.algorithm``) with ``==`` or ``!=``."""

    def is_algorithm(node: ast.AST) -> bool:
        name = (node.id if isinstance(node, ast.Name)
                else node.attr if isinstance(node, ast.Attribute) else None)
        return name in ("algo", "algorithm")

    lines = []
    for node in ast.walk(ast.parse(source)):
        if (isinstance(node, ast.Compare)
                and any(isinstance(op, (ast.Eq, ast.NotEq)) for op in node.ops)
                and any(is_algorithm(n) for n in (node.left, *node.comparators))):
            lines.append(node.lineno)
    return sorted(set(lines))


def test_domains_do_not_dispatch_on_the_algorithm_name():
    # A learner is built by ohio_opt.rl.make_learner from per-algorithm data (a dict of
    # config overrides by name); whether it trains online is its class's trains_online.
    # The checker itself: it finds each form, and not membership or a lookup by name.
    bad = ('if algo == "BC":\n    x = 1\ny = 2 if cell.algorithm != "SAC" else 3\n'
           'z = "CQL" == algorithm\n')
    assert _algorithm_comparisons(bad) == [1, 3, 4]
    assert _algorithm_comparisons('x = b[f"{algo.lower()}_updates"]\ny = algo in table\n') == []
    found = {}
    for folder in ("problems", "examples"):
        for f in py_files(folder):
            lines = _algorithm_comparisons(f.read_text())
            if lines:
                found[f.relative_to(ROOT).as_posix()] = lines
    assert not found, (
        f"comparisons with the algorithm's name (build learners with ohio_opt.rl.make_learner "
        f"and per-algorithm data; ALGORITHMS[name].trains_online tells SAC apart): {found}")


def _skips_on_import(source: str) -> list[int]:
    """Lines of ``source`` that call ``pytest.importorskip`` (any receiver)."""
    return sorted(node.lineno for node in ast.walk(ast.parse(source))
                  if isinstance(node, ast.Call) and isinstance(node.func, ast.Attribute)
                  and node.func.attr == "importorskip")


def test_no_test_skips_when_a_dependency_is_missing():
    # Every dependency the tests import is installed by `make` (pyproject's dependencies
    # and extras): a missing one must fail the run, not shrink it to a skip.
    assert _skips_on_import("import pytest\ncp = pytest.importorskip('cvxpy')\n") == [2]
    assert _skips_on_import("import cvxpy as cp\n") == []
    found = {f.relative_to(ROOT).as_posix(): _skips_on_import(f.read_text())
             for f in sorted((ROOT / "tests").rglob("*.py"))}
    found = {k: v for k, v in found.items() if v}
    assert not found, f"importorskip hides a missing dependency: {found}"
