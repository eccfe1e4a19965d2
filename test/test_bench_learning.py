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
    # learner 0 plays the fixed schedule, learner 1 the clairvoyant one (no shortfall)
    rewards = np.stack([space.rewards[[1, 1, 2, 4], index], space.rewards[[1, 1, 2, 4], best[[1, 1, 2, 4]]]])
    evaluation = GreedyEvaluation(mean_h=np.zeros(2), sem_h=np.zeros(2), mean_reward=np.zeros((2, 2)),
                                  failure_rate=np.zeros(2), oracle_fraction=None,
                                  schedules=np.zeros((2, 4, 5), dtype=int), rewards=rewards, friction=levels)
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
    both = bench.loss_by_friction_level(evaluation, [0, 1], w, space, schedule)
    assert both[f"{space.friction_levels[1]:.3f}"]["greedy_h"] == pytest.approx(
        (h_space[1, index] + h_space[1].max()) / 2)
