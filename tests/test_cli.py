"""The ohio command on files, in a subprocess as a user runs it."""

from __future__ import annotations

import hashlib
import os
import signal
import subprocess
import sys
import textwrap
import time

import numpy as np
import pytest

import ohio_opt as oo
from ohio_opt.problems.linear import SETTINGS, collect, controller


def run(*args, cwd):
    return subprocess.run([sys.executable, "-m", "ohio_opt.cli", *args], cwd=cwd,
                          capture_output=True, text=True, timeout=120)


def test_relabel_and_info(tmp_path):
    collect(SETTINGS[0], episodes=3, steps=6).save(tmp_path / "low.npz")
    (tmp_path / "my_controller.py").write_text(textwrap.dedent("""
        from ohio_opt.problems.linear import SETTINGS, controller

        def make():
            policies, dynamics = controller(SETTINGS[0])
            return policies[0], dynamics
    """))
    out = run("relabel", "low.npz", "--controller", "my_controller:make", "--out", "high.npz",
              "--quiet", cwd=tmp_path)
    # One policy and no stated horizon: refused rather than guessed.
    assert out.returncode == 2 and "pass --horizon T" in out.stderr
    assert not (tmp_path / "high.npz").exists()
    out = run("relabel", "low.npz", "--controller", "my_controller:make", "--out", "high.npz",
              "--horizon", "1", "--quiet", cwd=tmp_path)
    assert out.returncode == 0, out.stderr
    assert not (tmp_path / "high.npz.partial").exists()  # the checkpoint is cleared
    assert "18 windows -> 18 high-level transitions" in out.stdout
    high = oo.HighLevelDataset.load(tmp_path / "high.npz")
    assert high.metadata["controller"] == "my_controller:make"
    np.testing.assert_allclose(high.next_observations, oo.Trajectories.load(
        tmp_path / "low.npz").next_observations)
    info = run("info", "high.npz", cwd=tmp_path)
    assert info.returncode == 0 and "HighLevelDataset: 18 transitions" in info.stdout
    assert '"method": "analytic"' in info.stdout


def test_relabel_carries_extra_fields(tmp_path):
    low = collect(SETTINGS[0], episodes=3, steps=6)
    n = len(low)
    episode, cost = np.repeat(np.arange(3), 6), np.arange(n, dtype=float) ** 2
    oo.Trajectories(low.observations, low.actions, low.rewards, low.terminals, low.timeouts,
                    low.next_observations, metadata=low.metadata, episode=episode,
                    cost=cost).save(tmp_path / "low.npz")
    (tmp_path / "ctl.py").write_text(_CONTROLLER.format(horizon=2, delay=0))
    base = ["relabel", "low.npz", "--controller", "ctl:make", "--out", "high.npz", "--quiet"]
    out = run(*base, "--carry", "episode", "cost", cwd=tmp_path)
    assert out.returncode == 0, out.stderr
    high = oo.HighLevelDataset.load(tmp_path / "high.npz")
    np.testing.assert_array_equal(high["episode"], episode[high.start_index])
    np.testing.assert_array_equal(high["cost"], cost[high.start_index])
    out = run(*base, "--carry", "episode", "weather", cwd=tmp_path)
    assert out.returncode == 2 and "['weather']" in out.stderr and "cost" in out.stderr
    assert len(out.stderr.strip().splitlines()) == 1
    out = run(*base, "--carry", "goals", cwd=tmp_path)
    assert out.returncode == 2 and "the high-level dataset has itself" in out.stderr


def test_errors_are_reported_not_raised(tmp_path):
    (tmp_path / "bad.npz").write_bytes(b"garbage")
    out = run("info", "bad.npz", cwd=tmp_path)
    assert out.returncode == 2 and "not a readable ohio-opt dataset" in out.stderr
    collect(SETTINGS[0], episodes=1, steps=4).save(tmp_path / "low.npz")
    out = run("relabel", "low.npz", "--controller", "nope", "--out", "x.npz", cwd=tmp_path)
    assert out.returncode != 0 and "module:function" in out.stderr


