# Algorithmic-singularity stress case (issue 9). Four holonomic vehicles in a non-collinear diamond
# (so the variance/shape tasks play no part: there is none) drive their barycenter straight into a
# row of circular obstacles, one ahead of each vehicle. Each task is full rank on its own, but obstacle
# avoidance (priority 1) blocks every vehicle in the direction the barycenter (priority 2) wants to
# go: J2 N1 loses rank although J1 and J2 do not. The classic (Nakamura) form inverts J2 N1 and
# blows up; the singularity-robust form only inverts J2 and stays bounded.
name: platoon_conflict
description: A non-collinear platoon pushed into a wall of obstacles; classic vs singularity-robust, with and without damping.
duration: 20.0
dt: 0.02
vehicles:
  kind: holonomic
  positions: [[-3, -2.25], [-2, -0.75], [-2, 0.75], [-3, 2.25]]
  radius: 0.1
  max_speed: 2.0
obstacles:
  - {center: [4, -2.25], radius: 0.6}
  - {center: [4, -0.75], radius: 0.6}
  - {center: [4, 0.75], radius: 0.6}
  - {center: [4, 2.25], radius: 0.6}
tasks:
  - kind: obstacle_avoidance
    gain: 2.0
    threshold: 0.8
    width: 1.0
  - kind: vehicle_avoidance
    gain: 2.0
    threshold: 0.4
  - kind: barycenter
    gain: 1.0
    path:
      interpolation: linear
      waypoints:
        - {t: 0, position: [-2.5, 0]}
        - {t: 16, position: [10, 0]}
combination:
  form: singularity_robust
  method: filtered
  damping: 0.1
  threshold: 0.1
compare:
  - {form: nakamura, method: pinv}
  - {form: singularity_robust, method: pinv}
  - {form: nakamura, method: filtered}
  - {form: nakamura, method: dls, damping: 0.1}
  - {form: singularity_robust, method: dls, damping: 0.1}
tracking:
  controller: proportional
  gain: 2.0
