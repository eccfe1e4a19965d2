"""The learning benchmark judges learners on the process it is given, and refuses one it cannot read."""

from __future__ import annotations

import importlib
import json
import sys
from pathlib import Path

import pytest

REPO_ROOT = Path(__file__).resolve().parents[1]


def _bench():
    sys.path.insert(0, str(REPO_ROOT / "bench"))
    return importlib.import_module("bench_learning")


def test_a_friction_spread_keeps_the_rest_of_the_given_process():
    from sim_node.process import ProcessConfig

    bench = _bench()
    hand_fit = ProcessConfig.from_yaml(REPO_ROOT / "config" / "process_handfit.yaml")
    wide = bench.process_for("beta_1_75_5", hand_fit)
    assert (wide.friction.alpha, wide.friction.beta) == (1.75, 5.0)
    assert wide.calibration == hand_fit.calibration != ProcessConfig().calibration
    assert bench.process_for("beta_3_15").calibration == ProcessConfig().calibration


def test_a_small_grid_on_a_named_process_records_it(tmp_path, capsys):
    bench = _bench()
    out = tmp_path / "learning.json"
    args = ["--seeds", "2", "--episodes", "2", "--eval-episodes", "4", "--weights", "8,2", "--frictions",
            "beta_3_15", "--configs", "paper", "--parts", "grid", "--out", str(out)]
    assert bench.main(args + ["--process-config", str(REPO_ROOT / "config" / "process_handfit.yaml")]) == 0
    result = json.loads(out.read_text())
    assert result["process_config"].endswith("process_handfit.yaml")
    fractions = result["results"]["paper"]["beta_3_15"]["w_8_2"]["fraction_of_clairvoyant"]["per_seed"]
    assert len(fractions) == 2 and all(0.0 <= f <= 1.0 + 1e-9 for f in fractions)
    assert bench.main(args + ["--process-config", str(tmp_path / "missing.yaml")]) == 2
    assert "missing.yaml" in capsys.readouterr().err


def test_with_jobs_each_configuration_gets_the_figures_of_a_run_of_its_own(tmp_path):
    bench = _bench()
    small = ["--seeds", "2", "--episodes", "50", "--eval-episodes", "20", "--weights", "8,2", "--frictions",
             "beta_1_75_5", "--parts", "grid"]
    together, alone = tmp_path / "together.json", tmp_path / "alone.json"
    assert bench.main(small + ["--configs", "paper", "default", "--jobs", "2", "--out", str(together)]) == 0
    assert bench.main(small + ["--configs", "default", "--out", str(alone)]) == 0
    both, own = json.loads(together.read_text()), json.loads(alone.read_text())
    assert set(both["results"]) == {"default", "paper"}
    assert both["results"]["default"] == own["results"]["default"]


def test_the_shortfall_is_placed_at_the_friction_levels_where_it_arises():
    import numpy as np

    from morl_control.learning.evaluation import GreedyEvaluation
    from sim_node import solution_space

    bench = _bench()
    space = solution_space.enumerate_solution_space()
    w, schedule = (8.0, 2.0), [4, 3, 2, 3, 6]
    index = int(np.dot(schedule, 7 ** np.arange(4, -1, -1)))
    levels = space.friction_levels[[1, 1, 2, 4]]  # four episodes at three levels
    h_space = solution_space.harmonic_mean(space.rewards, w)
    best = h_space.argmax(1)
    all_schedules = solution_space.all_schedules()
    # learner 0 plays the fixed schedule, learner 1 the clairvoyant one (no shortfall)
    rewards = np.stack([space.rewards[[1, 1, 2, 4], index], space.rewards[[1, 1, 2, 4], best[[1, 1, 2, 4]]]])
    evaluation = GreedyEvaluation(mean_h=np.zeros(2), sem_h=np.zeros(2), mean_reward=np.zeros((2, 2)),
                                  failure_rate=np.zeros(2), oracle_fraction=None,
                                  schedules=np.stack([np.tile(schedule, (4, 1)), all_schedules[best[[1, 1, 2, 4]]]]),
                                  rewards=rewards, friction=levels)
    loss = bench.loss_by_friction_level(evaluation, [0], w, space, schedule)
    assert set(loss) == {f"{space.friction_levels[i]:.3f}" for i in (1, 2, 4)}
    assert sum(v["shortfall_share"] for v in loss.values()) == pytest.approx(1.0)
    for i in (1, 2, 4):
        entry = loss[f"{space.friction_levels[i]:.3f}"]
        assert entry["greedy_h"] == pytest.approx(entry["open_loop_h"]) == pytest.approx(h_space[i, index])
        assert entry["clairvoyant_h"] == pytest.approx(h_space[i].max())
    gap = h_space[[1, 2, 4]].max(1) - h_space[[1, 2, 4], index]
    share = loss[f"{space.friction_levels[1]:.3f}"]["shortfall_share"]
    assert share == pytest.approx(2 * gap[0] / (2 * gap[0] + gap[1:].sum()))
    for i, g in zip((1, 2, 4), gap, strict=True):  # the stages' losses add up to the level's gap
        assert sum(loss[f"{space.friction_levels[i]:.3f}"]["stage_regret"]) == pytest.approx(g, abs=1e-4)
    both = bench.loss_by_friction_level(evaluation, [0, 1], w, space, schedule)
    assert both[f"{space.friction_levels[1]:.3f}"]["greedy_h"] == pytest.approx(
        (h_space[1, index] + h_space[1].max()) / 2)


def test_stage_regret_names_the_decision_that_loses():
    import numpy as np

    from sim_node import solution_space

    bench = _bench()
    space = solution_space.enumerate_solution_space()
    h_space = solution_space.harmonic_mean(space.rewards, (9.0, 1.0))
    level = 5
    best = solution_space.all_schedules()[h_space[level].argmax()]
    # the clairvoyant schedule with its last action, or its fourth, replaced by the worst alternative
    variants = [best.copy() for _ in range(3)]
    for stage, v in ((4, variants[1]), (3, variants[2])):
        options = [np.r_[v[:stage], a, v[stage + 1:]] for a in range(7)]
        v[:] = min(options, key=lambda s: h_space[level, int(np.dot(s, 7 ** np.arange(4, -1, -1)))])
    regret = bench.stage_regret(np.stack(variants)[:, None, :], np.array([level]), h_space)[:, 0]
    assert np.allclose(regret[0], 0.0)
    assert np.allclose(regret[1, :4], 0.0) and regret[1, 4] > 0
    assert np.allclose(regret[2, :3], 0.0) and regret[2, 3] > 0
    value = h_space[level, [int(np.dot(v, 7 ** np.arange(4, -1, -1))) for v in variants]]
    assert np.allclose(regret.sum(1), h_space[level].max() - value)
