"""Statistics, figures and the results page of a ``morl-study`` run (plain numpy/scipy/matplotlib).

- :func:`bin_means`: per experiment, task position and bin the mean H(R, w) (the unit of statistics:
  experiments are independent, episodes within one are not).
- :func:`summary_rows`: per variant, task position and bin the mean and IQM over experiments with
  95 % stratified-bootstrap intervals, and the greedy policy's H as a fraction of the oracle.
- :func:`paired_difference_rows`: variant minus baseline on the same experiment (same weights,
  friction and noise draws), with bootstrap intervals.
- :func:`plot_trajectories` (Fig. 3): one experiment's moving-average reward vector per task inside the
  task's reachable set (all 7^5 schedules at the friction levels the task met), its Pareto front and the
  H isolines of the task's weights, zoomed to the data.
- :func:`plot_box_by_position` (Fig. 4), with the clairvoyant and best open-loop oracle as lines; Fig. 5
  comes from :mod:`morl_control.log.analysis`.
- :func:`evaluate_claims` and :func:`write_results_page`: the paper's qualitative claims, checked.
"""
from __future__ import annotations

import json
import math
import os
from collections.abc import Callable, Mapping, Sequence
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import matplotlib

matplotlib.use("Agg")
import matplotlib.pyplot as plt  # noqa: E402
import numpy as np  # noqa: E402
from matplotlib.colors import Normalize  # noqa: E402
from matplotlib.figure import Figure  # noqa: E402
from matplotlib.lines import Line2D  # noqa: E402
from matplotlib.patches import Patch  # noqa: E402
from matplotlib.ticker import MaxNLocator  # noqa: E402
from scipy import stats  # noqa: E402

from morl_control.log.analysis import (  # noqa: E402
    DEFAULT_REWARD_SCALE,
    EpisodeTable,
    auto_marker_spacing,
    moving_average_markers,
    plot_expectation_deviation,
)
from morl_control.study.experiment import N_STAGES, StudyConfig, StudyError, load_records  # noqa: E402
from morl_interfaces.scalarization import harmonic_mean  # noqa: E402

POSITION_NAMES = "abcdefghijklmnopqrstuvwxyz"
BASELINE_COLOR = "tab:red"
POSITION_COLORS = ("tab:blue", "tab:green", "tab:purple", "tab:orange", "tab:brown", "tab:pink")
BOOTSTRAP_SAMPLES = 2000
CLAIRVOYANT_STYLE: dict[str, Any] = {"color": "k", "linestyle": "--", "linewidth": 1.2}
OPEN_LOOP_STYLE: dict[str, Any] = {"color": "0.35", "linestyle": ":", "linewidth": 1.6}
REACHABLE_GRID = 0.01  # reward resolution of the drawn reachable set (distinct points only)


def iqm(values: np.ndarray, axis: int = -1) -> np.ndarray:
    """Interquartile mean: the mean of the middle 50 % (scipy's 25 % trimmed mean)."""
    return stats.trim_mean(values, 0.25, axis=axis)


def stratified_bootstrap_ci(strata: Sequence[np.ndarray], statistic: Callable[[np.ndarray], np.ndarray],
                            n_boot: int = BOOTSTRAP_SAMPLES, confidence: float = 0.95,
                            seed: int = 0) -> tuple[float, float]:
    """Percentile interval of ``statistic`` when each stratum is resampled with replacement on its own
    (rliable's stratified bootstrap; one stratum is the plain bootstrap).

    ``statistic`` maps an array ``(n_boot, n)`` of pooled resamples to ``(n_boot,)``.
    """
    rng = np.random.default_rng(seed)
    parts = []
    for values in strata:
        values = np.asarray(values, dtype=float)
        values = values[np.isfinite(values)]
        if len(values) == 0:
            continue
        parts.append(values[rng.integers(0, len(values), size=(n_boot, len(values)))])
    if not parts:
        return math.nan, math.nan
    samples = statistic(np.concatenate(parts, axis=1))
    low, high = np.percentile(samples, [50 * (1 - confidence), 50 * (1 + confidence)])
    return float(low), float(high)


# ----------------------------------------------------------------------------------------------
# data of a run


