"""morl-study end to end on tiny configs: files, consistency of records and tables, resume, batching, Ray."""
from __future__ import annotations

import importlib.util
import shutil
from pathlib import Path

import numpy as np
import pytest
import yaml

from morl_control.study import experiment as study
from morl_control.study.experiment import StudyConfig, StudyConfigError, StudyError
from morl_interfaces.scalarization import harmonic_mean

REPO = Path(__file__).resolve().parents[1]
TINY = {
    "study": {"name": "tiny", "seed": 7, "experiments": 3, "tasks_per_sequence": 2, "episodes_per_task": 20,
              "bin_size": 10, "eval_episodes": 4, "batch_size": 3, "workers": 1},
    "variants": {"off_policy": {"variant": "morl", "update": "off_policy"},
                 "on_policy": {"variant": "morl", "update": "on_policy"},
                 "baseline": {"variant": "baseline"}},
    "learner": {"preset": "paper", "retrain_every": 10, "lbfgs": {"max_iter": 5}},
}


def tiny(**study_changes) -> StudyConfig:
    data = yaml.safe_load(yaml.safe_dump(TINY))
    data["study"].update(study_changes)
    return StudyConfig.from_dict(data)


def read(run_dir: Path, variant: str, experiment: int) -> dict[str, np.ndarray]:
    return study.load_records_file(study.run_directory_paths(run_dir, variant, experiment)["records"])


@pytest.fixture(scope="module")
def tiny_run(tmp_path_factory) -> Path:
    run_dir = tmp_path_factory.mktemp("study") / "run"
    summary = study.run_study(tiny(mcap=True), run_dir, show_progress=False)
    assert summary["experiments_run"] == 9
    return run_dir


# -- config ------------------------------------------------------------------------------------


def test_shipped_configs_load_and_describe_the_paper_study():
    paper = StudyConfig.from_yaml(REPO / "config" / "study_paper.yaml")
    assert (paper.experiments, paper.tasks_per_sequence, paper.episodes_per_task, paper.bin_size) == (100, 4, 1000, 250)
    assert {v.name for v in paper.variants} == {"off_policy", "on_policy", "baseline", "relabelled", "conditioned"}
    assert paper.learner_config(paper.variant("on_policy")).update == "on_policy"
    quick = StudyConfig.from_yaml(REPO / "config" / "study_quick.yaml")
    assert [v.name for v in quick.variants] == [v.name for v in paper.variants]


@pytest.mark.parametrize("change, message", [
    (lambda d: d["study"].pop("episodes_per_task"), "episodes_per_task"),
    (lambda d: d["study"].update(episodes=3), "episodes"),
    (lambda d: d["study"].update(bin_size=7), "bin_size"),
    (lambda d: d["study"].update(experiments=0), "experiments"),
    (lambda d: d["study"].update(w_thickness_choices=[1, float("nan")]), "w_thickness_choices"),
    (lambda d: d["study"].update(w_thickness_choices=[-1, 3]), "w_thickness_choices"),
    (lambda d: d["variants"]["off_policy"].update(update="sideways"), "variants.off_policy"),
    (lambda d: d.update(process={"friction": {"alpha": -1}}), "process"),
    (lambda d: d["study"].update(executor="slurm"), "executor"),
])
def test_bad_config_raises_naming_the_key(change, message):
    data = yaml.safe_load(yaml.safe_dump(TINY))
    change(data)
    with pytest.raises(StudyConfigError, match=message):
        StudyConfig.from_dict(data)


def test_task_sequences_are_seeded_paired_and_keep_their_prefix():
    config = tiny(experiments=50, tasks_per_sequence=4)
    seq = study.task_sequences(config)
    assert seq.shape == (50, 4, 2)
    np.testing.assert_array_equal(seq.sum(-1), 10.0)
    assert set(seq[..., 1].ravel()) <= set(range(1, 10))
    assert np.all(seq[:, 1:, 1] != seq[:, :-1, 1])  # every reconfiguration changes the weights
    np.testing.assert_array_equal(study.task_sequences(tiny(experiments=10, tasks_per_sequence=4)), seq[:10])
    assert not np.array_equal(study.task_sequences(tiny(experiments=50, tasks_per_sequence=4, seed=8)), seq)


# -- end to end --------------------------------------------------------------------------------


