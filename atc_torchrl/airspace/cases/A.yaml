name: A
description: two routes crossing at ~18 deg (Brittain et al. case study A)
flight_level: 250
routes:
  - {name: R0, waypoints: [[41.0144, -95.0246], [41.5919, -90.1034]]}
  - {name: R1, waypoints: [[41.5919, -95.0246], [41.0144, -90.1034]]}
