# The simulated press with the hand-fit coefficients: `calibration` fitted by hand to the reference
# magnitudes (docs/simulator.md), not to the CalculiX reference, and no observation bias (the default's
# belongs to the CalculiX fit). Every other section is the default's (config/process.yaml). Use it with
# --process-config / process_config_path to compare the two models.
observation_bias: {punch_force_N: [0.0, 0.0, 0.0, 0.0, 0.0], blank_infeed_mm: [0.0, 0.0, 0.0, 0.0, 0.0],
  bh_offset_mm: [0.0, 0.0, 0.0, 0.0, 0.0]}
calibration: {flange_resistance_factor: 1.1, bending_factor: 1.0, bending_under_tension_factor: 0.388,
  contact_support_MPa: 800.0, punch_arc_load_transfer_per_rad: 0.35, thickening_suppression_kN: 50.0,
  stroke_offset_mm: 0.0, depth_factor: 0.89, holder_lift_factor: 1.0, flange_thickening_factor: 1.0,
  hinge_bending_factor: 0.0, flange_tilt_mm: 0.0, flange_tilt_bhf_kN: 20.0,
  flange_tilt_stroke_mm: 2.0, holder_seating_mm: 0.0, holder_lift_memory: 0.0,
  holder_lift_pressure_exponent: 0.0,
  holder_lift_suppression_kN: 50.0,
  holder_lift_suppression_exponent: 1.0, die_bending_onset_deg: 0.0, contact_friction_factor: 1.0}
