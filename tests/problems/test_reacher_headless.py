"""The reacher on a machine without a display: no GLFW warning, a renderer-free backend."""

from __future__ import annotations

import os
import subprocess
import sys

_SCRIPT = """
import os
from ohio_opt.problems.reacher.env import ReacherEnv
env = ReacherEnv(0)
obs, _ = env.reset(seed=0)
env.step(env.action_space.sample())
print("MUJOCO_GL=" + os.environ.get("MUJOCO_GL", "<unset>"))
"""


def _run(**env_over):
    env = {k: v for k, v in os.environ.items()
           if k not in ("DISPLAY", "WAYLAND_DISPLAY", "MUJOCO_GL")}
    env.update(env_over, OMP_NUM_THREADS="1")
    return subprocess.run([sys.executable, "-c", _SCRIPT], capture_output=True, text=True,
                          timeout=300, env=env)


def test_headless_reacher_prints_no_display_warning():
    out = _run()
    assert out.returncode == 0, out.stderr
    assert "MUJOCO_GL=disable" in out.stdout
    assert "DISPLAY" not in out.stderr and "GLFW" not in out.stderr, out.stderr
    # A backend the user chose is left alone.
    out = _run(MUJOCO_GL="disabled")
    assert out.returncode == 0, out.stderr
    assert "MUJOCO_GL=disabled" in out.stdout
