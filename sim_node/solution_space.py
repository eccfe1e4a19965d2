"""The full solution space of the press: all 7^5 BHF schedules at every friction level (noise-free).

Stage prefixes are shared: the 7 first stages are simulated once per friction level, each end state
branches into 7, and so on, so the 168,070 episodes cost about 196,000 episode-stages.

Also here: Pareto fronts, the oracle table (clairvoyant optimum, best open-loop schedule, best
constant BHF, and a one-observation feedback policy) in the weighted harmonic mean, and the CLI
``morl-solution-space --out DIR``.
"""
from __future__ import annotations

import argparse
import csv
import json
import sys
from collections.abc import Sequence
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import numpy as np

from morl_interfaces import scalarization
from sim_node import process as P
from sim_node.process import N_ACTIONS, N_STAGES, ProcessConfig

N_SCHEDULES = N_ACTIONS ** N_STAGES


@dataclass
class SolutionSpace:
    """Noise-free outcome of every schedule at every friction level.

    Arrays are indexed [friction level, schedule]; schedule index = sum a_k 7^(4-k).
    """

    config: ProcessConfig
    schedules: np.ndarray  # (S, 5) int
    friction_levels: np.ndarray  # (L,)
    friction_probabilities: np.ndarray  # (L,)
    rewards: np.ndarray  # (L, S, 2)
    failed: np.ndarray  # (L, S) bool
    rim_draw_in_mm: np.ndarray  # (L, S)
    min_thickness_mm: np.ndarray  # (L, S)
    peak_punch_force_N: np.ndarray  # (L, S)
    stage_observations: list[np.ndarray]  # k = 1..5: (L, 7^k, 4) noise-free obs after stage k-1

    def observations(self, level: int, schedule_index: np.ndarray) -> np.ndarray:
        """(len(idx), 6, 4) noise-free observation rows of given schedules at one friction level."""
        idx = np.asarray(schedule_index)
        out = np.zeros(idx.shape + (N_STAGES + 1, len(P.OBSERVATION_FIELDS)))
        out[..., 0, 3] = self.config.schedule.prestage_bhf_kN
        for k in range(1, N_STAGES + 1):
            out[..., k, :] = self.stage_observations[k - 1][level, idx // N_ACTIONS ** (N_STAGES - k)]
        return out


def all_schedules() -> np.ndarray:
    """(7^5, 5) every BHF schedule in lexicographic order."""
    idx = np.arange(N_SCHEDULES)
    return np.stack([(idx // N_ACTIONS ** (N_STAGES - 1 - k)) % N_ACTIONS for k in range(N_STAGES)], axis=1)


def enumerate_solution_space(config: ProcessConfig | None = None) -> SolutionSpace:
    """Simulate all 7^5 schedules for every configured friction level, sharing stage prefixes."""
    cfg = config or ProcessConfig()
    model = P._Model(cfg)
    levels = cfg.friction_levels
    L = levels.size
    st = P._initial_state(model, levels.copy())
    stage_obs = []
    for k in range(N_STAGES):
        n = st.friction.size
        st = st.take(np.repeat(np.arange(n), N_ACTIONS))
        actions = np.tile(np.arange(N_ACTIONS), n)
        P._advance_stage(model, st, k, cfg.bhf_levels_kN[actions])
        obs = P._observe(model, st, k)
        stage_obs.append(obs.reshape(L, N_ACTIONS ** (k + 1), -1))
    draw_in, thin = P._finish(model, st)
    rewards = P._rewards(cfg, draw_in, thin, st.failed)
    shape = (L, N_SCHEDULES)
    return SolutionSpace(
        config=cfg, schedules=all_schedules(), friction_levels=levels,
        friction_probabilities=P.friction_level_probabilities(cfg),
        rewards=rewards.reshape(shape + (2,)), failed=st.failed.reshape(shape),
        rim_draw_in_mm=draw_in.reshape(shape), min_thickness_mm=thin.reshape(shape),
        peak_punch_force_N=st.peak_force_N.reshape(shape), stage_observations=stage_obs)


# ------------------------------------------------------------------------------- scalarization
def harmonic_mean(rewards: np.ndarray, weights: Sequence[float]) -> np.ndarray:
    """Weighted harmonic mean of reward vectors, with the weights checked (ValueError names the problem)."""
    return scalarization.harmonic_mean(rewards, scalarization.validate_weights(weights))


def pareto_mask(points: np.ndarray) -> np.ndarray:
    """(n,) True for points no other point dominates (both objectives maximised; ties all kept)."""
    pts = np.asarray(points, dtype=float)
    if pts.ndim != 2 or pts.shape[1] != 2:
        raise ValueError(f"points must have shape (n, 2), got {pts.shape}")
    order = np.lexsort((-pts[:, 1], -pts[:, 0]))  # objective 0 descending, then objective 1 descending
    x, y = pts[order, 0], pts[order, 1]
    new_group = np.concatenate([[True], x[1:] != x[:-1]])
    group = np.cumsum(new_group) - 1
    group_max = y[new_group]  # first of each group has the group's largest y
    prior = np.concatenate([[-np.inf], np.maximum.accumulate(group_max)[:-1]])  # best y at strictly larger x
    keep = (y > prior[group]) & (y == group_max[group])
    mask = np.zeros(len(pts), dtype=bool)
    mask[order] = keep
    return mask


# -------------------------------------------------------------------------------------- oracle
def oracle_table(space: SolutionSpace, weights_list: Sequence[Sequence[float]] | None = None,
                 feedback_samples: int = 4000, seed: int = 0) -> dict[str, Any]:
    """Reference values in the weighted harmonic mean H for each weight vector.

    clairvoyant: E_mu[max_s H] (friction known); open_loop: max_s E_mu[H]; constant: the best
    constant BHF; feedback_after_stage2: a valid feedback policy (best 2-stage prefix, then the
    Bayes-optimal suffix given the noisy observations after stages 0 and 1), by Monte Carlo.
    """
    if weights_list is None:
        weights_list = [(10.0 - wt, float(wt)) for wt in range(1, 10)]
    p = space.friction_probabilities
    constant_idx = np.array([sum(a * N_ACTIONS ** (N_STAGES - 1 - k) for k in range(N_STAGES))
                             for a in range(N_ACTIONS)])
    rows = []
    for w in weights_list:
        H = harmonic_mean(space.rewards, w)  # (L, S)
        expected = p @ H
        s_open = int(np.argmax(expected))
        s_const = int(constant_idx[np.argmax(expected[constant_idx])])
        best_per_level = H.max(axis=1)
        fb = feedback_value(space, H, samples=feedback_samples, seed=seed)
        rows.append({
            "w_infeed": float(w[0]), "w_thickness": float(w[1]),
            "clairvoyant": float(p @ best_per_level),
            "open_loop": float(expected[s_open]), "open_loop_schedule": space.schedules[s_open].tolist(),
            "constant": float(expected[s_const]), "constant_action": int(space.schedules[s_const][0]),
            "feedback_after_stage2": fb,
            "clairvoyant_schedules": [space.schedules[int(np.argmax(H[i]))].tolist() for i in range(H.shape[0])],
        })
    return {"friction_levels": space.friction_levels.tolist(), "friction_probabilities": p.tolist(),
            "scalarization": "weighted harmonic mean, rewards in [0, 10]", "rows": rows}


def feedback_value(space: SolutionSpace, H: np.ndarray, samples: int = 4000, seed: int = 0,
                   prefix_stages: int = 2) -> float:
    """Expected H of: fixed best prefix, observe (noisy) after it, then the Bayes-optimal suffix."""
    rng = np.random.default_rng(seed)
    p = space.friction_probabilities
    L = H.shape[0]
    sigma = space.config.noise_sigma[:3]
    n_pre = N_ACTIONS ** prefix_stages
    n_suf = N_ACTIONS ** (N_STAGES - prefix_stages)
    Hs = H.reshape(L, n_pre, n_suf)
    best = -np.inf
    levels = rng.choice(L, size=samples, p=p)
    noise = rng.normal(size=(samples, prefix_stages, 3))
    for pre in range(n_pre):
        # noise-free observations after each prefix stage, per friction level: (L, k, 3)
        clean = np.stack([space.stage_observations[k][:, pre // N_ACTIONS ** (prefix_stages - 1 - k), :3]
                          for k in range(prefix_stages)], axis=1)
        obs = clean[levels] + noise * sigma
        scaled = np.where(sigma > 0, sigma, 1.0)
        d2 = (((obs[:, None] - clean[None]) / scaled) ** 2).sum(axis=(2, 3))  # (samples, L)
        logpost = np.log(np.maximum(p, 1e-300))[None] - 0.5 * d2
        post = np.exp(logpost - logpost.max(axis=1, keepdims=True))
        post /= post.sum(axis=1, keepdims=True)
        choice = np.argmax(post @ Hs[:, pre, :], axis=1)
        value = Hs[levels, pre, choice].mean()
        best = max(best, float(value))
    return best


def friction_prediction_accuracy(space: SolutionSpace, stages: int = 2, samples: int = 20000,
                                 seed: int = 0) -> dict[str, float]:
    """Bayes-classifier accuracy of the friction level from noisy observations after `stages`
    stages, for random schedule prefixes, against the best guess without data (the modal level)."""
    rng = np.random.default_rng(seed)
    p = space.friction_probabilities
    L = p.size
    sigma = space.config.noise_sigma[:3]
    levels = rng.choice(L, size=samples, p=p)
    pre = rng.integers(0, N_ACTIONS ** stages, size=samples)
    clean_all = np.stack([space.stage_observations[k][:, pre // N_ACTIONS ** (stages - 1 - k), :3]
                          for k in range(stages)], axis=2)  # (L, samples, k, 3)
    obs = clean_all[levels, np.arange(samples)] + rng.normal(size=(samples, stages, 3)) * sigma
    d2 = (((obs[None] - clean_all) / sigma) ** 2).sum(axis=(2, 3))  # (L, samples)
    guess = np.argmax(np.log(np.maximum(p, 1e-300))[:, None] - 0.5 * d2, axis=0)
    return {"stages_observed": stages, "accuracy": float((guess == levels).mean()),
            "chance_modal_level": float(p.max()),
            "within_one_level": float((np.abs(guess - levels) <= 1).mean())}


# --------------------------------------------------------------------------------- reports / CLI
def save(space: SolutionSpace, out_dir: Path) -> dict[str, Path]:
    """Write solution_space.npz and solution_space.csv (schedule, friction, rewards, flags)."""
    out_dir.mkdir(parents=True, exist_ok=True)
    npz = out_dir / "solution_space.npz"
    np.savez_compressed(npz, schedules=space.schedules, friction_levels=space.friction_levels,
                        friction_probabilities=space.friction_probabilities, rewards=space.rewards,
                        failed=space.failed, rim_draw_in_mm=space.rim_draw_in_mm,
                        min_thickness_mm=space.min_thickness_mm, peak_punch_force_N=space.peak_punch_force_N)
    csv_path = out_dir / "solution_space.csv"
    with csv_path.open("w", newline="") as fh:
        wr = csv.writer(fh)
        wr.writerow(["friction"] + [f"a{k}" for k in range(N_STAGES)] + [f"bhf{k}_kN" for k in range(N_STAGES)]
                    + ["reward_infeed", "reward_thickness", "failed", "rim_draw_in_mm", "min_thickness_mm",
                       "peak_punch_force_N", "pareto_front"])
        bhf = space.config.bhf_levels_kN[space.schedules]
        for li, mu in enumerate(space.friction_levels):
            front = pareto_mask(space.rewards[li])
            for s in range(N_SCHEDULES):
                r = space.rewards[li, s]
                wr.writerow([f"{mu:.3f}", *space.schedules[s].tolist(), *[f"{v:g}" for v in bhf[s]],
                             f"{r[0]:.4f}", f"{r[1]:.4f}", int(space.failed[li, s]),
                             f"{space.rim_draw_in_mm[li, s]:.4f}", f"{space.min_thickness_mm[li, s]:.4f}",
                             f"{space.peak_punch_force_N[li, s]:.1f}", int(front[s])])
    return {"npz": npz, "csv": csv_path}


def friction_level_index(space: SolutionSpace, friction: float) -> int:
    """Index of the configured friction level ``friction``; ValueError naming the levels when it is none."""
    levels = space.friction_levels
    li = int(np.argmin(np.abs(levels - friction))) if np.isfinite(friction) else -1
    if li < 0 or abs(levels[li] - friction) > 1e-9:
        raise ValueError(f"friction {friction:g} is not a friction level of the process; levels: "
                         f"{', '.join(f'{mu:g}' for mu in levels)}")
    return li


def front_figure_name(friction: float) -> str:
    """File name of the Fig. 2 PNG at one friction level."""
    return f"solution_space_mu{friction:g}.png"


def plot_front(space: SolutionSpace, path: Path, friction: float = 0.028) -> int:
    """Fig. 2 of the paper: solution space at one friction level, Pareto front in red. Returns its size."""
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    li = friction_level_index(space, friction)
    r = space.rewards[li]
    front = pareto_mask(r)
    fig, ax = plt.subplots(figsize=(6, 5))
    ax.scatter(r[~front, 0], r[~front, 1], s=4, c="0.6", alpha=0.5, label="schedules")
    ax.scatter(r[front, 0], r[front, 1], s=14, c="red", label=f"Pareto front ({front.sum()})")
    ax.set_xlabel("material efficiency reward (infeed)")
    ax.set_ylabel("thickness reward")
    ax.set_title(f"Solution space, friction {space.friction_levels[li]:.3f} ({N_SCHEDULES} BHF schedules)")
    ax.legend(loc="lower left")
    fig.tight_layout()
    path.parent.mkdir(parents=True, exist_ok=True)
    fig.savefig(path, dpi=120)
    plt.close(fig)
    return int(front.sum())


def summary(space: SolutionSpace) -> dict[str, Any]:
    """Per friction level: failures, Pareto-front size, reward and magnitude ranges."""
    out = []
    for li, mu in enumerate(space.friction_levels):
        ok = ~space.failed[li]
        r = space.rewards[li]
        row: dict[str, Any] = {"friction": float(mu), "probability": float(space.friction_probabilities[li]),
                              "failed_fraction": float(1 - ok.mean()), "pareto_front_size": int(pareto_mask(r).sum()),
                              "pareto_front_distinct_points": int(len(np.unique(r[pareto_mask(r)], axis=0)))}
        if ok.any():
            row.update(
                infeed_reward_range=[float(r[ok, 0].min()), float(r[ok, 0].max())],
                thickness_reward_range=[float(r[ok, 1].min()), float(r[ok, 1].max())],
                rim_draw_in_mm_range=[float(space.rim_draw_in_mm[li, ok].min()),
                                      float(space.rim_draw_in_mm[li, ok].max())],
                min_thickness_mm_range=[float(space.min_thickness_mm[li, ok].min()),
                                        float(space.min_thickness_mm[li, ok].max())],
                peak_punch_force_kN_max=float(space.peak_punch_force_N[li, ok].max() / 1e3))
        out.append(row)
    return {"levels": out}


def main(argv: Sequence[str] | None = None) -> int:
    """CLI: enumerate, save, plot Fig. 2, write the oracle table and a summary."""
    import time

    parser = argparse.ArgumentParser(prog="morl-solution-space", description=__doc__.splitlines()[0])
    parser.add_argument("--out", type=Path, default=Path("out/solution_space"), help="output directory")
    parser.add_argument("--config", type=Path, default=None, help="process config YAML (default: built-in)")
    parser.add_argument("--friction", type=float, default=0.028,
                        help="friction level of the figure (one of the process's levels); names the PNG")
    parser.add_argument("--no-csv", action="store_true", help="skip the 168,070-row CSV")
    parser.add_argument("--samples", type=int, default=4000,
                        help="Monte Carlo episodes per estimate (feedback policy, friction prediction)")
    args = parser.parse_args(argv)
    try:
        cfg = ProcessConfig.from_yaml(args.config) if args.config else ProcessConfig()
    except P.ConfigError as exc:
        print(f"morl-solution-space: {exc}", file=sys.stderr)
        return 2
    if not np.any(np.abs(cfg.friction_levels - args.friction) <= 1e-9):
        print(f"morl-solution-space: --friction {args.friction:g} is not a friction level of the process; levels: "
              f"{', '.join(f'{mu:g}' for mu in cfg.friction_levels)}", file=sys.stderr)
        return 2
    t0 = time.perf_counter()
    space = enumerate_solution_space(cfg)
    t_enum = time.perf_counter() - t0
    args.out.mkdir(parents=True, exist_ok=True)
    files = save(space, args.out) if not args.no_csv else {}
    if args.no_csv:
        np.savez_compressed(args.out / "solution_space.npz", schedules=space.schedules, rewards=space.rewards,
                            failed=space.failed, friction_levels=space.friction_levels)
    figure = front_figure_name(args.friction)
    front = plot_front(space, args.out / figure, args.friction)
    table = oracle_table(space, feedback_samples=args.samples)
    table["friction_prediction"] = [friction_prediction_accuracy(space, k, samples=5 * args.samples)
                                    for k in (1, 2)]
    table["enumeration_seconds"] = t_enum
    (args.out / "oracle.json").write_text(json.dumps(table, indent=1))
    (args.out / "summary.json").write_text(json.dumps(summary(space), indent=1))
    print(f"enumerated {N_SCHEDULES} schedules x {space.friction_levels.size} friction levels in {t_enum:.2f} s; "
          f"Pareto front at mu={args.friction}: {front} points")
    print(f"{'w_thk':>5} {'clairvoyant':>11} {'open_loop':>9} {'constant':>8} {'feedback':>8}  open-loop schedule")
    for row in table["rows"]:
        print(f"{row['w_thickness']:5.0f} {row['clairvoyant']:11.3f} {row['open_loop']:9.3f} {row['constant']:8.3f} "
              f"{row['feedback_after_stage2']:8.3f}  {row['open_loop_schedule']}")
    for fp in table["friction_prediction"]:
        print(f"friction level from {fp['stages_observed']} stage(s) of observations: accuracy {fp['accuracy']:.2f} "
              f"(modal-level guess {fp['chance_modal_level']:.2f}), within one level {fp['within_one_level']:.2f}")
    print(f"wrote {args.out}/: {', '.join(p.name for p in files.values())} oracle.json summary.json {figure}")
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
