"""The Ray backend on a local 2-CPU cluster this module starts and tears down."""

from __future__ import annotations

import json
import os

import numpy as np
import pytest
import ray  # the `ray` extra, which the Makefile installs
import toy_domain
from toy_domain import DOMAIN

from ohio_opt.experiments import Cell, Store, build_table, render_markdown, run_cells


@pytest.fixture(scope="module")
def cluster():
    ray.cloudpickle.register_pickle_by_value(toy_domain)
    ray.init(num_cpus=2, include_dashboard=False, log_to_driver=False,
             configure_logging=False)
    yield
    ray.shutdown()


def _run(cells, tmp_path, **kw):
    return run_cells(cells, backend="ray", store=Store(tmp_path / "results"), progress=False,
                     cache=tmp_path / "cache", domains={"toy": DOMAIN}, **kw)


def test_quick_grid_of_four_cells_then_the_table(cluster, tmp_path):
    cells = DOMAIN.cells("quick", seeds=1)
    assert len(cells) == 4
    report = _run(cells, tmp_path)
    assert report.ok, report.summary()
    assert sorted(c.id for c in report.done) == sorted(c.id for c in cells)
    store = Store(tmp_path / "results")
    recs = store.records("toy", "quick")
    assert len(recs) == 4
    assert all(r.info["machine"]["threads"] == 1 for r in recs)
    # The worker processes ran the cells, not the driver.
    assert {r.outcome.metrics["pid"] for r in recs}.isdisjoint({os.getpid()})
    # Same scores as in-process: the backend does not change a cell's result.
    local = run_cells(cells, store=Store(tmp_path / "local"), progress=False,
                      cache=tmp_path / "cache-local", domains={"toy": DOMAIN})
    assert local.ok
    for cell in cells:
        a, b = store.load(cell), Store(tmp_path / "local").load(cell)
        assert a is not None and b is not None and a.outcome.scores == b.outcome.scores
    md = render_markdown(build_table(DOMAIN, store, "quick"))
    assert "| easy |" in md and "| hard |" in md and "(98.0 ± 2.0)" in md
    assert _run(cells, tmp_path).skipped == cells


def test_a_killed_worker_is_retried_and_resumes_mid_cell(cluster, tmp_path):
    marker = tmp_path / "die-once"
    marker.write_text("")
    cell = Cell("toy", "easy", "OHIO BC", "OHIO", "BC", 0, "quick",
                {"die_at": 1, "marker": str(marker)})
    report = _run([cell], tmp_path)
    assert report.ok, report.summary()
    assert not marker.exists()  # the first attempt did die
    rec = Store(tmp_path / "results").load(cell)
    assert rec is not None and rec.outcome.metrics["resumed_from"] == 1


def test_a_failing_cell_is_reported_while_the_others_finish(cluster, tmp_path):
    good = DOMAIN.cells("quick", rows=["hard"], seeds=1)
    bad = Cell("toy", "easy", "E2E BC", "E2E", "BC", 0, "quick", {"fail": True})
    dies = Cell("toy", "easy", "E2E BC", "E2E", "BC", 1, "quick",
                {"die_at": 0, "marker": str(tmp_path / "always")})
    (tmp_path / "always").write_text("")
    report = _run([bad, *good, dies], tmp_path, max_retries=0)
    assert sorted(c.id for c in report.done) == sorted(c.id for c in good)
    failed = {f.cell: f for f in report.failed}
    assert set(failed) == {bad, dies}
    assert "told to fail" in failed[bad].error and "run_cell" in failed[bad].traceback
    # A worker that exits mid-task is Ray's WorkerCrashedError (not an exception the cell
    # raised, which would be a RayTaskError naming run_cell as for `bad`).
    assert failed[dies].error.startswith("WorkerCrashedError: The worker died unexpectedly")
    store = Store(tmp_path / "results")
    assert all(store.has(c) for c in good) and not store.has(bad) and not store.has(dies)


