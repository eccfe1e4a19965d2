# Fast-model coefficients fitted to the CalculiX dataset data/fe/cax8_deck2 (FE config 3a0f54955262f09b) by morl-fe-validate --calibrate:
# 32 runs of a given list (below), cost 0.6804 -> 0.5494. Report: data/fe/cax8_deck2/validation_thickening_friction/validation.md
# Fitted runs: const0_mu0.028 const1_mu0.028 const3_mu0.028 const2_mu0.028 const4_mu0.028 const6_mu0.028 optimum_66266_mu0.028 optimum_66056_mu0.028 optimum_60066_mu0.028 optimum_60166_mu0.028 const6_mu0.056 const5_mu0.028 const2_mu0.056 const1_mu0.056 optimum_66146_mu0.028 optimum_66026_mu0.028 optimum_66366_mu0.028 optimum_66126_mu0.056 optimum_65016_mu0.056 const3_mu0.056 const5_mu0.056 const4_mu0.056 optimum_66246_mu0.056 rival_55126_mu0.056 one_stage_56126_mu0.056 optimum_66036_mu0.056 optimum_66026_mu0.056 one_stage_56036_mu0.056 optimum_66236_mu0.056 one_stage_66046_mu0.056 rival_55026_mu0.056 rival_55236_mu0.056
# Observables matched up to a constant per stage (--profile-observation-bias)
calibration:
  flange_resistance_factor: 0.8019211998434538
  bending_factor: 2.4264217334907014
  bending_under_tension_factor: 0.6345457434374486
  contact_support_MPa: 876.0778360648995
  punch_arc_load_transfer_per_rad: 0.014497614666440395
  thickening_suppression_kN: 26.080114310553373
  stroke_offset_mm: 1.8013561514878902
  depth_factor: 0.9708941068282182
  holder_lift_factor: 0.45698657742531434
  flange_thickening_factor: 3.918204704246278
  hinge_bending_factor: 2.1744119654078724
  flange_tilt_mm: 0.999999999983512
  flange_tilt_bhf_kN: 8.380313028462
  flange_tilt_stroke_mm: 4.811227128523467
  holder_seating_mm: 0.0016931200882448318
  holder_lift_memory: 0.47348027740635773
  holder_lift_pressure_exponent: 0.8906177341686842
  holder_lift_suppression_kN: 1991.8264328290127
  holder_lift_suppression_exponent: 2.360521854627868
  die_bending_onset_deg: 47.06530827690632
  contact_friction_factor: 1.0948167006425193
  flange_thickening_memory: 0.054939157683687546
  thickening_friction_factor: 9.090881597600147
observation_bias:
  punch_force_N:
  - 0.0
  - 0.0
  - 0.0
  - 0.0
  - 0.0
  blank_infeed_mm:
  - 0.0
  - 0.0
  - 0.0
  - 0.0
  - 0.0
  bh_offset_mm:
  - 0.0
  - 0.0
  - 0.0
  - 0.0
  - 0.0
