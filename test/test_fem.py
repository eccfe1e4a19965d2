"""Tests of the CalculiX FE backend: input deck, .dat parser, observables, cache, and a ccx smoke run."""
from __future__ import annotations

import json
import math
import re
import shutil
import stat
from pathlib import Path

import numpy as np
import pytest

from sim_node import fem

DATA = Path(__file__).parent / "data" / "fem_seating_and_stage0.dat"
# The stored output comes from a linear 80 x 5 CAX4 blank (the 2 mm stage at 40 kN, mu = 0.028).
CAX4_MESH = {"blank_element_type": "CAX4", "radial_elements": 80, "thickness_elements": 5}
CAX4 = fem.FemConfig.from_dict({"mesh": CAX4_MESH})

# Coarse mesh and short stroke: solves in seconds, used by the cache tests and the smoke test.
COARSE = {"mesh": {"blank_element_type": "CAX4", "radial_elements": 20, "thickness_elements": 2,
                   "tool_facet_straight_mm": 0.5,
                   "tool_facet_round_mm": 0.25},
          "process": {"stroke_mm": [0.5, 1.0]}, "solver": {"max_increment_mm": 0.25}}


def _cards(deck: str) -> list[tuple[str, list[str]]]:
    """Split a deck into (keyword line, data lines), comments dropped."""
    cards: list[tuple[str, list[str]]] = []
    for line in deck.splitlines():
        if line.startswith("**"):
            continue
        if line.startswith("*"):
            cards.append((line.upper(), []))
        else:
            cards[-1][1].append(line)
    return cards


def test_deck_has_seating_plus_one_step_per_stage_with_the_right_loads():
    config = fem.FemConfig()
    schedule = [20.0, 140.0, 60.0, 80.0, 100.0]
    cards = _cards(fem.build_input_deck(schedule, 0.042, config))
    steps, current = [], None
    for keyword, data in cards:
        if keyword.startswith("*STEP"):
            assert "NLGEOM" in keyword
            current = {}
        elif keyword.startswith("*END STEP"):
            steps.append(current)
            current = None
        elif current is not None and keyword.startswith(("*BOUNDARY", "*CLOAD")):
            current[keyword.split(",")[0]] = [v.strip() for v in data[0].split(",")]
    assert len(steps) == 1 + len(schedule)
    punch = [float(s["*BOUNDARY"][3]) for s in steps]
    holder = [float(s["*CLOAD"][2]) for s in steps]
    assert punch == pytest.approx([0.0, -2.0, -7.0, -13.0, -19.0, -25.0])
    # Full 360-degree force in N, downward: the pre-stage 10 kN then the schedule.
    assert holder == pytest.approx([-10000.0] + [-1000.0 * v for v in schedule])
    friction = [data for keyword, data in cards if keyword.startswith("*FRICTION")][0][0]
    assert float(friction.split(",")[0]) == pytest.approx(0.042)


@pytest.mark.parametrize("mesh, n_blank, nodes_per_element", [
    (CAX4_MESH, 400, 4), ({"blank_element_type": "CAX8", "radial_elements": 40, "thickness_elements": 3}, 120, 8)])
def test_deck_references_only_defined_nodes_and_elements_are_counter_clockwise(mesh, n_blank, nodes_per_element):
    config = fem.FemConfig.from_dict({"mesh": mesh})
    deck = fem.build_input_deck([40.0], 0.028, config)
    cards = _cards(deck)
    nodes = {}
    for keyword, data in cards:
        if keyword == "*NODE":
            for line in data:
                nid, x, y = line.split(",")
                nodes[int(nid)] = (float(x), float(y))
    n_elements = 0
    for keyword, data in cards:
        if keyword.startswith("*ELEMENT"):
            for line in data:
                ids = [int(v) for v in line.split(",")]
                xy = np.array([nodes[n] for n in ids[1:5]])  # corners (CAX8 mid-side nodes follow)
                area = 0.5 * np.sum(xy[:, 0] * np.roll(xy[:, 1], -1) - np.roll(xy[:, 0], -1) * xy[:, 1])
                assert area > 0, f"element {ids[0]} is not counter-clockwise"
                n_elements += 1
    model = fem.build_model(config)
    assert n_elements == sum(len(v) for v in model.elements.values())
    assert len(model.elements["BLANK"]) == n_blank
    assert {len(conn) for _, conn in model.elements["BLANK"]} == {nodes_per_element}
    if nodes_per_element == 8:  # mid-side nodes halfway between their corners
        for _, conn in model.elements["BLANK"][:10]:
            xy = np.array([model.nodes[n] for n in conn])
            np.testing.assert_allclose(xy[4:], 0.5 * (xy[:4] + np.roll(xy[:4], -1, axis=0)), atol=1e-9)
    # The punch master surface must not touch the axis (CalculiX's axisymmetric expansion).
    punch_faces = dict(model.elements["PUNCH"])
    for element, face in model.surfaces["PUNCH_SURFACE"]:
        assert face == "S1"
        assert min(nodes[n][0] for n in punch_faces[element][:2]) > 0
    # One equation per holder node except the reference node carrying the BHF.
    equations = [data for keyword, data in cards if keyword == "*EQUATION"][0]
    assert len(equations) == 2 * (len(model.node_sets["HOLDER"]) - 1)


