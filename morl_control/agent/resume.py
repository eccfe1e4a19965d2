"""How an agent continues a run: its checkpoint (refused when another learner wrote it), the episodes its
last run logged after that checkpoint, and the logs a crash left unfinished."""
from __future__ import annotations

from pathlib import Path
from typing import TYPE_CHECKING, Any

import numpy as np

from morl_control.agent.episodes import applied_actions_of
from morl_control.agent.settings import AgentConfigError, learner_differences
from morl_interfaces.facts import same_levels

if TYPE_CHECKING:
    from morl_control.agent.core import AgentCore


def resume(core: AgentCore, path: Path, requested: Any) -> tuple[Any, list[Path]]:
    """The checkpoint's learner, refused when its settings differ from the parameters (unless told)."""
    from morl_control.learning.checkpoint import load_checkpoint
    from morl_control.learning.nfq import MorlNfq

    learner, extra = load_checkpoint(path, as_class=MorlNfq)
    differences = learner_differences(requested.to_dict(), learner.config.to_dict())
    if differences and not core.settings.take_checkpoint_learner:
        raise AgentConfigError(f"checkpoint {path} was written by another learner ({'; '.join(differences)}); "
                               f"start with matching parameters, -p take_checkpoint_learner:=true to run the "
                               f"checkpoint's learner, or another checkpoint_path")
    if differences:
        core.logger.warning(f"running the checkpoint's learner, not the parameters: {'; '.join(differences)}")
    levels = extra.get("bhf_levels_kN")
    if levels is not None and not same_levels(levels, core.levels_kN):
        raise AgentConfigError(f"checkpoint {path} learned BHF levels {levels} kN, the process has "
                               f"{list(core.levels_kN)} kN; use another checkpoint_path")
    core.last_learned_episode = int(extra.get("last_learned_episode", learner.episode_count - 1))
    core.highest_episode_seen = int(extra.get("highest_episode_seen", core.last_learned_episode))
    for episode in extra.get("discarded", []):
        core.discarded.add(int(episode))
    for episode in extra.get("unlogged", []):
        core.unlogged_learned.add(int(episode))
    core.unlogged_count = int(extra.get("unlogged_count", 0))
    core.logger.info(f"resumed from {path}: {learner.episode_count} episodes, {learner.dataset_size} "
                     f"episodes in the sample set")
    open_parts = [Path(p) for p in extra.get("open_log_paths", []) if p]
    if not open_parts and extra.get("log_path"):
        open_parts = [Path(extra["log_path"])]
    return learner, open_parts


def repair_unfinished_logs_in(core: AgentCore, folders: list[Path]) -> None:
    """Logs left unfinished by a crash (kill -9, power loss, a full disk) get a finished copy, so that
    standard readers open them; the original stays beside it as ``.unfinished``."""
    from morl_control.log import repair_unfinished_logs

    for folder in dict.fromkeys(folders):
        if folder.is_dir():
            repaired = repair_unfinished_logs(folder, on_error=lambda path, exc: core.logger.error(
                f"cannot repair the unfinished log {path}: {exc}"))
            for path in repaired:
                core.logger.warning(f"finished the log {path} that a previous run left unfinished "
                                    f"(original kept as {path.name}.unfinished)")


def recover_from_log(core: AgentCore, log_paths: list[Path]) -> bool:
    """Learn the episodes that the previous run completed after its last checkpoint (they are in the log
    parts it had open: the current one, and one still draining after a rotation), and mark the ones it
    left unfinished as discarded. True when a retrain is due."""
    from morl_control.log import LogError, read_log

    records, incomplete, summaries = {}, set(), []
    for log_path in log_paths:
        try:
            contents = read_log(log_path)
        except LogError as exc:
            core.logger.error(f"cannot recover episodes after the checkpoint: {exc}")
            continue
        records.update({r.episode: r for r in contents.episodes})
        incomplete |= set(contents.recovery.incomplete_episodes)
        summaries.append(contents.recovery.summary())
    retrain_due = False
    recovered = 0
    for episode in sorted(records):
        record = records[episode]
        if record.episode <= core.last_learned_episode or record.episode in core.discarded:
            continue
        weights = np.asarray(record.weights, dtype=float)
        if np.all(np.isfinite(weights)) and not np.array_equal(weights, core.learner.weights[0]):
            core.learner.set_weights(weights)
        applied = applied_actions_of(record.observations, record.actions, core.levels_kN)
        retrain_due |= bool(core.learner.record_episode(record.observations, applied, record.reward))
        core.last_learned_episode = record.episode
        recovered += 1
    core.highest_episode_seen = max(core.highest_episode_seen, core.last_learned_episode)
    core.weights = np.asarray(core.learner.weights[0], dtype=float)
    interrupted = sorted(e for e in incomplete - set(records) if e > core.last_learned_episode)
    names = ", ".join(str(path) for path in log_paths)
    for episode in interrupted:
        core.highest_episode_seen = max(core.highest_episode_seen, episode)
        core._mark_discarded(episode, f"interrupted: the previous agent run stopped inside it (incomplete in {names})")
    core.logger.info(f"recovered {recovered} episodes from {names} after the checkpoint; "
                     f"discarded interrupted episodes {interrupted}; {'; '.join(summaries)}")
    return retrain_due
