"""Behaviour of the press model: config handling, API contract, physical trends and magnitudes."""
from __future__ import annotations

import math
from pathlib import Path

import numpy as np
import pytest
from hypothesis import example, given, settings
from hypothesis import strategies as st

from sim_node import fem_validation as fv
from sim_node.process import (
    N_ACTIONS,
    N_STAGES,
    OBSERVATION_FIELDS,
    ConfigError,
    DeepDrawingProcess,
    ProcessConfig,
    failed_parts,
    failure_message,
    friction_level_probabilities,
    sample_friction,
    simulate_schedules,
    tearing_load_N,
    uniform_strain,
)

REPO = Path(__file__).resolve().parents[1]
LEVELS = ProcessConfig().friction_levels
CONSTANT = np.repeat(np.arange(N_ACTIONS)[:, None], N_STAGES, axis=1)


def hand_fit(calibration: dict | None = None) -> ProcessConfig:
    """The hand-fit model (config/process_handfit.yaml, its observation-only terms off) with `calibration`
    overrides: the mechanism tests switch one term on from there and compare."""
    data = ProcessConfig.from_yaml(REPO / "config" / "process_handfit.yaml").to_dict()
    data["calibration"].update(calibration or {})
    return ProcessConfig.from_dict(data)


@pytest.fixture(scope="module")
def constant_runs() -> dict[float, dict]:
    """All seven constant schedules at every friction level (noise-free)."""
    return {float(mu): simulate_schedules(CONSTANT, mu) for mu in LEVELS}


@pytest.fixture(scope="module")
def random_runs() -> dict:
    rng = np.random.default_rng(7)
    sched = rng.integers(0, N_ACTIONS, (400, N_STAGES))
    return simulate_schedules(sched, 0.028)


# ------------------------------------------------------------------------------------ config
def test_yaml_defaults_match_builtin_and_round_trip(tmp_path: Path) -> None:
    assert ProcessConfig.from_yaml(REPO / "config" / "process.yaml") == ProcessConfig()
    cfg = ProcessConfig.from_dict({"calibration": {"bending_factor": 0.8}, "schedule": {"prestage_bhf_kN": 5}})
    assert ProcessConfig.from_dict(cfg.to_dict()) == cfg
    assert cfg.calibration.bending_factor == 0.8 and cfg.schedule.prestage_bhf_kN == 5.0



def test_the_default_is_the_fit_to_the_fe_reference_and_the_hand_fit_stays_available() -> None:
    """The default coefficients and observation bias are the committed CalculiX fit (to 6 significant
    digits); the hand fit is a named config that differs from the default only in `calibration` and in
    having no observation bias."""
    data = REPO / "data" / "fe" / "cax8_deck2"
    fit = ProcessConfig.from_yaml(data / "calibrated_observation_bias.yaml")
    assert fv.fitted_runs_of(data / "calibrated_observation_bias.yaml") == fv.fitted_runs_of(data / "calibrated.yaml")
    assert fit.calibration == ProcessConfig.from_yaml(data / "calibrated.yaml").calibration
    default = ProcessConfig()
    for name, value in fit.calibration.__dict__.items():
        assert getattr(default.calibration, name) == pytest.approx(value, rel=1e-5, abs=1e-9), name
    np.testing.assert_allclose(default.observation_bias_array, fit.observation_bias_array, rtol=1e-5, atol=1e-12)
    assert np.abs(default.observation_bias_array).max() > 0
    hand = ProcessConfig.from_yaml(REPO / "config" / "process_handfit.yaml")
    assert hand.calibration != default.calibration and not hand.observation_bias_array.any()
    assert {k: v for k, v in hand.to_dict().items() if k not in ("calibration", "observation_bias")} == \
        {k: v for k, v in default.to_dict().items() if k not in ("calibration", "observation_bias")}


