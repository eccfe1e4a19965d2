"""Bad input on every input topic and in every file, property-based (hypothesis).

Topics are fed to the real node callbacks in this process (the same code DDS delivery calls); each bad
message must be rejected with a counted, logged reason while memory (D), models, log, weights and the
episode in progress stay exactly as they were. Files: checkpoints, YAML configs, ROS parameter files
and MCAP logs must load or fail with the module's own error naming the problem, never execute anything.
"""
import math
import pickle
import subprocess
import sys
from pathlib import Path

import numpy as np
import pytest
import torch
import yaml
from hypothesis import HealthCheck, given, settings
from hypothesis import strategies as st
from rclpy.parameter import Parameter
from std_msgs.msg import Float64MultiArray, MultiArrayDimension

from morl_control.learning.checkpoint import CheckpointError, load_checkpoint, save_learner
from morl_control.log import EpisodeLogWriter, read_log
from morl_interfaces.ros_io import to_msg
from morl_interfaces.topics import BHF_COMMAND, EPISODE_RESULT, OBSERVATION, WEIGHTS

REPO = Path(__file__).resolve().parents[1]
FIXTURE_SETTINGS = settings(max_examples=60, deadline=None,
                            suppress_health_check=[HealthCheck.function_scoped_fixture])
LEVELS = (20.0, 40.0, 60.0, 80.0, 100.0, 120.0, 140.0)
FINISHED_EPISODES = 3  # learned before the bad input; episode 3 is in progress at stage 2


def off_grid(value: float) -> bool:
    return min(abs(value - level) for level in LEVELS) > 1e-3


def raw_msg(labels, data, data_offset=0) -> Float64MultiArray:
    msg = Float64MultiArray()
    msg.layout.dim = [MultiArrayDimension(label=label, size=1, stride=1) for label in labels]
    msg.layout.data_offset = data_offset
    msg.data = [float(x) for x in data]
    return msg


def press_episode(process, episode: int, stages: int = 6):
    """Observation messages (and the result after a full episode) as the press sends them."""
    from sim_node.process import OBSERVATION_FIELDS

    rows = [process.reset(1)[0]]
    reward = info = None
    for _ in range(stages - 1):
        obs, reward, _, info = process.step(np.array([3]))
        rows.append(obs[0])
    observations = [to_msg(OBSERVATION, {"episode": episode, "stage": k,
                                         **dict(zip(OBSERVATION_FIELDS, row, strict=True))})
                    for k, row in enumerate(rows)]
    result = None if stages < 6 else to_msg(EPISODE_RESULT, {
        "episode": episode, "reward_infeed": float(reward[0, 0]), "reward_thickness": float(reward[0, 1]),
        "failed": int(info["failed"][0]), "deadline_missed": 0, "sim_friction": float(info["friction"][0]),
        "sim_rim_draw_in_mm": float(info["rim_draw_in_mm"][0]),
        "sim_min_thickness_mm": float(info["min_thickness_mm"][0])})
    return observations, result


@pytest.fixture(scope="module")
def agent(ros_context, tmp_path_factory):
    """An AgentNode (in this process) with 3 learned episodes and episode 3 in progress at stage 2."""
    from morl_control.ros.agent_node import AgentNode
    from sim_node.process import DeepDrawingProcess

    tmp = tmp_path_factory.mktemp("agent")
    node = AgentNode(context=ros_context, parameter_overrides=[
        Parameter("log_path", value=str(tmp / "run.mcap")), Parameter("checkpoint_path", value=str(tmp / "a.pt")),
        Parameter("retrain_every", value=2), Parameter("lbfgs.max_iter", value=5),
        Parameter("background_retrain", value=False)])
    process = DeepDrawingProcess(seed=1)
    for episode in range(FINISHED_EPISODES):
        observations, result = press_episode(process, episode)
        for msg in observations:
            node._on_observation(msg)
        node._on_result(result)
    partial, _ = press_episode(process, FINISHED_EPISODES, stages=3)
    for msg in partial:
        node._on_observation(msg)
    assert node.core.learner.dataset_size == FINISHED_EPISODES and node.core.retrain_count == 1
    node.valid_partial = partial  # the messages already received for the episode in progress
    yield node
    node.core.shutdown()
    node.destroy_node()


