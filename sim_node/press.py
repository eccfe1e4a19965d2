"""The press's episode protocol, with no ROS import: :class:`PressProtocol` runs episodes back to back on
a process model, takes decoded commands with their sender, and returns what to publish and log.

Per stage it publishes the observation and waits for that stage's command:
- ``lockstep``: the stage advances as soon as a valid command arrives; the pending observation is
  re-sent every ``resend_s`` while none comes (a controller that joins late or restarts resumes).
- ``timed``: each stage lasts ``period_s``; without a valid command by then the press holds
  ``safe_bhf_kN`` for the stage, and the episode result carries ``deadline_missed = 1``.

Episode ids start at ``first_episode``, or with ``first_episode: -1`` (continue) at the ``next_episode``
of the agent's latched ``morl/status``, so a restarted press rejoins a running agent.
Only the paired agent commands the press (:class:`Pairing`); commands for another episode or stage, or
off the BHF levels, are rejected with a logged reason and counted.
"""
from __future__ import annotations

import math
import time
from collections.abc import Callable, Mapping, Sequence
from dataclasses import dataclass
from typing import Any

import numpy as np

from morl_interfaces.facts import N_STAGES, level_index
from morl_interfaces.topics import BHF_COMMAND, EPISODE_RESULT, OBSERVATION, STATUS

MODES = ("lockstep", "timed")
BACKENDS = ("fast", "fem")
CONTINUE = -1
"""``first_episode`` value: continue from the agent's ``morl/status`` (0 without one)."""

# name -> (default, description); every one is a declared ROS parameter (config/press.yaml).
PRESS_PARAMETERS: dict[str, tuple[Any, str]] = {
    "episodes": (0, "episodes to run, then exit 0; 0 = until stopped"),
    "first_episode": (CONTINUE, "id of the first episode; -1 = the agent's morl/status next_episode (0 without one)"),
    "seed": (0, "simulator seed (friction and noise streams); -1 = nondeterministic"),
    "mode": ("lockstep", "lockstep | timed"),
    "period_s": (0.05, "timed mode: duration of one control stage (the command deadline)"),
    "safe_bhf_kN": (80.0, "timed mode: BHF held when a command misses its deadline (one of the levels)"),
    "resend_s": (1.0, "lockstep: re-send the pending observation after this long without a command"),
    "wait_for_agent_s": (0.0, "wait this long for a matched controller before starting; 0 = forever"),
    "agent_node": ("", "fully qualified name of the only node whose commands are taken; '' = the first "
                       "publisher of a valid command"),
    "process_config_path": ("", "YAML file of sim_node.process.ProcessConfig; empty = defaults"),
    "backend": ("fast", "fast (the reduced model, milliseconds) | fem (CalculiX, minutes per stage; lockstep only)"),
    "fem_config_path": ("", "backend fem: YAML of FE-only settings (mesh, solver); empty = the defaults"),
    "fem_cache_dir": ("", "backend fem: FE result cache directory; empty = $MORL_FEM_CACHE or "
                          "~/.cache/morl_control/fem"),
}
STATUS_GRACE_S = 1.0
"""With ``first_episode: -1``: a controller without a ``morl/status`` publisher this long gets episode 0."""
STATUS_WAIT_S = 5.0
"""... and one whose status publisher sends nothing this long (a warning)."""
STALL_RESENDS = 10
"""Lockstep: warn once per stage after this many re-sends without a valid command."""


class PressConfigError(ValueError):
    """Invalid press node settings."""


def _integer(values: Mapping[str, Any], key: str, minimum: int) -> int:
    value = values[key]
    if isinstance(value, bool) or not isinstance(value, (int, np.integer)):
        raise PressConfigError(f"parameter {key} must be an integer, got {value!r}")
    if value < minimum:
        raise PressConfigError(f"parameter {key} must be >= {minimum}, got {value}")
    return int(value)


def _seconds(values: Mapping[str, Any], key: str, allow_zero: bool) -> float:
    value = values[key]
    if isinstance(value, bool) or not isinstance(value, (int, float)) or not math.isfinite(value) \
            or value < 0 or (value == 0 and not allow_zero):
        bound = ">= 0" if allow_zero else "> 0"
        raise PressConfigError(f"parameter {key} must be a finite number of seconds {bound}, got {value!r}")
    return float(value)


