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


@pytest.mark.parametrize("mesh", [CAX4_MESH, {"blank_element_type": "CAX8", "radial_elements": 40,
                                              "thickness_elements": 3}])
def test_punch_contact_covers_the_whole_top_of_the_blank(mesh):
    # The wall is drawn in from the flange onto the punch's side: every top face must see the punch,
    # not only those that start over it.
    config = fem.FemConfig.from_dict({"mesh": mesh})
    model = fem.build_model(config)
    cards = _cards(fem.build_input_deck([40.0], 0.028, config))
    pairs = [tuple(v.strip() for v in data[0].split(","))
             for keyword, data in cards if keyword.startswith("*CONTACT PAIR")]
    assert ("BLANK_TOP", "PUNCH_SURFACE") in pairs and ("BLANK_BOTTOM", "DIE_SURFACE") in pairs
    nt = config.mesh.thickness_elements
    top_elements = {e for e, _ in model.elements["BLANK"][nt - 1::nt]}
    assert {e for e, face in model.surfaces["BLANK_TOP"] if face == "S3"} == top_elements
    assert len(model.surfaces["BLANK_TOP"]) == config.mesh.radial_elements
    top_y = {model.nodes[n][1] for e, conn in model.elements["BLANK"] if e in top_elements for n in conn[2:4]}
    assert top_y == {config.geometry.sheet_thickness_mm}  # S3 (nodes 3-4) is the top edge
    # The holder's slaves are the top faces outside the punch, a part of the punch's.
    holder_pair = next(slave for slave, master in pairs if master == "HOLDER_SURFACE")
    assert set(model.surfaces[holder_pair]) < set(model.surfaces["BLANK_TOP"])
    surfaces = {keyword.split("NAME=")[1].split(",")[0] for keyword, _ in cards if keyword.startswith("*SURFACE,")}
    assert {name for pair in pairs for name in pair} <= surfaces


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


def test_fingerprint_tracks_the_deck_revision_but_not_the_print_frequency(monkeypatch):
    config = fem.FemConfig()
    printing = fem.FemConfig.from_dict({"solver": {"print_increments": 1}})
    assert printing.fingerprint() == config.fingerprint()  # more output, the same result
    before = config.fingerprint()
    monkeypatch.setattr(fem, "DECK_REVISION", fem.DECK_REVISION + 1)
    assert config.fingerprint() != before  # results of another deck are not taken from the cache
    with pytest.raises(fem.FemConfigError, match="solver.print_increments"):
        fem.FemConfig.from_dict({"solver": {"print_increments": -1}})


def test_print_frequency_reaches_every_print_of_every_step():
    deck = fem.build_input_deck([40.0, 80.0], 0.028, fem.FemConfig.from_dict({"solver": {"print_increments": 1}}))
    prints = [keyword for keyword, _ in _cards(deck) if keyword.startswith("*NODE PRINT")]
    assert len(prints) == 5 * 3 and all("FREQUENCY=1" in p.replace(" ", "") for p in prints)
    assert sum("NSET=PUNCH_REF" in p for p in prints) == 3
    default = [k for k, _ in _cards(fem.build_input_deck([40.0], 0.028)) if k.startswith("*NODE PRINT")]
    assert all("FREQUENCY=100000" in p.replace(" ", "") for p in default)  # step ends only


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


def test_fe_parts_fail_by_the_criterion_of_the_fast_model():
    from sim_node.process import ProcessConfig

    assert fem.FemConfig().tearing_load_N == pytest.approx(ProcessConfig().tearing_load_N)  # 176.5 kN
    assert fem.FemConfig().thickness_limit_mm == pytest.approx(ProcessConfig().thickness_limit_mm)
    states = fem.stage_states(fem.parse_dat(DATA.read_text()), 2)
    assert not fem.observables_from_states(states, [40.0], 0.028, CAX4).failed
    # A wall of 90 MPa carries 30 kN: the stored 32.3 kN stage is a loss of load capacity.
    weak = fem.FemConfig.from_dict({"mesh": CAX4_MESH, "material": {"ludwik_a_MPa": 90.0, "ludwik_b_MPa": 0.0}})
    result = fem.observables_from_states(states, [40.0], 0.028, weak)
    assert result.failed and "32.3 kN above the tearing load 30.0 kN" in result.message
    # The thinning limit is the process config's: an FE config of that process takes it, and cannot differ.
    strict = ProcessConfig.from_dict({"failure": {"max_thinning": 0.3}})
    assert fem.FemConfig.for_process(strict).process.max_thinning == 0.3
    with pytest.raises(fem.FemConfigError, match="process.max_thinning"):
        fem.FemConfig.for_process(strict, {"process": {"max_thinning": 0.35}})


def test_thickness_of_undeformed_and_uniformly_thinned_blank():
    model = fem.build_model(CAX4)
    zero = {n: np.zeros(3) for n in model.node_sets["BLANK"]}
    flat = fem._deformed_grid(model, zero)
    assert fem.wall_thickness_profile(flat) == pytest.approx(np.full(81, 2.5))
    squeezed = flat.copy()
    squeezed[..., 1] *= 0.8
    assert fem.wall_thickness_profile(squeezed) == pytest.approx(np.full(81, 2.0))


