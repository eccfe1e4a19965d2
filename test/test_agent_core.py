"""The agent's episode protocol without DDS: every path of :class:`morl_control.agent.core.AgentCore`
(defaults, duplicates, stale ids, timeouts and stalls, interrupted episodes and resume, rotation, no log,
no checkpoint, locks, honest resume, weights, press description, disk faults), driven by a simulated
press in this process with an injected clock."""
from __future__ import annotations

import errno
import os
from pathlib import Path

import numpy as np
import pytest

from morl_control.agent.core import AgentCore
from morl_control.agent.settings import AGENT_PARAMETERS, AgentConfigError, AgentSettings, learner_parameters
from morl_control.agent.state_files import StateFileBusy
from morl_control.log import read_log, read_run
from morl_interfaces.facts import DEFAULT_BHF_LEVELS_KN, OBSERVATION_VALUE_FIELDS
from morl_interfaces.topics import ACTIVE_WEIGHTS, BHF_COMMAND, STATUS

FAST_LEARNER = {"retrain_every": 2, "lbfgs.max_iter": 3}


class Clock:
    def __init__(self) -> None:
        self.now = 1000.0

    def __call__(self) -> float:
        return self.now


class Logger:
    def __init__(self) -> None:
        self.lines: list[tuple[str, str]] = []

    def _add(self, level: str, text: str) -> None:
        self.lines.append((level, text))

    def debug(self, text: str) -> None:
        self._add("debug", text)

    def info(self, text: str) -> None:
        self._add("info", text)

    def warning(self, text: str) -> None:
        self._add("warning", text)

    def error(self, text: str) -> None:
        self._add("error", text)

    def count(self, level: str, needle: str) -> int:
        return sum(1 for lv, text in self.lines if lv == level and needle in text)


class Harness:
    """One core, its outbox, its log lines and a simulated press that applies the core's commands."""

    def __init__(self, tmp: Path, levels=DEFAULT_BHF_LEVELS_KN, learner=None, **settings):
        from sim_node.process import DeepDrawingProcess, ProcessConfig

        values = {name: default for name, (default, _) in AGENT_PARAMETERS.items()}
        values.update({"background_retrain": False})
        values.update(settings)
        self.settings = AgentSettings.from_values(values, node="/cell1/agent")
        learner_values = {name: default for name, (default, _) in learner_parameters().items()}
        learner_values.update(FAST_LEARNER)
        learner_values.update(learner or {})
        self.clock, self.logger, self.sent = Clock(), Logger(), []
        self.levels = tuple(levels)
        self.core = AgentCore(self.settings, learner_values, self.levels,
                              lambda spec, v: self.sent.append((spec, dict(v))),
                              self.logger, clock=self.clock)
        config = ProcessConfig.from_dict({**ProcessConfig().to_dict(),
                                          "schedule": {**ProcessConfig().to_dict()["schedule"],
                                                       "bhf_levels_kN": list(self.levels)}})
        self.process = DeepDrawingProcess(config, seed=3)

    def sent_on(self, spec) -> list[dict]:
        return [v for s, v in self.sent if s is spec]

    def observation(self, episode: int, stage: int, row) -> dict:
        return {"episode": episode, "stage": stage, **dict(zip(OBSERVATION_VALUE_FIELDS, map(float, row), strict=True))}

    def episode(self, episode: int, stages: int = 6, result: bool = True) -> list[dict]:
        """Run ``episode`` against the core: observations, the core's commands applied, the result."""
        row = self.process.reset(1)[0]
        observations = []
        reward = info = None
        for stage in range(stages):
            obs = self.observation(episode, stage, row)
            observations.append(obs)
            self.core.on_observation(obs)
            self.clock.now += 0.01
            if stage == 5:
                break
            command = self.sent_on(BHF_COMMAND)[-1]
            assert (command["episode"], command["stage"]) == (episode, stage)
            action = self.levels.index(command["bhf_kN"])
            out, reward, _, info = self.process.step(np.array([action]))
            row = out[0]
        if result and stages == 6:
            self.core.on_result({"episode": episode, "reward_infeed": float(reward[0, 0]),
                                 "reward_thickness": float(reward[0, 1]), "failed": int(info["failed"][0]),
                                 "deadline_missed": 0, "sim_friction": float(info["friction"][0]),
                                 "sim_rim_draw_in_mm": float(info["rim_draw_in_mm"][0]),
                                 "sim_min_thickness_mm": float(info["min_thickness_mm"][0])})
        return observations

    def tick(self, seconds: float, step: float = 0.25) -> None:
        end = self.clock.now + seconds
        while self.clock.now < end:
            self.clock.now += step
            self.core.check_timeouts()


