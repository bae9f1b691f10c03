"""Provenance per cell: its own commit, dirty trees refused or recorded, code-keyed shared
artefacts, reuse recorded, and the stored records' provenance issues."""

from __future__ import annotations

import hashlib
import importlib
import json
import os
import subprocess

import pytest
from toy_domain import DOMAIN as TOY

from ohio_opt.cli import main
from ohio_opt.errors import InputError
from ohio_opt.experiments import CellContext, CellOutcome, Store, provenance, register, run_cells
from ohio_opt.experiments.provenance import code_fingerprint, tree_state
from ohio_opt.experiments.store import audit, mark_provenance

domain_module = importlib.import_module("ohio_opt.experiments.domain")

DOMAIN_SOURCE = '''
"""A domain in its own package: one row, one column, cells that share a dataset."""
from ohio_opt.experiments import CellOutcome, Domain, Preset

HOOK = None  # called with each cell once it has run (the tests commit from it)
BUILDS = []


class Small(Domain):
    name = "{name}"
    rows = ("r",)
    columns = ("OHIO BC",)
    presets = {{"quick": Preset("quick", {{"n": 2}}, seeds=(0, 1, 2))}}

    def grid(self, preset, seeds):
        return [self.cell("r", "OHIO BC", "OHIO", "BC", s, preset) for s in seeds]

    def run_cell(self, cell, context):
        data = context.shared(("data", "r"), lambda: BUILDS.append(cell.id) or {{"v": 1.0}})
        if HOOK is not None:
            HOOK(cell)
        return CellOutcome(scores=[data["v"] + cell.seed] * context.budget["n"])


DOMAIN = Small()
'''


def _git(repo, *args):
    return subprocess.run(["git", "-c", "user.name=t", "-c", "user.email=t@example.org",
                           "-c", "commit.gpgsign=false", *args], cwd=repo, check=True,
                          capture_output=True, text=True).stdout.strip()


def _package(tmp_path, monkeypatch, name, *, git=True):
    """A package ``<name>`` with a domain ``<name>`` in ``tmp_path/repo``, imported and
    registered; with ``git`` the folder is a repository with it committed."""
    repo = tmp_path / "repo"
    (repo / name).mkdir(parents=True)
    (repo / name / "__init__.py").write_text("")
    (repo / name / "experiment.py").write_text(DOMAIN_SOURCE.format(name=name))
    (repo / "README.md").write_text("notes\n")
    monkeypatch.setenv("GIT_CEILING_DIRECTORIES", str(tmp_path))
    if git:
        _git(repo, "init", "-q")
        _git(repo, "add", ".")
        _git(repo, "commit", "-q", "-m", "first")
    monkeypatch.syspath_prepend(str(repo))
    mod = importlib.import_module(f"{name}.experiment")
    monkeypatch.setattr(mod, "HOOK", None)
    register(mod.DOMAIN)
    monkeypatch.delenv("OHIO_ALLOW_DIRTY", raising=False)
    # Only the package's own code: ohio_opt's may change meanwhile in a development tree.
    monkeypatch.setattr(provenance, "_CORE", ())
    return repo, mod


def _records(store, name):
    return {r.cell.seed: r for r in store.records(name, "quick")}