def test_penetration_depth_is_the_distance_into_the_displaced_punch():
    config = fem.FemConfig()  # punch radius 20 mm, edge radius 6 mm, its face on the blank's top (2.5 mm)
    uy = -13.0
    face = 2.5 + uy
    centre = np.array([14.0, face + 6.0])
    diagonal = np.array([1.0, -1.0]) / math.sqrt(2.0)
    points = np.array([[5.0, face + 0.1],  # 0.1 mm above the punch face: inside the punch
                       [5.0, face - 0.3],  # below it: the blank's side
                       [19.75, face + 10.0],  # 0.25 mm inside the punch's side
                       [20.4, face + 10.0],  # outside the side
                       centre + (6.0 - 0.05) * diagonal,  # 0.05 mm inside the edge radius
                       centre + 6.05 * diagonal,  # outside it
                       [0.0, face + 0.2],  # on the axis: the face still counts, the axis does not
                       [10.0, face + 6.0 + 25.0 + 10.0 + 1.0]])  # above the punch's top
    depth = fem.punch_penetration_depths(points, uy, config)
    assert depth == pytest.approx([0.1, 0.0, 0.25, 0.0, 0.05, 0.0, 0.2, 0.0], abs=1e-3)


def _state_blocks(model: fem.Model, time: float, punch_uy: float, moved: dict[int, float],
                  blank_uy: float = 0.0) -> list[fem.DatBlock]:
    """PUNCH_REF and BLANK displacement blocks of one printed increment: the blank moved by `blank_uy`,
    the nodes of `moved` by their own vertical displacement."""
    values = {n: np.array([0.0, moved.get(n, blank_uy), 0.0]) for n in model.node_sets["BLANK"]}
    return [fem.DatBlock("displacements", "PUNCH_REF", time, {1: np.array([0.0, punch_uy, 0.0])}),
            fem.DatBlock("displacements", "BLANK", time, values)]


def test_penetration_is_the_deepest_top_node_over_every_printed_increment():
    config = fem.FemConfig()
    model = fem.build_model(config)
    top = model.blank_grid[:, -1]
    # Punch face on the blank's top: a top node lifted by 0.3 mm is 0.3 mm inside at increment 1.5; at
    # the step end 2.0 the punch is 0.5 mm down, the blank 0.7 mm and one node 0.3 mm (0.2 mm inside);
    # increment 1.7 prints no punch and is not measured.
    blocks = (_state_blocks(model, 1.0, 0.0, {}) + _state_blocks(model, 1.5, 0.0, {int(top[20]): 0.3})
              + _state_blocks(model, 1.7, 0.0, {int(top[20]): 0.9})[1:]
              + _state_blocks(model, 2.0, -0.5, {int(top[10]): -0.3}, blank_uy=-0.7))
    found = fem.punch_penetration(blocks, config, model)
    assert found.max_mm == pytest.approx(0.3) and found.time == 1.5 and found.increments == 3
    assert found.stroke_mm == 0.0 and found.initial_radius_mm == pytest.approx(model.nodes[int(top[20])][0])
    assert fem.punch_penetration(blocks, config, model, until_time=1.0).max_mm == 0.0
    assert fem.punch_penetration(blocks[-2:], config, model).max_mm == pytest.approx(0.2)
    assert fem.punch_penetration(blocks[-2:], config, model).stroke_mm == pytest.approx(0.5)
    blank_only = [b for b in blocks if b.node_set == "BLANK"]
    assert math.isnan(fem.punch_penetration(blank_only, config, model).max_mm)  # the punch never printed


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


def test_a_solve_records_its_punch_penetration_and_the_cache_keeps_it(tmp_path):
    # The stored output plus the punch's position at both step ends, as the deck prints it now.
    text = DATA.read_text()
    for time, uy in (("0.1000000E+01", 0.0), ("0.2000000E+01", -2.0)):
        marker = f" displacements (vx,vy,vz) for set BLANK and time  {time}"
        text = text.replace(marker, f" displacements (vx,vy,vz) for set PUNCH_REF and time  {time}\n\n"
                                    f"      9999  0.000000E+00 {uy: .6E}  0.000000E+00\n\n" + marker)
    dat = tmp_path / "with_punch.dat"
    dat.write_text(text)
    config = _fake_config(_fake_ccx(tmp_path, f'cp {dat} job.dat\necho " Job finished"\n'))
    result = fem.FemSimulator(config, cache_dir=tmp_path / "cache").simulate([40.0], 0.028)
    expected = fem.punch_penetration(fem.parse_dat(text), config)
    assert expected.increments == 2 and 0 <= expected.max_mm < 0.05  # the CAX4 run's contact held
    assert result.max_punch_penetration_mm == pytest.approx(expected.max_mm)
    again = fem.FemSimulator(config, cache_dir=tmp_path / "cache")
    assert again.simulate([40.0], 0.028).max_punch_penetration_mm == pytest.approx(expected.max_mm)
    assert again.solves == 0
    # Output without the punch's position (an older deck's) measures nothing: NaN, not zero.
    plain = _fake_config(_fake_ccx(tmp_path, f'cp {DATA} job.dat\necho " Job finished"\n'))
    assert math.isnan(fem.FemSimulator(plain, cache_dir=tmp_path / "c2").simulate([40.0], 0.028)
                      .max_punch_penetration_mm)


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


