# Fast-model coefficients fitted to the CalculiX dataset data/fe/cax8 (FE config ff26ec0973046077) by
#   morl-fe-validate --data data/fe/cax8 --calibrate --fit-kinds constant,random --hold-out 'random0[2-3]' \
#     --global-iterations 60 --fit-from <the previous fit>
# on 40 runs (the 20 solved constants and random000-random019; random020-random038 held out), cost
# 1.993 -> 1.857. The deck of data/fe/cax8 lets the wall into the punch (docs/fem.md), so this fit
# describes that deck; the default (config/process.yaml) is fitted to data/fe/cax8_deck2.
# Report: data/fe/cax8/validation/validation.md
calibration:
  flange_resistance_factor: 0.8791014829253435
  bending_factor: 2.2600771814806384
  bending_under_tension_factor: 0.4587873379719665
  contact_support_MPa: 2151.2305733953835
  punch_arc_load_transfer_per_rad: 2.81304568175241e-06
  thickening_suppression_kN: 11.938722304219576
  stroke_offset_mm: 1.0287632440344836
  depth_factor: 0.9724517063309195
  holder_lift_factor: 0.36725129242930016
  flange_thickening_factor: 3.9845564596228966
  hinge_bending_factor: 1.7343692096820824
  flange_tilt_mm: 0.999981202535693
  flange_tilt_bhf_kN: 8.340435755421847
  flange_tilt_stroke_mm: 4.854319153444215
  holder_seating_mm: 0.0013567743759622336
  holder_lift_memory: 0.45623634936578483
  holder_lift_pressure_exponent: 0.3396435636171245
  holder_lift_suppression_kN: 1999.5557373739375
  holder_lift_suppression_exponent: 10.110761275331502
  die_bending_onset_deg: 47.02229342590407
  contact_friction_factor: 1.0
