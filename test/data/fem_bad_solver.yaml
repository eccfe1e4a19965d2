fem:
  solver: {executable: ccx-not-installed-here}
