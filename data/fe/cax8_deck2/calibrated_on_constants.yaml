# Fast-model coefficients fitted to the CalculiX dataset data/fe/cax8_deck2 (FE config 3a0f54955262f09b) by morl-fe-validate --calibrate:
# 6 runs of kinds ['constant'] (held out: none), cost 3.435 -> 0.4453. Report: data/fe/cax8_deck2/validation/validation.md
calibration:
  flange_resistance_factor: 1.1607981737410495
  bending_factor: 1.0378833740779916
  bending_under_tension_factor: 0.3486212792140678
  contact_support_MPa: 779.138370037688
  punch_arc_load_transfer_per_rad: 0.540673729072074
  thickening_suppression_kN: 57.84075783417474
  stroke_offset_mm: 2.0833388748266092e-10
  depth_factor: 0.8634814128999718
  holder_lift_factor: 0.65518957607573
  flange_thickening_factor: 2.420652475399509
  hinge_bending_factor: 1.1829804634578744
  flange_tilt_mm: 0.6941195264018272
  flange_tilt_bhf_kN: 9.686017500118297
  flange_tilt_stroke_mm: 13.839361724152972
  holder_seating_mm: 0.0009357586581223729
  holder_lift_memory: 0.24170342359773522
  holder_lift_pressure_exponent: 0.06335454162888025
  holder_lift_suppression_kN: 88.31108318079285
  holder_lift_suppression_exponent: 0.9760040703441208
  die_bending_onset_deg: 11.329529057812817
  contact_friction_factor: 1.0