# ------------------------------------------------------------------ relabelling shards


def _pendulum_data(episodes=6, steps=12):
    from systems import saturated_pendulum

    import ohio_opt as oo

    pol, dyn = saturated_pendulum()
    rng = np.random.default_rng(3)
    acts = rng.uniform(-2.0, 2.0, (episodes, steps, 1))
    obs = np.zeros((episodes, steps, 2))
    nxt = np.zeros((episodes, steps, 2))
    x = rng.uniform(-0.5, 0.5, (episodes, 2))
    for t in range(steps):  # batched over episodes
        obs[:, t] = x
        x = np.asarray(dyn.step(x, acts[:, t]))
        nxt[:, t] = x
    n = episodes * steps
    timeouts = np.zeros((episodes, steps), bool)
    timeouts[:, -1] = True
    traj = oo.Trajectories(observations=obs.reshape(n, 2), actions=acts.reshape(n, 1),
                           rewards=rng.standard_normal(n), terminals=np.zeros(n, bool),
                           timeouts=timeouts.reshape(n), next_observations=nxt.reshape(n, 2))
    return traj, pol, dyn


def _same(a, b):
    assert a.fields == b.fields
    for name in a.fields:
        x, y = np.asarray(a[name]), np.asarray(b[name])
        assert x.dtype == y.dtype and x.tobytes() == y.tobytes(), name
    assert json.dumps(a.metadata, sort_keys=True, default=str) == json.dumps(
        b.metadata, sort_keys=True, default=str)


@pytest.mark.filterwarnings("ignore::ohio_opt.errors.IdentifiabilityWarning")
@pytest.mark.parametrize("method", ["analytic", "gauss_newton", "cem"])
def test_relabel_on_ray_is_byte_identical_to_serial(cluster, method):
    import ohio_opt as oo
    from ohio_opt.problems.linear import SETTINGS, collect, controller

    if method == "analytic":
        traj = collect(SETTINGS[6], episodes=6, steps=21, horizon=3, finite_horizon=True)
        pols, dyn = controller(SETTINGS[6], horizon=3)
        inv = oo.derive_inverse(pols, dyn, horizon=3)
    else:  # gauss_newton on a saturated controller; cem draws samples keyed to each window
        traj, pol, dyn = _pendulum_data()
        inv = oo.derive_inverse(pol, dyn, horizon=3, method=method)
    serial = oo.relabel(traj, inv, progress=False)
    sharded = oo.relabel(traj, inv, progress=False, backend="ray")
    _same(serial, sharded)
    # With a fixed chunk size the shards cut on the serial run's chunk boundaries.
    _same(oo.relabel(traj, inv, progress=False, chunk_size=5),
          oo.relabel(traj, inv, progress=False, chunk_size=5, backend="ray"))


@pytest.mark.filterwarnings("ignore::ohio_opt.errors.IdentifiabilityWarning")
def test_relabel_threads_are_each_shards_cpus_on_ray(cluster, monkeypatch):
    import ohio_opt as oo
    from ohio_opt import _sharding as sharding  # relabel's helper, below the core

    traj, pol, dyn = _pendulum_data(episodes=4, steps=6)
    inv = oo.derive_inverse(pol, dyn, horizon=3)
    seen = []
    real = sharding.solve_sharded

    def spy(*args, **kwargs):
        seen.append(kwargs["cpus_per_shard"])
        return real(*args, **kwargs)

    monkeypatch.setattr(sharding, "solve_sharded", spy)
    _same(oo.relabel(traj, inv, progress=False, threads=2, backend="ray"),
          oo.relabel(traj, inv, progress=False))
    oo.relabel(traj, inv, progress=False, backend="ray")
    assert seen == [2, 1]


