"""docs/benchmarks.md from bench/results/*.json: every results file listed with the machine it was measured on."""

from __future__ import annotations

import importlib.util
import json
import shutil
import subprocess
import sys
from pathlib import Path

REPO_ROOT = Path(__file__).resolve().parents[1]
REPORT = REPO_ROOT / "bench" / "report.py"


def _load(name: str):
    spec = importlib.util.spec_from_file_location(f"bench_{name}", REPO_ROOT / "bench" / f"{name}.py")
    module = importlib.util.module_from_spec(spec)
    spec.loader.exec_module(module)
    return module


def _report(*args: str) -> subprocess.CompletedProcess:
    return subprocess.run([sys.executable, str(REPORT), *args], capture_output=True, text=True, timeout=60)


def _index_rows(page: str) -> dict[str, str]:
    """results file name -> its machine cell, from the page's index table."""
    section = page.split("## Where each figure was measured", 1)[1].split("\n## ", 1)[0]
    rows = {}
    for line in section.splitlines():
        if line.startswith("| [") and line.endswith("|"):
            cells = [c.strip() for c in line.strip("|").split(" | ")]
            rows[cells[0].split("]", 1)[0].lstrip("[")] = cells[2]
    return rows


def test_the_page_lists_every_results_file_with_its_machine(tmp_path):
    results = tmp_path / "results"
    shutil.copytree(REPO_ROOT / "bench" / "results", results)
    machine = _load("machine")
    (results / "measured_here.json").write_text(
        json.dumps(machine.with_machine({"speed_per_s": 123456.7, "series": list(range(40))}))
    )
    (results / "bare.json").write_text(json.dumps({"latency_ms": 0.61, "nested": {"count": 3}}))
    out = tmp_path / "docs" / "benchmarks.md"

    done = _report("--results", str(results), "--out", str(out))

    assert done.returncode == 0, done.stderr
    page = out.read_text()
    rows = _index_rows(page)
    assert set(rows) == {p.name for p in results.glob("*.json")}
    assert rows["bare.json"] == "machine not recorded"
    info = machine.machine_info()
    assert info["cpu_model"] in rows["measured_here.json"]
    assert f"Python {info['python']}" in rows["measured_here.json"]
    # every figure of a file is in its section; a long series is counted, not printed
    bare = page.split("### bare (", 1)[1].split("\n### ", 1)[0]
    assert "| `latency_ms` | 0.61 |" in bare and "| `nested.count` | 3 |" in bare
    here = page.split("### measured_here (", 1)[1].split("\n### ", 1)[0]
    assert "| `speed_per_s` | 123,457 |" in here and "a series of 40 entries" in here
    commit = machine.CODE_AT_START["commit"]
    assert commit == "unknown" or f"Code: commit {commit[:12]}" in here
    assert "Code:" not in bare


def test_check_tells_whether_the_page_matches_the_results(tmp_path):
    results = tmp_path / "results"
    results.mkdir()
    (results / "one.json").write_text(json.dumps({"x": 1.0}))
    out = tmp_path / "benchmarks.md"
    assert _report("--results", str(results), "--out", str(out)).returncode == 0
    assert _report("--results", str(results), "--out", str(out), "--check").returncode == 0

    (results / "one.json").write_text(json.dumps({"x": 2.0}))
    stale = _report("--results", str(results), "--out", str(out), "--check")

    assert stale.returncode == 1
    assert "out of date" in stale.stderr


def test_the_committed_page_matches_the_committed_results():
    done = _report("--check")
    assert done.returncode == 0, done.stderr


def test_a_missing_results_folder_is_one_line_and_status_2(tmp_path):
    done = _report("--results", str(tmp_path / "nowhere"), "--out", str(tmp_path / "b.md"))
    assert done.returncode == 2
    assert done.stderr.count("\n") == 1 and "does not exist" in done.stderr
    assert "Traceback" not in done.stderr


def test_machine_info_names_cpu_cores_and_versions():
    machine = _load("machine")
    info = machine.machine_info()
    assert isinstance(info["cpu_model"], str) and info["cpu_model"]
    assert isinstance(info["cpu_count"], int) and info["cpu_count"] >= 1
    assert info["python"].count(".") == 2
    assert info["torch"] and info["numpy"]
    kept = machine.with_machine({"machine": "recorded elsewhere", "x": 1})
    assert kept["machine"] == "recorded elsewhere"
    assert machine.with_machine({"x": 1})["machine"] == info


def test_a_result_names_the_commit_its_code_ran_from(tmp_path):
    machine = _load("machine")

    def git(*args: str) -> str:
        return subprocess.run(["git", "-C", str(tmp_path), *args], capture_output=True, text=True, check=True,
                              timeout=30).stdout.strip()
    if shutil.which("git") is None:
        assert machine.code_revision(tmp_path) == {"commit": "unknown", "modified": None}
        return
    assert machine.code_revision(tmp_path) == {"commit": "unknown", "modified": None}  # no checkout yet
    git("init", "-q")
    (tmp_path / "bench" / "results").mkdir(parents=True)
    (tmp_path / "sim.py").write_text("X = 1\n")
    (tmp_path / "bench" / "results" / "a.json").write_text("{}\n")
    git("add", ".")
    git("-c", "user.name=t", "-c", "user.email=t@t", "commit", "-q", "-m", "code")
    head = git("rev-parse", "HEAD")
    assert machine.code_revision(tmp_path) == {"commit": head, "modified": False}
    (tmp_path / "bench" / "results" / "a.json").write_text('{"x": 1}\n')  # a result written: same code
    assert machine.code_revision(tmp_path)["modified"] is False
    (tmp_path / "sim.py").write_text("X = 2\n")
    assert machine.code_revision(tmp_path) == {"commit": head, "modified": True}
    recorded = machine.with_machine({"x": 1})["code"]  # this checkout's commit, taken at import
    assert recorded == machine.CODE_AT_START
    assert recorded["commit"] == machine.code_revision(machine.REPO)["commit"]
    assert machine.with_machine({"code": {"commit": "abc"}})["code"] == {"commit": "abc"}
