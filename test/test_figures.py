"""The study's figures and the solution-space PNG: what an engineer reads off them is drawn.

The run is synthetic (records written in the study's layout, rewards of real schedules of a coarse
process), so that the figures are checked without training a learner.
"""

from __future__ import annotations

from pathlib import Path

import numpy as np
import pytest
import yaml
from matplotlib.collections import PathCollection
from matplotlib.contour import ContourSet
from matplotlib.lines import Line2D

from morl_control.learning.evaluation import oracle_reference
from morl_control.study import experiment as study
from morl_control.study import figures
from morl_interfaces.scalarization import harmonic_mean
from sim_node import solution_space

COARSE = {"friction": {"n_levels": 3}, "numerics": {"substep_mm": 1.0}}
CONFIG = {
    "study": {"name": "figures", "seed": 3, "experiments": 2, "tasks_per_sequence": 2, "episodes_per_task": 40,
              "bin_size": 10, "eval_episodes": 0},
    "variants": {"off_policy": {"variant": "morl", "update": "off_policy"}, "baseline": {"variant": "baseline"}},
    "process": COARSE,
}


def _records(config: study.StudyConfig, space, variant: str, experiment: int, rng) -> dict[str, np.ndarray]:
    """One experiment's records: each episode the outcome of a real schedule at a drawn friction level,
    better schedules as the task goes on (so that the trajectory moves)."""
    weights = study.task_sequences(config)[experiment]
    n_tasks, n_ep = config.tasks_per_sequence, config.episodes_per_task
    rows: dict[str, list] = {c: [] for c in study.RECORD_COLUMNS}
    for position in range(n_tasks):
        w = weights[position]
        h_all = harmonic_mean(space.rewards, w)  # (L, S)
        order = np.argsort(h_all.mean(0))
        for e in range(n_ep):
            level = int(rng.integers(space.friction_levels.size))
            quantile = min(0.99, 0.3 + 0.7 * e / n_ep + 0.05 * rng.standard_normal())
            s = int(order[int(max(quantile, 0.0) * (len(order) - 1))])
            reward = space.rewards[level, s]
            values = {"experiment": experiment, "variant": variant, "task_position": position,
                      "w_infeed": w[0], "w_thickness": w[1], "episode": position * n_ep + e, "task_episode": e,
                      "reward_infeed": reward[0], "reward_thickness": reward[1], "h": h_all[level, s],
                      "failed": bool(space.failed[level, s]), "epsilon": 0.1, "explored_stages": 0,
                      "friction": space.friction_levels[level], "rim_draw_in_mm": space.rim_draw_in_mm[level, s],
                      "min_thickness_mm": space.min_thickness_mm[level, s]}
            for t in range(study.N_STAGES):
                values.update({f"action_{t}": space.schedules[s, t], f"q{t}_infeed": reward[0],
                               f"q{t}_thickness": reward[1], f"q{t}_h": h_all[level, s]})
            for key, value in values.items():
                rows[key].append(value)
    return {k: np.asarray(v) for k, v in rows.items()}


@pytest.fixture(scope="module")
def config() -> study.StudyConfig:
    return study.StudyConfig.from_dict(CONFIG)


@pytest.fixture(scope="module")
def space(config):
    return figures.solution_space_of(config.process_config())


@pytest.fixture(scope="module")
def run_dir(tmp_path_factory, config, space) -> Path:
    root = study.prepare_run_directory(config, tmp_path_factory.mktemp("figures") / "run")
    rng = np.random.default_rng(0)
    for variant in ("off_policy", "baseline"):
        for experiment in range(config.experiments):
            path = study.run_directory_paths(root, variant, experiment)["records"]
            study._write_parquet(_records(config, space, variant, experiment, rng), path)
    return root


def _labelled(ax, kind):
    return {artist.get_label(): artist for artist in ax.get_children() if isinstance(artist, kind)}