def test_tool_profiles_match_the_reference_geometry():
    profiles = fem.tool_profiles(fem.FemConfig())
    punch = np.array(profiles["PUNCH"])
    die = np.array(profiles["DIE"])
    assert punch[:, 0].max() == pytest.approx(20.0)
    assert punch[:, 1].min() == pytest.approx(2.5)  # punch face on the blank's top surface
    assert die[:, 0].min() == pytest.approx(22.5)  # die opening radius
    assert die[:, 1].max() == pytest.approx(0.0)
    # Facets on the radii are the fine ones.
    seg = np.linalg.norm(np.diff(punch, axis=0), axis=1)
    assert seg.max() <= 0.25 + 1e-9 and seg.min() <= 0.125 + 1e-9


def test_flow_curve_is_the_ludwik_law():
    curve = fem.flow_curve(fem.Material())
    assert curve[0] == (410.0, 0.0)
    stress, strain = curve[-1]
    assert strain == pytest.approx(1.0) and stress == pytest.approx(890.0)


@pytest.mark.parametrize("overrides, key", [
    ({"mesh": {"radial_elements": 0}}, "mesh.radial_elements"),
    ({"mesh": {"bogus": 1}}, "mesh.bogus"),
    ({"geometry": {"sheet_thickness_mm": -1.0}}, "geometry.sheet_thickness_mm"),
    ({"solver": {"max_increment_mm": float("nan")}}, "solver.max_increment_mm"),
    ({"process": {"stroke_mm": [5, 2]}}, "process.stroke_mm"),
    ({"nonsense": {}}, "nonsense"),
])
def test_bad_config_names_the_key(overrides, key):
    with pytest.raises(fem.FemConfigError, match=re.escape(key)):
        fem.FemConfig.from_dict(overrides)


def test_config_round_trips_and_fingerprint_tracks_physics_only():
    config = fem.FemConfig.from_dict(COARSE)
    assert fem.FemConfig.from_dict(config.to_dict()) == config
    slower = fem.FemConfig.from_dict({**COARSE, "solver": {**COARSE["solver"], "timeout_s": 5.0}})
    assert slower.fingerprint() == config.fingerprint()
    assert fem.FemConfig().fingerprint() != config.fingerprint()


@pytest.mark.parametrize("schedule, friction, match", [
    ([], 0.028, "1..5 stages"),
    ([40.0] * 6, 0.028, "1..5 stages"),
    ([40.0, float("nan")], 0.028, "stage 1"),
    ([-20.0], 0.028, "stage 0"),
    ([40.0], float("nan"), "friction"),
    ([40.0], -0.1, "friction"),
])
def test_bad_schedule_or_friction_is_refused(schedule, friction, match):
    with pytest.raises(ValueError, match=match):
        fem.build_input_deck(schedule, friction)


def test_actions_map_to_bhf_levels_and_bad_actions_are_refused():
    assert fem.actions_to_bhf([0, 6, 3], fem.FemConfig()) == [20.0, 140.0, 80.0]
    with pytest.raises(ValueError, match="stage 1"):
        fem.actions_to_bhf([0, 7], fem.FemConfig())


# ------------------------------------------------------------------------------ parser, observables
def test_parser_reads_the_stored_ccx_output():
    blocks = fem.parse_dat(DATA.read_text())
    assert [b.time for b in blocks if b.kind == "total force"] == [1.0, 2.0]
    states = fem.stage_states(blocks, 2)
    assert states[0].punch_force_N == pytest.approx(0.0)
    # The wedge's reaction (-179.695 N) times 180, as a positive punch force.
    assert states[1].punch_force_N == pytest.approx(179.695 * 180.0)
    assert states[0].holder_uy_mm == pytest.approx(-8.260027e-05)
    assert states[1].holder_uy_mm == pytest.approx(3.978798e-02)
    assert len(states[1].blank_displacement) == 81 * 6
    assert states[1].blank_displacement[1][1] == pytest.approx(-2.86855)


def test_holder_contact_force_is_the_die_reaction_minus_the_punch_force():
    text = DATA.read_text()
    # Output written before the die reaction was printed: the holder force is unknown, not zero.
    assert math.isnan(fem.stage_states(fem.parse_dat(text), 2)[1].holder_contact_force_N)
    die_block = (" total force (fx,fy,fz) for set DIE and time  0.2000000E+01\n\n"
                 "  1.000000E+00  4.2211E+02  0.000000E+00\n\n")
    marker = " total force (fx,fy,fz) for set PUNCH and time  0.2000000E+01"
    states = fem.stage_states(fem.parse_dat(text.replace(marker, die_block + marker)), 2)
    assert states[1].die_force_N == pytest.approx(422.11 * 180.0)
    assert states[1].holder_contact_force_N == pytest.approx((422.11 - 179.695) * 180.0)


def test_parser_names_the_corrupt_line():
    text = DATA.read_text().replace("3.978798E-02", "3.97x798E-02")
    with pytest.raises(fem.FemError, match=r"\.dat line \d+.*HOLDER_REF"):
        fem.parse_dat(text)


