name: cross
description: two 60 nm routes crossing at 90 deg at their midpoints (a small case for the learning test)
routes:
  - {name: EW, waypoints: [[41.0, -93.6648], [41.0, -92.3352]]}
  - {name: NS, waypoints: [[41.5, -93.0], [40.5, -93.0]]}
