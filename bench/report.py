"""Write docs/benchmarks.md from bench/results/*.json: every figure, and the machine it was measured on.

    python bench/report.py                      # bench/results -> docs/benchmarks.md
    python bench/report.py --check              # exit 1 when docs/benchmarks.md is out of date
    python bench/report.py --results DIR --out FILE

Every JSON in the results folder gets a row in the index table and a section with all its figures
(numbers, strings and short lists; long series are counted, not printed). A JSON without a
``"machine"`` entry (``bench/machine.py`` writes one) is listed as "machine not recorded", with
whatever machine facts it does hold (core count, torch version, load). The output depends on the
JSON files only, so ``--check`` can tell whether the page matches them.
"""

from __future__ import annotations

import argparse
import json
import math
import os
import sys
from collections.abc import Callable
from dataclasses import dataclass
from pathlib import Path
from typing import Any

ROOT = Path(__file__).resolve().parents[1]
DEFAULT_RESULTS = ROOT / "bench" / "results"
DEFAULT_OUT = ROOT / "docs" / "benchmarks.md"
NOT_RECORDED = "machine not recorded"
MAX_LIST = 12  # longer lists are series (per-window samples): counted, not printed
# Top-level keys that describe the machine when a JSON has no "machine" entry.
MACHINE_HINTS = ("cpu_count", "torch", "niceness", "load_average_1min")


def _get(path: str) -> Callable[[dict], Any]:
    def pick(data: dict) -> Any:
        node: Any = data
        for part in path.split("."):
            if not isinstance(node, dict) or part not in node:
                return None
            node = node[part]
        return node

    return pick


def _row_where(list_key: str, match: dict[str, Any], path: str) -> Callable[[dict], Any]:
    def pick(data: dict) -> Any:
        for row in data.get(list_key) or []:
            if isinstance(row, dict) and all(row.get(k) == v for k, v in match.items()):
                return _get(path)(row)
        return None

    return pick


def _worst_mean(path: str) -> Callable[[dict], Any]:
    """A summary's worst and mean (bench_learning's per-seed summaries) as one "worst / mean" figure."""
    def pick(data: dict) -> Any:
        node = _get(path)(data)
        if not isinstance(node, dict) or "worst" not in node or "mean" not in node:
            return None
        return f"{node['worst']:.3f} / {node['mean']:.3f}"

    return pick


LEARNING_SPREADS = {"beta_3_15": "Beta(3, 15)", "beta_1_75_5": "Beta(1.75, 5)"}
LEARNING_WEIGHTS = ("9_1", "8_2", "5_5", "2_8")
BHF_INPUT = "defaults with the BHF input (action_input: bhf)"
NO_CAUTION = "defaults with pessimism 0"  # the learners of runs whose recorded configs have pessimism 0 or none
NETS_50_3 = "defaults with 50 x 50 networks at stages 2-4 and ensembles of 3"  # recorded ensemble 3, 50 x 50


def learning_rows(labels: dict[str, str]) -> list[tuple[str, Callable[[dict], Any], str]]:
    """bench_learning's worst / mean per configuration (``labels``: config name -> what it is), spread, weight."""
    return [("process", _get("process_config"), "")] + [
        (
            f"{label}, greedy H / clairvoyant oracle, worst / mean of 8 seeds, w = ({w.replace('_', ', ')}), "
            f"friction {spread}",
            _worst_mean(f"results.{config}.{key}.w_{w}.fraction_of_clairvoyant"),
            "",
        )
        for config, label in labels.items()
        for key, spread in LEARNING_SPREADS.items()
        for w in LEARNING_WEIGHTS
    ]