def test_defaults_run_without_log_or_checkpoint(tmp_path):
    h = Harness(tmp_path)
    for episode in range(4):
        h.episode(episode)
    assert h.core.learner.episode_count == 4 and h.core.retrain_count == 2
    assert len(h.sent_on(BHF_COMMAND)) == 20
    assert h.sent_on(ACTIVE_WEIGHTS)[0] == {"w_infeed": 5.0, "w_thickness": 5.0, "effective_episode": 0}
    assert h.sent_on(STATUS)[-1]["next_episode"] == 4 and h.sent_on(STATUS)[-1]["log_degraded"] == 0
    h.core.shutdown()
    assert list(tmp_path.iterdir()) == []


def test_repeated_observation_is_answered_with_the_same_command_and_learned_once(tmp_path):
    h = Harness(tmp_path)
    obs = h.episode(0)
    again = h.observation(0, 2, [obs[2][f] for f in OBSERVATION_VALUE_FIELDS])
    h.episode(1, stages=3, result=False)
    commands = len(h.sent_on(BHF_COMMAND))
    h.core.on_observation(h.observation(1, 2, [h.core.current.observations[2][k] for k in range(4)]))
    assert len(h.sent_on(BHF_COMMAND)) == commands + 1
    assert h.sent_on(BHF_COMMAND)[-1] == h.sent_on(BHF_COMMAND)[-2]
    h.core.on_observation(again)  # episode 0 is learned: stale
    assert h.core.learner.episode_count == 1 and h.core.duplicate_messages == 1


def test_stale_stream_is_reported_once_with_what_to_change(tmp_path):
    h = Harness(tmp_path)
    for episode in range(3):
        h.episode(episode)
    for _ in range(5):
        h.core.on_observation(h.observation(0, 0, [0.0, 0.0, 0.0, 20.0]))
    assert h.core.rejected_messages == 5
    assert h.logger.count("error", "first_episode:=3") == 1
    h.episode(3)
    h.core.on_observation(h.observation(1, 0, [0.0, 0.0, 0.0, 20.0]))
    assert h.logger.count("error", "is stale") == 2, "a new stale stream is reported again"


def test_silent_press_times_out_but_a_stalled_agent_says_so(tmp_path):
    h = Harness(tmp_path)
    h.episode(0, stages=3, result=False)
    h.clock.now += 10.0  # one timer gap: the agent did not run (SIGSTOP, swap)
    h.core.check_timeouts()
    assert h.logger.count("warning", "stalled for 10.") == 1 and h.core.discarded_episodes == 0
    h.tick(5.5)
    assert h.core.discarded_episodes == 1 and h.logger.count("warning", "timed out: no press message") == 1
    h.episode(1)
    assert h.core.learner.episode_count == 1


def test_an_agent_that_is_always_late_still_times_out_a_dead_press(tmp_path):
    h = Harness(tmp_path)
    h.episode(0, stages=3, result=False)
    h.tick(90.0, step=3.0)  # every timer gap exceeds half the 5 s timeout: a stall each time, sustained overload
    assert h.core.discarded_episodes == 1 and h.logger.count("warning", "timed out: no press message") == 1


def test_joined_late_and_gaps_are_discarded_with_a_reason(tmp_path):
    h = Harness(tmp_path)
    h.core.on_observation(h.observation(0, 2, [20000.0, 1.0, 0.1, 60.0]))
    assert h.logger.count("warning", "joined at stage 2") == 1
    h.tick(5.5)
    h.episode(1)
    assert h.core.learner.episode_count == 1 and 0 in h.core.discarded


