"""The press protocol without DDS (sim_node.press): stages, checks, modes, the start, pairing, settings."""
from __future__ import annotations

import math

import numpy as np
import pytest
from hypothesis import given, settings
from hypothesis import strategies as st

from morl_interfaces.facts import DEFAULT_BHF_LEVELS_KN, N_STAGES
from morl_interfaces.topics import EPISODE_RESULT, OBSERVATION
from sim_node.press import (
    PRESS_PARAMETERS,
    STALL_RESENDS,
    STATUS_GRACE_S,
    STATUS_WAIT_S,
    Log,
    PressConfigError,
    PressProtocol,
    PressSettings,
    Publish,
)
from sim_node.process import DeepDrawingProcess, ProcessConfig

LEVELS = list(DEFAULT_BHF_LEVELS_KN)
AGENT, INTRUDER, RESTARTED = b"A" * 16, b"I" * 16, b"R" * 16
NODES = {AGENT: "/agent", INTRUDER: "/intruder", RESTARTED: "/agent"}


class Clock:
    def __init__(self):
        self.t = 100.0

    def __call__(self) -> float:
        return self.t


class AppliedForceProcess:
    """A process stand-in whose observation reports the applied force (the protocol is under test,
    not the physics; one real episode takes ~0.1 s)."""

    def reset(self, n):
        return np.zeros((n, 4))

    def step(self, actions):
        row = np.array([[1.0, 2.0, 3.0, LEVELS[int(actions[0])]]])
        info = {"failed": np.zeros(1, bool), "friction": np.full(1, 0.05), "rim_draw_in_mm": np.full(1, 10.0),
                "min_thickness_mm": np.full(1, 0.9)}
        return row, np.ones((1, 2)), False, info


def make(clock=None, nodes=None, process=None, **changes):
    values = {name: default for name, (default, _) in PRESS_PARAMETERS.items()}
    values.update({"first_episode": 0, **changes})
    protocol = PressProtocol(PressSettings.from_parameters(values, LEVELS), LEVELS,
                             process or AppliedForceProcess(), clock=clock or Clock())
    graph = dict(NODES if nodes is None else nodes)
    return protocol, graph


def published(outputs, topic):
    return [o.values for o in outputs if isinstance(o, Publish) and o.topic == topic]


def logs(outputs, level=None):
    return [o.text for o in outputs if isinstance(o, Log) and (level is None or o.level == level)]


def command(protocol, graph, bhf, sender=AGENT, episode=None, stage=None):
    values = {"episode": protocol.episode if episode is None else episode,
              "stage": protocol.stage if stage is None else stage, "bhf_kN": bhf}
    return protocol.on_command(values, sender, lambda: graph)


def test_a_lockstep_episode_publishes_every_stage_in_topic_order_and_applies_the_commands():
    protocol, graph = make(episodes=2, process=DeepDrawingProcess(ProcessConfig(), seed=0))
    out = protocol.tick()
    first = published(out, OBSERVATION.name)
    assert first and list(first[0]) == list(OBSERVATION.fields) and (first[0]["episode"], first[0]["stage"]) == (0, 0)
    schedule = [40.0, 60.0, 140.0, 20.0, 100.0]
    observations, results = [], []
    for bhf in schedule:
        out = command(protocol, graph, bhf)
        observations += published(out, OBSERVATION.name)
        results += published(out, EPISODE_RESULT.name)
    assert [(o["episode"], o["stage"]) for o in observations] == [(0, k) for k in range(1, N_STAGES + 1)] + [(1, 0)]
    assert [o["bhf_applied_kN"] for o in observations[:N_STAGES]] == schedule
    assert len(results) == 1 and list(results[0]) == list(EPISODE_RESULT.fields) and results[0]["episode"] == 0
    assert results[0]["deadline_missed"] == 0 and all(math.isfinite(v) for v in results[0].values())
    # The reduced model gives the same numbers as the process driven directly with that schedule.
    process = DeepDrawingProcess(ProcessConfig(), seed=0)
    process.reset(1)
    for bhf in schedule:
        obs, reward, _, _ = process.step(np.array([LEVELS.index(bhf)]))
    assert observations[N_STAGES - 1]["punch_force_N"] == obs[0, 0]
    assert (results[0]["reward_infeed"], results[0]["reward_thickness"]) == tuple(reward[0])
    for bhf in schedule:
        out = command(protocol, graph, bhf)
    assert protocol.finished and protocol.episodes_done == 2 and published(out, EPISODE_RESULT.name)[0]["episode"] == 1


def test_wrong_commands_are_rejected_with_a_reason_and_duplicates_are_benign():
    protocol, graph = make()
    assert "while no stage is pending" in logs(command(protocol, graph, 40.0))[0]
    protocol.tick()
    cases = [({"stage": 3}, "waits for episode 0 stage 0"), ({"episode": 9}, "waits for episode 0 stage 0"),
             ({"bhf": 50.0}, "is not one of the levels")]
    for change, reason in cases:
        out = command(protocol, graph, change.get("bhf", 40.0), episode=change.get("episode"),
                      stage=change.get("stage"))
        assert reason in logs(out, "warning")[0] and not published(out, OBSERVATION.name)
    assert protocol.rejected_commands == 4 and (protocol.episode, protocol.stage) == (0, 0)
    command(protocol, graph, 40.0)
    assert protocol.stage == 1
    assert "waits for episode 0 stage 1" in logs(command(protocol, graph, 40.0, stage=0))[0]  # stale: stage passed
    assert command(protocol, graph, 40.0) == [] or protocol.stage == 2
    assert "malformed command" in logs(protocol.on_malformed("2 labels but 3 values"))[0]