def test_missing_step_output_is_an_error_not_a_number():
    text = DATA.read_text()
    truncated = text[:text.index("total force (fx,fy,fz) for set PUNCH and time  0.2")]
    with pytest.raises(fem.FemError, match="step 2"):
        fem.stage_states(fem.parse_dat(truncated), 2)


def test_observables_from_stored_output():
    states = fem.stage_states(fem.parse_dat(DATA.read_text()), 2)
    result = fem.observables_from_states(states, [40.0], 0.028, CAX4)
    assert result.observations.shape == (2, 4)
    assert result.observations[0].tolist() == [0.0, 0.0, 0.0, 10.0]
    force, infeed, offset, bhf = result.observations[1]
    assert force == pytest.approx(179.695 * 180.0)
    assert offset == pytest.approx(3.978798e-02 + 8.260027e-05)
    assert bhf == 40.0
    assert 0 < infeed < 0.1  # 2 mm stroke: the blank barely moves in
    assert 2.3 < result.min_thickness_mm < 2.5
    assert not result.complete  # one stage of five: no rewards defined


def test_thickness_of_undeformed_and_uniformly_thinned_blank():
    model = fem.build_model(CAX4)
    zero = {n: np.zeros(3) for n in model.node_sets["BLANK"]}
    flat = fem._deformed_grid(model, zero)
    assert fem.wall_thickness_profile(flat) == pytest.approx(np.full(81, 2.5))
    squeezed = flat.copy()
    squeezed[..., 1] *= 0.8
    assert fem.wall_thickness_profile(squeezed) == pytest.approx(np.full(81, 2.0))


def test_rewards_follow_the_reference_bounds():
    assert fem.reward_vector(9.09, 2.13, False) == pytest.approx([10.0, 10.0])
    assert fem.reward_vector(10.74, 1.85, False) == pytest.approx([0.0, 0.0])
    assert fem.reward_vector(9.915, 1.99, False) == pytest.approx([5.0, 5.0])
    # One reward function for both backends: each term clipped into [0, 10] (docs/decisions/simulator.md, S6).
    assert fem.reward_vector(11.0, 2.1, False) == pytest.approx([0.0, 10 * 0.25 / 0.28])
    assert fem.reward_vector(8.0, 2.5, False) == pytest.approx([10.0, 10.0])
    assert fem.reward_vector(9.5, 2.0, True).tolist() == [0.0, 0.0]  # failed part
    assert fem.reward_vector(math.nan, 2.0, False).tolist() == [0.0, 0.0]  # unsolved


def test_fe_and_fast_model_score_parts_with_the_same_function():
    from sim_node.process import simulate_schedules, terminal_rewards

    sim = simulate_schedules(np.array([[0] * 5, [6] * 5, [3, 1, 4, 1, 5]]), np.array([0.014, 0.14, 0.028]))
    for k in range(3):
        fe = fem.reward_vector(sim["rim_draw_in_mm"][k], sim["min_thickness_mm"][k], sim["failed"][k])
        assert fe == pytest.approx(sim["rewards"][k])
    assert terminal_rewards([9.09, 12.0], [2.13, 1.0], [False, False]).tolist() == [[10.0, 10.0], [0.0, 0.0]]


def test_fe_config_describes_the_fast_models_process():
    from sim_node.process import ProcessConfig

    assert fem.FemConfig().reference_mismatches(ProcessConfig()) == []
    other = ProcessConfig.from_dict({"geometry": {"sheet_thickness_mm": 2.0}, "reward": {"draw_in_worst_mm": 11.0}})
    mismatches = fem.FemConfig().reference_mismatches(other)
    assert len(mismatches) == 2 and mismatches[0].startswith("geometry.sheet_thickness_mm")
    derived = fem.FemConfig.for_process(other, {"mesh": {"radial_elements": 20}})
    assert derived.geometry.sheet_thickness_mm == 2.0 and derived.mesh.radial_elements == 20
    assert derived.reward_config() == other.reward
    assert derived.reference_mismatches(other) == []
    with pytest.raises(fem.FemConfigError, match="geometry.sheet_thickness_mm"):
        fem.FemConfig.for_process(other, {"geometry": {"sheet_thickness_mm": 2.5}})


# -------------------------------------------------------------------------- cache with a fake solver
def _fake_ccx(tmp_path: Path, body: str) -> str:
    script = tmp_path / "fake_ccx"
    script.write_text("#!/bin/sh\n" + body)
    script.chmod(script.stat().st_mode | stat.S_IEXEC)
    return str(script)


def _fake_config(executable: str) -> fem.FemConfig:
    return fem.FemConfig.from_dict({"solver": {"executable": executable, "nice": 0}, "mesh": CAX4_MESH,
                                    "process": {"stroke_mm": [2.0, 7.0]}})


