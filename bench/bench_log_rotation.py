"""Memory the episode log writer holds as a run grows, one file vs rotation (tracemalloc, no ROS):
writes --episodes episodes through EpisodeLogWriter and reports the traced Python memory still
allocated after each 500 episodes; writes bench/results/log_rotation.json.

    python bench/bench_log_rotation.py [--episodes 3000] [--rotate-every 500]
"""
from __future__ import annotations

import argparse
import json
import sys
import tempfile
import tracemalloc
from pathlib import Path

import numpy as np

REPO = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(REPO / "test"))
from test_episode_log import make_episode  # noqa: E402

from morl_control.log import EpisodeLogWriter, part_path, read_run  # noqa: E402


def run(directory: Path, episodes: int, rotate_every: int) -> dict:
    rng = np.random.default_rng(0)
    records = [make_episode(e, rng) for e in range(episodes)]  # built before tracing starts
    first = directory / f"rotate{rotate_every}.mcap"
    tracemalloc.start()
    writer, part, traced = EpisodeLogWriter(first, fsync=False), 0, []
    for record in records:
        if rotate_every and record.episode and record.episode % rotate_every == 0:
            writer.close()
            part += 1
            writer = EpisodeLogWriter(part_path(first, part), fsync=False)
            writer.write_weights_change(record.weights, record.episode, stamp_ns=record.episode * 10**6)
        writer.write_episode(record, stamp_ns=(record.episode + 1) * 10**6)
        if (record.episode + 1) % 500 == 0:
            traced_kB = round(tracemalloc.get_traced_memory()[0] / 1024, 1)
            traced.append({"episodes": record.episode + 1, "traced_kB": traced_kB})
    writer.close()
    tracemalloc.stop()
    assert read_run(first).recovery.complete_episodes == episodes
    span = traced[-1]["episodes"] - traced[0]["episodes"]
    return {"rotate_every": rotate_every, "files": part + 1, "traced": traced,
            "writer_bytes_per_episode": round((traced[-1]["traced_kB"] - traced[0]["traced_kB"]) * 1024 / span, 1)}


def main(argv=None) -> int:
    parser = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    parser.add_argument("--episodes", type=int, default=3000)
    parser.add_argument("--rotate-every", type=int, default=500)
    args = parser.parse_args(argv)
    with tempfile.TemporaryDirectory() as tmp:
        results = {"one_file": run(Path(tmp), args.episodes, 0),
                   f"rotate_every_{args.rotate_every}": run(Path(tmp), args.episodes, args.rotate_every)}
    for name, result in results.items():
        print(f"{name}: {result['files']} file(s), writer memory growth {result['writer_bytes_per_episode']} B/episode "
              f"(traced kB every 500 episodes: {[t['traced_kB'] for t in result['traced']]})")
    out = REPO / "bench" / "results"
    out.mkdir(parents=True, exist_ok=True)
    (out / "log_rotation.json").write_text(json.dumps(results, indent=1))
    return 0


if __name__ == "__main__":
    sys.exit(main())
