"""The experiment layer's interface: cells, presets, domains, the shared cache, the store,
the table."""

from __future__ import annotations

import json
import multiprocessing as mp
import pickle

import numpy as np
import pytest
import toy_domain
from toy_domain import DOMAIN

from ohio_opt.errors import DatasetError, InputError, OhioError
from ohio_opt.experiments import (
    Cell,
    CellContext,
    CellOutcome,
    Options,
    Preset,
    Store,
    build_table,
    domain,
    domains,
    register,
    render_json,
    render_markdown,
    run_cells,
)


def test_cell_id_is_deterministic_filename_safe_and_distinguishes_labels():
    a = Cell("toy", "E2E-10C", "numerical (learned)", "OHIO", "BC", 0, "quick")
    b = Cell("toy", "e2e 10c", "numerical (learned)", "OHIO", "BC", 0, "quick")
    assert a.id == Cell("toy", "E2E-10C", "numerical (learned)", "OHIO", "BC", 0, "quick").id
    assert a.id.startswith("e2e-10c__numerical-learned__ohio-bc__s0__")
    assert all(ch.isalnum() or ch in "-_." for ch in a.id)
    assert a.id != b.id
    assert a.id != Cell("toy", "E2E-10C", "numerical (learned)", "OHIO", "BC", 1, "quick").id
    with_opt = Cell("toy", "E2E-10C", "numerical (learned)", "OHIO", "BC", 0, "quick",
                    {"width": 8})
    assert with_opt.id != a.id and isinstance(with_opt.options, Options)
    assert Cell.from_dict(json.loads(json.dumps(with_opt.to_dict()))) == with_opt
    assert pickle.loads(pickle.dumps(with_opt)) == with_opt
    assert hash(with_opt) == hash(Cell.from_dict(with_opt.to_dict()))


def test_bad_cells_and_presets_are_refused():
    with pytest.raises(InputError, match="JSON scalars"):
        Cell("toy", "r", "c", "OHIO", "BC", 0, "quick", {"x": [1, 2]})
    with pytest.raises(InputError, match="seed"):
        Cell("toy", "r", "c", "OHIO", "BC", "0", "quick")  # type: ignore[arg-type]
    with pytest.raises(InputError, match="non-empty"):
        Cell("toy", "", "c", "OHIO", "BC", 0, "quick")
    with pytest.raises(InputError, match="lower-case"):
        Preset("Quick Run", {})
    with pytest.raises(InputError, match="has no size 'width'"):
        Preset("quick", {"updates": 1})["width"]


def test_domain_cells_filter_and_errors():
    full = DOMAIN.cells("quick")
    assert len(full) == 2 * 2 * 2 and all(c.preset == "quick" for c in full)
    hard = DOMAIN.cells("quick", rows=["hard"], columns=["E2E BC"], seeds=3)
    assert [(c.dataset, c.column, c.seed) for c in hard] == [("hard", "E2E BC", s)
                                                             for s in range(3)]
    assert [c.seed for c in DOMAIN.cells("paper", rows=["easy"], columns=["OHIO BC"],
                                         seeds=[5, 7])] == [5, 7]
    with pytest.raises(InputError, match=r"no row \['medium'\]; choose from \['easy', 'hard'\]"):
        DOMAIN.cells("quick", rows=["medium"])
    with pytest.raises(InputError, match=r"no preset 'huge'; choose from \['paper', 'quick'\]"):
        DOMAIN.cells("huge")


def test_registry_lists_entry_points_and_names_the_known_ones():
    known = domains()
    for name in ("reacher", "supply_chain", "vehicle_routing", "robosuite"):
        assert name in known
    with pytest.raises(OhioError, match="unknown domain 'nope'; known domains: .*reacher"):
        domain("nope")
    register(DOMAIN)
    assert domain("toy") is DOMAIN
    with pytest.raises(InputError, match="Domain instance"):
        register(object())  # type: ignore[arg-type]


def _ctx(tmp_path, cell=None):
    cell = cell or DOMAIN.cells("quick")[0]
    return CellContext(cell, DOMAIN.preset(cell.preset), root=tmp_path / "cache")


def test_context_layout_and_cache_root(tmp_path, monkeypatch):
    cell = DOMAIN.cells("quick")[0]
    ctx = _ctx(tmp_path, cell)
    assert ctx.checkpoint_dir == tmp_path / "cache" / "toy" / "quick" / cell.id
    assert ctx.cache_dir == tmp_path / "cache" / "toy" / "shared"
    assert ctx.budget == {"updates": 3, "episodes": 4, "width": 8, "seeds": [0, 1]}
    monkeypatch.setenv("OHIO_CACHE", str(tmp_path / "elsewhere"))
    assert CellContext(cell, DOMAIN.preset("quick")).checkpoint_dir == (
        tmp_path / "elsewhere" / "experiments" / "toy" / "quick" / cell.id)


