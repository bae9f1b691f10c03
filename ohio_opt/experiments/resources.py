"""What one cell or shard may use: its CPU threads, and whether a Ray node can run it.

Both live below the core, beside the sharding that uses them (``ohio_opt._sharding``);
the runner takes them from here.
"""

from __future__ import annotations

from ohio_opt._sharding import check_fits, worker_threads

__all__ = ["worker_threads", "check_fits"]