@dataclass
class StudyRun:
    """The records of a run, its config and the derived per-experiment bin means."""

    config: StudyConfig
    records: dict[str, np.ndarray]
    evaluations: dict[str, np.ndarray] | None
    run_dir: Path

    @classmethod
    def load(cls, run_dir: str | Path) -> StudyRun:
        run_dir = Path(run_dir)
        config = StudyConfig.from_yaml(run_dir / "config.yaml")
        records = load_records(run_dir)
        try:
            evaluations = load_records(run_dir, kind="evaluations")
        except StudyError:
            evaluations = None
        return cls(config, records, evaluations, run_dir)

    @property
    def variants(self) -> list[str]:
        present = set(np.unique(self.records["variant"]).tolist())
        return [v.name for v in self.config.variants if v.name in present]

    @property
    def baseline(self) -> str | None:
        names = [v.name for v in self.config.variants if v.is_baseline and v.name in self.variants]
        return names[0] if names else None

    @property
    def n_bins(self) -> int:
        return self.config.episodes_per_task // self.config.bin_size

    def bin_label(self, b: int) -> str:
        size = self.config.bin_size
        return f"{b * size}-{(b + 1) * size}"

    def bin_means(self, variant: str) -> tuple[np.ndarray, np.ndarray]:
        """(experiment ids (n,), mean H (n, positions, bins)); NaN where a position was not run."""
        r = self.records
        rows = r["variant"] == variant
        experiments = np.unique(r["experiment"][rows])
        out = np.full((len(experiments), self.config.tasks_per_sequence, self.n_bins), np.nan)
        index = np.searchsorted(experiments, r["experiment"][rows])
        position = r["task_position"][rows].astype(int)
        b = r["task_episode"][rows].astype(int) // self.config.bin_size
        sums = np.zeros_like(out)
        counts = np.zeros_like(out)
        np.add.at(sums, (index, position, b), r["h"][rows])
        np.add.at(counts, (index, position, b), 1)
        with np.errstate(invalid="ignore"):
            out = np.where(counts > 0, sums / np.maximum(counts, 1), np.nan)
        return experiments, out

    def episode_table(self, variant: str, experiment: int) -> EpisodeTable:
        """One experiment as an ``analysis.EpisodeTable`` (Fig. 3 / Fig. 5 input)."""
        r = self.records
        rows = np.flatnonzero((r["variant"] == variant) & (r["experiment"] == experiment))
        if len(rows) == 0:
            raise StudyError(f"no records of experiment {experiment} of variant {variant!r}")
        rows = rows[np.argsort(r["episode"][rows])]
        q = np.stack([np.stack([r[f"q{t}_infeed"][rows], r[f"q{t}_thickness"][rows]], -1) for t in range(N_STAGES)], 1)
        return EpisodeTable(episode=r["episode"][rows], reward=np.stack([r["reward_infeed"][rows],
                                                                          r["reward_thickness"][rows]], -1),
                            weights=np.stack([r["w_infeed"][rows], r["w_thickness"][rows]], -1),
                            task=r["task_position"][rows], failed=r["failed"][rows], q_vectors=q,
                            label=f"{variant} experiment {experiment}")

    def expectation_deviation(self, variant: str) -> tuple[np.ndarray, np.ndarray]:
        """(n, 5) H(Q_t(s_t, a_t), w) - H(R, w) of every episode of a variant, and the row mask."""
        r = self.records
        rows = r["variant"] == variant
        q_h = np.stack([r[f"q{t}_h"][rows] for t in range(N_STAGES)], 1).astype(float)
        return q_h - r["h"][rows][:, None], rows


# ----------------------------------------------------------------------------------------------
# tables


def _position_name(p: int | None) -> str:
    return "all" if p is None else POSITION_NAMES[p]


def summary_rows(run: StudyRun, seed: int = 0) -> list[dict[str, Any]]:
    """Per variant, position (and all positions pooled, stratified by position) and bin: n, mean and
    IQM over experiments of the per-experiment bin mean H, 95 % intervals, greedy oracle fraction."""
    rows = []
    ev = run.evaluations
    for variant in run.variants:
        _, means = run.bin_means(variant)
        positions = [p for p in range(means.shape[1]) if np.isfinite(means[:, p]).any()]
        for p in [*positions, None]:
            for b in range(run.n_bins):
                strata = [means[:, q, b] for q in (positions if p is None else [p])]
                pooled = np.concatenate(strata)
                pooled = pooled[np.isfinite(pooled)]
                row = {"variant": variant, "position": _position_name(p), "bin": run.bin_label(b),
                       "n": int(len(pooled)), "mean": float(pooled.mean()), "iqm": float(iqm(pooled))}
                row["mean_ci"] = stratified_bootstrap_ci(strata, lambda x: x.mean(1), seed=seed)
                row["iqm_ci"] = stratified_bootstrap_ci(strata, lambda x: iqm(x, 1), seed=seed)
                row["oracle_fraction"] = math.nan
                if ev is not None:
                    sel = (ev["variant"] == variant) & (ev["task_episode"] == (b + 1) * run.config.bin_size)
                    if p is not None:
                        sel &= ev["task_position"] == p
                    if sel.any():
                        row["oracle_fraction"] = float(ev["oracle_fraction"][sel].mean())
                rows.append(row)
    return rows