def test_shards_cut_between_episodes_or_on_chunk_boundaries():
    from ohio_opt.experiments.sharding import shard_bounds

    episode = np.repeat(np.arange(5), [4, 4, 1, 6, 5])  # 20 windows in 5 episodes
    bounds = shard_bounds(episode, 3)
    assert bounds[0][0] == 0 and bounds[-1][1] == 20
    assert all(a[1] == b[0] for a, b in zip(bounds[:-1], bounds[1:], strict=True))
    assert all(lo == 0 or episode[lo] != episode[lo - 1] for lo, _ in bounds)
    assert len(bounds) == 3
    assert all(lo % 6 == 0 for lo, _ in shard_bounds(episode, 3, chunk_size=6))
    assert shard_bounds(episode, 100) == [(0, 4), (4, 8), (8, 9), (9, 15), (15, 20)]


@pytest.mark.filterwarnings("ignore::ohio_opt.errors.IdentifiabilityWarning")
def test_relabel_backend_arguments_are_checked(tmp_path):
    import ohio_opt as oo
    from ohio_opt.errors import InputError

    traj, pol, dyn = _pendulum_data(episodes=2, steps=6)
    inv = oo.derive_inverse(pol, dyn, horizon=3)
    with pytest.raises(InputError, match="backend must be"):
        oo.relabel(traj, inv, backend="dask")
    with pytest.raises(InputError, match="no checkpoint"):
        oo.relabel(traj, inv, backend="ray", checkpoint=tmp_path / "ck")
    with pytest.raises(InputError, match="backend='ray' with it"):
        oo.relabel(traj, inv, address="ray://x:1")


@pytest.mark.filterwarnings("ignore::ohio_opt.errors.IdentifiabilityWarning")
def test_ohio_relabel_backend_ray_writes_the_serial_file(cluster, tmp_path, monkeypatch, capsys):
    import textwrap

    import ohio_opt as oo
    from ohio_opt.cli import main
    from ohio_opt.problems.linear import SETTINGS, collect

    collect(SETTINGS[0], episodes=4, steps=6).save(tmp_path / "low.npz")
    (tmp_path / "ray_controller.py").write_text(textwrap.dedent("""
        from ohio_opt.problems.linear import SETTINGS, controller

        def make():
            policies, dynamics = controller(SETTINGS[0])
            return policies[0], dynamics, 1
    """))
    monkeypatch.chdir(tmp_path)
    args = ["relabel", "low.npz", "--controller", "ray_controller:make", "--quiet"]
    assert main([*args, "--out", "serial.npz"]) == 0
    assert main([*args, "--out", "ray.npz", "--backend", "ray"]) == 0
    assert "on Ray" in capsys.readouterr().out
    _same(oo.HighLevelDataset.load(tmp_path / "serial.npz"),
          oo.HighLevelDataset.load(tmp_path / "ray.npz"))
    assert main([*args, "--out", "x.npz", "--backend", "ray", "--resume"]) == 2
    assert "keeps no checkpoint" in capsys.readouterr().err


# ------------------------------------------------------------------ threads and checkpoints


def test_a_cell_on_ray_runs_on_its_declared_cpus(cluster, tmp_path):
    cell = Cell("toy", "hard", "OHIO BC", "OHIO", "BC", 0, "quick", {"report_threads": True})
    report = _run([cell], tmp_path, cpus_per_cell=2)
    assert report.ok, report.summary()
    metrics = Store(tmp_path / "results").load(cell).outcome.metrics
    assert metrics["torch_threads"] == 2 and metrics["casadi_threads"] == 2


def test_checkpoints_on_ray_are_kept_until_the_result_is_stored(cluster, tmp_path,
                                                                monkeypatch):
    from ohio_opt.experiments import CellContext

    cell = DOMAIN.cells("quick", rows=["hard"])[0]
    ctx = CellContext(cell, DOMAIN.preset("quick"), root=tmp_path / "cache")
    real_save = Store.save

    def interrupted(self, *args, **kwargs):
        raise KeyboardInterrupt

    monkeypatch.setattr(Store, "save", interrupted)
    with pytest.raises(KeyboardInterrupt):
        _run([cell], tmp_path)
    assert json.loads((ctx.checkpoint_dir / "progress.json").read_text()) == {"step": 3}
    monkeypatch.setattr(Store, "save", real_save)
    report = _run([cell], tmp_path)
    assert report.ok and Store(tmp_path / "results").load(cell).outcome.metrics[
        "resumed_from"] == 3
    assert not ctx.checkpoint_dir.exists()  # cleared on the node that ran the cell


