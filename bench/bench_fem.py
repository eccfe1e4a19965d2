"""FE backend cost: wall time and increments per full run (from the committed dataset), the cost of a
first-time stage-wise episode through the prefix cache, and the fast model's time for the same runs."""
from __future__ import annotations

import argparse
import json
import time
from pathlib import Path

import numpy as np

from sim_node import fem, fem_validation

ROOT = Path(__file__).resolve().parents[1]


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--data", default=str(ROOT / "data" / "fe" / "cax8"), help="FE dataset (default data/fe/cax8)")
    args = parser.parse_args()
    rows = [r for r in fem_validation.load_runs(args.data) if r["kind"] != "mesh_check"]
    ok = [r for r in rows if fem_validation.solved(r)]  # torn parts are solved runs too
    stroke = np.asarray(fem.FemConfig().process.stroke_mm)
    wall = np.array([r["wall_s"] for r in ok]) if ok else np.array([np.nan])
    increments = np.array([r["increments"] for r in ok]) if ok else np.array([np.nan])
    start = time.perf_counter()
    if ok:
        fem_validation.fast_model_results(ok)
    fast_s = time.perf_counter() - start
    figures = {
        "dataset": str(Path(args.data).resolve().relative_to(ROOT)) if Path(args.data).resolve().is_relative_to(ROOT)
        else args.data,
        "fe_runs": len(rows), "fe_solver_failures": len(rows) - len(ok), "fe_torn": sum(bool(r["failed"]) for r in ok),
        "fe_full_run_wall_s_mean": float(np.mean(wall)), "fe_full_run_wall_s_max": float(np.max(wall)),
        "fe_full_run_increments_mean": float(np.mean(increments)),
        # A first-time episode re-solves each prefix (no working restart): stroke 2+7+13+19+25 mm.
        "first_episode_cost_in_full_runs": float(stroke.sum() / stroke[-1]),
        "fast_model_s_for_same_runs": fast_s,
        "fe_over_fast_time_ratio": float(np.sum(wall) / fast_s) if ok and fast_s > 0 else float("nan"),
    }
    for key, value in figures.items():
        print(f"{key}: {value:.4g}" if isinstance(value, float) else f"{key}: {value}")
    out = ROOT / "bench" / "results" / "fem.json"
    out.parent.mkdir(parents=True, exist_ok=True)
    out.write_text(json.dumps(figures, indent=1) + "\n")


if __name__ == "__main__":
    main()