def test_lockstep_resends_the_pending_observation_and_warns_once_when_stalled():
    clock = Clock()
    protocol, graph = make(clock, resend_s=1.0)
    protocol.tick()
    clock.t += 0.5
    assert protocol.tick() == [] and protocol.wait_s() == pytest.approx(0.5)
    warnings = []
    for _ in range(STALL_RESENDS + 3):
        clock.t += 1.0
        out = protocol.tick()
        assert [(o["episode"], o["stage"]) for o in published(out, OBSERVATION.name)] == [(0, 0)]
        warnings += logs(out, "warning")
    assert len(warnings) == 1 and "does it accept episode 0" in warnings[0]


def test_timed_mode_holds_the_safe_bhf_on_a_missed_deadline_and_flags_the_episode():
    clock = Clock()
    protocol, graph = make(clock, mode="timed", period_s=0.05, safe_bhf_kN=80.0)
    protocol.tick()
    command(protocol, graph, 120.0)
    assert protocol.stage == 0  # a stage lasts its whole period
    clock.t += 0.05
    out = protocol.tick()
    assert published(out, OBSERVATION.name)[0]["bhf_applied_kN"] == 120.0
    results = []
    for _ in range(N_STAGES - 1):  # no command at all: the safe force, counted and flagged
        clock.t += 0.05
        out = protocol.tick()
        assert "holding safe BHF 80 kN" in logs(out, "warning")[0]
        results += published(out, EPISODE_RESULT.name)
    assert protocol.deadline_misses == N_STAGES - 1 and results[0]["deadline_missed"] == 1


def status(next_episode):
    return {"episode_count": next_episode, "epsilon": 0.1, "sample_episodes": next_episode, "retrain_count": 0,
            "last_retrain_end_s": 0.0, "last_retrain_duration_s": 0.0, "next_episode": next_episode,
            "log_degraded": 0, "unlogged_episodes": 0}


def first_observation(protocol, clock, status_publishers=0, limit=10.0):
    start = clock.t
    while clock.t - start < limit:
        out = protocol.tick(controller_matched=True, status_publishers=status_publishers)
        if published(out, OBSERVATION.name):
            return published(out, OBSERVATION.name)[0]["episode"], clock.t - start, out
        clock.t += 0.05
    return None, limit, []


def test_the_first_episode_continues_from_the_agent_status_or_starts_at_zero():
    clock = Clock()
    protocol, _ = make(clock, first_episode=-1)
    assert protocol.tick(controller_matched=False) and protocol.running_since is None
    protocol.on_status(status(37))
    assert first_observation(protocol, clock)[:2] == (37, 0.0)
    protocol, _ = make(clock, first_episode=-1)  # a controller without a status publisher
    episode, waited, out = first_observation(protocol, clock)
    assert episode == 0 and waited == pytest.approx(STATUS_GRACE_S, abs=0.06)
    assert "no agent status" in logs(out)[0]
    protocol, _ = make(clock, first_episode=-1)  # a status publisher that stays silent
    episode, waited, out = first_observation(protocol, clock, status_publishers=1)
    assert episode == 0 and waited == pytest.approx(STATUS_WAIT_S, abs=0.06) and logs(out, "warning")
    protocol, _ = make(clock, first_episode=5)  # an explicit id wins over the status
    protocol.on_status(status(37))
    assert first_observation(protocol, clock)[0] == 5


def test_no_controller_within_the_wait_limit_ends_with_status_1():
    clock = Clock()
    protocol, _ = make(clock, wait_for_agent_s=2.0)
    while not protocol.finished:
        out = protocol.tick(controller_matched=False)
        clock.t += 0.1
    assert protocol.exit_status == 1 and "no controller matched within 2 s" in logs(out, "error")[0]


def test_stop_request_ends_the_run_at_the_next_tick():
    protocol, graph = make()
    protocol.tick()
    command(protocol, graph, 40.0)
    protocol.request_stop()
    assert protocol.tick() == [] and protocol.finished and protocol.episodes_done == 0
    assert "press done: 0 episodes" in protocol.summary()


def test_only_the_paired_publisher_commands_and_each_intruder_is_logged_once():
    protocol, graph = make()
    protocol.tick()
    out = command(protocol, graph, 40.0)
    assert "paired with the agent /agent" in logs(out)[0]
    lines = []
    for _ in range(4):
        out = command(protocol, graph, 140.0, sender=INTRUDER)
        assert not published(out, OBSERVATION.name)
        lines += logs(out)
    assert len(lines) == 1 and "rejecting commands from /intruder" in lines[0]
    assert protocol.stage == 1 and protocol.rejected_commands == 0  # counted apart from bad commands
    assert "4 commands from 1 unpaired publishers" in protocol.summary()
    assert published(command(protocol, graph, 60.0), OBSERVATION.name)[0]["bhf_applied_kN"] == 60.0