@pytest.mark.parametrize("data, key", [
    ({"geometry": {"blank_radius": 40}}, "geometry.blank_radius"),
    ({"geometri": {}}, "geometri"),
    ({"geometry": {"sheet_thickness_mm": -1.0}}, "geometry.sheet_thickness_mm"),
    ({"material": {"yield_stress_MPa": float("nan")}}, "material.yield_stress_MPa"),
    ({"schedule": {"bhf_levels_kN": [20, 40]}}, "schedule.bhf_levels_kN"),
    ({"schedule": {"stroke_mm": [2, 7, 6, 19, 25]}}, "schedule.stroke_mm"),
    ({"reward": {"thickness_best_mm": 1.0}}, "reward.thickness_best_mm"),
    ({"noise": {"punch_force_fraction": "loud"}}, "noise.punch_force_fraction"),
    ({"calibration": {"bending_under_tension_factor": 1.5}}, "calibration.bending_under_tension_factor"),
    ({"observation_ranges": {"punch_force_N": [5.0, 1.0]}}, "observation_ranges.punch_force_N"),
    ({"observation_bias": {"punch_force_N": [1.0, 2.0]}}, "observation_bias.punch_force_N"),
    ({"observation_bias": {"bh_offset_mm": [0, 0, 0, 0, float("inf")]}}, "observation_bias.bh_offset_mm"),
])
def test_invalid_config_names_the_key(data: dict, key: str) -> None:
    with pytest.raises(ConfigError, match=key.replace(".", r"\.")):
        ProcessConfig.from_dict(data)


def test_bad_yaml_files_raise_config_error(tmp_path: Path) -> None:
    with pytest.raises(ConfigError, match="not found"):
        ProcessConfig.from_yaml(tmp_path / "missing.yaml")
    bad = tmp_path / "bad.yaml"
    bad.write_text("geometry: {blank_radius_mm: [1, \n")
    with pytest.raises(ConfigError, match="not valid YAML"):
        ProcessConfig.from_yaml(bad)
    with pytest.raises(ConfigError, match="cannot read"):
        ProcessConfig.from_yaml(tmp_path)  # a directory
    listing = tmp_path / "list.yaml"
    listing.write_text("- 1\n- 2\n")
    with pytest.raises(ConfigError, match="mapping"):
        ProcessConfig.from_yaml(listing)
    nested = tmp_path / "nested.yaml"
    nested.write_text("process:\n  friction: {alpha: 2.0}\n")
    assert ProcessConfig.from_yaml(nested).friction.alpha == 2.0


def test_noise_sigma_follows_the_seed_paper_fractions() -> None:
    cfg = ProcessConfig()
    assert cfg.noise_sigma[0] == pytest.approx(0.005 * 141450.0)
    assert cfg.noise_sigma[2] == pytest.approx(0.0025 * 0.25)
    assert cfg.noise_sigma[3] == 0.0


# -------------------------------------------------------------------------------- friction
def test_friction_sampling_uses_the_binned_beta_levels() -> None:
    cfg = ProcessConfig()
    mu = sample_friction(cfg, np.random.default_rng(0), 50_000)
    assert np.all(np.isin(np.round(mu / 0.014).astype(int), np.arange(1, 11)))
    np.testing.assert_allclose(mu / 0.014, np.round(mu / 0.014), atol=1e-9)
    counts = np.array([(np.round(mu / 0.014) == k).mean() for k in range(1, 11)])
    p = friction_level_probabilities(cfg)
    assert p.sum() == pytest.approx(1.0)
    np.testing.assert_allclose(counts, p, atol=0.01)
    assert LEVELS[np.argmax(p)] == pytest.approx(0.028)  # the paper's Figure 2 level is the mode


# ----------------------------------------------------------------------------- API contract
def test_reset_and_step_shapes_and_terminal_rewards() -> None:
    proc = DeepDrawingProcess(seed=3)
    obs = proc.reset(4)
    assert obs.shape == (4, len(OBSERVATION_FIELDS)) and proc.stage == 0
    np.testing.assert_array_equal(obs[:, :3], 0.0)
    np.testing.assert_array_equal(obs[:, 3], 10.0)
    for k in range(N_STAGES):
        obs, reward, done, info = proc.step(np.full(4, 3))
        assert obs.shape == (4, 4) and reward.shape == (4, 2)
        assert done == (k == N_STAGES - 1) and proc.stage == k + 1
        assert set(info) >= {"noise_free_observation", "friction", "failed"}
        if not done:
            np.testing.assert_array_equal(reward, 0.0)
    assert {"rim_draw_in_mm", "min_thickness_mm"} <= set(info)
    assert np.all((reward >= 0) & (reward <= 10))
    with pytest.raises(RuntimeError, match="finished"):
        proc.step(np.zeros(4, dtype=int))


@pytest.mark.parametrize("actions, message", [
    (np.array([0, 7]), "out of range"), (np.array([-1, 0]), "out of range"),
    (np.array([0.5, 1.0]), "integers"), (np.array([0, 1, 2]), "shape"), (np.array([[0, 1]]), "shape"),
    (np.array([np.nan, 1.0]), "integers"),
])
def test_bad_actions_are_rejected_without_advancing(actions: np.ndarray, message: str) -> None:
    proc = DeepDrawingProcess(seed=0)
    proc.reset(2)
    with pytest.raises(ValueError, match=message):
        proc.step(actions)
    assert proc.stage == 0
    proc.step(np.array([1, 2]))  # the episode is still usable
    assert proc.stage == 1


