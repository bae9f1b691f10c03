"""Relabelling and evaluation on Ray, for the experiment layer.

The sharding itself lives below the core, in ``ohio_opt._sharding`` (``relabel`` and
``evaluate`` hand it their serial steps as plain callables and never import this layer);
this module gives the experiment layer its names: :func:`shard_bounds` (contiguous window
ranges cut between episodes or on chunk boundaries), :func:`solve_sharded` and
:func:`evaluate_sharded`.
"""

from __future__ import annotations

from ohio_opt._sharding import evaluate_sharded, shard_bounds, solve_sharded

__all__ = ["shard_bounds", "solve_sharded", "evaluate_sharded"]