def test_shared_builds_once_even_when_two_processes_race(tmp_path):
    root = tmp_path / "cache"
    with mp.get_context("spawn").Pool(2) as pool:
        got = pool.map(toy_domain.race_shared, [(root, ("data", "easy", 3))] * 2)
    assert got == [42, 42]
    shared = root / "toy" / "shared"
    assert (shared / "count.txt").read_text() == "built\n"
    # A different key is a different artefact; the same key in this process is memoised.
    assert toy_domain.race_shared((root, ("data", "hard", 3))) == 42
    assert (shared / "count.txt").read_text() == "built\nbuilt\n"


def test_progress_dirs_are_keyed_like_shared_artefacts(tmp_path):
    cell = DOMAIN.cells("quick")[0]
    ctx = _ctx(tmp_path, cell)
    # Keys that agree on their first 80 characters still get their own folders, and the
    # same key under other code is another folder (a build never resumes foreign progress).
    long = "x" * 200
    a, b = ctx.progress_dir((long, 1)), ctx.progress_dir((long, 2))
    assert a != b and a.parent == b.parent == ctx.cache_dir / "progress"
    assert ctx.progress_dir((long, 1)) == a and not a.exists()
    other = CellContext(cell, DOMAIN.preset("quick"), root=tmp_path / "cache", code="other")
    assert other.progress_dir((long, 1)) != a
    # It is named as the artefact itself.
    ctx.shared(("data", long, 1), lambda: 5)
    assert (ctx.cache_dir / ctx.progress_dir(("data", long, 1)).name).exists()


def _run_and_store(store, cells, tmp_path):
    report = run_cells(cells, store=store, progress=False, command="pytest toy",
                       cache=tmp_path / "cache", domains={"toy": DOMAIN})
    assert report.ok, report.summary()


def test_store_records_everything_and_round_trips(tmp_path):
    store = Store(tmp_path / "results")
    cell = DOMAIN.cells("quick")[0]
    _run_and_store(store, [cell], tmp_path)
    path = store.path(cell)
    assert path == tmp_path / "results" / "toy" / "quick" / f"{cell.id}.json"
    data = json.loads(path.read_text())
    for key in ("scores", "mean", "std", "violations", "budget", "wall_seconds", "machine",
                "commit", "command", "versions", "reference", "finished"):
        assert key in data, key
    assert len(data["scores"]) == 4 and data["command"] == "pytest toy"
    assert data["machine"]["cores"] >= 1 and data["machine"]["device"] == "cpu"
    assert data["versions"]["numpy"] == np.__version__
    assert data["mean"] == pytest.approx(np.mean(data["scores"]))
    rec = store.load(cell)
    assert rec is not None and rec.cell == cell and rec.outcome.scores == data["scores"]
    assert store.has(cell) and not store.has(DOMAIN.cells("quick")[1])
    assert store.presets("toy") == ["quick"]
    # A renamed (or hand-edited) record is refused with a message saying what to do.
    path.rename(path.with_name("other.json"))
    with pytest.raises(DatasetError, match="renamed or edited"):
        store.records("toy")


def test_an_incomplete_or_malformed_record_is_a_dataset_error(tmp_path):
    store = Store(tmp_path / "results")
    cell = DOMAIN.cells("quick")[0]
    _run_and_store(store, [cell], tmp_path)
    path = store.path(cell)
    good = json.loads(path.read_text())
    for broken in ({k: v for k, v in good.items() if k != "scores"},
                   {**good, "cell": {**good["cell"], "seed": "zero"}},
                   {**good, "scores": []}):
        path.write_text(json.dumps(broken))
        with pytest.raises(DatasetError, match="delete the file|Delete the file"):
            store.load(cell)
    path.write_text("[1, 2]")
    with pytest.raises(DatasetError, match="not a cell result"):
        store.load(cell)


def test_outcome_checks_its_arrays():
    with pytest.raises(InputError, match="at least one"):
        CellOutcome(scores=[])
    with pytest.raises(InputError, match="one count per episode"):
        CellOutcome(scores=[1.0, 2.0], violations=[0.0])


