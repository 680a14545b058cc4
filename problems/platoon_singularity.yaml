# Singularity stress case (issue 9). Five holonomic vehicles start on one line (all y = 0), so the
# y-row of the variance Jacobian is zero: the variance task is singular. The barycenter moves
# along the line towards an obstacle just off it, whose avoidance direction opposes that motion.
# When avoidance nudges the vehicles off the line, the variance task asks for a y-spread through
# a nearly singular Jacobian: an undamped pseudo-inverse answers with huge velocities, damped
# least squares and numerical filtering stay bounded. The combinations under `compare` are run
# besides the scenario's own and tabulated in summary.md.
name: platoon_singularity
description: Vehicles on one line, an obstacle opposing the barycenter motion; classic vs singularity-robust, with and without damping.
duration: 24.0
dt: 0.02
vehicles:
  kind: holonomic
  positions: [[-4, 0], [-3, 0], [-2, 0], [-1, 0], [0, 0]]
  radius: 0.1
  max_speed: 2.0
obstacles:
  - {center: [5, 0.3], radius: 1.0}
tasks:
  - kind: obstacle_avoidance
    gain: 2.0
    threshold: 1.0
  - kind: vehicle_avoidance
    gain: 2.0
    threshold: 0.4
  - kind: barycenter
    gain: 1.0
    path:
      interpolation: linear
      waypoints:
        - {t: 0, position: [-2, 0]}
        - {t: 20, position: [10, 0]}
  - kind: variance
    gain: 1.0
    schedule:
      waypoints:
        - {t: 0, value: [2.0, 0.5]}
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
