"""Size limits of the inputs: a spec, a scenario, a controls CSV, a result directory, the command line.

Every size that an input chooses is checked against one of these before anything of that size is
allocated or run, so that a few bytes of input can neither ask for gigabytes nor run for days; a
value beyond a limit is bad input (a :class:`popocp.errors.SpecError`, exit code 2). The limits are
far above every shipped problem (the paper's problem: 100 intervals, 3 states, 128 cells, 2048
fine cells, 800 RK4 steps per sweep on the fine grid).
"""

from __future__ import annotations

MAX_INPUT_BYTES = 1_000_000
"""Largest spec or platoon scenario file, in bytes."""

MAX_CSV_BYTES = 10_000_000
"""Largest controls CSV, in bytes (``initial_guess.controls_csv``, ``--guess``, ``--controls``, ``controls.csv``)."""

MAX_RESULT_FILE_BYTES = 100_000_000
"""Largest ``summary.json`` or ``spec.yaml`` read from a result directory, and largest uncompressed
array of its ``density.npz``, in bytes."""

MAX_NESTING = 16
"""Deepest nesting of mappings and lists in a YAML input or a ``--set`` key or value (a spec needs 4)."""

MAX_INTERVALS = 10_000
"""Most control intervals K (``intervals``)."""

MAX_STATES = 100
"""Most discrete states N (``states``)."""

MAX_CONTROLS = 100
"""Most controls C (``controls``, each zone of a control with ``zones`` counted as a control)."""

MAX_TRANSITIONS = 10_000
"""Most transitions (``transitions``, one per zone of the control of its rate)."""

MAX_PROFILES = 100
"""Most distinct rate profiles (a zone's indicator times a transition's ``where``) of one spec."""

MAX_SWITCHING_VALUES = 10_000_000
"""Most numbers of the switching matrices, controls × profiles × states² (80 MB at the limit)."""

MAX_DIFFUSION_BAND = 257
"""Widest band, in cells, of the exact half-step diffusion along one axis (:mod:`popocp.discretize.diffusion`):
about 18 spreads ``sqrt(2 D h/2)`` of the noise over one RK4 step, unless the axis has fewer cells (then the
exponential is dense). Its cost grows like cells × band² per squaring; more steps per interval narrow it."""

MAX_DIFFUSION_NUMBER = 1e6
"""Largest ``D (h/2) / Δx²`` of the half-step diffusion: beyond it scaling and squaring loses digits
(about ``8 × this × 1e-16`` of relative error)."""

MAX_CONTROL_VALUES = 10_000
"""Most unknowns K·C of the optimisation (the reduced Hessian is a dense (K·C)² matrix: 800 MB at the limit)."""

MAX_CELLS = 1_000_000
"""Most cells of any grid, per axis and in all (``discretization.cells``, the fine grid of
``discretization.fine_factor``, ``check --cells``, ``convergence --cells``)."""

MAX_STATE_VALUES = 100_000_000
"""Most numbers of one stored trajectory: (K + 1)·N·M on the spec's grid and on the fine grid
(800 MB at the limit), (K·n + 1)·N·M for the checker, which keeps every RK4 step."""

MAX_RK4_STEPS = 1_000_000
"""Most RK4 steps K·n of one sweep over the horizon, n the steps per interval
(``transcription.steps_per_interval``, or chosen from the speeds, cells and rates)."""

MAX_STARTS = 100
"""Most starts of a solve: 1 + ``multistart.random`` + the number of ``multistart.shifts``."""

MAX_ROBOTS = 10_000_000
"""Most robots of one process: of one chunk of ``popocp simulate`` (its robots are split into chunks of at most
:data:`popocp.analysis.agents.CHUNK_ROBOTS`), of a closed-loop replica, of a sweep's cases (about 300 MB at the
limit)."""

MAX_SPLIT_ROBOTS = 1_000_000_000
"""Most robots of ``popocp simulate --robots`` in all, split into chunks that return statistics, not robots
(each worker holds one chunk at a time); with position-dependent velocities or diffusion also bounded by
:data:`MAX_ROBOT_STEPS`. 10⁹ robots of the paper's problem are a few hours of one core."""

MAX_HISTOGRAM_BINS = 1_000_000
"""Most bins of a snapshot histogram of ``popocp.simulate`` (``bins``, or ``bins_x × bins_y`` in the plane), as many
as the cells of a grid (:data:`MAX_CELLS`), so that the default, the spec's grid, always fits. Every state's
counts, histogram and bin-averaged PDE density are kept at the five snapshots: some 360 MB for 3 states at the
limit."""

MAX_CHUNKS = 100_000
"""Most chunks of one ``popocp simulate`` run (tasks of the executor)."""

MAX_ROBOT_STEPS = 10_000_000_000
"""Most robot-steps of ``popocp simulate`` with position-dependent velocities or diffusion: robots × K·⌈ΔT/dt⌉, where
K·⌈ΔT/dt⌉ is also at most :data:`MAX_RK4_STEPS`."""

MAX_ROBOT_REPLICAS = 100_000_000
"""Most robots × replicas of one closed-loop study (``popocp closed-loop --robots N --replicas R``): each
robot of each replica is simulated once per policy, so 10⁸ is minutes to hours, never days."""

MAX_COORDINATE = 1e9
"""Largest |end| of ``domain.x`` and ``domain.y``."""

MIN_RELATIVE_LENGTH = 1e-9
"""Smallest length of a domain axis relative to its largest |end| (so that a million cells have distinct edges)."""

MAX_MAGNITUDE = 1e100
"""Largest |value| of a density, weight or velocity, sampled on the domain and on every grid (cell averages,
functional weights, face velocities), so that sums and products of them stay finite."""

MAX_PLATOON_STEPS = 1_000_000
"""Most time steps ``duration / dt`` of a platoon scenario."""

MAX_VEHICLES = 1_000
"""Most vehicles of a platoon scenario (``vehicles.positions``)."""

MAX_AVOIDANCE_JACOBIAN = 25_000_000
"""Most numbers of the dense Jacobian of a platoon's ``vehicle_avoidance`` task: pairs × 2·vehicles, i.e.
n(n − 1)/2 × 2n for n vehicles, so at most 292 vehicles (200 MB of float64 per step) avoid each other."""

MAX_FRAMES = 1_000
"""Most frames of a platoon scenario's animation (``frames``)."""

MAX_ANIMATION_FRAMES = 501
"""Most frames of a result's animation (``popocp solve --animation``, ``Result.animate``): one per interval
boundary, so at most 500 intervals. The GIF's frames are kept in memory until it is written, some 2 MB each."""
