"""``replay`` / ``morl-replay``: read episode logs (live agent or batch study), say how much of each was
recovered, print the per-task summary table and write the paper's Fig. 3 and Fig. 5 as PNGs.

    morl-replay run.mcap [more.mcap ...] [--out DIR] [--bin 250] [--marker-every N --window N]
                [--reward-scale 10] [--summary-json PATH] [--no-figures]
    morl-replay --join run.mcap [...]     # one run: run.mcap, its parts and restart files, as one
    morl-replay --repair run.mcap [...]   # finish unfinished logs so that every MCAP reader opens them

Without ``--join`` every file is its own run. With ``--join`` the files are one run: each first file
brings its parts (``<stem>.partNNN.mcap``) and the restart files (``<stem>.N.mcap`` and their parts)
from beside it (listing them too is fine, each is read once); the files joined are named; episodes are
merged by id (:func:`morl_control.log.merge_logs`); the recovery is reported per file and in total.

``--repair`` writes a finished copy of each unfinished log under its name (the original kept as
``<name>.unfinished``, :func:`morl_control.log.repair_log`); with ``--join`` every file of the run.

Exit status: 0 when every log gave at least one complete episode (``--repair``: every file is finished),
1 otherwise (the reason is printed); 2 with one line when a file cannot be repaired.
"""
from __future__ import annotations

import argparse
import json
import sys
from collections.abc import Sequence
from pathlib import Path

from morl_control.log import LogContents, LogError, find_run_files, read_log, read_run, repair_log


def build_parser() -> argparse.ArgumentParser:
    parser = argparse.ArgumentParser(
        prog="morl-replay",
        description="Rebuild the episodes of MORL episode logs (MCAP), print a per-task summary and write "
                    "the reward-trajectory (Fig. 3) and expectation-deviation (Fig. 5) figures.")
    parser.add_argument("logs", nargs="+", type=Path, help="episode log files (.mcap)")
    parser.add_argument("--out", type=Path, default=None,
                        help="directory for the figures (default: next to each log)")
    parser.add_argument("--bin", type=int, default=250, dest="bin_size",
                        help="episodes per bin of the mean-H columns (default 250, as the paper's boxes)")
    parser.add_argument("--marker-every", type=int, default=None,
                        help="Fig. 3: a marker every N episodes of a task (default: 100, fewer for short tasks)")
    parser.add_argument("--window", type=int, default=None,
                        help="Fig. 3: episodes averaged per marker (default: twice --marker-every)")
    parser.add_argument("--reward-scale", type=float, default=10.0,
                        help="upper end of both reward terms (default 10, the simulator's scale)")
    parser.add_argument("--summary-json", type=Path, default=None, help="also write the summaries as JSON here")
    parser.add_argument("--no-figures", action="store_true", help="only print the summary")
    parser.add_argument("--join", action="store_true",
                        help="read the files as one rotated run: each first file brings its <stem>.partNNN "
                             "parts and its restart files (<stem>.N); episodes merged by id, recovery per file "
                             "and in total")
    parser.add_argument("--repair", action="store_true",
                        help="finish unfinished logs (killed writer, full disk) so that standard MCAP readers "
                             "open them; the original is kept as <name>.unfinished")
    return parser


def _repair(paths: Sequence[Path], join: bool) -> int:
    try:
        files: list[Path] = []
        for path in paths:
            for item in (find_run_files(path) if join and path.is_file() else [path]):
                if item not in files:
                    files.append(item)
        for path in files:
            before = path.stat() if path.exists() else None
            contents = read_log(repair_log(path))
            report = contents.recovery
            after = path.stat()
            if before is not None and (before.st_ino, before.st_mtime_ns) == (after.st_ino, after.st_mtime_ns):
                earlier = f", repaired earlier from {report.repaired_from}" if report.repaired_from else ""
                print(f"{path}: finished, nothing to repair ({report.complete_episodes} complete episodes{earlier})")
                continue
            dropped = (f", {len(report.incomplete_episodes)} incomplete episode(s) left out"
                       if report.incomplete_episodes else "")
            print(f"{path}: repaired, {report.complete_episodes} complete episodes{dropped}; "
                  f"the unfinished original is kept as {path.with_name(report.repaired_from)}")
    except (LogError, OSError) as exc:
        print(f"morl-replay: error: {exc}", file=sys.stderr)
        return 2
    return 0


