"""Learning quality that cannot hide a tail: seeds x weights x friction spreads, on the default process.

For every learner configuration (default: the learner's defaults and the paper preset), every friction
spread and every weight, ``--seeds`` learners train ``--episodes`` episodes each; all learners of all
configurations run in lockstep on one vectorized simulator, and learner j of every configuration meets
the same friction values (common random numbers). With ``--jobs`` > 1 each configuration and spread runs
in a process of its own: learner j of every configuration then also meets the same measurement noise, and
a configuration's figures do not depend on which others ran beside it. Each learner's greedy policy is
then evaluated on ``--eval-episodes`` fresh episodes (``evaluate_greedy``; the same friction values for
every learner of a spread). Reported per configuration, spread and weight: worst, mean and a bootstrap
95 % CI over seeds of the greedy H as fractions of the clairvoyant oracle and of the best open-loop
schedule; the feedback gain, (H - open loop) / (Bayes feedback - open loop), where the Bayes feedback
policy of ``sim_node.solution_space`` beats open loop by more than 1 %; and the distinct schedules the
policy plays at each friction level. Zero-shot reconfiguration (part ``zero_shot``): learners of the
weight-conditioned, relabelled and MORL variants trained at w = (5, 5) switch to weights never trained on
(w_thickness 2.5 and 6.5) and are evaluated at once, as fractions of the oracle for the new weights.

    nice -n 10 python bench/bench_learning.py                  # both parts, the full grid
    nice -n 10 python bench/bench_learning.py --parts grid     # the parts run as separate processes too
    nice -n 10 python bench/bench_learning.py --parts grid --jobs 2   # one process per configuration and spread
    python bench/bench_learning.py --seeds 2 --episodes 200 --weights 8,2 --frictions beta_3_15 --parts grid

Writes bench/results/learning.json (part ``grid``, ``--out``) and bench/results/learning_zero_shot.json
(part ``zero_shot``, ``--zero-shot-out``), each with the machine (``bench/machine.py``).
"""
from __future__ import annotations

import argparse
import json
import multiprocessing
import sys
import time
from collections.abc import Sequence
from concurrent.futures import ProcessPoolExecutor
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import numpy as np
import torch

from morl_control.learning.evaluation import GreedyEvaluation, evaluate_greedy
from morl_control.learning.nfq import BatchedMorlNfq, ConfigError, LearnerConfig, StateNormalizer
from morl_interfaces.facts import N_ACTIONS, N_STAGES
from morl_interfaces.scalarization import parse_weight_pair
from sim_node import solution_space
from sim_node.process import ConfigError as ProcessConfigError
from sim_node.process import DeepDrawingProcess, ProcessConfig, sample_friction

sys.path.insert(0, str(Path(__file__).resolve().parent))
from machine import with_machine  # noqa: E402

