# Default process configuration of the simulated press (sim_node.process.ProcessConfig.from_yaml).
# Sections mirror the dataclasses; every key is optional (defaults as here), unknown keys are errors.
# Values of the reference process (docs/process.md) except `calibration` and `observation_bias` (the reduced model's empirical
# coefficients, fitted to the CalculiX reference: data/fe/cax8_deck2/calibrated.yaml to 6 digits, see
# docs/fem.md; config/process_handfit.yaml keeps the hand fit) and `numerics` (discretisation).
# Units: mm, kN for BHF, N for forces, MPa for stresses.
geometry: {blank_radius_mm: 40.0, sheet_thickness_mm: 2.5, punch_radius_mm: 20.0,
  punch_edge_radius_mm: 6.0, die_opening_radius_mm: 22.5, die_edge_radius_mm: 6.0}

material: {yield_stress_MPa: 410.0, hardening_MPa: 480.0, hardening_exponent: 0.45}

schedule:
  bhf_levels_kN: [20.0, 40.0, 60.0, 80.0, 100.0, 120.0, 140.0]
  prestage_bhf_kN: 10.0
  stroke_mm: [2.0, 7.0, 13.0, 19.0, 25.0]

friction: {alpha: 3.0, beta: 15.0, scale: 0.14, step: 0.014, n_levels: 10}

noise: {punch_force_fraction: 0.005, blank_infeed_fraction: 0.005, bh_offset_fraction: 0.0025}

reward: {draw_in_best_mm: 9.09, draw_in_worst_mm: 10.74, thickness_worst_mm: 1.85,
  thickness_best_mm: 2.13, scale: 10.0}

# A part fails (zero reward) when its wall thins below (1 - max_thinning) x the sheet or its punch force
# exceeds the cup's tearing load (176.5 kN, from the geometry and the flow curve); the FE backend too.
failure: {max_thinning: 0.35}

observation_ranges:
  punch_force_N: [0.0, 141450.0]
  blank_infeed_mm: [0.0, 3.7]
  bh_offset_mm: [0.0, 0.25]
  bhf_applied_kN: [0.0, 140.0]

# The model's known observation error against the plant, per stage 1-5, added to what it reports
# (observation only: the part, its failure and its rewards do not see it): the one fitted to CalculiX
# with the coefficients below (data/fe/cax8_deck2/calibrated_observation_bias.yaml, docs/fem.md).
observation_bias: {punch_force_N: [-2028.84, 7209.86, -9092.41, -6677.48, -5078.84], blank_infeed_mm:
  [0.00972251, 0.0148203, 0.274862, -0.0906683, -0.114093], bh_offset_mm: [0.00056235, -0.00175868,
  0.00152149, -0.0251946, 0.0128284]}

calibration: {flange_resistance_factor: 0.801024, bending_factor: 2.4304, bending_under_tension_factor:
  0.634504, contact_support_MPa: 858.91, punch_arc_load_transfer_per_rad: 0.0226521,
  thickening_suppression_kN: 18.6431, stroke_offset_mm: 1.76256, depth_factor: 0.967928, holder_lift_factor:
  0.3513, flange_thickening_factor: 3.97661, hinge_bending_factor: 2.1305, flange_tilt_mm: 1.0,
  flange_tilt_bhf_kN: 8.36578, flange_tilt_stroke_mm: 4.88934, holder_seating_mm: 0.00173131,
  holder_lift_memory: 0.414992, holder_lift_pressure_exponent: 0.741111, holder_lift_suppression_kN: 1972.13,
  holder_lift_suppression_exponent: 5.83648, die_bending_onset_deg: 40.4874, contact_friction_factor: 1.12336}

numerics: {substep_mm: 0.5, punch_radius_elements: 16, wall_elements: 5}