def test_step_before_reset_and_bad_reset_arguments() -> None:
    proc = DeepDrawingProcess()
    with pytest.raises(RuntimeError, match="reset"):
        proc.step(np.zeros(1, dtype=int))
    with pytest.raises(ValueError, match="n must be"):
        proc.reset(0)
    with pytest.raises(ValueError, match="friction"):
        proc.reset(2, friction=[0.02, -0.1])
    with pytest.raises(ValueError, match="shape"):
        simulate_schedules(np.zeros((3, 4), dtype=int), 0.028)


def test_seeds_reproduce_and_streams_are_separate() -> None:
    def run(seed: int, cfg: ProcessConfig | None = None) -> tuple[np.ndarray, np.ndarray]:
        proc = DeepDrawingProcess(cfg, seed=seed)
        proc.reset(16)
        mu = proc.friction
        rows = [proc.step(np.full(16, 5))[0] for _ in range(N_STAGES)]
        return mu, np.stack(rows)

    mu_a, obs_a = run(11)
    mu_b, obs_b = run(11)
    np.testing.assert_array_equal(mu_a, mu_b)
    np.testing.assert_array_equal(obs_a, obs_b)
    mu_c, obs_c = run(12)
    assert not np.array_equal(obs_a, obs_c)
    # the friction stream does not depend on how much noise is drawn
    quiet = ProcessConfig.from_dict({"noise": {"punch_force_fraction": 0.0}})
    mu_q, _ = run(11, quiet)
    np.testing.assert_array_equal(mu_a, mu_q)


def test_batch_equals_single_episodes_and_noise_free_info() -> None:
    rng = np.random.default_rng(5)
    sched = rng.integers(0, N_ACTIONS, (6, N_STAGES))
    mu = LEVELS[rng.integers(0, 5, 6)]
    batch = simulate_schedules(sched, mu)
    for i in range(6):
        single = simulate_schedules(sched[i:i + 1], mu[i:i + 1])
        np.testing.assert_allclose(single["observations"][0], batch["observations"][i], rtol=1e-12)
        np.testing.assert_allclose(single["rewards"][0], batch["rewards"][i], rtol=1e-12)
    proc = DeepDrawingProcess(seed=1)
    proc.reset(6, friction=mu)
    for k in range(N_STAGES):
        noisy, reward, done, info = proc.step(sched[:, k])
        np.testing.assert_allclose(info["noise_free_observation"], batch["observations"][:, k + 1], rtol=1e-12)
        sigma = ProcessConfig().noise_sigma
        assert np.all(np.abs(noisy - info["noise_free_observation"]) <= 6 * sigma + 1e-12)
    np.testing.assert_allclose(reward, batch["rewards"])


# ------------------------------------------------------------------------------------ physics
def test_more_bhf_less_draw_in_and_thinner_wall_at_every_friction(constant_runs: dict) -> None:
    for mu, r in constant_runs.items():
        ok = ~r["failed"]
        if ok.sum() < 2:
            continue
        d, t = r["rim_draw_in_mm"][ok], r["min_thickness_mm"][ok]
        assert np.all(np.diff(d) < 0), f"draw-in not falling with BHF at mu={mu}: {d}"
        assert np.all(np.diff(t) < 0), f"min thickness not falling with BHF at mu={mu}: {t}"
        assert np.all(np.diff(ok.astype(int)) <= 0), "a higher BHF never rescues a torn cup"


def test_more_friction_more_force_less_draw_in(constant_runs: dict) -> None:
    for a in range(N_ACTIONS):
        rows = [r for r in constant_runs.values()]
        ok = np.array([not r["failed"][a] for r in rows])
        force = np.array([r["observations"][a, 1:, 0] for r in rows])[ok]
        draw_in = np.array([r["rim_draw_in_mm"][a] for r in rows])[ok]
        assert np.all(np.diff(force, axis=0) > 0), f"force not rising with friction at action {a}"
        # the FE's draw-in falls with friction at every BHF; steps below its mesh uncertainty (0.14 %)
        # do not order two levels (under a light holder the punch friction nearly cancels the holder's)
        assert draw_in[-1] < draw_in[0], f"draw-in not falling with friction at action {a}"
        assert np.all(np.diff(draw_in) < 0.0014 * draw_in[:-1]), f"draw-in rising with friction at action {a}"


