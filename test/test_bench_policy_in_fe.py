"""The policy-in-FE benchmark's loop: each learner presses its own part, choosing every stage's BHF from
that part's observations, on a process with the fast model's interface (the FE backend's in the bench)."""

from __future__ import annotations

import importlib.util
import sys
from pathlib import Path

import numpy as np
import pytest

REPO_ROOT = Path(__file__).resolve().parents[1]


def _bench():
    sys.path.insert(0, str(REPO_ROOT / "bench"))
    spec = importlib.util.spec_from_file_location("bench_policy_in_fe", REPO_ROOT / "bench" / "bench_policy_in_fe.py")
    module = importlib.util.module_from_spec(spec)
    spec.loader.exec_module(module)
    return module


def test_each_policy_presses_its_part_from_its_own_observations():
    from morl_control.learning.nfq import BatchedMorlNfq, LearnerConfig, StateNormalizer
    from morl_interfaces.scalarization import harmonic_mean
    from sim_node.process import DeepDrawingProcess, ProcessConfig, simulate_schedules

    bench = _bench()
    process = ProcessConfig()
    weights = np.array([[5.0, 5.0], [2.0, 8.0], [8.0, 2.0]])
    learner = BatchedMorlNfq(LearnerConfig.from_dict({}), 3, weights, seed=[100, 101, 102],
                             normalizer=StateNormalizer.from_process_config(process))
    bench.train_lockstep([bench.Group("default", "beta_3_15", process, learner, weights)], 60, seed=7,
                         log=lambda _: None)
    asked: list[list[list[int]]] = []
    parts = bench.press_in_loop(learner, [DeepDrawingProcess(process, seed=j) for j in range(3)], 0.042,
                                prefetch=asked.append)
    schedules = parts["schedules"]
    # Every stage asks for the distinct prefixes chosen so far, once each.
    assert [len(p[0]) for p in asked] == [1, 2, 3, 4, 5]
    assert asked[-1] == [list(s) for s in dict.fromkeys(map(tuple, schedules.tolist()))]
    # The parts are those schedules pressed at that friction, scored with each learner's weights.
    expected = simulate_schedules(schedules, 0.042, process)
    np.testing.assert_allclose(parts["rewards"], expected["rewards"])
    np.testing.assert_array_equal(parts["failed"], expected["failed"])
    np.testing.assert_allclose(parts["h"], harmonic_mean(expected["rewards"], weights))
    # Greedy and seeded: the same parts replay the same schedules.
    again = bench.press_in_loop(learner, [DeepDrawingProcess(process, seed=j) for j in range(3)], 0.042)
    np.testing.assert_array_equal(again["schedules"], schedules)
    with pytest.raises(ValueError, match="one process per learner"):
        bench.press_in_loop(learner, [DeepDrawingProcess(process)], 0.042)


def test_a_config_of_the_repository_is_recorded_relative_to_it(tmp_path):
    module = _bench()
    assert module.shown_path(str(REPO_ROOT / "config" / "process.yaml")) == "config/process.yaml"
    assert module.shown_path(str(tmp_path / "mine.yaml")) == str(tmp_path / "mine.yaml")


def test_a_bad_learner_config_is_one_line_and_exit_status_2(tmp_path, capsys):
    bad = tmp_path / "learner.yaml"
    bad.write_text("action_input: onehot\n")
    assert _bench().main(["--learner-config", str(bad)]) == 2
    err = capsys.readouterr().err.strip()
    assert len(err.splitlines()) == 1 and "action_input" in err


def _result(frictions, process_config="config/process.yaml", seeds=(100,)):
    return {"process_config": process_config, "learner_config": {"hidden_layers": [[5], [10, 10]]},
            "fem_fingerprint": "f", "episodes": 1000, "seeds": list(seeds), "weights": [[5.0, 5.0]],
            "frictions": list(frictions), "train_s": 1.0, "wall_s": 2.0,
            "results": {f"mu_{mu:.3f}": {"weights": {"w_5_5": {"policy_fe_h": [mu]}}, "wall_s": mu}
                        for mu in frictions}}


def test_merging_keeps_the_other_frictions_of_policies_trained_alike():
    bench = _bench()
    earlier, now = _result([0.028, 0.056]), _result([0.056])
    now["results"]["mu_0.056"]["weights"]["w_5_5"]["policy_fe_h"] = [9.0]
    now["learner_config"] = {"hidden_layers": ((5,), (10, 10))}  # tuples, as LearnerConfig.to_dict gives them
    out = bench.merged(earlier, now)
    assert out["frictions"] == [0.028, 0.056]
    assert out["results"]["mu_0.028"] == earlier["results"]["mu_0.028"]
    assert out["results"]["mu_0.056"]["weights"]["w_5_5"]["policy_fe_h"] == [9.0]  # this run's own
    assert out["wall_s"] == now["wall_s"]
    for changed in (_result([0.056], process_config="config/process_handfit.yaml"), _result([0.056], seeds=(100, 101))):
        with pytest.raises(ValueError, match="--merge: the file's (process_config|seeds) differs"):
            bench.merged(earlier, changed)


def test_merging_into_a_file_that_is_not_json_is_one_line_and_exit_status_2(tmp_path, capsys):
    out = tmp_path / "policy_in_fe.json"
    out.write_text("{not json")
    if _bench().fem.ccx_executable(_bench().fem.FemConfig()) is None:
        pytest.skip("the bench checks for CalculiX first")
    assert _bench().main(["--merge", "--out", str(out)]) == 2
    err = capsys.readouterr().err.strip()
    assert len(err.splitlines()) == 1 and f"--merge: {out} is not a result file" in err