def test_a_part_torn_before_the_solver_stops_is_a_torn_part(tmp_path):
    # ccx finishes the seating and stage 1, then gives up in stage 2 (as it does once the wall necks).
    # Where stage 1 already failed the part by the criterion, the part is torn, measured at stage 1;
    # where stage 1 was intact, the stop says nothing about the part and the run stays unsolved.
    exe = _fake_ccx(tmp_path, f'cp {DATA} job.dat\necho " *ERROR: increment size smaller than minimum"\nexit 201\n')
    strict = fem.FemConfig.from_dict({"solver": {"executable": exe, "nice": 0}, "mesh": CAX4_MESH,
                                      "process": {"stroke_mm": [2.0, 7.0], "max_thinning": 0.001}})
    for config, torn in ((strict, True), (_fake_config(exe), False)):
        sim = fem.FemSimulator(config, cache_dir=tmp_path / f"cache_{torn}")
        result = sim.simulate([40.0, 60.0], 0.028)
        first = sim.cached([40.0], 0.028)
        assert result.failed and first is not None and first.failed == torn
        assert "increment size smaller than minimum" in result.message
        if torn:
            assert result.message.startswith("torn in stage 1 (wall thinned to")
            assert result.min_thickness_mm == first.min_thickness_mm < config.thickness_limit_mm
            assert result.rim_draw_in_mm == first.rim_draw_in_mm
            np.testing.assert_array_equal(result.observations[:2], first.observations)
            assert np.isnan(result.observations[2, :3]).all() and result.observations[2, 3] == 60.0
            assert result.rewards(config).tolist() == [0.0, 0.0]
        else:
            assert math.isnan(result.rim_draw_in_mm) and math.isnan(result.min_thickness_mm)
        again = sim.simulate([40.0, 60.0], 0.028)  # from the cache, the same verdict
        assert sim.solves == 1 and again.message == result.message
        assert fv.solved({"rim_draw_in_mm": result.rim_draw_in_mm}) == torn  # counts in the validation


def test_a_solve_that_crashes_ccx_is_solved_again_with_a_finer_increment(tmp_path):
    # the first run dies as ccx 2.20 does at some increments; the retry (its deck kept for the check) works
    decks = tmp_path / "decks"
    decks.mkdir()
    body = (f'n=$(ls {decks} | wc -l); cp job.inp {decks}/$n.inp\n'
            f'if [ "$n" = 0 ]; then echo " *** stack smashing detected ***: terminated"; exit 134; fi\n'
            f'cp {DATA} job.dat\necho " Job finished"\n')
    config = _fake_config(_fake_ccx(tmp_path, body))
    sim = fem.FemSimulator(config, cache_dir=tmp_path / "cache")
    result = sim.simulate([40.0], 0.028)
    assert not result.failed and sim.solves == 2
    finer = config.solver.max_increment_mm * fem.CRASH_RETRY_INCREMENT_FACTOR
    assert "stack smashing" in result.solver_note and f"max increment {finer:.4g} mm" in result.solver_note
    static = [[line for line in (decks / f"{k}.inp").read_text().splitlines()
               if line.count(",") == 3 and line.split(",")[1].strip() == "1.0"] for k in (0, 1)]
    assert static[0] != static[1] and len(static[0]) == len(static[1])
    assert sim.cached([40.0], 0.028).solver_note == result.solver_note  # the cache keeps the note
    # a solver that gives up on the model (*ERROR) is not retried
    gives_up = fem.FemSimulator(_fake_config(_fake_ccx(tmp_path, 'echo " *ERROR: too many cutbacks"\nexit 201\n')),
                                cache_dir=tmp_path / "cache2")
    assert gives_up.simulate([40.0], 0.028).failed and gives_up.solves == 1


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
    config = fem.FemConfig.from_dict({**COARSE, "solver": {**COARSE["solver"], "print_increments": 1}})
    sim = fem.FemSimulator(config, cache_dir=tmp_path / "cache", workdir=tmp_path)
    result = sim.simulate([40.0, 100.0], 0.05)
    assert not result.failed, result.message
    # The blank presses on the punch (the penalty's overlap) but stays out of it at every increment.
    assert 0.0 < result.max_punch_penetration_mm <= fem.PENETRATION_TOLERANCE_MM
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
    config = fem.FemConfig.from_dict({**COARSE, "solver": {**COARSE["solver"], "print_increments": 1}})
    outcome = fem.run_ccx(fem.build_input_deck([40.0, 100.0], 0.05, config), tmp_path, config)
    assert outcome.ok, outcome.message
    blocks = fem.parse_dat(outcome.dat_text)
    states = fem.stage_states(blocks, 3)
    holder = [s.holder_contact_force_N / 1e3 for s in states]
    assert holder == pytest.approx([10.0, 40.0, 100.0], rel=0.01)
    assert states[2].punch_force_N > 1e3
    # Every increment printed, the punch's position with the blank's: the penetration is measured at each.
    assert fem.punch_penetration(blocks, config).increments == outcome.increments > 3