def test_punch_force_rises_with_stroke_to_a_mid_stroke_peak(random_runs: dict) -> None:
    ok = ~random_runs["failed"]
    force = random_runs["observations"][ok, 1:, 0]
    assert np.all(np.diff(force[:, :3], axis=1) > 0)  # 2 -> 7 -> 13 mm
    assert np.all(random_runs["peak_punch_force_N"][ok] >= force.max(axis=1) - 1e-6)
    assert np.all(force[:, 0] < 0.3 * force.max(axis=1))  # the cup wall forms first


def test_magnitudes_stay_in_the_reference_process_bands(random_runs: dict) -> None:
    ok = ~random_runs["failed"]
    assert ok.mean() > 0.95
    peak = random_runs["peak_punch_force_N"][ok] / 1e3
    assert 100 <= peak.min() and peak.max() <= ProcessConfig().tearing_load_N / 1e3
    d, t = random_runs["rim_draw_in_mm"][ok], random_runs["min_thickness_mm"][ok]
    assert 9.0 <= d.min() and d.max() <= 11.2
    assert 1.85 <= t.min() and t.max() <= 2.13
    lift = random_runs["observations"][ok, 1:, 2]
    assert lift.max() > 0.1 and lift.max() < 1.0 and lift.min() >= -0.01


def test_the_default_matches_the_calculix_runs() -> None:
    """On data/fe/cax8_deck2 (docs/fem.md) the default model gives 90 % or more of the solved runs the
    FE's failure verdict; on the parts both keep intact its stage-end punch force is within 12 %, the
    thinnest wall within 5 % and the rewards 1 point on average; the rim draw-in is within 3 % on the
    runs it was fitted to and within 5 % on the runs held out of its fit."""
    from sim_node.fem_validation import (
        _array,
        failure_agreement,
        fast_model_results,
        fitted_runs_of,
        intact_in_both,
        load_runs,
        solved,
    )

    data = REPO / "data" / "fe" / "cax8_deck2"
    solved_runs = [r for r in load_runs(data) if solved(r) and r["kind"] != "mesh_check"]
    fast_all = fast_model_results(solved_runs)
    verdicts = failure_agreement(solved_runs, fast_all["failed"])
    assert verdicts["fe_failed"] >= 3 and verdicts["agree"] >= 0.9 * len(solved_runs)
    both = intact_in_both(solved_runs, fast_all)
    rows = [solved_runs[k] for k in both]
    assert len(rows) >= 10
    fast = fast_model_results(rows)
    assert np.abs(fast["punch_force_N"] / _array(rows, "punch_force_N") - 1).max() < 0.12
    assert np.abs(fast["min_thickness_mm"] / _array(rows, "min_thickness_mm") - 1).max() < 0.05
    draw_in = np.abs(fast["rim_draw_in_mm"] / _array(rows, "rim_draw_in_mm") - 1)
    fitted = np.array([r["run_id"] in set(fitted_runs_of(data / "calibrated.yaml") or ()) for r in rows])
    assert fitted.sum() >= 10 and (~fitted).sum() >= 5
    assert draw_in[fitted].max() < 0.03
    assert draw_in[~fitted].max() < 0.05
    errors = [abs(fast[name][i] - row[name]) for i, row in enumerate(rows)
              for name in ("reward_infeed", "reward_thickness")]
    assert np.mean(errors) < 1.0

def test_tearing_is_flagged_with_zero_reward_and_force_below_the_wall_strength(constant_runs: dict) -> None:
    cfg = ProcessConfig()
    g = cfg.geometry
    r_wall = 0.5 * (g.punch_radius_mm + g.die_opening_radius_mm)
    strength = 2 * math.pi * r_wall * g.sheet_thickness_mm * 529.0  # Considere Rm of the flow curve
    failed_any = False
    for mu, r in constant_runs.items():
        assert np.all(r["peak_punch_force_N"][~r["failed"]] <= strength)
        assert np.all(r["peak_punch_force_N"] < 1.05 * strength)  # a torn part: a sub-step past it at most
        failed = r["failed"]
        np.testing.assert_array_equal(r["rewards"][failed], 0.0)
        failed_any |= bool(failed.any())
        if mu <= 0.028:
            assert not failed.any()
    assert failed_any and constant_runs[float(LEVELS[-1])]["failed"][-1]