def test_cache_reuses_prefixes_across_instances_and_cleans_scratch(tmp_path):
    counter = tmp_path / "calls"
    # Stands in for ccx: emits the stored output (seating + one stage) and counts its calls.
    exe = _fake_ccx(tmp_path, f'echo x >> {counter}\ncp {DATA} job.dat\necho " Job finished"\n')
    scratch = tmp_path / "scratch"
    scratch.mkdir()
    sim = fem.FemSimulator(_fake_config(exe), cache_dir=tmp_path / "cache", workdir=scratch)
    first = sim.simulate_actions([1], 0.028)
    assert not first.failed and sim.solves == 1
    again = fem.FemSimulator(_fake_config(exe), cache_dir=tmp_path / "cache", workdir=scratch)
    second = again.simulate_actions([1], 0.028)
    assert again.solves == 0 and again.cache_hits == 1
    np.testing.assert_allclose(second.observations, first.observations)
    assert len(counter.read_text().split()) == 1
    assert list(scratch.iterdir()) == []  # scratch directories removed
    # Another friction is another key.
    again.simulate_actions([1], 0.042)
    assert again.solves == 1


def test_corrupt_cache_entry_is_resolved_again(tmp_path):
    exe = _fake_ccx(tmp_path, f'cp {DATA} job.dat\necho " Job finished"\n')
    sim = fem.FemSimulator(_fake_config(exe), cache_dir=tmp_path / "cache")
    sim.simulate_actions([1], 0.028)
    (entry,) = (tmp_path / "cache").glob("*.json")
    entry.write_text("{not json")
    assert sim.cached([40.0], 0.028) is None
    assert not sim.simulate_actions([1], 0.028).failed and sim.solves == 2


def test_solver_failure_is_a_failed_episode_with_the_solvers_message(tmp_path):
    exe = _fake_ccx(tmp_path, 'echo " *ERROR: too many cutbacks"\necho " best solution and residual"\nexit 201\n')
    sim = fem.FemSimulator(_fake_config(exe), cache_dir=tmp_path / "cache")
    episode = fem.FemEpisode(sim)
    assert episode.reset(0.028).tolist() == [0.0, 0.0, 0.0, 10.0]
    obs, reward, done, info = episode.step(2)
    assert done and info["failed"]
    assert "too many cutbacks" in info["message"]
    assert np.isnan(obs[:3]).all() and reward.tolist() == [0.0, 0.0]
    with pytest.raises(RuntimeError, match="after the episode ended"):
        episode.step(2)


def test_stages_finished_before_a_crash_are_kept(tmp_path):
    # ccx crashes in the second stage (as 2.20 once did: "stack smashing detected") after printing the
    # seating and the first stage: the one-stage prefix is a real result, the two-stage one failed.
    exe = _fake_ccx(tmp_path, f'cp {DATA} job.dat\necho " *** stack smashing detected ***: terminated"\nexit 134\n')
    sim = fem.FemSimulator(_fake_config(exe), cache_dir=tmp_path / "cache")
    result = sim.simulate([40.0, 60.0], 0.028)
    assert result.failed and "stack smashing" in result.message
    first = sim.cached([40.0], 0.028)
    assert first is not None and not first.failed and first.observations[1, 0] == pytest.approx(32351, rel=1e-3)
    assert sim.cached([40.0, 60.0], 0.028).failed  # the failure itself is remembered too


def test_a_timed_out_solve_is_neither_cached_nor_recorded(tmp_path):
    # A run stopped by the wall-clock limit (e.g. starved by other jobs) says nothing about the model.
    exe = _fake_ccx(tmp_path, "sleep 5\n")
    config = fem.FemConfig.from_dict({"solver": {"executable": exe, "nice": 0, "timeout_s": 0.5}, "mesh": CAX4_MESH,
                                      "process": {"stroke_mm": [2.0, 7.0]}})
    sim = fem.FemSimulator(config, cache_dir=tmp_path / "cache")
    result = sim.simulate([40.0], 0.028)
    assert result.failed and result.transient and "timed out" in result.message
    assert sim.cached([40.0], 0.028) is None
    full = fem.FemConfig.from_dict({"solver": {"executable": exe, "nice": 0, "timeout_s": 0.5}, "mesh": CAX4_MESH})
    logged = []
    rows = fv.produce_dataset(tmp_path / "fe", limit=1, cache_dir=tmp_path / "cache", config=full, log=logged.append)
    assert rows == [] and fv.load_runs(tmp_path / "fe") == [] and "a rerun retries it" in logged[0]

    # Killed from outside (an operator's pkill, a shutdown): just as transient.
    killed = _fake_ccx(tmp_path, "kill -TERM $$\n")
    sim = fem.FemSimulator(_fake_config(killed), cache_dir=tmp_path / "cache2")
    result = sim.simulate([40.0], 0.028)
    assert result.transient and "SIGTERM" in result.message and sim.cached([40.0], 0.028) is None
    # A crash of the solver itself is a result about this input: failed and remembered.
    crash = _fake_ccx(tmp_path, "kill -SEGV $$\n")
    sim = fem.FemSimulator(_fake_config(crash), cache_dir=tmp_path / "cache3")
    result = sim.simulate([40.0], 0.028)
    assert result.failed and not result.transient and sim.cached([40.0], 0.028) is not None


def test_episode_refuses_bad_actions_without_losing_its_state(tmp_path):
    exe = _fake_ccx(tmp_path, f'cp {DATA} job.dat\necho " Job finished"\n')
    episode = fem.FemEpisode(fem.FemSimulator(_fake_config(exe), cache_dir=tmp_path / "cache"))
    episode.reset(0.028)
    with pytest.raises(ValueError, match="0..6"):
        episode.step(9)
    assert episode.stage == 0
    obs, reward, done, info = episode.step(1)
    assert not done and obs[3] == 40.0 and info["noise_free_observation"][0] == pytest.approx(179.695 * 180)