def test_interrupted_run_resumes_from_checkpoint_and_log(tmp_path):
    settings = {"checkpoint_path": str(tmp_path / "{node}" / "ck.pt"),
                "log_path": str(tmp_path / "{node}" / "run.mcap"),
                "checkpoint_period": 2}
    h = Harness(tmp_path, **settings)
    for episode in range(3):
        h.episode(episode)
    h.episode(3, stages=3, result=False)
    log_path = h.core.log.path
    assert log_path.parent == tmp_path / "cell1" / "agent"
    # A kill -9: nothing is finished or written any more; the kernel drops the locks.
    h.core._release_locks()
    h2 = Harness(tmp_path, **settings)
    assert h2.core.learner.episode_count == 3, "2 from the checkpoint + 1 recovered from the log"
    # Episode 3's messages were never flushed (one chunk per episode): the press re-sends its pending
    # observation, and the restarted agent discards the episode it joined late.
    assert h2.core.status()["next_episode"] == 3
    h2.core.on_observation(h2.observation(3, 2, [20000.0, 1.0, 0.1, 60.0]))
    assert 3 in h2.core.discarded
    h2.tick(5.5)
    h2.episode(4)
    h2.core.shutdown()
    run = read_run(h2.core.log.first_path)
    assert [r.episode for r in run.episodes] == [4]
    assert [r.episode for r in read_log(log_path).episodes] == [0, 1, 2]


def test_rotation_keeps_every_episode_whole_in_one_part(tmp_path):
    h = Harness(tmp_path, log_path=str(tmp_path / "run.mcap"), log_rotate_episodes=2)
    for episode in range(5):
        h.episode(episode)
    h.core.shutdown()
    parts = sorted(tmp_path.glob("run*.mcap"))
    assert len(parts) == 3
    assert [r.episode for r in read_run(tmp_path / "run.mcap").episodes] == [0, 1, 2, 3, 4]


def test_a_second_agent_on_the_same_files_is_refused_naming_the_holder(tmp_path):
    h = Harness(tmp_path, checkpoint_path=str(tmp_path / "ck.pt"))
    with pytest.raises(StateFileBusy, match=r"ck\.pt is in use by another running agent \(pid \d+ .*node /cell1/agent"):
        Harness(tmp_path, checkpoint_path=str(tmp_path / "ck.pt"))
    h.core.shutdown()
    Harness(tmp_path, checkpoint_path=str(tmp_path / "ck.pt")).core.shutdown()  # released on exit


def test_resume_with_other_learner_settings_is_refused_unless_asked(tmp_path):
    path = str(tmp_path / "ck.pt")
    h = Harness(tmp_path, checkpoint_path=path)
    h.episode(0)
    h.core.shutdown()
    with pytest.raises(AgentConfigError, match="update: checkpoint 'off_policy', parameters 'on_policy'; variant: "
                                               "checkpoint 'morl', parameters 'baseline'"):
        Harness(tmp_path, checkpoint_path=path, learner={"variant": "baseline", "update": "on_policy"})
    taken = Harness(tmp_path, checkpoint_path=path, take_checkpoint_learner=True,
                    learner={"variant": "baseline", "update": "on_policy"})
    assert taken.core.learner.config.variant == "morl" and "learner morl/off_policy" in taken.core.startup_summary()
    taken.core.shutdown()


def test_weights_apply_at_the_next_episode_boundary(tmp_path):
    h = Harness(tmp_path)
    h.episode(0, stages=2, result=False)
    assert h.core.on_weights({"w_infeed": 3.0, "w_thickness": 7.0}) is None
    assert h.core.on_weights({"w_infeed": -1.0, "w_thickness": 7.0}) is not None
    assert list(h.core.learner.weights[0]) == [5.0, 5.0]
    h.tick(5.5)
    h.episode(1)
    assert h.sent_on(ACTIVE_WEIGHTS)[-1] == {"w_infeed": 3.0, "w_thickness": 7.0, "effective_episode": 1}


