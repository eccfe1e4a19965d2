# Fast-model coefficients fitted to the CalculiX dataset data/fe/cax8 (FE config ff26ec0973046077) by morl-fe-validate --calibrate:
# 20 runs of kinds ['constant'], cost 13.17 -> 2.538. Report: data/fe/cax8/validation/validation.md
calibration:
  flange_resistance_factor: 0.7025761100205119
  bending_factor: 3.055614625777779
  bending_under_tension_factor: 0.23575159661435102
  contact_support_MPa: 1387.8746252779617
  punch_arc_load_transfer_per_rad: 1.278406603422826
  thickening_suppression_kN: 34.972038064323385
  stroke_offset_mm: 0.04618016932779741
  depth_factor: 0.9192457966357329
  holder_lift_factor: 2.242902366947352
  flange_thickening_factor: 1.317434652615256