RESULTS = Path(__file__).resolve().parent / "results" / "learning.json"
ZERO_SHOT_RESULTS = RESULTS.with_name("learning_zero_shot.json")
PARTS = ("grid", "zero_shot")
# What a plain run measures: the defaults and the paper preset; the other CONFIGS are side-by-side studies.
DEFAULT_CONFIGS = ("default", "paper")
# Friction spreads: mu = ceil(0.14 Beta(alpha, beta) / 0.014) * 0.014 (sim_node.process.sample_friction).
# beta_3_15 is the default process's; beta_1_75_5 the wider spread of the authors' published environment.
FRICTIONS = {"beta_3_15": {"alpha": 3.0, "beta": 15.0}, "beta_1_75_5": {"alpha": 1.75, "beta": 5.0}}
WEIGHTS = ((9.0, 1.0), (8.0, 2.0), (5.0, 5.0), (2.0, 8.0))
# The side-by-side studies' settings, over the defaults; those measured before the defaults took the small
# late networks and five members name the networks they ran with (NETS_50_3), so each reproduces its file.
NETS_50_3 = {"ensemble": 3, "hidden_layers": [[5], [10, 10], [50, 50], [50, 50], [50, 50]]}
NETS_20 = [[5], [10, 10], [20, 20], [20, 20], [20, 20]]
EARLY_NETS_20_50 = [[20], [50, 50], [50, 50], [50, 50], [50, 50]]
CONFIGS = {"default": {}, "paper": {"preset": "paper"}, "action_input_bhf": {"action_input": "bhf"},
           "exploration_bonus_1": {"exploration_bonus": 1.0}, "exploration_bonus_3": {"exploration_bonus": 3.0},
           "lbfgs_75": {"lbfgs": {"max_iter": 75}}, "lbfgs_400": {"lbfgs": {"max_iter": 400}},
           "ensemble_5": {**NETS_50_3, "ensemble": 5},
           "late_nets_100_ensemble_5": {"ensemble": 5, "hidden_layers": [[5], [10, 10], [50, 50], [100, 100],
                                                                          [100, 100]]},
           "retrain_every_25": {"retrain_every": 25}, "learning_rate_1": {"learning_rate": 1.0},
           "learning_rate_0_85": {"learning_rate": 0.85}, "pessimism_0": {**NETS_50_3, "pessimism": 0.0},
           "pessimism_0_5": {**NETS_50_3, "pessimism": 0.5},
           "pessimism_1": {**NETS_50_3, "pessimism": 1.0}, "pessimism_2": {**NETS_50_3, "pessimism": 2.0},
           "early_nets_20_50": {"ensemble": 3, "hidden_layers": EARLY_NETS_20_50},
           "early_nets_20_50_ensemble_5": {"ensemble": 5, "hidden_layers": EARLY_NETS_20_50},
           "late_nets_20": {"ensemble": 3, "hidden_layers": NETS_20},
           "late_nets_20_ensemble_5": {"ensemble": 5, "hidden_layers": NETS_20},
           "late_nets_50_ensemble_3": NETS_50_3}
ZERO_SHOT_TRAIN = (5.0, 5.0)
ZERO_SHOT_WEIGHTS = ((7.5, 2.5), (3.5, 6.5))
ZERO_SHOT_VARIANTS = ("weight_conditioned", "relabelled", "morl")
FEEDBACK_MARGIN = 0.01  # the feedback gain is reported where Bayes feedback beats open loop by more than this
BOOTSTRAP = 10000
SCHEDULE_SHARE = 0.01  # a schedule "played" at a friction level: at least this share of that level's episodes


@dataclass
class Group:
    """One configuration's learners for one friction spread: K = seeds x weights, weight-major."""

    config_name: str
    friction_name: str
    process: ProcessConfig
    learner: BatchedMorlNfq
    weights: np.ndarray  # (K, 2)


def process_for(friction: str, base: ProcessConfig | None = None) -> ProcessConfig:
    """``base`` (default: the default process) under the friction spread ``friction``."""
    data = (base or ProcessConfig()).to_dict()
    data["friction"] = {**data["friction"], **FRICTIONS[friction]}
    return ProcessConfig.from_dict(data)


def train_lockstep(groups: Sequence[Group], episodes: int, seed: int, log) -> dict[str, float]:
    """Train every group's learners on one vectorized simulator; returns fit seconds per group."""
    sim = DeepDrawingProcess(groups[0].process, seed=seed)
    friction_rngs = {name: np.random.default_rng([seed, i]) for i, name in enumerate(FRICTIONS)}
    spreads = {g.friction_name: g.process for g in groups}
    slots: dict[str, int] = {}
    for g in groups:
        if slots.setdefault(g.friction_name, g.learner.n_learners) != g.learner.n_learners:
            raise ValueError("the groups of one friction spread must have the same number of learners")
    sizes = [g.learner.n_learners for g in groups]
    edges = np.concatenate([[0], np.cumsum(sizes)])
    fit_s = {f"{g.config_name}/{g.friction_name}": 0.0 for g in groups}
    start = time.perf_counter()
    for episode in range(episodes):
        # one draw per learner slot and spread: every configuration meets the same values
        draws = {name: sample_friction(spreads[name], friction_rngs[name], n) for name, n in slots.items()}
        mu = np.concatenate([draws[g.friction_name] for g in groups])
        obs = sim.reset(len(mu), friction=mu)
        rows, actions = [obs], np.zeros((len(mu), 5), dtype=np.int64)
        for t in range(5):
            actions[:, t] = np.concatenate([g.learner.act(t, obs[a:b]).actions
                                            for g, a, b in zip(groups, edges[:-1], edges[1:], strict=True)])
            obs, reward, _, _ = sim.step(actions[:, t])
            rows.append(obs)
        rows = np.stack(rows, 1)
        for g, a, b in zip(groups, edges[:-1], edges[1:], strict=True):
            if g.learner.record_episodes(rows[a:b], actions[a:b], reward[a:b]):
                t0 = time.perf_counter()
                g.learner.retrain()
                fit_s[f"{g.config_name}/{g.friction_name}"] += time.perf_counter() - t0
        if (episode + 1) % 100 == 0:
            log(f"  episode {episode + 1}/{episodes}, {time.perf_counter() - start:.0f} s; fit s: "
                + ", ".join(f"{k} {v:.0f}" for k, v in fit_s.items()))
    return fit_s


