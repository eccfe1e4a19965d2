"""FE dataset production and validation of the fast model (`sim_node.process`) against it.

`morl-fe-dataset`: runs the planned CalculiX runs one at a time (resumable; every finished run is
appended to `runs.jsonl` and `runs.csv` at once, so an interrupted job loses nothing recorded).
`morl-fe-validate`: compares the fast model with the FE runs (per observable and reward term: mean and
max absolute and relative error, trend agreement), overlays the Pareto fronts at mu = 0.028, checks mesh
convergence, and with `--calibrate` fits the fast model's `calibration` coefficients and writes them
to a process config YAML.
"""
from __future__ import annotations

import argparse
import csv
import json
import math
import os
import re
import sys
import time
from collections.abc import Sequence
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import numpy as np

from morl_interfaces.processes import exit_with_parent
from sim_node import fem

FRICTION_LEVELS = (0.014, 0.028, 0.056)
PARETO_FRICTION = 0.028
# Twice the default CAX8 40 x 3 density in both directions (a CAX8 120 x 7 run would cost hours).
MESH_CHECK = {"radial_elements": 80, "thickness_elements": 5}
MESH_CHECK_ACTIONS = (3, 3, 3, 3, 3)


@dataclass(frozen=True)
class PlannedRun:
    """One FE run of the dataset: an id, its kind, the action schedule, friction and mesh overrides."""

    run_id: str
    kind: str  # constant | random | mesh_check | optimum | rival | one_stage | policy
    actions: tuple[int, ...]
    friction: float
    mesh: tuple[tuple[str, int], ...] = ()


def plan_runs(n_random: int = 39, seed: int = 0) -> list[PlannedRun]:
    """The dataset plan, most informative first: constant schedules at mu = 0.028, the mesh check,
    constants at the other frictions, then seeded random schedules cycling through the frictions."""
    runs = [PlannedRun(f"const{a}_mu{PARETO_FRICTION:.3f}", "constant", (a,) * 5, PARETO_FRICTION) for a in range(7)]
    runs.append(PlannedRun("meshcheck_fine_const3_mu0.028", "mesh_check", MESH_CHECK_ACTIONS, PARETO_FRICTION,
                           tuple(sorted(MESH_CHECK.items()))))
    for mu in FRICTION_LEVELS:
        if mu != PARETO_FRICTION:
            runs += [PlannedRun(f"const{a}_mu{mu:.3f}", "constant", (a,) * 5, mu) for a in range(7)]
    rng = np.random.default_rng(seed)
    schedules = rng.integers(0, 7, size=(n_random, 5))
    for k, schedule in enumerate(schedules):
        mu = FRICTION_LEVELS[k % len(FRICTION_LEVELS)]
        runs.append(PlannedRun(f"random{k:03d}_mu{mu:.3f}", "random", tuple(int(a) for a in schedule), mu))
    return runs


# The decision plan: frictions across the training distribution's bulk, where the ranking of schedules
# is compared, and beyond it, where parts are expected to fail; the weights the study and benches use.
DECISION_FRICTIONS = (0.014, 0.028, 0.042, 0.056)
FAILURE_FRICTIONS = (0.07, 0.084, 0.098, 0.112)
DECISION_WEIGHTS = ((5.0, 5.0), (2.0, 8.0), (8.0, 2.0))
LIGHT_START_MAX_LEVEL = 2  # 60 kN: the light stages 1-2 of the decision plan's light_start runs
# The runs any calibration may fit. The others (a planning model's choices) are held out to judge the
# model that planned them; a later fit may take them in (--fit-kinds) and is judged by its own choices.
FIT_KINDS = ("constant", "random", "mesh_check")
FITTED_RUNS_HEADER = "# Fitted runs:"


def fitted_runs_of(path: str | Path) -> list[str] | None:
    """The run ids a calibrated config written by `validate` was fitted to (its header), or None."""
    for line in Path(path).read_text(encoding="utf-8").splitlines():
        if not line.startswith("#"):
            break
        if line.startswith(FITTED_RUNS_HEADER):
            return line[len(FITTED_RUNS_HEADER):].split()
    return None


def plan_decision_runs(process_config=None) -> list[PlannedRun]:
    """FE runs that test the fast model's decisions, most informative first (no duplicate schedule and
    friction; a schedule keeps the first role it is planned for):

    1. the constant schedules at mu = 0.028 and 0.056;
    2. per weight and friction in DECISION_FRICTIONS, the optimum of `process_config`'s model;
    3. the constants at the other decision frictions;
    4. per weight and friction, the model's best rival that differs from the optimum in two or more
       stages, the optimum's one-stage variants (one level up or down) the model ranks best and worst,
       and its best schedule that holds light (LIGHT_START_MAX_LEVEL or less) in stages 1-2, where a
       learned policy chooses before the observations carry the friction;
    5. beyond the bulk (FAILURE_FRICTIONS): three constants each, alternating low and high levels, and
       the model's optimum per weight at 0.084, where failure is expected.
    """
    from sim_node.process import ProcessConfig, simulate_schedules
    from sim_node.solution_space import all_schedules, harmonic_mean

    cfg = process_config or ProcessConfig()
    schedules = all_schedules()
    tiers: list[list[PlannedRun]] = [[] for _ in range(5)]

    def constants(mu: float, levels=range(7)) -> list[PlannedRun]:
        return [PlannedRun(f"const{a}_mu{mu:.3f}", "constant", (a,) * 5, mu) for a in levels]

    def chosen(kind: str, index: int, mu: float) -> PlannedRun:
        actions = tuple(int(a) for a in schedules[index])
        return PlannedRun(f"{kind}_{''.join(map(str, actions))}_mu{mu:.3f}", kind, actions, mu)

    tiers[0] = constants(0.028) + constants(0.056)
    tiers[2] = constants(0.014) + constants(0.042)
    digits = np.array([7 ** (4 - k) for k in range(5)])
    for mu in DECISION_FRICTIONS + (0.084,):
        rewards = simulate_schedules(schedules, mu, cfg)["rewards"]
        for w in DECISION_WEIGHTS:
            h = harmonic_mean(rewards, w)
            order = np.argsort(-h, kind="stable")
            best = int(order[0])
            if mu not in DECISION_FRICTIONS:
                tiers[4].append(chosen("optimum", best, mu))
                continue
            tiers[1].append(chosen("optimum", best, mu))
            differs = (schedules[order] != schedules[best]).sum(axis=1)
            tiers[3].append(chosen("rival", int(order[np.argmax(differs >= 2)]), mu))
            variants = []
            for stage in range(5):
                for step in (-1, 1):
                    level = schedules[best, stage] + step
                    if 0 <= level < 7:
                        variants.append(best + step * int(digits[stage]))
            variants.sort(key=lambda i: -h[i])
            tiers[3] += [chosen("one_stage", variants[0], mu), chosen("one_stage", variants[-1], mu)]
            light = (schedules[order, :2] <= LIGHT_START_MAX_LEVEL).all(axis=1)
            tiers[3].append(chosen("light_start", int(order[np.argmax(light)]), mu))
    for k, mu in enumerate(FAILURE_FRICTIONS):
        tiers[4].append(constants(mu, (2, 4, 6) if k % 2 == 0 else (1, 3, 5)))  # type: ignore[arg-type]
    plan, seen = [], set()
    for tier in tiers:
        for run in (r for item in tier for r in (item if isinstance(item, list) else [item])):
            key = (run.actions, round(run.friction, 6))
            if key not in seen:
                seen.add(key)
                plan.append(run)
    return plan


def plan_policy_runs(results: Sequence[str | Path], rows: Sequence[dict[str, Any]] = ()) -> list[PlannedRun]:
    """The parts learned policies pressed in the FE (`bench/bench_policy_in_fe.py` result files), as runs
    of kind "policy": schedules a learner chose from the fast model, so they test its ranking where the
    controller acts, and cost nothing through the FE cache that bench filled. Schedules the dataset
    (`rows`) or an earlier file holds at the same friction are left out."""
    seen = {(tuple(int(r[f"action_{k}"]) for k in range(5)), round(float(r["friction"]), 6)) for r in rows}
    plan = []
    for path in results:
        try:
            data = json.loads(Path(path).read_text(encoding="utf-8"))
            parts = [(float(mu), schedule) for mu, at in zip(data["frictions"], data["results"].values(), strict=True)
                     for weight in at["weights"].values() for schedule in weight["policy_schedules"]]
        except (OSError, ValueError, KeyError, TypeError, AttributeError) as exc:
            raise ValueError(f"--policy-results {path}: not a bench_policy_in_fe result ({exc})") from None
        for mu, schedule in parts:
            actions = tuple(int(a) for a in schedule)
            if len(actions) != 5 or not all(0 <= a < 7 for a in actions):
                raise ValueError(f"--policy-results {path}: schedule {schedule} is not 5 actions in 0..6")
            key = (actions, round(mu, 6))
            if key not in seen:
                seen.add(key)
                plan.append(PlannedRun(f"policy_{''.join(map(str, actions))}_mu{mu:.3f}", "policy", actions, mu))
    return plan


