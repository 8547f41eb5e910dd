name: merge5
description: >-
  five routes: M1 and M2 merge at MP and share their last 98 nm (identical waypoints), R3 and R4 cross at
  25 deg, R5 runs north-south across the shared stretch, R3 and R4 (the LOS-count study of docs/bluesky.md)
flight_level: 250
routes:
  - {name: M1, waypoints: [[40.3, -95.0], [41.0, -93.0], [41.0, -90.836]]}
  - {name: M2, waypoints: [[41.7, -95.0], [41.0, -93.0], [41.0, -90.836]]}
  - {name: R3, waypoints: [[39.2, -95.0], [39.2, -90.5]]}
  - {name: R4, waypoints: [[38.495, -94.70], [39.905, -90.80]]}
  - {name: R5, waypoints: [[42.2, -92.0], [38.4, -92.0]]}
