"""File primitives of the writer's durability: ``writev`` of a list of buffers, write-back
started at once (``sync_file_range``), a folder's fsync, and the advisory lock a writer or a repair
holds on a session folder."""

from __future__ import annotations

import ctypes
import errno
import os
import sys
from pathlib import Path


def _start_writeback_fn():
    """``sync_file_range(fd, off, n, SYNC_FILE_RANGE_WRITE)`` on Linux (starts write-back without
    waiting), else None."""
    if not sys.platform.startswith("linux"):
        return None
    try:
        libc = ctypes.CDLL(None, use_errno=True)
        fn = libc.sync_file_range
    except (OSError, AttributeError):
        return None
    fn.argtypes = [ctypes.c_int, ctypes.c_int64, ctypes.c_int64, ctypes.c_uint]
    fn.restype = ctypes.c_int
    return lambda fd, off, n: fn(fd, off, n, 2)


_start_writeback = _start_writeback_fn()


def _writev_all(fd: int, bufs: list) -> int:
    """Write every buffer (in order, at the file position); returns the byte count."""
    views = [memoryview(b).cast("B") for b in bufs if len(memoryview(b).cast("B"))]
    total = sum(v.nbytes for v in views)
    while views:
        n = os.writev(fd, views[:1024])
        if n <= 0:
            raise OSError(errno.EIO, "write returned 0")
        while views and n >= views[0].nbytes:
            n -= views[0].nbytes
            views.pop(0)
        if views and n:
            views[0] = views[0][n:]
    return total


def _fsync_dir(path: Path) -> None:
    try:
        fd = os.open(path, os.O_RDONLY)
    except OSError:
        return
    try:
        os.fsync(fd)
    except OSError:
        pass
    finally:
        os.close(fd)


def _lock_session(path: Path) -> int | None:
    """An exclusive advisory lock on the session folder (held by a writer or a repair), or None
    when another process holds it. Released when the fd is closed or the process dies. Where
    ``flock`` does not exist, -1 (no locking)."""
    try:
        import fcntl  # POSIX only
    except ImportError:
        return -1
    fd = os.open(path, os.O_RDONLY)
    try:
        fcntl.flock(fd, fcntl.LOCK_EX | fcntl.LOCK_NB)
    except OSError:
        os.close(fd)
        return None
    return fd


def _unlock_session(fd: int | None) -> None:
    if fd is not None and fd >= 0:
        os.close(fd)
