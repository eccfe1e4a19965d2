"""The peers benchmark names the process it judged every algorithm on, and merges only runs on the same one."""

from __future__ import annotations

import importlib
import json
import sys
from pathlib import Path

import numpy as np

REPO_ROOT = Path(__file__).resolve().parents[1]


def _bench():
    sys.path.insert(0, str(REPO_ROOT / "bench"))
    return importlib.import_module("bench_peers")


def test_the_table_names_the_process_and_a_merge_onto_another_process_is_refused(tmp_path, capsys):
    from sim_node.process import ProcessConfig

    bench = _bench()
    out, report = tmp_path / "peers.json", tmp_path / "report"
    args = ["--algorithms", "project", "--seeds", "2", "--episodes", "2", "--eval-episodes", "4", "--weights", "5,5",
            "--out", str(out), "--report-dir", str(report)]
    assert bench.main(args) == 0
    result = json.loads(out.read_text())
    assert ProcessConfig.from_dict(result["process"]) == ProcessConfig()
    assert "Process: default (config/process.yaml)." in (report / "table.md").read_text()
    result["process"]["friction"]["alpha"] = 1.75  # a run on another friction spread
    out.write_text(json.dumps(result))
    assert bench.main(args + ["--merge"]) == 2
    assert "process" in capsys.readouterr().err


def test_merge_adds_seeds_and_a_rerun_seed_replaces_its_rows(tmp_path):
    bench = _bench()

    def run(seeds, settings="s", offset=0.0):
        rows = [{"seed": s, "mean_h": 5.0, "fraction_of_clairvoyant": round(0.9 + 0.01 * (s - 100) + offset, 6),
                 "fraction_of_open_loop": 0.95, "failure_rate": 0.0, "mean_reward": [5.0, 5.0]} for s in seeds]
        entry = {"label": "PPO", "multi_policy": False, "settings": settings, "wall_s": 10.0 * len(seeds),
                 "runs": [{"seed": s} for s in seeds],
                 "results": {"w_5_5": {**bench.summarize_runs(rows, np.random.default_rng(0)), "per_seed": rows}}}
        results = {"episodes": 2, "eval_episodes": 4, "weights": [[5.0, 5.0]], "process": {"p": 1}, "seeds": seeds}
        return results, {"ppo": entry}

    path = tmp_path / "peers.json"
    bench.write_results(path, *run([100, 101]), merge=False)
    out = bench.write_results(path, *run([102]), merge=True)
    ppo = out["algorithms"]["ppo"]
    assert out["seeds"] == [100, 101, 102] and [r["seed"] for r in ppo["runs"]] == [100, 101, 102]
    f = ppo["results"]["w_5_5"]["fraction_of_clairvoyant"]
    assert f["per_seed"] == [0.9, 0.91, 0.92] and abs(f["mean"] - 0.91) < 1e-12 and f["worst"] == 0.9
    assert ppo["wall_s"] == 30.0
    # the same run writing again (after its next algorithm) counts its own time once
    assert bench.write_results(path, *run([102]), merge=True)["algorithms"]["ppo"]["wall_s"] == 30.0
    # seed 101 again, better: its row replaces the old one
    out = bench.write_results(path, *run([101], offset=0.05), merge=True)
    assert out["algorithms"]["ppo"]["results"]["w_5_5"]["fraction_of_clairvoyant"]["per_seed"] == [0.9, 0.96, 0.92]
    # another configuration of the algorithm replaces its seeds whole
    out = bench.write_results(path, *run([103], settings="other"), merge=True)
    assert out["algorithms"]["ppo"]["results"]["w_5_5"]["fraction_of_clairvoyant"]["per_seed"] == [0.93]
    assert out["seeds"] == [103]