# The reference's CAX8 40 x 3 blank with coarse tool facets and increments, drawn to 13 mm at 140 kN and
# mu = 0.056 (about 4 min on a free core): the cup wall, drawn in from the flange, reaches the punch. On
# the deck whose punch contact held only the top faces starting inside r = 21.25 mm, the faces from
# r = 22 mm went 0.10 mm into the punch by 13 mm (data/fe/cax8_contact_fix/penetration.json).
WALL = {"mesh": {"blank_element_type": "CAX8", "radial_elements": 40, "thickness_elements": 3,
                 "tool_facet_straight_mm": 0.5, "tool_facet_round_mm": 0.25},
        "solver": {"max_increment_mm": 0.25, "print_increments": 1}, "process": {"stroke_mm": [2.0, 7.0, 13.0]}}


def _distance_to_polyline(points: np.ndarray, line: np.ndarray) -> np.ndarray:
    a, b = line[:-1], line[1:]
    ab = b - a
    u = np.clip(np.einsum("pek,ek->pe", points[:, None] - a[None], ab) / np.einsum("ek,ek->e", ab, ab), 0.0, 1.0)
    return np.linalg.norm(a[None] + u[..., None] * ab[None] - points[:, None], axis=2).min(axis=1)


@pytest.mark.slow
@pytest.mark.skipif(shutil.which("ccx") is None, reason="CalculiX ccx not installed (apt-get install calculix-ccx)")
def test_ccx_cup_wall_drawn_onto_the_punch_stays_out_of_it(tmp_path):
    config = fem.FemConfig.from_dict(WALL)
    outcome = fem.run_ccx(fem.build_input_deck([140.0] * 3, 0.056, config), tmp_path, config)
    assert outcome.ok, outcome.message
    blocks = fem.parse_dat(outcome.dat_text)
    found = fem.punch_penetration(blocks, config)
    assert found.increments == outcome.increments
    assert found.max_mm <= fem.PENETRATION_TOLERANCE_MM, found
    # The check covers the wall: top faces from beyond r = 21.25 mm lie on the punch at the end.
    model = fem.build_model(config)
    last = fem.stage_states(blocks, 4)[-1]
    top = model.blank_grid[:, -1]
    start = np.array([model.nodes[int(n)] for n in top])
    now = start + np.array([last.blank_displacement[int(n)][:2] for n in top])
    punch = np.asarray(fem.tool_profiles(config)["PUNCH"]) + [0.0, -13.0]
    touching = _distance_to_polyline(now, punch) < 0.05
    assert touching[start[:, 0] > 21.25].any(), start[touching, 0]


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


def test_decisions_agree_with_themselves_and_see_a_reversed_ranking():
    rows = _synthetic_rows()  # the 7 constants at mu = 0.028 and at 0.056
    fast = fv.fast_model_results(rows)
    table = fv.decision_table(rows, fast)
    assert [(d["friction"], tuple(d["weights"])) for d in table] == [
        (mu, w) for mu in (0.028, 0.056) for w in fv.DECISION_WEIGHTS]
    assert all(d["runs"] == 7 and d["regret"] == 0.0 and d["failure_agreement"] == 1.0 for d in table)
    assert all(d["spearman"] == pytest.approx(1.0) for d in table if d["friction"] == 0.028)
    assert all(not np.any(v) for v in fv.decision_residuals(rows, fast).values())
    # An FE that ranks the constants at 0.028 the other way round, and fails the 140 kN part there.
    low = [r for r in rows if r["friction"] == 0.028]
    h = [fv._harmonic(fv._rewards_of([r]), (5.0, 5.0))[0] for r in low]
    for r, rank in zip(low, np.argsort(np.argsort(h)), strict=True):  # FE H: 8 for the model's worst .. 2
        r["reward_infeed"] = r["reward_thickness"] = 8.0 - rank
    low[-1].update(failed=True, reward_infeed=0.0, reward_thickness=0.0)
    d = next(x for x in fv.decision_table(rows, fast) if x["friction"] == 0.028 and x["weights"] == [5.0, 5.0])
    assert d["spearman"] < 0.0 and d["regret"] > 0.0 and d["failure_agreement"] == pytest.approx(6 / 7)
    assert d["model_choice"] == low[int(np.argmax(h))]["run_id"]
    found = fv.decision_residuals(rows, fast)
    assert found["ranking"].max() > 0 and found["failure"].max() > 0  # the model keeps that part intact