def bootstrap_ci(values: np.ndarray, rng: np.random.Generator) -> list[float]:
    """95 % percentile bootstrap CI of the mean over seeds."""
    means = rng.choice(values, size=(BOOTSTRAP, len(values)), replace=True).mean(1)
    return [float(np.quantile(means, 0.025)), float(np.quantile(means, 0.975))]


def schedules_per_level(evaluation: GreedyEvaluation, j: int, levels: np.ndarray) -> dict[str, Any]:
    """Distinct schedules learner j plays at each friction level (at least SCHEDULE_SHARE of its episodes)."""
    out = {}
    for level in levels:
        at = np.isclose(evaluation.friction, level)
        if not at.any():
            continue
        schedules, counts = np.unique(evaluation.schedules[j, at], axis=0, return_counts=True)
        played = counts >= SCHEDULE_SHARE * at.sum()
        out[f"{level:.3f}"] = {"episodes": int(at.sum()), "distinct": int(played.sum()),
                               "most_played": schedules[np.argmax(counts)].tolist()}
    return out


def loss_by_friction_level(evaluation: GreedyEvaluation, rows: Sequence[int], weights: Sequence[float],
                           space, open_loop_schedule: Sequence[int]) -> dict[str, Any]:
    """Where the learners' shortfall from the clairvoyant oracle lies, friction level by level.

    Per level: its share of the evaluation episodes, the learners' mean H there, the clairvoyant H (the
    best schedule for that friction), the best open-loop schedule's H, and the level's share of the total
    shortfall (sum over episodes of clairvoyant - H, all learners of ``rows``)."""
    h_space = solution_space.harmonic_mean(space.rewards, weights)  # (L, S)
    open_loop = int(np.dot(open_loop_schedule, 7 ** np.arange(4, -1, -1)))
    h = solution_space.harmonic_mean(evaluation.rewards[list(rows)], weights)  # (r, n)
    level_of = np.abs(evaluation.friction[:, None] - space.friction_levels[None, :]).argmin(1)
    shortfall = h_space.max(1)[level_of][None, :] - h
    total = float(shortfall.sum())
    regret = stage_regret(evaluation.schedules[list(rows)], level_of, h_space)  # (r, n, 5)
    out = {}
    for i, level in enumerate(space.friction_levels):
        at = level_of == i
        if not at.any():
            continue
        out[f"{level:.3f}"] = {"episode_share": float(at.mean()), "greedy_h": float(h[:, at].mean()),
                               "clairvoyant_h": float(h_space[i].max()), "open_loop_h": float(h_space[i, open_loop]),
                               "shortfall_share": float(shortfall[:, at].sum() / total) if total > 0 else 0.0,
                               "stage_regret": [round(float(v), 5) for v in regret[:, at].mean((0, 1))]}
    return out


