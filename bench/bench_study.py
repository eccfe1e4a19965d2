"""What the study costs on this machine.

1. fp32 matmul throughput (torch.mm, 1 thread and all threads) beside the batched L-BFGS training's
   achieved FLOP/s (stage-4 network, K = 32 learners, N = 1000 episodes), for the current fit and the
   autograd fit it replaced (bench/reference_lbfgs_autograd.py), measured side by side.
2. Throughput of K = 1, 8, 32, 128 learners fitted batched vs one by one (N = 100 and 1000), both fits.
3. One process with 2 torch threads vs 2 processes with 1 thread each (the study's two ways to use
   both cores).
4. A cost model of the full study (per-learner retrain time linear in |D|, acting cost per episode),
   checked against the measured quick preset, and the full paper study's extrapolated wall time.

Prints the figures and writes them to bench/results/study.json. ``--run-quick`` re-measures the quick
preset's wall time (minutes); otherwise the timing recorded by the last quick run is used.
"""
from __future__ import annotations

import argparse
import json
import os
import subprocess
import sys
import time
from pathlib import Path

import numpy as np
import torch

import morl_control.learning.nfq as nfq_module
from morl_control.learning.nfq import BatchedMorlNfq, LearnerConfig
from morl_control.learning.qfunction import FitResult, LbfgsSettings, NetworkSpec, fit_lbfgs_batched, init_parameters
from morl_control.study.experiment import StudyConfig
from sim_node.process import DeepDrawingProcess

ROOT = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(ROOT))
from bench.reference_lbfgs_autograd import fit_lbfgs_batched_autograd  # noqa: E402

FITS = {"new": fit_lbfgs_batched, "old": fit_lbfgs_batched_autograd}
OUT = ROOT / "bench" / "results" / "study.json"


def matmul_gflops(threads: int, size: int = 1024, repeats: int = 8) -> float:
    torch.set_num_threads(threads)
    a, b = torch.randn(size, size), torch.randn(size, size)
    torch.mm(a, b)
    best = min(_timed(lambda: torch.mm(a, b)) for _ in range(repeats))
    return 2 * size ** 3 / best / 1e9


def _timed(fn) -> float:
    start = time.perf_counter()
    fn()
    return time.perf_counter() - start


def fit_problem(spec: NetworkSpec, k: int, n: int, seed: int = 0):
    rng = np.random.default_rng(seed)
    x = torch.as_tensor(rng.uniform(0, 1, (k, n, spec.n_inputs)), dtype=torch.float32)
    y = torch.as_tensor(rng.uniform(0, 1, (k, n, spec.n_outputs)), dtype=torch.float32)
    mask = torch.ones(k, n)
    theta0 = init_parameters(spec, [np.random.default_rng([seed, j]) for j in range(k)])
    return theta0, x, y, mask


def fit_flops(spec: NetworkSpec, n: int, k: int, result: FitResult) -> float:
    """Executed FLOPs: forward 2 MAC per sample and loss evaluation, backward 4 MAC per gradient.

    The old fit evaluates loss and gradient of all K learners at every call; the new one counts
    its learner-level loss and gradient evaluations. Activations are not counted.
    """
    macs = sum(fi * fo for fi, fo in spec.layer_sizes)
    if result.learner_losses:
        return 2.0 * macs * n * (result.learner_losses + 2 * result.learner_gradients)
    return 6.0 * macs * n * k * result.evaluations


def training_throughput(spec: NetworkSpec, k: int = 32, n: int = 1000, max_iter: int = 30, repeats: int = 2) -> dict:
    """Both fits on the same problem, alternated (the machine is shared): best wall time, FLOP/s."""
    torch.set_num_threads(1)
    theta0, x, y, mask = fit_problem(spec, k, n)
    best = {name: np.inf for name in FITS}
    results = {}
    for _ in range(repeats):
        for name, fit in FITS.items():
            start = time.perf_counter()
            results[name] = fit(spec, theta0, x, y, mask, LbfgsSettings(max_iter=max_iter))
            best[name] = min(best[name], time.perf_counter() - start)
    out = {name: {"seconds": best[name], "gflops": fit_flops(spec, n, k, results[name]) / best[name] / 1e9,
                  "old_equivalent_gflops": fit_flops(spec, n, k, results["old"]) / best[name] / 1e9,
                  "evaluations": results[name].evaluations, "mean_loss": float(results[name].loss.mean())}
           for name in FITS}
    out["speedup"] = best["old"] / best["new"]
    return out


