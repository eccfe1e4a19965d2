"""The learned policy in the FE: trained on the fast model, choosing each stage's BHF from CalculiX's output.

For every weight (default (5, 5), (2, 8), (8, 2)), ``--seeds`` learners (``--learner-config``, default
config/learner.yaml; its settings go into the result) train
``--episodes`` episodes on the fast model (``--process-config``; default the shipped default process) in
lockstep (``bench_learning.train_lockstep``). Each greedy policy then presses one part per friction
(``--frictions``, default 0.028 and 0.056) on the FE backend, ``sim_node.fem.FemProcess`` (the press
node's ``backend: fem``): stage by stage, the BHF chosen from the FE's observation of the stages so far
with the process's measurement noise. Reported per weight and friction: each policy's FE H and schedule,
the best constant BHF's FE H and the best FE H known at that friction (the runs of ``--fe-data`` and the
policies' own parts), and the policy's fraction of each. Constants missing from ``--fe-data`` are solved.

A new BHF prefix costs one ccx run (6-15 min for the full stroke on one core here); the result cache
(``--cache``) serves every prefix solved before, by this bench or by ``morl-fe-dataset`` with the same
FE config, so the constants and the shared first stages cost nothing twice::

    nice -n 10 python bench/bench_policy_in_fe.py --cache ~/.cache/morl_control/fem --jobs 2
    python bench/bench_policy_in_fe.py --seeds 1 --weights 5,5 --frictions 0.028   # one part

Writes bench/results/policy_in_fe.json (``--out``) with the machine (``bench/machine.py``). ``--merge``
keeps the frictions that file holds and this run does not press, where it was trained the same way (the
same process, learner, FE config, episodes, seeds and weights): one friction at a time fills one file.
"""
from __future__ import annotations

import argparse
import json
import sys
import time
from collections.abc import Callable, Sequence
from concurrent.futures import ThreadPoolExecutor
from pathlib import Path
from typing import Any

import numpy as np

from morl_control.learning.nfq import BatchedMorlNfq, LearnerConfig, StateNormalizer
from morl_interfaces.scalarization import harmonic_mean, parse_weight_pair
from sim_node import fem
from sim_node import fem_validation as fv
from sim_node.process import ProcessConfig

sys.path.insert(0, str(Path(__file__).resolve().parent))
from bench_learning import Group, train_lockstep  # noqa: E402
from machine import with_machine  # noqa: E402

REPO = Path(__file__).resolve().parents[1]
RESULTS = Path(__file__).resolve().parent / "results" / "policy_in_fe.json"
WEIGHTS = ((5.0, 5.0), (2.0, 8.0), (8.0, 2.0))
FRICTIONS = (0.028, 0.056)


def press_in_loop(learner: BatchedMorlNfq, processes: Sequence[Any], friction: float,
                  prefetch: Callable[[list[list[int]]], None] | None = None) -> dict[str, np.ndarray]:
    """One part per learner on its own process (``reset(1, friction)`` / ``step([action])``, the fast
    model's interface): every stage, each learner's greedy action for the observations of its part so
    far. ``prefetch(prefixes)`` may solve the stage's distinct prefixes first (in parallel)."""
    k = learner.n_learners
    if len(processes) != k:
        raise ValueError(f"one process per learner: {k} learners, {len(processes)} processes")
    obs = np.stack([p.reset(1, friction=friction) for p in processes])  # (K, 1, 4)
    actions = np.zeros((k, 5), dtype=np.int64)
    rewards, failed = np.zeros((k, 2)), np.zeros(k, dtype=bool)
    for t in range(5):
        actions[:, t] = learner.greedy_actions(t, obs)[:, 0]
        if prefetch is not None:
            prefetch([list(map(int, a)) for a in dict.fromkeys(map(tuple, actions[:, :t + 1]))])
        steps = [p.step(actions[j, t:t + 1]) for j, p in enumerate(processes)]
        obs = np.stack([s[0] for s in steps])
        if t == 4:
            rewards = np.concatenate([s[1] for s in steps])
            failed = np.array([bool(np.asarray(s[3]["failed"]).reshape(-1)[0]) for s in steps])
    return {"schedules": actions, "rewards": rewards, "failed": failed,
            "h": harmonic_mean(rewards, learner.weights)}