def test_the_decision_plan_tests_the_models_choices():
    from sim_node.process import ProcessConfig, simulate_schedules
    from sim_node.solution_space import all_schedules, harmonic_mean

    plan = fv.plan_decision_runs()
    keys = [(r.actions, r.friction) for r in plan]
    assert len(keys) == len(set(keys)) >= 40 and len({r.run_id for r in plan}) == len(plan)
    assert [r.run_id for r in plan[:14]] == [f"const{a}_mu{mu:.3f}" for mu in (0.028, 0.056) for a in range(7)]
    assert {r.kind for r in plan} == {"constant", "optimum", "rival", "one_stage", "light_start"}
    assert {r.friction for r in plan} >= set(fv.DECISION_FRICTIONS) | set(fv.FAILURE_FRICTIONS)
    schedules = all_schedules()
    mu = 0.042
    rewards = simulate_schedules(schedules, mu, ProcessConfig())["rewards"]
    for w in fv.DECISION_WEIGHTS:  # the model's optimum is planned (under the first role it got)
        best = tuple(int(a) for a in schedules[int(np.argmax(harmonic_mean(rewards, w)))])
        assert (best, mu) in keys
    for run in plan:
        if run.kind == "rival":
            optimum = next(r for r in plan if r.friction == run.friction and r.kind == "optimum")
            assert run.actions != optimum.actions
    light = [r for r in plan if r.kind == "light_start"]
    assert light and all(max(r.actions[:2]) <= fv.LIGHT_START_MAX_LEVEL for r in light)
    for w in fv.DECISION_WEIGHTS:  # the model's best light start at 0.042, unless planned in another role
        h = harmonic_mean(rewards, w)
        starts_light = (schedules[:, :2] <= fv.LIGHT_START_MAX_LEVEL).all(axis=1)
        best_light = tuple(int(a) for a in schedules[np.flatnonzero(starts_light)[np.argmax(h[starts_light])]])
        assert (best_light, mu) in keys
    assert set(fv.FIT_KINDS).isdisjoint({"optimum", "rival", "one_stage", "light_start"})


def test_the_policy_plan_takes_the_parts_learned_policies_pressed(tmp_path, capsys):
    def policy_result(path, mu, schedules):
        path.write_text(json.dumps({"frictions": [mu], "results": {f"mu_{mu}": {"weights": {
            f"w_{k}": {"policy_schedules": [s]} for k, s in enumerate(schedules)}}}}))
        return path

    first = policy_result(tmp_path / "a.json", 0.056, [[3, 5, 0, 1, 6], [6, 6, 1, 3, 6], [3, 5, 0, 1, 6]])
    second = policy_result(tmp_path / "b.json", 0.056, [[3, 5, 0, 1, 6], [4, 6, 2, 5, 6]])
    dataset = [{"run_id": "optimum_66136_mu0.056", "friction": 0.056,
                **{f"action_{k}": a for k, a in enumerate((6, 6, 1, 3, 6))}}]
    plan = fv.plan_policy_runs([first, second], dataset)
    # Each schedule once per friction, none the dataset already holds, and never fitted by default.
    assert [(r.run_id, r.kind, r.friction) for r in plan] == [("policy_35016_mu0.056", "policy", 0.056),
                                                              ("policy_46256_mu0.056", "policy", 0.056)]
    assert "policy" not in fv.FIT_KINDS
    broken = tmp_path / "broken.json"
    broken.write_text('{"frictions": [0.056]}')
    assert fv.main_dataset(["--out", str(tmp_path / "fe"), "--plan", "policy", "--policy-results", str(broken),
                            "--limit", "0"]) == 2
    err = capsys.readouterr().err
    assert err.count("\n") == 1 and "broken.json" in err and "bench_policy_in_fe" in err
    assert fv.main_dataset(["--out", str(tmp_path / "fe"), "--plan", "policy", "--limit", "0"]) == 2
    assert "--policy-results" in capsys.readouterr().err


def test_observation_shift_sets_the_models_error_beside_its_friction_signal():
    from sim_node.process import ProcessConfig, simulate_schedules

    rows = _synthetic_rows()
    sigma = ProcessConfig().noise_sigma
    for r in rows:
        if r["friction"] == 0.028:  # the FE force of stage 3 reads 4 sigma high, every other value exact
            r["punch_force_N_3"] += 4 * sigma[0]
    fast = fv.fast_model_results(rows)
    table = {e["friction"]: e for e in fv.observation_shift(rows, fast)}
    intact = [r for r in rows if r["friction"] == 0.028 and not r["failed"]]
    assert table[0.028]["runs"] == len(intact) > 0
    assert table[0.028]["punch_force_N"]["error_mean_sigma"] == pytest.approx([0, 0, 4, 0, 0], abs=1e-6)
    assert table[0.028]["punch_force_N"]["error_std_sigma"] == pytest.approx([0] * 5, abs=1e-6)
    assert table[0.056]["blank_infeed_mm"]["error_mean_sigma"] == pytest.approx([0] * 5, abs=1e-6)
    # The signal is the model's own change for one friction level up, on the same schedules.
    schedules = np.array([[r[f"action_{k}"] for k in range(5)] for r in intact])
    low, high = (simulate_schedules(schedules, mu)["observations"][:, 1:, 1] for mu in (0.028, 0.042))
    assert table[0.028]["blank_infeed_mm"]["friction_signal_sigma"] == pytest.approx(
        ((high - low) / sigma[1]).mean(axis=0), abs=0.01)
    assert max(abs(v) for v in table[0.028]["punch_force_N"]["friction_signal_sigma"]) > 1  # friction shows


