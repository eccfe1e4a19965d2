"""Solution space, Pareto front, oracle table and CLI (on a reduced friction set, coarser steps)."""
from __future__ import annotations

import json
from pathlib import Path

import numpy as np
import pytest
import yaml

from sim_node.process import ProcessConfig, simulate_schedules
from sim_node.solution_space import (
    N_SCHEDULES,
    all_schedules,
    enumerate_solution_space,
    friction_prediction_accuracy,
    harmonic_mean,
    main,
    oracle_table,
    pareto_mask,
)

SMALL = {"friction": {"n_levels": 3}, "numerics": {"substep_mm": 1.0}}


@pytest.fixture(scope="module")
def space():
    return enumerate_solution_space(ProcessConfig.from_dict(SMALL))


def test_enumeration_equals_direct_simulation(space) -> None:
    assert space.rewards.shape == (3, N_SCHEDULES, 2) and space.schedules.shape == (N_SCHEDULES, 5)
    assert len({tuple(s) for s in all_schedules()}) == N_SCHEDULES
    idx = np.random.default_rng(0).integers(0, N_SCHEDULES, 40)
    for li, mu in enumerate(space.friction_levels):
        direct = simulate_schedules(space.schedules[idx], mu, space.config)
        np.testing.assert_allclose(direct["rewards"], space.rewards[li, idx], atol=1e-9)
        np.testing.assert_allclose(direct["observations"], space.observations(li, idx), atol=1e-6)
        np.testing.assert_array_equal(direct["failed"], space.failed[li, idx])


def test_pareto_mask_matches_brute_force() -> None:
    rng = np.random.default_rng(1)
    pts = np.round(rng.random((300, 2)) * 10, 1)  # with ties
    dominated = np.array([np.any(np.all(pts >= p, axis=1) & np.any(pts > p, axis=1)) for p in pts])
    np.testing.assert_array_equal(pareto_mask(pts), ~dominated)


def test_objectives_conflict_at_the_figure_friction(space) -> None:
    r = space.rewards[1]  # mu = 0.028
    front = pareto_mask(r)
    assert front.sum() >= 30
    # (the CalculiX runs there spread 8.6 and 7.9 points; the model's thickness spans less, docs/simulator.md)
    assert np.ptp(r[:, 0]) > 3.5 and np.ptp(r[:, 1]) > 3
    everywhere = space.rewards.reshape(-1, 2)  # over all BHF schedules and friction levels
    assert np.ptp(everywhere[:, 0]) > 5 and np.ptp(everywhere[:, 1]) > 4
    on = r[front]
    order = np.argsort(on[:, 0])
    assert np.all(np.diff(on[order, 1]) <= 0)  # along the front, one objective is bought with the other


def test_harmonic_mean_edge_cases() -> None:
    assert harmonic_mean(np.array([5.0, 5.0]), (5, 5)) == pytest.approx(5.0)
    assert harmonic_mean(np.array([0.0, 8.0]), (9, 1)) == 0.0
    assert harmonic_mean(np.array([0.0, 8.0]), (0, 10)) == pytest.approx(8.0)
    assert harmonic_mean(np.array([2.0, 8.0]), (1, 1)) == pytest.approx(2 / (1 / 2 + 1 / 8))
    for bad in [(-1, 11), (np.nan, 1), (0, 0), (1, 2, 3)]:
        with pytest.raises(ValueError, match="weight"):
            harmonic_mean(np.array([1.0, 1.0]), bad)


def test_oracle_order_and_timing_matters(space) -> None:
    table = oracle_table(space, feedback_samples=400)
    assert len(table["rows"]) == 9
    gains = []
    for row in table["rows"]:
        assert row["clairvoyant"] + 1e-9 >= row["feedback_after_stage2"] - 0.05
        assert row["clairvoyant"] + 1e-9 >= row["open_loop"] >= row["constant"] - 1e-9
        if len(set(row["open_loop_schedule"])) > 1:
            gains.append(row["open_loop"] - row["constant"])
    assert max(gains) > 0.3  # a non-constant schedule beats the best constant one clearly


def test_early_observations_reveal_friction(space) -> None:
    acc = friction_prediction_accuracy(space, stages=2, samples=3000)
    assert acc["accuracy"] > acc["chance_modal_level"] + 0.2


def test_cli_writes_the_report(tmp_path: Path) -> None:
    cfg_path = tmp_path / "small.yaml"
    cfg_path.write_text(yaml.safe_dump({"friction": {"n_levels": 2}, "numerics": {"substep_mm": 1.0}}))
    out = tmp_path / "out"
    assert main(["--out", str(out), "--config", str(cfg_path), "--no-csv", "--samples", "200"]) == 0
    table = json.loads((out / "oracle.json").read_text())
    assert [r["w_thickness"] for r in table["rows"]] == list(range(1, 10))
    assert (out / "solution_space_mu0.028.png").stat().st_size > 10_000
    data = np.load(out / "solution_space.npz")
    assert data["rewards"].shape == (2, N_SCHEDULES, 2)
    bad = tmp_path / "bad.yaml"
    bad.write_text("friction: {n_levels: -3}\n")
    assert main(["--out", str(out), "--config", str(bad)]) == 2
