"""The agent's settings: every ROS parameter with its default and meaning, checked in one place.

One declared ROS parameter per scalar field of :class:`morl_control.learning.nfq.LearnerConfig` (same
name, same default), ``hidden_stage_<t>`` for its hidden layers and ``lbfgs.<field>`` for the optimizer,
plus the node's own settings below. No ROS import: the node reads the values, this module checks them.
"""
from __future__ import annotations

import math
import time
from collections.abc import Mapping
from dataclasses import asdict, dataclass
from pathlib import Path
from typing import Any

from morl_interfaces.scalarization import WeightsError, check_weights

LEARNER_PARAMETER_DOCS = {
    "variant": "morl (the paper's vector Q) | baseline (scalar NFQ, D reset per task) | relabelled | "
               "weight_conditioned",
    "update": "off_policy (the paper's Q-learning target) | on_policy (SARSA)",
    "action_input": "one_hot (one network input per action) | bhf (the paper's: the candidate BHF / 140 kN)",
    "learning_rate": "alpha of the NFQ target update (paper: 0.7)",
    "epsilon0": "initial exploration rate (paper: 0.1)",
    "epsilon_decay": "lambda of epsilon_i = epsilon0 * exp(-lambda i) (paper: 1e-3)",
    "epsilon_index": "task (i restarts at each reconfiguration) | global",
    "retrain_every": "retrain the Q networks every this many episodes (paper: 50)",
}
RETRAIN_MODES = ("process", "thread")
WEIGHT_PARAMETERS = ("w_infeed", "w_thickness")
"""Settable while the agent runs (``ros2 param set``): a reconfiguration at the next episode boundary."""
PATH_PARAMETERS = ("checkpoint_path", "log_path", "stats_path")

AGENT_PARAMETERS: dict[str, tuple[Any, str]] = {
    "w_infeed": (5.0, "weight of material efficiency (settable at runtime; a latched morl/weights sample wins "
                      "at start)"),
    "w_thickness": (5.0, "weight of wall thickness (settable at runtime)"),
    "seed": (0, "learner seed (exploration, network initialization)"),
    "process_config_path": ("", "process YAML shared with the press: its schedule.bhf_levels_kN are the levels "
                                "this agent commands; empty = the default process"),
    "background_retrain": (True, "retrain in the background (False: inline, stalls the loop)"),
    "retrain_mode": ("thread", "where a background retrain runs: thread (fastest decisions on a quiet 2-core "
                               "machine) | process (a worker process: the fit never holds the agent's GIL)"),
    "checkpoint_path": ("", "learner checkpoint file ('{node}' = the node's namespace and name as folders); "
                            "empty = no checkpoints"),
    "checkpoint_period": (100, "write the checkpoint every this many episodes (and on shutdown)"),
    "resume": (True, "load checkpoint_path at start when it exists"),
    "take_checkpoint_learner": (False, "resume a checkpoint whose learner settings differ from these parameters "
                                       "and run the checkpoint's learner (False: refuse to start)"),
    "log_path": ("", "MCAP log of this run ('{stamp}' = start time, '{node}' as above); empty = no log"),
    "log_fsync": (False, "fsync the log at every episode end (power-loss safe, slower)"),
    "log_rotate_episodes": (0, "start a new log part (<stem>.partNNN.mcap) after this many episodes in the "
                               "current one (bounds the writer's in-memory index); 0 = one file per run"),
    "episode_timeout_s": (5.0, "discard an unfinished episode after this long without a press message for it"),
    "weights_discovery_s": (1.0, "listen this long for latched morl/weights before controlling"),
    "weights_key_file": ("", "HMAC key file: only morl/weights signed with this key are taken (morl-reconfigure "
                             "--key-file signs); empty = unsigned weights are taken"),
    "stats_path": ("", "JSON file for decision-latency statistics, written on shutdown; empty = none"),
}


class AgentConfigError(ValueError):
    """Invalid agent settings (a start-up error: one line, exit status 2)."""


LEARNER_PRESET_PARAMETER = "learner_preset"
LEARNER_PRESET_DOC = ("where the learner parameters take their defaults: '' = the learner's defaults, 'paper' = "
                      "the seed paper's settings (config/learner_paper.yaml); set parameters still win")


def learner_preset_defaults(preset: str):
    """The :class:`LearnerConfig` a preset name stands for ('' = the defaults); AgentConfigError otherwise."""
    from morl_control.learning.nfq import PRESETS, LearnerConfig

    if preset == "":
        return LearnerConfig()
    if preset not in PRESETS:
        raise AgentConfigError(f"parameter {LEARNER_PRESET_PARAMETER} = {preset!r}; choose '' (the defaults) or one "
                               f"of {sorted(PRESETS)}")
    return LearnerConfig.from_dict({"preset": preset})


