"""Atomic file writes shared by datasets, relabelling checkpoints and agent checkpoints.

``atomic_write(path)`` yields a binary file handle on a temporary file next to ``path``
and renames it over ``path`` once the block finishes, so readers only ever see the old
complete file or the new complete one. The temporary file is created with mode ``0o666``
filtered by the process umask (as ``open`` would create ``path``), and it is removed when
the block raises, on ``KeyboardInterrupt`` (SIGINT) and on SIGTERM: while a write is in
progress in the main thread and SIGTERM has its default action, SIGTERM raises inside
the block, the temporary file is removed, and the signal is then re-delivered, so the
process still ends as SIGTERM would have ended it. A handler of the caller's own stays in
charge (if it raises, the temporary file is removed as for any exception). The temporary
name is chosen before the file is created (``O_CREAT | O_EXCL``), so a signal landing at
any moment, even just after the file appears, finds the path to remove.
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


def _temp_name(path: Path) -> Path:
    """A fresh temporary name next to ``path`` (no file is created)."""
    return path.parent / f".{path.name}.{secrets.token_hex(8)}.tmp"


_FLAGS = os.O_WRONLY | os.O_CREAT | os.O_EXCL | getattr(os, "O_BINARY", 0)


@contextlib.contextmanager
def _sigterm_raises(caught: list[Any]) -> Iterator[None]:
    """While active (main thread only), SIGTERM appends to ``caught`` and raises
    ``_Terminated``."""
    if threading.current_thread() is not threading.main_thread():
        yield
        return
    if signal.getsignal(signal.SIGTERM) is not signal.SIG_DFL:
        yield
        return

    def handler(signum: int, frame: Any) -> None:
        caught.append(signum)
        raise _Terminated

    signal.signal(signal.SIGTERM, handler)
    try:
        yield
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
    caught: list[Any] = []
    try:
        with _sigterm_raises(caught):
            # The name is known before the file exists: a signal landing anywhere from here
            # on (even just after os.open returns) finds the path to remove.
            tmp: Path | None = None
            try:
                for _ in range(100):
                    tmp = _temp_name(path)
                    try:
                        fd = os.open(tmp, _FLAGS, 0o666)
                        break
                    except FileExistsError:  # pragma: no cover - 64 random bits
                        tmp = None  # someone else's file: never remove it
                else:  # pragma: no cover
                    raise FileExistsError(f"cannot create a temporary file next to {path}")
                with os.fdopen(fd, "wb") as fh:
                    yield fh
                    fh.flush()
                    os.fsync(fh.fileno())
                os.replace(tmp, path)
                tmp = None
            except BaseException:
                if tmp is not None:
                    with contextlib.suppress(OSError):
                        os.unlink(tmp)
                if not caught:
                    raise
    except _Terminated:  # SIGTERM while the handler was being put back: caught is set
        pass
    if caught:
        # The default action is back in place: end the process as SIGTERM would have.
        signal.raise_signal(caught[0])
