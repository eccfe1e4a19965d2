"""Learner benchmarks: retraining time of the five networks (the defaults and the paper preset), and
learning quality on the simulator (the defaults; bench/bench_learning.py covers seeds, weights and
friction spreads).

Prints the figures and writes bench/results/learner.json. Options: --quick (fewer seeds/episodes),
--skip-quality, --seeds N, --episodes N.
"""
from __future__ import annotations

import argparse
import json
import sys
import time
from pathlib import Path

import numpy as np

from morl_control.learning.evaluation import evaluate_greedy, oracle_reference
from morl_control.learning.nfq import BatchedMorlNfq, LearnerConfig
from sim_node.process import DeepDrawingProcess

sys.path.insert(0, str(Path(__file__).resolve().parents[1]))
from bench.machine import with_machine  # noqa: E402
from bench.reference_lbfgs_autograd import fit_lbfgs_batched_autograd  # noqa: E402

RESULTS = Path(__file__).resolve().parent / "results" / "learner.json"


def random_dataset(learner: BatchedMorlNfq, n: int, seed: int = 0) -> None:
    """Fill every learner's D with n simulated episodes under uniformly random schedules."""
    k = learner.n_learners
    sim = DeepDrawingProcess(seed=seed)
    obs = [sim.reset(k * n)]
    actions = np.random.default_rng(seed).integers(0, 7, size=(k * n, 5))
    for t in range(5):
        o, reward, _, _ = sim.step(actions[:, t])
        obs.append(o)
    obs = np.stack(obs, 1).reshape(k, n, 6, 4)
    actions, reward = actions.reshape(k, n, 5), reward.reshape(k, n, 2)
    for e in range(n):
        learner.record_episodes(obs[:, e], actions[:, e], reward[:, e])


def bench_retrain_time(sizes=(250, 1000, 4000), repeats: int = 3, config: LearnerConfig | None = None) -> dict:
    """Retraining time of one learner (K = 1, the live agent), current fit and the old autograd fit alternated."""
    import morl_control.learning.nfq as nfq_module

    fits = {"new": nfq_module.fit_lbfgs_batched, "old": fit_lbfgs_batched_autograd}
    out = {}
    for n in sizes:
        learner = BatchedMorlNfq(config or LearnerConfig(), 1, (5, 5), seed=0)
        random_dataset(learner, n)
        learner.retrain()  # first training: Q_old = 0; the timed ones use a previous model, as in operation
        old_models = learner.models
        times = {name: [] for name in fits}
        iterations = {}
        for _ in range(repeats):
            for name, fit in fits.items():
                learner.install_models(old_models)  # both fits start from the same state
                nfq_module.fit_lbfgs_batched = fit
                try:
                    start = time.perf_counter()
                    models = learner.compute_retrain()
                    times[name].append(time.perf_counter() - start)
                finally:
                    nfq_module.fit_lbfgs_batched = fits["new"]
                iterations[name] = models.fit_iterations[:, 0].tolist()
        row = {"median_s": float(np.median(times["new"])), "min_s": float(np.min(times["new"])),
               "lbfgs_iterations_per_stage": iterations["new"],
               "old_fit_median_s": float(np.median(times["old"])),
               "old_fit_lbfgs_iterations_per_stage": iterations["old"],
               "speedup": float(np.median(times["old"]) / np.median(times["new"]))}
        out[str(n)] = row
        label = "paper preset" if config == LearnerConfig.paper() else "defaults"
        print(f"{label}: retrain |D| = {n:5d} episodes: median {row['median_s']:.3f} s "
              f"(min {row['min_s']:.3f} s), old fit "
              f"{row['old_fit_median_s']:.3f} s ({row['speedup']:.1f}x); "
              f"L-BFGS iterations per stage {iterations['new']} "
              f"(old {iterations['old']})")
    return out