def test_the_tearing_load_is_the_wall_section_at_the_tensile_strength() -> None:
    # Ludwik 410 + 480 eps^0.45: Considere's d sigma / d eps = sigma at eps_u = 0.1496, Rm = 528.8 MPa.
    assert uniform_strain(410.0, 480.0, 0.45) == pytest.approx(0.1496, abs=1e-4)
    assert ProcessConfig().tearing_load_N == pytest.approx(math.pi * 42.5 * 2.5 * 528.8, rel=1e-4)  # 176.5 kN
    assert uniform_strain(410.0, 0.0, 0.45) == 0.0  # no hardening: necks at once
    assert tearing_load_N(20.0, 2.5, 410.0, 0.0, 0.45) == pytest.approx(math.pi * 42.5 * 2.5 * 410.0)
    assert ProcessConfig().thickness_limit_mm == pytest.approx(1.625)


def test_one_failure_criterion_thinning_or_load_capacity() -> None:
    limit, load = 1.625, 176.5e3
    failed = failed_parts([1.7, 1.6, 1.7, float("nan"), 1.9], [150e3, 150e3, 180e3, 150e3, float("nan")], limit, load)
    assert failed.tolist() == [False, True, True, True, True]
    assert failure_message(1.7, 150e3, limit, load) == ""
    assert "1.600 mm, below the failure limit 1.625 mm" in failure_message(1.6, 150e3, limit, load)
    assert "180.0 kN above the tearing load 176.5 kN" in failure_message(1.7, 180e3, limit, load)
    with pytest.raises(ConfigError, match="failure.max_thinning"):
        ProcessConfig.from_dict({"failure": {"max_thinning": 1.2}})


def test_no_intact_part_is_past_the_criterion_in_any_model() -> None:
    """A model whose wall carries more than the tearing load, or thins past the limit, fails those parts
    (zero reward) instead of scoring them: the weak coefficients of a fit cannot make a part intact."""
    rng = np.random.default_rng(3)
    sched = rng.integers(0, N_ACTIONS, (300, N_STAGES))
    strong = ProcessConfig.from_dict({"calibration": {"contact_support_MPa": 6000.0, "flange_resistance_factor": 1.6}})
    for cfg in (ProcessConfig(), strong):
        for mu in (0.028, 0.084, 0.14):
            r = simulate_schedules(sched, mu, cfg)
            ok = ~r["failed"]
            assert np.all(r["peak_punch_force_N"][ok] <= cfg.tearing_load_N)
            assert np.all(r["min_thickness_mm"][ok] >= cfg.thickness_limit_mm)
            np.testing.assert_array_equal(r["rewards"][~ok], 0.0)
    # the strong model reaches the load capacity at high friction: the criterion is what fails it there
    r = simulate_schedules(sched, 0.14, strong)
    assert r["failed"].any() and r["peak_punch_force_N"][r["failed"]].max() > strong.tearing_load_N


def test_observations_stay_in_their_configured_ranges(random_runs: dict) -> None:
    ranges = ProcessConfig().observation_range_array
    obs = random_runs["observations"][~random_runs["failed"]]
    for j, name in enumerate(OBSERVATION_FIELDS):
        span = ranges[j, 1] - ranges[j, 0]
        assert obs[..., j].min() >= ranges[j, 0] - 0.05 * span, name
        # the ranges are the paper's normalisation (docs/process.md); the FE reference's forces reach 1.12 x
        # and its holder offsets 3.8 x theirs, so a normalised observation need only stay of order one
        assert obs[..., j].max() <= ranges[j, 0] + 4.0 * span, name