# The figures the README's summary quotes, by results file: (label, how to read it, unit).
HEADLINES: dict[str, list[tuple[str, Callable[[dict], Any], str]]] = {
    "sim": [
        ("simulator, episode-stages per wall second, batch 10,000", _get("episode_stages_per_s_batch_10000"), ""),
        ("simulator, episode-stages per CPU second, batch 10,000", _get("episode_stages_per_cpu_s_batch_10000"), ""),
        ("full enumeration, 7^5 schedules x 10 friction levels", _get("full_enumeration_s"), "s"),
    ],
    "learner": [
        *(
            (f"retraining the 5 networks, {label}, |D| = {n} episodes (median)", _get(f"{key}.{n}.median_s"), "s")
            for key, label in (("retrain_time", "defaults"), ("retrain_time_paper", "paper preset"))
            for n in (250, 1000, 4000)
        ),
        (
            "off-policy greedy H after 1000 episodes / clairvoyant oracle, w = (5, 5)",
            _get("quality.variants.morl_off_policy.oracle_fraction_mean"),
            "",
        ),
        (
            "on-policy greedy H after 1000 episodes / clairvoyant oracle, w = (5, 5)",
            _get("quality.variants.morl_on_policy.oracle_fraction_mean"),
            "",
        ),
    ],
    "learning": learning_rows({"default": "defaults", "paper": "paper preset"}),
    "learning_action_input_bhf": learning_rows({"action_input_bhf": BHF_INPUT}),
    # these runs' "default" fed the BHF: their recorded configs name no action_input
    "learning_handfit": learning_rows({"default": BHF_INPUT, "paper": "paper preset"}),
    "learning_exploration": learning_rows({"default": BHF_INPUT, "epsilon0_0.3": f"{BHF_INPUT} and epsilon0 0.3"}),
    "learning_exploration_bonus": learning_rows({"default": NO_CAUTION,
                                                 "exploration_bonus_1": f"{NO_CAUTION} and exploration_bonus 1",
                                                 "exploration_bonus_3": f"{NO_CAUTION} and exploration_bonus 3"}),
    "learning_learning_rate_1": learning_rows({"default": NO_CAUTION,
                                               "learning_rate_1": f"{NO_CAUTION} and learning_rate 1"}),
    "learning_learning_rate_0_85": learning_rows({"learning_rate_0_85": f"{NO_CAUTION} and learning_rate 0.85"}),
    "learning_decision_runs_fit": learning_rows({"default": f"{NO_CAUTION}, on the default fit at full precision"}),
    "learning_pessimism": learning_rows({f"pessimism_{p}": f"defaults with pessimism {p.replace('_', '.')}"
                                         for p in ("0_5", "1", "2")}),
    "learning_pessimism_0_5": learning_rows({"default": NO_CAUTION, "pessimism_0_5": NETS_50_3}),
    "learning_5_5_seeds_108_115": learning_rows({"default": f"{NETS_50_3}, seeds 108-115"}),
    "learning_5_5_seeds_108_115_late_nets_20": learning_rows({"default": "defaults, seeds 108-115"}),
    "learning_pessimism_5_5": learning_rows({"default": NO_CAUTION, "pessimism_0_5": NETS_50_3,
                                             "pessimism_1": "defaults with pessimism 1",
                                             "learning_rate_1": f"{NO_CAUTION} and learning_rate 1"}),
    "learning_networks_5_5": learning_rows({"default": NETS_50_3, "ensemble_5": f"{NETS_50_3}, 5 members",
                                            "early_nets_20_50": f"{NETS_50_3}, 20 and 50 x 50 at stages 0-1",
                                            "early_nets_20_50_ensemble_5": f"{NETS_50_3}, 20 and 50 x 50 at "
                                                                           "stages 0-1, 5 members"}),
    "learning_late_nets_20_5_5": learning_rows({"late_nets_20": "20 x 20 networks at stages 2-4, ensembles of 3",
                                                "late_nets_20_ensemble_5": "defaults (20 x 20 networks at stages "
                                                                           "2-4, ensembles of 5)"}),
    "learning_late_nets_20_ensemble_5": learning_rows({"late_nets_20_ensemble_5": "defaults (20 x 20 networks "
                                                                                  "at stages 2-4, ensembles of 5)"}),
    "learning_wide_9_1": learning_rows({"default": NO_CAUTION, "lbfgs_75": f"{NO_CAUTION} and 75 L-BFGS steps",
                                        "lbfgs_400": f"{NO_CAUTION} and 400 L-BFGS steps",
                                        "ensemble_5": f"{NO_CAUTION} and ensembles of 5",
                                        "late_nets_100_ensemble_5": f"{NO_CAUTION}, 100 x 100 late networks, "
                                                                    "ensembles of 5",
                                        "retrain_every_25": f"{NO_CAUTION} and retraining every 25 episodes",
                                        "learning_rate_1": f"{NO_CAUTION} and learning_rate 1"}),
    "study": [
        ("batched L-BFGS against the autograd fit, K = 32, N = 1000", _get("training_K32_N1000.speedup"), "x"),
        ("batched L-BFGS, executed share of 1-thread matmul FLOP/s", _get("training_fraction_of_matmul_1_thread"), ""),
        (
            "batched vs one by one, K = 32, N = 100",
            _row_where("batched_vs_one_by_one", {"K": 32, "N": 100}, "new.speedup"),
            "x",
        ),
        (
            "batched vs one by one, K = 32, N = 1000",
            _row_where("batched_vs_one_by_one", {"K": 32, "N": 1000}, "new.speedup"),
            "x",
        ),
        ("study, quick preset (30 experiments, 5 variants), 2 workers", _get("quick_preset.wall_s_measured"), "s"),
        (
            "study with all 5 variants x 100 experiments, estimated (balanced, slice-calibrated)",
            _get("full_study_slice_calibrated_balanced_h"),
            "h",
        ),
    ],
    "ros_latency": [
        (
            "decision latency over DDS, p50, idle (thread retrain)",
            _get("thread.decision_latency_idle_ms.p50_ms_median"),
            "ms",
        ),
        (
            "decision latency over DDS, p99, idle (thread retrain)",
            _get("thread.decision_latency_idle_ms.p99_ms_median"),
            "ms",
        ),
        (
            "decision latency over DDS, p99, while retraining (thread)",
            _get("thread.decision_latency_retraining_ms.p99_ms_median"),
            "ms",
        ),
        (
            "decision latency over DDS, p99, while retraining (worker process)",
            _get("process.decision_latency_retraining_ms.p99_ms_median"),
            "ms",
        ),
        ("end to end over DDS (thread retrain)", _get("thread.episodes_per_s"), "episodes/s"),
        ("MCAP log per episode", _get("thread.mcap_bytes_per_episode"), "bytes"),
    ],
    "soak": [
        ("soak: episodes complete in the log", _get("log.complete_episodes"), ""),
        ("soak: episodes discarded", _get("log.discarded"), ""),
        (
            "soak: agent RSS growth per episode (episode 500 to the end)",
            _get("memory.growth_bytes_per_episode"),
            "bytes",
        ),
        ("soak: open file descriptors after warm-up, max", _get("fds.max_after_warm"), ""),
        ("soak: decision p99, no retrain running", _get("latency_p99_ms.run_p99_idle"), "ms"),
        ("soak: decision p99, retrain running", _get("latency_p99_ms.run_p99_retraining"), "ms"),
    ],
    "burst": [
        ("burst: weights messages sent", _get("messages_sent"), ""),
        ("burst: last weights confirmed after the burst", _get("confirmation_after_burst_s"), "s"),
        ("burst: decision p99", _get("decision_p99_ms"), "ms"),
    ],
    "episode_log": [
        ("MCAP, chunk per episode, zstd", _get("chunk_per_episode_zstd_fsync.bytes_per_episode"), "bytes/episode"),
        ("MCAP write with fsync", _get("chunk_per_episode_zstd_fsync.write_ms_per_episode"), "ms/episode"),
        ("MCAP write without fsync", _get("chunk_per_episode_zstd.write_ms_per_episode"), "ms/episode"),
    ],
    "log_rotation": [
        ("MCAP writer memory per episode, one file", _get("one_file.writer_bytes_per_episode"), "bytes"),
        (
            "MCAP writer memory per episode, a new part every 500",
            _get("rotate_every_500.writer_bytes_per_episode"),
            "bytes",
        ),
    ],
    "fem": [
        ("CalculiX full run (5 stages, 25 mm), mean", _get("fe_full_run_wall_s_mean"), "s"),
        ("CalculiX full run, max", _get("fe_full_run_wall_s_max"), "s"),
        ("CalculiX first episode on the FE backend, in full runs", _get("first_episode_cost_in_full_runs"), ""),
        ("CalculiX time / fast model time, same runs", _get("fe_over_fast_time_ratio"), "x"),
    ],
}


