"""The agent's episode protocol, without ROS: decoded messages and the time in, commands and log out.

:class:`AgentCore` acts epsilon-greedy on each observation with :class:`~morl_control.learning.nfq.MorlNfq`,
assembles episodes (observations, decisions, result; DDS orders messages per topic only), checks every
message, discards episodes that cannot be learned from (timed out, joined late, interrupted, gaps) and
says why, learns each finished episode once it is in the log, retrains every ``retrain_every`` episodes
beside the loop, applies new weights at the next episode boundary, checkpoints, and on start resumes
from its checkpoint and the episodes its last run logged after it. The ROS node is a thin adapter:
it hands messages to ``on_*`` and publishes what ``publish`` receives.
"""
from __future__ import annotations

import json
import time
from collections.abc import Callable, Mapping, Sequence
from pathlib import Path
from typing import Any

import numpy as np

from morl_control.agent import latency
from morl_control.agent.episodes import EpisodeInProgress, RecentIds, applied_actions_of
from morl_control.agent.logbook import DEGRADED, Logbook, describe_failure
from morl_control.agent.resume import recover_from_log, repair_unfinished_logs_in, resume
from morl_control.agent.retrainer import Retrainer
from morl_control.agent.settings import AgentConfigError, AgentSettings, learner_config, learner_setting_name
from morl_control.agent.state_files import StateFileLock
from morl_interfaces.facts import N_STAGES, OBSERVATION_VALUE_FIELDS, REWARD_FIELDS, level_index, same_levels
from morl_interfaces.scalarization import WeightsError, check_weights
from morl_interfaces.topics import (
    ACTIVE_WEIGHTS,
    BHF_COMMAND,
    EPISODE_RESULT,
    OBSERVATION,
    Q_ESTIMATE,
    RETRAIN_EVENT,
    STATUS,
    WEIGHTS,
    TopicSpec,
)

MAX_AWAITING_RESULT = 4  # finished episodes kept while their result may still be in flight
DISCARDED_IN_CHECKPOINT = 1000
UNLOGGED_IN_CHECKPOINT = 10_000
STALL_FACTOR = 0.5  # a timer gap above this share of the timeout means the agent itself did not run
TIMEOUT_TICK_S = 0.25  # the period the node calls check_timeouts with

Publish = Callable[[TopicSpec, Mapping[str, float]], None]