def batched_vs_one_by_one(spec: NetworkSpec, n: int, ks=(1, 8, 32, 128), max_iter: int = 20) -> list[dict]:
    torch.set_num_threads(1)
    settings = LbfgsSettings(max_iter=max_iter)
    rows = []
    for k in ks:
        theta0, x, y, mask = fit_problem(spec, k, n)
        row = {"K": k, "N": n}
        for name, fit in FITS.items():
            start = time.perf_counter()
            batched = fit(spec, theta0, x, y, mask, settings)
            t_batched = time.perf_counter() - start
            start = time.perf_counter()
            for j in range(k):
                fit(spec, theta0[j:j + 1], x[j:j + 1], y[j:j + 1], mask[j:j + 1], settings)
            t_single = time.perf_counter() - start
            row[name] = {"batched_s": t_batched, "one_by_one_s": t_single, "speedup": t_single / t_batched,
                         "learners_per_s_batched": k / t_batched,
                         "batched_gflops": fit_flops(spec, n, k, batched) / t_batched / 1e9}
        row["new_batched_vs_old_one_by_one"] = row["old"]["one_by_one_s"] / row["new"]["batched_s"]
        row["new_vs_old_batched"] = row["old"]["batched_s"] / row["new"]["batched_s"]
        rows.append(row)
    return rows


def _fit_in_process(threads: int) -> float:
    """One K = 32, N = 1000 fit (20 iterations) with ``threads`` torch threads; returns its wall time."""
    torch.set_num_threads(threads)
    spec = LearnerConfig().network_specs()[4]
    theta0, x, y, mask = fit_problem(spec, 32, 1000)
    start = time.perf_counter()
    fit_lbfgs_batched(spec, theta0, x, y, mask, LbfgsSettings(max_iter=20))
    return time.perf_counter() - start


def threads_vs_processes(repeats: int = 2) -> dict:
    """Fits per second: 1 process x 1 thread, 1 process x 2 threads, 2 processes x 1 thread at once."""
    import multiprocessing as mp

    one = min(_fit_in_process(1) for _ in range(repeats))
    two_threads = min(_fit_in_process(2) for _ in range(repeats))
    with mp.get_context("spawn").Pool(2) as pool:
        pool.map(_fit_in_process, [1, 1])  # start-up and imports outside the timing
        walls = []
        for _ in range(repeats):
            start = time.perf_counter()
            pool.map(_fit_in_process, [1, 1])
            walls.append(time.perf_counter() - start)
    torch.set_num_threads(1)
    return {"one_thread_s": one, "two_threads_s": two_threads, "two_processes_wall_s": min(walls),
            "fits_per_s": {"1 process x 1 thread": 1 / one, "1 process x 2 threads": 1 / two_threads,
                           "2 processes x 1 thread": 2 / min(walls)}}


def retrain_seconds(config: LearnerConfig, k: int, n: int, fit=None) -> float:
    """Wall time of one full retraining (5 stage networks, paper L-BFGS) of K learners with |D| = n.

    ``fit`` replaces the learner's L-BFGS fit (the old autograd one for a side-by-side figure).
    """
    learner = BatchedMorlNfq(config, k, (5.0, 5.0), seed=0)
    rng = np.random.default_rng(0)
    sim = DeepDrawingProcess(seed=0)
    obs = np.zeros((k, n, 6, 4))
    acts = rng.integers(0, 7, (k, n, 5))
    o = sim.reset(k * n)
    obs[:, :, 0] = o.reshape(k, n, 4)
    for t in range(5):
        o, r, _, _ = sim.step(acts[:, :, t].reshape(-1))
        obs[:, :, t + 1] = o.reshape(k, n, 4)
    for e in range(n):
        learner.record_episodes(obs[:, e], acts[:, e], r.reshape(k, n, 2)[:, e])
    torch.set_num_threads(1)
    original = nfq_module.fit_lbfgs_batched
    nfq_module.fit_lbfgs_batched = fit or original
    try:
        return _timed(learner.retrain)
    finally:
        nfq_module.fit_lbfgs_batched = original


