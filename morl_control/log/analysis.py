"""Figures and tables of a learning run, on plain numpy arrays (shared by ``replay`` and the batch study).

- :class:`EpisodeTable`: one row per episode (reward vector, weights in force, Q estimates, task index);
  built from a log with :meth:`EpisodeTable.from_log`, or directly from arrays by the study.
- :func:`task_summaries` / :func:`format_summary_table`: per task the weights, episode count, mean
  weighted harmonic mean H per 250-episode bin and failures.
- :func:`plot_reward_trajectories`: the seed paper's Fig. 3 (moving-average reward markers, one every
  100 episodes over the surrounding 200, colored by episode, over H contour lines; one panel per task).
- :func:`plot_expectation_deviation`: the paper's Fig. 5 (H(Q_t(s_t, a_t), w) - H(R, w) by episode,
  one color per stage t).
"""
from __future__ import annotations

import math
from collections.abc import Sequence
from dataclasses import dataclass
from pathlib import Path
from typing import TYPE_CHECKING, Any

import matplotlib

matplotlib.use("Agg")
import matplotlib.pyplot as plt  # noqa: E402
import numpy as np  # noqa: E402

from morl_interfaces.scalarization import harmonic_mean  # noqa: E402

if TYPE_CHECKING:
    from morl_control.log import LogContents

__all__ = [
    "DEFAULT_REWARD_SCALE", "EpisodeTable", "TaskSummary", "auto_marker_spacing", "expectation_deviation",
    "format_summary_table", "moving_average_markers", "plot_expectation_deviation", "plot_reward_trajectories",
    "scalarized_rewards", "summaries_to_dict", "task_summaries",
]

DEFAULT_REWARD_SCALE = 10.0
"""Both reward terms lie in [0, 10] (the seed paper; ``sim_node.process.RewardConfig.scale``)."""
H_CONTOUR_FRACTIONS = (0.2, 0.4, 0.6, 0.8)
"""The paper's Fig. 3 contour levels H(w) = 0.2 .. 0.8, as fractions of the reward scale."""


class AnalysisError(ValueError):
    """Arrays that do not describe a run (wrong shapes, nothing to analyse)."""


@dataclass
class EpisodeTable:
    """Per-episode arrays of one run, rows in episode order."""

    episode: np.ndarray  # (n,) int episode ids
    reward: np.ndarray  # (n, 2) (infeed, thickness)
    weights: np.ndarray  # (n, 2) (w_infeed, w_thickness) in force; NaN where unknown
    task: np.ndarray  # (n,) int task index (0, 1, ...; -1 = before any known weights)
    failed: np.ndarray  # (n,) bool
    q_vectors: np.ndarray | None = None  # (n, 5, 2) Q estimate of the chosen action per stage
    label: str = ""

    def __post_init__(self) -> None:
        self.episode = np.asarray(self.episode, dtype=int)
        self.reward = np.asarray(self.reward, dtype=float)
        self.weights = np.asarray(self.weights, dtype=float)
        self.task = np.asarray(self.task, dtype=int)
        self.failed = np.asarray(self.failed, dtype=bool)
        n = len(self.episode)
        shapes: dict[str, tuple[tuple[Any, ...], tuple[Any, ...]]]
        shapes = {"reward": (self.reward.shape, (n, 2)), "weights": (self.weights.shape, (n, 2)),
                  "task": (self.task.shape, (n,)), "failed": (self.failed.shape, (n,))}
        if self.q_vectors is not None:
            self.q_vectors = np.asarray(self.q_vectors, dtype=float)
            q = self.q_vectors.shape
            shapes["q_vectors"] = (q, (n, q[1], 2) if len(q) == 3 else (n, "T", 2))
        for name, (got, want) in shapes.items():
            if got != want:
                raise AnalysisError(f"EpisodeTable.{name} has shape {got}, expected {want} for {n} episodes")

    def __len__(self) -> int:
        return len(self.episode)

    @classmethod
    def from_log(cls, contents: LogContents) -> EpisodeTable:
        """Table of the complete episodes of a log. A task starts at every weights change that puts
        different weights in force (re-publishing the same weights does not start a task)."""
        episodes = contents.episodes
        starts: list[tuple[int, tuple[float, float]]] = []
        for change in contents.weights_changes:
            if starts and change.effective_episode <= starts[-1][0]:
                starts[-1] = (starts[-1][0], change.weights)  # several changes for one boundary: last wins
            elif not starts or change.weights != starts[-1][1]:
                starts.append((change.effective_episode, change.weights))
        ids = np.array([e.episode for e in episodes], dtype=int)
        boundaries = np.array([s[0] for s in starts], dtype=int)
        task = np.searchsorted(boundaries, ids, side="right") - 1 if len(boundaries) else np.full(len(ids), -1)
        return cls(
            episode=ids,
            reward=np.array([e.reward for e in episodes], dtype=float).reshape(-1, 2),
            weights=np.array([e.weights for e in episodes], dtype=float).reshape(-1, 2),
            task=task,
            failed=np.array([e.failed for e in episodes], dtype=bool),
            q_vectors=np.array([e.q_vectors for e in episodes], dtype=float).reshape(len(episodes), 5, 2),
            label=Path(contents.path).stem,
        )

    def task_ids(self) -> list[int]:
        """Task indices in order of first appearance."""
        return list(dict.fromkeys(self.task.tolist()))

    def task_weights(self, task: int) -> np.ndarray:
        """The weights of ``task`` (its most common known weights; NaN when none is known)."""
        w = self.weights[self.task == task]
        w = w[np.isfinite(w).all(axis=1)]
        if len(w) == 0:
            return np.full(2, np.nan)
        values, counts = np.unique(w, axis=0, return_counts=True)
        return values[counts.argmax()]


