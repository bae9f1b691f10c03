"""Where a cell's code came from: the commit and uncommitted changes, and a code fingerprint.

**The code that makes a cell** is the package of its domain's module (for
``ohio_opt.problems.vehicle_routing.experiment`` the folder of
``ohio_opt.problems.vehicle_routing``; a domain defined in a top-level module is that one
file) and the packages that compute: ``ohio_opt`` with ``ohio_opt.solvers`` and
``ohio_opt.models``, leaving out ``ohio_opt.experiments`` and ``ohio_opt.cli`` (they run,
store and render cells and make none of their numbers) and ``ohio_opt.problems`` (the
other domains). :func:`code_paths` lists those folders and files.

:func:`code_fingerprint` hashes that code: every Python file by its syntax tree without
docstrings (so comments, docstrings and layout do not count) and every other file (data
such as a scenario's JSON) by its bytes, each named by its package and its path inside it
(so an installed copy fingerprints as the checkout it came from). It needs no git; it is
memoised per file on size and modification time, so asking again costs a ``stat`` per file.

:func:`tree_state` asks git about the repository that holds the domain's code: ``HEAD``,
and the uncommitted changes under :func:`code_paths` (modified, staged, deleted, and files
git does not track yet); changes elsewhere (the results store, READMEs, tests) do not make
a cell's code dirty. Outside a git checkout (an installed package, or no ``git``) the
commit is None and ``reason`` says why.
"""

from __future__ import annotations

import ast
import hashlib
import importlib.util
import os
import subprocess
import sys
from collections.abc import Sequence
from dataclasses import dataclass
from pathlib import Path
from typing import Any

__all__ = ["TreeState", "code_paths", "code_fingerprint", "tree_state"]

_CORE = ("ohio_opt", "ohio_opt.solvers", "ohio_opt.models")
# Inside ohio_opt: packages and modules that make no artefact or score of a cell.
_NOT_CODE = ("ohio_opt.experiments", "ohio_opt.cli", "ohio_opt.problems")
_SKIP_PARTS = ("__pycache__",)
_SKIP_SUFFIXES = (".pyc", ".pyo", ".so.lock")


@dataclass(frozen=True)
class TreeState:
    """What git says about the code of a cell when it starts.

    ``commit`` is the full hash of ``HEAD`` (None outside a git checkout, with ``reason``);
    ``changed`` the uncommitted files under the code's paths, relative to the repository
    root; ``diff_sha256`` the SHA-256 of ``git diff HEAD --binary`` over those paths
    followed by each untracked file's name and bytes (None when clean).
    """

    commit: str | None
    changed: tuple[str, ...] = ()
    diff_sha256: str | None = None
    reason: str = ""
    root: str | None = None

    @property
    def dirty(self) -> bool:
        """Whether the code has uncommitted changes."""
        return bool(self.changed)

    def to_dict(self) -> dict[str, Any]:
        """The record's ``provenance`` fields for this state."""
        out: dict[str, Any] = {"commit": self.commit, "dirty": self.dirty}
        if self.commit is None:
            out["commit_reason"] = self.reason
        if self.dirty:
            out["diff_sha256"] = self.diff_sha256
            out["changed_files"] = list(self.changed)
        return out


def _module_file(module: str) -> Path | None:
    mod = sys.modules.get(module)
    where = getattr(mod, "__file__", None)
    if where:
        return Path(where).resolve()
    try:
        spec = importlib.util.find_spec(module)
    except (ImportError, ValueError):
        return None
    if spec is None or not spec.origin or spec.origin in ("built-in", "frozen"):
        return None
    return Path(spec.origin).resolve()


def _package_dir(name: str) -> Path | None:
    try:
        spec = importlib.util.find_spec(name)
    except (ImportError, ValueError):
        return None
    if spec is None or not spec.submodule_search_locations:
        return None
    return Path(next(iter(spec.submodule_search_locations))).resolve()


def code_paths(module: str) -> list[tuple[str, Path]]:
    """``(label, path)`` of the code that makes the cells of a domain defined in ``module``.

    The first entry is the domain's own code (its package's folder, or its module's file
    when the module is top-level); then the folders of ``ohio_opt``, ``ohio_opt.solvers``
    and ``ohio_opt.models``. ``label`` is the package's (or module's) dotted name.
    """
    out: list[tuple[str, Path]] = []
    file = _module_file(module)
    if file is not None:
        if file.name == "__init__.py":
            out.append((module, file.parent))
        elif "." in module:
            out.append((module.rsplit(".", 1)[0], file.parent))
        else:
            out.append((module, file))
    for name in _CORE:
        folder = _package_dir(name)
        if folder is not None and all(folder != p for _, p in out):
            out.append((name, folder))
    return out


def _excluded() -> list[Path]:
    out = []
    for name in _NOT_CODE:
        folder = _package_dir(name)
        if folder is not None:
            out.append(folder)
        else:
            file = _module_file(name)
            if file is not None:
                out.append(file)
    return out