def snapshot(node) -> dict:
    node = node.core
    obs, actions, rewards = node.learner.dataset(0)
    current = node.current
    return {"obs": obs, "actions": actions, "rewards": rewards,
            "thetas": [t.clone() for t in node.learner.models.thetas],
            "logged": node.log.messages_written, "weights": node.weights.copy(),
            "pending": None if node.pending_weights is None else node.pending_weights.copy(),
            "episode": current.episode, "current_obs": current.observations.copy(),
            "current_actions": current.actions.copy(), "awaiting": sorted(node.awaiting_result),
            "episodes": node.learner.episode_count, "retrains": node.retrain_count}


def assert_unchanged(before: dict, after: dict) -> None:
    for key in before:
        if key == "thetas":
            assert all(torch.equal(a, b) for a, b in zip(before[key], after[key], strict=False)), "models changed"
        elif isinstance(before[key], np.ndarray):
            np.testing.assert_array_equal(before[key], after[key], err_msg=key)
        else:
            assert before[key] == after[key], key


def assert_rejected(node, msg, callback) -> None:
    before, rejected = snapshot(node), node.core.rejected_messages
    callback(msg)
    assert node.core.rejected_messages == rejected + 1, "the bad message must be rejected and counted"
    assert_unchanged(before, snapshot(node))


# ------------------------------------------------------------------------------------- strategies
ANY_FLOAT = st.floats(allow_nan=True, allow_infinity=True, width=64)
LABEL = st.sampled_from(["episode", "stage", "punch_force_N", "blank_infeed_mm", "bh_offset_mm", "bhf_applied_kN",
                         "bhf_kN", "w_infeed", "w_thickness", "w_speed", "", "reward_infeed"]) | st.text(max_size=8)


def malformed(spec):
    """Messages whose labels or lengths do not follow ``spec`` (missing, extra, repeated, renamed)."""
    def bad(draw_labels_data):
        labels, data, offset = draw_labels_data
        same = sorted(labels) == sorted(spec.fields) and len(set(labels)) == len(labels)
        return not (same and len(labels) == len(data) and offset == 0)
    return st.tuples(st.lists(LABEL, max_size=10), st.lists(ANY_FLOAT, max_size=10),
                     st.sampled_from([0, 0, 1, 7])).filter(bad).map(lambda t: raw_msg(*t))


def with_field(spec, base: dict, field_strategy):
    """A well-labelled message of ``spec`` with one field replaced by a drawn bad value."""
    def build(pair):
        name, value = pair
        values = dict(base, **{name: value})
        order = list(spec.fields)
        return raw_msg(order, [values[f] for f in order])
    return field_strategy.map(build)


NON_FINITE = st.sampled_from([math.nan, math.inf, -math.inf])
HUGE = st.floats(min_value=1e9, max_value=1e300) | st.floats(min_value=-1e300, max_value=-1e9)