def paired_difference_rows(run: StudyRun, seed: int = 0) -> list[dict[str, Any]]:
    """Variant minus baseline of the per-experiment bin mean H on the same experiments and position."""
    baseline = run.baseline
    if baseline is None:
        return []
    base_ids, base = run.bin_means(baseline)
    rows = []
    for variant in run.variants:
        if variant == baseline:
            continue
        ids, means = run.bin_means(variant)
        common, i_v, i_b = np.intersect1d(ids, base_ids, return_indices=True)
        for p in range(means.shape[1]):
            for b in range(run.n_bins):
                d = means[i_v, p, b] - base[i_b, p, b]
                d = d[np.isfinite(d)]
                if len(d) == 0:
                    continue
                low, high = stratified_bootstrap_ci([d], lambda x: x.mean(1), seed=seed)
                rows.append({"variant": variant, "position": _position_name(p), "bin": run.bin_label(b),
                             "n_pairs": int(len(d)), "mean_difference": float(d.mean()), "ci": (low, high)})
    return rows


def _fmt_ci(ci: tuple[float, float]) -> str:
    return "-" if any(math.isnan(c) for c in ci) else f"[{ci[0]:.3f}, {ci[1]:.3f}]"


def summary_markdown(rows: Sequence[Mapping[str, Any]]) -> str:
    head = "| variant | task | episodes | n | mean H | 95 % CI | IQM H | 95 % CI | greedy H / oracle |\n"
    head += "|---|---|---|---|---|---|---|---|---|\n"
    body = "".join(f"| {r['variant']} | {r['position']} | {r['bin']} | {r['n']} | {r['mean']:.3f} | "
                   f"{_fmt_ci(r['mean_ci'])} | {r['iqm']:.3f} | {_fmt_ci(r['iqm_ci'])} | "
                   f"{'-' if math.isnan(r['oracle_fraction']) else format(r['oracle_fraction'], '.3f')} |\n"
                   for r in rows)
    return head + body


def differences_markdown(rows: Sequence[Mapping[str, Any]]) -> str:
    head = "| variant | task | episodes | pairs | mean H - baseline H | 95 % CI |\n|---|---|---|---|---|---|\n"
    return head + "".join(f"| {r['variant']} | {r['position']} | {r['bin']} | {r['n_pairs']} | "
                          f"{r['mean_difference']:+.3f} | {_fmt_ci(r['ci'])} |\n" for r in rows)


# ----------------------------------------------------------------------------------------------
# the solution space behind the figures


def solution_space_of(process_config: Any) -> Any:
    """``sim_node.solution_space.SolutionSpace`` of a process config: enumerated once per config and shared
    with the study's oracle references (``morl_control.learning.evaluation``)."""
    from morl_control.learning import evaluation

    return evaluation._solution_space(json.dumps(process_config.to_dict(), sort_keys=True))


def oracle_values(space: Any, weights: Any) -> dict[tuple[float, float], tuple[float, float]]:
    """(clairvoyant, best open-loop) E_mu[H(R, w)] for every distinct weight vector in ``weights`` (n, 2)."""
    from sim_node.solution_space import oracle_table

    distinct = sorted({(float(a), float(b)) for a, b in np.asarray(weights, dtype=float).reshape(-1, 2)})
    if not distinct:
        return {}
    rows = oracle_table(space, distinct, feedback_samples=2)["rows"]
    return {w: (float(row["clairvoyant"]), float(row["open_loop"])) for w, row in zip(distinct, rows, strict=True)}