def scalarized_rewards(table: EpisodeTable) -> np.ndarray:
    """H(R, w) of every episode under the weights in force (NaN where the weights are unknown)."""
    out = np.full(len(table), np.nan)
    known = np.isfinite(table.weights).all(axis=1)
    if known.any():
        out[known] = harmonic_mean(table.reward[known], table.weights[known])
    return out


def expectation_deviation(table: EpisodeTable) -> np.ndarray:
    """(n, T) expectation deviation H(Q_t(s_t, a_t), w) - H(R, w) per episode and stage t."""
    if table.q_vectors is None:
        raise AnalysisError("the table has no Q estimates (q_vectors) for the expectation deviation")
    h_reward = scalarized_rewards(table)
    out = np.full(table.q_vectors.shape[:2], np.nan)
    known = np.isfinite(table.weights).all(axis=1)
    if known.any():
        h_q = harmonic_mean(table.q_vectors[known], table.weights[known][:, None, :])
        out[known] = h_q - h_reward[known][:, None]
    return out


# ----------------------------------------------------------------------------------------------- table
@dataclass(frozen=True)
class TaskSummary:
    task: int
    weights: tuple[float, float]  # (w_infeed, w_thickness)
    episodes: int
    first_episode: int
    last_episode: int
    bin_mean_h: tuple[float, ...]  # mean H(R, w) per bin of ``bin_size`` episodes from the task start
    failures: int
    bin_size: int


def task_summaries(table: EpisodeTable, bin_size: int = 250) -> list[TaskSummary]:
    """Per task: weights, number of episodes, mean H per ``bin_size``-episode bin, failures."""
    if bin_size < 1:
        raise AnalysisError(f"bin_size must be >= 1, got {bin_size}")
    h = scalarized_rewards(table)
    out = []
    for task in table.task_ids():
        rows = np.flatnonzero(table.task == task)
        bins = []
        for start in range(0, len(rows), bin_size):
            values = h[rows[start:start + bin_size]]
            values = values[np.isfinite(values)]
            bins.append(float(values.mean()) if len(values) else math.nan)
        w = table.task_weights(task)
        out.append(TaskSummary(task=task, weights=(float(w[0]), float(w[1])), episodes=len(rows),
                               first_episode=int(table.episode[rows[0]]), last_episode=int(table.episode[rows[-1]]),
                               bin_mean_h=tuple(bins), failures=int(table.failed[rows].sum()), bin_size=bin_size))
    return out