def test_observation_only_terms_change_observations_but_not_the_part() -> None:
    """The hinge load and the flange tilt move the punch force and the holder offset a sensor reads,
    never the drawn part: draw-in, thickness and rewards stay those of the membrane model."""
    plain = simulate_schedules(CONSTANT, 0.028, hand_fit())
    hinge = simulate_schedules(CONSTANT, 0.028, hand_fit({"hinge_bending_factor": 1.0}))
    tilt = simulate_schedules(CONSTANT, 0.028, hand_fit({"flange_tilt_mm": 0.2, "flange_tilt_bhf_kN": 10.0}))
    rim = simulate_schedules(CONSTANT, 0.028, hand_fit({"holder_lift_suppression_kN": 500.0,
                                                        "holder_lift_suppression_exponent": 10.0}))
    for other in (hinge, tilt, rim):
        for key in ("rewards", "rim_draw_in_mm", "min_thickness_mm", "failed"):
            np.testing.assert_array_equal(other[key], plain[key])
    extra_force = hinge["observations"][:, 1:, 0] - plain["observations"][:, 1:, 0]
    # two plastic hinges of the 2.5 mm sheet over the 14.5 mm span: about 13.6 kN while the span is flat
    assert 12e3 < extra_force[:, 0].min() <= extra_force[:, 0].max() < 14e3
    assert np.all(np.diff(extra_force, axis=1) <= 1e-6)  # fades as the wall turns vertical
    assert np.all(extra_force[:, -1] < 1e3)
    extra_lift = tilt["observations"][:, 1:, 2] - plain["observations"][:, 1:, 2]
    np.testing.assert_allclose(extra_lift[:, -1], 0.2 * np.exp(-ProcessConfig().bhf_levels_kN / 10.0), rtol=1e-9)
    assert np.all(np.diff(extra_lift[:, -1]) < 0)  # a firmer holder keeps the flange flat
    # (1 + F/500)^-10 ~ exp(-F/50) suppresses the rim lift more at 140 kN than the flange's 1 / (1 + F/50)
    lift_ratio = rim["observations"][:, -1, 2] / plain["observations"][:, -1, 2]
    bhf = ProcessConfig().bhf_levels_kN
    np.testing.assert_allclose(lift_ratio, (1 + bhf / 50) / (1 + bhf / 500) ** 10, rtol=1e-9)
    assert lift_ratio[-1] < lift_ratio[0]


def test_the_observation_bias_shifts_every_observation_of_its_stage_and_nothing_else() -> None:
    """The model-discrepancy term moves what the model reports, stage by stage, in the simulator and
    in the noise-free simulation alike; the part, its failure and its rewards stay the same."""
    bias = {"punch_force_N": [-300.0, 4000.0, -9000.0, -6000.0, -4000.0],
            "blank_infeed_mm": [0.0, 0.0, 0.2, -0.1, -0.1], "bh_offset_mm": [0.0, 0.0, 0.005, -0.01, 0.003]}
    biased_config = ProcessConfig.from_dict({"observation_bias": bias})
    unbiased = ProcessConfig().without_observation_bias()
    expected = np.stack([bias["punch_force_N"], bias["blank_infeed_mm"], bias["bh_offset_mm"], [0.0] * 5], axis=1)
    np.testing.assert_array_equal(biased_config.observation_bias_array, expected)
    plain, biased = simulate_schedules(CONSTANT, 0.028, unbiased), simulate_schedules(CONSTANT, 0.028, biased_config)
    for key in ("rewards", "rim_draw_in_mm", "min_thickness_mm", "failed", "peak_punch_force_N"):
        np.testing.assert_array_equal(biased[key], plain[key])
    np.testing.assert_array_equal(biased["observations"][:, 0], plain["observations"][:, 0])  # the pre-stage
    np.testing.assert_allclose(biased["observations"][:, 1:] - plain["observations"][:, 1:],
                               np.broadcast_to(expected, (N_ACTIONS, N_STAGES, 4)), atol=1e-9)
    sims = [DeepDrawingProcess(config, seed=3) for config in (unbiased, biased_config)]
    for sim in sims:
        sim.reset(4, friction=0.028)
    for k in range(N_STAGES):
        (obs, _, _, info), (obs_b, _, _, info_b) = (sim.step(np.full(4, 2)) for sim in sims)
        np.testing.assert_allclose(obs_b - obs, np.broadcast_to(expected[k], (4, 4)), atol=1e-9)
        np.testing.assert_allclose(info_b["noise_free_observation"] - info["noise_free_observation"],
                                   np.broadcast_to(expected[k], (4, 4)), atol=1e-9)


def test_flange_tilt_forms_early_under_a_light_holder_and_a_firm_one_flattens_it() -> None:
    cfg = hand_fit({"flange_tilt_mm": 0.5, "flange_tilt_bhf_kN": 10.0, "flange_tilt_stroke_mm": 2.0})
    schedules = np.array([[0, 0, 0, 0, 0], [6, 0, 0, 0, 0], [0, 6, 6, 6, 6]])
    tilted = simulate_schedules(schedules, 0.028, cfg)["observations"][:, 1:, 2]
    plain = simulate_schedules(schedules, 0.028, hand_fit())["observations"][:, 1:, 2]
    tilt = tilted - plain
    cap_20kN, cap_prestage = 0.5 * math.exp(-2.0), 0.5 * math.exp(-1.0)  # the BHF ramps up from 10 kN in stage 1
    assert 0.5 * cap_20kN < tilt[0, 0] < cap_prestage  # most of it forms in the first 2 mm
    assert tilt[1, 1] < 0.5 * tilt[0, 1]  # held flat while it would form: little tilt later
    assert tilt[2, 0] > 0.05 and tilt[2, 2] <= 0.5 * math.exp(-14.0) + 1e-12  # a firm holder flattens a formed tilt
    seated = simulate_schedules(CONSTANT, 0.028, hand_fit({"holder_seating_mm": 0.002}))
    unseated = simulate_schedules(CONSTANT, 0.028, hand_fit())
    np.testing.assert_allclose(seated["observations"][:, 1:, 2] - unseated["observations"][:, 1:, 2],
                               np.broadcast_to(-0.002 * ProcessConfig().bhf_levels_kN[:, None] / 100,
                                               (N_ACTIONS, N_STAGES)),
                               atol=1e-12)


