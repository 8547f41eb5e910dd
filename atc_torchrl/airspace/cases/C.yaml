name: C
description: three routes with three pairwise crossings (Brittain et al. case study C)
flight_level: 250
routes:
  - {name: R0, waypoints: [[40.5144, -95.0246], [42.5919, -90.1034]]}
  - {name: R1, waypoints: [[41.5919, -95.0246], [41.0144, -90.1034]]}
  - {name: R2, waypoints: [[40.0, -90.5], [43.0, -91.8]]}