def test_missing_ccx_is_a_clear_error():
    config = fem.FemConfig.from_dict({"solver": {"executable": "no-such-ccx-binary"}})
    with pytest.raises(fem.FemError, match="not found on PATH"):
        fem.run_ccx("*HEADING\n", config=config)


# ---------------------------------------------------------------------------------- real ccx smoke
@pytest.mark.skipif(shutil.which("ccx") is None, reason="CalculiX ccx not installed (apt-get install calculix-ccx)")
def test_ccx_smoke_coarse_mesh_short_stroke(tmp_path):
    config = fem.FemConfig.from_dict(COARSE)
    sim = fem.FemSimulator(config, cache_dir=tmp_path / "cache", workdir=tmp_path)
    result = sim.simulate([40.0, 100.0], 0.05)
    assert not result.failed, result.message
    forces = result.observations[1:, 0]
    assert np.all(np.isfinite(result.observations))
    assert 1e3 < forces[0] < forces[1] < 2e5  # the punch force grows with the stroke
    assert result.observations[1:, 3].tolist() == [40.0, 100.0]
    assert 0.9 * 2.5 < result.min_thickness_mm <= 2.5 + 1e-6
    # Both prefixes were stored by the one run.
    assert sim.cached([40.0], 0.05) is not None and sim.solves == 1


@pytest.mark.skipif(shutil.which("ccx") is None, reason="CalculiX ccx not installed (apt-get install calculix-ccx)")
def test_ccx_blank_holder_presses_with_the_commanded_force(tmp_path):
    # The *CLOAD is the full-circle BHF and printed reactions are the 2-degree wedge's (x 180): the
    # blank's equilibrium, die reaction - punch force, must give back the commanded BHF at every step end.
    config = fem.FemConfig.from_dict(COARSE)
    outcome = fem.run_ccx(fem.build_input_deck([40.0, 100.0], 0.05, config), tmp_path, config)
    assert outcome.ok, outcome.message
    states = fem.stage_states(fem.parse_dat(outcome.dat_text), 3)
    holder = [s.holder_contact_force_N / 1e3 for s in states]
    assert holder == pytest.approx([10.0, 40.0, 100.0], rel=0.01)
    assert states[2].punch_force_N > 1e3


# ------------------------------------------------------------------------------- dataset, validation
from sim_node import fem_validation as fv  # noqa: E402


def test_plan_has_all_constants_at_three_frictions_and_the_mesh_check_first():
    plan = fv.plan_runs(n_random=39, seed=0)
    assert len(plan) >= 60 and len({r.run_id for r in plan}) == len(plan)
    constants = [r for r in plan if r.kind == "constant"]
    assert {(r.actions[0], r.friction) for r in constants} == {(a, m) for a in range(7) for m in fv.FRICTION_LEVELS}
    assert [r.kind for r in plan[:8]] == ["constant"] * 7 + ["mesh_check"]
    assert fv.plan_runs(39, 0) == plan  # seeded


def _synthetic_rows() -> list[dict]:
    """FE-like rows from the fast model itself, with known perturbations."""
    from sim_node.process import simulate_schedules

    rows = []
    schedules = np.array([[a] * 5 for a in range(7)] * 2)
    friction = np.array([0.028] * 7 + [0.056] * 7)
    sim = simulate_schedules(schedules, friction)
    for k, (sched, mu) in enumerate(zip(schedules, friction, strict=True)):
        row = {"run_id": f"r{k}", "kind": "constant", "friction": float(mu), "failed": bool(sim["failed"][k]),
               "message": ""}
        row.update({f"action_{s}": int(a) for s, a in enumerate(sched)})
        for f, name in enumerate(fv.OBSERVABLES):
            for s in range(1, 6):
                row[f"{name}_{s}"] = float(sim["observations"][k, s, f])
        row.update(rim_draw_in_mm=float(sim["rim_draw_in_mm"][k]), min_thickness_mm=float(sim["min_thickness_mm"][k]),
                   reward_infeed=float(sim["rewards"][k, 0]), reward_thickness=float(sim["rewards"][k, 1]))
        rows.append(row)
    return rows


def test_errors_are_zero_against_itself_and_see_a_known_offset():
    rows = _synthetic_rows()
    fast = fv.fast_model_results(rows)
    table = fv.error_table(rows, fast)
    assert all(e["max_abs"] < 1e-9 for e in table.values())
    assert all(t["agrees"] for t in fv.trend_table(rows, fast))
    for r in rows:
        r["punch_force_N_5"] *= 1.25
    table = fv.error_table(rows, fast)
    assert table["punch_force_N"]["max_rel"] == pytest.approx(0.2, rel=1e-6)  # 1 - 1/1.25 at stage 5