def format_value(value: Any) -> str:
    """A figure as the page prints it: 4 significant digits, thousands separated from 10,000 on."""
    if isinstance(value, bool):
        return "true" if value else "false"
    if isinstance(value, int):
        return f"{value:,}" if abs(value) >= 10_000 else str(value)
    if isinstance(value, float):
        if not math.isfinite(value):
            return str(value)
        if value == int(value) and abs(value) < 10_000:
            return str(int(value))
        if abs(value) >= 10_000:
            return f"{value:,.0f}"
        if abs(value) >= 1e-3:
            return f"{value:.4g}"
        return f"{value:.3g}"
    if value is None:
        return "null"
    if isinstance(value, list):
        return "[" + ", ".join(format_value(v) for v in value) + "]"
    return str(value).replace("|", "\\|").replace("\n", " ")  # one table cell


def flatten(node: Any, prefix: str = "") -> list[tuple[str, str]]:
    """(dotted key, printed value) for every figure under ``node``; long series are counted."""
    if isinstance(node, dict):
        rows: list[tuple[str, str]] = []
        for key, value in node.items():
            rows += flatten(value, f"{prefix}.{key}" if prefix else str(key))
        return rows
    if isinstance(node, list):
        if len(node) > MAX_LIST:
            return [(prefix, f"a series of {len(node)} entries (in the JSON)")]
        if any(isinstance(v, (dict, list)) for v in node):
            rows = []
            for i, value in enumerate(node):
                rows += flatten(value, f"{prefix}[{i}]")
            return rows
    return [(prefix, format_value(node))]