CSV_FIELDS = (["run_id", "kind", "friction"] + [f"action_{k}" for k in range(5)]
              + [f"{name}_{k}" for name in ("punch_force_N", "blank_infeed_mm", "bh_offset_mm") for k in range(1, 6)]
              + ["rim_draw_in_mm", "min_thickness_mm", "reward_infeed", "reward_thickness", "failed", "message",
                 "radial_elements", "thickness_elements", "wall_s", "increments", "max_punch_penetration_mm",
                 "solver_note"])


def _row(run: PlannedRun, result: fem.FemResult, config: fem.FemConfig) -> dict[str, Any]:
    rewards = result.rewards(config)
    row: dict[str, Any] = {"run_id": run.run_id, "kind": run.kind, "friction": run.friction}
    row.update({f"action_{k}": a for k, a in enumerate(run.actions)})
    for f, name in enumerate(("punch_force_N", "blank_infeed_mm", "bh_offset_mm")):
        for k in range(1, 6):
            row[f"{name}_{k}"] = float(result.observations[k, f])
    row.update(rim_draw_in_mm=result.rim_draw_in_mm, min_thickness_mm=result.min_thickness_mm,
               reward_infeed=float(rewards[0]), reward_thickness=float(rewards[1]), failed=result.failed,
               message=result.message, radial_elements=config.mesh.radial_elements,
               thickness_elements=config.mesh.thickness_elements, wall_s=round(result.wall_s, 1),
               increments=result.increments, max_punch_penetration_mm=result.max_punch_penetration_mm,
               solver_note=result.solver_note)
    return row


def load_runs(data_dir: str | Path) -> list[dict[str, Any]]:
    """Rows of `runs.jsonl`; a torn last line (interrupted write) is skipped, other damage is an error."""
    path = Path(data_dir) / "runs.jsonl"
    if not path.exists():
        return []
    lines = path.read_text(encoding="utf-8").splitlines()
    rows = []
    for k, line in enumerate(lines):
        if not line.strip():
            continue
        try:
            rows.append(json.loads(line))
        except json.JSONDecodeError as exc:
            if k == len(lines) - 1:
                break
            raise fem.FemError(f"{path}: line {k + 1} is not valid JSON ({exc.msg})") from exc
    return rows


def rescored(rows: Sequence[dict[str, Any]], config: fem.FemConfig) -> list[dict[str, Any]]:
    """Rows with their reward columns recomputed from the measured draw-in and thickness by the one
    reward function (`sim_node.process.terminal_rewards`); the geometry measures are the record."""
    out = []
    for row in rows:
        rewards = fem.reward_vector(float(row["rim_draw_in_mm"]), float(row["min_thickness_mm"]), bool(row["failed"]),
                                    config)
        out.append({**row, "reward_infeed": float(rewards[0]), "reward_thickness": float(rewards[1])})
    return out


def dataset_config(data_dir: str | Path) -> fem.FemConfig:
    """The FE config a dataset was produced with (its meta.json)."""
    path = Path(data_dir) / "meta.json"
    try:
        return fem.FemConfig.from_dict(json.loads(path.read_text(encoding="utf-8"))["config"])
    except (OSError, ValueError, KeyError, TypeError) as exc:
        raise fem.FemError(f"{path}: cannot read the dataset's FE config ({exc!r})") from exc


def _write_jsonl(data_dir: Path, rows: Sequence[dict[str, Any]]) -> None:
    tmp = data_dir / ".runs.jsonl.tmp"
    tmp.write_text("".join(json.dumps(row) + "\n" for row in rows), encoding="utf-8")
    tmp.replace(data_dir / "runs.jsonl")


def _write_csv(data_dir: Path, rows: Sequence[dict[str, Any]]) -> None:
    tmp = data_dir / ".runs.csv.tmp"
    with tmp.open("w", newline="", encoding="utf-8") as stream:
        writer = csv.DictWriter(stream, fieldnames=CSV_FIELDS)
        writer.writeheader()
        writer.writerows(rows)
    tmp.replace(data_dir / "runs.csv")


def _refuse_mixed_configs(out: Path, rows: Sequence[dict[str, Any]], config: fem.FemConfig) -> None:
    """A dataset holds one FE config: continuing one recorded under another config is refused."""
    meta_path = out / "meta.json"
    if not rows or not meta_path.exists():
        return
    try:
        recorded = json.loads(meta_path.read_text(encoding="utf-8")).get("fingerprint")
    except (OSError, ValueError) as exc:
        raise fem.FemError(f"{meta_path} is unreadable ({exc}); it records the config of the "
                           f"{len(rows)} runs there") from exc
    if recorded != config.fingerprint():
        raise fem.FemError(f"{out} holds {len(rows)} runs of FE config {recorded}, not of the given config "
                           f"{config.fingerprint()}: choose another --out (or the config in {meta_path})")


def _run_config(base: fem.FemConfig, run: PlannedRun) -> fem.FemConfig:
    return fem.FemConfig.from_dict({**base.to_dict(), "mesh": {**base.to_dict()["mesh"], **dict(run.mesh)}})


def _solve_planned(run: PlannedRun, base: dict[str, Any], cache_dir: str | Path | None) -> dict[str, Any]:
    """One planned run in a worker process; returns the result as a dict (picklable, cheap)."""
    simulator = fem.FemSimulator(_run_config(fem.FemConfig.from_dict(base), run), cache_dir=cache_dir)
    return simulator.simulate_actions(list(run.actions), run.friction).to_dict()


def _part_key(friction: float, actions: Sequence[int], radial: int, thickness: int) -> tuple:
    return round(float(friction), 6), tuple(int(a) for a in actions), int(radial), int(thickness)


def _plans_so_far(meta_path: Path, plan: dict[str, Any]) -> dict[str, list[dict[str, Any]]]:
    """Every plan the dataset's runs come from, by name (the reference plan has none): per name the
    distinct plans in the order they were first used, `plan` (this invocation's) included; `meta.json`'s
    `plan` is the latest alone."""
    try:
        previous = json.loads(meta_path.read_text(encoding="utf-8"))
    except (OSError, ValueError):
        previous = {}
    plans: dict[str, list[dict[str, Any]]] = {}
    for name, entries in (previous.get("plans") or {}).items():
        plans[name] = [e for e in (entries if isinstance(entries, list) else [entries]) if isinstance(e, dict)]
    for entry in (previous.get("plan"), plan):
        if isinstance(entry, dict):
            same_name = plans.setdefault(str(entry.get("name", "reference")), [])
            if entry not in same_name:
                same_name.append(entry)
    return plans