def learner_setting_name(config) -> str:
    """'defaults', '<preset> preset' or 'custom': which named setting a LearnerConfig is, variant, update
    and the runtime-only torch_threads aside (the start-up line names those)."""
    from morl_control.learning.nfq import PRESETS, LearnerConfig

    def essence(c) -> dict[str, Any]:
        return {k: v for k, v in c.to_dict().items() if k not in ("variant", "update", "torch_threads")}

    named = {"defaults": LearnerConfig(), **{f"{p} preset": LearnerConfig.from_dict({"preset": p}) for p in PRESETS}}
    return next((name for name, c in named.items() if essence(c) == essence(config)), "custom")


def learner_parameters(preset: str = "") -> dict[str, tuple[Any, str]]:
    """(default, description) of every learner parameter, read off the preset's LearnerConfig."""
    defaults = learner_preset_defaults(preset)
    out: dict[str, tuple[Any, str]] = {}
    for name, value in defaults.to_dict().items():
        if name == "hidden_layers":
            for stage, sizes in enumerate(value):
                out[f"hidden_stage_{stage}"] = (list(sizes), f"hidden layer sizes of the stage-{stage} Q network")
        elif name == "weight_grid":
            out["weight_grid"] = ([float(x) for pair in value for x in pair],
                                  "weight_conditioned: training weights, flat (w_infeed, w_thickness) pairs")
        elif name == "lbfgs":
            for key, sub in asdict(defaults.lbfgs).items():
                out[f"lbfgs.{key}"] = (sub, f"L-BFGS setting {key}")
        else:
            out[name] = (value, LEARNER_PARAMETER_DOCS.get(name, f"learner setting {name}"))
    return out


def learner_config_dict(values: Mapping[str, Any]) -> dict[str, Any]:
    """The learner parameters in ``LearnerConfig.from_dict`` form."""
    out: dict[str, Any] = {"hidden_layers": [], "lbfgs": {}}
    stages = sorted(int(k.rsplit("_", 1)[1]) for k in values if k.startswith("hidden_stage_"))
    for name, value in values.items():
        if name.startswith("hidden_stage_"):
            continue
        if name.startswith("lbfgs."):
            out["lbfgs"][name.split(".", 1)[1]] = value
        elif name == "weight_grid":
            flat = list(value)
            if len(flat) % 2:
                raise AgentConfigError(f"parameter weight_grid needs (w_infeed, w_thickness) pairs, got {flat}")
            out["weight_grid"] = [flat[i:i + 2] for i in range(0, len(flat), 2)]
        else:
            out[name] = value
    out["hidden_layers"] = [list(values[f"hidden_stage_{k}"]) for k in stages]
    return out


def learner_config(values: Mapping[str, Any]):
    """The :class:`LearnerConfig` of the learner parameters; AgentConfigError names a bad one."""
    from morl_control.learning.nfq import ConfigError, LearnerConfig

    try:
        return LearnerConfig.from_dict(learner_config_dict(values))
    except ConfigError as exc:
        raise AgentConfigError(str(exc)) from None


def learner_differences(ours: Mapping[str, Any], theirs: Mapping[str, Any]) -> list[str]:
    """``name: checkpoint X, parameters Y`` for each learner setting that differs (``torch_threads`` is a
    runtime setting, not part of what was learnt)."""
    out = []
    for key in sorted(set(ours) | set(theirs)):
        if key == "torch_threads":
            continue
        a, b = theirs.get(key), ours.get(key)
        if _plain(a) != _plain(b):
            out.append(f"{key}: checkpoint {_plain(a)!r}, parameters {_plain(b)!r}")
    return out


def _plain(value: Any) -> Any:
    if isinstance(value, Mapping):
        return {k: _plain(v) for k, v in value.items()}
    if isinstance(value, (list, tuple)):
        return [_plain(v) for v in value]
    return value


def node_folder(fully_qualified_name: str) -> str:
    """``/cell1/agent`` -> ``cell1/agent``: a node's namespace and name as relative folders."""
    return fully_qualified_name.strip("/") or "agent"


def expand_path(template: str, node: str, stamp: str | None = None) -> Path | None:
    """A path parameter with its placeholders filled; None for the empty string (feature off)."""
    if not template:
        return None
    text = template.replace("{node}", node_folder(node))
    text = text.replace("{stamp}", stamp if stamp is not None else time.strftime("%Y%m%d-%H%M%S"))
    if "{" in text or "}" in text:
        raise AgentConfigError(f"path {template!r} has an unknown placeholder; known: {{node}}, {{stamp}}")
    return Path(text).expanduser()