# ------------------------------------------------------------------------------------- agent topics
@FIXTURE_SETTINGS
@given(st.data())
def test_bad_observations_are_rejected_and_change_nothing(agent, data):
    episode = FINISHED_EPISODES
    good = {"episode": episode, "stage": 3, "punch_force_N": 60000.0, "blank_infeed_mm": 0.5,
            "bh_offset_mm": 0.01, "bhf_applied_kN": 80.0}
    msg = data.draw(st.one_of(
        malformed(OBSERVATION),
        with_field(OBSERVATION, good, st.tuples(st.sampled_from(OBSERVATION.fields), NON_FINITE)),
        with_field(OBSERVATION, good, st.tuples(st.sampled_from(OBSERVATION.fields[2:]), HUGE)),
        with_field(OBSERVATION, good, st.tuples(st.sampled_from(["episode", "stage"]),
                                                st.floats(-1e6, -1) | st.floats(0.01, 0.99))),
        with_field(OBSERVATION, good, st.tuples(st.just("stage"), st.integers(6, 10**9).map(float))),
        with_field(OBSERVATION, good, st.tuples(st.just("bhf_applied_kN"),  # off the BHF grid
                                                st.floats(0, 140).filter(off_grid))),
        # stale: an episode already learned from
        with_field(OBSERVATION, good, st.tuples(st.just("episode"), st.integers(0, episode - 1).map(float))),
        # a new episode while episode 3 is mid-way (out of order across episodes)
        with_field(OBSERVATION, dict(good, stage=0, punch_force_N=0.0, blank_infeed_mm=0.0, bh_offset_mm=0.0,
                                     bhf_applied_kN=10.0),
                   st.tuples(st.just("episode"), st.integers(episode + 1, 10**9).map(float))),
        # a stage that is already past (out of order within the episode), with other values
        with_field(OBSERVATION, dict(good, stage=1), st.tuples(st.just("punch_force_N"), st.floats(1.0, 1e5))),
    ))
    assert_rejected(agent, msg, agent._on_observation)


def test_repeated_observations_are_answered_not_learned_twice(agent):
    before = snapshot(agent)
    duplicates = agent.core.duplicate_messages
    for msg in agent.valid_partial:  # the press re-sends what it already sent
        agent._on_observation(msg)
    assert agent.core.duplicate_messages == duplicates + len(agent.valid_partial)
    assert_unchanged(before, snapshot(agent))


@FIXTURE_SETTINGS
@given(st.data())
def test_bad_results_are_rejected_and_change_nothing(agent, data):
    good = {"episode": FINISHED_EPISODES, "reward_infeed": 5.0, "reward_thickness": 5.0, "failed": 0,
            "deadline_missed": 0, "sim_friction": 0.05, "sim_rim_draw_in_mm": 10.0, "sim_min_thickness_mm": 2.0}
    msg = data.draw(st.one_of(
        malformed(EPISODE_RESULT),
        with_field(EPISODE_RESULT, good, st.tuples(st.sampled_from(EPISODE_RESULT.fields), NON_FINITE)),
        with_field(EPISODE_RESULT, good, st.tuples(st.sampled_from(["reward_infeed", "reward_thickness"]),
                                                   HUGE | st.floats(-1e6, -1e-6) | st.floats(10.001, 1e6))),
        with_field(EPISODE_RESULT, good, st.tuples(st.sampled_from(["failed", "deadline_missed"]),
                                                   st.integers(2, 10**6).map(float))),
        # a result for an episode that is not in progress: learned already (duplicate) or unknown
        with_field(EPISODE_RESULT, good, st.tuples(st.just("episode"),
                                                   st.integers(0, FINISHED_EPISODES - 1).map(float)
                                                   | st.integers(FINISHED_EPISODES + 1, 10**9).map(float))),
    ))
    assert_rejected(agent, msg, agent._on_result)


@FIXTURE_SETTINGS
@given(st.data())
def test_bad_weights_are_rejected_and_change_nothing(agent, data):
    msg = data.draw(st.one_of(
        malformed(WEIGHTS),
        st.tuples(ANY_FLOAT, ANY_FLOAT).filter(
            lambda w: not all(math.isfinite(x) and 0 <= x <= 1e6 for x in w) or w == (0.0, 0.0))
        .map(lambda w: raw_msg(WEIGHTS.fields, w)),
        st.just(raw_msg(("w_infeed", "w_speed"), (5.0, 5.0))),  # unknown objective
    ))
    assert_rejected(agent, msg, agent._on_weights)


# ------------------------------------------------------------------------------------- press topic
@pytest.fixture(scope="module")
def press(ros_context):
    from sim_node.node import PressNode

    node = PressNode(context=ros_context)
    yield node
    node.destroy_node()