def test_other_bhf_levels_are_commanded_and_a_mismatching_press_is_refused(tmp_path):
    levels = (10.0, 30.0, 50.0, 70.0, 90.0, 110.0, 130.0)
    h = Harness(tmp_path, levels=levels)
    h.episode(0)
    assert {c["bhf_kN"] for c in h.sent_on(BHF_COMMAND)} <= set(levels) and h.core.learner.episode_count == 1
    h.core.check_press_description({"bhf_levels_kN": list(levels), "n_stages": 5, "node": "/press"})
    with pytest.raises(AgentConfigError, match=r"press /press uses BHF levels \[20.0.*this agent \[10.0"):
        h.core.check_press_description({"bhf_levels_kN": list(DEFAULT_BHF_LEVELS_KN), "node": "/press"})


class FullDisk:
    """The ``os`` module as the log writer sees it on a full disk: every write is refused with ENOSPC."""

    def __getattr__(self, name):
        return getattr(os, name)

    @staticmethod
    def write(fd, data):
        raise OSError(errno.ENOSPC, "No space left on device")


def test_full_disk_keeps_control_and_counts_unlogged_episodes(tmp_path, monkeypatch):
    import morl_control.log.writer as writer_module

    h = Harness(tmp_path, log_path=str(tmp_path / "run.mcap"), checkpoint_path=str(tmp_path / "ck.pt"))
    h.episode(0)
    monkeypatch.setattr(writer_module, "os", FullDisk())
    h.episode(1)
    h.episode(2)
    assert h.core.learner.episode_count == 3 and h.sent_on(STATUS)[-1]["log_degraded"] == 1
    assert h.core.unlogged_count == 2 and h.logger.count("error", "ENOSPC") == 1
    monkeypatch.undo()
    h.episode(3)
    assert h.sent_on(STATUS)[-1]["log_degraded"] == 0 and h.logger.count("info", "log resumed") == 1
    h.core.shutdown()
    logged = read_run(tmp_path / "run.mcap").episodes
    assert [r.episode for r in logged] == [0, 3]
    assert h.core.learner.episode_count == len(logged) + h.core.unlogged_count
    from morl_control.log import is_finished

    assert all(is_finished(path) for path in tmp_path.glob("*.mcap")), "the failed part is finished afterwards"


def test_checkpoint_write_failure_is_reported_once_and_control_goes_on(tmp_path, monkeypatch):
    import morl_control.learning.checkpoint as checkpoint

    h = Harness(tmp_path, checkpoint_path=str(tmp_path / "ck.pt"), checkpoint_period=1)

    def full(*args, **kwargs):
        raise OSError(errno.ENOSPC, "No space left on device")

    monkeypatch.setattr(checkpoint, "save_learner", full)
    for episode in range(3):
        h.episode(episode)
    assert h.logger.count("error", "cannot write checkpoint") == 1
    assert h.logger.count("error", "ENOSPC") == 1
    h.core.shutdown()  # does not raise
    monkeypatch.undo()


def test_with_a_key_only_signed_fresh_weights_are_taken(tmp_path):
    from morl_interfaces.signing import WeightsVerifier, sign_weights

    key = b"k" * 32
    h = Harness(tmp_path)
    h.core.verifier = WeightsVerifier(key, clock=lambda: 1_000.0)
    assert "unsigned" in h.core.on_weights({"w_infeed": 1e-6, "w_thickness": 1e6})
    forged = sign_weights(b"x" * 32, 1.0, 9.0, sequence=5, stamp_ms=1_000_000)
    assert h.core.on_weights(forged) is not None
    signed = sign_weights(key, 3.0, 7.0, sequence=6, stamp_ms=1_000_000)
    assert h.core.on_weights(signed) is None
    assert h.core.on_weights(signed) is not None, "a replayed message is refused"
    assert list(h.core.pending_weights) == [3.0, 7.0] and h.core.rejected_messages == 3


def test_a_begun_episode_moves_next_episode_and_a_reused_id_is_named_once(tmp_path):
    h = Harness(tmp_path)
    h.episode(0)
    h.episode(1, stages=2, result=False)
    assert h.sent_on(STATUS)[-1]["next_episode"] == 2, "a press restarted inside episode 1 continues at 2"
    other = h.observation(1, 1, [21000.0, 1.5, 0.2, 40.0])  # a second press reusing id 1
    for _ in range(4):
        h.core.on_observation(other)
    assert h.logger.count("error", "reuses episode id 1") == 1 and h.core.rejected_messages == 4
