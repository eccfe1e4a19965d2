"""MCAP episode log: bytes per episode, write and read throughput, and what the one-chunk-per-episode
flush (the crash-safety guarantee) costs against cutting chunks every 100 episodes.

Prints the figures and writes them to bench/results/episode_log.json.
"""
from __future__ import annotations

import json
import sys
import tempfile
import time
from pathlib import Path

import numpy as np

from morl_control.log import BHF_LEVELS_KN, EpisodeLogWriter, EpisodeRecord, episode_messages, read_log

N_EPISODES = 1000


def episodes(n: int) -> list[EpisodeRecord]:
    rng = np.random.default_rng(0)
    out = []
    for e in range(n):
        obs = np.zeros((6, 4))
        obs[1:] = rng.uniform([0, 0, -0.25, 20], [141_450, 3.7, 0.25, 140], size=(5, 4))
        out.append(EpisodeRecord(
            episode=e, observations=obs, bhf_kN=np.asarray(BHF_LEVELS_KN)[rng.integers(0, 7, 5)],
            q_vectors=rng.uniform(0, 10, (5, 2)), q_scalarized=rng.uniform(0, 10, 5),
            epsilon=np.full(5, 0.1), explored=rng.random(5) < 0.1, reward=rng.uniform(0, 10, 2),
            failed=False, sim_friction=0.028, sim_rim_draw_in_mm=9.8, sim_min_thickness_mm=2.0,
            weights=np.array([9.0, 1.0] if e < n // 2 else [1.0, 9.0])))
    return out


def write(path: Path, records: list[EpisodeRecord], *, fsync: bool, compress: bool, episodes_per_chunk: int) -> float:
    """Seconds to log all records; the writer flushes a chunk every ``episodes_per_chunk`` episodes."""
    start = time.perf_counter()
    with EpisodeLogWriter(path, fsync=fsync, compress=compress) as log:
        log.write_weights_change((9.0, 1.0), 0, stamp_ns=1)
        for i, record in enumerate(records):
            if i == len(records) // 2:
                log.write_weights_change((1.0, 9.0), i, stamp_ns=1_000_000 * i + 1)
            for j, (spec, values) in enumerate(episode_messages(record)):
                log.write(spec, values, 1_000_000 * (i + 1) + j)
            if (i + 1) % episodes_per_chunk == 0:
                log.end_episode()
    return time.perf_counter() - start


def main() -> int:
    records = episodes(N_EPISODES)
    results: dict[str, dict] = {}
    with tempfile.TemporaryDirectory() as tmp:
        for name, kwargs in {
            "chunk_per_episode_zstd_fsync": dict(fsync=True, compress=True, episodes_per_chunk=1),
            "chunk_per_episode_zstd": dict(fsync=False, compress=True, episodes_per_chunk=1),
            "chunk_per_episode_uncompressed": dict(fsync=False, compress=False, episodes_per_chunk=1),
            "chunk_per_100_episodes_zstd": dict(fsync=False, compress=True, episodes_per_chunk=100),
        }.items():
            path = Path(tmp) / f"{name}.mcap"
            seconds = write(path, records, **kwargs)
            start = time.perf_counter()
            contents = read_log(path)
            read_seconds = time.perf_counter() - start
            assert contents.recovery.complete_episodes == N_EPISODES and not contents.recovery.damaged
            results[name] = {
                "episodes": N_EPISODES,
                "bytes_per_episode": round(path.stat().st_size / N_EPISODES, 1),
                "write_episodes_per_s": round(N_EPISODES / seconds, 1),
                "write_ms_per_episode": round(1000 * seconds / N_EPISODES, 3),
                "read_episodes_per_s": round(N_EPISODES / read_seconds, 1),
            }
    width = max(map(len, results))
    print(f"{'configuration':<{width}}  bytes/episode  write ep/s  write ms/ep  read ep/s")
    for name, r in results.items():
        print(f"{name:<{width}}  {r['bytes_per_episode']:>13}  {r['write_episodes_per_s']:>10}  "
              f"{r['write_ms_per_episode']:>11}  {r['read_episodes_per_s']:>9}")
    out = Path(__file__).parent / "results" / "episode_log.json"
    out.parent.mkdir(parents=True, exist_ok=True)
    out.write_text(json.dumps({"messages_per_episode": 17, **results}, indent=2))
    print(f"written to {out}")
    return 0


if __name__ == "__main__":
    sys.exit(main())