@FIXTURE_SETTINGS
@given(st.data())
def test_bad_commands_are_rejected_by_the_press(press, data):
    good = {"episode": 7, "stage": 2, "bhf_kN": 60.0}
    msg = data.draw(st.one_of(
        malformed(BHF_COMMAND),
        with_field(BHF_COMMAND, good, st.tuples(st.sampled_from(BHF_COMMAND.fields), NON_FINITE | HUGE)),
        with_field(BHF_COMMAND, good, st.tuples(st.just("bhf_kN"),
                                                st.floats(-1e6, 1e6).filter(off_grid))),
        with_field(BHF_COMMAND, good, st.tuples(st.sampled_from(["episode", "stage"]),
                                                st.integers(0, 10**6).filter(lambda v: v not in (2, 7)).map(float))),
    ))
    protocol = press.protocol
    protocol.process.reset(1)
    for _ in range(2):
        protocol.process.step(np.array([0]))
    protocol.episode, protocol.stage, protocol.pending, protocol._accepted = 7, 2, True, None
    rejected = protocol.rejected_commands
    agent = b"agent-publisher-gid"
    press._on_command(msg, agent)
    assert protocol._accepted is None and protocol.rejected_commands == rejected + 1
    press._on_command(to_msg(BHF_COMMAND, good), agent)  # the press still takes the right command
    assert protocol.stage == 3 and protocol._row[3] == 60.0, "stage 2 ran with the good command's 60 kN"
    protocol.pending = False


# ------------------------------------------------------------------------------------- checkpoints
@pytest.fixture(scope="module")
def checkpoint_bytes(tmp_path_factory) -> tuple[Path, bytes]:
    from morl_control.learning.nfq import LearnerConfig, MorlNfq

    learner = MorlNfq(LearnerConfig(hidden_layers=[[3]] * 5), seed=0)
    rng = np.random.default_rng(0)
    for _ in range(4):
        learner.record_episode(rng.uniform(0, 1, (6, 4)), rng.integers(0, 7, 5), rng.uniform(0, 10, 2))
    path = tmp_path_factory.mktemp("ckpt") / "ok.pt"
    save_learner(learner, path, extra={"last_learned_episode": 3})
    return path, path.read_bytes()


@settings(max_examples=80, deadline=None)
@given(st.data())
def test_tampered_checkpoints_are_refused_or_identical(checkpoint_bytes, tmp_path_factory, data):
    path, original = checkpoint_bytes
    reference, _ = load_checkpoint(path)
    content = bytearray(original)
    for _ in range(data.draw(st.integers(1, 4))):
        position = data.draw(st.integers(0, len(content) - 1))
        content[position] = data.draw(st.integers(0, 255).filter(lambda b, p=position: b != content[p]))
    if data.draw(st.booleans()):
        content = content[:data.draw(st.integers(0, len(content)))]
    tampered = tmp_path_factory.mktemp("t") / "t.pt"
    tampered.write_bytes(bytes(content))
    try:
        learner, extra = load_checkpoint(tampered)
    except CheckpointError as exc:
        assert str(tampered) in str(exc)
        return
    # A change torch's zip container ignores (padding, names) may load: then it must be identical.
    for a, b in zip(learner.dataset(0), reference.dataset(0), strict=False):
        np.testing.assert_array_equal(a, b)
    assert extra == {"last_learned_episode": 3}


def test_checkpoints_of_another_version_or_with_code_are_refused_without_running_it(checkpoint_bytes, tmp_path):
    path, _ = checkpoint_bytes
    payload = torch.load(path, weights_only=True)
    payload["version"] = 1
    torch.save(payload, tmp_path / "v1.pt")
    with pytest.raises(CheckpointError, match="version 1 is not supported"):
        load_checkpoint(tmp_path / "v1.pt")
    payload = torch.load(path, weights_only=True)
    payload["rewards"] = payload["rewards"] + 1.0  # consistent shapes, other values, old digest
    torch.save(payload, tmp_path / "edited.pt")
    with pytest.raises(CheckpointError, match="does not match its digest"):
        load_checkpoint(tmp_path / "edited.pt")

    marker = tmp_path / "executed"

    class Exploit:
        def __reduce__(self):
            return (Path.touch, (marker,))

    (tmp_path / "code.pt").write_bytes(pickle.dumps({"format": "morl_nfq_checkpoint", "x": Exploit()}))
    torch.save({"format": "morl_nfq_checkpoint", "x": Exploit()}, tmp_path / "code2.pt")
    for name in ("code.pt", "code2.pt"):
        with pytest.raises(CheckpointError):
            load_checkpoint(tmp_path / name)
    assert not marker.exists(), "loading a checkpoint executed code"