def test_relative_errors_come_with_and_without_their_floors():
    rows = _synthetic_rows()
    fast = fv.fast_model_results(rows)
    fast["bh_offset_mm"] = np.full((len(rows), 5), 0.006)
    for r in rows:
        r.update({f"bh_offset_mm_{k}": 0.004 for k in range(1, 6)})
    rows[0]["bh_offset_mm_1"] = 0.0  # no relative error without a floor: left out, and counted
    e = fv.error_table(rows, fast)["bh_offset_mm"]
    assert fv.RELATIVE_ERROR_FLOORS["bh_offset_mm"] == e["floor"] == 0.01
    assert e["mean_rel"] == pytest.approx((0.6 + 0.2 * (e["values"] - 1)) / e["values"])  # 0.002 / 0.01
    assert e["max_rel"] == pytest.approx(0.6)
    assert e["mean_rel_unfloored"] == pytest.approx(0.5) == e["max_rel_unfloored"]  # 0.002 / 0.004
    assert e["zero_fe_values"] == 1 and e["below_floor"] == e["values"] == 5 * len(rows)
    lower = fv.error_table(rows, fast, {"bh_offset_mm": 0.001})["bh_offset_mm"]
    assert lower["max_rel"] == pytest.approx(6.0) and lower["mean_rel_unfloored"] == pytest.approx(0.5)


def test_the_report_gives_the_floors_and_both_relative_errors(tmp_path):
    rows = _synthetic_rows()
    for r in rows:  # an FE offset 0.002 mm above the fast model's, whose offsets lie near the floor
        r.update({f"bh_offset_mm_{k}": r[f"bh_offset_mm_{k}"] + 0.002 for k in range(1, 6)})
    _write_dataset(tmp_path / "fe", rows)
    report = fv.validate(tmp_path / "fe", tmp_path / "out", pareto_sample=10)
    ref = np.abs([[r[f"bh_offset_mm_{k}"] for k in range(1, 6)] for r in rows])
    floored, plain = np.mean(0.002 / np.maximum(ref, 0.01)), np.mean(0.002 / ref)
    assert plain > floored * 1.05  # the floor matters here
    errors = report["before"]["errors"]["bh_offset_mm"]
    assert errors["mean_rel"] == pytest.approx(floored) and errors["mean_rel_unfloored"] == pytest.approx(plain)
    assert report["relative_error_floors"] == fv.RELATIVE_ERROR_FLOORS
    written = json.loads((tmp_path / "out" / "validation.json").read_text())
    assert written["relative_error_floors"]["bh_offset_mm"] == 0.01
    text = (tmp_path / "out" / "validation.md").read_text()
    assert "bh_offset_mm 0.01" in text and "mean rel, no floor" in text
    line = next(x for x in text.splitlines() if x.startswith("| bh_offset_mm |"))
    assert f"| {floored:.1%} |" in line and f"| {plain:.1%} |" in line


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


def test_dataset_producer_solves_only_the_runs_it_is_told(tmp_path):
    fail = _fake_ccx(tmp_path, 'echo " *ERROR: increment size smaller than minimum"\nexit 201\n')
    config = fem.FemConfig.from_dict({"solver": {"executable": fail, "nice": 0}, "mesh": CAX4_MESH})
    only = r"^(const6_mu0\.056|const3_mu0\.028)$"
    rows = fv.produce_dataset(tmp_path / "fe", cache_dir=tmp_path / "cache", config=config, log=lambda _: None,
                              only=only)
    assert [r["run_id"] for r in rows] == ["const3_mu0.028", "const6_mu0.056"]  # in the plan's order
    assert json.loads((tmp_path / "fe" / "meta.json").read_text())["plan"]["only"] == only
    fv.produce_dataset(tmp_path / "fe", limit=0, cache_dir=tmp_path / "cache", config=config, log=lambda _: None,
                       plan=[], plan_info={"name": "decisions"})
    meta = json.loads((tmp_path / "fe" / "meta.json").read_text())  # the latest plan, and every plan so far
    assert meta["plan"] == {"name": "decisions"} and meta["plans"]["reference"][0]["only"] == only
    fv.produce_dataset(tmp_path / "fe", limit=0, cache_dir=tmp_path / "cache", config=config, log=lambda _: None,
                       plan=[], plan_info={"name": "decisions", "only": "light"})
    meta = json.loads((tmp_path / "fe" / "meta.json").read_text())  # another decisions plan: both are kept
    assert meta["plans"]["decisions"] == [{"name": "decisions"}, {"name": "decisions", "only": "light"}]
    # A part the dataset holds under another plan's id is not solved or recorded twice; another mesh is.
    same_part = fv.PlannedRun("rival_33333_mu0.028", "rival", (3,) * 5, 0.028)
    finer = fv.PlannedRun("fine_33333_mu0.028", "mesh_check", (3,) * 5, 0.028, (("radial_elements", 100),))
    rows = fv.produce_dataset(tmp_path / "fe", cache_dir=tmp_path / "cache", config=config, log=lambda _: None,
                              plan=[same_part, finer], plan_info={"name": "decisions"})
    assert [r["run_id"] for r in rows] == ["const3_mu0.028", "const6_mu0.056", "fine_33333_mu0.028"]
    assert "max_punch_penetration_mm" in (tmp_path / "fe" / "runs.csv").read_text().splitlines()[0]
    with pytest.raises(ValueError, match="regular expression"):
        fv.produce_dataset(tmp_path / "fe2", config=config, only="const[")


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
    fitted_ids = " ".join(r["run_id"] for r in rows if r["kind"] == "constant")
    assert f"# Fitted runs: {fitted_ids}\n" in (tmp_path / "calibrated.yaml").read_text()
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