def format_summary_table(summaries: Sequence[TaskSummary]) -> str:
    """Plain-text table: one row per task, one column per H bin."""
    if not summaries:
        return "(no complete episodes)"
    bin_size = summaries[0].bin_size
    n_bins = max(len(s.bin_mean_h) for s in summaries)
    head = ["task", "w_infeed", "w_thickness", "episodes", "range"]
    head += [f"H[{b * bin_size}:{(b + 1) * bin_size})" for b in range(n_bins)] + ["failures"]
    rows = []
    for s in summaries:
        row = ["?" if s.task < 0 else str(s.task), f"{s.weights[0]:g}", f"{s.weights[1]:g}", str(s.episodes),
               f"{s.first_episode}-{s.last_episode}"]
        row += [("-" if math.isnan(v) else f"{v:.3f}") for v in s.bin_mean_h] + [""] * (n_bins - len(s.bin_mean_h))
        row.append(f"{s.failures} ({100.0 * s.failures / s.episodes:.1f}%)")
        rows.append(row)
    widths = [max(len(r[i]) for r in [head, *rows]) for i in range(len(head))]
    fmt = lambda r: "  ".join(c.rjust(w) for c, w in zip(r, widths, strict=False))  # noqa: E731
    return "\n".join([fmt(head), "  ".join("-" * w for w in widths), *map(fmt, rows)])


def summaries_to_dict(summaries: Sequence[TaskSummary]) -> list[dict]:
    """JSON-ready form of :func:`task_summaries` (NaN -> None)."""
    clean = lambda v: None if isinstance(v, float) and math.isnan(v) else v  # noqa: E731
    return [{"task": s.task, "w_infeed": clean(s.weights[0]), "w_thickness": clean(s.weights[1]),
             "episodes": s.episodes, "first_episode": s.first_episode, "last_episode": s.last_episode,
             "bin_size": s.bin_size, "bin_mean_h": [clean(v) for v in s.bin_mean_h], "failures": s.failures}
            for s in summaries]


