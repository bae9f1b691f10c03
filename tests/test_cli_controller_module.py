"""``ohio relabel``: a controller module states every relabel option; its errors are one line."""

from __future__ import annotations

import subprocess
import sys
import textwrap

import numpy as np
import pytest

import ohio_opt as oo


def run(*args, cwd):
    return subprocess.run([sys.executable, "-m", "ohio_opt.cli", *args], cwd=cwd,
                          capture_output=True, text=True, timeout=180)


# A saturated 2-D tracker, observed with an extra column the controller does not see.
_SYSTEM = """
import casadi as ca
import numpy as np
import ohio_opt as oo

def system():
    s, g, a = ca.SX.sym("s", 2), ca.SX.sym("g", 2), ca.SX.sym("a", 2)
    dyn = oo.Dynamics(state=s, action=a, next_state=s + 0.5 * a)
    pol = oo.ExplicitPolicy(state=s, goal=g, action=ca.tanh(g - s))
    return pol, dyn
"""


def _data(tmp_path, n=40):
    rng = np.random.default_rng(0)
    s = rng.uniform(-1, 1, (n, 2))
    goals = s + rng.uniform(-1, 1, (n, 2))
    a = np.tanh(goals - s)
    extra = rng.standard_normal((n, 1))
    obs = np.hstack([s, extra])
    nxt = np.hstack([s + 0.5 * a, extra])
    oo.Trajectories(observations=obs, actions=a, rewards=np.ones(n),
                    terminals=np.zeros(n, bool), timeouts=np.ones(n, bool),
                    next_observations=nxt).save(tmp_path / "low.npz")
    (tmp_path / "system.py").write_text(_SYSTEM)
    return goals


def _module(tmp_path, name, body):
    (tmp_path / f"{name}.py").write_text(textwrap.dedent(body))


def test_a_mapping_states_state_fn_options_prior_and_init(tmp_path):
    goals = _data(tmp_path)
    _module(tmp_path, "ctl", """
        import numpy as np
        from system import system

        def make():
            pol, dyn = system()
            return {"policy": pol, "dynamics": dyn, "horizon": 1,
                    "state_fn": lambda o: o[:, :2],
                    "options": {"restarts": 2, "lower": -4.0, "upper": 4.0},
                    "prior": np.zeros(2), "prior_weight": 1e-9,
                    "init": lambda s: s + 0.0}
    """)
    out = run("relabel", "low.npz", "--controller", "ctl:make", "--out", "high.npz", "--quiet",
              cwd=tmp_path)
    assert out.returncode == 0, out.stderr
    high = oo.HighLevelDataset.load(tmp_path / "high.npz")
    np.testing.assert_allclose(high["goals"], goals[high.start_index], atol=1e-5)
    settings = high.metadata["inverse"]["settings"]
    assert settings["restarts"] == 2 and settings["lower"] == -4.0
    assert high.metadata["prior"]["kind"] == "constant"
    assert high.metadata["init"] == "callable"


def test_unknown_keys_are_refused_naming_the_known_ones(tmp_path):
    _data(tmp_path)
    _module(tmp_path, "ctl", """
        from system import system

        def make():
            pol, dyn = system()
            return {"policy": pol, "dynamics": dyn, "horizon": 1, "statefn": None}
    """)
    out = run("relabel", "low.npz", "--controller", "ctl:make", "--out", "high.npz", "--quiet",
              cwd=tmp_path)
    assert out.returncode == 2
    assert "unknown key(s) ['statefn']" in out.stderr and "'state_fn'" in out.stderr
    assert "'options'" in out.stderr and len(out.stderr.strip().splitlines()) == 1


def test_an_option_stated_twice_is_refused(tmp_path):
    _data(tmp_path)
    _module(tmp_path, "ctl", """
        from system import system

        def make():
            pol, dyn = system()
            return {"policy": pol, "dynamics": dyn, "horizon": 1, "stride": 1,
                    "state_fn": lambda o: o[:, :2]}
    """)
    out = run("relabel", "low.npz", "--controller", "ctl:make", "--out", "high.npz",
              "--stride", "1", "--quiet", cwd=tmp_path)
    assert out.returncode == 2 and "--stride is given" in out.stderr


def test_a_raising_controller_is_one_line_and_exit_2(tmp_path):
    _data(tmp_path)
    _module(tmp_path, "ctl", """
        def make():
            raise RuntimeError("the URDF is missing\\nsecond line")
        NOT_A_FUNCTION = 3
    """)
    out = run("relabel", "low.npz", "--controller", "ctl:make", "--out", "high.npz", "--quiet",
              cwd=tmp_path)
    assert out.returncode == 2, out.stderr
    assert "Traceback" not in out.stderr and len(out.stderr.strip().splitlines()) == 1
    assert "ctl:make() raised RuntimeError: the URDF is missing" in out.stderr
    out = run("relabel", "low.npz", "--controller", "ctl:NOT_A_FUNCTION", "--out", "high.npz",
              "--quiet", cwd=tmp_path)
    assert out.returncode == 2
    assert "is not callable: it is a int" in out.stderr and "has no function" not in out.stderr
    out = run("relabel", "low.npz", "--controller", "ctl:absent", "--out", "high.npz",
              "--quiet", cwd=tmp_path)
    assert out.returncode == 2 and "has no function 'absent'" in out.stderr


@pytest.mark.parametrize("flag", ["target", "start", "zeros", "file"])
def test_init_flag(tmp_path, flag):
    goals = _data(tmp_path)
    _module(tmp_path, "ctl", """
        from system import system

        def make():
            pol, dyn = system()
            return {"policy": pol, "dynamics": dyn, "horizon": 1,
                    "state_fn": lambda o: o[:, :2]}
    """)
    value = flag
    if flag == "file":
        np.save(tmp_path / "start.npy", goals + 1e-3)
        value = "start.npy"
    out = run("relabel", "low.npz", "--controller", "ctl:make", "--out", "high.npz",
              "--init", value, "--quiet", cwd=tmp_path)
    assert out.returncode == 0, out.stderr
    high = oo.HighLevelDataset.load(tmp_path / "high.npz")
    assert high.metadata["init"] == {"target": "per_row", "start": "callable",
                                     "zeros": "constant", "file": "per_row"}[flag]
    conv = high["converged"]
    np.testing.assert_allclose(high["goals"][conv], goals[high.start_index][conv], atol=1e-5)
    out = run("relabel", "low.npz", "--controller", "ctl:make", "--out", "high.npz",
              "--init", "bogus", "--quiet", cwd=tmp_path)
    assert out.returncode == 2 and "--init takes zeros, start, target or a FILE.npy" in out.stderr
