"""Retraining beside the control loop: inline, in a thread, or in a worker process.

Decisions keep using the previous models until the new ones are installed whole, at an episode
boundary (:meth:`Retrainer.take_finished`). A failed fit leaves the old models and says why.
"""
from __future__ import annotations

import threading
import time
from collections.abc import Callable
from typing import Any

from morl_control.learning.retrain_worker import RetrainWorker, RetrainWorkerError


class Retrainer:
    """Runs ``learner.compute_retrain`` the configured way.

    Args:
        learner: the agent's :class:`~morl_control.learning.nfq.MorlNfq`.
        mode: "inline" (the loop stands still), "thread" or "process".
        on_error: called with a one-line description when a fit fails.
        clock: monotonic seconds.
    """

    def __init__(self, learner: Any, mode: str, on_error: Callable[[str], None],
                 clock: Callable[[], float] = time.monotonic):
        if mode not in ("inline", "thread", "process"):
            raise ValueError(f"retrain mode {mode!r}")
        self.learner = learner
        self.mode = mode
        self.on_error = on_error
        self.clock = clock
        self.started_s = 0.0
        self._thread: threading.Thread | None = None
        self._ready: tuple[Any, float] | None = None
        self._lock = threading.Lock()
        self._worker = RetrainWorker() if mode == "process" else None

    @property
    def running(self) -> bool:
        """A retrain was started and its models are not installed yet."""
        return self._thread is not None or (self._worker is not None and self._worker.busy)

    def start(self) -> float | None:
        """Start a retrain; inline, it runs to the end and its duration is returned (else None)."""
        self.started_s = self.clock()
        if self.mode == "inline":
            self.learner.install_models(self.learner.compute_retrain())
            return self.clock() - self.started_s
        if self._worker is not None:
            try:
                self._worker.submit(self.learner.retrain_snapshot())
            except Exception as exc:  # e.g. the worker could not be restarted: keep acting on the old models
                self.on_error(f"retrain could not be started in the worker process: {exc!r}")
            return None
        self._thread = threading.Thread(target=self._fit, name="retrain", daemon=True)
        self._thread.start()
        return None

    def _fit(self) -> None:
        try:
            models = self.learner.compute_retrain()
        except Exception as exc:  # keep acting on the old models; say why
            self.on_error(f"retrain failed: {exc!r}")
            models = None
        with self._lock:
            self._ready = (models, self.clock() - self.started_s)

    def take_finished(self, wait_s: float = 0.0) -> float | None:
        """At an episode boundary: install a finished retrain's models; its duration, else None."""
        if self._worker is not None:
            if not self._worker.busy:
                return None
            try:
                result = self._worker.poll(wait_s)
            except RetrainWorkerError as exc:
                self.on_error(f"retrain failed, acting on the previous models: {exc}")
                return None
            if result is None:
                return None
            self.learner.install_models(result.models, train_rng_states=result.train_rng_states)
            return self.clock() - self.started_s
        if self._thread is not None and wait_s > 0:
            self._thread.join(timeout=wait_s)
        with self._lock:
            ready, self._ready = self._ready, None
        if ready is None:
            return None
        assert self._thread is not None
        self._thread.join()
        self._thread = None
        models, duration = ready
        if models is None:
            return None
        self.learner.install_models(models)
        return duration

    def close(self) -> None:
        if self._worker is not None:
            self._worker.close()