def test_each_cell_records_the_commit_at_its_own_start(tmp_path, monkeypatch):
    repo, mod = _package(tmp_path, monkeypatch, "prov_commits")
    first = _git(repo, "rev-parse", "HEAD")
    heads = []

    def commit_meanwhile(cell):  # another commit lands while the grid runs
        _git(repo, "commit", "-q", "--allow-empty", "-m", f"after {cell.seed}")
        heads.append(_git(repo, "rev-parse", "HEAD"))

    monkeypatch.setattr(mod, "HOOK", commit_meanwhile)
    store = Store(tmp_path / "results")
    report = run_cells(mod.DOMAIN.cells("quick"), store=store, progress=False,
                       cache=tmp_path / "cache")
    assert report.ok, report.summary()
    recs = _records(store, "prov_commits")
    assert [recs[s].info["commit"] for s in (0, 1, 2)] == [first, heads[0], heads[1]]
    assert len({first, *heads}) == 4
    for seed in (0, 1, 2):
        prov = recs[seed].provenance
        assert prov["per_cell"] and prov["commit"] == recs[seed].info["commit"]
        assert prov["dirty"] is False and "changed_files" not in prov
        assert prov["code"] == code_fingerprint("prov_commits.experiment")
        assert recs[seed].provenance_ok, recs[seed].provenance_issues
    # The run started at the first commit: the later cells say so.
    assert "run_commit" not in recs[0].provenance
    assert recs[1].provenance["run_commit"] == recs[2].provenance["run_commit"] == first


def test_a_cell_from_uncommitted_code_is_refused_unless_allowed(tmp_path, monkeypatch, capsys):
    repo, mod = _package(tmp_path, monkeypatch, "prov_dirty")
    store = Store(tmp_path / "results")
    cells = mod.DOMAIN.cells("quick", seeds=1)
    # Changes outside the domain's code (notes, the results store) do not count.
    (repo / "README.md").write_text("more notes\n")
    (repo / "scratch.txt").write_text("x\n")
    assert not tree_state("prov_dirty.experiment").dirty
    # A changed module and a new, untracked one do.
    with open(repo / "prov_dirty" / "experiment.py", "a") as fh:
        fh.write("\nEXTRA = 1\n")
    (repo / "prov_dirty" / "helper.py").write_text("X = 2\n")
    with pytest.raises(InputError, match=r"uncommitted changes.*Commit the changes, or pass "
                                         r"allow_dirty=True"):
        run_cells(cells, store=store, progress=False, cache=tmp_path / "cache")
    assert not store.records("prov_dirty")
    assert main(["run", "prov_dirty", "--preset", "quick", "--seeds", "1", "--quiet",
                 "--results", str(tmp_path / "results")]) == 2
    assert "--allow-dirty" in capsys.readouterr().err
    assert not store.records("prov_dirty")
    # Asked for, it is stored with the diff's hash and the changed files.
    assert main(["run", "prov_dirty", "--preset", "quick", "--seeds", "1", "--quiet",
                 "--allow-dirty", "--results", str(tmp_path / "results")]) == 0
    (rec,) = store.records("prov_dirty")
    prov = rec.provenance
    assert prov["dirty"] is True and rec.info["commit"] == _git(repo, "rev-parse", "HEAD")
    assert prov["changed_files"] == ["prov_dirty/experiment.py", "prov_dirty/helper.py"]
    diff = subprocess.run(["git", "diff", "HEAD", "--binary", "--", "prov_dirty"], cwd=repo,
                          capture_output=True, check=True).stdout
    want = hashlib.sha256(diff)
    want.update(b"\0untracked:prov_dirty/helper.py\0X = 2\n")
    assert prov["diff_sha256"] == want.hexdigest()
    assert not rec.provenance_ok
    assert any("uncommitted changes (prov_dirty/experiment.py" in i
               for i in rec.provenance_issues)


def test_outside_a_git_checkout_the_reason_is_recorded_and_nothing_is_refused(
        tmp_path, monkeypatch):
    _, mod = _package(tmp_path, monkeypatch, "prov_nogit", git=False)
    store = Store(tmp_path / "results")
    report = run_cells(mod.DOMAIN.cells("quick", seeds=1), store=store, progress=False,
                       cache=tmp_path / "cache")
    assert report.ok, report.summary()
    (rec,) = store.records("prov_nogit")
    assert rec.info["commit"] is None and rec.provenance["commit"] is None
    assert "not in a git checkout" in rec.provenance["commit_reason"]
    assert rec.provenance_issues == ["no commit: " + rec.provenance["commit_reason"]]


