# The FE reference's settings (docs/decisions/fem.md, F1; evidence in docs/fem.md):
# quadratic CAX8 blank (no locking), softer contact and half the increment for the tilting flange.
fem:
  mesh:
    blank_element_type: CAX8
    radial_elements: 40
    thickness_elements: 3
  solver:
    contact_stiffness_N_per_mm3: 50000.0
    max_increment_mm: 0.06