def known_fe_parts(data_dir: Path | None, friction: float, config: fem.FemConfig) -> list[dict[str, Any]]:
    """The solved runs of an FE dataset at this friction under the same FE config (else none)."""
    if data_dir is None or not (data_dir / "runs.jsonl").exists():
        return []
    if fv.dataset_config(data_dir).fingerprint() != config.fingerprint():
        raise fem.FemConfigError(f"--fe-data {data_dir} was solved under another FE config than --fem-config")
    return [r for r in fv.rescored(fv.load_runs(data_dir), config)
            if fv.solved(r) and r["kind"] != "mesh_check" and abs(float(r["friction"]) - friction) < 1e-9]


def fe_parts_table(parts: Sequence[dict[str, Any]]) -> dict[tuple[int, ...], np.ndarray]:
    return {tuple(int(r[f"action_{s}"]) for s in range(5)): np.array([r["reward_infeed"], r["reward_thickness"]])
            for r in parts}


def shown_path(path: str) -> str:
    """A path inside the repository relative to it (results files name the same config on every machine)."""
    resolved = Path(path).resolve()
    return resolved.relative_to(REPO).as_posix() if resolved.is_relative_to(REPO) else str(path)


# What makes two runs' policies the same: a merged file holds only results trained alike.
MERGE_KEYS = ("process_config", "learner_config", "fem_fingerprint", "episodes", "seeds", "weights")


def merged(earlier: dict[str, Any], results: dict[str, Any]) -> dict[str, Any]:
    """`results` with the frictions of `earlier` it lacks (ValueError, naming the first difference, where
    the two were not trained alike). The wall and training times stay this run's; each friction keeps
    its own ``wall_s`` and ``ccx_solves``."""
    for key in MERGE_KEYS:
        if earlier.get(key) != json.loads(json.dumps(results[key])):  # as the file holds it
            raise ValueError(f"--merge: the file's {key} differs from this run's ({earlier.get(key)!r} "
                             f"against {results[key]!r})")
    out = dict(results)
    out["results"] = {**{k: v for k, v in earlier.get("results", {}).items() if k not in results["results"]},
                      **results["results"]}
    out["results"] = dict(sorted(out["results"].items()))
    out["frictions"] = sorted({*map(float, earlier.get("frictions", [])), *map(float, results["frictions"])})
    return out