def produce_dataset(out: str | Path, limit: int | None = None, n_random: int = 39, seed: int = 0,
                    cache_dir: str | Path | None = None, config: fem.FemConfig | None = None,
                    log=print, jobs: int = 1, only: str | None = None, plan: Sequence[PlannedRun] | None = None,
                    plan_info: dict[str, Any] | None = None) -> list[dict[str, Any]]:
    """Run the planned FE runs not yet in `out/runs.jsonl` (at most `limit`), recording each at once. A
    run is there under its id, or as the same part (schedule, friction and mesh) under another plan's id.

    The plan is `plan` (described in meta.json by `plan_info`), else the reference plan `plan_runs`.

    `only` (a regular expression) keeps the planned runs whose id it matches: a subset of the plan, e.g.
    a few runs repeated under another FE config. With `jobs` > 1 that many runs solve at once in worker
    processes (ccx is single-threaded here, so one job per core); this process alone writes the
    dataset, in the order the runs finish.
    """
    if jobs < 1:
        raise ValueError(f"jobs must be >= 1, got {jobs}")
    try:
        selected = re.compile(only) if only else None
    except re.error as exc:
        raise ValueError(f"only is not a regular expression: {only!r} ({exc})") from None
    out = Path(out)
    out.mkdir(parents=True, exist_ok=True)
    base = config or fem.FemConfig()
    meta = {"solver": fem.ccx_version(base), "config": base.to_dict(), "fingerprint": base.fingerprint(),
            "mesh_check": MESH_CHECK,
            "plan": plan_info if plan is not None else {"n_random": n_random, "seed": seed,
                                                       "frictions": FRICTION_LEVELS}}
    if only:
        meta["plan"]["only"] = only
    rows = load_runs(out)
    _refuse_mixed_configs(out, rows, base)
    if rows and (updated := rescored(rows, base)) != rows:  # rows scored by an older reward definition
        rows = updated
        _write_jsonl(out, rows)
        _write_csv(out, rows)
    meta["plans"] = _plans_so_far(out / "meta.json", meta["plan"])
    (out / "meta.json").write_text(json.dumps(meta, indent=1) + "\n", encoding="utf-8")
    done = {row["run_id"] for row in rows}
    solved = {_part_key(row["friction"], [row[f"action_{k}"] for k in range(5)], row["radial_elements"],
                        row["thickness_elements"]) for row in rows}

    def held(run: PlannedRun) -> bool:  # the same part under another id (another plan's role for it)
        mesh = _run_config(base, run).mesh
        return _part_key(run.friction, run.actions, mesh.radial_elements, mesh.thickness_elements) in solved

    todo = [run for run in (plan_runs(n_random, seed) if plan is None else plan)
            if run.run_id not in done and not held(run)
            and (selected is None or selected.search(run.run_id))][:limit]
    start = time.monotonic()

    def record(k: int, run: PlannedRun, result: fem.FemResult) -> None:
        if result.transient:  # not a result of the model: left for the next resume
            log(f"[{k + 1}/{len(todo)}] {run.run_id}: not recorded, {result.message}; a rerun retries it")
            return
        row = _row(run, result, _run_config(base, run))
        with (out / "runs.jsonl").open("a", encoding="utf-8") as stream:
            stream.write(json.dumps(row) + "\n")
        rows.append(row)
        _write_csv(out, rows)
        log(f"[{k + 1}/{len(todo)}] {run.run_id}: {'FAILED ' + result.message if result.failed else 'ok'} "
            f"draw-in {result.rim_draw_in_mm:.3f} mm, t_min {result.min_thickness_mm:.3f} mm, "
            f"F5 {result.observations[-1, 0] / 1e3:.1f} kN, punch penetration "
            f"{result.max_punch_penetration_mm:.4f} mm (solver {result.wall_s:.0f} s, "
            f"{time.monotonic() - start:.0f} s elapsed)")

    if jobs == 1:
        for k, run in enumerate(todo):
            record(k, run, fem.FemResult.from_dict(_solve_planned(run, base.to_dict(), cache_dir)))
        return rows
    import multiprocessing
    from concurrent.futures import ProcessPoolExecutor, as_completed
    with ProcessPoolExecutor(max_workers=jobs, mp_context=multiprocessing.get_context("spawn"),
                             initializer=exit_with_parent, initargs=(os.getpid(),)) as pool:
        futures = {pool.submit(_solve_planned, run, base.to_dict(), cache_dir): run for run in todo}
        try:
            for k, future in enumerate(as_completed(futures)):
                record(k, futures[future], fem.FemResult.from_dict(future.result()))
        except BaseException:
            for future in futures:
                future.cancel()
            raise
    return rows


def main_dataset(argv: Sequence[str] | None = None) -> int:
    """CLI `morl-fe-dataset`: produce (or continue) the committed FE dataset."""
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--out", default="data/fe", help="dataset directory (default data/fe)")
    parser.add_argument("--limit", type=int, default=None, help="run at most this many new runs")
    parser.add_argument("--random", type=int, default=39, help="number of random schedules in the plan")
    parser.add_argument("--seed", type=int, default=0, help="seed of the random schedules")
    parser.add_argument("--cache", default=None, help="FE result cache directory (default $MORL_FEM_CACHE)")
    parser.add_argument("--config", default=None, help="FE config YAML (sections of sim_node.fem.FemConfig)")
    parser.add_argument("--jobs", type=int, default=1, help="runs solved at once (one per core; default 1)")
    parser.add_argument("--only", default=None,
                        help="regular expression: solve only the planned runs whose id matches")
    parser.add_argument("--plan", choices=("reference", "decisions", "policy"), default="reference",
                        help="reference: constants, mesh check and random schedules (plan_runs); decisions: the "
                             "runs that test a fast model's choices (plan_decision_runs); policy: the parts of "
                             "--policy-results (plan_policy_runs)")
    parser.add_argument("--policy-results", nargs="+", default=[], metavar="JSON",
                        help="--plan policy: bench_policy_in_fe result files whose parts become runs")
    parser.add_argument("--plan-process", default=None,
                        help="process config of the fast model whose choices --plan decisions tests "
                             "(default: the default model, config/process.yaml)")
    args = parser.parse_args(argv)
    try:
        config = fem.FemConfig.from_yaml(args.config) if args.config else fem.FemConfig()
        plan, plan_info = None, None
        if args.plan == "decisions":
            from sim_node.process import ConfigError, ProcessConfig

            try:
                planner = ProcessConfig.from_yaml(args.plan_process) if args.plan_process else ProcessConfig()
            except ConfigError as exc:
                raise ValueError(f"--plan-process: {exc}") from None
            plan = plan_decision_runs(planner)
            plan_info = {"name": "decisions", "process_config": args.plan_process or "default",
                         "calibration": planner.to_dict()["calibration"], "weights": DECISION_WEIGHTS,
                         "frictions": DECISION_FRICTIONS, "failure_frictions": FAILURE_FRICTIONS,
                         "fit_kinds": FIT_KINDS}
        if args.plan == "policy":
            if not args.policy_results:
                raise ValueError("--plan policy needs --policy-results (bench_policy_in_fe result files)")
            plan = plan_policy_runs(args.policy_results, load_runs(args.out))
            plan_info = {"name": "policy", "policy_results": [Path(p).name for p in args.policy_results]}
        elif args.policy_results:
            raise ValueError("--policy-results is read by --plan policy only")
        produce_dataset(args.out, args.limit, args.random, args.seed, args.cache, config, jobs=args.jobs,
                        only=args.only, plan=plan, plan_info=plan_info)
    except (fem.FemError, ValueError, OSError) as exc:
        print(f"morl-fe-dataset: {exc}", file=sys.stderr)
        return 2
    return 0



# ------------------------------------------------------------------------------------- validation
OBSERVABLES = ("punch_force_N", "blank_infeed_mm", "bh_offset_mm")
END_QUANTITIES = ("rim_draw_in_mm", "min_thickness_mm")
REWARD_TERMS = ("reward_infeed", "reward_thickness")
# Floors of the relative errors (the quantity's unit): a relative error divides by max(|FE value|, floor),
# so that a value near zero (an infeed of 0.01 mm after the first 2 mm, a holder offset of 0.002 mm) does
# not turn a small absolute error into a huge relative one. The calibration's residuals use them; the
# reports give every relative error with them and without (`error_table`).
RELATIVE_ERROR_FLOORS = {"punch_force_N": 1000.0, "blank_infeed_mm": 0.05, "bh_offset_mm": 0.01,
                         "rim_draw_in_mm": 0.1, "min_thickness_mm": 0.1, "reward_infeed": 1.0,
                         "reward_thickness": 1.0}
# Inside the ranges sim_node.process accepts (its _validate), wide enough to move every mechanism.
CALIBRATION_BOUNDS = {
    "flange_resistance_factor": (0.5, 3.0), "bending_factor": (0.0, 4.0),
    "bending_under_tension_factor": (0.1, 1.0), "contact_support_MPa": (0.0, 10000.0),
    "punch_arc_load_transfer_per_rad": (0.0, 1.5), "thickening_suppression_kN": (5.0, 500.0),
    "stroke_offset_mm": (0.0, 1.9), "depth_factor": (0.5, 1.0), "holder_lift_factor": (0.1, 4.0),
    "flange_thickening_factor": (0.5, 4.0), "hinge_bending_factor": (0.0, 3.0), "flange_tilt_mm": (0.0, 1.0),
    "flange_tilt_bhf_kN": (5.0, 100.0), "holder_lift_suppression_kN": (2.0, 2000.0),
    "holder_lift_suppression_exponent": (0.2, 20.0), "die_bending_onset_deg": (0.0, 60.0),
    "contact_friction_factor": (0.5, 6.0),
    "flange_tilt_stroke_mm": (0.2, 20.0), "holder_seating_mm": (0.0, 0.01),
    "holder_lift_memory": (0.0, 1.0), "holder_lift_pressure_exponent": (0.0, 2.0),
    "flange_thickening_memory": (0.0, 1.0), "thickening_friction_factor": (0.0, 100.0),
}


def solved(row: dict[str, Any]) -> bool:
    """The solver finished (numbers exist); a torn part (failed by the thinning limit) still counts."""
    return math.isfinite(float(row["rim_draw_in_mm"]))


def _array(rows: Sequence[dict[str, Any]], name: str) -> np.ndarray:
    if name in OBSERVABLES:
        return np.array([[float(r[f"{name}_{k}"]) for k in range(1, 6)] for r in rows])
    return np.array([float(r[name]) for r in rows])


def fast_model_results(rows: Sequence[dict[str, Any]], process_config=None) -> dict[str, np.ndarray]:
    """The fast model on the FE runs' schedules and frictions, in the dataset's column names."""
    from sim_node.process import simulate_schedules

    schedules = np.array([[int(r[f"action_{k}"]) for k in range(5)] for r in rows])
    friction = np.array([float(r["friction"]) for r in rows])
    sim = simulate_schedules(schedules, friction, process_config)
    out = {name: sim["observations"][:, 1:, f] for f, name in enumerate(OBSERVABLES)}
    out.update(rim_draw_in_mm=sim["rim_draw_in_mm"], min_thickness_mm=sim["min_thickness_mm"],
               reward_infeed=sim["rewards"][:, 0], reward_thickness=sim["rewards"][:, 1], failed=sim["failed"],
               peak_punch_force_N=sim["peak_punch_force_N"])
    return out