def run_task(learner: BatchedMorlNfq, episodes: int, seed: int) -> np.ndarray:
    """K learners in lockstep, each on its own simulated episode; returns rewards (episodes, K, 2)."""
    k = learner.n_learners
    sim = DeepDrawingProcess(seed=seed)
    rewards = np.zeros((episodes, k, 2))
    for e in range(episodes):
        obs = sim.reset(k)
        rows, actions = [obs], np.zeros((k, 5), dtype=np.int64)
        for t in range(5):
            actions[:, t] = learner.act(t, obs).actions
            obs, reward, _, _ = sim.step(actions[:, t])
            rows.append(obs)
        rewards[e] = reward
        if learner.record_episodes(np.stack(rows, 1), actions, reward):
            learner.retrain()
    return rewards


def bench_quality(seeds: int, episodes: int, eval_episodes: int, weights=(5.0, 5.0), variants=None) -> dict:
    oracle = oracle_reference(weights)
    print(f"oracle at w = {weights}: clairvoyant {oracle.clairvoyant:.3f}, best open-loop {oracle.best_open_loop:.3f} "
          f"{list(oracle.best_open_loop_schedule)}, best constant {oracle.best_constant:.3f}")
    out = {"weights": list(weights), "episodes": episodes, "seeds": seeds, "eval_episodes": eval_episodes,
           "clairvoyant": oracle.clairvoyant, "best_open_loop": oracle.best_open_loop,
           "best_constant": oracle.best_constant, "variants": {}}
    for name, overrides in (variants or {"morl_off_policy": {}, "morl_on_policy": {"update": "on_policy"}}).items():
        start = time.perf_counter()
        learner = BatchedMorlNfq(LearnerConfig.from_dict(overrides), seeds, weights, seed=2024)
        rewards = run_task(learner, episodes, seed=7)
        result = evaluate_greedy(learner, eval_episodes, seed=99, oracle=oracle)
        fraction = result.oracle_fraction
        out["variants"][name] = {
            "greedy_mean_h_per_seed": result.mean_h.tolist(), "greedy_sem_per_seed": result.sem_h.tolist(),
            "oracle_fraction_per_seed": fraction.tolist(), "oracle_fraction_mean": float(fraction.mean()),
            "above_open_loop_seeds": int(np.sum(result.mean_h > oracle.best_open_loop)),
            "last_250_online_h": float(np.mean([np.mean(learner._scalarize(rewards[-250:, j], learner.weights[j]))
                                                for j in range(seeds)])),
            "wall_s": time.perf_counter() - start,
        }
        print(f"{name}: greedy H {np.round(result.mean_h, 3).tolist()} (+- {np.round(result.sem_h, 3).tolist()}), "
              f"oracle fraction mean {fraction.mean():.3f} [{fraction.min():.3f}, {fraction.max():.3f}], "
              f"above open-loop in {out['variants'][name]['above_open_loop_seeds']}/{seeds} seeds, "
              f"{time.perf_counter() - start:.0f} s")
    return out


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__)
    parser.add_argument("--quick", action="store_true")
    parser.add_argument("--skip-quality", action="store_true")
    parser.add_argument("--seeds", type=int, default=4)
    parser.add_argument("--episodes", type=int, default=1000)
    args = parser.parse_args()
    sizes = (250, 1000) if args.quick else (250, 1000, 4000)
    results = {"retrain_time": bench_retrain_time(sizes),
               "retrain_time_paper": bench_retrain_time(sizes, config=LearnerConfig.paper())}
    if not args.skip_quality:
        seeds, episodes = (2, 200) if args.quick else (args.seeds, args.episodes)
        results["quality"] = bench_quality(seeds, episodes, 500 if args.quick else 2000)
        # the same run with the old autograd fit: the speed work must not change learning quality
        import morl_control.learning.nfq as nfq_module

        current = nfq_module.fit_lbfgs_batched
        nfq_module.fit_lbfgs_batched = fit_lbfgs_batched_autograd
        try:
            print("the same off-policy run with the old (autograd) L-BFGS fit:")
            results["quality_old_fit"] = bench_quality(seeds, episodes, 500 if args.quick else 2000,
                                                       variants={"morl_off_policy_old_fit": {}})
        finally:
            nfq_module.fit_lbfgs_batched = current
    RESULTS.parent.mkdir(parents=True, exist_ok=True)
    RESULTS.write_text(json.dumps(with_machine(results), indent=2))
    print(f"wrote {RESULTS}")


if __name__ == "__main__":
    main()