def test_trend_disagreement_is_detected():
    rows = _synthetic_rows()
    fast = fv.fast_model_results(rows)
    span = np.ptp([r["rim_draw_in_mm"] for r in rows])
    for r in rows:  # FE draw-in made to grow with the BHF (the fast model's falls); friction trend kept
        r["rim_draw_in_mm"] += 2.0 * span * r["action_0"]
    bad = [t for t in fv.trend_table(rows, fast) if not t["agrees"]]
    assert bad and all(t["quantity"] == "rim_draw_in_mm" and t["variable"] == "BHF" for t in bad)


def test_pareto_mask():
    points = np.array([[1.0, 5.0], [2.0, 4.0], [1.5, 3.0], [3.0, 1.0], [2.0, 4.0]])
    assert fv.pareto_mask(points).tolist() == [True, True, False, True, True]


def test_dataset_file_with_a_torn_last_line_keeps_what_was_recorded(tmp_path):
    good = json.dumps({"run_id": "a"})
    (tmp_path / "runs.jsonl").write_text(good + "\n" + good.replace("a", "b") + "\n" + '{"run_id": "c", "fri')
    assert [r["run_id"] for r in fv.load_runs(tmp_path)] == ["a", "b"]
    (tmp_path / "runs.jsonl").write_text("garbage\n" + good + "\n")
    with pytest.raises(fem.FemError, match="line 1"):
        fv.load_runs(tmp_path)


def test_dataset_producer_records_each_run_and_resumes(tmp_path):
    exe = _fake_ccx(tmp_path, f'cp {DATA} job.dat\necho " Job finished"\n')
    config = fem.FemConfig.from_dict({"solver": {"executable": exe, "nice": 0}, "mesh": CAX4_MESH})
    # The stored output has one stage only: a full-schedule run misses steps -> a failed run naming it.
    (row,) = fv.produce_dataset(tmp_path / "fe0", limit=1, cache_dir=tmp_path / "cache0", config=config,
                                log=lambda _: None)
    assert row["failed"] and "step 3" in row["message"] and math.isnan(row["rim_draw_in_mm"])
    fail = _fake_ccx(tmp_path, 'echo " *ERROR: increment size smaller than minimum"\nexit 201\n')
    config = fem.FemConfig.from_dict({"solver": {"executable": fail, "nice": 0}, "mesh": CAX4_MESH})
    rows = fv.produce_dataset(tmp_path / "fe", limit=2, cache_dir=tmp_path / "cache", config=config,
                              log=lambda _: None)
    assert [r["run_id"] for r in rows] == ["const0_mu0.028", "const1_mu0.028"]
    assert all(r["failed"] and "increment size" in r["message"] for r in rows)
    rows = fv.produce_dataset(tmp_path / "fe", limit=1, cache_dir=tmp_path / "cache", config=config,
                              log=lambda _: None)
    assert [r["run_id"] for r in rows][-1] == "const2_mu0.028" and len(rows) == 3
    assert (tmp_path / "fe" / "runs.csv").read_text().count("\n") == 4
    # Continuing under another FE config would mix two models in one dataset: refused, nothing lost.
    other = fem.FemConfig.from_dict({"solver": {"executable": fail, "nice": 0},
                                     "mesh": {**CAX4_MESH, "blank_element_type": "CAX8"}})
    meta_before = (tmp_path / "fe" / "meta.json").read_text()
    with pytest.raises(fem.FemError, match="3 runs of FE config"):
        fv.produce_dataset(tmp_path / "fe", limit=1, cache_dir=tmp_path / "cache", config=other,
                           log=lambda _: None)
    assert len(fv.load_runs(tmp_path / "fe")) == 3
    assert (tmp_path / "fe" / "meta.json").read_text() == meta_before


def test_dataset_with_parallel_jobs_records_the_same_runs(tmp_path):
    exe = _fake_ccx(tmp_path, 'echo " *ERROR: increment size smaller than minimum"\nexit 201\n')
    config = fem.FemConfig.from_dict({"solver": {"executable": exe, "nice": 0}, "mesh": CAX4_MESH})
    serial = fv.produce_dataset(tmp_path / "a", limit=4, cache_dir=tmp_path / "ca", config=config, log=lambda _: None)
    parallel = fv.produce_dataset(tmp_path / "b", limit=4, cache_dir=tmp_path / "cb", config=config,
                                  log=lambda _: None, jobs=2)
    # As JSON text: failed runs hold NaN, which never equals itself.
    strip = lambda rows: sorted(json.dumps(dict(r, wall_s=0)) for r in rows)  # noqa: E731
    assert strip(parallel) == strip(serial) and len(serial) == 4
    assert strip(fv.load_runs(tmp_path / "b")) == strip(serial)
    assert (tmp_path / "b" / "runs.csv").read_text().count("\n") == 5
    with pytest.raises(ValueError, match="jobs"):
        fv.produce_dataset(tmp_path / "c", config=config, jobs=0)