def intact_in_both(rows: Sequence[dict[str, Any]], fast: dict[str, np.ndarray]) -> list[int]:
    """Indices of the runs that the FE and the fast model (`fast_model_results` of the rows) both keep intact."""
    failed = np.asarray(fast["failed"], dtype=bool)
    return [k for k, r in enumerate(rows) if not r["failed"] and not failed[k]]


def observation_errors(rows: Sequence[dict[str, Any]], fast: dict[str, np.ndarray],
                       at: Sequence[int]) -> dict[str, np.ndarray]:
    """Per observable, FE - model of the runs `at`, (len(at), 5) over stages 1-5, in its units."""
    return {name: _array([rows[k] for k in at], name) - np.asarray(fast[name], dtype=float)[list(at)]
            for name in OBSERVABLES}


def observation_shift(rows: Sequence[dict[str, Any]], fast: dict[str, np.ndarray],
                      process_config=None) -> list[dict[str, Any]]:
    """What a feedback policy trained on the fast model reads from the FE's observations, per friction of
    the intact FE runs: the model's error (FE - model, at each run's schedule and friction) in units of
    the press's measurement noise sigma, mean and standard deviation over the runs, per observable and
    stage (1-5); beside it the model's friction signal, the mean change of its observation when the
    friction rises one level (`friction.step`) with the schedules fixed. Where the error exceeds the
    signal, the FE's observations point the policy at another friction."""
    from sim_node.process import ProcessConfig, simulate_schedules

    cfg = process_config or ProcessConfig()
    sigma = cfg.noise_sigma
    table = []
    for mu in sorted({round(float(r["friction"]), 6) for r in rows}):
        at = [k for k in intact_in_both(rows, fast) if round(float(rows[k]["friction"]), 6) == mu]
        if not at:
            continue
        schedules = np.array([[int(rows[k][f"action_{i}"]) for i in range(5)] for k in at])
        higher = simulate_schedules(schedules, np.full(len(at), mu + cfg.friction.step), cfg)["observations"]
        errors = observation_errors(rows, fast, at)
        entry: dict[str, Any] = {"friction": mu, "runs": len(at)}
        for f, name in enumerate(OBSERVABLES):
            model = np.asarray(fast[name], dtype=float)[at]
            error = errors[name] / sigma[f]
            signal = (higher[:, 1:, f] - model) / sigma[f]
            entry[name] = {"error_mean_sigma": error.mean(axis=0).round(2).tolist(),
                           "error_std_sigma": error.std(axis=0).round(2).tolist(),
                           "friction_signal_sigma": signal.mean(axis=0).round(2).tolist()}
        table.append(entry)
    return table


def fit_observation_bias(rows: Sequence[dict[str, Any]], process_config=None) -> tuple[Any, dict[str, Any]]:
    """The process config with its `observation_bias` fitted to FE runs: per observable and stage, the
    median over the runs both backends keep intact of FE - model (the model without a bias), so a
    policy trained on the model reads the FE's observations as the model's. The median keeps the
    few runs whose holder lifts far off (a tilting flange) from setting the offset's bias."""
    from sim_node.process import ProcessConfig

    cfg = process_config or ProcessConfig()
    data = cfg.to_dict()
    unbiased = cfg.without_observation_bias()
    good = [r for r in rows if solved(r) and r["kind"] != "mesh_check"]
    fast = fast_model_results(good, unbiased)
    intact = intact_in_both(good, fast)
    if not intact:
        raise fem.FemError("no run that both backends keep intact to fit the observation bias on")
    rows_in = [good[k] for k in intact]
    bias = {name: np.median(e, axis=0) for name, e in observation_errors(good, fast, intact).items()}
    data["observation_bias"] = {name: [float(f"{v:.6g}") for v in b] for name, b in bias.items()}
    sigma = dict(zip(OBSERVABLES, cfg.noise_sigma, strict=False))
    return ProcessConfig.from_dict(data), {
        "runs_used": len(rows_in), "fitted_runs": [str(r["run_id"]) for r in rows_in],
        "bias": data["observation_bias"],
        "bias_sigma": {name: (b / sigma[name]).round(2).tolist() for name, b in bias.items()}}


def error_table(rows: Sequence[dict[str, Any]], fast: dict[str, np.ndarray],
                floors: dict[str, float] | None = None) -> dict[str, dict[str, float]]:
    """Per observable, end quantity and reward term: mean/max absolute error vs FE, and relative error
    with the floors (`mean_rel`, `max_rel`; `RELATIVE_ERROR_FLOORS` unless `floors` says otherwise) and
    without (`mean_rel_unfloored`, `max_rel_unfloored`: divided by |FE value|, over the FE values that
    are not zero, whose count `zero_fe_values` gives). `below_floor` counts the FE values the floor lifts.
    Stages a backend never reached (a part torn before the FE solver stopped) are left out; `values`
    counts the pairs compared."""
    floors = {**RELATIVE_ERROR_FLOORS, **(floors or {})}
    table = {}
    for name in OBSERVABLES + END_QUANTITIES + REWARD_TERMS:
        ref = _array(rows, name).ravel()
        model = np.asarray(fast[name], dtype=float).ravel()
        known = np.isfinite(ref) & np.isfinite(model)
        ref, err = ref[known], np.abs(model[known] - ref[known])
        rel = err / np.maximum(np.abs(ref), floors[name])
        nonzero = ref != 0
        plain = err[nonzero] / np.abs(ref[nonzero])
        table[name] = {"mean_abs": float(err.mean()), "max_abs": float(err.max()),
                       "mean_rel": float(rel.mean()), "max_rel": float(rel.max()),
                       "mean_rel_unfloored": float(plain.mean()) if plain.size else math.nan,
                       "max_rel_unfloored": float(plain.max()) if plain.size else math.nan,
                       "floor": float(floors[name]), "below_floor": int(np.sum(np.abs(ref) < floors[name])),
                       "zero_fe_values": int(np.sum(~nonzero)), "values": int(ref.size)}
    return table


def _slope(x: np.ndarray, y: np.ndarray) -> float:
    return float(np.polyfit(x, y, 1)[0]) if len(set(x.tolist())) > 1 else 0.0


def trend_table(rows: Sequence[dict[str, Any]], fast: dict[str, np.ndarray]) -> list[dict[str, Any]]:
    """Signs of d(quantity)/d(BHF) over the constant schedules per friction, and d/d(mu) per BHF.

    A trend agrees when both slopes have the same sign, or both are flat (change over the range within
    2 % of the FE value spread). Magnitudes are the error table's business.
    """
    quantities = {"final_punch_force_N": lambda d: d["punch_force_N"][:, -1],
                  "final_blank_infeed_mm": lambda d: d["blank_infeed_mm"][:, -1],
                  "final_bh_offset_mm": lambda d: d["bh_offset_mm"][:, -1],
                  "rim_draw_in_mm": lambda d: d["rim_draw_in_mm"], "min_thickness_mm": lambda d: d["min_thickness_mm"]}
    fe = {name: _array(rows, name) for name in OBSERVABLES + END_QUANTITIES}
    constant = np.array([r["kind"] == "constant" and solved(r) for r in rows])
    bhf = np.array([float(r["action_0"]) for r in rows])
    mu = np.array([float(r["friction"]) for r in rows])
    out = []

    def sign(slope: float, spread: float, run: float) -> int:
        return 0 if abs(slope) * run <= 0.02 * max(spread, 1e-12) else int(np.sign(slope))

    groups = [("BHF", "friction", m) for m in sorted(set(mu[constant].tolist()))]
    groups += [("friction", "action", a) for a in sorted(set(bhf[constant].tolist()))]
    for variable, fixed, value in groups:
        sel = constant & ((mu == value) if fixed == "friction" else (bhf == value))
        x = bhf[sel] if variable == "BHF" else mu[sel]
        if sel.sum() < 2 or len(set(x.tolist())) < 2:
            continue
        for name, get in quantities.items():
            y_fe, y_fast = get(fe)[sel], np.asarray(get(fast))[sel]
            # a part torn before the solver stopped has no observations after the torn stage
            known = np.isfinite(y_fe) & np.isfinite(y_fast)
            if len(set(x[known].tolist())) < 2:
                continue
            s_fe, s_fast = _slope(x[known], y_fe[known]), _slope(x[known], y_fast[known])
            values = get(fe)[constant]
            spread = float(np.nanmax(values) - np.nanmin(values)) if np.isfinite(values).any() else 0.0
            run = float(np.ptp(x[known]))
            both_flat = sign(s_fe, spread, run) == 0 and sign(s_fast, spread, run) == 0
            out.append({"variable": variable, fixed: value, "quantity": name, "fe_slope": s_fe,
                        "fast_slope": s_fast, "agrees": bool(both_flat or np.sign(s_fe) == np.sign(s_fast))})
    return out