def test_shared_artefacts_are_keyed_with_the_code_not_its_comments(tmp_path, monkeypatch):
    repo, mod = _package(tmp_path, monkeypatch, "prov_code", git=False)
    source = repo / "prov_code" / "experiment.py"
    module = "prov_code.experiment"
    cell = mod.DOMAIN.cells("quick")[0]

    def artefact():
        ctx = CellContext(cell, mod.DOMAIN.preset("quick"), root=tmp_path / "cache",
                          code=code_fingerprint(module))
        ctx.shared(("data", "r"), lambda: {"v": 1.0})
        return ctx.code, sorted(p.name for p in ctx.cache_dir.glob("data-r-*")
                                if p.suffix != ".json")

    def edit(text):
        source.write_text(text)
        st = source.stat()
        os.utime(source, ns=(st.st_atime_ns, st.st_mtime_ns + 10**9))

    code0, files0 = artefact()
    assert len(files0) == 1
    original = source.read_text()
    # Comments, docstrings and layout are not code: the same artefact.
    edit(original.replace('"""A domain in its own package', '"""Another docstring') +
         "\n\n# a comment\n")
    assert artefact() == (code0, files0)
    # A changed statement is: the artefact is built afresh under another name.
    edit(original.replace('{"v": 1.0}', '{"v": 2.0}'))
    code1, files1 = artefact()
    assert code1 != code0 and len(files1) == 2 and files0[0] in files1
    # So is a new data file of the domain's package.
    (repo / "prov_code" / "table.json").write_text("{}")
    assert artefact()[0] not in (code0, code1)
    # The key file still holds the key alone; the builder is written beside it.
    (key,) = {p.read_text() for p in (tmp_path / "cache" / "prov-code" / "shared").glob(
        "*.key.json")}
    assert json.loads(key) == ["data", "r"]
    built = [json.loads(p.read_text()) for p in (tmp_path / "cache" / "prov-code" /
                                                 "shared").glob("*.built.json")]
    assert {b["code"] for b in built} >= {code0, code1} and {b["cell"] for b in built} == {
        cell.id}


def test_a_record_says_which_cell_built_what_it_reused(tmp_path, monkeypatch):
    store = Store(tmp_path / "results")
    first, second = TOY.cells("quick", rows=["easy"], columns=["OHIO BC"])
    kw = dict(store=store, progress=False, cache=tmp_path / "cache", domains={"toy": TOY},
              allow_dirty=True)
    assert run_cells([first, second], **kw).ok
    recs = {r.cell: r for r in store.records("toy", "quick")}
    assert recs[first].provenance["reused"] == []
    (reused,) = recs[second].provenance["reused"]
    assert reused["key"] == ["data", "easy"]
    built_by = reused["built_by"]
    assert built_by["cell"] == first.id and built_by["pid"] == os.getpid()
    assert built_by["code"] == recs[first].provenance["code"]
    assert "commit" in built_by and built_by["seconds"] >= 0
    # Another process loads it from disk: reused too, even by the cell that built it.
    monkeypatch.setattr(domain_module, "_PROCESS_MEMO", {})
    ctx = CellContext(first, TOY.preset("quick"), root=tmp_path / "cache",
                      code=recs[first].provenance["code"])
    monkeypatch.setattr(os, "getpid", lambda: -1)
    ctx.shared(("data", "easy"), lambda: pytest.fail("the artefact was built again"))
    assert [r["built_by"]["cell"] for r in ctx.reused] == [first.id]


def _legacy(cell, **info):
    from ohio_opt.experiments import CellRecord

    return CellRecord(cell, CellOutcome(scores=[1.0], metrics=info.pop("metrics", {})),
                      info.pop("wall", 10.0), info)