def test_the_pairing_follows_a_stopped_or_restarted_agent():
    clock = Clock()
    protocol, graph = make(clock)
    protocol.tick()
    command(protocol, graph, 40.0)
    assert not published(command(protocol, graph, 60.0, sender=RESTARTED), OBSERVATION.name)  # agent still talks
    clock.t += 1.5  # the agent went silent; a new publisher of the same node commands: a restart
    out = command(protocol, graph, 60.0, sender=RESTARTED)
    assert "(a restart)" in logs(out)[0] and published(out, OBSERVATION.name)[0]["bhf_applied_kN"] == 60.0
    assert protocol.pairing.paired == RESTARTED
    del graph[RESTARTED]  # a clean stop: its publisher left the graph; anyone's next valid command pairs
    out = command(protocol, graph, 80.0, sender=INTRUDER)
    assert "left press/bhf_command" in logs(out)[0] and protocol.pairing.paired == INTRUDER


def test_a_configured_agent_node_is_the_only_commander():
    protocol, graph = make(agent_node="/agent")
    protocol.tick()
    out = command(protocol, graph, 140.0, sender=INTRUDER)
    assert "only from the configured agent_node /agent" in logs(out, "warning")[0] and protocol.stage == 0
    command(protocol, graph, 40.0, sender=AGENT)
    command(protocol, graph, 60.0, sender=RESTARTED)  # another publisher of the same node
    assert protocol.stage == 2


@settings(max_examples=40, deadline=None)
@given(st.lists(st.tuples(st.sampled_from([AGENT, INTRUDER]), st.integers(-1, 1), st.sampled_from(LEVELS)),
                max_size=60))
def test_applied_forces_are_always_the_paired_agents(events):
    protocol, graph = make()
    protocol.tick()
    command(protocol, graph, 20.0)  # the agent pairs
    taken = {(0, 0): 20.0}
    applied = {}
    for sender, stage_offset, bhf in events:
        key = (protocol.episode, max(protocol.stage + stage_offset, 0))
        pending = (protocol.episode, protocol.stage)
        out = command(protocol, graph, bhf, sender=sender, stage=key[1])
        if sender == AGENT and key == pending:
            taken.setdefault(key, bhf)
        for obs in published(out, OBSERVATION.name):
            if obs["stage"] > 0:
                applied[(obs["episode"], obs["stage"] - 1)] = obs["bhf_applied_kN"]
    assert all(taken[key] == bhf for key, bhf in applied.items())


@pytest.mark.parametrize("change, message", [
    ({"resend_s": math.inf}, "resend_s must be a finite number of seconds > 0"),
    ({"resend_s": 0.0}, "resend_s must be a finite"),
    ({"period_s": math.nan}, "period_s must be a finite"),
    ({"wait_for_agent_s": -1.0}, "wait_for_agent_s must be a finite number of seconds >= 0"),
    ({"seed": 1.5}, "seed must be an integer, got 1.5"),
    ({"seed": True}, "seed must be an integer"),
    ({"episodes": 2.0}, "episodes must be an integer"),
    ({"first_episode": -2}, "first_episode must be >= -1"),
    ({"safe_bhf_kN": 90.0}, "is not one of the BHF levels"),
    ({"mode": "fast"}, "mode must be one of"),
    ({"agent_node": "agent"}, "agent_node must be a fully qualified node name"),
])
def test_bad_settings_name_the_parameter(change, message):
    values = {name: default for name, (default, _) in PRESS_PARAMETERS.items()}
    values.update(change)
    with pytest.raises(PressConfigError, match=message.replace("(", r"\(").replace(")", r"\)")):
        PressSettings.from_parameters(values, LEVELS)


def test_the_press_description_round_trips_and_bad_ones_are_named():
    import json

    from morl_interfaces.description import parse_press_description, press_description
    from morl_interfaces.topics import MessageError

    text = press_description(LEVELS, "/cell1/press")
    assert json.loads(text) == {"bhf_levels_kN": LEVELS, "n_stages": N_STAGES, "node": "/cell1/press"}
    assert parse_press_description(text)["bhf_levels_kN"] == LEVELS
    good = json.loads(text)
    for change, message in [({"bhf_levels_kN": [40.0, 20.0]}, "increasing order"),
                            ({"bhf_levels_kN": [20.0, float("nan")]}, "positive finite"),
                            ({"bhf_levels_kN": []}, "positive finite"), ({"n_stages": 0}, "positive integer"),
                            ({"n_stages": True}, "positive integer"), ({"node": "press"}, "fully qualified"),
                            ({"extra": 1}, "expected the keys")]:
        with pytest.raises(MessageError, match=message):
            parse_press_description(json.dumps({**good, **change}))
    with pytest.raises(MessageError, match="not JSON"):
        parse_press_description("{levels: 1")
