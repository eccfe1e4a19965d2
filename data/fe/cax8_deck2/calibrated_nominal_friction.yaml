# Fast-model coefficients fitted to the CalculiX dataset data/fe/cax8_deck2 (FE config 3a0f54955262f09b) by morl-fe-validate --calibrate
#   --fit-kinds constant,optimum,rival,one_stage --fit-from data/fe/cax8_deck2/calibrated_constants_optima.yaml --global-iterations 40:
# 32 runs of kinds ['constant', 'optimum', 'rival', 'one_stage'] (held out: none), cost 0.9655 -> 0.8965. Report: data/fe/cax8_deck2/validation_nominal_friction/validation.md
# Fitted runs: const0_mu0.028 const1_mu0.028 const3_mu0.028 const2_mu0.028 const4_mu0.028 const6_mu0.028 optimum_66266_mu0.028 optimum_66056_mu0.028 optimum_60066_mu0.028 optimum_60166_mu0.028 const6_mu0.056 const5_mu0.028 const2_mu0.056 const1_mu0.056 optimum_66146_mu0.028 optimum_66026_mu0.028 optimum_66366_mu0.028 optimum_66126_mu0.056 optimum_65016_mu0.056 const3_mu0.056 const5_mu0.056 const4_mu0.056 optimum_66246_mu0.056 rival_55126_mu0.056 one_stage_56126_mu0.056 optimum_66036_mu0.056 optimum_66026_mu0.056 one_stage_56036_mu0.056 optimum_66236_mu0.056 one_stage_66046_mu0.056 rival_55026_mu0.056 rival_55236_mu0.056
calibration:
  flange_resistance_factor: 0.8074239530395605
  bending_factor: 2.4420435388108954
  bending_under_tension_factor: 0.634667991091925
  contact_support_MPa: 819.8784764142382
  punch_arc_load_transfer_per_rad: 0.03343200665812345
  thickening_suppression_kN: 15.323118735181627
  stroke_offset_mm: 1.4752027443042695
  depth_factor: 0.9626503849539898
  holder_lift_factor: 0.3323399158396302
  flange_thickening_factor: 3.9991603857968507
  hinge_bending_factor: 1.9101416334420023
  flange_tilt_mm: 0.9999999999997499
  flange_tilt_bhf_kN: 8.397123101385175
  flange_tilt_stroke_mm: 4.910585187505371
  holder_seating_mm: 0.0013431243717829538
  holder_lift_memory: 0.3269531958533276
  holder_lift_pressure_exponent: 0.3370382431210256
  holder_lift_suppression_kN: 1967.1734801299133
  holder_lift_suppression_exponent: 8.197673500989511
  die_bending_onset_deg: 37.19967480768016
  contact_friction_factor: 1.0