def describe_machine(data: Any) -> str:
    """Where a results file was measured, from its ``"machine"`` entry (or the facts it holds)."""
    machine = data.get("machine") if isinstance(data, dict) else None
    if isinstance(machine, dict):
        parts = [str(machine.get("cpu_model", "unknown CPU"))]
        if machine.get("cpu_count") is not None:
            cores = f"{machine['cpu_count']} cores"
            usable = machine.get("usable_cpus")
            if usable is not None and usable != machine["cpu_count"]:
                cores += f" ({usable} usable)"
            parts.append(cores)
        for key, label in (("arch", ""), ("os", ""), ("python", "Python "), ("torch", "torch "), ("numpy", "numpy ")):
            if machine.get(key):
                parts.append(f"{label}{machine[key]}")
        return format_value(", ".join(parts))
    if isinstance(machine, str) and machine.strip():
        return format_value(machine.strip())
    hints = [
        f"{key} {format_value(data[key])}"
        for key in MACHINE_HINTS
        if isinstance(data, dict) and key in data and not isinstance(data[key], (dict, list))
    ]
    return NOT_RECORDED + (f" (recorded: {', '.join(hints)})" if hints else "")


def describe_code(data: Any) -> str:
    """The commit a results file's benchmark started from (``bench/machine.py``'s ``"code"``), or ""."""
    code = data.get("code") if isinstance(data, dict) else None
    if not isinstance(code, dict) or not code.get("commit"):
        return ""
    shown = f"commit {str(code['commit'])[:12]}"
    return shown + (" with local changes" if code.get("modified") else "")


@dataclass
class ResultsFile:
    name: str
    path: Path
    data: Any
    error: str = ""


def load_results(results_dir: Path) -> list[ResultsFile]:
    files = []
    for path in sorted(results_dir.glob("*.json")):
        try:
            files.append(ResultsFile(path.stem, path, json.loads(path.read_text())))
        except (OSError, UnicodeDecodeError, json.JSONDecodeError) as exc:
            files.append(ResultsFile(path.stem, path, None, f"unreadable: {exc}"))
    return files


def _link(target: Path, out: Path) -> str:
    return Path(os.path.relpath(target.resolve(), out.resolve().parent)).as_posix()


def _shown(target: Path) -> str:
    try:
        return target.resolve().relative_to(ROOT).as_posix()
    except ValueError:
        return target.name