# ------------------------------------------------------------------ evaluation shards


def _same_evaluation(a, b):
    assert a.returns.tobytes() == b.returns.tobytes()
    assert a.lengths.tolist() == b.lengths.tolist()
    assert a.violations.tolist() == b.violations.tolist()
    assert a.name == b.name
    strip = [{k: v for k, v in i.items() if k not in ("pid", "env")} for i in a.infos]
    other = [{k: v for k, v in i.items() if k not in ("pid", "env")} for i in b.infos]
    assert len(strip) == len(other) and all(
        x.keys() == y.keys() and all(np.array_equal(x[k], y[k]) for k in x)
        for x, y in zip(strip, other, strict=True))


def test_evaluate_on_ray_gives_the_serial_episodes(cluster):
    from toy_domain import DriftEnv, EnvReadingAgent, NoisyAgent

    import ohio_opt as oo

    kw = {"keep_infos": True, "record_infos": True, "reset_options": {"extra": 1}}
    serial = oo.evaluate(NoisyAgent(), DriftEnv, 7, seed=11, **kw)
    sharded = oo.evaluate(NoisyAgent(), DriftEnv, 7, seed=11, backend="ray", **kw)
    _same_evaluation(serial, sharded)
    assert [len(e) for e in sharded.episode_infos] == (sharded.lengths + 1).tolist()
    # Two shards (one per CPU), each with its own environment, on the workers.
    assert len({i["env"] for i in sharded.infos}) == 2
    assert os.getpid() not in {i["pid"] for i in sharded.infos}
    # A batched environment: shards hold whole batches of num_envs episodes.
    batched = [oo.evaluate(NoisyAgent(), lambda: DriftEnv(num_envs=2), 6, seed=3,
                           keep_infos=True, backend=b) for b in ("local", "ray")]
    _same_evaluation(*batched)
    # An agent holding the environment env_factory returns keeps holding it on a worker.
    env = DriftEnv()
    held = [oo.evaluate(EnvReadingAgent(env), lambda: env, 4, seed=0, keep_infos=True,
                        backend=b) for b in ("local", "ray")]
    _same_evaluation(*held)
    from ohio_opt.errors import InputError

    with pytest.raises(InputError, match="multiple of the environment's num_envs"):
        oo.evaluate(NoisyAgent(), lambda: DriftEnv(num_envs=2), 5, seed=0, backend="ray")


@pytest.mark.filterwarnings("ignore::ohio_opt.errors.IdentifiabilityWarning")
def test_a_task_no_node_can_run_is_refused_instead_of_waiting_for_ever(cluster, tmp_path):
    import ohio_opt as oo
    from ohio_opt.errors import InputError

    cells = DOMAIN.cells("quick")[:1]
    with pytest.raises(InputError, match=r"each cell needs 3 CPU\(s\) but no node.*the "
                                         r"largest has 2 CPU\(s\)"):
        _run(cells, tmp_path, cpus_per_cell=3)
    with pytest.raises(InputError, match=r"1 GPU\(s\).*use device='cpu'"):
        _run(cells, tmp_path, device="cuda")
    traj, pol, dyn = _pendulum_data(episodes=2, steps=6)
    inv = oo.derive_inverse(pol, dyn, horizon=3)
    with pytest.raises(InputError, match="relabelling shard needs 3 CPU.*lower threads"):
        oo.relabel(traj, inv, progress=False, threads=3, backend="ray")
    assert not Store(tmp_path / "results").has(cells[0])