def _files(paths: Sequence[tuple[str, Path]]) -> list[tuple[str, Path]]:
    """Every file of ``paths`` as ``(label/relative path, path)``, sorted.

    The exclusions (:data:`_NOT_CODE`) apply to the core packages' folders, not to the
    domain's own code (the first entry), which may lie inside ``ohio_opt.problems``.
    """
    skip = _excluded()
    out: list[tuple[str, Path]] = []
    for k, (label, root) in enumerate(paths):
        found = [root] if root.is_file() else sorted(p for p in root.rglob("*") if p.is_file())
        for path in found:
            if any(part in _SKIP_PARTS for part in path.parts) or path.name.endswith(
                    _SKIP_SUFFIXES):
                continue
            if k > 0 and any(_within(path, s) for s in skip):
                continue
            rel = path.name if root.is_file() else path.relative_to(root).as_posix()
            out.append((f"{label}/{rel}", path))
    return sorted(out)


def _within(path: Path, folder: Path) -> bool:
    return path == folder or folder in path.parents


_DIGESTS: dict[Path, tuple[int, int, str]] = {}


def _strip_docstrings(tree: ast.AST) -> ast.AST:
    for node in ast.walk(tree):
        body = getattr(node, "body", None)
        if (isinstance(node, (ast.Module, ast.ClassDef, ast.FunctionDef, ast.AsyncFunctionDef))
                and isinstance(body, list) and body and isinstance(body[0], ast.Expr)
                and isinstance(body[0].value, ast.Constant)
                and isinstance(body[0].value.value, str)):
            node.body = body[1:] or [ast.Pass()]  # type: ignore[attr-defined]
    return tree


def _digest(path: Path) -> str:
    st = path.stat()
    seen = _DIGESTS.get(path)
    if seen is not None and seen[:2] == (st.st_size, st.st_mtime_ns):
        return seen[2]
    data = path.read_bytes()
    if path.suffix == ".py":
        try:
            text = ast.dump(_strip_docstrings(ast.parse(data)))
            data = b"ast:" + text.encode()
        except (SyntaxError, ValueError):
            pass  # hashed as bytes: a file that does not parse still has an identity
    digest = hashlib.sha256(data).hexdigest()
    _DIGESTS[path] = (st.st_size, st.st_mtime_ns, digest)
    return digest


def code_fingerprint(module: str) -> str:
    """16 hex digits naming the code that makes a domain's cells (see the module's text).

    Equal for two trees whose code differs only in comments, docstrings or layout;
    different when any statement, or a data file, of that code differs.
    """
    h = hashlib.sha256()
    for name, path in _files(code_paths(module)):
        h.update(name.encode() + b"\0" + _digest(path).encode() + b"\n")
    return h.hexdigest()[:16]


def _git(args: Sequence[str], cwd: Path) -> bytes:
    return subprocess.run(["git", *args], cwd=cwd, capture_output=True, timeout=30,
                          check=True).stdout


def _porcelain(out: bytes) -> list[str]:
    """The paths of ``git status --porcelain -z`` (a rename's source path is dropped)."""
    entries = out.split(b"\0")
    files: list[str] = []
    k = 0
    while k < len(entries):
        entry = entries[k]
        k += 1
        if len(entry) < 4:
            continue
        status, path = entry[:2], entry[3:].decode(errors="replace")
        files.append(path)
        if b"R" in status or b"C" in status:
            k += 1  # the next entry is the rename's source
    return files


def tree_state(module: str) -> TreeState:
    """The commit and uncommitted changes of the code of a domain defined in ``module``."""
    paths = code_paths(module)
    if not paths:
        return TreeState(None, reason=f"the domain's module {module!r} has no file")
    first = paths[0][1]
    where = first if first.is_dir() else first.parent
    env_git = os.environ.get("GIT_DIR")
    try:
        root = Path(_git(["rev-parse", "--show-toplevel"], where).decode().strip())
    except FileNotFoundError:
        return TreeState(None, reason="git is not installed")
    except (OSError, subprocess.SubprocessError):
        return TreeState(None, reason=f"{where} is not in a git checkout (an installed "
                                      "package?)" + (" (GIT_DIR is set)" if env_git else ""))
    try:
        head = _git(["rev-parse", "--verify", "HEAD"], root).decode().strip()
    except (OSError, subprocess.SubprocessError):
        return TreeState(None, reason=f"the git repository {root} has no commit yet",
                         root=str(root))
    own = paths[0][1]
    inside = [p.relative_to(root).as_posix() or "." for _, p in paths if _within(p, root)]
    # Excluded folders inside the repository, except one holding the domain's own code.
    skip = [f":(exclude){p.relative_to(root).as_posix()}" for p in _excluded()
            if _within(p, root) and not _within(own, p)]
    spec = [*inside, *skip]
    try:
        status = _git(["status", "--porcelain=v1", "-z", "--untracked-files=all", "--", *spec],
                      root)
        changed = sorted(set(_porcelain(status)))
        if not changed:
            return TreeState(head, root=str(root))
        h = hashlib.sha256(_git(["diff", "HEAD", "--binary", "--", *spec], root))
        untracked = _git(["ls-files", "-z", "--others", "--exclude-standard", "--", *spec],
                         root).decode(errors="replace").split("\0")
    except (OSError, subprocess.SubprocessError) as err:
        return TreeState(head, reason=f"git status failed: {err}", root=str(root))
    for rel in sorted(u for u in untracked if u and (root / u).is_file()):
        h.update(b"\0untracked:" + rel.encode() + b"\0" + (root / rel).read_bytes())
    return TreeState(head, tuple(changed), h.hexdigest(), root=str(root))
