"""Datasets: validation on construction, lossless save/load, checksums, Minari export."""

from __future__ import annotations

import json
import os
import signal
import stat
import subprocess
import sys
import time
import zipfile

import numpy as np
import pytest

import ohio_opt as oo
from ohio_opt.errors import DatasetError


def make(n=12, **over):
    rng = np.random.default_rng(0)
    kw = dict(
        observations=rng.standard_normal((n, 3)),
        actions=rng.standard_normal((n, 1)),
        rewards=rng.standard_normal(n),
        terminals=np.zeros(n, bool),
        timeouts=np.r_[np.zeros(n - 1, bool), True],
        next_observations=rng.standard_normal((n, 3)),
    )
    kw.update(over)
    return oo.Trajectories(**kw)


def test_round_trip_is_lossless(tmp_path):
    t = make(params=np.arange(24.0).reshape(12, 2), metadata={"policy": "lqr", "seed": 3})
    path = t.save(tmp_path / "sub" / "traj")
    assert path.suffix == ".npz" and path.exists()
    back = oo.Trajectories.load(path)
    for name in t.fields:
        np.testing.assert_array_equal(back[name], t[name])
        assert back[name].dtype == t[name].dtype
    assert back.metadata["policy"] == "lqr" and back.metadata["seed"] == 3
    assert "numpy" in back.metadata["versions"]
    assert not list(tmp_path.glob("**/*.tmp"))  # atomic write leaves no temp file


def test_tampered_file_fails_checksum(tmp_path):
    path = make().save(tmp_path / "t.npz")
    # Rewrite one array inside the archive, keeping the stored checksum.
    with zipfile.ZipFile(path) as z:
        members = {n: z.read(n) for n in z.namelist()}
    import io

    buf = io.BytesIO()
    np.save(buf, np.zeros(12))
    members["field__rewards.npy"] = buf.getvalue()
    with zipfile.ZipFile(path, "w") as z:
        for name, blob in members.items():
            z.writestr(name, blob)
    with pytest.raises(DatasetError, match="checksum mismatch"):
        oo.Trajectories.load(path)


def test_loading_the_wrong_kind(tmp_path):
    path = make().save(tmp_path / "t.npz")
    with pytest.raises(DatasetError, match="holds a Trajectories"):
        oo.HighLevelDataset.load(path)
    np.savez(tmp_path / "plain.npz", x=np.zeros(3))
    with pytest.raises(DatasetError, match="not written by ohio-opt"):
        oo.Trajectories.load(tmp_path / "plain.npz")
    with pytest.raises(DatasetError, match="no dataset file"):
        oo.Trajectories.load(tmp_path / "missing.npz")


@pytest.mark.parametrize(
    "over, match",
    [
        ({"rewards": np.zeros(5)}, "5 rows"),
        ({"terminals": np.full(12, 0.5)}, "boolean flags"),
        ({"observations": np.full((12, 3), np.nan)}, "non-finite"),
        ({"next_observations": np.zeros((12, 2))}, "must match"),
        ({"actions": np.array(["a"] * 12)}, "numeric"),
        ({"metadata": {"f": object()}}, "JSON-serialisable"),
        ({"actions": None}, "actions is required"),
    ],
)
def test_validation(over, match):
    with pytest.raises(DatasetError, match=match):
        make(**over)


def test_flags_accept_integers_and_episode_slices():
    t = make(terminals=np.r_[0, 0, 1, np.zeros(9)].astype(int))
    assert t.terminals.dtype == bool
    eps = list(t.episodes())
    assert [(s.start, s.stop) for s in eps] == [(0, 3), (3, 12)]
    assert t.rewards is not None and make(rewards=None).rewards is None


def test_high_level_dataset_requires_goal_bounds():
    base = make()
    with pytest.raises(DatasetError, match="goal_low"):
        oo.HighLevelDataset(**{k: base[k] for k in oo.datasets.FIELDS})


def test_to_minari_export(tmp_path, monkeypatch):
    monkeypatch.setenv("MINARI_DATASETS_PATH", str(tmp_path))
    rng = np.random.default_rng(1)
    obs = rng.standard_normal((10, 2))
    nxt = np.vstack([obs[1:], rng.standard_normal((1, 2))])
    nxt[4] = rng.standard_normal(2)  # a discontinuity: episode split
    t = make(n=10, observations=obs, next_observations=nxt, actions=rng.standard_normal((10, 1)))
    ds = t.to_minari("ohio/test/linear-v0")
    assert ds.total_steps == 10
    assert ds.total_episodes == 2
    ep = next(iter(ds.iterate_episodes()))
    np.testing.assert_allclose(ep.observations[:5], obs[:5])
    np.testing.assert_allclose(ep.observations[5], nxt[4])
    assert bool(ep.truncations[-1])
    info = json.loads(json.dumps(dict(ds.spec.__dict__), default=str))
    assert info["dataset_id"] == "ohio/test/linear-v0"


def test_save_refuses_a_directory_and_non_mapping_metadata(tmp_path):
    (tmp_path / "data").mkdir()
    with pytest.raises(DatasetError, match="is a directory; pass a file path inside it"):
        make().save(tmp_path / "data")
    assert not (tmp_path / "data.npz").exists()
    (tmp_path / "x.npz").mkdir()
    with pytest.raises(DatasetError, match="is a directory"):
        make().save(tmp_path / "x")
    with pytest.raises(DatasetError, match="metadata must be a mapping"):
        make(metadata="text")
    with pytest.raises(DatasetError, match="metadata must be a mapping"):
        make(metadata=[("a", 1)])


