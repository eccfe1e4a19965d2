"""Analysis shared by replay and the study: H per task and bin, moving-average markers, expectation
deviation, the two figures."""
from __future__ import annotations

import math

import numpy as np
import pytest

from morl_control.log.analysis import (
    AnalysisError,
    EpisodeTable,
    expectation_deviation,
    format_summary_table,
    moving_average_markers,
    plot_expectation_deviation,
    plot_reward_trajectories,
    scalarized_rewards,
    task_summaries,
)


def two_task_table(n_per_task: int = 300, seed: int = 0) -> EpisodeTable:
    rng = np.random.default_rng(seed)
    n = 2 * n_per_task
    weights = np.where(np.arange(n)[:, None] < n_per_task, [9.0, 1.0], [1.0, 9.0])
    reward = rng.uniform(1, 9, size=(n, 2))
    failed = np.zeros(n, dtype=bool)
    failed[[3, n_per_task + 7]] = True
    reward[failed] = 0.0
    q = np.repeat(reward[:, None, :], 5, axis=1) + np.arange(5)[None, :, None] * 0.1
    return EpisodeTable(episode=np.arange(n), reward=reward, weights=weights,
                        task=(np.arange(n) >= n_per_task).astype(int), failed=failed, q_vectors=q, label="t")


def test_task_summary_bins_hold_the_mean_weighted_harmonic_mean():
    table = two_task_table(300)
    summaries = task_summaries(table, bin_size=250)
    assert [s.task for s in summaries] == [0, 1]
    assert summaries[0].weights == (9.0, 1.0) and summaries[1].weights == (1.0, 9.0)
    assert [s.episodes for s in summaries] == [300, 300] and [s.failures for s in summaries] == [1, 1]
    r, w = table.reward[:250], np.array([9.0, 1.0])
    expected = np.mean(w.sum() / (w[0] / np.maximum(r[:, 0], 1e-300) + w[1] / np.maximum(r[:, 1], 1e-300))
                       * (r > 0).all(axis=1))
    assert summaries[0].bin_mean_h[0] == pytest.approx(expected)
    assert len(summaries[0].bin_mean_h) == 2  # 250 + 50
    text = format_summary_table(summaries)
    assert "H[250:500)" in text and "1 (0.3%)" in text


def test_unknown_weights_give_nan_not_a_wrong_number():
    table = two_task_table(10)
    table.weights[4] = np.nan
    h = scalarized_rewards(table)
    assert math.isnan(h[4]) and np.isfinite(np.delete(h, 4)).all()
    assert math.isfinite(task_summaries(table, 5)[0].bin_mean_h[0])


def test_moving_average_markers_follow_the_paper_spacing():
    rewards = np.arange(1000.0)[:, None].repeat(2, axis=1)
    positions, means = moving_average_markers(rewards, step=100, window=200)
    np.testing.assert_array_equal(positions, np.arange(100, 1000, 100))
    assert means[0, 0] == pytest.approx(np.mean(np.arange(0, 200)))  # the surrounding 200 episodes
    assert means[-1, 1] == pytest.approx(np.mean(np.arange(800, 1000)))
    short_positions, short_means = moving_average_markers(rewards[:30], step=100, window=200)
    assert short_positions.tolist() == [15] and short_means[0, 0] == pytest.approx(14.5)
    with pytest.raises(AnalysisError):
        moving_average_markers(rewards, step=0)


def test_expectation_deviation_is_h_of_q_minus_h_of_reward_per_stage():
    table = two_task_table(20)
    dev = expectation_deviation(table)
    assert dev.shape == (40, 5)
    i = 10
    w = table.weights[i]
    h = lambda v: w.sum() / (w / v).sum()  # noqa: E731
    assert dev[i, 2] == pytest.approx(h(table.q_vectors[i, 2]) - h(table.reward[i]))
    assert (np.diff(dev[i]) > 0).all()  # the synthetic Q grows with t by construction


def test_bad_shapes_are_named():
    with pytest.raises(AnalysisError, match="reward"):
        EpisodeTable(episode=np.arange(3), reward=np.zeros((3, 3)), weights=np.ones((3, 2)),
                     task=np.zeros(3), failed=np.zeros(3))


def test_figures_are_written(tmp_path):
    table = two_task_table(120)
    fig3 = plot_reward_trajectories(table, tmp_path / "fig3.png")
    fig5 = plot_expectation_deviation([table, table], tmp_path / "sub" / "fig5.png")
    for path in (fig3, fig5):
        assert path.read_bytes()[:8] == b"\x89PNG\r\n\x1a\n" and path.stat().st_size > 10_000
    with pytest.raises(AnalysisError):
        plot_reward_trajectories(EpisodeTable(np.zeros(0), np.zeros((0, 2)), np.zeros((0, 2)), np.zeros(0),
                                              np.zeros(0)), tmp_path / "x.png")