# -------------------------------------------------------------------------------------------- figure 3
def moving_average_markers(rewards: np.ndarray, step: int = 100, window: int = 200) -> tuple[np.ndarray, np.ndarray]:
    """Markers of one task: at positions ``step, 2 step, ...`` (< n) the mean reward vector over the
    surrounding ``window`` episodes (clipped to the task). A task shorter than ``step`` gets one marker
    at its middle with its overall mean. Returns (positions (m,), means (m, 2))."""
    rewards = np.asarray(rewards, dtype=float)
    n = len(rewards)
    if step < 1 or window < 1:
        raise AnalysisError(f"step and window must be >= 1, got {step}, {window}")
    if n == 0:
        return np.zeros(0, dtype=int), np.zeros((0, rewards.shape[-1] if rewards.ndim == 2 else 2))
    positions = np.arange(step, n, step)
    if len(positions) == 0:
        positions = np.array([n // 2])
    half = window // 2
    means = np.array([rewards[max(0, p - half):min(n, p + window - half)].mean(axis=0) for p in positions])
    return positions, means


def auto_marker_spacing(table: EpisodeTable) -> tuple[int, int]:
    """The paper's (100, 200) for 1000-episode tasks, scaled down for shorter tasks (>= 5 markers)."""
    lengths = [int((table.task == t).sum()) for t in table.task_ids()] or [0]
    step = max(1, min(100, min(lengths) // 5))
    return step, 2 * step


def _panel_grid(n: int) -> tuple[int, int]:
    cols = max(1, math.ceil(math.sqrt(n)))
    return math.ceil(n / cols), cols


def plot_reward_trajectories(table: EpisodeTable, path: str | Path, *, step: int | None = None,
                             window: int | None = None, reward_scale: float = DEFAULT_REWARD_SCALE,
                             title: str | None = None) -> Path:
    """The paper's Fig. 3: per task, moving-average reward markers colored by episode over contour
    lines H(R, w) = 0.2, 0.4, 0.6, 0.8 (x reward scale) of that task's weights. Writes a PNG."""
    if len(table) == 0:
        raise AnalysisError("no episodes to plot")
    if step is None or window is None:
        auto_step, auto_window = auto_marker_spacing(table)
        step, window = step or auto_step, window or auto_window
    tasks = table.task_ids()
    rows, cols = _panel_grid(len(tasks))
    fig, axes = plt.subplots(rows, cols, figsize=(4.6 * cols, 4.2 * rows), squeeze=False, sharex=True, sharey=True)
    grid = np.linspace(reward_scale * 1e-3, reward_scale, 200)
    gx, gy = np.meshgrid(grid, grid)
    norm = matplotlib.colors.Normalize(vmin=int(table.episode.min()), vmax=max(int(table.episode.max()), 1))
    scatter = None
    for ax, task in zip(axes.flat, tasks, strict=False):
        rows_t = np.flatnonzero(table.task == task)
        w = table.task_weights(task)
        if np.isfinite(w).all():
            h = harmonic_mean(np.stack([gx, gy], axis=-1), w)
            levels = [f * reward_scale for f in H_CONTOUR_FRACTIONS]
            contours = ax.contour(gx, gy, h, levels=levels, colors="0.55", linewidths=0.9)
            ax.clabel(contours, fmt=lambda v: f"H={v:g}", fontsize=7)
            name = f"w_infeed={w[0]:g}, w_thickness={w[1]:g}"
        else:
            name = "weights unknown"
        positions, means = moving_average_markers(table.reward[rows_t], step, window)
        ax.plot(means[:, 0], means[:, 1], color="0.3", linewidth=0.6, zorder=2)
        scatter = ax.scatter(means[:, 0], means[:, 1], c=table.episode[rows_t][positions], cmap="viridis",
                             norm=norm, s=36, edgecolors="k", linewidths=0.4, zorder=3)
        ax.set_title(f"task {task}: {name}\n{len(rows_t)} episodes", fontsize=9)
        ax.set_xlim(0, reward_scale)
        ax.set_ylim(0, reward_scale)
        ax.set_aspect("equal")
        ax.grid(alpha=0.2)
    for ax in axes.flat[len(tasks):]:
        ax.set_visible(False)
    for ax in axes[-1, :]:
        ax.set_xlabel("reward infeed (material efficiency)")
    for ax in axes[:, 0]:
        ax.set_ylabel("reward thickness")
    fig.suptitle(title or f"{table.label} moving average reward (marker every {step} episodes, "
                 f"mean over {window})", fontsize=10)
    assert scatter is not None, "no task was drawn"
    fig.colorbar(scatter, ax=axes.ravel().tolist(), label="episode", shrink=0.85)
    return _save(fig, path)


# -------------------------------------------------------------------------------------------- figure 5
def plot_expectation_deviation(tables: Sequence[EpisodeTable], path: str | Path, *, smooth: int | None = None,
                               title: str | None = None) -> Path:
    """The paper's Fig. 5: H(Q_t(s_t, a_t), w) - H(R, w) by episode, a color per stage t; one panel per
    table (e.g. on-policy and off-policy runs). Points per episode plus a moving average per stage;
    dashed lines mark task starts. Writes a PNG."""
    tables = [t for t in tables if len(t)]
    if not tables:
        raise AnalysisError("no episodes to plot")
    fig, axes = plt.subplots(len(tables), 1, figsize=(9, 3.4 * len(tables)), squeeze=False)
    colors = plt.get_cmap("tab10")
    for ax, table in zip(axes[:, 0], tables, strict=False):
        deviation = expectation_deviation(table)
        k = smooth or max(1, min(50, len(table) // 20))
        for t in range(deviation.shape[1]):
            ax.scatter(table.episode, deviation[:, t], s=3, alpha=0.25, color=colors(t), linewidths=0)
            finite = np.isfinite(deviation[:, t])
            if finite.sum() >= k:
                smoothed = np.convolve(deviation[finite, t], np.ones(k) / k, mode="valid")
                ax.plot(table.episode[finite][k - 1:], smoothed, color=colors(t), linewidth=1.4, label=f"t = {t}")
            else:
                ax.plot([], [], color=colors(t), label=f"t = {t}")
        ax.axhline(0.0, color="k", linewidth=0.8)
        finite = deviation[np.isfinite(deviation)]
        if len(finite):  # a few failed episodes (H(R) = 0) must not squash the rest
            low, high = np.percentile(finite, [0.5, 99.5])
            pad = 0.1 * max(high - low, 1e-9)
            ax.set_ylim(min(low, 0.0) - pad, max(high, 0.0) + pad)
        for task in table.task_ids()[1:]:
            ax.axvline(table.episode[table.task == task][0], color="0.5", linestyle="--", linewidth=0.8)
        ax.set_ylabel("H(Q_t, w) - H(R, w)")
        ax.set_title(f"{table.label}: expectation deviation (lines: moving average over {k} episodes)", fontsize=9)
        ax.legend(fontsize=7, ncol=deviation.shape[1], loc="upper right")
        ax.grid(alpha=0.2)
    axes[-1, 0].set_xlabel("episode")
    if title:
        fig.suptitle(title, fontsize=10)
    return _save(fig, path)


def _save(fig: plt.Figure, path: str | Path) -> Path:
    path = Path(path)
    path.parent.mkdir(parents=True, exist_ok=True)
    fig.savefig(path, dpi=110, bbox_inches="tight")
    plt.close(fig)
    return path