@pytest.mark.parametrize("umask", [0o022, 0o077])
def test_saved_files_follow_the_umask(tmp_path, umask):
    old = os.umask(umask)
    try:
        path = make().save(tmp_path / "t.npz")
    finally:
        os.umask(old)
    assert stat.S_IMODE(path.stat().st_mode) == 0o666 & ~umask


_SAVE_BIG = """
import sys, numpy as np, ohio_opt as oo
n = 500_000
t = oo.Trajectories(observations=np.ones((n, 4)), actions=np.ones((n, 2)),
                    rewards=np.ones(n), terminals=np.zeros(n, bool),
                    timeouts=np.zeros(n, bool), next_observations=np.ones((n, 4)))
print("ready", flush=True)
while True:
    t.save(sys.argv[1])
"""


def _default_signals():
    """In the child: SIGINT and SIGTERM with their default actions. A shell running tests
    in the background starts them with SIGINT ignored, and Python keeps an ignored SIGINT."""
    signal.signal(signal.SIGINT, signal.SIG_DFL)
    signal.signal(signal.SIGTERM, signal.SIG_DFL)


@pytest.mark.parametrize("sig", [signal.SIGTERM, signal.SIGINT])
def test_signal_mid_save_leaves_no_temp_file(tmp_path, sig):
    """Killing a process while it writes a large dataset keeps the old file, no temp file."""
    target = tmp_path / "big.npz"
    make().save(target)
    before = target.read_bytes()
    proc = subprocess.Popen([sys.executable, "-c", _SAVE_BIG, str(target)],
                            stdout=subprocess.PIPE, text=True, preexec_fn=_default_signals)
    try:
        assert proc.stdout.readline().strip() == "ready"
        deadline = time.monotonic() + 60
        while not list(tmp_path.glob(".big.npz.*.tmp")):  # wait until a write is under way
            assert time.monotonic() < deadline and proc.poll() is None
            time.sleep(0.005)
        proc.send_signal(sig)
        proc.wait(timeout=180)  # the signal is handled once the current write call returns
    finally:
        if proc.poll() is None:
            proc.kill()
    assert proc.returncode != 0
    assert not list(tmp_path.glob(".*.tmp"))
    # The target is the old complete file, or a complete new one the loop finished.
    if target.read_bytes() != before:
        assert len(oo.Trajectories.load(target)) == 500_000
    else:
        assert len(oo.Trajectories.load(target)) == 12


def test_equal_datasets_give_identical_bytes(tmp_path):
    a = make(metadata={"policy": "lqr"}).save(tmp_path / "a.npz")
    time.sleep(2.1)  # zip timestamps have 2 s resolution
    b = make(metadata={"policy": "lqr"}).save(tmp_path / "b.npz")
    assert a.read_bytes() == b.read_bytes()
    with np.load(a) as z:  # still an ordinary .npz
        assert "field__observations" in z.files


def test_trajectories_from_a_rollout_of_episodes_side_by_side():
    e, t = 2, 3
    obs = np.arange(e * t * 2, dtype=float).reshape(e, t, 2)
    traj = oo.Trajectories.from_rollout(obs, obs[..., :1] * 10, obs[..., 0], obs + 1,
                                        metadata={"policy": "p"}, goals=obs * 2)
    assert len(traj) == 6
    np.testing.assert_array_equal(traj.observations, obs.reshape(6, 2))
    np.testing.assert_array_equal(traj.actions[:, 0], obs[..., 0].reshape(6) * 10)
    np.testing.assert_array_equal(traj.goals, (obs * 2).reshape(6, 2))
    np.testing.assert_array_equal(traj.episode, [0, 0, 0, 1, 1, 1])
    np.testing.assert_array_equal(traj.step, [0, 1, 2, 0, 1, 2])
    np.testing.assert_array_equal(traj.timeouts, [0, 0, 1, 0, 0, 1])
    assert not traj.terminals.any() and traj.metadata == {"policy": "p"}
    assert [sl.stop for sl in traj.episodes()] == [3, 6]
    ended = oo.Trajectories.from_rollout(obs, obs, obs[..., 0], obs,
                                         terminals=[[0, 0, 1], [0, 0, 0]])
    np.testing.assert_array_equal(ended.terminals, [0, 0, 1, 0, 0, 0])
    np.testing.assert_array_equal(ended.timeouts, [0, 0, 0, 0, 0, 1])
    with pytest.raises(DatasetError, match=r"needs \(2, 3, \.\.\.\)"):
        oo.Trajectories.from_rollout(obs, obs.reshape(6, 2), obs[..., 0], obs)
    # A terminal inside a row would end an episode that its later steps still claim.
    with pytest.raises(DatasetError, match=r"1 terminal\(s\) before an episode's last step "
                                           r"\(first: episode 1, step 0 of 3\)"):
        oo.Trajectories.from_rollout(obs, obs, obs[..., 0], obs,
                                     terminals=[[0, 0, 1], [1, 0, 0]])
    with pytest.raises(DatasetError, match="sets the fields 'episode' and 'step'"):
        oo.Trajectories.from_rollout(obs, obs, obs[..., 0], obs, step=obs[..., 0])
    with pytest.raises(DatasetError, match="shape \\(episodes, steps"):
        oo.Trajectories.from_rollout(np.zeros(3), np.zeros(3), np.zeros(3), np.zeros(3))
