# Fast-model coefficients and observation bias fitted to the CalculiX dataset data/fe/cax8_deck2 (FE config 3a0f54955262f09b) by morl-fe-validate --observation-bias-out:
# the bias is the median FE - model over the 30 intact fitted runs. Report: data/fe/cax8_deck2/validation_observation_bias/validation.md
# Fitted runs: const0_mu0.028 const1_mu0.028 const3_mu0.028 const2_mu0.028 const4_mu0.028 const6_mu0.028 optimum_66266_mu0.028 optimum_66056_mu0.028 optimum_60066_mu0.028 optimum_60166_mu0.028 const6_mu0.056 const5_mu0.028 const2_mu0.056 const1_mu0.056 optimum_66146_mu0.028 optimum_66026_mu0.028 optimum_66366_mu0.028 optimum_66126_mu0.056 optimum_65016_mu0.056 const3_mu0.056 const5_mu0.056 const4_mu0.056 optimum_66246_mu0.056 rival_55126_mu0.056 one_stage_56126_mu0.056 optimum_66036_mu0.056 optimum_66026_mu0.056 one_stage_56036_mu0.056 optimum_66236_mu0.056 one_stage_66046_mu0.056 rival_55026_mu0.056 rival_55236_mu0.056
calibration: {flange_resistance_factor: 0.8010240610588383, bending_factor: 2.4303978346298973,
  bending_under_tension_factor: 0.6345036666392307, contact_support_MPa: 858.910361316659,
  punch_arc_load_transfer_per_rad: 0.02265211072781341, thickening_suppression_kN: 18.643055479467407,
  stroke_offset_mm: 1.7625620990306516, depth_factor: 0.9679281137613596, holder_lift_factor: 0.3512998206208397,
  flange_thickening_factor: 3.9766128332116377, hinge_bending_factor: 2.1305021037446483,
  flange_tilt_mm: 0.9999999999261873, flange_tilt_bhf_kN: 8.365777144438194, flange_tilt_stroke_mm: 4.889344542583659,
  holder_seating_mm: 0.0017313136569095707, holder_lift_memory: 0.41499236968170006,
  holder_lift_pressure_exponent: 0.7411105934969869, holder_lift_suppression_kN: 1972.131856855568,
  holder_lift_suppression_exponent: 5.836478749171638, die_bending_onset_deg: 40.48742965786058,
  contact_friction_factor: 1.1233637370196985, flange_thickening_memory: 0.0, thickening_friction_factor: 0.0}
observation_bias:
  punch_force_N: [-2028.84, 7209.86, -9092.41, -6677.48, -5078.84]
  blank_infeed_mm: [0.00972251, 0.0148203, 0.274862, -0.0906683, -0.114093]
  bh_offset_mm: [0.00056235, -0.00175868, 0.00152149, -0.0251946, 0.0128284]