@dataclass(frozen=True)
class PressSettings:
    """Validated node settings (everything but the process model)."""

    episodes: int
    first_episode: int
    seed: int | None
    mode: str
    period_s: float
    safe_bhf_kN: float
    resend_s: float
    wait_for_agent_s: float
    agent_node: str = ""

    @classmethod
    def from_parameters(cls, values: Mapping[str, Any], bhf_levels_kN: Sequence[float]) -> PressSettings:
        if values["mode"] not in MODES:
            raise PressConfigError(f"parameter mode must be one of {MODES}, got {values['mode']!r}")
        episodes = _integer(values, "episodes", 0)
        first = _integer(values, "first_episode", CONTINUE)
        seed = _integer(values, "seed", -1)
        period_s, resend_s = _seconds(values, "period_s", False), _seconds(values, "resend_s", False)
        wait_s = _seconds(values, "wait_for_agent_s", True)
        safe = values["safe_bhf_kN"]
        if isinstance(safe, bool) or not isinstance(safe, (int, float)) or level_index(safe, bhf_levels_kN) is None:
            raise PressConfigError(f"parameter safe_bhf_kN={safe!r} is not one of the BHF levels {list(bhf_levels_kN)}")
        agent = values.get("agent_node", "")
        if not isinstance(agent, str) or (agent and (not agent.startswith("/") or agent.endswith("/"))):
            raise PressConfigError(f"parameter agent_node must be a fully qualified node name such as "
                                   f"'/agent' or '/cell1/agent' (or ''), got {agent!r}")
        return cls(episodes, first, None if seed < 0 else seed, str(values["mode"]), period_s, float(safe),
                   resend_s, wait_s, agent)


def check_command(command: Mapping[str, float], episode: int, stage: int,
                  levels_kN: Sequence[float]) -> tuple[int | None, str]:
    """``(action index, "")`` for an acceptable command, else ``(None, reason)``."""
    if command["episode"] != episode or command["stage"] != stage:
        return None, (f"command for episode {command['episode']} stage {command['stage']}, "
                      f"but the press waits for episode {episode} stage {stage}")
    action = level_index(command["bhf_kN"], levels_kN)
    if action is None:
        return None, f"BHF {command['bhf_kN']} kN is not one of the levels {list(levels_kN)}"
    return action, ""


def nest_dotted(flat: Mapping[str, Any]) -> dict[str, Any]:
    """``{"noise.force": 1}`` -> ``{"noise": {"force": 1}}`` (ROS flattens nested YAML parameters)."""
    nested: dict[str, Any] = {}
    for dotted, value in flat.items():
        parts = dotted.split(".")
        node = nested
        for part in parts[:-1]:
            node = node.setdefault(part, {})
        node[parts[-1]] = list(value) if isinstance(value, (list, tuple)) else value
    return nested


def deep_merge(base: dict[str, Any], override: Mapping[str, Any]) -> dict[str, Any]:
    out = dict(base)
    for key, value in override.items():
        if isinstance(value, Mapping) and isinstance(out.get(key), Mapping):
            out[key] = deep_merge(dict(out[key]), value)
        else:
            out[key] = value
    return out


def observation_values(episode: int, stage: int, row: Sequence[float] | np.ndarray) -> dict[str, float]:
    """The ``press/observation`` fields, in topic order, of one observation row."""
    values: dict[str, float] = {"episode": episode, "stage": stage}
    values.update({name: float(v) for name, v in zip(OBSERVATION.fields[2:], row, strict=True)})
    return {name: values[name] for name in OBSERVATION.fields}


def _first(info: Mapping[str, Any], name: str) -> float:
    return float(np.asarray(info[name]).reshape(-1)[0])