def test_agent_refuses_to_start_from_a_tampered_checkpoint_and_keeps_it(ros_context, checkpoint_bytes, tmp_path):
    from morl_control.ros.agent_node import AgentNode

    _, original = checkpoint_bytes
    path = tmp_path / "agent.pt"
    for position in range(len(original) // 2, len(original)):  # the first flip from the middle that changes content
        bad = bytearray(original)
        bad[position] ^= 0xFF
        path.write_bytes(bytes(bad))
        try:
            load_checkpoint(path)
        except CheckpointError:
            break  # a zip's padding and alignment bytes load unchanged; this byte is content
    with pytest.raises(CheckpointError):
        AgentNode(context=ros_context, parameter_overrides=[
            Parameter("checkpoint_path", value=str(path)), Parameter("log_path", value=str(tmp_path / "x.mcap"))])
    assert path.read_bytes() == bytes(bad), "the refused checkpoint must be kept for inspection"
    assert not (tmp_path / "x.mcap").exists()


# ------------------------------------------------------------------------------------- YAML files
YAML_TEXT = st.one_of(
    st.text(max_size=200),
    st.binary(max_size=100).map(lambda b: b.decode("latin-1")),
    st.recursive(st.none() | st.booleans() | st.integers() | st.floats() | st.text(max_size=5),
                 lambda inner: st.lists(inner, max_size=3) | st.dictionaries(st.text(max_size=12), inner, max_size=4),
                 max_leaves=12).map(lambda d: yaml.safe_dump(d)),
    st.sampled_from(["tasks: [", "!!python/object/apply:os.system ['touch /tmp/pwned']", ": :", "\t- x",
                     "learning_rate: .nan", "tasks:\n  - {w_infeed: -1, w_thickness: 2, episodes: 5}",
                     "retrain_every: 0", "hidden_layers: [[5]]", "friction: {alpha: -3}"]),
)


def config_loaders():
    from morl_control.learning.nfq import LearnerConfig
    from morl_control.ros.run import RunSchedule
    from sim_node.process import ProcessConfig

    return {"learner": LearnerConfig.from_yaml, "process": ProcessConfig.from_yaml, "schedule": RunSchedule.from_yaml}


@settings(max_examples=60, deadline=None)
@given(text=YAML_TEXT, which=st.sampled_from(["learner", "process", "schedule"]), raw=st.booleans())
def test_malformed_yaml_configs_fail_with_a_named_error(tmp_path_factory, text, which, raw):
    path = tmp_path_factory.mktemp("cfg") / "config.yaml"
    if raw:
        path.write_bytes(text.encode("utf-8", "surrogatepass") + b"\xff\xfe")  # not UTF-8 at all
    else:
        path.write_text(text, encoding="utf-8", errors="surrogatepass")
    try:
        config_loaders()[which](path)
    except ValueError as exc:  # ConfigError / ScheduleError are ValueErrors
        assert str(exc), "the error must say what is wrong"
    assert not Path("/tmp/pwned").exists()


def test_malformed_ros_parameter_file_stops_the_agent_with_a_message(tmp_path):
    params = tmp_path / "bad.yaml"
    params.write_text("/**:\n  ros__parameters:\n    retrain_every: [1, \n")
    agent = [sys.executable, "-m", "morl_control.ros.agent_node"]
    proc = subprocess.run([*agent, "--ros-args", "--params-file", str(params)],
                          capture_output=True, text=True, timeout=60, cwd=tmp_path)
    assert proc.returncode == 2, proc.stderr
    assert "Couldn't parse params file" in proc.stderr and "Traceback" not in proc.stderr
    for text, message in (('retrain_every: "abc"', "retrain_every"), ("retrain_evry: 3", "unknown agent parameters")):
        params.write_text(f"/**:\n  ros__parameters:\n    {text}\n")
        agent = [sys.executable, "-m", "morl_control.ros.agent_node"]
        proc = subprocess.run([*agent, "--ros-args", "--params-file", str(params),
                               "-p", "log_path:=''", "-p", "checkpoint_path:=''"],
                              capture_output=True, text=True, timeout=60, cwd=tmp_path)
        assert proc.returncode == 2 and message in proc.stderr and "Traceback" not in proc.stderr, proc.stderr


# ------------------------------------------------------------------------------------- MCAP logs
@pytest.fixture(scope="module")
def small_log(tmp_path_factory) -> tuple[Path, list]:
    from morl_control.log import EpisodeRecord

    path = tmp_path_factory.mktemp("log") / "run.mcap"
    rng = np.random.default_rng(0)
    with EpisodeLogWriter(path, fsync=False) as writer:
        for episode in range(8):
            writer.write_episode(EpisodeRecord(
                episode=episode, observations=rng.uniform(0, 1, (6, 4)), bhf_kN=rng.choice(LEVELS, 5),
                q_vectors=rng.uniform(0, 1, (5, 2)), q_scalarized=rng.uniform(0, 1, 5), epsilon=np.full(5, 0.1),
                explored=np.zeros(5, bool), reward=rng.uniform(0, 10, 2), failed=False, sim_friction=0.05,
                sim_rim_draw_in_mm=10.0, sim_min_thickness_mm=2.0, weights=np.array([5.0, 5.0])))
        writer.mark_discarded(8, "test")
    return path, read_log(path).episodes


@settings(max_examples=80, deadline=None)
@given(st.data())
def test_damaged_logs_are_read_as_far_as_they_are_intact(small_log, tmp_path_factory, data):
    from morl_control.log.replay import main as replay_main

    path, originals = small_log
    content = bytearray(path.read_bytes())
    if data.draw(st.booleans()):
        content = content[:data.draw(st.integers(0, len(content)))]
    for _ in range(data.draw(st.integers(0, 5))):
        if content:
            content[data.draw(st.integers(0, len(content) - 1))] = data.draw(st.integers(0, 255))
    damaged = tmp_path_factory.mktemp("d") / "damaged.mcap"
    damaged.write_bytes(bytes(content))
    contents = read_log(damaged)  # never raises for a damaged file
    by_id = {r.episode: r for r in originals}
    for record in contents.episodes:  # never wrong numbers: a recovered episode is the recorded one
        np.testing.assert_array_equal(record.observations, by_id[record.episode].observations)
        np.testing.assert_array_equal(record.bhf_kN, by_id[record.episode].bhf_kN)
        np.testing.assert_array_equal(record.reward, by_id[record.episode].reward)
    assert isinstance(contents.recovery.summary(), str)
    assert replay_main([str(damaged), "--no-figures"]) in (0, 1)


@pytest.mark.parametrize("overrides, match", [
    ({"backend": "abaqus"}, "backend must be one of"),
    ({"backend": "fem", "mode": "timed"}, "lockstep mode only"),
    ({"backend": "fem", "fem_config_path": "/nonexistent/fem.yaml"}, "cannot read the FE config"),
    ({"backend": "fem", "fem_config_path": str(Path(__file__).parent / "data" / "fem_bad_solver.yaml")},
     "not on PATH"),
    ({"backend": "fem", "process_config_path": str(Path(__file__).parents[1] / "config" / "process.yaml"),
      "process.geometry.sheet_thickness_mm": 2.0, "fem_config_path": str(Path(__file__).parent / "data" /
                                                                           "fem_thick_sheet.yaml")},
     "contradicts the process config"),
])
def test_bad_press_backend_settings_name_the_problem(ros_context, overrides, match):
    from rclpy.parameter import Parameter

    from sim_node.node import PressNode

    with pytest.raises(ValueError, match=match):  # main() turns these into exit status 2 with the message
        PressNode(context=ros_context, parameter_overrides=[Parameter(k, value=v) for k, v in overrides.items()])