def test_plastic_rim_thickening_outlasts_a_firmer_holder() -> None:
    """With holder_lift_memory the rim keeps the thickening it gained under a light holder when the BHF
    rises, and a holder lightened late lifts less than one light from the start; constant BHF: no change."""
    schedules = np.array([[0, 0, 0, 0, 0], [6, 6, 6, 6, 6], [0, 0, 6, 6, 6], [6, 6, 0, 0, 0]])
    elastic = simulate_schedules(schedules, 0.028, hand_fit())["observations"][:, 1:, 2]
    plastic = simulate_schedules(schedules, 0.028, hand_fit({"holder_lift_memory": 1.0}))["observations"][:, 1:, 2]
    np.testing.assert_allclose(plastic[:2], elastic[:2], rtol=1e-3, atol=1e-5)  # (the stage-1 ramp from 10 kN)
    assert np.all(plastic[2, 2:] > elastic[2, 2:] + 0.01)  # light then firm: the early thickening stays
    assert np.all(plastic[3, 2:] < plastic[0, 2:] - 0.01)  # firm then light: less than light all along
    assert np.all(plastic[3, 2:] < elastic[3, 2:])


def test_a_flange_thickened_under_a_light_holder_stays_thick_and_draws_the_rim_further_in() -> None:
    """flange_thickening_memory keeps the flange thickening formed under a light holder when the BHF
    rises (the rim sits further in: more draw-in) and keeps a firm holder's thinner flange when it falls;
    a constant BHF draws in the same."""
    schedules = np.array([[1, 1, 1, 1, 1], [6, 6, 6, 6, 6], [6, 6, 1, 1, 6], [6, 6, 6, 1, 1]])
    elastic = simulate_schedules(schedules, 0.028, hand_fit())["rim_draw_in_mm"]
    plastic = simulate_schedules(schedules, 0.028, hand_fit({"flange_thickening_memory": 1.0}))["rim_draw_in_mm"]
    np.testing.assert_allclose(plastic[:2], elastic[:2], atol=0.01)  # (the stage-1 ramp from 10 kN)
    assert plastic[2] > elastic[2] + 0.02  # light in mid-stroke, firm at the end: the thickening stays
    assert plastic[3] < elastic[3] - 0.02  # firm, then light late: the flange stays thinner
    with pytest.raises(ConfigError, match="calibration.flange_thickening_memory"):
        hand_fit({"flange_thickening_memory": 1.5})


def test_a_narrowing_flange_under_pressure_lifts_the_holder_less_late_in_the_stroke() -> None:
    """holder_lift_pressure_exponent = 1 suppresses the rim lift by the holder's pressure: the same BHF
    on a narrower flange flattens it more, so late stages lose more lift than early ones."""
    by_force = simulate_schedules(CONSTANT, 0.028)["observations"][:, 2:, 2]
    by_pressure = simulate_schedules(CONSTANT, 0.028, ProcessConfig.from_dict(
        {"calibration": {"holder_lift_pressure_exponent": 1.0}}))["observations"][:, 2:, 2]
    kept = by_pressure / by_force
    assert np.all(kept <= 1.0 + 1e-12) and np.all(np.diff(kept, axis=1) < 0)
    assert np.all(np.diff(kept[:, -1]) < 0)  # and the more so, the firmer the holder


def test_gradual_die_bending_lets_the_flange_move_in_the_first_stage() -> None:
    """With Siebel's bending term from the first mm the wall alone stretches at 2 mm (the mean infeed is
    negative: material moves out along the stretched profile); a gradual onset draws the flange in."""
    plain = simulate_schedules(CONSTANT, 0.028, hand_fit())
    onset = simulate_schedules(CONSTANT, 0.028,
                               hand_fit({"die_bending_onset_deg": 30.0}))
    assert np.all(plain["observations"][:, 1, 1] < 0) and np.all(onset["observations"][:, 1, 1] > 0)
    assert np.all(onset["observations"][:, 1, 0] < plain["observations"][:, 1, 0])  # less tension at 2 mm
    # the flange starts earlier, the stroke's end barely moves (its bending is in full force by then)
    np.testing.assert_allclose(onset["rim_draw_in_mm"], plain["rim_draw_in_mm"], atol=0.01)