def test_observables_from_stored_quadratic_output():
    # Quadratic CAX8 40 x 3, same stage as the CAX4 file: the element without locking pushes less.
    data = Path(__file__).parent / "data" / "fem_cax8_40x3_stage0.dat"
    config = fem.FemConfig.from_dict({"mesh": {"blank_element_type": "CAX8", "radial_elements": 40,
                                               "thickness_elements": 3}})
    states = fem.stage_states(fem.parse_dat(data.read_text()), 2)
    assert len(states[1].blank_displacement) == 81 * 7 - 40 * 3  # no element-centre nodes
    result = fem.observables_from_states(states, [40.0], 0.028, config)
    linear = fem.observables_from_states(fem.stage_states(fem.parse_dat(DATA.read_text()), 2), [40.0], 0.028, CAX4)
    assert result.observations[1, 0] == pytest.approx(27760.7, rel=1e-4)
    assert result.observations[1, 0] < 0.9 * linear.observations[1, 0]
    assert result.rim_draw_in_mm == pytest.approx(linear.rim_draw_in_mm, rel=0.1)
    assert 2.3 < result.min_thickness_mm < 2.5


def test_validate_writes_report_and_calibration_lowers_the_error(tmp_path):
    from sim_node.process import ProcessConfig

    rows = _synthetic_rows()
    for r in rows:  # an FE that pushes 10 % harder than the fast model
        for k in range(1, 6):
            r[f"punch_force_N_{k}"] *= 1.1
    for r in rows[::5]:
        r["kind"] = "random"  # stand-ins for the random schedules: held out of a constants-only fit
    _write_dataset(tmp_path / "fe", rows)
    report = fv.validate(tmp_path / "fe", tmp_path / "out", do_calibrate=True,
                         calibrated_path=tmp_path / "calibrated.yaml", pareto_sample=50, max_nfev=12, n_starts=1,
                         fit_kinds=("constant",), global_iterations=2)
    assert report["calibration"]["runs_used"] == len(rows) - len(rows[::5])
    assert report["after"]["held_out"]["runs"] == len(rows[::5])
    assert "Held out" in (tmp_path / "out" / "validation.md").read_text()
    assert (tmp_path / "out" / "pareto_mu0.028.png").stat().st_size > 0
    assert "punch_force_N" in (tmp_path / "out" / "validation.md").read_text()
    before = report["before"]["errors"]["punch_force_N"]["mean_rel"]
    assert before == pytest.approx(1 - 1 / 1.1, rel=1e-6)
    assert report["calibration"]["cost_after"] <= report["calibration"]["cost_before"]
    fitted = ProcessConfig.from_yaml(tmp_path / "calibrated.yaml")  # readable by the fast model
    assert fitted.calibration.flange_resistance_factor == pytest.approx(
        report["calibration"]["coefficients"]["flange_resistance_factor"])
    # Reported later without refitting: the same errors for the calibrated model.
    again = fv.validate(tmp_path / "fe", tmp_path / "out2", calibrated_config=fitted, pareto_sample=20,
                        fit_kinds=("constant",))
    for name, errors in report["after"]["errors"].items():
        assert again["after"]["errors"][name] == pytest.approx(errors)
    assert again["after"]["held_out"]["runs"] == report["after"]["held_out"]["runs"]


def test_runs_matching_hold_out_stay_out_of_the_fit(tmp_path):
    rows = _synthetic_rows()
    for r in rows[::2]:
        r["kind"] = "random"
    _write_dataset(tmp_path / "fe", rows)
    held = {r["run_id"] for r in rows if r["run_id"] in ("r10", "r11", "r12", "r13")}
    report = fv.validate(tmp_path / "fe", tmp_path / "out", do_calibrate=True, pareto_sample=10, max_nfev=2,
                         n_starts=1, fit_kinds=("constant", "random"), global_iterations=0, hold_out="^r1[0-3]$")
    assert report["calibration"]["runs_used"] == len(rows) - len(held)
    assert report["after"]["held_out"]["runs"] == len(held) and report["calibration"]["hold_out"] == "^r1[0-3]$"
    with pytest.raises(ValueError, match="regular expression"):
        fv.validate(tmp_path / "fe", tmp_path / "out", do_calibrate=True, hold_out="r1[")


def test_a_refit_starts_from_the_last_calibration(tmp_path, capsys):
    from sim_node.process import ProcessConfig

    rows = _synthetic_rows()  # the shipped model's own runs: its coefficients fit exactly
    last = ProcessConfig.from_dict({"calibration": {"bending_factor": 1.4, "hinge_bending_factor": 0.5}})
    fitted, info = fv.calibrate(rows, start_config=last, max_nfev=3, n_starts=1, global_iterations=0)
    assert info["start"]["bending_factor"] == 1.4 and info["start"]["hinge_bending_factor"] == 0.5
    assert info["cost_before"] > 0 and info["cost_after"] <= info["cost_before"]
    _write_dataset(tmp_path / "fe", rows)
    last_path = tmp_path / "last.yaml"
    last_path.write_text("calibration:\n  bending_factor: 1.4\n")
    assert fv.main_validate(["--data", str(tmp_path / "fe"), "--out", str(tmp_path / "out"),
                             "--fit-from", str(last_path)]) == 1
    assert "--calibrate" in capsys.readouterr().err


def _write_dataset(path: Path, rows: list[dict], config: fem.FemConfig | None = None) -> None:
    path.mkdir()
    (path / "runs.jsonl").write_text("".join(json.dumps(r) + "\n" for r in rows))
    config = config or fem.FemConfig()
    (path / "meta.json").write_text(json.dumps({"config": config.to_dict(), "fingerprint": config.fingerprint()}))


