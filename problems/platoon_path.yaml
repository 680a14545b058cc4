# A platoon of 6 unicycles (Antonelli & Chiaverini 2006, issue 9): the barycenter follows a path,
# the platoon shrinks its spread across the path to pass through the 1.4 m gap between two
# obstacles, then expands again. Stage 1 integrates the reference positions from the task
# references alone; each unicycle tracks its own reference with a look-ahead-point controller.
name: platoon_path
description: Six unicycles move their barycenter along a path, shrink to pass between two obstacles, then expand.
duration: 40.0
dt: 0.02
vehicles:
  kind: unicycle
  count: 6
  positions: [[-1, -1], [0, -1], [1, -1], [-1, 1], [0, 1], [1, 1]]
  headings: [0, 0, 0, 0, 0, 0]
  radius: 0.1          # body radius: contacts are counted below 2 radii between vehicles
  max_speed: 1.2       # m/s
  max_turn_rate: 2.5   # rad/s
obstacles:
  - {center: [12, 1.9], radius: 1.2}
  - {center: [12, -1.9], radius: 1.2}
tasks:                 # priority: avoidance (1) > barycenter (2) > shape (3), the default
  - kind: obstacle_avoidance
    gain: 2.0
    threshold: 0.8     # active within 0.8 m of an obstacle's boundary
  - kind: vehicle_avoidance
    gain: 2.0
    threshold: 0.5     # active when two vehicles are closer than 0.5 m
  - kind: barycenter
    gain: 1.0
    path:
      interpolation: smooth
      waypoints:
        - {t: 0, position: [0, 0]}
        - {t: 8, position: [4, 0]}
        - {t: 28, position: [16, 0]}
        - {t: 36, position: [20, 3]}
  - kind: variance
    gain: 1.0
    schedule:          # per axis [x, y]: shrink across the path before the gap, expand after it
      interpolation: smooth
      waypoints:
        - {t: 0, value: [0.667, 1.0]}
        - {t: 10, value: [0.667, 0.08]}
        - {t: 26, value: [0.667, 0.08]}
        - {t: 34, value: [1.0, 1.0]}
combination:
  form: singularity_robust
  method: filtered
  damping: 0.1
  threshold: 0.05
compare:               # the margin falls below the avoidance threshold, so the forms differ
  - {form: nakamura}
  - {form: null_space}
  - {method: dls}
tracking:
  controller: lookahead
  gain: 1.5
  lookahead: 0.2
snapshots: [0, 10, 20, 28, 40]
