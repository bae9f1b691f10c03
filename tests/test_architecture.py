"""The layers' arrows (README, "Layout"): who may import whom, and a torch-free core."""

from __future__ import annotations

import ast
import subprocess
import sys
from pathlib import Path

ROOT = Path(__file__).resolve().parents[1]
TORCH_ALLOWED = ("ohio_opt/rl/", "ohio_opt/agent.py", "solvers/torch_layers.py")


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