def _harmonic(rewards: np.ndarray, weights: Sequence[float]) -> np.ndarray:
    from sim_node.solution_space import harmonic_mean

    return harmonic_mean(np.asarray(rewards, dtype=float), weights)


def _rewards_of(rows: Sequence[dict[str, Any]]) -> np.ndarray:
    return np.stack([_array(rows, name) for name in REWARD_TERMS], axis=1)


def failure_agreement(rows: Sequence[dict[str, Any]], fast_failed: Any) -> dict[str, int]:
    """How many of the runs fail in the FE, in the fast model, and how many get the same verdict."""
    fe_failed = np.array([bool(r["failed"]) for r in rows], dtype=bool)
    fast_failed = np.asarray(fast_failed, dtype=bool)
    return {"fe_failed": int(fe_failed.sum()), "fast_failed": int(fast_failed.sum()),
            "agree": int(np.sum(fe_failed == fast_failed))}


def decision_table(rows: Sequence[dict[str, Any]], fast: dict[str, np.ndarray],
                   weights: Sequence[Sequence[float]] = DECISION_WEIGHTS, min_runs: int = 3) -> list[dict[str, Any]]:
    """How the fast model decides against the FE, per friction level (with `min_runs` or more runs) and
    weight: Spearman's rank correlation of H(R, w) over the runs, the FE H of the run the model ranks
    first against the best FE H among them (`regret`: 1 - that ratio), and failure agreement."""
    from scipy.stats import spearmanr

    fe_rewards, fast_rewards = _rewards_of(rows), np.stack([np.asarray(fast[n]) for n in REWARD_TERMS], axis=1)
    frictions = np.round(_array(rows, "friction"), 6)
    fe_failed = np.array([bool(r["failed"]) for r in rows])
    fast_failed = np.asarray(fast["failed"], dtype=bool)
    table = []
    for mu in sorted(set(frictions.tolist())):
        idx = np.flatnonzero(frictions == mu)
        if idx.size < min_runs:
            continue
        for w in weights:
            fe_h, fast_h = _harmonic(fe_rewards[idx], w), _harmonic(fast_rewards[idx], w)
            pick = int(np.argmax(fast_h))
            constant = [k for k in range(idx.size) if len({rows[idx[k]][f"action_{s}"] for s in range(5)}) == 1]
            rho = spearmanr(fast_h, fe_h).statistic if np.ptp(fe_h) > 0 and np.ptp(fast_h) > 0 else math.nan
            table.append({
                "friction": float(mu), "weights": [float(v) for v in w], "runs": int(idx.size),
                "spearman": float(rho),
                "model_choice": rows[idx[pick]]["run_id"], "model_choice_fe_h": float(fe_h[pick]),
                "best_fe": rows[idx[int(np.argmax(fe_h))]]["run_id"], "best_fe_h": float(fe_h.max()),
                "best_constant_fe_h": float(fe_h[constant].max()) if constant else math.nan,
                "regret": float(1.0 - fe_h[pick] / fe_h.max()) if fe_h.max() > 0 else 0.0,
                "failure_agreement": float(np.mean(fe_failed[idx] == fast_failed[idx]))})
    return table


def pareto_mask(points: np.ndarray) -> np.ndarray:
    """True for points no other point dominates (both objectives maximised)."""
    points = np.asarray(points, dtype=float)
    mask = np.ones(len(points), dtype=bool)
    for i, p in enumerate(points):
        dominated = np.all(points >= p, axis=1) & np.any(points > p, axis=1)
        mask[i] = not dominated.any()
    return mask


def plot_pareto(rows: Sequence[dict[str, Any]], path: Path, process_configs: dict[str, Any] | None = None,
                sample: int | None = None) -> dict[str, Any]:
    """FE runs at mu = 0.028 and each fast-model config's solution space at mu = 0.028 (all 7^5
    schedules, or a seeded sample of `sample` plus the FE runs' own), Pareto fronts overlaid."""
    import itertools

    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    from sim_node.process import simulate_schedules

    process_configs = process_configs or {"fast model": None}
    at = [r for r in rows if abs(float(r["friction"]) - PARETO_FRICTION) < 1e-9 and r["kind"] != "mesh_check"]
    fe_points = np.array([[float(r["reward_infeed"]), float(r["reward_thickness"])] for r in at]).reshape(-1, 2)
    schedules = np.array(list(itertools.product(range(7), repeat=5)))
    if sample is not None:
        own = np.array([[int(r[f"action_{k}"]) for k in range(5)] for r in at]).reshape(-1, 5)
        picked = np.random.default_rng(0).choice(len(schedules), size=min(sample, len(schedules)), replace=False)
        schedules = np.concatenate([schedules[picked], own])
    fig, ax = plt.subplots(figsize=(6.5, 5))
    fronts = {}
    for (label, config), colour in zip(process_configs.items(), ("r", "m", "g", "c"), strict=False):
        points = simulate_schedules(schedules, np.full(len(schedules), PARETO_FRICTION), config)["rewards"]
        ax.scatter(points[:, 0], points[:, 1], s=2, c=colour, alpha=0.15)
        front = points[pareto_mask(points)]
        front = front[np.argsort(front[:, 0])]
        ax.plot(front[:, 0], front[:, 1], colour + ".-", label=f"{label}: Pareto front ({len(schedules)} schedules)")
        fronts[label] = np.unique(front, axis=0).tolist()
    if len(fe_points):
        ax.scatter(fe_points[:, 0], fe_points[:, 1], marker="s", facecolors="none", edgecolors="b",
                   label=f"FE runs ({len(fe_points)})")
        fe_front = fe_points[pareto_mask(fe_points)]
        fe_front = fe_front[np.argsort(fe_front[:, 0])]
        ax.plot(fe_front[:, 0], fe_front[:, 1], "bs-", label="FE Pareto front")
    ax.set_xlabel("material efficiency reward (0-10)")
    ax.set_ylabel("thickness reward (0-10)")
    ax.set_title(f"Pareto fronts at mu = {PARETO_FRICTION}")
    ax.legend(fontsize=7, loc="upper right")
    fig.tight_layout()
    fig.savefig(path, dpi=120)
    plt.close(fig)
    return {"fe_runs": len(fe_points),
            "fe_front": np.unique(fe_points[pareto_mask(fe_points)], axis=0).tolist() if len(fe_points) else [],
            "fast_fronts": fronts}


def mesh_convergence(rows: Sequence[dict[str, Any]]) -> dict[str, Any] | None:
    """Relative differences between the fine-mesh run and the reference mesh on the same schedule."""
    fine = [r for r in rows if r["kind"] == "mesh_check" and solved(r)]
    ref_id = f"const{MESH_CHECK_ACTIONS[0]}_mu{PARETO_FRICTION:.3f}"
    ref = [r for r in rows if r["run_id"] == ref_id and solved(r)]
    if not fine or not ref:
        return None
    f, r = fine[0], ref[0]
    out = {"reference_mesh": [r["radial_elements"], r["thickness_elements"]],
           "fine_mesh": [f["radial_elements"], f["thickness_elements"]]}
    for name in ("punch_force_N_5", "blank_infeed_mm_5", "bh_offset_mm_5", "rim_draw_in_mm", "min_thickness_mm"):
        out[name] = {"reference": float(r[name]), "fine": float(f[name]),
                     "rel_diff": abs(float(f[name]) - float(r[name])) / max(abs(float(f[name])), 1e-9)}
    return out


# Weight of each quantity's residual group in the calibration: every group counts as much as one
# value, whatever its length (15 stage values of an observable would otherwise drown the rewards),
# times this factor. The rewards are what the learner sees, hence the larger share (docs/decisions/fem.md,
# F9).
CALIBRATION_WEIGHTS = {"punch_force_N": 1.0, "blank_infeed_mm": 1.0, "bh_offset_mm": 1.0, "rim_draw_in_mm": 1.0,
                       "min_thickness_mm": 1.0, "reward_infeed": 2.0, "reward_thickness": 2.0,
                       "harmonic": 2.0, "ranking": 2.0, "failure": 2.0}
# FE H differences below this (points) do not order two runs: the FE's own mesh uncertainty is larger.
RANKING_TOLERANCE_POINTS = 0.1


