"""The observation-bias benchmark reads the FE's mean observation error from a validation report."""

from __future__ import annotations

import importlib.util
import json
import sys
from pathlib import Path

import numpy as np

REPO_ROOT = Path(__file__).resolve().parents[1]


def _bench():
    sys.path.insert(0, str(REPO_ROOT / "bench"))
    spec = importlib.util.spec_from_file_location("bench_observation_bias",
                                                  REPO_ROOT / "bench" / "bench_observation_bias.py")
    module = importlib.util.module_from_spec(spec)
    spec.loader.exec_module(module)
    return module


def test_the_error_is_the_reports_mean_in_the_rows_units_at_the_nearest_friction(tmp_path):
    from sim_node.process import ProcessConfig

    bench = _bench()
    entry = lambda mu, force: {"friction": mu, "runs": 3, **{  # noqa: E731
        name: {"error_mean_sigma": [force if name == "punch_force_N" else 0.0] * 5, "error_std_sigma": [0.0] * 5,
               "friction_signal_sigma": [1.0] * 5} for name in ("punch_force_N", "blank_infeed_mm", "bh_offset_mm")}}
    report = tmp_path / "validation.json"
    report.write_text(json.dumps({"after": {"observation_shift": [entry(0.028, 2.0), entry(0.056, -3.0)]}}))
    process = ProcessConfig()
    error, frictions = bench.fe_observation_error(report, process)
    assert frictions == [0.028, 0.056]
    assert error(0.014)[0].tolist() == [0.0] * 4  # nothing before the first stage
    np.testing.assert_allclose(error(0.014)[1:, 0], 2.0 * process.noise_sigma[0])
    np.testing.assert_allclose(error(0.07)[1:, 0], -3.0 * process.noise_sigma[0])
    assert not error(0.07)[:, 1:].any()


def test_a_missing_report_is_one_line_and_exit_2(tmp_path, capsys):
    assert _bench().main(["--validation", str(tmp_path / "none.json"), "--out", str(tmp_path / "o.json")]) == 2
    err = capsys.readouterr().err
    assert err.count("\n") == 1 and "none.json" in err
    assert not (tmp_path / "o.json").exists()