def test_info_on_truncated_or_empty_files(tmp_path):
    collect(SETTINGS[0], episodes=2, steps=4).save(tmp_path / "good.npz")
    blob = (tmp_path / "good.npz").read_bytes()
    (tmp_path / "cut.npz").write_bytes(blob[: len(blob) // 2])
    (tmp_path / "empty.npz").write_bytes(b"")
    for name in ("cut.npz", "empty.npz"):
        out = run("info", name, cwd=tmp_path)
        assert out.returncode == 2, out.stderr
        assert "Traceback" not in out.stderr
        assert len(out.stderr.strip().splitlines()) == 1
        assert "not a readable ohio-opt dataset" in out.stderr


_CONTROLLER = """
import os
import time
import ohio_opt as oo
from ohio_opt.problems.linear import SETTINGS, controller

HORIZON = {horizon}
_solve = oo.Inverse.solve
_calls = [0]

def _slow(self, *args, **kwargs):
    # A slowed inverse; with OHIO_TEST_STALL_AFTER=k the solves after the k-th stall, so
    # that a test interrupts the run there however loaded the machine is.
    _calls[0] += 1
    stall = _calls[0] > int(os.environ.get("OHIO_TEST_STALL_AFTER", "1000000000"))
    time.sleep(300 if stall else {delay})
    return _solve(self, *args, **kwargs)

oo.Inverse.solve = _slow

def make():
    policies, dynamics = controller(SETTINGS[0])
    return policies[0], dynamics
"""


def test_horizon_checks_and_unwritable_output(tmp_path):
    collect(SETTINGS[0], episodes=3, steps=6).save(tmp_path / "low.npz")
    (tmp_path / "ctl.py").write_text(_CONTROLLER.format(horizon=1, delay=0))
    out = run("relabel", "low.npz", "--controller", "ctl:make", "--out", "h.npz", "--horizon",
              "2", "--quiet", cwd=tmp_path)
    assert out.returncode == 2 and "--horizon 2 but the controller states horizon 1" in out.stderr
    # The output is checked before any work: a slow run would fail only at the end.
    for bad in ("low.npz/x.npz", "/proc/ohio-nowhere/x.npz"):  # a file as folder; /proc
        out = run("relabel", "low.npz", "--controller", "ctl:make", "--out", bad, "--quiet",
                  cwd=tmp_path)
        assert out.returncode == 2 and f"cannot write {bad!r}" in out.stderr, out.stderr
    (tmp_path / "adir").mkdir()
    out = run("relabel", "low.npz", "--controller", "ctl:make", "--out", "adir", "--quiet",
              cwd=tmp_path)
    assert out.returncode == 2 and "is a directory" in out.stderr
    out = run("relabel", "--help", cwd=tmp_path)
    assert "HORIZON" in out.stdout and "--resume" in out.stdout and "--chunk-size" in out.stdout


def _default_signals():
    """In the child: SIGINT and SIGTERM with their default actions. A shell running tests
    in the background starts them with SIGINT ignored, and Python keeps an ignored SIGINT."""
    signal.signal(signal.SIGINT, signal.SIG_DFL)
    signal.signal(signal.SIGTERM, signal.SIG_DFL)


def _sha(path):
    return hashlib.sha256(path.read_bytes()).hexdigest()


@pytest.mark.parametrize("sig, code", [(signal.SIGINT, 130), (signal.SIGTERM, 143)])
def test_interrupted_relabel_resumes_to_the_same_file(tmp_path, sig, code):
    collect(SETTINGS[0], episodes=10, steps=20).save(tmp_path / "low.npz")  # 200 windows
    (tmp_path / "ctl.py").write_text(_CONTROLLER.format(horizon=1, delay=0.05))
    cmd = ["relabel", "low.npz", "--controller", "ctl:make", "--chunk-size", "10", "--quiet"]
    ref = run(*cmd, "--out", "ref.npz", cwd=tmp_path)
    assert ref.returncode == 0, ref.stderr
    proc = subprocess.Popen([sys.executable, "-m", "ohio_opt.cli", *cmd, "--out", "high.npz"],
                            cwd=tmp_path, stdout=subprocess.PIPE, stderr=subprocess.PIPE,
                            text=True, env={**os.environ, "OHIO_TEST_STALL_AFTER": "3"},
                            preexec_fn=_default_signals)
    manifest = tmp_path / "high.npz.partial" / "manifest.json"
    try:
        deadline = time.monotonic() + 120
        # Three chunks done; the fourth solve stalls until the signal arrives.
        while not (manifest.exists() and manifest.read_text().count("[") >= 4):
            assert time.monotonic() < deadline and proc.poll() is None
            time.sleep(0.01)
        proc.send_signal(sig)
        _, err = proc.communicate(timeout=60)
    finally:
        if proc.poll() is None:
            proc.kill()
    assert proc.returncode == code, err
    assert "Traceback" not in err and "--resume" in err
    assert not (tmp_path / "high.npz").exists()
    assert not list(tmp_path.glob("**/.*.tmp"))
    out = run(*cmd, "--out", "high.npz", "--resume", cwd=tmp_path)
    assert out.returncode == 0, out.stderr
    assert "resuming" in out.stderr
    assert _sha(tmp_path / "high.npz") == _sha(tmp_path / "ref.npz")
    assert not (tmp_path / "high.npz.partial").exists()


def test_resume_refuses_a_stale_checkpoint(tmp_path):
    collect(SETTINGS[0], episodes=4, steps=10).save(tmp_path / "low.npz")
    (tmp_path / "ctl.py").write_text(_CONTROLLER.format(horizon=1, delay=0))
    low = oo.Trajectories.load(tmp_path / "low.npz")
    pols, dyn = controller(SETTINGS[0])
    # A checkpoint of a run with another chunk size.
    oo.relabel(low, oo.derive_inverse(pols[0], dyn), chunk_size=7, progress=False,
               checkpoint=tmp_path / "h.npz.partial")
    out = run("relabel", "low.npz", "--controller", "ctl:make", "--out", "h.npz",
              "--chunk-size", "10", "--resume", "--quiet", cwd=tmp_path)
    assert out.returncode == 2 and "belongs to a different run" in out.stderr
    assert "chunk_size" in out.stderr and not (tmp_path / "h.npz").exists()
    # Without --resume the old checkpoint is replaced and the run starts over.
    out = run("relabel", "low.npz", "--controller", "ctl:make", "--out", "h.npz",
              "--chunk-size", "10", "--quiet", cwd=tmp_path)
    assert out.returncode == 0 and "starting over" in out.stderr