def test_table_from_store_beside_the_paper(tmp_path):
    store = Store(tmp_path / "results")
    _run_and_store(store, DOMAIN.cells("quick"), tmp_path)
    # Another preset coexists and is not mixed in.
    _run_and_store(store, DOMAIN.cells("paper", rows=["easy"], columns=["OHIO BC"]), tmp_path)
    table = build_table(DOMAIN, store, "quick")
    entry = table.get("easy", "OHIO BC")
    per_seed = []
    for cell in DOMAIN.cells("quick", rows=["easy"], columns=["OHIO BC"]):
        rec = store.load(cell)
        assert rec is not None
        per_seed.append(100.0 * np.mean(rec.outcome.scores) / 50.0)
    assert entry is not None and entry.seeds == (0, 1) and entry.episodes == 8
    assert entry.mean == pytest.approx(np.mean(per_seed))
    assert entry.std == pytest.approx(np.std(per_seed))
    md = render_markdown(table)
    assert "| dataset | OHIO BC | E2E BC |" in md
    assert f"| easy | {entry.text()} (98.0 ± 2.0) |" in md
    assert "Budget `quick`: updates 3, episodes 4, width 8, seeds 0, 1." in md
    # Two seeds and no convergence verdict: undetermined, leaning the way the means go;
    # the paper's own numbers (98.0 vs 90.0) bear it out.
    assert ("- OHIO beats E2E on easy: **undetermined** (2 seeds, fewer than 3; convergence "
            "unknown; the point estimates lean to holds) — OHIO BC ") in md
    assert md.rstrip().endswith("; paper: holds")
    js = json.loads(render_json(table))
    assert {(e["row"], e["column"]) for e in js["entries"]} == {
        (r, c) for r in DOMAIN.rows for c in DOMAIN.columns}
    assert js["claims"][0]["verdict"] == "undetermined" and js["claims"][0]["lean"] is True
    assert js["claims"][0]["paper"] == "holds"
    assert build_table(DOMAIN, store, "paper").get("easy", "OHIO BC").seeds == (0, 1, 2)
    with pytest.raises(InputError, match="no results for 'toy' at preset 'reduced'"):
        build_table(DOMAIN, store, "reduced")


def test_toy_domain_module_is_importable_by_name():
    # The Ray tests ship this module to the workers by value; it must stay self-contained.
    assert toy_domain.DOMAIN.name == "toy"


def test_fit_resumable_resumes_an_interrupted_learner_to_the_same_weights(tmp_path):
    from ohio_opt.experiments import fit_resumable
    from ohio_opt.rl import BC, BCConfig

    rng = np.random.default_rng(0)
    n = 64
    obs = rng.standard_normal((n, 3))
    data = {"observations": obs, "actions": np.tanh(obs[:, :2]), "rewards": np.zeros(n),
            "next_observations": obs, "terminals": np.zeros(n, bool),
            "timeouts": np.zeros(n, bool)}

    def learner():
        return BC(BCConfig(seed=3, batch_size=16, log_interval=10), observation_shape=(3,),
                  action_shape=(2,))

    whole = fit_resumable(learner(), data, 40, _ctx(tmp_path / "a"), every=5)
    ctx = _ctx(tmp_path / "b")
    fit_resumable(learner(), data, 20, ctx, every=5)  # the cell was stopped here
    assert (ctx.checkpoint_dir / "learner.pt").exists()
    resumed = fit_resumable(learner(), data, 40, ctx, every=5)
    assert resumed.total_updates == 40
    np.testing.assert_array_equal(whole.act(obs[:5]), resumed.act(obs[:5]))
    with pytest.raises(InputError, match="positive number of updates"):
        fit_resumable(learner(), data, 1, ctx, every=0)


def test_family_algorithm_grid_reads_the_columns():
    from ohio_opt.errors import InputError
    from ohio_opt.experiments import Domain, Preset

    class Table(Domain):
        name = "grid_demo"
        rows = ("A", "B")
        columns = ("behaviour", "OHIO IQL", "E2E BC")
        presets = {"quick": Preset("quick", {}, seeds=(0, 1))}

        def grid(self, preset, seeds):
            return self.family_algorithm_grid(preset, seeds)

        def run_cell(self, cell, context):
            raise AssertionError("not run")

    dom = Table()
    cells = dom.cells("quick")
    assert [(c.dataset, c.column, c.family, c.algorithm, c.seed) for c in cells[:5]] == [
        ("A", "behaviour", "behaviour", "behaviour", 0), ("A", "OHIO IQL", "OHIO", "IQL", 0),
        ("A", "OHIO IQL", "OHIO", "IQL", 1), ("A", "E2E BC", "E2E", "BC", 0),
        ("A", "E2E BC", "E2E", "BC", 1)]
    assert len(cells) == 10
    class Unnamed(Table):
        name = "grid_demo_unnamed"
        columns = ("expert",)

    with pytest.raises(InputError, match="not '<family> <algorithm>'"):
        Unnamed().family_algorithm_grid(Unnamed.presets["quick"], (0,))


