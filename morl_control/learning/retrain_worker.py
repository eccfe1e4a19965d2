"""A long-lived worker process that fits retraining snapshots, so the fitting loop's Python never
holds the agent's GIL (decisions keep their latency while a retrain runs).

The agent starts one ``RetrainWorker`` at startup, ``submit``s a ``RetrainSnapshot`` when a retrain
is due and ``poll``s at each episode boundary; the worker answers with a ``RetrainResult`` (models and
advanced training random streams). No ROS import: the worker is plain multiprocessing.

The child is started with the "spawn" context, never fork: the agent has DDS threads, and a forked
child would inherit their locks in whatever state they were.
"""
from __future__ import annotations

import multiprocessing
import os
import signal
import traceback
from multiprocessing.connection import Connection
from typing import Any

from morl_control.learning.nfq import RetrainResult, RetrainSnapshot, fit_snapshot

START_METHOD = "spawn"
# The worker yields the CPU to the agent's decisions: on a loaded machine the scheduler then runs the
# DDS thread first and the fit gets the rest (a thread cannot be deprioritized apart from its GIL).
WORKER_NICENESS = 10


class RetrainWorkerError(RuntimeError):
    """A retraining in the worker failed (the fit raised) or the worker process died."""


def _serve(conn: Connection) -> None:
    """The child's loop: one snapshot in, one ("ok", result) or ("error", traceback) out; None ends it."""
    # The agent owns shutdown: a Ctrl-C or SIGTERM to the process group must not kill a fit halfway;
    # the agent sends None (or its end of the pipe closes, when it dies) and the loop ends.
    signal.signal(signal.SIGINT, signal.SIG_IGN)
    signal.signal(signal.SIGTERM, signal.SIG_IGN)
    os.nice(WORKER_NICENESS)
    while True:
        try:
            snapshot = conn.recv()
        except (EOFError, OSError):
            return
        if snapshot is None:
            return
        try:
            conn.send(("ok", fit_snapshot(snapshot)))
        except Exception:  # any failure of one fit is reported; the worker stays up for the next
            conn.send(("error", traceback.format_exc()))


class RetrainWorker:
    """One child process fitting snapshots, one at a time; restarted when it dies.

    Args:
        start_method: multiprocessing start method, "spawn" (default) or "forkserver".
    """

    def __init__(self, start_method: str = START_METHOD):
        if start_method not in ("spawn", "forkserver"):
            raise ValueError(f"start_method must be 'spawn' or 'forkserver' (the agent has DDS threads; "
                             f"fork is unsafe), got {start_method!r}")
        self._context: Any = multiprocessing.get_context(start_method)  # typeshed's BaseContext lacks Process
        self._process: Any = None
        self._conn: Connection | None = None
        self._busy = False
        self.restarts = 0
        self.start()

    # -- lifecycle ------------------------------------------------------------------------------
    def start(self) -> None:
        """Start the child (a no-op while one is alive)."""
        if self.alive:
            return
        self._discard_process()
        parent_conn, child_conn = self._context.Pipe(duplex=True)
        process = self._context.Process(target=_serve, args=(child_conn,), name="morl-retrain-worker", daemon=True)
        process.start()
        child_conn.close()  # the child's copy: EOF on our side then means the child is gone
        self._process, self._conn, self._busy = process, parent_conn, False

    def restart(self) -> None:
        """Replace a dead (or stuck) child with a fresh one."""
        self._discard_process()
        self.restarts += 1
        self.start()

    @property
    def alive(self) -> bool:
        return self._process is not None and self._process.is_alive()

    @property
    def pid(self) -> int | None:
        return None if self._process is None else self._process.pid

    @property
    def busy(self) -> bool:
        """A snapshot was submitted and its answer not collected yet."""
        return self._busy

    def close(self, timeout_s: float = 10.0) -> None:
        """Stop the child: ask it to end, wait, then terminate / kill. Safe to call more than once."""
        if self._process is None:
            return
        if self._conn is not None and self.alive and not self._busy:
            try:
                self._conn.send(None)
            except (OSError, ValueError):
                pass
        self._process.join(timeout_s if not self._busy else 0)
        self._discard_process()

    def _discard_process(self) -> None:
        process, conn = self._process, self._conn
        self._process, self._conn, self._busy = None, None, False
        if conn is not None:
            conn.close()  # the child sees EOF and ends its loop
        if process is None:
            return
        process.join(1.0)
        if process.is_alive():
            process.terminate()
            process.join(2.0)
        if process.is_alive():
            process.kill()
            process.join()
        process.close()

    # -- work -----------------------------------------------------------------------------------
    def submit(self, snapshot: RetrainSnapshot) -> None:
        """Send a snapshot to fit; restarts a dead child first. One job at a time."""
        if self._busy:
            raise RetrainWorkerError("a retraining is already running in the worker")
        if not self.alive:
            self.restart()
        assert self._conn is not None
        self._conn.send(snapshot)
        self._busy = True

    def poll(self, timeout_s: float = 0.0) -> RetrainResult | None:
        """The finished job's result, or None while it runs (waits up to ``timeout_s``).

        Raises ``RetrainWorkerError`` when the fit failed or the child died (it is restarted then,
        ready for the next snapshot).
        """
        if not self._busy or self._conn is None:
            return None
        try:
            ready = self._conn.poll(timeout_s)
            if not ready:
                if self.alive:
                    return None
                raise EOFError
            status, payload = self._conn.recv()
        except (EOFError, OSError) as exc:
            exitcode = None if self._process is None else self._process.exitcode
            self.restart()
            raise RetrainWorkerError(f"retrain worker process died (exit code {exitcode}); restarted") from exc
        self._busy = False
        if status != "ok":
            raise RetrainWorkerError(f"retrain failed in the worker:\n{payload}")
        return payload
