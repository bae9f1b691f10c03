"""Atomic file writes shared by datasets, relabelling checkpoints and agent checkpoints.

``atomic_write(path)`` yields a binary file handle on a temporary file next to ``path``
and renames it over ``path`` once the block finishes, so readers only ever see the old
complete file or the new complete one. The temporary file is created with mode ``0o666``
filtered by the process umask (as ``open`` would create ``path``), and it is removed when
the block raises, on ``KeyboardInterrupt`` (SIGINT) and on SIGTERM: while a write is in
progress in the main thread and SIGTERM has its default action, SIGTERM raises inside
the block, the temporary file is removed, and the signal is then re-delivered, so the
process still ends as SIGTERM would have ended it. A handler of the caller's own stays in
charge (if it raises, the temporary file is removed as for any exception).
"""

from __future__ import annotations

import contextlib
import os
import secrets
import signal
import threading
from collections.abc import Iterator
from pathlib import Path
from typing import IO, Any

__all__ = ["atomic_write"]


class _Terminated(BaseException):
    """Raised inside an atomic write when SIGTERM arrives."""


def _open_temp(path: Path) -> tuple[int, Path]:
    flags = os.O_WRONLY | os.O_CREAT | os.O_EXCL | getattr(os, "O_BINARY", 0)
    for _ in range(100):
        tmp = path.parent / f".{path.name}.{secrets.token_hex(4)}.tmp"
        try:
            return os.open(tmp, flags, 0o666), tmp
        except FileExistsError:  # pragma: no cover - 32 random bits
            continue
    raise FileExistsError(f"cannot create a temporary file next to {str(path)!r}")


@contextlib.contextmanager
def _sigterm_raises() -> Iterator[list[Any]]:
    """While active (main thread only), SIGTERM raises ``_Terminated``."""
    caught: list[Any] = []
    if threading.current_thread() is not threading.main_thread():
        yield caught
        return
    if signal.getsignal(signal.SIGTERM) is not signal.SIG_DFL:
        yield caught
        return

    def handler(signum: int, frame: Any) -> None:
        caught.append(signum)
        raise _Terminated

    signal.signal(signal.SIGTERM, handler)
    try:
        yield caught
    finally:
        signal.signal(signal.SIGTERM, signal.SIG_DFL)


@contextlib.contextmanager
def atomic_write(path: str | os.PathLike[str]) -> Iterator[IO[bytes]]:
    """Write ``path`` atomically: yields a binary handle, renames it into place on success.

    The parent directory is created if missing. The data is flushed and fsync'ed before
    the rename.
    """
    path = Path(path)
    path.parent.mkdir(parents=True, exist_ok=True)
    with _sigterm_raises() as caught:
        tmp: Path | None = None
        try:
            fd, tmp = _open_temp(path)
            with os.fdopen(fd, "wb") as fh:
                yield fh
                fh.flush()
                os.fsync(fh.fileno())
            os.replace(tmp, path)
        except BaseException:
            if tmp is not None:
                with contextlib.suppress(OSError):
                    os.unlink(tmp)
            if not caught:
                raise
    if caught:
        # The default action is back in place: end the process as SIGTERM would have.
        signal.raise_signal(caught[0])