def decision_residuals(rows: Sequence[dict[str, Any]], fast: dict[str, np.ndarray], process_config=None,
                       weights: Sequence[Sequence[float]] = DECISION_WEIGHTS) -> dict[str, np.ndarray]:
    """The calibration's decision terms, in points / 10 (failure: in margins):

    - harmonic: fast H(R, w) - FE H(R, w) per run and weight;
    - ranking: per friction level and weight, for every pair of runs the FE orders by more than
      RANKING_TOLERANCE_POINTS, how far the fast model orders them the other way (0 when it agrees);
    - failure: per run the fast model keeps intact while the FE fails, its margin to the criterion
      (the smaller of thickness above the limit over a tenth of the sheet and force below the tearing
      load over a twentieth of it); 1 per run it fails while the FE does not.
    """
    from sim_node.process import ProcessConfig

    cfg = process_config or ProcessConfig()
    fe_rewards, fast_rewards = _rewards_of(rows), np.stack([np.asarray(fast[n]) for n in REWARD_TERMS], axis=1)
    frictions = np.round(_array(rows, "friction"), 6)
    harmonic, ranking = [], []
    for w in weights:
        fe_h, fast_h = _harmonic(fe_rewards, w), _harmonic(fast_rewards, w)
        harmonic.append((fast_h - fe_h) / 10.0)
        for mu in set(frictions.tolist()):
            idx = np.flatnonzero(frictions == mu)
            d_fe = fe_h[idx][:, None] - fe_h[idx][None, :]
            d_fast = fast_h[idx][:, None] - fast_h[idx][None, :]
            ordered = d_fe > RANKING_TOLERANCE_POINTS
            ranking.append(np.maximum(-d_fast[ordered], 0.0) / 10.0)
    fe_failed = np.array([bool(r["failed"]) for r in rows])
    fast_failed = np.asarray(fast["failed"], dtype=bool)
    with np.errstate(invalid="ignore"):
        margin = np.minimum((np.asarray(fast["min_thickness_mm"]) - cfg.thickness_limit_mm)
                            / (0.1 * cfg.geometry.sheet_thickness_mm),
                            (cfg.tearing_load_N - np.asarray(fast["peak_punch_force_N"])) / (0.05 * cfg.tearing_load_N))
    failure = np.where(fe_failed & ~fast_failed, np.nan_to_num(np.maximum(margin, 0.0)), 0.0)
    failure = np.where(~fe_failed & fast_failed, 1.0, failure)
    return {"harmonic": np.concatenate(harmonic), "ranking": np.concatenate(ranking) if ranking else np.zeros(0),
            "failure": failure}


def calibrate(rows: Sequence[dict[str, Any]], base_config=None, max_nfev: int = 200,
              n_starts: int = 4, weights: dict[str, float] | None = None,
              global_iterations: int = 40, start_config=None, decisions: bool = True,
              profile_observation_bias: bool = False) -> tuple[Any, dict[str, Any]]:
    """Fit the fast model's `calibration` coefficients to the FE runs: a global search (differential
    evolution, `global_iterations` generations; 0 = none) and bounded least squares from its best point,
    from the shipped coefficients and from seeded random points; the lowest cost wins.

    `start_config` (a ProcessConfig, e.g. the last calibration) gives the first start and a member of
    the search's population; by default the coefficients of `base_config` do.

    Residuals: relative errors of every observable at every stage, of rim draw-in and minimum
    thickness (of the parts the FE keeps intact), reward-term errors in points / 10, and with
    `decisions` the decision terms (`decision_residuals`: H per weight, the ranking of H per friction
    and weight, the failure verdict); each group scaled by its weight (`CALIBRATION_WEIGHTS`, with
    `weights` overriding some by name) over the square root of its length per run.
    With `profile_observation_bias` the observables' errors lose their median per stage over the
    intact runs: the fit matches their variation across schedules and frictions, and a constant per
    stage is left to the observation bias (`fit_observation_bias`), as a model-discrepancy term.
    """
    changed = dict(weights or {})
    weights = {**CALIBRATION_WEIGHTS, **changed}
    from scipy.optimize import least_squares

    from sim_node.process import ProcessConfig

    base = base_config or ProcessConfig()
    names = list(CALIBRATION_BOUNDS)
    start = np.array([float(getattr((start_config or base).calibration, n)) for n in names])
    lo = np.array([CALIBRATION_BOUNDS[n][0] for n in names])
    hi = np.array([CALIBRATION_BOUNDS[n][1] for n in names])
    good = [r for r in rows if solved(r) and r["kind"] != "mesh_check"]

    def config_for(x: np.ndarray):
        data = base.to_dict()
        data["calibration"] = {**data["calibration"], **{n: float(v) for n, v in zip(names, x, strict=True)}}
        return ProcessConfig.from_dict(data)

    intact = np.array([not bool(r["failed"]) for r in good])

    def residuals(x: np.ndarray) -> np.ndarray:
        config = config_for(x)
        fast = fast_model_results(good, config)
        parts = []
        # Observables and end measures of the parts the FE keeps intact (a torn FE wall unloads past
        # its neck, which no intact-part measure describes); rewards, H, ranking and failure of all.
        for name in OBSERVABLES + END_QUANTITIES:
            ref = _array(good, name)[intact]
            floor = RELATIVE_ERROR_FLOORS[name]
            error = np.asarray(fast[name])[intact] - ref
            if profile_observation_bias and name in OBSERVABLES:
                error = error - np.median(error, axis=0)  # the part an observation bias cannot take up
            parts.append((error / np.maximum(np.abs(ref), floor)).ravel())
        for name in REWARD_TERMS:
            parts.append((np.asarray(fast[name]) - _array(good, name)) / 10.0)
        names = OBSERVABLES + END_QUANTITIES + REWARD_TERMS
        if decisions:
            found = decision_residuals(good, fast, config)
            names += tuple(found)
            parts += list(found.values())
        return np.concatenate([weights[n] * p / math.sqrt(max(p.size, 1) / len(good))
                               for n, p in zip(names, parts, strict=True)])

    # Local fits from the shipped coefficients and from seeded random points: the best one wins.
    rng = np.random.default_rng(0)
    starts = [np.clip(start, lo, hi)] + [lo + (hi - lo) * rng.random(len(names)) for _ in range(n_starts - 1)]
    global_nfev = 0
    if global_iterations > 0:
        # The fast model is knife-edged (a little more tension tears every part), so local fits from
        # the shipped point stay in its basin: a population search finds the others.
        from scipy.optimize import differential_evolution

        bounds = list(zip(lo, hi, strict=True))
        search = differential_evolution(lambda x: float(np.sum(residuals(x) ** 2)), bounds, seed=0,
                                        maxiter=global_iterations, popsize=10, init="sobol", polish=False,
                                        x0=np.clip(start, lo, hi), tol=1e-8)
        starts.insert(0, search.x)
        global_nfev = int(search.nfev)
    fits = [least_squares(residuals, x0, bounds=(lo, hi), diff_step=0.05, max_nfev=max_nfev) for x0 in starts]
    fit = min(fits, key=lambda f: f.cost)
    fitted = config_for(fit.x)
    return fitted, {"coefficients": dict(zip(names, map(float, fit.x), strict=True)),
                    "start": dict(zip(names, map(float, start), strict=True)),
                    "cost_before": float(0.5 * np.sum(residuals(start) ** 2)), "cost_after": float(fit.cost),
                    "nfev": int(sum(f.nfev for f in fits)) + global_nfev, "starts": n_starts,
                    "global_iterations": global_iterations,
                    "costs_per_start": [float(f.cost) for f in fits], "runs_used": len(good),
                    "fitted_runs": [str(r["run_id"]) for r in good], "weights": changed}


