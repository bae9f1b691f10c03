"""Fixtures shared by the domains' tests."""

from __future__ import annotations

import pytest


@pytest.fixture()
def one_thread():
    """Torch on one thread (the agents' networks are small; threads only contend)."""
    import torch

    before = torch.get_num_threads()
    torch.set_num_threads(1)
    yield
    torch.set_num_threads(before)


@pytest.fixture()
def cache(tmp_path, monkeypatch):
    """A fresh runner cache (``OHIO_CACHE``) under the test's folder."""
    monkeypatch.setenv("OHIO_CACHE", str(tmp_path / "cache"))
    return tmp_path / "cache"