def reachable_rewards(space: Any, friction: Any) -> tuple[np.ndarray, np.ndarray]:
    """Reward vectors of every schedule at the friction levels that ``friction`` (episode values) met,
    as distinct points on a ``REACHABLE_GRID`` grid; and those levels. No friction: every level."""
    levels = np.asarray(space.friction_levels, dtype=float)
    mu = np.asarray(friction, dtype=float).ravel()
    mu = np.unique(mu[np.isfinite(mu)])
    index = np.unique(np.argmin(np.abs(levels[None, :] - mu[:, None]), axis=1)) if mu.size else np.arange(levels.size)
    points = np.unique(np.round(space.rewards[index].reshape(-1, 2) / REACHABLE_GRID), axis=0) * REACHABLE_GRID
    return points, levels[index]


def _front_line(points: np.ndarray) -> np.ndarray:
    from sim_node.solution_space import pareto_mask

    front = points[pareto_mask(points)]
    return front[np.argsort(front[:, 0])]


def _zoom(points: np.ndarray, scale: float) -> tuple[np.ndarray, np.ndarray]:
    """Axis limits around ``points`` (m, 2): their box with a margin, inside [0, scale]."""
    low, high = points.min(0), points.max(0)
    pad = np.maximum(0.15 * (high - low), 0.02 * scale)
    return np.maximum(low - pad, 0.0), np.minimum(high + pad, scale)


def _h_isolines(ax: Any, weights: np.ndarray, low: np.ndarray, high: np.ndarray) -> None:
    gx, gy = np.meshgrid(np.linspace(max(low[0], 1e-3), high[0], 160), np.linspace(max(low[1], 1e-3), high[1], 160))
    h = harmonic_mean(np.stack([gx, gy], axis=-1), weights)
    levels = [v for v in MaxNLocator(6).tick_values(h.min(), h.max()) if h.min() < v < h.max()]
    if levels:
        contours = ax.contour(gx, gy, h, levels=levels, colors="0.45", linewidths=0.8, linestyles="--", zorder=2)
        ax.clabel(contours, fmt=lambda v: f"H={v:g}", fontsize=7)


def trajectories_figure(run: StudyRun, variant: str, experiment: int, space: Any, *, step: int | None = None,
                        window: int | None = None, reward_scale: float = DEFAULT_REWARD_SCALE) -> Figure:
    """Fig. 3 of one experiment: per task, the moving-average reward vector (a marker every ``step``
    episodes, the mean over ``window``, colored by episode) over the task's reachable set (light gray),
    its Pareto front (red) and the H(R, w) isolines of the task's weights; each panel zoomed to the
    markers and the front's best point for the task."""
    table = run.episode_table(variant, experiment)
    auto_step, auto_window = auto_marker_spacing(table)
    step, window = step or auto_step, window or auto_window
    r = run.records
    rows = (r["variant"] == variant) & (r["experiment"] == experiment)
    tasks = table.task_ids()
    cols = min(len(tasks), 2)
    n_rows = math.ceil(len(tasks) / cols)
    fig, axes = plt.subplots(n_rows, cols, figsize=(5.6 * cols, 4.6 * n_rows), squeeze=False)
    norm = Normalize(vmin=int(table.episode.min()), vmax=max(int(table.episode.max()), 1))
    markers = None
    for ax, task in zip(axes.flat, tasks, strict=False):
        in_task = table.task == task
        weights = table.task_weights(task)
        points, levels = reachable_rewards(space, r["friction"][rows & (r["task_position"] == task)])
        front = _front_line(points)
        positions, means = moving_average_markers(table.reward[in_task], step, window)
        best = front[np.argmax(harmonic_mean(front, weights))]
        low, high = _zoom(np.vstack([means, best[None]]), reward_scale)
        ax.scatter(points[:, 0], points[:, 1], s=3, color="0.82", linewidths=0, rasterized=True, zorder=1,
                   label=f"reachable set: {len(space.schedules)} schedules x {len(levels)} friction levels")
        ax.plot(front[:, 0], front[:, 1], color="tab:red", linewidth=1.2, marker="o", markersize=2.5, zorder=2,
                label="its Pareto front")
        _h_isolines(ax, weights, low, high)
        ax.plot(means[:, 0], means[:, 1], color="0.25", linewidth=0.7, zorder=3,
                label=f"moving average over {window} episodes, marker every {step}")
        markers = ax.scatter(means[:, 0], means[:, 1], c=table.episode[in_task][positions], cmap="viridis",
                             norm=norm, s=40, edgecolors="k", linewidths=0.4, zorder=4)
        ax.set_xlim(low[0], high[0])
        ax.set_ylim(low[1], high[1])
        ax.set_title(f"task {_position_name(int(task))}: w_infeed={weights[0]:g}, w_thickness={weights[1]:g}\n"
                     f"{int(in_task.sum())} episodes, friction {levels.min():g}-{levels.max():g}", fontsize=9)
        ax.set_xlabel("reward infeed (material efficiency)")
        ax.set_ylabel("reward thickness")
        ax.grid(alpha=0.2)
    for ax in axes.flat[len(tasks):]:
        ax.set_visible(False)
    fig.suptitle(f"{variant}, experiment {experiment}: reward vector per task (moving average over {window} "
                 f"episodes, a marker every {step})", fontsize=10, y=1.03)
    if markers is not None:
        fig.colorbar(markers, ax=axes.ravel().tolist(), label="episode", shrink=0.85)
    handles, _ = axes.flat[0].get_legend_handles_labels()
    handles.append(Line2D([], [], color="0.45", linewidth=0.8, linestyle="--",
                          label="H(R, w) isolines, task's weights"))
    fig.legend(handles=handles, fontsize=9, ncol=2, loc="upper center", bbox_to_anchor=(0.45, 0.0), frameon=False,
               markerscale=2)
    return fig