def act_seconds_per_episode(k: int, episodes: int = 20) -> float:
    """Acting + simulator + recording cost of one lockstep episode of K learners (untrained models)."""
    learner = BatchedMorlNfq(LearnerConfig(retrain_every=10 ** 6), k, (5.0, 5.0), seed=0)
    sim = DeepDrawingProcess(seed=0)
    start = time.perf_counter()
    for _ in range(episodes):
        obs = sim.reset(k)
        rows, actions = [obs], []
        for t in range(5):
            d = learner.act(t, obs)
            obs, r, _, _ = sim.step(d.actions)
            rows.append(obs)
            actions.append(d.actions)
        learner.record_episodes(np.stack(rows, 1), np.stack(actions, 1), r)
    return (time.perf_counter() - start) / episodes


def study_cost(config: StudyConfig, fit_costs: dict[str, tuple[float, float]], act_s: dict[int, float],
               cores: int) -> dict:
    """Predicted wall time: sum over variants of acting and retraining, spread over ``cores`` workers.

    Per learner and retraining: ``per_retrain_s + per_sample_s * |D|`` with the constants measured for
    the variant's kind (``fit_costs["scalar_grid"]`` for the weight-conditioned variant, whose D is
    relabelled over the weight grid, else ``fit_costs["plain"]``), measured in learner batches as large
    as the study's fit groups, so it scales linearly with the number of experiments.
    """
    per_variant = {}
    for v in config.variants:
        lc = config.learner_config(v)
        per_retrain_s, per_sample_s = fit_costs["scalar_grid" if lc.variant == "weight_conditioned" else "plain"]
        tasks, n_ep, j = config.tasks_for(v), config.episodes_per_task, lc.retrain_every
        if v.is_baseline:
            sizes = [j * m for _ in range(tasks) for m in range(1, n_ep // j + 1)]
        else:
            sizes = [j * m for m in range(1, tasks * n_ep // j + 1)]
        retrain = config.experiments * sum(per_retrain_s + per_sample_s * s for s in sizes)
        k = min(config.batch_size, config.experiments)
        batches = -(-config.experiments // k)
        act = batches * tasks * n_ep * np.interp(k, sorted(act_s), [act_s[x] for x in sorted(act_s)])
        per_variant[v.name] = {"retrain_s": retrain, "act_s": act, "total_s": retrain + act, "units": batches}
    total = sum(x["total_s"] for x in per_variant.values())
    return {"per_variant": per_variant, "cpu_s": total, "wall_s_predicted": total / cores, "cores": cores,
            "wall_s_scheduled": scheduled_wall(config, per_variant, cores)}


def scheduled_wall(config: StudyConfig, per_variant: dict, workers: int) -> float:
    """Makespan of the study's units (variant order, ``batch_size`` experiments each) taken first come,
    first served by ``workers`` processes, as ``study._run_processes`` does; acting cost per unit is
    taken proportional to its experiments (batching gains on acting are ignored here)."""
    free_at = [0.0] * max(1, workers)
    for v in config.variants:
        cost = per_variant[v.name]
        for _ in range(cost["units"]):
            slot = free_at.index(min(free_at))
            free_at[slot] += cost["total_s"] / cost["units"]
    return max(free_at)


def slice_check(full: StudyConfig, fit_costs: dict[str, tuple[float, float]], act_s: dict[int, float]) -> dict:
    """The cost model against real study units: one task (1000 episodes, |D| up to 1000) of the paper
    config, off-policy with K = 16 and weight-conditioned with K = 2 experiments; includes the
    simulator, greedy evaluations and record writing that the model leaves out."""
    import tempfile

    from morl_control.study.experiment import run_unit

    one_task = full.replace(tasks_per_sequence=1)
    out = {}
    for name, k in (("off_policy", 16), ("conditioned", 2)):
        if name not in {v.name for v in one_task.variants}:
            continue
        single = one_task.replace(experiments=k, batch_size=k)
        model = study_cost(single.replace(variants={name: single.to_dict()["variants"][name]}), fit_costs, act_s, 1)
        with tempfile.TemporaryDirectory() as run_dir:
            start = time.perf_counter()
            run_unit(single.to_dict(), name, list(range(k)), run_dir)
            measured = time.perf_counter() - start
        torch.set_num_threads(1)
        out[name] = {"K": k, "measured_s": measured, "model_s": model["cpu_s"], "ratio": measured / model["cpu_s"]}
        print(f"one-task slice of the paper study, {name}, K={k}: measured {measured:.1f} s, "
              f"model {model['cpu_s']:.1f} s (x{measured / model['cpu_s']:.2f})")
    return out


def main() -> int:
    parser = argparse.ArgumentParser()
    parser.add_argument("--run-quick", action="store_true", help="re-measure the quick preset (minutes)")
    args = parser.parse_args()
    cores = os.cpu_count() or 1
    results: dict = {"cpu_count": cores, "torch": torch.__version__}

    results["matmul_gflops_1_thread"] = matmul_gflops(1)
    results["matmul_gflops_all_threads"] = matmul_gflops(cores)
    print(f"fp32 matmul (1024^2): {results['matmul_gflops_1_thread']:.1f} GFLOP/s on 1 thread, "
          f"{results['matmul_gflops_all_threads']:.1f} GFLOP/s on {cores} threads")

    spec = LearnerConfig().network_specs()[4]  # 5 -> 50 -> 50 -> 2, the largest stage network
    training = training_throughput(spec)
    results["training_K32_N1000"] = training
    results["training_gflops_K32_N1000"] = training["new"]["gflops"]
    results["training_fraction_of_matmul_1_thread"] = training["new"]["gflops"] / results["matmul_gflops_1_thread"]
    for name in FITS:
        print(f"{name} batched L-BFGS (K=32, N=1000, stage-4 net, 1 thread, 30 it.): "
              f"{training[name]['seconds']:.3f} s, "
              f"{training[name]['gflops']:.1f} GFLOP/s executed = "
              f"{100 * training[name]['gflops'] / results['matmul_gflops_1_thread']:.0f} % of 1-thread matmul "
              f"({training[name]['old_equivalent_gflops']:.1f} GFLOP/s counted as the old fit's work)")
    print(f"new vs old fit, same problem: {training['speedup']:.2f}x")

    results["batched_vs_one_by_one"] = []
    for n in (100, 1000):
        for row in batched_vs_one_by_one(spec, n):
            results["batched_vs_one_by_one"].append(row)
            print(f"K={row['K']:4d} N={n:5d}: " + "; ".join(
                f"{name} batched {row[name]['batched_s']:6.3f} s, one by one {row[name]['one_by_one_s']:6.3f} s, "
                f"{row[name]['speedup']:5.2f}x" for name in FITS)
                + f"; new batched vs old one by one {row['new_batched_vs_old_one_by_one']:5.1f}x")

    results["threads_vs_processes"] = tvp = threads_vs_processes()
    print("fits per second (K=32, N=1000, 20 it.): "
          + ", ".join(f"{mode}: {v:.2f}" for mode, v in tvp["fits_per_s"].items()))

    paper = LearnerConfig()
    conditioned = LearnerConfig(variant="weight_conditioned")
    fit_costs, per_learner = {}, {}
    # K = 16 plain learners (|D| = 1000: one fit group of 16, as in the study's K = 100 batches);
    # K = 2 weight-conditioned ones (9 x |D| samples each: groups of one or two learners either way)
    for kind, config, k in (("plain", paper, 16), ("scalar_grid", conditioned, 2)):
        t250, t1000 = retrain_seconds(config, k, 250) / k, retrain_seconds(config, k, 1000) / k
        per_sample = (t1000 - t250) / 750
        fit_costs[kind] = (max(t250 - per_sample * 250, 0.0), per_sample)
        per_learner[kind] = {"K": k, "retrain_s_per_learner_N250": t250, "retrain_s_per_learner_N1000": t1000,
                             "per_retrain_s": fit_costs[kind][0], "per_sample_s": per_sample}
    t1000_old = retrain_seconds(paper, 16, 1000, fit=fit_lbfgs_batched_autograd) / 16
    per_learner["plain"]["retrain_s_per_learner_N1000_old_fit"] = t1000_old
    act = {kk: act_seconds_per_episode(kk) for kk in (1, 8, 100)}
    results["cost_model"] = {**per_learner, "act_s_per_lockstep_episode": act}
    plain = per_learner["plain"]
    print(f"retrain (paper L-BFGS, 5 stages, K=16) per learner: "
          f"{plain['retrain_s_per_learner_N250']:.3f} s at |D|=250, "
          f"{plain['retrain_s_per_learner_N1000']:.3f} s at |D|=1000 (old fit {t1000_old:.3f} s, "
          f"{t1000_old / plain['retrain_s_per_learner_N1000']:.1f}x); weight-conditioned (K=2): "
          f"{per_learner['scalar_grid']['retrain_s_per_learner_N250']:.3f} / "
          f"{per_learner['scalar_grid']['retrain_s_per_learner_N1000']:.3f} s; acting per lockstep episode: "
          + ", ".join(f"K={kk}: {v * 1e3:.1f} ms" for kk, v in act.items()))

    quick = StudyConfig.from_yaml(ROOT / "config" / "study_quick.yaml")
    full = StudyConfig.from_yaml(ROOT / "config" / "study_paper.yaml")
    quick_model = study_cost(quick, fit_costs, act, min(quick.workers, cores))
    full_model = study_cost(full, fit_costs, act, min(full.workers, cores))
    measured = None
    if args.run_quick:
        run_dir = ROOT / "out" / "bench_quick"
        subprocess.run(["rm", "-rf", str(run_dir)], check=True)
        start = time.perf_counter()
        subprocess.run([sys.executable, "-m", "morl_control.study.experiment",
                        str(ROOT / "config" / "study_quick.yaml"), "--run-dir", str(run_dir), "--no-progress"],
                       check=True)
        measured = time.perf_counter() - start
    else:
        timing = ROOT / "results" / "quick" / "timing.json"
        if timing.exists():
            measured = json.loads(timing.read_text())["wall_s"]
    results["full_study_by_batch_size"] = {
        str(b): study_cost(full.replace(batch_size=b), fit_costs, act,
                           min(full.workers, cores))["wall_s_scheduled"] / 3600
        for b in (100, 50, 20)}
    print("full paper study, units scheduled on the workers, by batch_size: "
          + ", ".join(f"{b}: {h:.1f} h" for b, h in results["full_study_by_batch_size"].items()))
    results["quick_preset"] = {"wall_s_measured": measured, "model": quick_model}
    results["paper_slice_check"] = checks = slice_check(full, fit_costs, act)
    if checks:  # the model against real paper-config units; scale the full prediction by their mean ratio
        slice_ratio = float(np.mean([c["ratio"] for c in checks.values()]))
        results["full_study_slice_calibrated_h"] = full_model["wall_s_scheduled"] * slice_ratio / 3600
        results["full_study_slice_calibrated_balanced_h"] = full_model["wall_s_predicted"] * slice_ratio / 3600
    results["full_study"] = {"model": full_model, "wall_h_predicted": full_model["wall_s_predicted"] / 3600,
                             "cpu_h": full_model["cpu_s"] / 3600,
                             "experiments": full.experiments * len(full.variants)}
    if measured:  # the model (random-action data) against a real run: scale by the quick preset's ratio
        ratio = measured / quick_model["wall_s_predicted"]
        results["full_study"]["calibration_ratio"] = ratio
        results["full_study"]["wall_h_calibrated"] = results["full_study"]["wall_h_predicted"] * ratio
    print(f"quick preset: measured {measured if measured is None else f'{measured:.0f} s'}, "
          f"model {quick_model['wall_s_predicted']:.0f} s on {quick_model['cores']} workers")
    print(f"full paper study ({full.experiments} x {len(full.variants)} variants): predicted "
          f"{full_model['wall_s_predicted'] / 3600:.1f} h on {full_model['cores']} workers if perfectly balanced, "
          f"{full_model['wall_s_scheduled'] / 3600:.1f} h with its batch_size {full.batch_size} units "
          f"({full_model['cpu_s'] / 3600:.1f} CPU-hours); per variant: "
          + ", ".join(f"{name} {v['total_s'] / 3600:.1f} h" for name, v in full_model["per_variant"].items()))
    if measured:
        print(f"full paper study calibrated by the quick preset (x{results['full_study']['calibration_ratio']:.2f}): "
              f"{results['full_study']['wall_h_calibrated']:.1f} h on {full_model['cores']} workers")
    if checks:
        print(f"full paper study calibrated by the one-task slices (x{slice_ratio:.2f}): "
              f"{results['full_study_slice_calibrated_h']:.1f} h with batch_size {full.batch_size} units, "
              f"{results['full_study_slice_calibrated_balanced_h']:.1f} h if balanced")
    OUT.parent.mkdir(parents=True, exist_ok=True)
    OUT.write_text(json.dumps(results, indent=1))
    print(f"wrote {OUT}")
    return 0


if __name__ == "__main__":
    sys.exit(main())