def render(files: list[ResultsFile], out: Path) -> str:
    lines = [
        "# Measured figures",
        "",
        "Generated by `python bench/report.py` from `bench/results/*.json`; do not edit it by hand. Each",
        "benchmark (`make bench` runs them all) prints its figures and writes its JSON; rerun the report",
        "afterwards (`python bench/report.py --check` tells whether this page is up to date). Single figures",
        "from a shared machine vary between runs; ratios measured side by side in one run are the robust part.",
        "A file's section names the commit its benchmark started from where the file records it (a learned",
        "policy changes with any change to the code or its random streams, so a learning result is reproduced",
        "from its own commit and command).",
        "",
        "## Where each figure was measured",
        "",
        "| results file | written by | machine | figures |",
        "| --- | --- | --- | --- |",
    ]
    for f in files:
        script = writer_script(f.name)
        writer = f"`{_shown(script)}`" if script else "-"
        machine = describe_machine(f.data) if not f.error else f.error
        count = len(flatten(f.data)) if not f.error else 0
        lines.append(f"| [{f.path.name}]({_link(f.path, out)}) | {writer} | {machine} | {count} |")
    lines += ["", "## Headline figures", "", "| figure | value | results file | machine |", "| --- | --- | --- | --- |"]
    order = {name: i for i, name in enumerate(HEADLINES)}
    for f in sorted(files, key=lambda f: order.get(f.name, len(order))):
        if f.error or not isinstance(f.data, dict):
            continue
        for label, pick, unit in HEADLINES.get(f.name, []):
            value = pick(f.data)
            if value is None:
                continue
            shown = format_value(value) + (f" {unit}" if unit and unit != "x" else unit)
            lines.append(f"| {format_value(label)} | {shown} | {f.path.name} | {describe_machine(f.data)} |")
    lines += ["", "## All figures, by results file", ""]
    for f in files:
        lines += [f"### {f.name} ([{f.path.name}]({_link(f.path, out)}))", ""]
        if f.error:
            lines += [f"Not read: {f.error}.", ""]
            continue
        rows = flatten(f.data)
        lines += [f"Measured on: {describe_machine(f.data)}.", ""]
        code = describe_code(f.data)
        if code:
            lines += [f"Code: {code}.", ""]
        lines += [
            f"<details><summary>{len(rows)} figures</summary>",
            "",
            "| figure | value |",
            "| --- | --- |",
        ]
        lines += [f"| `{key}` | {value} |" for key, value in rows]
        lines += ["", "</details>", ""]
    return "\n".join(lines).rstrip() + "\n"


def writer_script(name: str) -> Path | None:
    """The bench script that writes results ``name``: bench_<name>.py, or that of its longest prefix
    (learning_zero_shot.json is bench_learning.py's second part)."""
    parts = name.split("_")
    for n in range(len(parts), 0, -1):
        script = ROOT / "bench" / f"bench_{'_'.join(parts[:n])}.py"
        if script.exists():
            return script
    return None


def main(argv: list[str] | None = None) -> int:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--results", type=Path, default=DEFAULT_RESULTS, help="folder of benchmark JSON files")
    parser.add_argument("--out", type=Path, default=DEFAULT_OUT, help="the page to write")
    parser.add_argument("--check", action="store_true", help="write nothing; exit 1 when the page is out of date")
    args = parser.parse_args(argv)
    if not args.results.is_dir():
        print(f"report: results folder {args.results} does not exist", file=sys.stderr)
        return 2
    files = load_results(args.results)
    if not files:
        print(f"report: no *.json in {args.results}", file=sys.stderr)
        return 2
    page = render(files, args.out)
    if args.check:
        current = args.out.read_text() if args.out.exists() else ""
        if current != page:
            print(f"report: {args.out} is out of date; run python bench/report.py", file=sys.stderr)
            return 1
        return 0
    args.out.parent.mkdir(parents=True, exist_ok=True)
    args.out.write_text(page)
    print(f"report: {len(files)} results files -> {args.out}")
    return 0


if __name__ == "__main__":
    sys.exit(main())