def stage_regret(schedules: np.ndarray, level_of: np.ndarray, h_space: np.ndarray) -> np.ndarray:
    """What each decision loses with the friction known: the best H reachable after the schedule's first
    t actions minus the best after its first t + 1, per learner, episode and stage ``(r, n, 5)``; over the
    stages it sums to the clairvoyant H minus the schedule's H at that friction."""
    levels = h_space.shape[0]
    index = schedules @ (N_ACTIONS ** np.arange(N_STAGES - 1, -1, -1))  # (r, n)
    best = [h_space.reshape(levels, N_ACTIONS ** k, -1).max(2) for k in range(N_STAGES + 1)]  # after k actions
    reachable = np.stack([best[k][level_of[None, :], index // N_ACTIONS ** (N_STAGES - k)]
                          for k in range(N_STAGES + 1)], axis=-1)  # (r, n, 6)
    return reachable[..., :-1] - reachable[..., 1:]


def summarize(values: np.ndarray, rng: np.random.Generator) -> dict[str, Any]:
    return {"worst": float(values.min()), "mean": float(values.mean()), "ci95": bootstrap_ci(values, rng),
            "per_seed": [round(float(v), 5) for v in values]}


def oracle_rows(process: ProcessConfig, weights: Sequence[Sequence[float]]) -> dict[tuple[float, float], dict]:
    space = solution_space.enumerate_solution_space(process)
    table = solution_space.oracle_table(space, [tuple(w) for w in weights], feedback_samples=4000)
    return {(row["w_infeed"], row["w_thickness"]): row for row in table["rows"]}, space


def evaluate_group(group: Group, oracle: dict, space, eval_episodes: int, seeds: int, rng) -> dict[str, Any]:
    weights = group.weights
    clairvoyant = np.array([oracle[tuple(w)]["clairvoyant"] for w in weights])
    evaluation = evaluate_greedy(group.learner, eval_episodes, process_config=group.process, seed=99,
                                 oracle=clairvoyant)
    out = {}
    for w in dict.fromkeys(map(tuple, weights)):
        rows = [j for j, wj in enumerate(map(tuple, weights)) if wj == w]
        o = oracle[w]
        h = evaluation.mean_h[rows]
        gap = o["feedback_after_stage2"] - o["open_loop"]
        entry = {
            "oracle": {"clairvoyant": o["clairvoyant"], "best_open_loop": o["open_loop"],
                       "best_open_loop_schedule": o["open_loop_schedule"],
                       "bayes_feedback": o["feedback_after_stage2"]},
            "greedy_h": summarize(h, rng), "greedy_h_sem_mean": float(evaluation.sem_h[rows].mean()),
            "fraction_of_clairvoyant": summarize(h / o["clairvoyant"], rng),
            "fraction_of_open_loop": summarize(h / o["open_loop"], rng),
            "seeds_above_open_loop": int(np.sum(h > o["open_loop"])),
            "failure_rate_mean": float(evaluation.failure_rate[rows].mean()),
        }
        if gap > FEEDBACK_MARGIN * o["open_loop"]:
            entry["feedback_gain"] = summarize((h - o["open_loop"]) / gap, rng)
        else:
            entry["feedback_gain"] = None  # feedback adds at most FEEDBACK_MARGIN: no gap to close
        entry["loss_by_friction_level"] = loss_by_friction_level(evaluation, rows, w, space,
                                                                 o["open_loop_schedule"])
        entry["schedules_per_friction_level"] = [schedules_per_level(evaluation, j, space.friction_levels)
                                                 for j in rows]
        entry["distinct_schedules_max_over_levels"] = [max(v["distinct"] for v in s.values())
                                                       for s in entry["schedules_per_friction_level"]]
        out[f"w_{w[0]:g}_{w[1]:g}"] = entry
    assert len(out) * seeds == len(weights)
    return out


def zero_shot(config_overrides: dict, seeds: Sequence[int], episodes: int, eval_episodes: int, seed: int,
              log, process: ProcessConfig | None = None) -> dict[str, Any]:
    """Variants trained at ZERO_SHOT_TRAIN on ``process`` (default: the default process), evaluated right
    after a switch."""
    process = process or ProcessConfig()
    groups = []
    for variant in ZERO_SHOT_VARIANTS:
        config = LearnerConfig.from_dict({**config_overrides, "variant": variant})
        learner = BatchedMorlNfq(config, len(seeds), ZERO_SHOT_TRAIN, seed=list(seeds),
                                 normalizer=StateNormalizer.from_process_config(process))
        groups.append(Group(variant, "beta_3_15", process, learner, np.tile(ZERO_SHOT_TRAIN, (len(seeds), 1))))
    fit_s = train_lockstep(groups, episodes, seed, log)
    oracle, _ = oracle_rows(process, [ZERO_SHOT_TRAIN, *ZERO_SHOT_WEIGHTS])
    rng = np.random.default_rng(0)
    out: dict[str, Any] = {"trained_at": list(ZERO_SHOT_TRAIN), "fit_s": fit_s}
    for g in groups:
        row: dict[str, Any] = {}
        for w in (ZERO_SHOT_TRAIN, *ZERO_SHOT_WEIGHTS):
            g.learner.set_weights(w)
            ev = evaluate_greedy(g.learner, eval_episodes, process_config=process, seed=99,
                                 oracle=oracle[w]["clairvoyant"])
            row[f"w_{w[0]:g}_{w[1]:g}"] = {"fraction_of_clairvoyant": summarize(ev.oracle_fraction, rng),
                                           "fraction_of_open_loop": summarize(ev.mean_h / oracle[w]["open_loop"], rng)}
        out[g.config_name] = row
    return out


def main(argv: Sequence[str] | None = None) -> int:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--seeds", type=int, default=8, help="learners per configuration, spread and weight")
    parser.add_argument("--first-seed", type=int, default=100, help="learner seeds first-seed, first-seed + 1, ...")
    parser.add_argument("--episodes", type=int, default=1000)
    parser.add_argument("--eval-episodes", type=int, default=2000)
    parser.add_argument("--weights", type=parse_weight_pair, nargs="+", default=list(WEIGHTS))
    parser.add_argument("--frictions", nargs="+", choices=sorted(FRICTIONS), default=list(FRICTIONS))
    parser.add_argument("--configs", nargs="+", default=list(DEFAULT_CONFIGS),
                        help=f"learner configurations (default: {' '.join(DEFAULT_CONFIGS)}): {sorted(CONFIGS)} "
                             "or a learner YAML")
    parser.add_argument("--parts", nargs="+", choices=PARTS, default=list(PARTS))
    parser.add_argument("--zero-shot-seeds", type=int, default=4, help="learners per variant and configuration")
    parser.add_argument("--process-config", default=None,
                        help="process config YAML the learners train and are judged on (default: the default "
                             "process); the friction spread replaces its friction distribution")
    parser.add_argument("--jobs", type=int, default=1,
                        help="grid: processes, one configuration and friction spread each")
    parser.add_argument("--out", type=Path, default=RESULTS)
    parser.add_argument("--zero-shot-out", type=Path, default=ZERO_SHOT_RESULTS)
    args = parser.parse_args(argv)
    if args.seeds < 2 or args.zero_shot_seeds < 2 or args.episodes < 1 or args.eval_episodes < 2:
        print("bench_learning: --seeds and --zero-shot-seeds must be >= 2, --episodes >= 1, --eval-episodes >= 2",
              file=sys.stderr)
        return 2
    try:
        args.process = ProcessConfig.from_yaml(args.process_config) if args.process_config else ProcessConfig()
    except ProcessConfigError as exc:
        print(f"bench_learning: {exc}", file=sys.stderr)
        return 2
    torch.set_num_threads(1)
    log = print_flush
    configs = {}
    try:
        for name in args.configs:
            configs[name] = CONFIGS[name] if name in CONFIGS else LearnerConfig.from_yaml(name).to_dict()
            LearnerConfig.from_dict(configs[name])
    except ConfigError as exc:
        print(f"bench_learning: {exc}", file=sys.stderr)
        return 2
    common = {"process_config": args.process_config or "default",
              "episodes": args.episodes, "eval_episodes": args.eval_episodes,
              "configs": {name: LearnerConfig.from_dict(c).to_dict() for name, c in configs.items()},
              "bootstrap_resamples": BOOTSTRAP}
    if "grid" in args.parts:
        write(args.out, run_grid_jobs(args, configs, common, log), log)
    if "zero_shot" in args.parts:
        seeds = list(range(args.first_seed, args.first_seed + args.zero_shot_seeds))
        start = time.perf_counter()
        results = {**common, "seeds": seeds, "weights": [list(w) for w in ZERO_SHOT_WEIGHTS],
                   "results": {name: zero_shot(c, seeds, args.episodes, args.eval_episodes, seed=11, log=log,
                                               process=args.process)
                               for name, c in configs.items()}}
        for name, row in results["results"].items():
            for variant in ZERO_SHOT_VARIANTS:
                fractions = {w: v["fraction_of_clairvoyant"] for w, v in row[variant].items()}
                log(f"zero-shot {name:8s} {variant:18s} " + " | ".join(
                    f"{w}: {f['mean']:.3f} (worst {f['worst']:.3f})" for w, f in fractions.items()))
        results["wall_s"] = time.perf_counter() - start
        write(args.zero_shot_out, results, log)
    return 0


def write(path: Path, results: dict[str, Any], log) -> None:
    path.parent.mkdir(parents=True, exist_ok=True)
    path.write_text(json.dumps(with_machine(results), indent=1))
    log(f"wrote {path} ({results['wall_s']:.0f} s)")


def run_grid_jobs(args, configs: dict[str, dict], common: dict[str, Any], log) -> dict[str, Any]:
    """The grid, one piece per configuration and friction spread in up to ``--jobs`` processes, merged."""
    pieces = [(name, f) for name in configs for f in args.frictions]
    if args.jobs <= 1 or len(pieces) == 1:
        return run_grid(args, configs, common, log)
    start = time.perf_counter()
    piece_args = [argparse.Namespace(**{**vars(args), "frictions": [f]}) for _, f in pieces]
    piece_configs = [{name: configs[name]} for name, _ in pieces]
    with ProcessPoolExecutor(min(args.jobs, len(pieces)), mp_context=multiprocessing.get_context("spawn"),
                             initializer=torch.set_num_threads, initargs=(1,)) as pool:
        parts = list(pool.map(run_grid, piece_args, piece_configs, [common] * len(pieces),
                              [print_flush] * len(pieces)))
    merged = {**parts[0], "frictions": {f: FRICTIONS[f] for f in args.frictions}, "fit_s": {},
              "results": {name: {} for name in configs}, "jobs": args.jobs}
    for part in parts:
        merged["fit_s"].update(part["fit_s"])
        for name, per_friction in part["results"].items():
            merged["results"][name].update(per_friction)
    merged["train_wall_s"] = max(part["train_wall_s"] for part in parts)
    merged["wall_s"] = time.perf_counter() - start
    return merged


def print_flush(message: str) -> None:
    print(message, flush=True)


def run_grid(args, configs: dict[str, dict], common: dict[str, Any], log) -> dict[str, Any]:
    seeds = list(range(args.first_seed, args.first_seed + args.seeds))
    weights = np.repeat(np.asarray(args.weights, dtype=float), args.seeds, axis=0)  # weight-major
    results: dict[str, Any] = {
        **common, "seeds": seeds, "weights": [list(w) for w in args.weights],
        "frictions": {f: FRICTIONS[f] for f in args.frictions}, "feedback_margin": FEEDBACK_MARGIN,
        "schedule_share": SCHEDULE_SHARE,
    }
    start = time.perf_counter()
    groups = []
    for config_name, overrides in configs.items():
        for friction in args.frictions:
            process = process_for(friction, args.process)
            learner = BatchedMorlNfq(LearnerConfig.from_dict(overrides), len(weights), weights,
                                     seed=list(seeds) * len(args.weights),
                                     normalizer=StateNormalizer.from_process_config(process))
            groups.append(Group(config_name, friction, process, learner, weights))
    log(f"training {len(groups)} groups of {len(weights)} learners, {args.episodes} episodes")
    results["fit_s"] = train_lockstep(groups, args.episodes, seed=7, log=log)
    results["train_wall_s"] = time.perf_counter() - start
    rng = np.random.default_rng(0)
    results["results"] = {name: {} for name in configs}
    for friction in args.frictions:
        oracle, space = oracle_rows(process_for(friction, args.process), args.weights)
        for g in groups:
            if g.friction_name == friction:
                results["results"][g.config_name][friction] = evaluate_group(g, oracle, space, args.eval_episodes,
                                                                             args.seeds, rng)
    for config_name, per_friction in results["results"].items():
        for friction, per_weight in per_friction.items():
            for key, entry in per_weight.items():
                f, o = entry["fraction_of_clairvoyant"], entry["fraction_of_open_loop"]
                gain = entry["feedback_gain"]
                log(f"{config_name:8s} {friction:11s} {key:9s} clairvoyant worst {f['worst']:.3f} mean {f['mean']:.3f} "
                    f"[{f['ci95'][0]:.3f}, {f['ci95'][1]:.3f}] | open loop mean {o['mean']:.3f} | feedback gain "
                    + ("-" if gain is None else f"{gain['mean']:.2f}")
                    + f" | schedules/level {max(entry['distinct_schedules_max_over_levels'])}")
    results["wall_s"] = time.perf_counter() - start
    return results


if __name__ == "__main__":
    raise SystemExit(main())
