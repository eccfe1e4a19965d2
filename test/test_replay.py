"""The replay CLI: summary table, figures, and a clear account of what a damaged log still held."""
from __future__ import annotations

import json

import numpy as np
import pytest

from morl_control.log import EpisodeLogWriter
from morl_control.log.replay import main
from test_episode_log import make_episode


def write_two_task_log(path, n_per_task=30):
    rng = np.random.default_rng(3)
    durable = []
    with EpisodeLogWriter(path, fsync=False) as log:
        for e in range(2 * n_per_task):
            log.write_episode(make_episode(e, rng, weights=(9.0, 1.0) if e < n_per_task else (2.0, 8.0)))
            durable.append(log.durable_bytes)
    return durable


def test_replay_prints_the_task_table_and_writes_both_figures(tmp_path, capsys):
    log = tmp_path / "run.mcap"
    write_two_task_log(log)
    summary = tmp_path / "summary.json"
    assert main([str(log), "--out", str(tmp_path / "figs"), "--bin", "20", "--summary-json", str(summary)]) == 0
    out = capsys.readouterr().out
    assert "60 complete episodes recovered" in out and "finished cleanly" in out
    assert "H[0:20)" in out and "H[20:40)" in out
    table_rows = [line.split() for line in out.splitlines() if line.strip().startswith(("0 ", "1 "))]
    assert [row[:4] for row in table_rows] == [["0", "9", "1", "30"], ["1", "2", "8", "30"]]
    for name in ("run_fig3_reward_trajectories.png", "run_fig5_expectation_deviation.png"):
        assert (tmp_path / "figs" / name).stat().st_size > 10_000
    data = json.loads(summary.read_text())[str(log)]
    assert data["recovered_episodes"] == 60 and [t["episodes"] for t in data["tasks"]] == [30, 30]


def test_replay_of_a_cut_log_says_how_much_it_recovered(tmp_path, capsys):
    log = tmp_path / "run.mcap"
    durable = write_two_task_log(log, n_per_task=10)
    log.write_bytes(log.read_bytes()[:durable[12] + 5])  # writer "killed" during episode 13
    assert main([str(log), "--no-figures"]) == 0
    out = capsys.readouterr().out
    assert "NOT finished" in out and "13 complete episodes recovered" in out


def test_replay_reports_unusable_inputs_without_a_traceback(tmp_path, capsys):
    junk = tmp_path / "junk.mcap"
    junk.write_bytes(b"\x00" * 100)
    assert main([str(junk), str(tmp_path / "missing.mcap"), "--no-figures"]) == 1
    captured = capsys.readouterr()
    assert "0 complete episodes recovered" in captured.out
    assert "does not exist" in captured.err and "Traceback" not in captured.err
    with pytest.raises(SystemExit):
        main([str(junk), "--bin", "0"])
