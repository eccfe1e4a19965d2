"""Decision-latency statistics: idle and retraining percentiles over the run, and one window per
``WINDOW_EPISODES`` learned episodes, all in bounded memory (an agent runs for weeks)."""
from __future__ import annotations

from collections import deque
from collections.abc import Sequence
from typing import Any

import numpy as np

HISTORY = 100_000  # decisions kept for the run's percentiles
WINDOW_EPISODES = 100
WINDOWS_KEPT = 10_000


def percentile_ms(latencies_ns: Sequence[int], q: float) -> float | None:
    return None if not len(latencies_ns) else float(np.percentile(np.asarray(latencies_ns) / 1e6, q))


class LatencyStats:
    def __init__(self) -> None:
        self.idle_ns: deque[int] = deque(maxlen=HISTORY)
        self.retraining_ns: deque[int] = deque(maxlen=HISTORY)
        self.windows: deque[dict[str, Any]] = deque(maxlen=WINDOWS_KEPT)
        self._window_ns: list[int] = []
        self._window_retraining = 0

    def record(self, latency_ns: int, retraining: bool) -> None:
        (self.retraining_ns if retraining else self.idle_ns).append(latency_ns)
        self._window_ns.append(latency_ns)
        self._window_retraining += retraining

    def close_window(self, episode_count: int, sample_episodes: int) -> None:
        if not self._window_ns:
            return
        window = self._window_ns
        self.windows.append({
            "episode_count": episode_count, "decisions": len(window), "p50_ms": percentile_ms(window, 50),
            "p99_ms": percentile_ms(window, 99), "max_ms": max(window) / 1e6,
            "retraining_fraction": self._window_retraining / len(window), "sample_episodes": sample_episodes})
        self._window_ns = []
        self._window_retraining = 0

    def summary(self) -> dict[str, Any]:
        out: dict[str, Any] = {}
        for key, lat in (("idle", self.idle_ns), ("retraining", self.retraining_ns)):
            out[key] = {"decisions": len(lat), "p50_ms": percentile_ms(lat, 50), "p99_ms": percentile_ms(lat, 99),
                        "max_ms": None if not lat else max(lat) / 1e6}
        out["windows"] = list(self.windows)
        return out
