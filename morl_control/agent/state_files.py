"""One owner per state file: an advisory lock beside each checkpoint and log a running agent writes.

The lock is ``flock`` on ``<file>.lock``, which also records the holder (pid, host, node). The kernel
releases it on any exit of the holder, ``kill -9`` included, so a stale lock never blocks a restart.
"""
from __future__ import annotations

import errno
import fcntl
import os
import socket
from pathlib import Path


class StateFileBusy(RuntimeError):
    """Another running agent holds the file (a start-up error: one line, exit status 2)."""


class StateFileLock:
    """An exclusive advisory lock on ``path`` held by this process until :meth:`release`."""

    def __init__(self, path: Path, holder: str):
        self.path = Path(path)
        self.lock_path = self.path.with_name(self.path.name + ".lock")
        self.lock_path.parent.mkdir(parents=True, exist_ok=True)
        fd = os.open(self.lock_path, os.O_RDWR | os.O_CREAT, 0o644)
        try:
            fcntl.flock(fd, fcntl.LOCK_EX | fcntl.LOCK_NB)
        except OSError as exc:
            os.close(fd)
            if exc.errno in (errno.EWOULDBLOCK, errno.EAGAIN, errno.EACCES):
                raise StateFileBusy(f"{self.path} is in use by another running agent ({read_holder(self.lock_path)}); "
                                    f"give this agent its own file (e.g. '{{node}}' in the path)") from None
            raise
        self._fd: int | None = fd
        os.ftruncate(fd, 0)
        os.write(fd, f"pid {os.getpid()} on {socket.gethostname()}, node {holder}\n".encode())

    def release(self) -> None:
        if self._fd is not None:
            try:
                fcntl.flock(self._fd, fcntl.LOCK_UN)
            finally:
                os.close(self._fd)
                self._fd = None


def read_holder(lock_path: Path) -> str:
    try:
        return lock_path.read_text().strip() or "holder unknown"
    except OSError:
        return "holder unknown"