def test_fig3_draws_the_reachable_set_its_front_and_isolines_zoomed_to_the_data(run_dir, space):
    run = figures.StudyRun.load(run_dir)
    fig = figures.trajectories_figure(run, "off_policy", 0, space, step=5, window=10)
    panels = [ax for ax in fig.axes if ax.get_visible() and ax.get_label() != "<colorbar>"]
    assert len(panels) == 2  # one per task
    r = run.records
    for task, ax in enumerate(panels):
        scatters = [c for c in ax.collections if isinstance(c, PathCollection)]
        reachable = next(c for c in scatters if c.get_label().startswith("reachable set"))
        met = r["friction"][(r["variant"] == "off_policy") & (r["experiment"] == 0) & (r["task_position"] == task)]
        expected, levels = figures.reachable_rewards(space, met)
        assert len(levels) == len(np.unique(met)) and len(reachable.get_offsets()) == len(expected) > 100
        front = _labelled(ax, Line2D)["its Pareto front"].get_xydata()
        dominated = [(expected[:, 0] >= x) & (expected[:, 1] >= y) & ((expected[:, 0] > x) | (expected[:, 1] > y))
                     for x, y in front]
        assert not np.any(dominated)  # every front point is undominated in the reachable set
        assert any(isinstance(c, ContourSet) for c in ax.collections)  # the H isolines
        assert any(t.get_text().startswith("H=") for t in ax.texts)
        # zoomed: the trajectory markers fill a good part of the axes instead of a corner of 0..10
        markers = next(c for c in scatters if c is not reachable).get_offsets()
        (x0, x1), (y0, y1) = ax.get_xlim(), ax.get_ylim()
        assert x1 - x0 < 10 and y1 - y0 < 10
        assert np.all((markers[:, 0] >= x0) & (markers[:, 0] <= x1) & (markers[:, 1] >= y0) & (markers[:, 1] <= y1))
    legend = [t.get_text() for t in fig.legends[0].get_texts()]
    assert "moving average over 10 episodes, marker every 5" in legend and "its Pareto front" in legend
    assert any(t.startswith("reachable set") for t in legend) and any(t.startswith("H(R, w) isolines") for t in legend)
    assert "moving average over 10 episodes" in fig.get_suptitle()


def test_fig4_shows_the_clairvoyant_and_open_loop_oracle_as_lines(run_dir, space, config):
    run = figures.StudyRun.load(run_dir)
    fig = figures.box_figure(run, space=space)
    ax = fig.axes[0]
    lines = _labelled(ax, Line2D)
    r = run.records
    mine = r["variant"] == "off_policy"
    weights, count = np.unique(np.stack([r["w_infeed"][mine], r["w_thickness"][mine]], -1), axis=0, return_counts=True)
    references = [oracle_reference(w, config.process_config()) for w in weights]
    clairvoyant = lines["clairvoyant oracle"].get_ydata()
    open_loop = lines["best open-loop schedule"].get_ydata()
    assert clairvoyant[0] == pytest.approx(np.average([o.clairvoyant for o in references], weights=count))
    assert open_loop[0] == pytest.approx(np.average([o.best_open_loop for o in references], weights=count))
    assert clairvoyant[0] >= open_loop[0]
    legend = fig.legends[0]
    texts = [t.get_text() for t in legend.get_texts()]
    assert {"task a", "task b", "baseline (all its tasks)"} <= set(texts)
    assert any(t.startswith("clairvoyant oracle") for t in texts) and any("open-loop" in t for t in texts)
    assert min(t.get_fontsize() for t in legend.get_texts()) >= 9


def test_results_page_states_the_window_and_writes_every_figure(run_dir, tmp_path):
    page = figures.write_results_page(run_dir, tmp_path / "page")
    text = page.read_text()
    assert "Moving average of the reward vector over 16 episodes, a marker every 8" in text  # 40-episode tasks
    for name in ("fig3_trajectories.png", "fig4_boxplots.png", "fig5_expectation_deviation.png"):
        assert (tmp_path / "page" / name).stat().st_size > 10_000, name


def test_the_wall_time_says_which_experiments_it_covers(run_dir, tmp_path, config):
    import shutil

    from morl_control.study.experiment import record_timing

    total = config.experiments * 2  # off_policy and baseline
    resumed = shutil.copytree(run_dir, tmp_path / "resumed")
    record_timing(resumed, {"wall_s": 12.0, "experiments_run": 1}, "local", 2)  # the first run was interrupted
    line = next(x for x in figures.write_results_page(resumed, tmp_path / "page").read_text().splitlines()
                if x.startswith("- Wall time"))
    assert "12 s" in line and f"covers 1 of the {total} experiments" in line
    record_timing(resumed, {"wall_s": 30.0, "experiments_run": total - 1}, "local", 2)
    line = next(x for x in figures.write_results_page(resumed, tmp_path / "page").read_text().splitlines()
                if x.startswith("- Wall time"))
    assert "42 s" in line and "covers" not in line


def test_solution_space_png_is_named_by_its_friction(tmp_path, capsys):
    cfg = tmp_path / "coarse.yaml"
    cfg.write_text(yaml.safe_dump(COARSE))
    out = tmp_path / "out"
    args = ["--out", str(out), "--config", str(cfg), "--no-csv", "--samples", "50"]
    assert solution_space.main([*args, "--friction", "0.014"]) == 0
    assert [p.name for p in out.glob("*.png")] == ["solution_space_mu0.014.png"]
    assert "solution_space_mu0.014.png" in capsys.readouterr().out
    assert solution_space.main([*args, "--friction", "0.03"]) == 2
    err = capsys.readouterr().err.strip()
    assert err.count("\n") == 0 and "0.03 is not a friction level" in err and "0.014, 0.028, 0.042" in err
