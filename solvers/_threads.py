"""How many threads a batched solve may use when it is not told."""

from __future__ import annotations

import os

__all__ = ["available_threads"]


def available_threads() -> int:
    """``OMP_NUM_THREADS`` (its first entry, read at each call) if set, else all cores.

    Honouring the variable lets a user (or a job scheduler) that limits a process to some
    cores keep every batched solve within them.
    """
    env = os.environ.get("OMP_NUM_THREADS", "").split(",")[0].strip()
    if env.isdigit() and int(env) >= 1:
        return int(env)
    return max(1, os.cpu_count() or 1)
