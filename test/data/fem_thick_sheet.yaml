fem:
  geometry: {sheet_thickness_mm: 2.5}
