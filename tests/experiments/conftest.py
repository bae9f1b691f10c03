"""Makes ``toy_domain`` importable (pytest runs with ``--import-mode=importlib`` and only
``tests/`` on its path); keeps every cache the tests write inside their temporary folder."""

from __future__ import annotations

import sys
from pathlib import Path

import pytest

_HERE = str(Path(__file__).resolve().parent)
if _HERE not in sys.path:
    sys.path.insert(0, _HERE)


@pytest.fixture(autouse=True)
def _private_cache(tmp_path, monkeypatch):
    monkeypatch.setenv("OHIO_CACHE", str(tmp_path / "ohio-cache"))
