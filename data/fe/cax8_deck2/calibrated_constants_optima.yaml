# Fast-model coefficients fitted to the CalculiX dataset data/fe/cax8_deck2 (FE config 3a0f54955262f09b) by morl-fe-validate --calibrate
#   --fit-kinds constant,optimum --fit-from data/fe/cax8_deck2/calibrated_13_runs.yaml --global-iterations 40:
# 23 runs of kinds ['constant', 'optimum'] (held out: none), cost 3.38 -> 0.77. Report: data/fe/cax8_deck2/validation_constants_optima/validation.md
# Fitted runs: const0_mu0.028 const1_mu0.028 const3_mu0.028 const2_mu0.028 const4_mu0.028 const6_mu0.028 optimum_66266_mu0.028 optimum_66056_mu0.028 optimum_60066_mu0.028 optimum_60166_mu0.028 const6_mu0.056 const5_mu0.028 const2_mu0.056 const1_mu0.056 optimum_66146_mu0.028 optimum_66026_mu0.028 optimum_66366_mu0.028 optimum_66126_mu0.056 optimum_65016_mu0.056 const3_mu0.056 const5_mu0.056 const4_mu0.056 optimum_66246_mu0.056
calibration:
  flange_resistance_factor: 0.8103955683454415
  bending_factor: 2.4442241724307454
  bending_under_tension_factor: 0.6326941406540749
  contact_support_MPa: 859.3847255653505
  punch_arc_load_transfer_per_rad: 0.025874634425799417
  thickening_suppression_kN: 14.872614937090214
  stroke_offset_mm: 1.401294634511051
  depth_factor: 0.9628976646674956
  holder_lift_factor: 0.3383404304748449
  flange_thickening_factor: 3.9999581017900243
  hinge_bending_factor: 1.8767965677674623
  flange_tilt_mm: 0.9999999999999999
  flange_tilt_bhf_kN: 8.368096436416371
  flange_tilt_stroke_mm: 4.8527759324985515
  holder_seating_mm: 0.0013575940085284563
  holder_lift_memory: 0.3604428798390889
  holder_lift_pressure_exponent: 0.3740451889138489
  holder_lift_suppression_kN: 1967.8591655259017
  holder_lift_suppression_exponent: 8.195026548306695
  die_bending_onset_deg: 36.08813130763543
  contact_friction_factor: 1.0
