# A two-dimensional population (issue: operating space in the plane).
# Robots move north, south, east or west at speed v, or stop; the controls are the
# rates of switching *into* each behaviour, as in Milutinović & Lima's eq. (2). All
# robots start stopped in a blob west of a wall and should end stopped in a target
# region east of it. The wall, 3.75 < x < 6.25 from y = 3.75 up to the north edge, is an
# obstacle: inside it every velocity is zero, so a robot that runs into it is stuck
# there. The population must go around the wall through the gap in the south.
# The wall's edges lie on cell faces of every grid with a multiple of 8 cells per axis:
# then the robots that pile up against it sit in wall cells, where they cannot move, as
# in the Monte Carlo simulation. (On a grid that cuts the wall, the pile sits in a cell
# whose centre is outside the wall and slides along it.)
name: plane_gather
description: Five behaviours in the plane; gather a blob in a target region behind a wall.
parameters:
  v: 1.0        # speed (length/h)
domain:
  x: [0, 10]
  y: [0, 10]
horizon: 15.0
intervals: 100
epsilon: 1.0e-6
states:
  - name: north
    velocity: [0, "0 if (3.75 < x < 6.25 and 3.75 < y) else v"]
  - name: south
    velocity: [0, "0 if (3.75 < x < 6.25 and 3.75 < y) else -v"]
  - name: east
    velocity: ["0 if (3.75 < x < 6.25 and 3.75 < y) else v", 0]
  - name: west
    velocity: ["0 if (3.75 < x < 6.25 and 3.75 < y) else -v", 0]
  - name: stop
    velocity: [0, 0]
    initial: exp(-((x - 2)**2 + (y - 6)**2) / 0.5) / (0.5 * pi)     # blob at (2, 6), σ = 0.5
    weight: exp(-((x - 8)**2 + (y - 6)**2) / 1.0) / (1.0 * pi)      # target at (8, 6), σ ≈ 0.71, normalised
controls:       # u_i: rate of switching into behaviour i, from every other behaviour
  - {name: u_north, min: 0, max: 1, guess: 0.2}
  - {name: u_south, min: 0, max: 1, guess: 0.2}
  - {name: u_east, min: 0, max: 1, guess: 0.2}
  - {name: u_west, min: 0, max: 1, guess: 0.2}
  - {name: u_stop, min: 0, max: 1, guess: 0.2}
transitions:
  - {from: south, to: north, rate: u_north}
  - {from: east, to: north, rate: u_north}
  - {from: west, to: north, rate: u_north}
  - {from: stop, to: north, rate: u_north}
  - {from: north, to: south, rate: u_south}
  - {from: east, to: south, rate: u_south}
  - {from: west, to: south, rate: u_south}
  - {from: stop, to: south, rate: u_south}
  - {from: north, to: east, rate: u_east}
  - {from: south, to: east, rate: u_east}
  - {from: west, to: east, rate: u_east}
  - {from: stop, to: east, rate: u_east}
  - {from: north, to: west, rate: u_west}
  - {from: south, to: west, rate: u_west}
  - {from: east, to: west, rate: u_west}
  - {from: stop, to: west, rate: u_west}
  - {from: north, to: stop, rate: u_stop}
  - {from: south, to: stop, rate: u_stop}
  - {from: east, to: stop, rate: u_stop}
  - {from: west, to: stop, rate: u_stop}
discretization:
  cells: 64       # per axis: a 64 × 64 grid
  scheme: upwind5
  fine_factor: 2  # J_fine on 128 × 128
transcription:
  method: reduced
  presolve: ncg-warm  # Ipopt polishes the NCG optimum (5 iterations on 16 × 16) instead of restarting (139)
solver:
  ncg:
    ftol: 1.0e-9  # J^ε to about 8 digits; the default 1e-12 adds ~30 iterations that change J by < 1e-7