def result_values(episode: int, reward: np.ndarray, info: Mapping[str, Any], deadline_missed: bool) -> dict[str, float]:
    """The ``press/episode_result`` fields, in topic order. A failed FE solve has no measure: 0 stands
    in (message fields must be finite), with ``failed = 1``."""
    measured = {name: _first(info, name) for name in ("rim_draw_in_mm", "min_thickness_mm")}
    measured = {name: value if math.isfinite(value) else 0.0 for name, value in measured.items()}
    values = {"episode": episode, "reward_infeed": float(reward[0, 0]), "reward_thickness": float(reward[0, 1]),
              "failed": int(bool(_first(info, "failed"))), "deadline_missed": int(deadline_missed),
              "sim_friction": _first(info, "friction"), "sim_rim_draw_in_mm": measured["rim_draw_in_mm"],
              "sim_min_thickness_mm": measured["min_thickness_mm"]}
    return {name: values[name] for name in EPISODE_RESULT.fields}


@dataclass(frozen=True)
class Publish:
    topic: str  # OBSERVATION.name or EPISODE_RESULT.name
    values: dict[str, float]


@dataclass(frozen=True)
class Log:
    level: str  # "info" | "warning" | "error"
    text: str


Output = Publish | Log
Publishers = Callable[[], Mapping[bytes, str]]
"""The graph now: GID -> fully qualified node name of every publisher on the command topic."""


class Pairing:
    """Which publisher may command the press: the first one whose valid command was taken (it pairs),
    or, with ``agent_node`` set, any publisher of that node. The pairing follows the agent across its
    restarts: when the paired publisher has left the topic (a clean stop), or when a new publisher of
    the same node commands while the paired one has been silent for ``restart_silence_s`` (a killed
    agent stays in the graph until its DDS lease ends, about 20 s), the next valid command pairs."""

    def __init__(self, agent_node: str = "", restart_silence_s: float = 1.0):
        self.agent_node = agent_node
        self.restart_silence_s = restart_silence_s
        self.paired: bytes | None = None
        self.paired_seen = 0.0
        self.intruders: set[bytes] = set()
        self.rejected = 0
        self._names: dict[bytes, str] = {}

    def _name(self, sender: bytes, publishers: Publishers) -> str | None:
        if sender not in self._names:
            self._names.update(publishers())
        return self._names.get(sender)

    def describe(self, sender: bytes) -> str:
        return f"{self._names.get(sender, 'an unknown node')} (publisher {sender.hex()})"

    def admits(self, sender: bytes, publishers: Publishers, now: float) -> tuple[bool, list[Log]]:
        """Whether ``sender`` may command now, and what to log; a refusal is counted."""
        if self.agent_node:
            if self._name(sender, publishers) == self.agent_node:
                self.intruders.discard(sender)  # seen before the graph knew its node
                return True, []
            expected = f"the configured agent_node {self.agent_node}"
        elif self.paired is None or sender == self.paired:
            self.paired_seen = now
            return True, []
        else:
            current = publishers()
            self._names.update(current)
            silent_s = now - self.paired_seen
            if self.paired not in current:
                why = f"left {BHF_COMMAND.name}"
            elif current.get(sender) == current[self.paired] and silent_s >= self.restart_silence_s:
                why = f"is silent for {silent_s:.1f} s while a new publisher of its node commands (a restart)"
            else:
                why = ""
            if why:
                logs = [Log("info", f"the paired agent {self.describe(self.paired)} {why}; the next valid "
                                    f"command pairs")]
                self.paired = None
                self.paired_seen = now
                return True, logs
            expected = f"the paired agent {self.describe(self.paired)}"
        self.rejected += 1
        if sender in self.intruders:
            return False, []
        self.intruders.add(sender)
        self._name(sender, publishers)
        return False, [Log("warning", f"rejecting commands from {self.describe(sender)}: the press takes "
                                      f"commands only from {expected}")]

    def accepted(self, sender: bytes, publishers: Publishers) -> list[Log]:
        """A valid command of ``sender`` was taken: pair with it when unpaired."""
        if self.agent_node or self.paired is not None:
            return []
        self.paired = sender
        self.intruders.discard(sender)  # refused while the graph did not know its node yet
        self._name(sender, publishers)
        return [Log("info", f"paired with the agent {self.describe(sender)}")]


