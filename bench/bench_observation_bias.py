"""How much of the learned feedback survives the fast model's observation error against CalculiX.

Learners with the defaults (``--learner-config``) train ``--episodes`` episodes on the default fast model,
``--seeds`` per weight (seeds 100, 101, ...; w = (5, 5), (2, 8), (8, 2)), as bench_policy_in_fe.py trains
them. Their greedy policies then run ``--eval-episodes`` fresh episodes of the same model twice, the same
parts both times: once seeing the model's observations, once seeing them shifted by the FE's mean error
(`observation_shift` of a ``morl-fe-validate`` report, ``--validation``; the nearest friction's entry for
each episode). The parts are the model's in both runs, so the difference is what the error alone costs::

    python bench/bench_observation_bias.py            # 8 seeds x 3 weights, about 5 min on 2 cores

Writes bench/results/observation_bias.json (``--out``) with the machine (``bench/machine.py``).
"""
from __future__ import annotations

import argparse
import json
import sys
import time
from pathlib import Path

import numpy as np

from morl_control.learning.evaluation import evaluate_greedy, oracle_reference
from morl_control.learning.nfq import BatchedMorlNfq, LearnerConfig, StateNormalizer
from sim_node.fem_validation import OBSERVABLES
from sim_node.process import ProcessConfig

sys.path.insert(0, str(Path(__file__).resolve().parent))
from bench_learning import Group, bootstrap_ci, train_lockstep  # noqa: E402
from machine import with_machine  # noqa: E402

REPO = Path(__file__).resolve().parents[1]
RESULTS = Path(__file__).resolve().parent / "results" / "observation_bias.json"
VALIDATION = REPO / "data" / "fe" / "cax8_deck2" / "validation" / "validation.json"
WEIGHTS = ((5.0, 5.0), (2.0, 8.0), (8.0, 2.0))


def fe_observation_error(validation: Path, process: ProcessConfig):
    """friction -> (6, 4): the FE's mean error against the model per stage row, in the rows' units."""
    shifts = json.loads(validation.read_text(encoding="utf-8"))["after"]["observation_shift"]
    sigma = process.noise_sigma
    table = {}
    for entry in shifts:
        error = np.zeros((6, 4))
        for f, name in enumerate(OBSERVABLES):
            error[1:, f] = np.asarray(entry[name]["error_mean_sigma"]) * sigma[f]
        table[float(entry["friction"])] = error
    return lambda mu: table[min(table, key=lambda m: abs(m - float(mu)))], sorted(table)


def main(argv: list[str] | None = None) -> int:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--seeds", type=int, default=8, help="learners per weight (seeds 100, 101, ...)")
    parser.add_argument("--episodes", type=int, default=1000)
    parser.add_argument("--eval-episodes", type=int, default=2000)
    parser.add_argument("--learner-config", default=str(REPO / "config" / "learner.yaml"))
    parser.add_argument("--validation", type=Path, default=VALIDATION)
    parser.add_argument("--out", type=Path, default=RESULTS)
    args = parser.parse_args(argv)
    try:
        learner_config = LearnerConfig.from_yaml(args.learner_config)
        process = ProcessConfig()
        error, frictions = fe_observation_error(args.validation, process)
    except (OSError, ValueError, KeyError, TypeError) as exc:
        print(f"bench_observation_bias: {exc}", file=sys.stderr)
        return 2
    weights = np.repeat(np.asarray(WEIGHTS), args.seeds, axis=0)  # weight-major
    seeds = list(range(100, 100 + args.seeds)) * len(WEIGHTS)
    learner = BatchedMorlNfq(learner_config, len(weights), weights, seed=seeds,
                             normalizer=StateNormalizer.from_process_config(process))
    start = time.perf_counter()
    train_lockstep([Group("default", "beta_3_15", process, learner, weights)], args.episodes, seed=7, log=print)
    train_s = time.perf_counter() - start
    oracles = [oracle_reference(w, process) for w in WEIGHTS]
    clairvoyant = np.repeat([o.clairvoyant for o in oracles], args.seeds)
    open_loop = np.repeat([o.best_open_loop for o in oracles], args.seeds)
    runs = {"model_observations": evaluate_greedy(learner, args.eval_episodes, process, seed=11),
            "fe_mean_error": evaluate_greedy(learner, args.eval_episodes, process, seed=11,
                                             observation_error=error)}
    rng = np.random.default_rng(0)
    results: dict = {}
    for j, w in enumerate(WEIGHTS):
        rows = slice(j * args.seeds, (j + 1) * args.seeds)
        cell = {}
        for name, run in runs.items():
            fraction = run.mean_h[rows] / clairvoyant[rows]
            cell[name] = {"fraction_of_clairvoyant": {"worst": float(fraction.min()), "mean": float(fraction.mean()),
                                                      "ci95": bootstrap_ci(fraction, rng),
                                                      "per_seed": [round(float(v), 5) for v in fraction]},
                          "fraction_of_open_loop_mean": float((run.mean_h[rows] / open_loop[rows]).mean()),
                          "failure_rate_mean": float(run.failure_rate[rows].mean())}
        change = (runs["fe_mean_error"].mean_h[rows] - runs["model_observations"].mean_h[rows]) / clairvoyant[rows]
        cell["paired_change"] = {"mean": float(change.mean()), "ci95": bootstrap_ci(change, rng)}
        results[f"w_{w[0]:g}_{w[1]:g}"] = cell
        print(f"w {w}: model {cell['model_observations']['fraction_of_clairvoyant']['mean']:.3f}, with the FE's "
              f"error {cell['fe_mean_error']['fraction_of_clairvoyant']['mean']:.3f} "
              f"(worst {cell['fe_mean_error']['fraction_of_clairvoyant']['worst']:.3f}) of the oracle")
    out = {"learner_config": learner_config.to_dict(), "process_config": "default", "episodes": args.episodes,
           "eval_episodes": args.eval_episodes, "seeds": list(range(100, 100 + args.seeds)),
           "weights": [list(w) for w in WEIGHTS], "validation": str(args.validation.relative_to(REPO))
           if args.validation.resolve().is_relative_to(REPO) else args.validation.name,
           "error_frictions": frictions, "train_s": train_s, "results": results,
           "wall_s": time.perf_counter() - start}
    args.out.write_text(json.dumps(with_machine(out), indent=1))
    print(f"wrote {args.out}")
    return 0


if __name__ == "__main__":
    sys.exit(main())