def test_records_are_complete_and_consistent(tiny_run):
    sequences = study.task_sequences(tiny())
    for variant in ("off_policy", "on_policy", "baseline"):
        for i in range(3):
            r = read(tiny_run, variant, i)
            assert set(study.RECORD_COLUMNS) <= set(r)
            assert len(r["episode"]) == 40
            w = np.stack([r["w_infeed"], r["w_thickness"]], -1)
            np.testing.assert_array_equal(w, np.repeat(sequences[i], 20, axis=0))
            reward = np.stack([r["reward_infeed"], r["reward_thickness"]], -1)
            np.testing.assert_allclose(r["h"], harmonic_mean(reward, w))
            assert np.all((reward >= 0) & (reward <= 10))
            assert all(np.all((r[f"action_{t}"] >= 0) & (r[f"action_{t}"] < 7)) for t in range(5))
            assert np.all(r["epsilon"] <= 0.1 + 1e-7)
    # paired: every variant meets the same friction in experiment i, different experiments differ
    f = [read(tiny_run, v, 1)["friction"] for v in ("off_policy", "on_policy", "baseline")]
    np.testing.assert_array_equal(f[0], f[1])
    np.testing.assert_array_equal(f[0], f[2])
    assert not np.array_equal(f[0], read(tiny_run, "off_policy", 0)["friction"])
    # the scalar baseline has no Q vector, the vector learner has one
    assert np.isnan(read(tiny_run, "baseline", 0)["q0_infeed"]).all()
    assert np.isfinite(read(tiny_run, "off_policy", 0)["q0_infeed"]).all()


def test_epsilon_restarts_per_task_and_baseline_starts_each_task_from_scratch(tiny_run):
    r = read(tiny_run, "off_policy", 0)
    np.testing.assert_allclose(r["epsilon"][r["task_episode"] == 0], 0.1)
    b = read(tiny_run, "baseline", 0)
    # before its first retraining of a task, the baseline's Q is untrained (zero), in every task
    first = b["task_episode"] < 10
    np.testing.assert_array_equal(b["q0_h"][first], 0.0)
    assert np.any(b["q0_h"][~first] != 0.0)
    assert np.any(r["q0_h"][(r["task_position"] == 1) & (r["task_episode"] < 10)] != 0.0)  # MORL transfers


def test_mcap_output_is_the_live_agent_format(tiny_run):
    from morl_control.log import read_log
    from morl_control.log.analysis import EpisodeTable

    contents = read_log(study.run_directory_paths(tiny_run, "off_policy", 2)["mcap"])
    assert contents.recovery.complete_episodes == 40
    table = EpisodeTable.from_log(contents)
    r = read(tiny_run, "off_policy", 2)
    np.testing.assert_allclose(table.reward[:, 0], r["reward_infeed"])
    assert table.task_ids() == [0, 1]
    np.testing.assert_allclose(table.weights[:, 1], r["w_thickness"])


def test_tables_match_the_records(tiny_run, tmp_path):
    from morl_control.study import figures as study_figures

    run = study_figures.StudyRun.load(tiny_run)
    rows = study_figures.summary_rows(run)
    r = run.records
    row = next(x for x in rows if x["variant"] == "on_policy" and x["position"] == "b" and x["bin"] == "10-20")
    per_exp = [r["h"][(r["variant"] == "on_policy") & (r["experiment"] == i) & (r["task_position"] == 1)
                      & (r["task_episode"] >= 10)].mean() for i in range(3)]
    assert row["n"] == 3
    assert row["mean"] == pytest.approx(np.mean(per_exp))
    assert row["mean_ci"][0] <= row["mean"] <= row["mean_ci"][1]
    ev = run.evaluations
    sel = (ev["variant"] == "on_policy") & (ev["task_position"] == 1) & (ev["task_episode"] == 20)
    assert row["oracle_fraction"] == pytest.approx(ev["oracle_fraction"][sel].mean())
    # a greedy policy of 20 episodes may still draw in too much (infeed reward 0, so H = 0)
    assert np.all(ev["oracle_h"] > 0)
    np.testing.assert_allclose(ev["oracle_fraction"], ev["greedy_h"] / ev["oracle_h"], rtol=1e-6)
    assert np.all((ev["oracle_fraction"] >= 0) & (ev["oracle_fraction"] <= 1.0 + 0.2))
    diffs = study_figures.paired_difference_rows(run)
    d = next(x for x in diffs if x["variant"] == "off_policy" and x["position"] == "a" and x["bin"] == "0-10")
    base = [r["h"][(r["variant"] == "baseline") & (r["experiment"] == i) & (r["task_position"] == 0)
                   & (r["task_episode"] < 10)].mean() for i in range(3)]
    off = [r["h"][(r["variant"] == "off_policy") & (r["experiment"] == i) & (r["task_position"] == 0)
                  & (r["task_episode"] < 10)].mean() for i in range(3)]
    assert d["mean_difference"] == pytest.approx(np.mean(off) - np.mean(base))

    page = study_figures.write_results_page(tiny_run, tmp_path / "page", command="morl-study tiny.yaml")
    text = page.read_text()
    for name in ("fig3_trajectories.png", "fig4_boxplots.png", "fig5_expectation_deviation.png"):
        assert (tmp_path / "page" / name).stat().st_size > 5000
        assert name in text
    assert "morl-study tiny.yaml" in text and "confirmed" in text
    assert "off-policy: systematic over-estimation" in text


