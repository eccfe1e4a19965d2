# Fast-model coefficients fitted to the CalculiX dataset data/fe/cax8_deck2 (FE config 3a0f54955262f09b) by morl-fe-validate --calibrate
#   --fit-kinds constant,optimum --fit-from data/fe/cax8/calibrated.yaml:
# 13 runs of kinds ['constant', 'optimum'] (held out: none), cost 2.32 -> 0.7618. Report: data/fe/cax8_deck2/validation_13_runs/validation.md
# Fitted runs: const0_mu0.028 const1_mu0.028 const3_mu0.028 const2_mu0.028 const4_mu0.028 const6_mu0.028 optimum_66266_mu0.028 optimum_66056_mu0.028 optimum_60066_mu0.028 optimum_60166_mu0.028 const6_mu0.056 const5_mu0.028 const2_mu0.056
calibration:
  flange_resistance_factor: 0.7602657703889916
  bending_factor: 2.5088602824936266
  bending_under_tension_factor: 0.49046356120939677
  contact_support_MPa: 1883.7232118358766
  punch_arc_load_transfer_per_rad: 0.00033673796828223416
  thickening_suppression_kN: 15.232734530545349
  stroke_offset_mm: 1.2131634443025974
  depth_factor: 0.9550457826449626
  holder_lift_factor: 0.3664422116835411
  flange_thickening_factor: 3.9933704465616184
  hinge_bending_factor: 1.8741896628328976
  flange_tilt_mm: 0.999999463912273
  flange_tilt_bhf_kN: 8.292393941841532
  flange_tilt_stroke_mm: 4.740265330525467
  holder_seating_mm: 0.0014115925048733455
  holder_lift_memory: 0.3533633150918313
  holder_lift_pressure_exponent: 0.34139965265897604
  holder_lift_suppression_kN: 1999.5795896241495
  holder_lift_suppression_exponent: 9.524348429062446
  die_bending_onset_deg: 44.55967909655506
  contact_friction_factor: 1.0