def validate(data_dir: str | Path, out_dir: str | Path, process_config=None, do_calibrate: bool = False,
             calibrated_path: str | Path | None = None, pareto_sample: int | None = None,
             max_nfev: int = 200, n_starts: int = 4,
             fit_kinds: Sequence[str] = ("constant", "random"), global_iterations: int = 40,
             calibrated_config=None, start_config=None, hold_out: str | None = None,
             floors: dict[str, float] | None = None, weights: dict[str, float] | None = None,
             fitted_runs: Sequence[str] | None = None,
             observation_bias_path: str | Path | None = None,
             profile_observation_bias: bool = False) -> dict[str, Any]:
    """Write `validation.json`, `validation.md` and `pareto_mu0.028.png` under `out_dir`.

    Relative errors are reported with the floors (`RELATIVE_ERROR_FLOORS`, updated by `floors`) and
    without them; the report records the floors it used.

    The fit uses the runs of `fit_kinds` whose id does not match the regular expression `hold_out`;
    the errors on all other runs are reported as held out.
    `calibrated_config` (a ProcessConfig fitted earlier on the runs of `fit_kinds`) is reported as the
    calibrated model without refitting: runs added to the dataset since are then held out of its fit.
    `fitted_runs` (the ids that config was fitted to, `fitted_runs_of`) replaces `fit_kinds` and
    `hold_out` in deciding which runs are fitted and which are held out.
    `profile_observation_bias`: the fit matches the observables up to a constant per stage (`calibrate`).
    `observation_bias_path`: fit the calibrated model's `observation_bias` on the fit's runs
    (`fit_observation_bias`), write that config there and report it as the calibrated model.
    """
    try:
        held_pattern = re.compile(hold_out) if hold_out else None
    except re.error as exc:
        raise ValueError(f"hold_out is not a regular expression: {hold_out!r} ({exc})") from None

    fitted_ids = None if fitted_runs is None else set(fitted_runs)

    def in_fit(row: dict[str, Any]) -> bool:
        if fitted_ids is not None:
            return row["run_id"] in fitted_ids
        return row["kind"] in fit_kinds and not (held_pattern and held_pattern.search(row["run_id"]))

    rows = load_runs(data_dir)
    if not rows:
        raise fem.FemError(f"no FE runs in {Path(data_dir) / 'runs.jsonl'}: run morl-fe-dataset first")
    from sim_node.process import ProcessConfig

    fe_config = dataset_config(data_dir)
    try:
        fe_config.require_process(process_config or ProcessConfig(), what=f"the FE dataset {data_dir}")
    except fem.FemConfigError as exc:  # the data, not a setting, is what does not fit
        raise fem.FemError(str(exc)) from None
    rows = rescored(rows, fe_config)
    out = Path(out_dir)
    out.mkdir(parents=True, exist_ok=True)
    usable = [r for r in rows if solved(r) and r["kind"] != "mesh_check"]
    floors = {**RELATIVE_ERROR_FLOORS, **(floors or {})}
    report: dict[str, Any] = {"runs": len(rows), "usable_runs": len(usable), "relative_error_floors": floors,
                              "failed_runs": [{"run_id": r["run_id"], "message": r["message"]}
                                              for r in rows if r["failed"]],
                              "mesh_convergence": mesh_convergence(rows)}
    configs = {"before": process_config}
    if calibrated_config is not None:
        if do_calibrate:
            raise ValueError("give either a calibrated config or do_calibrate, not both")
        configs["after"] = calibrated_config
        report["calibration"] = {"coefficients": calibrated_config.to_dict()["calibration"],
                                 "fit_kinds": list(fit_kinds), "hold_out": hold_out, "refitted": False,
                                 "fitted_runs": None if fitted_runs is None else list(fitted_runs)}
    if do_calibrate and usable:
        fit_rows = [r for r in usable if in_fit(r)]
        if not fit_rows:
            raise fem.FemError(f"no solved runs of kind {list(fit_kinds)} outside hold_out {hold_out!r} "
                               "to calibrate on")
        fitted, info = calibrate(fit_rows, process_config, max_nfev=max_nfev, n_starts=n_starts,
                                 global_iterations=global_iterations, start_config=start_config, weights=weights,
                                 profile_observation_bias=profile_observation_bias)
        info["fit_kinds"], info["hold_out"] = list(fit_kinds), hold_out
        configs["after"] = fitted
        report["calibration"] = info
        if calibrated_path:
            import yaml

            # On the default process only the fitted section is written; on a given base config all of it.
            body = {"calibration": fitted.to_dict()["calibration"]} if process_config is None else fitted.to_dict()
            if profile_observation_bias:  # the steady error is left to a bias of its own (--observation-bias-out)
                body["observation_bias"] = fitted.without_observation_bias().to_dict()["observation_bias"]
            Path(calibrated_path).write_text(
                f"# Fast-model coefficients fitted to the CalculiX dataset {data_dir} (FE config "
                f"{fe_config.fingerprint()}) by morl-fe-validate --calibrate:\n# {info['runs_used']} runs "
                + (f"of kinds {list(fit_kinds)} (held out: {hold_out or 'none'})" if fitted_ids is None
                   else "of a given list (below)")
                + f", cost {info['cost_before']:.4g} -> "
                f"{info['cost_after']:.4g}. Report: {out}/validation.md\n"
                f"{FITTED_RUNS_HEADER} {' '.join(info['fitted_runs'])}\n"
                + (f"# Residual weights changed: {info['weights']}\n" if info["weights"] else "")
                + ("# Observables matched up to a constant per stage (--profile-observation-bias)\n"
                   if profile_observation_bias else "")
                + yaml.safe_dump(body, sort_keys=False), encoding="utf-8")
    if observation_bias_path is not None:
        if "after" not in configs:
            raise ValueError("an observation bias is fitted to a calibrated model: calibrate or give one")
        fit_rows = [r for r in usable if in_fit(r)]
        biased, bias_info = fit_observation_bias(fit_rows, configs["after"])
        configs["after"] = biased
        report["observation_bias"] = bias_info
        import yaml

        fitted_ids_now = [str(r["run_id"]) for r in fit_rows]
        body = {name: biased.to_dict()[name] for name in ("calibration", "observation_bias")}
        Path(observation_bias_path).write_text(
            f"# Fast-model coefficients and observation bias fitted to the CalculiX dataset {data_dir} (FE "
            f"config {fe_config.fingerprint()}) by morl-fe-validate --observation-bias-out:\n# the bias is the "
            f"median FE - model over the {bias_info['runs_used']} intact fitted runs. Report: {out}/validation.md\n"
            f"{FITTED_RUNS_HEADER} {' '.join(fitted_ids_now)}\n"
            + yaml.safe_dump(body, sort_keys=False, default_flow_style=None), encoding="utf-8")
    for label, config in configs.items():
        if not usable:
            break
        fast = fast_model_results(usable, config)
        trends = trend_table(usable, fast)
        report[label] = {"errors": error_table(usable, fast, floors), "trends": trends,
                         "failure_agreement": failure_agreement(usable, fast["failed"]),
                         "trends_agree": all(t["agrees"] for t in trends),
                         "decisions": decision_table(usable, fast),
                         "observation_shift": observation_shift(usable, fast, config),
                         "mean_reward_error_points": float(np.mean([
                             np.mean(np.abs(np.asarray(fast[n]) - _array(usable, n))) for n in REWARD_TERMS]))}
        held_out = [k for k, r in enumerate(usable) if not in_fit(r)]
        if label == "after" and held_out:
            # Runs the fit never saw (other kinds, or matched by hold_out): the calibration's out-of-sample test.
            sub = {name: np.asarray(v)[held_out] for name, v in fast.items()}
            rows_out = [usable[k] for k in held_out]
            report[label]["held_out"] = {
                "runs": len(held_out), "errors": error_table(rows_out, sub, floors),
                "failure_agreement": failure_agreement(rows_out, sub["failed"]),
                "decisions": decision_table(rows_out, sub),
                "observation_shift": observation_shift(rows_out, sub, config),
                "mean_reward_error_points": float(np.mean([
                    np.mean(np.abs(sub[n] - _array(rows_out, n))) for n in REWARD_TERMS]))}
    labels = {"before": "fast model", "after": "fast model, calibrated"}
    report["pareto"] = plot_pareto(rows, out / f"pareto_mu{PARETO_FRICTION}.png",
                                   {labels[k]: v for k, v in configs.items()}, pareto_sample)
    (out / "validation.json").write_text(json.dumps(report, indent=1) + "\n", encoding="utf-8")
    (out / "validation.md").write_text(_markdown(report), encoding="utf-8")
    return report


_ERROR_HEADER = ["| quantity | mean abs | max abs | mean rel | max rel | mean rel, no floor | max rel, no floor "
                 "| floor | FE values below it |",
                 "| --- | --- | --- | --- | --- | --- | --- | --- | --- |"]


def _error_lines(errors: dict[str, dict[str, float]]) -> list[str]:
    """The error table in markdown: relative errors with their floors and without."""
    lines = list(_ERROR_HEADER)
    for name, e in errors.items():
        zeros = f" ({e['zero_fe_values']} FE zeros left out)" if e["zero_fe_values"] else ""
        lines.append(f"| {name} | {e['mean_abs']:.4g} | {e['max_abs']:.4g} | {e['mean_rel']:.1%} | "
                     f"{e['max_rel']:.1%} | {e['mean_rel_unfloored']:.1%}{zeros} | {e['max_rel_unfloored']:.1%} | "
                     f"{e['floor']:.4g} | {e['below_floor']} of {e['values']} |")
    return lines


def _decision_lines(table: Sequence[dict[str, Any]]) -> list[str]:
    """The decision table in markdown (`decision_table`)."""
    lines = ["| mu | w | runs | Spearman of H | model's choice (FE H) | best FE run (H) | regret | best constant H "
             "| failure agreement |", "| --- | --- | --- | --- | --- | --- | --- | --- | --- |"]
    for d in table:
        w = "/".join(f"{v:g}" for v in d["weights"])
        lines.append(f"| {d['friction']:.3f} | {w} | {d['runs']} | {d['spearman']:.2f} | {d['model_choice']} "
                     f"({d['model_choice_fe_h']:.2f}) | {d['best_fe']} ({d['best_fe_h']:.2f}) | {d['regret']:.1%} | "
                     f"{d['best_constant_fe_h']:.2f} | {d['failure_agreement']:.0%} |")
    return lines