def test_stratified_bootstrap_resamples_within_strata():
    from morl_control.study.figures import iqm, stratified_bootstrap_ci

    low, high = stratified_bootstrap_ci([np.zeros(5), np.full(5, 10.0)], lambda x: x.mean(1))
    assert low == high == 5.0  # each stratum keeps its size: the pooled mean cannot move
    low, high = stratified_bootstrap_ci([np.arange(20.0)], lambda x: x.mean(1))
    assert low < 9.5 < high
    assert iqm(np.array([0, 1, 2, 3, 4, 5, 6, 100.0])) == pytest.approx(3.5)


# -- resume and batching -------------------------------------------------------------------------


def test_rerun_skips_finished_experiments_and_redoes_missing_ones(tiny_run, tmp_path):
    run_dir = tmp_path / "run"
    shutil.copytree(tiny_run, run_dir)
    mtimes = {p: p.stat().st_mtime_ns for p in (run_dir / "records").rglob("*.parquet")}
    summary = study.run_study(tiny(mcap=True), run_dir, show_progress=False)
    assert summary["experiments_run"] == 0
    assert all(p.stat().st_mtime_ns == t for p, t in mtimes.items())
    lost = study.run_directory_paths(run_dir, "on_policy", 1)["records"]
    lost.unlink()
    summary = study.run_study(tiny(mcap=True, batch_size=1), run_dir, show_progress=False)  # batch size may change
    assert summary["experiments_run"] == 1
    redone, original = read(run_dir, "on_policy", 1), read(tiny_run, "on_policy", 1)
    for column in study.RECORD_COLUMNS:
        np.testing.assert_array_equal(redone[column], original[column], err_msg=column)


def test_rerun_with_a_different_config_is_refused(tiny_run, tmp_path):
    run_dir = tmp_path / "run"
    shutil.copytree(tiny_run, run_dir)
    with pytest.raises(StudyError, match="episodes_per_task"):
        study.run_study(tiny(episodes_per_task=30, bin_size=10), run_dir, show_progress=False)



def test_rerun_after_the_process_file_changed_is_refused(tmp_path):
    """A study names its process config by path; the run directory keeps what the file held, so a
    recalibrated file cannot mix two models in one run."""
    process = tmp_path / "process.yaml"
    process.write_text("calibration: {bending_factor: 2.0}\n")
    config = StudyConfig.from_dict({**yaml.safe_load(yaml.safe_dump(TINY)), "process": str(process)})
    run_dir = study.prepare_run_directory(config, tmp_path / "run")
    assert yaml.safe_load((run_dir / "config.yaml").read_text())["process"]["calibration"]["bending_factor"] == 2.0
    study.prepare_run_directory(config, run_dir)  # the same content: resumes
    process.write_text("calibration: {bending_factor: 2.5}\n")
    with pytest.raises(StudyError, match="process.calibration.bending_factor"):
        study.prepare_run_directory(config, run_dir)

def test_batched_and_one_by_one_learners_give_the_same_records(tiny_run, tmp_path):
    config = tiny(batch_size=1)
    data = config.to_dict()
    for i in (0, 2):
        study.run_unit(data, "off_policy", [i], tmp_path)
        alone, batched = read(tmp_path, "off_policy", i), read(tiny_run, "off_policy", i)
        for column in study.RECORD_COLUMNS:
            np.testing.assert_array_equal(alone[column], batched[column], err_msg=column)


def test_corrupt_records_file_is_named(tiny_run, tmp_path):
    run_dir = tmp_path / "run"
    shutil.copytree(tiny_run, run_dir)
    bad = study.run_directory_paths(run_dir, "baseline", 0)["records"]
    bad.write_bytes(b"not parquet")
    with pytest.raises(StudyError, match="exp_00000.parquet"):
        study.load_records(run_dir)