def plot_trajectories(run: StudyRun, variant: str, experiment: int, path: str | Path, space: Any = None,
                      **options: Any) -> Path:
    """Write :func:`trajectories_figure` as a PNG; ``space`` defaults to the run's process."""
    space = space if space is not None else solution_space_of(run.config.process_config())
    return _save(trajectories_figure(run, variant, experiment, space, **options), path)


def _save(fig: Figure, path: str | Path) -> Path:
    path = Path(path)
    path.parent.mkdir(parents=True, exist_ok=True)
    fig.savefig(path, dpi=110, bbox_inches="tight")
    plt.close(fig)
    return path


# ----------------------------------------------------------------------------------------------
# figure 4


def box_figure(run: StudyRun, variants: Sequence[str] | None = None, space: Any = None) -> Figure:
    """The paper's Fig. 4: per-episode H(R, w) as box plots by bin and task position (a-d), one panel
    per variant, with the baseline (pooled over its tasks) as the red box of every bin. With ``space``
    (a ``SolutionSpace``), the clairvoyant and best open-loop oracle E_mu[H], averaged over the
    variant's episodes' weights, as horizontal lines."""
    r = run.records
    baseline = run.baseline
    variants = list(variants or [v for v in run.variants if v != baseline])
    if not variants:
        raise StudyError("no non-baseline variant to plot")
    n_pos, n_bins = run.config.tasks_per_sequence, run.n_bins
    fig, axes = plt.subplots(len(variants), 1, figsize=(max(8, 2.2 * n_bins * (n_pos + 1) / 2), 3.3 * len(variants)),
                             squeeze=False, sharey=True)
    bins = r["task_episode"].astype(int) // run.config.bin_size
    width = 0.8 / (n_pos + 1)
    weights = np.stack([r["w_infeed"], r["w_thickness"]], -1)
    oracle = oracle_values(space, weights) if space is not None else {}
    for ax, variant in zip(axes[:, 0], variants, strict=True):
        groups, positions, colors = [], [], []
        for b in range(n_bins):
            for p in range(n_pos):
                groups.append(r["h"][(r["variant"] == variant) & (r["task_position"] == p) & (bins == b)])
                positions.append(b + (p - n_pos / 2) * width)
                colors.append(POSITION_COLORS[p % len(POSITION_COLORS)])
            if baseline is not None:
                groups.append(r["h"][(r["variant"] == baseline) & (bins == b)])
                positions.append(b + (n_pos / 2) * width)
                colors.append(BASELINE_COLOR)
        keep = [i for i, g in enumerate(groups) if len(g)]
        boxes = ax.boxplot([groups[i] for i in keep], positions=[positions[i] for i in keep], widths=width * 0.85,
                           patch_artist=True, showfliers=False, medianprops={"color": "k"})
        for patch, i in zip(boxes["boxes"], keep, strict=True):
            patch.set_facecolor(colors[i])
            patch.set_alpha(0.75)
        if oracle:
            mine = [(float(a), float(b)) for a, b in weights[r["variant"] == variant]]
            ax.axhline(np.mean([oracle[w][0] for w in mine]), label="clairvoyant oracle", **CLAIRVOYANT_STYLE)
            ax.axhline(np.mean([oracle[w][1] for w in mine]), label="best open-loop schedule", **OPEN_LOOP_STYLE)
        ax.set_xticks(range(n_bins), [f"episodes {run.bin_label(b)}" for b in range(n_bins)])
        ax.set_ylabel("H(R, w) per episode")
        ax.set_title(f"{variant}: reward by task position{' vs baseline' if baseline else ''}", fontsize=10)
        ax.grid(alpha=0.2, axis="y")
    handles: list[Any] = [Patch(color=POSITION_COLORS[p % len(POSITION_COLORS)], label=f"task {POSITION_NAMES[p]}")
                          for p in range(n_pos)]
    if baseline is not None:
        handles.append(Patch(color=BASELINE_COLOR, label="baseline (all its tasks)"))
    if oracle:
        handles += [Line2D([], [], label="clairvoyant oracle E[max H] (mean over the tasks' weights)",
                           **CLAIRVOYANT_STYLE),
                    Line2D([], [], label="best open-loop schedule max E[H]", **OPEN_LOOP_STYLE)]
    fig.legend(handles=handles, fontsize=9, ncol=min(len(handles), 4), loc="upper center",
               bbox_to_anchor=(0.5, 0.0), frameon=False)
    fig.tight_layout()
    return fig