def test_runs_added_after_a_fit_are_its_held_out_test(tmp_path):
    rows = _synthetic_rows()
    _write_dataset(tmp_path / "fe", rows[:-4])
    calibrated = tmp_path / "calibrated.yaml"
    fv.validate(tmp_path / "fe", tmp_path / "out", do_calibrate=True, calibrated_path=calibrated, pareto_sample=10,
                max_nfev=2, n_starts=1, fit_kinds=("constant",), global_iterations=0)
    assert fv.fitted_runs_of(calibrated) == [r["run_id"] for r in rows[:-4]]
    with (tmp_path / "fe" / "runs.jsonl").open("a") as runs:  # four more constants solved since the fit
        runs.writelines(json.dumps(r) + "\n" for r in rows[-4:])
    assert fv.main_validate(["--data", str(tmp_path / "fe"), "--out", str(tmp_path / "out2"),
                             "--calibrated", str(calibrated), "--fit-kinds", "constant"]) == 0
    report = json.loads((tmp_path / "out2" / "validation.json").read_text())
    assert report["after"]["held_out"]["runs"] == 4
    held = report["after"]["held_out"]["failure_agreement"]
    assert held["fe_failed"] == sum(bool(r["failed"]) for r in rows[-4:]) and 0 <= held["agree"] <= 4
    assert "Held out of the fit (4 runs)" in (tmp_path / "out2" / "validation.md").read_text()
    assert report["calibration"]["fitted_runs"] == [r["run_id"] for r in rows[:-4]]


def test_the_observation_bias_is_fitted_on_the_fitted_runs_and_removes_a_steady_error(tmp_path, capsys):
    from sim_node.process import ProcessConfig

    rows = _synthetic_rows()  # the shipped model's own runs, then an FE that reads a steady force offset
    offset = [150.0, -2000.0, 900.0, 0.0, 3000.0]
    for r in rows:
        for k in range(1, 6):
            r[f"punch_force_N_{k}"] += offset[k - 1]
    _write_dataset(tmp_path / "fe", rows)
    calibrated = tmp_path / "calibrated.yaml"
    calibrated.write_text(f"# Fitted runs: {' '.join(r['run_id'] for r in rows[:-4])}\n"
                          f"calibration: {{bending_factor: {ProcessConfig().calibration.bending_factor}}}\n")
    out = tmp_path / "biased.yaml"
    fv.validate(tmp_path / "fe", tmp_path / "out", calibrated_config=ProcessConfig.from_yaml(calibrated),
                fitted_runs=fv.fitted_runs_of(calibrated), observation_bias_path=out, pareto_sample=10)
    biased = ProcessConfig.from_yaml(out)  # readable by the fast model, and fitted to the same runs
    intact = [r["run_id"] for r in rows[:-4] if not r["failed"]]
    assert fv.fitted_runs_of(out) == [r["run_id"] for r in rows[:-4]]
    # the bias is FE - model without one: the offset on top of the default model's own bias
    np.testing.assert_allclose(biased.observation_bias.punch_force_N,
                               np.add(ProcessConfig().observation_bias.punch_force_N, offset), atol=1e-6 * 1e5)
    np.testing.assert_allclose(biased.observation_bias.blank_infeed_mm,
                               ProcessConfig().observation_bias.blank_infeed_mm, atol=1e-9)
    report = json.loads((tmp_path / "out" / "validation.json").read_text())
    assert report["observation_bias"]["runs_used"] <= len(intact)
    held = report["after"]["held_out"]["observation_shift"]  # the four runs the fit never saw: no error left
    assert held and all(abs(v) < 0.05 for entry in held for v in entry["punch_force_N"]["error_mean_sigma"])
    assert all(v > 2 for entry in report["before"]["observation_shift"]
               for v in np.abs(entry["punch_force_N"]["error_mean_sigma"])[[1, 4]])
    assert "observation bias" in (tmp_path / "out" / "validation.md").read_text()
    capsys.readouterr()
    assert fv.main_validate(["--data", str(tmp_path / "fe"), "--out", str(tmp_path / "out3"),
                             "--observation-bias-out", str(tmp_path / "other.yaml")]) == 2
    err = capsys.readouterr().err
    assert err.count("\n") == 1 and "calibrated" in err and not (tmp_path / "other.yaml").exists()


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
                             "--fit-from", str(last_path)]) == 2
    assert "--calibrate" in capsys.readouterr().err


