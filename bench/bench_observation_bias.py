"""How much of the learned feedback survives the fast model's observation error against CalculiX.

Learners with the defaults (``--learner-config``) train ``--episodes`` episodes on a fast model
(``--process-config``, default the default process), ``--seeds`` per weight (seeds 100, 101, ...; w =
(5, 5), (2, 8), (8, 2)), as bench_policy_in_fe.py trains them. Their greedy policies then run
``--eval-episodes`` fresh episodes of the same model three times, the same parts each time, seeing:
the model's observations; those plus the FE's mean error against that model at the nearest friction;
those plus one FE run's own error, drawn per episode (the run-to-run spread too). The errors are FE -
model over the intact FE runs of ``--fe-data`` that the model's fit did not see (``--fitted-runs-of``).
The parts are the model's every time, so the differences are what the error alone costs::

    python bench/bench_observation_bias.py            # 8 seeds x 3 weights, about 8 min on 2 cores
    python bench/bench_observation_bias.py --process-config data/fe/cax8_deck2/calibrated.yaml \
        --out bench/results/observation_bias_without_bias.json   # the default's coefficients, no bias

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
from sim_node import fem_validation as fv
from sim_node.process import ProcessConfig

sys.path.insert(0, str(Path(__file__).resolve().parent))
from bench_learning import Group, bootstrap_ci, train_lockstep  # noqa: E402
from machine import with_machine  # noqa: E402

REPO = Path(__file__).resolve().parents[1]
RESULTS = Path(__file__).resolve().parent / "results" / "observation_bias.json"
FE_DATA = REPO / "data" / "fe" / "cax8_deck2"
WEIGHTS = ((5.0, 5.0), (2.0, 8.0), (8.0, 2.0))


def fe_residuals(data_dir: Path, process: ProcessConfig, fitted_runs: set[str]) -> dict[float, np.ndarray]:
    """friction -> (runs, 6, 4): FE - model of every run both keep intact that the model was not fitted to, per
    stage row (row 0, the pre-stage, is known exactly), in the rows' units."""
    fe_config = fv.dataset_config(data_dir)
    rows = [r for r in fv.rescored(fv.load_runs(data_dir), fe_config)
            if fv.solved(r) and r["kind"] != "mesh_check" and r["run_id"] not in fitted_runs]
    fast = fv.fast_model_results(rows, process)
    intact = fv.intact_in_both(rows, fast)
    errors = fv.observation_errors(rows, fast, intact)
    table: dict[float, list[np.ndarray]] = {}
    for j, k in enumerate(intact):
        error = np.zeros((6, 4))
        for f, name in enumerate(fv.OBSERVABLES):
            error[1:, f] = errors[name][j]
        table.setdefault(round(float(rows[k]["friction"]), 6), []).append(error)
    if not table:
        raise ValueError(f"no intact FE run in {data_dir} outside the fitted runs")
    return {mu: np.stack(errors) for mu, errors in sorted(table.items())}


def nearest(table: dict[float, np.ndarray], mu: float) -> np.ndarray:
    return table[min(table, key=lambda m: abs(m - float(mu)))]


def mean_error(table: dict[float, np.ndarray]):
    """friction -> (6, 4): the mean FE error at the nearest friction of the FE runs."""
    return lambda mu: nearest(table, mu).mean(axis=0)


def run_error(table: dict[float, np.ndarray], seed: int):
    """friction -> (6, 4): each call one FE run's own error at the nearest friction, drawn at random (the
    run-to-run spread besides the mean)."""
    rng = np.random.default_rng(seed)

    def draw(mu: float) -> np.ndarray:
        errors = nearest(table, mu)
        return errors[rng.integers(len(errors))]
    return draw


def shown_path(path: Path) -> str:
    resolved = path.resolve()
    return resolved.relative_to(REPO).as_posix() if resolved.is_relative_to(REPO) else path.name


def main(argv: list[str] | None = None) -> int:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--seeds", type=int, default=8, help="learners per weight (seeds 100, 101, ...)")
    parser.add_argument("--episodes", type=int, default=1000)
    parser.add_argument("--eval-episodes", type=int, default=2000)
    parser.add_argument("--learner-config", default=str(REPO / "config" / "learner.yaml"))
    parser.add_argument("--process-config", type=Path, default=REPO / "config" / "process.yaml",
                        help="the fast model the learners train on and whose error against the FE they see")
    parser.add_argument("--fe-data", type=Path, default=FE_DATA, help="FE dataset (runs.jsonl)")
    parser.add_argument("--fitted-runs-of", type=Path, default=FE_DATA / "calibrated.yaml",
                        help="a fitted config whose '# Fitted runs:' header names the runs kept out of the "
                             "errors (the model's fit saw them)")
    parser.add_argument("--out", type=Path, default=RESULTS)
    args = parser.parse_args(argv)
    try:
        learner_config = LearnerConfig.from_yaml(args.learner_config)
        process = ProcessConfig.from_yaml(args.process_config)
        residuals = fe_residuals(args.fe_data, process, set(fv.fitted_runs_of(args.fitted_runs_of) or ()))
    except (OSError, ValueError, KeyError, TypeError, fv.fem.FemError) as exc:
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
                                             observation_error=mean_error(residuals)),
            "fe_run_error": evaluate_greedy(learner, args.eval_episodes, process, seed=11,
                                            observation_error=run_error(residuals, seed=5))}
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
        for name in ("fe_mean_error", "fe_run_error"):
            change = (runs[name].mean_h[rows] - runs["model_observations"].mean_h[rows]) / clairvoyant[rows]
            cell[name]["paired_change"] = {"mean": float(change.mean()), "ci95": bootstrap_ci(change, rng)}
        results[f"w_{w[0]:g}_{w[1]:g}"] = cell
        shown = {name: cell[name]["fraction_of_clairvoyant"] for name in runs}
        print(f"w {w}: of the oracle, mean (worst): model {shown['model_observations']['mean']:.3f}, the FE's mean "
              f"error {shown['fe_mean_error']['mean']:.3f} ({shown['fe_mean_error']['worst']:.3f}), each run's "
              f"error {shown['fe_run_error']['mean']:.3f} ({shown['fe_run_error']['worst']:.3f})")
    out = {"learner_config": learner_config.to_dict(), "process_config": shown_path(args.process_config),
           "episodes": args.episodes, "eval_episodes": args.eval_episodes,
           "seeds": list(range(100, 100 + args.seeds)), "weights": [list(w) for w in WEIGHTS],
           "fe_data": shown_path(args.fe_data), "errors_from": {f"{mu:g}": len(e) for mu, e in residuals.items()},
           "train_s": train_s, "results": results, "wall_s": time.perf_counter() - start}
    args.out.write_text(json.dumps(with_machine(out), indent=1))
    print(f"wrote {args.out}")
    return 0


if __name__ == "__main__":
    sys.exit(main())
