"""Shared fixtures of the test suite."""

from __future__ import annotations

import numpy as np
import pytest


def pytest_configure(config):
    config.addinivalue_line("markers", "solvers: needs implicit (optimisation-based) policies")


@pytest.fixture
def rng():
    return np.random.default_rng(1234)


@pytest.fixture(autouse=True)
def _allow_dirty_tree(monkeypatch):
    # The suite's cells run from the working tree, which has uncommitted changes while it is
    # being developed; the runner would refuse to store them (tests/experiments/
    # test_provenance.py removes this to check that refusal).
    monkeypatch.setenv("OHIO_ALLOW_DIRTY", "1")
