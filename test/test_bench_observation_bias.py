"""The observation-bias benchmark: the FE's errors against the model it tests, from runs its fit never saw."""

from __future__ import annotations

import importlib.util
import sys
from pathlib import Path

import numpy as np

REPO_ROOT = Path(__file__).resolve().parents[1]
FE_DATA = REPO_ROOT / "data" / "fe" / "cax8_deck2"


def _bench():
    sys.path.insert(0, str(REPO_ROOT / "bench"))
    spec = importlib.util.spec_from_file_location("bench_observation_bias",
                                                  REPO_ROOT / "bench" / "bench_observation_bias.py")
    module = importlib.util.module_from_spec(spec)
    spec.loader.exec_module(module)
    return module


def test_the_errors_are_fe_minus_model_of_the_held_out_intact_runs_per_friction():
    from sim_node import fem_validation as fv
    from sim_node.process import ProcessConfig

    bench = _bench()
    fitted = set(fv.fitted_runs_of(FE_DATA / "calibrated.yaml"))
    process = ProcessConfig().without_observation_bias()
    table = bench.fe_residuals(FE_DATA, process, fitted)
    held_out = [r for r in fv.load_runs(FE_DATA) if fv.solved(r) and r["kind"] != "mesh_check"
                and r["run_id"] not in fitted]
    held_out = [held_out[k] for k in fv.intact_in_both(held_out, fv.fast_model_results(held_out, process))]
    assert sorted(table) == sorted({round(float(r["friction"]), 6) for r in held_out})
    assert sum(len(e) for e in table.values()) <= len(held_out)
    for errors in table.values():
        assert errors.shape[1:] == (6, 4)
        assert not errors[:, 0].any() and not errors[:, :, 3].any()  # the pre-stage and the BHF are exact

    # A model with an observation bias is that much closer to the FE than one without, stage by stage.
    bias = {"punch_force_N": [100.0, 200.0, 300.0, 400.0, 500.0], "blank_infeed_mm": [0.01] * 5,
            "bh_offset_mm": [0.0] * 5}
    shifted = bench.fe_residuals(FE_DATA, ProcessConfig.from_dict({"observation_bias": bias}), fitted)
    for mu in table:
        np.testing.assert_allclose(table[mu][:, 1:, 0] - shifted[mu][:, 1:, 0], np.tile(bias["punch_force_N"],
                                                                                   (len(table[mu]), 1)))
        np.testing.assert_allclose(table[mu][:, 1:, 1] - shifted[mu][:, 1:, 1], 0.01)


def test_the_mean_error_is_the_nearest_frictions_mean_and_a_run_error_one_of_its_runs():
    bench = _bench()
    table = {0.028: np.stack([np.full((6, 4), 1.0), np.full((6, 4), 3.0)]), 0.056: np.full((1, 6, 4), -5.0)}
    assert bench.mean_error(table)(0.014)[2, 1] == 2.0
    assert bench.mean_error(table)(0.07)[2, 1] == -5.0
    draws = {float(bench.run_error(table, seed=s)(0.03)[1, 0]) for s in range(20)}
    assert draws == {1.0, 3.0}


def test_a_missing_fitted_runs_file_is_one_line_and_exit_2(tmp_path, capsys):
    out = tmp_path / "o.json"
    assert _bench().main(["--fitted-runs-of", str(tmp_path / "none.yaml"), "--out", str(out)]) == 2
    err = capsys.readouterr().err
    assert err.count("\n") == 1 and "none.yaml" in err
    assert not out.exists()