def _positive(parser: argparse.ArgumentParser, name: str, value: float | None) -> None:
    if value is not None and not value > 0:
        parser.error(f"{name} must be positive, got {value}")


def main(argv: Sequence[str] | None = None) -> int:
    parser = build_parser()
    args = parser.parse_args(argv)
    for name in ("bin_size", "marker_every", "window", "reward_scale"):
        _positive(parser, "--" + name.replace("_", "-"), getattr(args, name))
    if args.repair:
        return _repair(args.logs, args.join)
    if not args.no_figures:  # matplotlib is slow to import: only when figures are wanted
        from morl_control.log.analysis import plot_expectation_deviation, plot_reward_trajectories
    from morl_control.log.analysis import EpisodeTable, format_summary_table, summaries_to_dict, task_summaries

    status = 0
    report: dict[str, dict] = {}
    runs: list[tuple[Path, LogContents]] = []
    if args.join:
        print("== joined run: " + " ".join(str(p) for p in args.logs))
        try:
            joined = read_run(args.logs)
            files = list(joined.metadata.get("morl_control.joined", {}).values())
            print(f"joined {len(files)} file(s): " + ", ".join(Path(f).name for f in files))
            runs.append((args.logs[0], joined))
        except LogError as exc:
            print(f"error: {exc}", file=sys.stderr)
            status = 1
    else:
        for path in args.logs:
            print(f"== {path}")
            try:
                runs.append((path, read_log(path)))
            except LogError as exc:
                print(f"error: {exc}", file=sys.stderr)
                status = 1
    for path, contents in runs:
        recovery = contents.recovery
        if contents.part_recoveries:
            for part in contents.part_recoveries:
                print(part.summary())
            print(f"in total ({len(contents.part_recoveries)} files): {recovery.complete_episodes} complete "
                  f"episodes, {'all finished cleanly' if recovery.finished else 'NOT all finished'}"
                  + (f", {len(recovery.incomplete_episodes)} incomplete" if recovery.incomplete_episodes else "")
                  + (f", {recovery.lost_chunks} damaged chunk(s)" if recovery.lost_chunks else ""))
            own = len(recovery.problems) - sum(len(part.problems) for part in contents.part_recoveries)
            for problem in recovery.problems[:own]:  # the join's own findings (per-file ones are above)
                print(f"  - {problem}")
        else:
            print(recovery.summary())
        table = EpisodeTable.from_log(contents)
        summaries = task_summaries(table, args.bin_size)
        print(f"weights changes: {len(contents.weights_changes)}, retrains: {len(contents.retrain_events)}")
        print(format_summary_table(summaries))
        entry = {"recovered_episodes": recovery.complete_episodes, "finished": recovery.finished,
                 "damaged": recovery.damaged, "incomplete_episodes": recovery.incomplete_episodes,
                 "tasks": summaries_to_dict(summaries), "figures": []}
        if contents.part_recoveries:
            entry["files"] = [{"path": r.path, "recovered_episodes": r.complete_episodes, "finished": r.finished,
                               "damaged": r.damaged, "incomplete_episodes": r.incomplete_episodes}
                              for r in contents.part_recoveries]
        if len(table) == 0:
            print("nothing to analyse: no complete episode in this log", file=sys.stderr)
            status = 1
        elif not args.no_figures:
            out_dir = args.out if args.out is not None else path.parent
            fig3 = plot_reward_trajectories(table, out_dir / f"{path.stem}_fig3_reward_trajectories.png",
                                            step=args.marker_every, window=args.window,
                                            reward_scale=args.reward_scale)
            fig5 = plot_expectation_deviation([table], out_dir / f"{path.stem}_fig5_expectation_deviation.png")
            entry["figures"] = [str(fig3), str(fig5)]
            print(f"figures: {fig3}\n         {fig5}")
        report[str(path)] = entry
    if args.summary_json is not None:
        args.summary_json.parent.mkdir(parents=True, exist_ok=True)
        args.summary_json.write_text(json.dumps(report, indent=2))
    return status


if __name__ == "__main__":
    sys.exit(main())
