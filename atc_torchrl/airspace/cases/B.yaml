name: B
description: two opposite east-west routes, both crossed at ~90 deg by a north-south route (Brittain et al. case study B)
flight_level: 250
routes:
  - {name: R0, waypoints: [[41.0144, -92.5640], [41.0144, -95.0246]]}
  - {name: R1, waypoints: [[41.5920, -95.0246], [41.5920, -92.5640]]}
  - {name: R2, waypoints: [[42.2628, -93.79429], [40.3548, -93.79429]]}