def test_older_records_issues_and_the_git_audit(tmp_path, monkeypatch, capsys):
    repo, mod = _package(tmp_path, monkeypatch, "prov_audit")
    with_code = _git(repo, "rev-parse", "HEAD")
    (repo / "prov_audit" / "experiment.py").rename(repo / "moved.py")
    _git(repo, "add", "-A")
    _git(repo, "commit", "-q", "-m", "without the domain's file")
    without = _git(repo, "rev-parse", "HEAD")
    (repo / "moved.py").rename(repo / "prov_audit" / "experiment.py")
    _git(repo, "add", "-A")
    _git(repo, "commit", "-q", "-m", "back")
    versions = {"numpy": "2"}
    cells = mod.DOMAIN.cells("quick")
    store = Store(tmp_path / "results")
    store.write(_legacy(cells[0], commit=with_code, versions=versions))
    store.write(_legacy(cells[1], commit=f"{without} (with uncommitted changes)",
                        versions=None, metrics={"train_seconds": {"a": 15.0, "b": 10.0}}))
    store.write(_legacy(cells[2], commit="0123456789abcdef", versions=versions))
    found = {rec.cell.seed: issues for rec, issues in audit(store, "prov_audit")}
    assert found[0] == []
    assert found[1] == [
        f"run from a tree with uncommitted changes at {without[:12]} (which changes was not "
        "recorded)", "no package versions recorded",
        "its training took 25 s, more than twice the cell's 10 s: another cell or process "
        "trained it, and the record does not say which",
        f"its commit {without[:12]} lacks prov_audit/experiment.py, the domain's code (not "
        "yet committed when the cell ran)"]
    assert found[2] == ["its commit 0123456789ab is not in this repository"]
    assert main(["results", "audit", "prov_audit", "--results", str(tmp_path / "results")]) == 0
    out = capsys.readouterr().out
    assert f"{store.path(cells[0])}: ok" in out and "lacks prov_audit/experiment.py" in out
    assert "2 of 3 record(s) of 'prov_audit' have provenance issues." in out
    # Written into the records, the findings need no git to be read back.
    before = {p: json.loads(p.read_text()) for p in (tmp_path / "results").rglob("*.json")}
    assert len(mark_provenance(store, "prov_audit")) == 3
    assert mark_provenance(store, "prov_audit") == []
    for path, data in before.items():
        after = json.loads(path.read_text())
        assert {k: v for k, v in after.items() if k != "provenance"} == data
    monkeypatch.setenv("PATH", "")
    recs = _records(store, "prov_audit")
    assert [recs[s].provenance_issues for s in (0, 1, 2)] == [found[0], found[1], found[2]]
    assert recs[0].provenance_ok and not recs[1].provenance_ok


def test_the_stored_records_carry_their_provenance_issues():
    # When marked (86d1d41): of 269 records, 125 ran from uncommitted changes, 108 have no
    # package versions, 22 vehicle-routing records name a commit (1ff9930) without the
    # domain's experiment file (and 15 Door-expert records one, 4e73bc3, without
    # expert_data.py), 21 were trained by another cell or process. Records rerun
    # since carry per-cell provenance instead; every older one must be marked.
    store = Store("results")
    older = 0
    for name in ("reacher", "robosuite", "robosuite_door_expert", "supply_chain",
                 "vehicle_routing", "vehicle_routing_transfer"):
        for rec in store.records(name):
            if rec.provenance.get("per_cell"):
                continue
            older += 1
            assert "incomplete" in rec.provenance, store.path(rec.cell)
            issues = " | ".join(rec.provenance_issues)
            commit = rec.info.get("commit") or ""
            assert ("uncommitted changes" in issues) == ("uncommitted" in commit)
            assert ("no package versions" in issues) == (not rec.info.get("versions"))
            lacks = "lacks problems/vehicle_routing/experiment.py" in issues
            assert lacks == (name == "vehicle_routing" and commit.startswith("1ff99306"))
            train = rec.outcome.metrics.get("train_seconds")
            train = sum(train.values()) if isinstance(train, dict) else (train or 0.0)
            train += rec.outcome.metrics.get("pretrain_seconds") or 0.0
            assert ("another cell or process trained it" in issues) == (
                train > 2 * rec.wall_seconds)
            assert rec.provenance_ok == (not issues)
    assert older > 0