class AgentCore:
    """The controller's protocol state. Not thread-safe: call it from one thread (the node's executor).

    Args:
        settings: the node's checked settings.
        learner_values: the learner parameters (``settings.learner_parameters`` names).
        levels_kN: the BHF levels of the press's process description.
        publish: sends one message (topic spec, field values).
        logger: ``debug``/``info``/``warning``/``error`` (rclpy's logger or :mod:`logging`'s).
        verifier: checks signed weights (``morl_interfaces.signing.WeightsVerifier``); None takes unsigned ones.
        clock: monotonic seconds; wall_ns: wall-clock ns (log stamps); both injectable for tests.
    """

    def __init__(self, settings: AgentSettings, learner_values: Mapping[str, Any], levels_kN: Sequence[float],
                 publish: Publish, logger: Any, verifier: Any = None, clock: Callable[[], float] = time.monotonic,
                 wall_ns: Callable[[], int] = time.time_ns, namespace: str = "/"):
        import torch

        from morl_control.learning.nfq import MorlNfq

        self.settings = settings
        self.levels_kN = tuple(float(x) for x in levels_kN)
        self.publish = publish
        self.logger = logger
        self.verifier = verifier
        self.clock = clock
        self.wall_ns = wall_ns
        self.namespace = namespace
        self.locks: list[StateFileLock] = []
        self.current: EpisodeInProgress | None = None
        self.awaiting_result: dict[int, EpisodeInProgress] = {}
        self.discarded = RecentIds()
        self.unlogged_learned = RecentIds(UNLOGGED_IN_CHECKPOINT)
        self.unlogged_count = 0
        self.last_learned_episode = -1  # observations of this id or older are stale
        self.highest_episode_seen = -1
        self.pending_weights: np.ndarray | None = None
        self.pending_source = ""
        self.weights_announced = False
        self.rejected_messages = 0
        self.duplicate_messages = 0
        self.discarded_episodes = 0
        self.stale_stream_reported = False
        self.conflicts_reported = RecentIds(100)
        self.retrain_count = 0
        self.last_retrain_end_s = 0.0
        self.last_retrain_duration_s = 0.0
        self.checkpoint_failure: str | None = None
        self.lineage_changed = False
        self.latency = latency.LatencyStats()
        self.last_tick_s = clock()
        self.closed = False

        requested = learner_config(learner_values)
        self.checkpoint = settings.checkpoint_path
        try:
            if self.checkpoint is not None:
                self.locks.append(StateFileLock(self.checkpoint, settings.node))
            replay_from: list[Path] = []
            if self.checkpoint is not None and settings.resume and self.checkpoint.exists():
                self.learner, replay_from = resume(self, self.checkpoint, requested)
            else:
                weights = check_weights(settings.w_infeed, settings.w_thickness)
                self.learner = MorlNfq(requested, weights=weights, seed=settings.seed)
            # Fixed once: the learner's per-call thread limit then never toggles the global setting
            # between the control thread and the retrain thread.
            torch.set_num_threads(self.learner.config.torch_threads)
            self.weights = np.asarray(self.learner.weights[0], dtype=float)
            # Plausible observation values: the normalizer's range widened by its width on both sides
            # (measurement noise leaves the nominal range a little; a factor of 3 is garbage).
            low = np.asarray(self.learner.normalizer.low, float)
            high = np.asarray(self.learner.normalizer.high, float)
            self.row_low, self.row_high = low - (high - low), high + (high - low)
            for stage in range(N_STAGES):  # warm torch up without touching the exploration stream
                self.learner.q_values(stage, np.zeros((1, 1, 4)))
            if settings.log_path is not None:
                self.locks.append(StateFileLock(settings.log_path, settings.node))
            folders = [p.parent for p in ([settings.log_path] if settings.log_path else []) + replay_from]
            repair_unfinished_logs_in(self, folders)
            self.log = Logbook(settings.log_path, self._log_metadata(), settings.log_fsync,
                               settings.log_rotate_episodes, logger, on_part_change=self._lineage_changed,
                               weights=lambda: (float(self.weights[0]), float(self.weights[1])),
                               namespace=namespace)
        except BaseException:
            self._release_locks()
            raise
        retrain_due = recover_from_log(self, replay_from) if replay_from else False
        self.save_checkpoint()  # the lineage (this log) is on disk before the first decision
        mode = ("process" if settings.retrain_mode == "process" else "thread") if settings.background_retrain \
            else "inline"
        self.retrainer = Retrainer(self.learner, mode, logger.error, clock)
        if retrain_due:
            self._start_retrain()

    # ------------------------------------------------------------------ start-up
    def _log_metadata(self) -> dict[str, dict[str, Any]]:
        return {"agent": self.settings.metadata(), "learner": self.learner.config.to_dict(),
                "process": {"bhf_levels_kN": list(self.levels_kN), "namespace": self.namespace}}

    def startup_summary(self) -> str:
        config = self.learner.config
        hidden = [list(h) for h in config.hidden_layers]
        return (f"agent ready: learner {config.variant}/{config.update} ({learner_setting_name(config)}), "
                f"state {config.state}, ensemble {config.ensemble}, hidden {hidden}, "
                f"retrain every {config.retrain_every}, weights {self.weights.tolist()}, "
                f"levels {list(self.levels_kN)} kN, log {self.log.path or 'none'}, "
                f"checkpoint {self.checkpoint or 'none'}")

    def check_press_description(self, description: Mapping[str, Any]) -> None:
        """A press's latched description; AgentConfigError when its BHF levels are not this agent's."""
        levels = [float(x) for x in description.get("bhf_levels_kN", [])]
        if not same_levels(levels, self.levels_kN):
            raise AgentConfigError(f"press {description.get('node', '?')} uses BHF levels {levels} kN, this agent "
                                   f"{list(self.levels_kN)} kN: give both the same process_config_path")
        stages = int(description.get("n_stages", N_STAGES))
        if stages != N_STAGES:
            raise AgentConfigError(f"press {description.get('node', '?')} runs {stages} stages, this agent {N_STAGES}")

    # ------------------------------------------------------------------ messages
    def on_weights(self, values: Mapping[str, float], source: str = "morl/weights") -> str | None:
        """New weights, in force from the next episode; the reason when they are refused (None: taken)."""
        try:
            if self.verifier is not None:
                w_infeed, w_thickness = self.verifier.verify(values)
            else:
                w_infeed, w_thickness = values["w_infeed"], values["w_thickness"]
            weights = check_weights(w_infeed, w_thickness)
        except (ValueError, WeightsError) as exc:  # SignatureError is a ValueError too
            return self._reject(f"weights from {source}", str(exc))
        self._log(WEIGHTS, {"w_infeed": float(weights[0]), "w_thickness": float(weights[1])})
        self.pending_weights = weights
        self.pending_source = source
        self.logger.info(f"weights {weights.tolist()} received from {source}; they apply from the next episode")
        return None

    def on_observation(self, obs: Mapping[str, float], received_ns: int | None = None) -> None:
        received_ns = time.perf_counter_ns() if received_ns is None else received_ns
        episode, stage = int(obs["episode"]), int(obs["stage"])
        if stage > N_STAGES:
            self._reject("observation", f"stage {stage} is beyond the last observation {N_STAGES}")
            return
        row = np.array([obs[f] for f in OBSERVATION_VALUE_FIELDS], dtype=float)
        problem = self.row_problem(stage, row)
        if problem is not None:
            self._reject("observation", f"episode {episode} stage {stage}: {problem}")
            return
        if episode <= self.last_learned_episode:
            self._reject_stale(episode)
            return
        self.stale_stream_reported = False
        record = self.current if self.current is not None and self.current.episode == episode else None
        if record is None and episode in self.awaiting_result:
            self.duplicate_messages += 1  # its final observation is in; anything more is a repeat
            return
        if record is None:
            current = self.current
            if current is not None and not current.finished and not current.has_observation(N_STAGES):
                self._reject("observation", f"episode {episode} stage {stage} while episode {current.episode} "
                                            f"is at stage {current.latest_stage}; waiting for it to end or to "
                                            f"time out after {self.settings.episode_timeout_s:g} s")
                return
            record = self._begin_episode(episode, stage)
        if record.finished:
            self.duplicate_messages += 1
            return
        now = self.clock()
        if record.has_observation(stage):
            if not np.allclose(record.observations[stage], row, rtol=1e-12, atol=0.0):
                self._reject_conflicting(episode, stage)
                return
            # The press re-sends a pending observation; answer with the decision already taken.
            self.duplicate_messages += 1
            record.last_message_s = now
            if stage < N_STAGES and record.actions[stage] >= 0:
                self.publish(BHF_COMMAND, {"episode": episode, "stage": stage,
                                           "bhf_kN": self.levels_kN[record.actions[stage]]})
            return
        if stage < record.latest_stage:
            self._reject("observation", f"episode {episode} stage {stage} arrived after stage {record.latest_stage}")
            return
        if stage > record.latest_stage + 1 and episode not in self.discarded:
            self._mark_discarded(episode, f"observations {record.latest_stage + 1}..{stage - 1} never arrived")
        record.observations[stage] = row
        record.latest_stage = stage
        record.last_message_s = now
        if stage < N_STAGES:
            decision = self.learner.act(stage, row)
            command = {"episode": episode, "stage": stage, "bhf_kN": self.levels_kN[int(decision.action)]}
            self.publish(BHF_COMMAND, command)
            self.latency.record(time.perf_counter_ns() - received_ns, self.retrainer.running)
            record.actions[stage] = int(decision.action)
            q_vector = np.asarray(decision.q_vector, dtype=float).reshape(-1)
            self._log(OBSERVATION, obs)
            self._log(BHF_COMMAND, command)
            self._log(Q_ESTIMATE, {"episode": episode, "stage": stage, "action": int(decision.action),
                                   "q_infeed": float(q_vector[0]), "q_thickness": float(q_vector[1]),
                                   "q_scalarized": float(decision.q_scalarized),
                                   "epsilon": float(decision.epsilon), "explored": int(bool(decision.explored))})
        else:
            self._log(OBSERVATION, obs)
            if record.result is not None:  # the result overtook the final observation
                self._finish_episode(record)

    def on_result(self, result: Mapping[str, float]) -> None:
        episode = int(result["episode"])
        problem = self.result_problem(result)
        if problem is not None:
            self._reject("episode result", f"episode {episode}: {problem}")
            return
        # The result of episode e may arrive after the first observation of e + 1 (finished episodes
        # wait for it) or before e's final observation.
        record = self.current if self.current is not None and self.current.episode == episode \
            else self.awaiting_result.get(episode)
        if record is None or record.finished or record.result is not None:
            self._reject("episode result", f"result for episode {episode}, which is not in progress")
            return
        record.result = dict(result)
        record.last_message_s = self.clock()
        self._log(EPISODE_RESULT, result)
        if record.has_observation(N_STAGES):
            self._finish_episode(record)

    def row_problem(self, stage: int, row: np.ndarray) -> str | None:
        """Why an observation row is implausible, or None."""
        for name, value, low, high in zip(OBSERVATION_VALUE_FIELDS, row, self.row_low, self.row_high, strict=True):
            if not low <= value <= high:
                return f"{name} = {value:g} is outside the plausible range [{low:g}, {high:g}]"
        if stage > 0 and level_index(float(row[3]), self.levels_kN) is None:
            return f"bhf_applied_kN = {row[3]:g} is not one of the BHF levels {list(self.levels_kN)}"
        return None

    def result_problem(self, result: Mapping[str, float]) -> str | None:
        """Why an episode result is implausible, or None."""
        scale = float(self.learner.config.reward_scale)
        for name in REWARD_FIELDS:
            if not -1e-9 <= result[name] <= scale * (1 + 1e-9):
                return f"{name} = {result[name]:g} is outside [0, {scale:g}]"
        for name in ("failed", "deadline_missed"):
            if result[name] not in (0, 1):
                return f"{name} must be 0 or 1, got {result[name]}"
        return None

    # ------------------------------------------------------------------ episode boundary
    def _begin_episode(self, episode: int, stage: int) -> EpisodeInProgress:
        previous = self.current
        if previous is not None and not previous.finished:
            self.awaiting_result[previous.episode] = previous  # has its final observation
        while len(self.awaiting_result) > MAX_AWAITING_RESULT:
            stale = self.awaiting_result.pop(next(iter(self.awaiting_result)))
            self._discard(stale, "its result never arrived")
        self.current = None
        self.log.begin_episode(episode, set(self.awaiting_result), previous_open=False)
        self._save_if_lineage_changed()
        self.current = EpisodeInProgress(episode, started_s=self.clock())
        self.highest_episode_seen = max(self.highest_episode_seen, episode)
        self._install_finished_retrain()
        if self.pending_weights is not None:
            self.learner.set_weights(self.pending_weights)
            self.weights = self.pending_weights
            self.pending_weights = None
            self.weights_announced = False
        if not self.weights_announced:
            values = {"w_infeed": float(self.weights[0]), "w_thickness": float(self.weights[1]),
                      "effective_episode": episode}
            self.publish(ACTIVE_WEIGHTS, values)
            self._log(ACTIVE_WEIGHTS, values)
            self.weights_announced = True
            self.logger.info(f"weights {self.weights.tolist()} in force from episode {episode}")
        if stage != 0 and episode not in self.discarded:
            self._mark_discarded(episode, f"joined at stage {stage}: the earlier stages were not seen")
        self.publish_status()  # latched next_episode: a press restarted now continues after this episode
        return self.current

    def _finish_episode(self, record: EpisodeInProgress) -> None:
        record.finished = True
        self.awaiting_result.pop(record.episode, None)
        learnable = record.episode not in self.discarded and record.complete()
        if not learnable and record.episode not in self.discarded:
            self._mark_discarded(record.episode, "incomplete")
        was_degraded = self.log.state == DEGRADED
        logged = self.log.end_episode(record.episode)  # first: nothing is learned that the log lacks
        if not learnable:
            self._save_if_lineage_changed()
            return
        if self.log.enabled and not logged:
            self.unlogged_learned.add(record.episode)
            self.unlogged_count += 1
            if not was_degraded and self.log.state == DEGRADED:
                self.publish_status()  # the change is reported at once
        assert record.result is not None
        reward = np.array([record.result[name] for name in REWARD_FIELDS], dtype=float)
        applied = applied_actions_of(record.observations, record.actions, self.levels_kN)
        retrain_due = bool(self.learner.record_episode(record.observations.copy(), applied, reward))
        self.last_learned_episode = max(self.last_learned_episode, record.episode)
        if retrain_due:
            self._start_retrain()
        if self.learner.episode_count % latency.WINDOW_EPISODES == 0:
            self.latency.close_window(self.learner.episode_count, self.learner.dataset_size)
        if self.checkpoint is not None and self.learner.episode_count % self.settings.checkpoint_period == 0:
            self.save_checkpoint()
            self.lineage_changed = False
        self._save_if_lineage_changed()
        self.publish_status()

    def _mark_discarded(self, episode: int, reason: str) -> None:
        self.discarded.add(episode)
        self.discarded_episodes += 1
        self.logger.warning(f"episode {episode} discarded (not learned from): {reason}")
        self.log.mark_discarded(episode, reason)

    def _discard(self, record: EpisodeInProgress, reason: str) -> None:
        """Drop an unfinished episode: its transitions never reach D; the log says why."""
        record.finished = True
        self.awaiting_result.pop(record.episode, None)
        if record.episode not in self.discarded:
            self._mark_discarded(record.episode, f"{reason}; {record.transitions()} transitions dropped")
        self.log.episode_left(record.episode)
        self._save_if_lineage_changed()
        if self.current is record:
            self.current = None

    def check_timeouts(self) -> None:
        """Timer: an episode with no press message for ``episode_timeout_s`` is discarded (the press is
        silent: killed, hung or disconnected). A gap in the timer itself means this agent did not run
        (stopped, swapped out, starved): then the waits count only one tick of that gap, so a long stall
        discards nothing and an agent that is always late still notices a dead press."""
        limit = self.settings.episode_timeout_s
        now = self.clock()
        gap, self.last_tick_s = now - self.last_tick_s, now
        open_records = [r for r in (self.current, *self.awaiting_result.values()) if r is not None and not r.finished]
        if gap > STALL_FACTOR * limit:
            self.logger.warning(f"the agent itself stalled for {gap:.1f} s (not scheduled: stopped, swapped out or "
                                f"overloaded); its waits count {TIMEOUT_TICK_S} s of it")
            for record in open_records:
                record.last_message_s = min(now, record.last_message_s + gap - TIMEOUT_TICK_S)
        for record in open_records:
            if now - record.last_message_s > limit:
                what = "its result" if record.has_observation(N_STAGES) else f"stage {record.latest_stage + 1}"
                self._discard(record, f"timed out: no press message for {now - record.last_message_s:.1f} s "
                                      f"while waiting for {what}")

    # ------------------------------------------------------------------ retraining
    def _start_retrain(self) -> None:
        if self.retrainer.running:
            self.logger.warning("retrain due while the previous one still runs; skipped")
            return
        duration = self.retrainer.start()
        if duration is not None:  # inline: the loop stood still, which is not the press's silence
            self._retrain_finished(duration)
            now = self.clock()
            self.last_tick_s = now
            for record in (self.current, *self.awaiting_result.values()):
                if record is not None:
                    record.last_message_s = now

    def _install_finished_retrain(self, wait_s: float = 0.0) -> None:
        duration = self.retrainer.take_finished(wait_s)
        if duration is not None:
            self._retrain_finished(duration)

    def _retrain_finished(self, duration_s: float) -> None:
        self.retrain_count += 1
        self.last_retrain_end_s = time.time()
        self.last_retrain_duration_s = duration_s
        self._log(RETRAIN_EVENT, {"retrain_index": self.retrain_count, "episode_count": self.learner.episode_count,
                                  "sample_episodes": self.learner.dataset_size, "duration_s": duration_s})
        self.logger.info(f"retrain {self.retrain_count} installed ({duration_s:.2f} s, "
                         f"{self.learner.dataset_size} episodes)")

    # ------------------------------------------------------------------ status, checkpoint, shutdown
    def _lineage_changed(self) -> None:
        """A log part was finished or opened: the checkpoint must name the part now written."""
        self.lineage_changed = True

    def _save_if_lineage_changed(self) -> None:
        """Checkpoint after the log changed parts, once the episode that ended a part is learned (a
        checkpoint taken inside ``end_episode`` would predate it and name a part that lacks it)."""
        if self.lineage_changed:
            self.lineage_changed = False
            self.save_checkpoint()

    def status(self) -> dict[str, float]:
        return {"episode_count": self.learner.episode_count, "epsilon": float(self.learner.epsilon()[0]),
                "sample_episodes": self.learner.dataset_size, "retrain_count": self.retrain_count,
                "last_retrain_end_s": self.last_retrain_end_s, "last_retrain_duration_s": self.last_retrain_duration_s,
                "next_episode": self.highest_episode_seen + 1, "log_degraded": int(self.log.state == DEGRADED),
                "unlogged_episodes": self.unlogged_count}

    def publish_status(self) -> None:
        values = self.status()
        self.publish(STATUS, values)
        self._log(STATUS, values)

    def save_checkpoint(self) -> bool:
        """Write the checkpoint with the lineage a restart needs; a failure is reported once per change
        and control goes on. True when written (or when there is no checkpoint)."""
        if self.checkpoint is None:
            return True
        from morl_control.learning.checkpoint import save_learner

        extra = {"last_learned_episode": int(self.last_learned_episode),
                 "highest_episode_seen": int(self.highest_episode_seen),
                 "log_path": str(self.log.path.resolve()) if self.log.path is not None else "",
                 "open_log_paths": [str(p.resolve()) for p in self.log.open_paths],
                 "discarded": [int(e) for e in self.discarded.tolist()[-DISCARDED_IN_CHECKPOINT:]],
                 "unlogged": [int(e) for e in self.unlogged_learned.tolist()],
                 "unlogged_count": int(self.unlogged_count),
                 "bhf_levels_kN": list(self.levels_kN)}
        try:
            save_learner(self.learner, self.checkpoint, extra=extra)  # temp file + rename: never half-written
        except Exception as exc:  # a full disk, an I/O error: control goes on, the next period retries
            failure = describe_failure(exc) if str(self.checkpoint) in str(exc) else \
                f"cannot write checkpoint {self.checkpoint}: {describe_failure(exc)}"
            if failure != self.checkpoint_failure:
                self.logger.error(f"{failure}; control goes on, the checkpoint is retried")
            self.checkpoint_failure = failure
            return False
        if self.checkpoint_failure is not None:
            self.logger.info(f"checkpoint {self.checkpoint} written again")
            self.checkpoint_failure = None
        return True

    def stats(self) -> dict[str, Any]:
        return {"retrains": self.retrain_count, "episodes": self.learner.episode_count,
                "rejected_messages": self.rejected_messages, "duplicate_messages": self.duplicate_messages,
                "discarded_episodes": self.discarded_episodes, "unlogged_episodes": self.unlogged_count,
                **self.latency.summary()}

    def shutdown(self) -> None:
        """Install a running retrain, write the checkpoint, finish the log and the statistics. Every exit
        path calls this; it never raises for a full disk."""
        if self.closed:
            return
        self.closed = True
        try:
            if self.retrainer.running:
                self._install_finished_retrain(wait_s=60.0)
        finally:
            self.retrainer.close()
        self.latency.close_window(self.learner.episode_count, self.learner.dataset_size)
        try:
            self.save_checkpoint()
        finally:
            self.log.close()
            if self.settings.stats_path is not None:
                try:
                    self.settings.stats_path.write_text(json.dumps(self.stats(), indent=2))
                except OSError as exc:
                    self.logger.error(f"cannot write {self.settings.stats_path}: {describe_failure(exc)}")
            self._release_locks()
        self.logger.info(f"agent stopped after {self.learner.episode_count} episodes ({self.rejected_messages} "
                         f"rejected messages, {self.discarded_episodes} discarded, {self.unlogged_count} unlogged)")

    def _release_locks(self) -> None:
        for lock in self.locks:
            lock.release()
        self.locks = []

    # ------------------------------------------------------------------ helpers
    def _log(self, spec: TopicSpec, values: Mapping[str, float]) -> None:
        self.log.write(spec, values, self.wall_ns())

    def _reject(self, what: str, reason: str) -> str:
        self.rejected_messages += 1
        self.logger.warning(f"rejected {what}: {reason}")
        return reason

    def _reject_conflicting(self, episode: int, stage: int) -> None:
        """Another stream uses an id in progress (a second press, or one restarted with an explicit
        ``first_episode``): said once per episode, with what to change."""
        self.rejected_messages += 1
        if episode in self.conflicts_reported:
            return
        self.conflicts_reported.add(episode)
        self.logger.error(f"rejecting observations: episode {episode} stage {stage} differs from the one already "
                          f"received, so a second or restarted press reuses episode id {episode}. Start the press "
                          f"with its default first_episode (-1: it continues from this agent's morl/status); this "
                          f"episode times out after {self.settings.episode_timeout_s:g} s")

    def _reject_stale(self, episode: int) -> None:
        """A press that sends ids already learned from restarted with an explicit ``first_episode``: say
        once what to change, then count quietly until the stream is valid again."""
        self.rejected_messages += 1
        if self.stale_stream_reported:
            return
        self.stale_stream_reported = True
        self.logger.error(f"rejecting the press's observations: episode {episode} is stale (episodes up to "
                          f"{self.last_learned_episode} are learned from). Restart the press with its default "
                          f"first_episode (-1: it continues from this agent's morl/status) or first_episode:="
                          f"{self.highest_episode_seen + 1}")