class PressProtocol:
    """One episode after another on ``process`` (``reset(1)`` / ``step(actions)`` of
    :class:`sim_node.process.DeepDrawingProcess` or :class:`sim_node.fem.FemProcess`).

    The node calls :meth:`tick` on every wake-up (at the latest after :meth:`wait_s`), forwards every
    command with :meth:`on_command` and the agent's status with :meth:`on_status`, and publishes and
    logs what they return. ``finished`` and ``exit_status`` say when and how the run ended.
    """

    def __init__(self, settings: PressSettings, levels_kN: Sequence[float], process: Any,
                 clock: Callable[[], float] = time.monotonic, n_stages: int = N_STAGES):
        self.settings = settings
        self.levels_kN = [float(level) for level in levels_kN]
        self.process = process
        self.clock = clock
        self.n_stages = n_stages
        safe_action = level_index(settings.safe_bhf_kN, self.levels_kN)
        if safe_action is None:
            raise PressConfigError(f"safe_bhf_kN={settings.safe_bhf_kN} is not one of the BHF levels {self.levels_kN}")
        self._safe_action = safe_action
        self.pairing = Pairing(settings.agent_node, max(settings.resend_s, 1.0))
        self.started_at = clock()
        self.running_since: float | None = None
        self.finished = False
        self.exit_status = 0
        self.stop_requested = False
        self.agent_next_episode: int | None = None
        self.episode = -1
        self.stage = 0
        self.pending = False
        self.episodes_done = 0
        self.rejected_commands = 0
        self.deadline_misses = 0
        self._matched_since: float | None = None
        self._announced = False
        self._row = np.zeros(len(OBSERVATION.fields) - 2)
        self._accepted: int | None = None
        self._deadline = 0.0
        self._opened_at = 0.0
        self._last_sent = 0.0
        self._resends = 0
        self._episode_missed = False
        self._failure_logged = False

    # ---------------------------------------------------------------------------- inputs
    def request_stop(self) -> None:
        """Finish at the next :meth:`tick` (an episode in progress is cut short)."""
        self.stop_requested = True

    def on_status(self, values: Mapping[str, float]) -> None:
        """A decoded ``morl/status``: remembered for the start with ``first_episode: -1``."""
        self.agent_next_episode = int(values["next_episode"])

    def on_command(self, command: Mapping[str, float], sender: bytes, publishers: Publishers) -> list[Output]:
        """A decoded ``press/bhf_command`` from the publisher with GID ``sender``."""
        admitted, logs = self.pairing.admits(sender, publishers, self.clock())
        out: list[Output] = list(logs)
        if not admitted:
            return out
        if not self.pending:
            return out + self._reject(f"command for episode {command['episode']} stage {command['stage']} "
                                      f"while no stage is pending")
        action, reason = check_command(command, self.episode, self.stage, self.levels_kN)
        if action is None:
            # A repeat of the command already taken for this stage is a benign duplicate.
            same_stage = (command["episode"], command["stage"]) == (self.episode, self.stage)
            duplicate = same_stage and self._accepted is not None
            return out + ([] if duplicate else self._reject(reason))
        out += self.pairing.accepted(sender, publishers)
        if self._accepted is None:
            self._accepted = action
            if self.settings.mode == "lockstep":
                out += self._advance(action)
        return out

    def on_malformed(self, reason: str) -> list[Output]:
        """A command that does not decode: rejected and counted."""
        return self._reject(f"malformed command: {reason}")

    def tick(self, controller_matched: bool = True, status_publishers: int = 0) -> list[Output]:
        """Time-driven work: the start, re-sends, deadlines, a requested stop. The graph facts matter only
        before the start: whether a controller is matched, and how many ``morl/status`` publishers are."""
        if self.finished:
            return []
        if self.stop_requested:
            self.finished = True
            return []
        now = self.clock()
        if self.running_since is None:
            return self._try_start(now, controller_matched, status_publishers)
        if self.settings.mode == "timed":
            if now < self._deadline:
                return []
            if self._accepted is not None:
                return self._advance(self._accepted)
            self.deadline_misses += 1
            self._episode_missed = True
            out: list[Output] = [Log("warning", f"episode {self.episode} stage {self.stage}: no command within "
                                                f"{self.settings.period_s:g} s, holding safe BHF "
                                                f"{self.settings.safe_bhf_kN:g} kN")]
            return out + self._advance(self._safe_action)
        if now - self._last_sent < self.settings.resend_s:
            return []
        self._last_sent = now
        self._resends += 1
        out = [self._observation()]
        if self._resends == STALL_RESENDS:
            out.append(Log("warning", f"episode {self.episode} stage {self.stage}: no valid command after "
                                      f"{self._resends} re-sends ({now - self._opened_at:.0f} s); "
                                      f"{self.rejected_commands + self.pairing.rejected} commands rejected so "
                                      f"far. Is the agent running, and does it accept episode {self.episode}?"))
        return out

    def wait_s(self) -> float:
        """Seconds until :meth:`tick` has work at the latest."""
        if self.running_since is None or self.finished:
            return 0.05
        now = self.clock()
        due = self._deadline if self.settings.mode == "timed" else self._last_sent + self.settings.resend_s
        return max(0.0, due - now)

    # ---------------------------------------------------------------------------- protocol
    def _try_start(self, now: float, controller_matched: bool, status_publishers: int) -> list[Output]:
        limit = self.settings.wait_for_agent_s
        if not controller_matched:
            self._matched_since = None
            if limit and now - self.started_at > limit:
                self.finished, self.exit_status = True, 1
                return [Log("error", f"no controller matched within {limit:g} s")]
            if not self._announced:
                self._announced = True
                return [Log("info", f"waiting for a controller on {OBSERVATION.name} and {BHF_COMMAND.name}")]
            return []
        if self._matched_since is None:
            self._matched_since = now
        waited = now - self._matched_since
        first = self.settings.first_episode
        if first >= 0:
            return self._start(first, "first_episode")
        if self.agent_next_episode is not None:
            return self._start(self.agent_next_episode, f"the agent's {STATUS.name} next_episode")
        if status_publishers == 0 and waited >= STATUS_GRACE_S:
            return self._start(0, f"no agent status on {STATUS.name}")
        if waited >= STATUS_WAIT_S:
            return [Log("warning", f"a {STATUS.name} publisher sent no status within {STATUS_WAIT_S:g} s")] + \
                self._start(0, "no agent status")
        return []

    def _start(self, episode: int, why: str) -> list[Output]:
        self.running_since = self.clock()
        self.episode = episode
        return [Log("info", f"episodes from {episode} ({why})")] + self._begin_episode()

    def _begin_episode(self) -> list[Output]:
        self._row = np.asarray(self.process.reset(1))[0]
        self.stage = 0
        self._episode_missed = False
        self._failure_logged = False
        return self._open_stage()

    def _open_stage(self) -> list[Output]:
        now = self.clock()
        self.pending = True
        self._accepted = None
        self._opened_at = self._last_sent = now
        self._deadline = now + self.settings.period_s
        self._resends = 0
        return [self._observation()]

    def _observation(self) -> Publish:
        return Publish(OBSERVATION.name, observation_values(self.episode, self.stage, self._row))

    def _advance(self, action: int) -> list[Output]:
        """Simulate the pending stage with ``action``; open the next stage, or end the episode."""
        self.pending = False
        observation, reward, _, info = self.process.step(np.array([action]))
        out: list[Output] = []
        if info.get("message") and not self._failure_logged:
            self._failure_logged = True
            out.append(Log("error", f"episode {self.episode} stage {self.stage}: {info['message']}; "
                                    f"the episode is failed"))
        self._row = np.asarray(observation)[0]
        self.stage += 1
        if self.stage < self.n_stages:
            return out + self._open_stage()
        out.append(self._observation())
        out.append(Publish(EPISODE_RESULT.name, result_values(self.episode, np.asarray(reward), info,
                                                              self._episode_missed)))
        self.episodes_done += 1
        self.episode += 1
        if self.stop_requested or (self.settings.episodes and self.episodes_done >= self.settings.episodes):
            self.finished = True
            return out
        return out + self._begin_episode()

    def _reject(self, reason: str) -> list[Output]:
        self.rejected_commands += 1
        return [Log("warning", f"rejected command: {reason}")]

    def summary(self) -> str:
        elapsed = self.clock() - (self.running_since if self.running_since is not None else self.started_at)
        return (f"press done: {self.episodes_done} episodes in {elapsed:.1f} s, {self.rejected_commands} rejected "
                f"commands, {self.pairing.rejected} commands from {len(self.pairing.intruders)} unpaired "
                f"publishers, {self.deadline_misses} deadline misses")