def test_a_family_algorithm_domain_dispatches_cells_by_column_and_algorithm(tmp_path):
    from ohio_opt.errors import InputError
    from ohio_opt.experiments import (
        Cell,
        CellContext,
        CellOutcome,
        FamilyAlgorithmDomain,
        Options,
        Preset,
    )

    class Table(FamilyAlgorithmDomain):
        name = "family_demo"
        rows = ("A",)
        columns = ("behaviour", "OHIO IQL", "E2E (shares) SAC")
        presets = {"quick": Preset("quick", {}, seeds=(0, 1))}

        def run_behaviour(self, cell, context):
            return CellOutcome(scores=[1.0])

        def run_online(self, cell, context):
            return CellOutcome(scores=[2.0])

        def run_offline(self, cell, context):
            return CellOutcome(scores=[3.0])

    dom = Table()
    cells = dom.cells("quick")
    assert [(c.column, c.family, c.algorithm, c.seed) for c in cells] == [
        ("behaviour", "behaviour", "behaviour", 0), ("OHIO IQL", "OHIO", "IQL", 0),
        ("OHIO IQL", "OHIO", "IQL", 1), ("E2E (shares) SAC", "E2E (shares)", "SAC", 0),
        ("E2E (shares) SAC", "E2E (shares)", "SAC", 1)]
    quick = dom.preset("quick")
    assert [dom.run_cell(c, CellContext(c, quick, root=tmp_path)).scores
            for c in cells[:4]] == [[1.0], [3.0], [3.0], [2.0]]
    stray = Cell("family_demo", "B", "OHIO IQL", "OHIO", "IQL", 0, "quick", Options({}))
    with pytest.raises(InputError, match=r"family_demo has no cell \('B', 'OHIO IQL'\)"):
        dom.run_cell(stray, CellContext(stray, quick, root=tmp_path))

    class Incomplete(FamilyAlgorithmDomain):
        name = "family_incomplete"

        def run_behaviour(self, cell, context):
            return CellOutcome(scores=[1.0])

    with pytest.raises(TypeError, match="run_offline"):
        Incomplete()


def test_a_domains_declared_choices_are_checked_before_any_work(tmp_path):
    from ohio_opt.errors import InputError
    from ohio_opt.experiments import CellContext, CellOutcome, FamilyAlgorithmDomain, Preset

    ran = []

    class Table(FamilyAlgorithmDomain):
        name = "choices_demo"
        rows = ("A",)
        columns = ("OHIO BC",)
        choices = {"loss": ("nll", "mse"), "layer": ("edge", "node")}
        presets = {"quick": Preset("quick", {"loss": "mse"}, seeds=(0,)),
                   "bad": Preset("bad", {"loss": "l1"}, seeds=(0,))}

        def run_behaviour(self, cell, context):
            raise AssertionError("no behaviour column")

        def run_online(self, cell, context):
            raise AssertionError("no online column")

        def run_offline(self, cell, context):
            ran.append(cell)
            return CellOutcome(scores=[self.choice(context.budget, "loss") == "mse",
                                       self.choice(context.budget, "layer") == "edge"])

    dom = Table()
    # The first valid value is the default where the preset omits the choice.
    assert dom.choice({}, "layer") == "edge" and dom.choice({"layer": "node"}, "layer") == "node"
    with pytest.raises(InputError, match="declares no choice 'width'"):
        dom.choice({}, "width")
    message = r"loss must be one of nll, mse; got 'l1' \(the preset's 'loss'\)"
    # Looking the preset up refuses it: no cell is listed from it, nor run by the runner.
    with pytest.raises(InputError, match=message):
        dom.preset("bad")
    with pytest.raises(InputError, match=message):
        dom.cells("bad")
    cell = dom.cells("quick")[0]
    out = dom.run_cell(cell, CellContext(cell, dom.preset("quick"), root=tmp_path))
    assert list(out.scores) == [1.0, 1.0]
    # A context of a preset the domain does not list is checked by run_cell itself.
    stray = Preset("stray", {"layer": "graph"}, seeds=(0,))
    with pytest.raises(InputError, match="layer must be one of edge, node; got 'graph'"):
        dom.run_cell(cell, CellContext(cell, stray, root=tmp_path))
    assert len(ran) == 1