def _shift_lines(shift: Sequence[dict[str, Any]], which: str) -> list[str]:
    lines = [f"Observation error against the friction signal ({which}; noise sigmas, stages 1-5): FE - "
             "model, mean (std over the runs), and the model's change for one friction level up:",
             "", "| mu | runs | observable | FE - model | friction signal |", "| --- | --- | --- | --- | --- |"]
    for entry in shift:
        for name in OBSERVABLES:
            e = entry[name]
            shown = " / ".join(f"{m:+.1f} ({d:.1f})" for m, d in zip(e["error_mean_sigma"], e["error_std_sigma"],
                                                                    strict=True))
            signal = " / ".join(f"{v:+.1f}" for v in e["friction_signal_sigma"])
            lines.append(f"| {entry['friction']:.3f} | {entry['runs']} | {name} | {shown} | {signal} |")
    return lines + [""]


def _markdown(report: dict[str, Any]) -> str:
    lines = [f"# Fast model vs CalculiX: {report['usable_runs']} usable FE runs of {report['runs']}", ""]
    if report.get("relative_error_floors"):
        floors = ", ".join(f"{k} {v:g}" for k, v in report["relative_error_floors"].items())
        lines += ["Relative errors divide by max(|FE value|, floor), floors in the quantity's unit: "
                  f"{floors}; the 'no floor' columns divide by |FE value|.", ""]
    for label in ("before", "after"):
        if label not in report:
            continue
        part = report[label]
        lines += [f"## {label} calibration", ""] + _error_lines(part["errors"])
        fa = part["failure_agreement"]
        lines += ["", f"Mean reward error: {part['mean_reward_error_points']:.2f} points; "
                      f"all trends agree: {part['trends_agree']}; failed parts: FE {fa['fe_failed']}, "
                      f"fast {fa['fast_failed']}, same verdict in {fa['agree']} runs", ""]
        if part.get("decisions"):
            lines += ["Decisions, all usable runs:", ""] + _decision_lines(part["decisions"]) + [""]
        if part.get("held_out"):
            ho = part["held_out"]
            hfa = ho["failure_agreement"]
            lines += [f"Held out of the fit ({ho['runs']} runs): mean reward error "
                      f"{ho['mean_reward_error_points']:.2f} points; failed parts: FE {hfa['fe_failed']}, "
                      f"fast {hfa['fast_failed']}, same verdict in {hfa['agree']} runs", ""]
            lines += _error_lines(ho["errors"])
            lines.append("")
            if ho.get("decisions"):
                lines += ["Decisions, held-out runs:", ""] + _decision_lines(ho["decisions"]) + [""]
            if ho.get("observation_shift"):
                lines += _shift_lines(ho["observation_shift"], "intact held-out runs")
        if part.get("observation_shift"):
            lines += _shift_lines(part["observation_shift"], "intact runs")
        bad = [t for t in part["trends"] if not t["agrees"]]
        for t in bad:
            fixed = {k: v for k, v in t.items() if k in ("friction", "action")}
            lines.append(f"- disagrees: d {t['quantity']} / d {t['variable']} at {fixed}: FE {t['fe_slope']:.4g}, "
                         f"fast {t['fast_slope']:.4g}")
        lines.append("")
    if report.get("observation_bias"):
        ob = report["observation_bias"]
        lines += [f"## observation bias (median FE - model over {ob['runs_used']} intact fitted runs, noise "
                  "sigmas, stages 1-5)", ""]
        lines += [f"- {name}: " + " / ".join(f"{v:+.1f}" for v in b) for name, b in ob["bias_sigma"].items()]
        lines.append("")
    if report.get("calibration"):
        lines += ["## fitted coefficients", "", "```", json.dumps(report["calibration"], indent=1), "```", ""]
    if report.get("mesh_convergence"):
        lines += ["## mesh convergence", "", "```", json.dumps(report["mesh_convergence"], indent=1), "```", ""]
    return "\n".join(lines) + "\n"


def parse_weights(items: Sequence[str]) -> dict[str, float]:
    """`GROUP=VALUE` items as residual-group weights; ValueError naming a bad one."""
    weights = {}
    for item in items:
        name, sep, value = item.partition("=")
        if not sep or name not in CALIBRATION_WEIGHTS:
            raise ValueError(f"--weight {item!r}: expected GROUP=VALUE with GROUP one of "
                             f"{', '.join(CALIBRATION_WEIGHTS)}")
        try:
            weight = float(value)
        except ValueError:
            weight = math.nan
        if not (math.isfinite(weight) and weight >= 0):
            raise ValueError(f"--weight {item!r}: the weight must be a finite number >= 0")
        weights[name] = weight
    return weights


def main_validate(argv: Sequence[str] | None = None) -> int:
    """CLI `morl-fe-validate`: compare (and optionally calibrate) the fast model against the FE dataset."""
    parser = argparse.ArgumentParser(description="validate the fast model against the FE dataset")
    parser.add_argument("--data", default="data/fe", help="dataset directory (runs.jsonl)")
    parser.add_argument("--out", default="data/fe/validation", help="report directory")
    parser.add_argument("--process-config", default=None, help="fast-model config YAML to start from")
    parser.add_argument("--calibrate", action="store_true", help="fit the fast model's calibration coefficients")
    parser.add_argument("--calibrated-out", default=None,
                        help="where --calibrate writes the fitted config (default DATA/calibrated.yaml)")
    parser.add_argument("--fit-kinds", default="constant,random",
                        help="run kinds the calibration fits (comma-separated); the others are its held-out test")
    parser.add_argument("--starts", type=int, default=4, help="calibration: local fits from this many starts")
    parser.add_argument("--calibrated", default=None,
                        help="report this fitted process config (YAML) as the calibrated model instead of fitting; "
                             "the runs its '# Fitted runs:' header does not list are its held-out test")
    parser.add_argument("--hold-out", default=None,
                        help="regular expression: runs whose id matches stay out of the fit (held-out test)")
    parser.add_argument("--fit-from", default=None,
                        help="calibration: start from this process config's coefficients (e.g. the last fit)")
    parser.add_argument("--global-iterations", type=int, default=40,
                        help="calibration: generations of the global search before the local fits (0 = none)")
    parser.add_argument("--observation-bias-out", default=None,
                        help="fit the calibrated model's observation bias on its fitted runs, write that "
                             "config (YAML) here and report it as the calibrated model")
    parser.add_argument("--fit-runs-of", default=None, metavar="FITTED_YAML",
                        help="calibration: fit the runs that this fitted config's '# Fitted runs:' header lists "
                             "(the same split as that fit)")
    parser.add_argument("--profile-observation-bias", action="store_true",
                        help="calibration: match the observables up to a constant per stage, which the "
                             "observation bias takes up (--observation-bias-out)")
    parser.add_argument("--weight", action="append", default=[], metavar="GROUP=VALUE",
                        help="calibration: weight of one residual group (CALIBRATION_WEIGHTS); repeatable")
    args = parser.parse_args(argv)
    try:
        from sim_node.process import ProcessConfig

        config = ProcessConfig.from_yaml(args.process_config) if args.process_config else None
        calibrated = ProcessConfig.from_yaml(args.calibrated) if args.calibrated else None
        fit_from = ProcessConfig.from_yaml(args.fit_from) if args.fit_from else None
        if fit_from is not None and not args.calibrate:
            raise ValueError("--fit-from starts a calibration: give --calibrate too")
        weights = parse_weights(args.weight)
        if weights and not args.calibrate:
            raise ValueError("--weight sets a calibration: give --calibrate too")
        if (args.fit_runs_of or args.profile_observation_bias) and not args.calibrate:
            raise ValueError("--fit-runs-of and --profile-observation-bias set a calibration: give --calibrate too")
        fitted_runs = fitted_runs_of(args.calibrated) if args.calibrated else None
        if args.fit_runs_of:
            fitted_runs = fitted_runs_of(args.fit_runs_of)
            if fitted_runs is None:
                raise ValueError(f"--fit-runs-of {args.fit_runs_of}: the file has no '{FITTED_RUNS_HEADER}' header")
        calibrated_out = (args.calibrated_out or str(Path(args.data) / "calibrated.yaml")) if args.calibrate else None
        report = validate(args.data, args.out, config, args.calibrate, calibrated_out,
                          n_starts=args.starts, fit_kinds=tuple(k for k in args.fit_kinds.split(",") if k),
                          global_iterations=args.global_iterations, calibrated_config=calibrated,
                          start_config=fit_from, hold_out=args.hold_out, weights=weights or None,
                          fitted_runs=fitted_runs, observation_bias_path=args.observation_bias_out,
                          profile_observation_bias=args.profile_observation_bias)
    except (fem.FemError, ValueError, OSError) as exc:
        print(f"morl-fe-validate: {exc}", file=sys.stderr)
        return 2
    print(_markdown(report))
    return 0


if __name__ == "__main__":
    sys.exit(main_dataset())
