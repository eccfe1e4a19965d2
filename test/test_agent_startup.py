"""Start-up errors of the agent as an operator meets them: each is one line naming what is wrong, exit
status 2, no traceback, and nothing is written."""
from __future__ import annotations

import pytest

from conftest import python_module_command

AGENT = "morl_control.ros.agent_node"

CASES = [
    (["-p", "weights_discovery_s:=.nan"], "weights_discovery_s must be a finite number"),
    (["-p", "episode_timeout_s:=.inf"], "episode_timeout_s must be a finite number"),
    (["-p", "w_infeed:=-1.0"], "w_infeed must be non-negative"),
    (["-p", "w_infeed:=0.0", "-p", "w_thickness:=0.0"], "weights must not be all zero"),
    (["-p", "retrain_mode:=gpu"], "retrain_mode must be one of"),
    (["-p", "log_path:=/proc/no/such/run.mcap"], "cannot start"),
    (["-p", "checkpoint_path:=runs/{cell}/a.pt"], "unknown placeholder"),
    (["-p", "process_config_path:=/no/such/process.yaml"], "process_config_path"),
    (["-p", "no_such_setting:=1"], "unknown agent parameters ['no_such_setting']"),
    (["-p", "weights_key_file:=/no/such/key"], "key"),
    (["-p", "learner_preset:=papers"], "learner_preset = 'papers'"),
]


@pytest.mark.parametrize("args,needle", CASES, ids=[c[1][:30] for c in CASES])
def test_bad_setting_is_one_line_and_exit_2(spawn, tmp_path, args, needle):
    proc = spawn("agent", python_module_command(AGENT, "--ros-args", *args))
    assert proc.wait(60) == 2, proc.output()
    lines = [line for line in proc.output().splitlines() if line.strip() and not line.startswith("[INFO]")]
    assert len(lines) == 1 and lines[0].startswith("agent: ") and needle in lines[0], proc.output()


def test_the_paper_preset_sets_the_learner_and_set_parameters_still_win(spawn):
    paper = spawn("paper", python_module_command(AGENT, "--ros-args", "-p", "learner_preset:=paper",
                                                 "-p", "weights_discovery_s:=0.0"))
    assert paper.wait_for_output("agent ready: learner morl/off_policy (paper preset), state row, ensemble 1", 90), \
        paper.output()
    assert paper.stop() == 0
    changed = spawn("changed", python_module_command(AGENT, "--ros-args", "-p", "learner_preset:=paper",
                                                     "-p", "ensemble:=2", "-p", "weights_discovery_s:=0.0"))
    assert changed.wait_for_output("agent ready: learner morl/off_policy (custom), state row, ensemble 2", 90), \
        changed.output()
    assert changed.stop() == 0


def test_checkpoint_of_another_learner_is_refused_listing_the_differences(spawn, tmp_path):
    checkpoint = tmp_path / "a.pt"
    first = spawn("first", python_module_command(AGENT, "--ros-args", "-p", f"checkpoint_path:={checkpoint}",
                                                 "-p", "weights_discovery_s:=0.0"))
    assert first.wait_for_output("agent ready", 90), first.output()
    assert first.stop() == 0 and checkpoint.exists()
    other = spawn("other", python_module_command(AGENT, "--ros-args", "-p", f"checkpoint_path:={checkpoint}",
                                                 "-p", "variant:=baseline", "-p", "update:=on_policy"))
    assert other.wait(60) == 2
    lines = [line for line in other.output().splitlines() if line.startswith("agent:")]
    assert len(lines) == 1 and "update: checkpoint 'off_policy', parameters 'on_policy'" in lines[0] \
        and "variant: checkpoint 'morl', parameters 'baseline'" in lines[0] and "take_checkpoint_learner" in lines[0]
    taken = spawn("taken", python_module_command(AGENT, "--ros-args", "-p", f"checkpoint_path:={checkpoint}",
                                                 "-p", "variant:=baseline", "-p", "take_checkpoint_learner:=true"))
    assert taken.wait_for_output("agent ready: learner morl/off_policy", 90), taken.output()
    assert taken.stop() == 0