def test_cli_reports_bad_config(tmp_path, capsys):
    path = tmp_path / "bad.yaml"
    path.write_text(yaml.safe_dump({"study": {"name": "x", "seed": 1}}))
    assert study.main([str(path), "--run-dir", str(tmp_path / "run"), "--no-progress"]) == 2
    assert "lacks required keys" in capsys.readouterr().err


def test_local_process_pool_gives_the_same_records(tiny_run, tmp_path):
    config = tiny(batch_size=2, workers=2, experiments=2)
    config = StudyConfig.from_dict({**config.to_dict(), "variants": {"on_policy": TINY["variants"]["on_policy"],
                                                                     "baseline": TINY["variants"]["baseline"]}})
    study.run_study(config, tmp_path / "run", show_progress=False)
    for variant in ("on_policy", "baseline"):
        for i in (0, 1):
            np.testing.assert_array_equal(read(tmp_path / "run", variant, i)["h"], read(tiny_run, variant, i)["h"])


@pytest.mark.skipif(importlib.util.find_spec("ray") is None,
                    reason="Ray is an optional extra (pip install ray); the Ray executor test needs it")
def test_ray_executor_gives_the_same_records_as_the_local_one(tiny_run, tmp_path):
    config = StudyConfig.from_dict({**tiny(batch_size=1, experiments=2).to_dict(),
                                    "variants": {"off_policy": TINY["variants"]["off_policy"]}})
    summary = study.run_study(config, tmp_path / "run", executor="ray", show_progress=False)
    assert summary["experiments_run"] == 2
    for i in (0, 1):
        ray_records, local = read(tmp_path / "run", "off_policy", i), read(tiny_run, "off_policy", i)
        for column in study.RECORD_COLUMNS:
            np.testing.assert_array_equal(ray_records[column], local[column], err_msg=column)


def _children(pid: int) -> set[int]:
    """Live child processes of ``pid`` (from /proc)."""
    found = set()
    for stat in Path("/proc").glob("[0-9]*/stat"):
        try:
            fields = stat.read_text().rsplit(")", 1)[1].split()
        except OSError:
            continue
        if int(fields[1]) == pid and fields[0] != "Z":
            found.add(int(stat.parent.name))
    return found


def _alive(pid: int) -> bool:
    try:
        return Path(f"/proc/{pid}/stat").read_text().rsplit(")", 1)[1].split()[0] != "Z"
    except OSError:
        return False


@pytest.mark.skipif(not Path("/proc").is_dir(), reason="reads child processes from /proc")
def test_sigterm_stops_the_worker_processes(tmp_path):
    import os
    import signal
    import subprocess
    import sys
    import time

    data = yaml.safe_load(yaml.safe_dump(TINY))
    data["study"].update(experiments=2, batch_size=1, workers=2, episodes_per_task=5000)
    data["variants"] = {"off_policy": TINY["variants"]["off_policy"]}
    config_path = tmp_path / "long.yaml"
    config_path.write_text(yaml.safe_dump(data))
    proc = subprocess.Popen([sys.executable, "-m", "morl_control.study.experiment", str(config_path), "--run-dir",
                             str(tmp_path / "run"), "--no-progress"], cwd=REPO, stdout=subprocess.PIPE,
                            stderr=subprocess.STDOUT, text=True)
    try:
        deadline = time.monotonic() + 60
        while len(_children(proc.pid)) < 3 and time.monotonic() < deadline:  # manager + 2 workers
            time.sleep(0.2)
        workers = _children(proc.pid)
        assert len(workers) >= 3, proc.stdout.read() if proc.poll() is not None else "workers did not start"
        time.sleep(2.0)  # the workers are inside their (long) experiments
        os.kill(proc.pid, signal.SIGTERM)
        output, _ = proc.communicate(timeout=30)
    finally:
        if proc.poll() is None:
            proc.kill()
    assert proc.returncode == 130, output
    assert "interrupted" in output
    deadline = time.monotonic() + 10
    while any(_alive(pid) for pid in workers) and time.monotonic() < deadline:
        time.sleep(0.2)
    assert not any(_alive(pid) for pid in workers), "worker processes outlived the interrupted study"


def test_a_rewritten_page_names_the_command_that_makes_the_run(tiny_run, tmp_path):
    config = str(tiny_run / "config.yaml")
    args = [config, "--run-dir", str(tiny_run), "--results", str(tmp_path / "page"), "--no-progress"]
    assert study.main([*args, "--report-only"]) == 0
    command = next(x for x in (tmp_path / "page" / "README.md").read_text().splitlines() if x.startswith("- Command"))
    assert command == f"- Command: `morl-study {' '.join(args)}`"
