"""``replay`` / ``morl-replay``: read episode logs (live agent or batch study), say how much of each was
recovered, print the per-task summary table and write the paper's Fig. 3 and Fig. 5 as PNGs.

    morl-replay run.mcap [more.mcap ...] [--out DIR] [--bin 250] [--marker-every N --window N]
                [--reward-scale 10] [--summary-json PATH] [--no-figures]
    morl-replay --join run.mcap [...]     # one rotated run: run.mcap + run.part001.mcap + ... as one

Without ``--join`` every file is its own run. With ``--join`` the files are one run: each first file
brings its ``<stem>.partNNN.mcap`` parts from beside it (listing parts too is fine, each is read once);
episodes are merged by id (:func:`morl_control.log.merge_logs`); the recovery is reported per
file and in total.

Exit status: 0 when every log gave at least one complete episode, 1 otherwise (the reason is printed).
"""
from __future__ import annotations

import argparse
import json
import sys
from pathlib import Path
from typing import Sequence

from morl_control.log import LogContents, LogError, read_log, read_run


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
                             "parts; episodes merged by id, recovery per file and in total")
    return parser


def _positive(parser: argparse.ArgumentParser, name: str, value: float | None) -> None:
    if value is not None and not value > 0:
        parser.error(f"{name} must be positive, got {value}")


def main(argv: Sequence[str] | None = None) -> int:
    parser = build_parser()
    args = parser.parse_args(argv)
    for name in ("bin_size", "marker_every", "window", "reward_scale"):
        _positive(parser, "--" + name.replace("_", "-"), getattr(args, name))
    if not args.no_figures:  # matplotlib is slow to import: only when figures are wanted
        from morl_control.log.analysis import plot_expectation_deviation, plot_reward_trajectories
    from morl_control.log.analysis import EpisodeTable, format_summary_table, summaries_to_dict, task_summaries

    status = 0
    report: dict[str, dict] = {}
    runs: list[tuple[Path, LogContents]] = []
    if args.join:
        print("== joined run: " + " ".join(str(p) for p in args.logs))
        try:
            runs.append((args.logs[0], read_run(args.logs)))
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
