"""The peers benchmark names the process it judged every algorithm on, and merges only runs on the same one."""

from __future__ import annotations

import importlib
import json
import sys
from pathlib import Path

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
