"""The replay CLI: summary table, figures, and a clear account of what a damaged log still held."""
from __future__ import annotations

import json

import numpy as np
import pytest
from test_episode_log import make_episode

from morl_control.log import PART_METADATA, EpisodeLogWriter, find_run_files, part_path, read_run
from morl_control.log.replay import main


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


def test_join_from_the_first_name_finds_every_part_and_restart_file_in_order(tmp_path, capsys):
    first = tmp_path / "run.mcap"
    rng = np.random.default_rng(4)
    layout = [  # (file, run, part index, episodes): as the agent names them across two restarts
        (first, "run.mcap", 0, range(0, 5)), (part_path(first, 1), "run.mcap", 1, range(5, 10)),
        (tmp_path / "run.1.mcap", "run.1.mcap", 0, range(10, 13)),
        (tmp_path / "run.1.part001.mcap", "run.1.mcap", 1, range(13, 15)),
        (tmp_path / "run.2.mcap", "run.2.mcap", 0, range(15, 18)),
        (tmp_path / "run.10.mcap", "run.10.mcap", 0, range(18, 20)),
    ]
    for path, run, index, episodes in layout:
        with EpisodeLogWriter(path, metadata={PART_METADATA: {"run": run, "part_index": index}}, fsync=False) as log:
            for e in episodes:
                log.write_episode(make_episode(e, rng))
    (tmp_path / "run.mcap.unfinished").write_bytes(b"kept by a repair")  # not a part of the run
    (tmp_path / "runway.mcap").write_bytes(b"another run")
    assert find_run_files(first) == [path for path, *_ in layout]
    joined = read_run(first)
    assert [e.episode for e in joined.episodes] == list(range(20))
    assert joined.recovery.problems == []  # restart files are the same run; parts consecutive per file
    assert main(["--join", str(first), "--no-figures"]) == 0
    out = capsys.readouterr().out
    assert ("joined 6 file(s): run.mcap, run.part001.mcap, run.1.mcap, run.1.part001.mcap, run.2.mcap, "
            "run.10.mcap") in out
    assert "in total (6 files): 20 complete episodes, all finished cleanly" in out