def main(argv: Sequence[str] | None = None) -> int:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--weights", nargs="+", type=parse_weight_pair, default=list(WEIGHTS))
    parser.add_argument("--frictions", nargs="+", type=float, default=list(FRICTIONS))
    parser.add_argument("--seeds", type=int, default=1, help="learners per weight (seeds 100, 101, ...)")
    parser.add_argument("--episodes", type=int, default=1000, help="training episodes on the fast model")
    parser.add_argument("--process-config", default=str(REPO / "config" / "process.yaml"))
    parser.add_argument("--learner-config", default=str(REPO / "config" / "learner.yaml"),
                        help="learner YAML (LearnerConfig.from_yaml); its settings are written to the result")
    parser.add_argument("--fem-config", default=str(REPO / "data" / "fe" / "cax8_deck2" / "fem.yaml"))
    parser.add_argument("--fe-data", default=str(REPO / "data" / "fe" / "cax8_deck2"),
                        help="FE dataset whose runs give the best known and constant parts ('' = none)")
    parser.add_argument("--cache", default=None, help="FE result cache directory (default $MORL_FEM_CACHE)")
    parser.add_argument("--jobs", type=int, default=2, help="prefixes solved at once (one per core)")
    parser.add_argument("--out", default=str(RESULTS))
    parser.add_argument("--merge", action="store_true",
                        help="keep the other frictions of --out where it was trained the same way")
    args = parser.parse_args(argv)
    log = print

    try:
        process = ProcessConfig.from_yaml(args.process_config)
        learner_config = LearnerConfig.from_yaml(args.learner_config)
        fem_config = fem.FemConfig.for_process(process, fem.FemConfig.read_overrides(args.fem_config))
        data_dir = Path(args.fe_data) if args.fe_data else None
        for friction in args.frictions:
            known_fe_parts(data_dir, friction, fem_config)
            fem.validate_schedule([fem_config.process.pre_stage_bhf_kN], friction, fem_config)
        if fem.ccx_executable(fem_config) is None:
            raise fem.FemError(f"CalculiX '{fem_config.solver.executable}' not found (apt-get install calculix-ccx)")
        trained_as = {"process_config": shown_path(args.process_config), "learner_config": learner_config.to_dict(),
                      "fem_fingerprint": fem_config.fingerprint(), "episodes": args.episodes,
                      "seeds": list(range(100, 100 + args.seeds)), "weights": [list(w) for w in args.weights]}
        earlier = None
        if args.merge and Path(args.out).exists():
            try:
                earlier = json.loads(Path(args.out).read_text(encoding="utf-8"))
            except ValueError as exc:
                raise ValueError(f"--merge: {args.out} is not a result file ({exc})") from exc
        if earlier is not None:  # checked before the training, not after hours of solving
            merged(earlier, {**trained_as, "frictions": [], "results": {}})
    except (ValueError, fem.FemError, OSError) as exc:  # the config errors are ValueErrors
        print(f"bench_policy_in_fe: {exc}", file=sys.stderr)
        return 2
    simulator = fem.FemSimulator(fem_config, cache_dir=args.cache)
    pool = ThreadPoolExecutor(max_workers=args.jobs)

    def solve(friction: float) -> Callable[[list[list[int]]], None]:
        def prefetch(prefixes: list[list[int]]) -> None:
            list(pool.map(lambda a: simulator.simulate_actions(a, friction), prefixes))
        return prefetch

    seeds = trained_as["seeds"]
    weights = np.repeat(np.asarray(args.weights, dtype=float), args.seeds, axis=0)  # weight-major
    learner = BatchedMorlNfq(learner_config, len(weights), weights, seed=seeds * len(args.weights),
                             normalizer=StateNormalizer.from_process_config(process))
    start = time.perf_counter()
    log(f"training {len(weights)} learners {args.episodes} episodes on {args.process_config}")
    train_lockstep([Group("default", "beta_3_15", process, learner, weights)], args.episodes, seed=7, log=log)
    train_s = time.perf_counter() - start
    results: dict[str, Any] = {
        **trained_as, "fem_config": fem_config.to_dict(), "solver": fem.ccx_version(fem_config),
        "frictions": args.frictions, "train_s": train_s, "results": {}}
    for friction in args.frictions:
        t0, solves_before = time.perf_counter(), simulator.solves
        processes = [fem.FemProcess(process, fem_config, seed=1000 + j, cache_dir=args.cache)
                     for j in range(len(weights))]
        parts = press_in_loop(learner, processes, friction, solve(friction))
        known = fe_parts_table(known_fe_parts(data_dir, friction, fem_config))
        for a in range(7):  # every constant BHF in the FE, solved if the dataset lacks it
            if (a,) * 5 not in known:
                known[(a,) * 5] = simulator.simulate_actions([a] * 5, friction).rewards(fem_config)
        for j, schedule in enumerate(parts["schedules"]):
            known.setdefault(tuple(int(a) for a in schedule), parts["rewards"][j])
        per_weight = {}
        for w in args.weights:
            rows = [j for j, wj in enumerate(map(tuple, weights)) if wj == tuple(w)]
            h_of = {s: float(harmonic_mean(r, w)) for s, r in known.items()}
            constant = max(((a,) * 5 for a in range(7)), key=lambda s: h_of[s])
            best = max(h_of, key=lambda s: h_of[s])
            h = parts["h"][rows]
            per_weight[f"w_{w[0]:g}_{w[1]:g}"] = {
                "policy_fe_h": h.tolist(), "policy_schedules": parts["schedules"][rows].tolist(),
                "policy_failed": parts["failed"][rows].tolist(),
                "best_constant": list(constant), "best_constant_fe_h": h_of[constant],
                "best_known": list(best), "best_known_fe_h": h_of[best], "known_parts": len(known),
                "fraction_of_best_constant": (h / h_of[constant]).tolist() if h_of[constant] > 0 else None,
                "fraction_of_best_known": (h / h_of[best]).tolist() if h_of[best] > 0 else None,
                "at_least_best_constant": bool(np.all(h >= h_of[constant] - 1e-9))}
            entry = per_weight[f"w_{w[0]:g}_{w[1]:g}"]
            log(f"mu {friction:.3f} w {w}: policy {np.round(h, 3).tolist()} {entry['policy_schedules']}, best "
                f"constant {constant[0]} H {h_of[constant]:.3f}, best known {''.join(map(str, best))} H "
                f"{h_of[best]:.3f}")
        results["results"][f"mu_{friction:.3f}"] = {"weights": per_weight, "wall_s": time.perf_counter() - t0,
                                                     "ccx_solves": simulator.solves - solves_before
                                                     + sum(p.simulator.solves for p in processes)}
    pool.shutdown()
    results["wall_s"] = time.perf_counter() - start
    if earlier is not None:
        results = merged(earlier, results)
    out = Path(args.out)
    out.parent.mkdir(parents=True, exist_ok=True)
    out.write_text(json.dumps(with_machine(results), indent=1) + "\n", encoding="utf-8")
    log(f"wrote {out}")
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