def test_a_profiled_fit_ignores_a_steady_observation_error_and_refits_the_same_runs(tmp_path, capsys):
    from sim_node.process import ProcessConfig

    rows = _synthetic_rows()  # the shipped model's own runs, then an FE that reads a steady force offset
    for r in rows:
        for k in range(1, 6):
            r[f"punch_force_N_{k}"] += (0.0, 4000.0, -3000.0, 2000.0, 5000.0)[k - 1]
    quick = {"max_nfev": 1, "n_starts": 1, "global_iterations": 0}
    _, plain = fv.calibrate(rows, **quick)
    _, profiled = fv.calibrate(rows, profile_observation_bias=True, **quick)
    assert profiled["cost_before"] < 1e-6 < plain["cost_before"]
    _write_dataset(tmp_path / "fe", rows)
    last = tmp_path / "last.yaml"
    last.write_text(f"# Fitted runs: {rows[3]['run_id']} {rows[7]['run_id']}\ncalibration: {{}}\n")
    out = tmp_path / "refit.yaml"
    base = ["--data", str(tmp_path / "fe"), "--out", str(tmp_path / "out")]
    assert fv.main_validate(base + ["--calibrate", "--fit-runs-of", str(last), "--profile-observation-bias",
                                    "--global-iterations", "0", "--starts", "1", "--calibrated-out", str(out)]) == 0
    assert fv.fitted_runs_of(out) == [rows[3]["run_id"], rows[7]["run_id"]]
    assert "--profile-observation-bias" in out.read_text()
    assert not ProcessConfig.from_yaml(out).observation_bias_array.any()  # the bias is fitted on its own
    report = json.loads((tmp_path / "out" / "validation.json").read_text())
    assert report["after"]["held_out"]["runs"] == len(rows) - 2
    capsys.readouterr()
    no_header = tmp_path / "plain.yaml"
    no_header.write_text("calibration: {}\n")
    for bad, message in ((["--fit-runs-of", str(last)], "--calibrate"),
                         (["--profile-observation-bias"], "--calibrate"),
                         (["--calibrate", "--fit-runs-of", str(no_header)], "Fitted runs")):
        assert fv.main_validate(base + bad) == 2
        err = capsys.readouterr().err
        assert err.count("\n") == 1 and message in err


def test_residual_weights_are_set_by_name_and_bad_ones_are_refused(tmp_path, capsys):
    rows = _synthetic_rows()
    for r in rows:  # only the punch force is off
        for k in range(1, 6):
            r[f"punch_force_N_{k}"] *= 1.1
    quick = {"max_nfev": 1, "n_starts": 1, "global_iterations": 0}
    _, plain = fv.calibrate(rows, **quick)
    _, blind = fv.calibrate(rows, weights={"punch_force_N": 0.0}, **quick)
    assert blind["cost_before"] < 1e-6 < plain["cost_before"] and blind["weights"] == {"punch_force_N": 0.0}
    assert fv.parse_weights(["ranking=3", "harmonic=0.5"]) == {"ranking": 3.0, "harmonic": 0.5}
    _write_dataset(tmp_path / "fe", rows)
    base = ["--data", str(tmp_path / "fe"), "--out", str(tmp_path / "out")]
    for bad, message in ((["--calibrate", "--weight", "force=2"], "GROUP one of"),
                         (["--calibrate", "--weight", "ranking=-1"], ">= 0"),
                         (["--calibrate", "--weight", "ranking=nan"], ">= 0"),
                         (["--weight", "ranking=2"], "--calibrate")):
        assert fv.main_validate(base + bad) == 2
        err = capsys.readouterr().err
        assert err.count("\n") == 1 and message in err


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


def test_cli_reports_bad_input_in_one_line_and_exits_2(tmp_path, capsys):
    assert fv.main_validate(["--data", str(tmp_path), "--out", str(tmp_path / "out")]) == 2
    assert "morl-fe-dataset first" in capsys.readouterr().err
    bad = tmp_path / "fe.yaml"
    bad.write_text("mesh:\n  radial_elements: -3\n")
    assert fv.main_dataset(["--out", str(tmp_path / "fe"), "--config", str(bad), "--limit", "0"]) == 2
    assert "mesh.radial_elements" in capsys.readouterr().err
    planner = tmp_path / "planner.yaml"
    planner.write_text("calibration:\n  bending_factor: lots\n")
    assert fv.main_dataset(["--out", str(tmp_path / "fe"), "--plan", "decisions", "--plan-process", str(planner),
                            "--limit", "0"]) == 2
    err = capsys.readouterr().err
    assert err.count("\n") == 1 and "--plan-process" in err and "calibration.bending_factor" in err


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
    # The model's observation bias is the model's: the FE backend reports CalculiX's values without it.
    biased = ProcessConfig.from_dict({**quiet.to_dict(), "observation_bias": {"punch_force_N": [5000.0] * 5}})
    plant = fem.FemProcess(biased, config, seed=1, cache_dir=tmp_path / "cache")
    plant.reset(1, friction=0.028)
    assert plant.step([row["actions"][0]])[0][0, 0] == pytest.approx(row["punch_force_N_1"])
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