def test_validate_refuses_a_fast_model_of_another_process_and_rescores_old_rewards(tmp_path):
    from sim_node.process import ProcessConfig

    rows = _synthetic_rows()
    rows[0]["reward_infeed"] = 123.0  # scored by some other definition: the measures are the record
    _write_dataset(tmp_path / "fe", rows)
    with pytest.raises(fem.FemError, match="stroke_mm"):
        fv.validate(tmp_path / "fe", tmp_path / "out",
                    ProcessConfig.from_dict({"schedule": {"stroke_mm": [2.0, 7.0, 13.0, 19.0, 24.0]}}))
    report = fv.validate(tmp_path / "fe", tmp_path / "out", pareto_sample=20)
    assert report["before"]["errors"]["reward_infeed"]["max_abs"] < 1e-9


def test_validate_without_runs_says_so(tmp_path):
    with pytest.raises(fem.FemError, match="morl-fe-dataset"):
        fv.validate(tmp_path, tmp_path / "out")


def test_cli_reports_bad_input_and_exits_nonzero(tmp_path, capsys):
    assert fv.main_validate(["--data", str(tmp_path), "--out", str(tmp_path / "out")]) == 1
    assert "morl-fe-dataset first" in capsys.readouterr().err
    bad = tmp_path / "fe.yaml"
    bad.write_text("mesh:\n  radial_elements: -3\n")
    assert fv.main_dataset(["--out", str(tmp_path / "fe"), "--config", str(bad), "--limit", "0"]) == 1
    assert "mesh.radial_elements" in capsys.readouterr().err


# ------------------------------------------------------------------ the press's backend: fem
def test_fem_process_serves_committed_fe_runs_like_the_fast_model(tmp_path):
    from sim_node.process import DeepDrawingProcess, ProcessConfig

    from conftest import seed_fem_cache

    config, row = seed_fem_cache(tmp_path / "cache", "const3_mu0.028")
    quiet = ProcessConfig.from_dict({"noise": {"punch_force_fraction": 0, "blank_infeed_fraction": 0,
                                               "bh_offset_fraction": 0}})
    press = fem.FemProcess(quiet, config, seed=1, cache_dir=tmp_path / "cache")
    fast = DeepDrawingProcess(quiet, seed=1)
    assert press.reset(1, friction=0.028).tolist() == fast.reset(1, friction=0.028).tolist()
    for stage in range(5):
        obs, reward, done, info = press.step([row["actions"][stage]])
        fast_obs, fast_reward, fast_done, fast_info = fast.step([row["actions"][stage]])
        assert obs.shape == fast_obs.shape == (1, 4) and reward.shape == fast_reward.shape and done == fast_done
        assert obs[0, 0] == pytest.approx(row[f"punch_force_N_{stage + 1}"]) and obs[0, 3] == 80.0
        assert set(fast_info) <= set(info) | {"peak_punch_force_N"}
    assert reward[0] == pytest.approx(fem.reward_vector(row["rim_draw_in_mm"], row["min_thickness_mm"], False))
    assert info["rim_draw_in_mm"][0] == pytest.approx(row["rim_draw_in_mm"]) and not info["failed"][0]
    assert press.simulator.solves == 0  # every prefix came from the cache
    # With the configured noise the measurement differs from the FE value by about its sigma.
    noisy = fem.FemProcess(ProcessConfig(), config, seed=2, cache_dir=tmp_path / "cache")
    noisy.reset(friction=0.028)
    obs, *_ = noisy.step([3])
    assert 0 < abs(obs[0, 0] - row["punch_force_N_1"]) < 5 * ProcessConfig().noise_sigma[0]


def test_fem_process_fails_an_episode_on_a_failed_solve_and_keeps_the_protocol(tmp_path):
    from sim_node.process import ProcessConfig

    exe = _fake_ccx(tmp_path, 'echo " *ERROR: too many cutbacks"\nexit 201\n')
    config = fem.FemConfig.for_process(ProcessConfig(), {"solver": {"executable": exe, "nice": 0}})
    press = fem.FemProcess(ProcessConfig(), config, seed=0, cache_dir=tmp_path / "cache")
    first = press.reset()
    assert 0.014 <= press.friction[0] <= 0.14
    for stage in range(5):
        obs, reward, done, info = press.step(np.array([6]))
        assert info["failed"][0] and "too many cutbacks" in info["message"]
        assert obs.tolist() == first.tolist() and reward.tolist() == [[0.0, 0.0]] and done == (stage == 4)
    assert math.isnan(info["rim_draw_in_mm"][0]) and press.simulator.solves == 1  # no solve after the failure
    with pytest.raises(RuntimeError, match="reset"):
        press.step([0])
    with pytest.raises(ValueError, match="one episode at a time"):
        press.reset(2)
    press.reset()
    with pytest.raises(ValueError, match="0..6"):
        press.step([7])
    assert press.stage == 0


def test_fem_process_refuses_an_fe_config_of_another_process():
    from sim_node.process import ProcessConfig

    with pytest.raises(fem.FemConfigError, match="sheet_thickness_mm"):
        fem.FemProcess(ProcessConfig.from_dict({"geometry": {"sheet_thickness_mm": 2.0}}), fem.FemConfig())