@dataclass(frozen=True)
class AgentSettings:
    """The node's own settings, checked (everything but the learner's)."""

    w_infeed: float
    w_thickness: float
    seed: int
    process_config_path: str
    background_retrain: bool
    retrain_mode: str
    checkpoint_path: Path | None
    checkpoint_period: int
    resume: bool
    take_checkpoint_learner: bool
    log_path: Path | None
    log_fsync: bool
    log_rotate_episodes: int
    episode_timeout_s: float
    weights_discovery_s: float
    weights_key_file: str
    stats_path: Path | None
    node: str = "/agent"

    @classmethod
    def from_values(cls, values: Mapping[str, Any], node: str = "/agent") -> AgentSettings:
        """Checked settings from the parameter values; AgentConfigError names the first bad one."""
        v = dict(values)
        for name in ("background_retrain", "resume", "take_checkpoint_learner", "log_fsync"):
            if not isinstance(v[name], bool):
                raise AgentConfigError(f"parameter {name} must be true or false, got {v[name]!r}")
        for name in ("seed", "checkpoint_period", "log_rotate_episodes"):
            if isinstance(v[name], bool) or not isinstance(v[name], int):
                raise AgentConfigError(f"parameter {name} must be an integer, got {v[name]!r}")
        for name in ("w_infeed", "w_thickness", "episode_timeout_s", "weights_discovery_s"):
            if isinstance(v[name], bool) or not isinstance(v[name], (int, float)) or not math.isfinite(v[name]):
                raise AgentConfigError(f"parameter {name} must be a finite number, got {v[name]!r}")
        for name in ("process_config_path", "retrain_mode", "weights_key_file", *PATH_PARAMETERS):
            if not isinstance(v[name], str):
                raise AgentConfigError(f"parameter {name} must be a string, got {v[name]!r}")
        try:
            check_weights(v["w_infeed"], v["w_thickness"])
        except WeightsError as exc:
            raise AgentConfigError(f"parameters w_infeed/w_thickness: {exc}") from None
        if v["retrain_mode"] not in RETRAIN_MODES:
            raise AgentConfigError(f"parameter retrain_mode must be one of {list(RETRAIN_MODES)}, "
                                   f"got {v['retrain_mode']!r}")
        if v["checkpoint_period"] < 1:
            raise AgentConfigError(f"parameter checkpoint_period must be >= 1, got {v['checkpoint_period']}")
        if v["log_rotate_episodes"] < 0:
            raise AgentConfigError(f"parameter log_rotate_episodes must be >= 0 (0 = no rotation), "
                                   f"got {v['log_rotate_episodes']}")
        if not v["episode_timeout_s"] > 0:
            raise AgentConfigError(f"parameter episode_timeout_s must be > 0, got {v['episode_timeout_s']}")
        if v["weights_discovery_s"] < 0:
            raise AgentConfigError(f"parameter weights_discovery_s must be >= 0, got {v['weights_discovery_s']}")
        stamp = time.strftime("%Y%m%d-%H%M%S")
        return cls(
            w_infeed=float(v["w_infeed"]), w_thickness=float(v["w_thickness"]), seed=int(v["seed"]),
            process_config_path=v["process_config_path"], background_retrain=v["background_retrain"],
            retrain_mode=v["retrain_mode"], checkpoint_path=expand_path(v["checkpoint_path"], node, stamp),
            checkpoint_period=int(v["checkpoint_period"]), resume=v["resume"],
            take_checkpoint_learner=v["take_checkpoint_learner"], log_path=expand_path(v["log_path"], node, stamp),
            log_fsync=v["log_fsync"], log_rotate_episodes=int(v["log_rotate_episodes"]),
            episode_timeout_s=float(v["episode_timeout_s"]), weights_discovery_s=float(v["weights_discovery_s"]),
            weights_key_file=v["weights_key_file"], stats_path=expand_path(v["stats_path"], node, stamp), node=node)

    def metadata(self) -> dict[str, Any]:
        """The settings as plain values (the log's ``agent`` metadata)."""
        out = asdict(self)
        return {k: (str(val) if isinstance(val, Path) else ("" if val is None else val)) for k, val in out.items()}


def bhf_levels_of(process_config_path: str) -> tuple[float, ...]:
    """The BHF levels of the process description the press uses (the defaults when the path is empty)."""
    from sim_node.process import ConfigError, ProcessConfig

    try:
        config = ProcessConfig.from_yaml(process_config_path) if process_config_path else ProcessConfig()
    except (ConfigError, OSError) as exc:
        raise AgentConfigError(f"parameter process_config_path: {exc}") from None
    return tuple(float(level) for level in config.schedule.bhf_levels_kN)