def plot_box_by_position(run: StudyRun, path: str | Path, variants: Sequence[str] | None = None,
                         space: Any = None) -> Path:
    """Write :func:`box_figure` as a PNG; ``space`` defaults to the run's process (for the oracle lines)."""
    space = space if space is not None else solution_space_of(run.config.process_config())
    return _save(box_figure(run, variants, space), path)


# ----------------------------------------------------------------------------------------------
# the paper's claims


@dataclass(frozen=True)
class Claim:
    statement: str  # the paper's wording (or close paraphrase)
    test: str  # how this run checks it
    evidence: str  # the numbers
    confirmed: bool | None  # None: the run lacks the data


def _update_variants(run: StudyRun) -> list[str]:
    return [v for v in ("on_policy", "off_policy") if v in run.variants]


def evaluate_claims(run: StudyRun, seed: int = 0) -> list[Claim]:
    """Check the paper's qualitative claims (section IV) against the run; see README.md "Design decisions"."""
    claims: list[Claim] = []
    baseline = run.baseline
    last = run.n_bins - 1
    base = run.bin_means(baseline) if baseline else None
    for variant in _update_variants(run):
        ids, m = run.bin_means(variant)
        if m.shape[1] >= 2:
            d = np.nanmean(m[:, 1:, 0], axis=1) - m[:, 0, 0]
            low, high = stratified_bootstrap_ci([d], lambda x: x.mean(1), seed=seed)
            claims.append(Claim(
                f"{variant}: from the second task (b) on, faster convergence than in the first task (a)",
                f"mean H in the first bin ({run.bin_label(0)}) of tasks b-d minus task a, per experiment; "
                "confirmed when the 95 % CI lies above 0",
                f"difference {d.mean():+.3f}, CI {_fmt_ci((low, high))}, n = {len(d)}", bool(low > 0)))
        if base is not None:
            common, i_v, i_b = np.intersect1d(ids, base[0], return_indices=True)
            diffs = [m[i_v, 0, b] - base[1][i_b, 0, b] for b in range(run.n_bins)]
            cis = [stratified_bootstrap_ci([d], lambda x: x.mean(1), seed=seed) for d in diffs]
            claims.append(Claim(
                f"{variant}: the reward reached in the first task (a) is noticeably worse than the baseline "
                "over all episodes",
                "paired difference task a - baseline (same weights and draws) per bin; confirmed when every "
                "bin's 95 % CI lies below 0",
                "; ".join(f"{run.bin_label(b)}: {d.mean():+.3f} {_fmt_ci(ci)}" for b, (d, ci) in
                          enumerate(zip(diffs, cis, strict=True))), all(ci[1] < 0 for ci in cis)))
            if m.shape[1] >= 3:
                base_last = base[1][:, :, last]
                q1 = float(np.nanpercentile(base_last, 25))
                late = m[:, 2:, last]
                value = float(iqm(late[np.isfinite(late)]))
                claims.append(Claim(
                    f"{variant}: from the third task (c) on, the performance after "
                    f"{last * run.config.bin_size} episodes is in the same range as the baseline",
                    f"IQM over experiments of tasks c-d's last-bin ({run.bin_label(last)}) mean H against the "
                    "baseline's interquartile range of last-bin means; confirmed when at or above its 25th percentile",
                    f"IQM {value:.3f}; baseline quartiles {q1:.3f} / {float(np.nanpercentile(base_last, 75)):.3f}",
                    bool(value >= q1)))
    # expectation deviation (Fig. 5)
    episodes_per_task = run.config.episodes_per_task
    settle = episodes_per_task // 4
    dev = {}
    for variant in _update_variants(run):
        deviation, rows = run.expectation_deviation(variant)
        te = run.records["task_episode"][rows]
        dev[variant] = (deviation[te >= settle].mean(0), deviation, run.records["task_position"][rows], te)
    retrain = run.config.learner_config(run.config.variant(_update_variants(run)[0])).retrain_every \
        if _update_variants(run) else 50
    if "off_policy" in dev:
        late = dev["off_policy"][0]
        claims.append(Claim(
            "off-policy: systematic over-estimation (positive bias), decreasing with the estimation horizon T - t",
            f"mean H(Q_t, w) - H(R, w) over episodes >= {settle} of every task; confirmed when positive for "
            "t = 0..3 and larger at t = 0 than at t = 4",
            "by stage: " + ", ".join(f"t={t}: {v:+.3f}" for t, v in enumerate(late)),
            bool(np.all(late[:N_STAGES - 1] > 0) and late[0] > late[N_STAGES - 1])))
    if "on_policy" in dev and "off_policy" in dev:
        on, off = dev["on_policy"][0], dev["off_policy"][0]
        claims.append(Claim(
            "on-policy: after the initial under-estimation phase the deviation is unbiased (mean near zero)",
            f"|mean deviation| of on-policy below the off-policy bias at every stage t = 0..3 (episodes >= {settle})",
            "on: " + ", ".join(f"{v:+.3f}" for v in on) + "; off: " + ", ".join(f"{v:+.3f}" for v in off),
            bool(np.all(np.abs(on[:N_STAGES - 1]) < off[:N_STAGES - 1]))))
    for variant, (_, deviation, position, te) in dev.items():
        early = (position == 0) & (te >= retrain) & (te < 3 * retrain)
        if early.any():
            value = deviation[early].mean(0)
            claims.append(Claim(
                f"{variant}: systematic under-estimation in the first episodes (zero-initialized Q, learning rate)",
                f"mean deviation in task a, episodes {retrain}-{3 * retrain} (after the first retraining); "
                "confirmed when negative at every stage",
                ", ".join(f"t={t}: {v:+.3f}" for t, v in enumerate(value)), bool(np.all(value < 0))))
    return claims