def test_a_stronger_contact_friction_makes_the_draw_in_more_sensitive_to_friction() -> None:
    """contact_friction_factor scales mu in the flange and die-radius terms: at zero friction it does
    nothing; with friction the drawing tension rises, so the wall stretches more and draws in less."""
    nominal, firm = hand_fit(), hand_fit({"contact_friction_factor": 1.5})
    frictionless = [simulate_schedules(CONSTANT[:4], 0.0, c)["rim_draw_in_mm"] for c in (nominal, firm)]
    np.testing.assert_array_equal(*frictionless)
    drop = [simulate_schedules(CONSTANT[:4], 0.0, c)["rim_draw_in_mm"]
            - simulate_schedules(CONSTANT[:4], 0.028, c)["rim_draw_in_mm"] for c in (nominal, firm)]
    assert np.all(drop[0] > 0) and np.all(drop[1] > drop[0])
    with pytest.raises(ValueError, match="calibration.contact_friction_factor"):
        hand_fit({"contact_friction_factor": 0.0})


def test_holder_friction_that_suppresses_thickening_draws_in_less_without_thinning_the_wall() -> None:
    """thickening_friction_factor lets the holder's friction suppress the flange's thickening: at zero
    friction it does nothing; with friction the flange stays thinner, so the rim draws in less, while the
    drawing tension, and with it the wall's thinnest point, hardly moves."""
    nominal, frictional = hand_fit(), hand_fit({"thickening_friction_factor": 10.0})
    frictionless = [simulate_schedules(CONSTANT[:4], 0.0, c)["rim_draw_in_mm"] for c in (nominal, frictional)]
    np.testing.assert_array_equal(*frictionless)
    at = [simulate_schedules(CONSTANT[:4], 0.056, c) for c in (nominal, frictional)]
    assert np.all(at[1]["rim_draw_in_mm"] < at[0]["rim_draw_in_mm"] - 0.05)
    np.testing.assert_allclose(at[1]["min_thickness_mm"], at[0]["min_thickness_mm"], atol=0.02)
    with pytest.raises(ValueError, match="calibration.thickening_friction_factor"):
        hand_fit({"thickening_friction_factor": -1.0})


def test_blocked_integration_of_large_batches_is_exact(monkeypatch: pytest.MonkeyPatch) -> None:
    import sim_node.process as process

    rng = np.random.default_rng(9)
    sched = rng.integers(0, N_ACTIONS, (11, N_STAGES))
    mu = LEVELS[rng.integers(0, 6, 11)]
    whole = simulate_schedules(sched, mu)
    monkeypatch.setattr(process, "_CHUNK", 4)
    blocked = simulate_schedules(sched, mu)
    for key in ("observations", "rewards", "failed", "min_thickness_mm"):
        np.testing.assert_array_equal(whole[key], blocked[key])


@settings(max_examples=25, deadline=None)
@given(schedule=st.lists(st.integers(0, N_ACTIONS - 1), min_size=N_STAGES, max_size=N_STAGES),
       level=st.integers(0, len(LEVELS) - 1))
@example(schedule=[1, 6, 0, 0, 0], level=int(np.argmin(np.abs(LEVELS - 0.14))))  # torn in stage 2, rim unmoved
def test_any_schedule_gives_finite_bounded_results(schedule: list[int], level: int) -> None:
    r = simulate_schedules(np.array([schedule]), LEVELS[level])
    assert np.all(np.isfinite(r["observations"]))
    assert np.all((r["rewards"] >= 0) & (r["rewards"] <= 10))
    cfg = ProcessConfig()
    assert 0 < r["min_thickness_mm"][0] <= cfg.geometry.sheet_thickness_mm
    # A part that tears before its flange moves keeps the blank's rim (draw-in 0); a finished part has drawn in.
    assert 0 <= r["rim_draw_in_mm"][0] < cfg.geometry.blank_radius_mm - 28.5 + 1e-9
    assert r["failed"][0] or r["rim_draw_in_mm"][0] > 0
    if r["failed"][0]:
        np.testing.assert_array_equal(r["rewards"][0], 0.0)