def claims_markdown(claims: Sequence[Claim]) -> str:
    out = "| claim (seed paper, section IV) | check | this run | confirmed |\n|---|---|---|---|\n"
    verdict = {True: "**yes**", False: "**no**", None: "n/a"}
    return out + "".join(f"| {c.statement} | {c.test} | {c.evidence} | {verdict[c.confirmed]} |\n" for c in claims)


# ----------------------------------------------------------------------------------------------
# results page


def write_results_page(run_dir: str | Path, out_dir: str | Path, command: str | None = None,
                       wall_s: float | None = None) -> Path:
    """Write ``out_dir/README.md`` with figures (Fig. 3, 4, 5 PNGs), tables, paired differences, the
    claims check and the exact config; plus ``summary.json`` with the same numbers."""
    run = StudyRun.load(run_dir)
    out = Path(out_dir)
    out.mkdir(parents=True, exist_ok=True)
    timing_path = run.run_dir / "timing.json"
    timed_note = ""
    if wall_s is None and timing_path.exists():
        timing = json.loads(timing_path.read_text())
        wall_s = timing["wall_s"]
        (out / "timing.json").write_text(json.dumps(timing, indent=1))
        timed = sum(int(r["experiments_run"]) for r in timing["runs"])
        total = run.config.experiments * len(run.variants)
        if timed < total:  # an interrupted invocation records no time
            timed_note = f"; it covers {timed} of the {total} experiments, the others' time was not recorded"
    cfg = run.config
    space = solution_space_of(cfg.process_config())
    figures = {}
    if len([v for v in run.variants if v != run.baseline]):
        figures["fig4"] = plot_box_by_position(run, out / "fig4_boxplots.png", space=space).name
    example = int(np.min(run.records["experiment"]))
    fig3_variant = "off_policy" if "off_policy" in run.variants else run.variants[0]
    step, window = auto_marker_spacing(run.episode_table(fig3_variant, example))
    figures["fig3"] = plot_trajectories(run, fig3_variant, example, out / "fig3_trajectories.png", space=space,
                                        step=step, window=window).name
    fig5_variants = _update_variants(run) or [fig3_variant]
    tables = [run.episode_table(v, example) for v in fig5_variants]
    figures["fig5"] = _plot_deviation(tables, out / "fig5_expectation_deviation.png")
    summary = summary_rows(run)
    differences = paired_difference_rows(run)
    claims = evaluate_claims(run)
    variants_md = "\n".join(f"- `{v.name}`: learner `{dict(v.learner)}`, "
                            f"{len(np.unique(run.records['experiment'][run.records['variant'] == v.name]))} experiments"
                            for v in cfg.variants if v.name in run.variants)
    n_conf = sum(1 for c in claims if c.confirmed)
    lines = [
        f"# Study `{cfg.name}`: results",
        "",
        f"Generated by `morl_control.study.figures.write_results_page` from the records in `{run.run_dir}`.",
        "",
        f"- Command: `{command or 'morl-study ' + str(run.run_dir / 'config.yaml')}`",
        f"- {cfg.experiments} experiments per variant, {cfg.tasks_per_sequence} tasks x {cfg.episodes_per_task} "
        f"episodes, bins of {cfg.bin_size} episodes, seed {cfg.seed}; greedy evaluation on "
        f"{cfg.eval_episodes} episodes at every bin end. Baseline tasks: {cfg.baseline_tasks}.",
        *([f"- Wall time of the run: {wall_s:.0f} s ({os.cpu_count()} CPU cores here){timed_note}"] if wall_s else []),
        "- Variants:", variants_md, "",
        "H is the weighted harmonic mean of the reward vector under the task's weights (0..10). Statistics are "
        "over experiments (each experiment's mean H in the bin is one sample); 95 % intervals are percentile "
        f"bootstrap intervals ({BOOTSTRAP_SAMPLES} resamples), stratified by task position for the pooled rows.",
        "",
        f"## The paper's claims ({n_conf} of {len(claims)} confirmed by this run)",
        "", claims_markdown(claims), "",
        "## Fig. 4: reward by task position and bin", "",
        "Lines: the clairvoyant oracle (the best schedule for each friction, known in advance) and the best "
        "open-loop schedule, E over friction of H, averaged over the tasks' weights.", "",
        f"![Fig. 4]({figures.get('fig4', '')})", "",
        f"## Fig. 3: one experiment ({fig3_variant}, experiment {example})", "",
        f"Moving average of the reward vector over {window} episodes, a marker every {step}; gray: the rewards "
        "of all 7^5 schedules at the friction levels the task met, red: their Pareto front, dashed: H isolines "
        "of the task's weights.", "",
        f"![Fig. 3]({figures['fig3']})", "",
        f"## Fig. 5: expectation deviation ({', '.join(fig5_variants)}, experiment {example})", "",
        f"![Fig. 5]({figures['fig5']})", "",
        "## Paired differences against the baseline", "", differences_markdown(differences), "",
        "## Summary by variant, task position and bin", "", summary_markdown(summary), "",
        "## Config", "", "```yaml", _yaml(cfg.to_dict()).rstrip(), "```", "",
    ]
    page = out / "README.md"
    page.write_text("\n".join(lines))
    (out / "summary.json").write_text(json.dumps(_finite(
        {"summary": summary, "paired_differences": differences,
         "claims": [c.__dict__ for c in claims], "command": command}), indent=1, default=_json_default))
    return page


def _plot_deviation(tables: Sequence[EpisodeTable], path: Path) -> str:
    """Fig. 5 with scalar-Q variants handled: their Q is already a scalarized return."""
    return plot_expectation_deviation(tables, path).name


def _yaml(data: Any) -> str:
    import yaml

    return yaml.safe_dump(data, sort_keys=False)


def _finite(value: Any) -> Any:
    """NaN -> None, recursively (strict JSON)."""
    if isinstance(value, float) and math.isnan(value):
        return None
    if isinstance(value, Mapping):
        return {k: _finite(v) for k, v in value.items()}
    if isinstance(value, (list, tuple)):
        return [_finite(v) for v in value]
    return value


def _json_default(value: Any) -> Any:
    if isinstance(value, (np.floating, np.integer)):
        return value.item()
    if isinstance(value, np.bool_):
        return bool(value)
    raise TypeError(f"not JSON-able: {type(value).__name__}")
