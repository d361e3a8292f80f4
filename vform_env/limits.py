"""Upper limits of the env's settings: each keeps a typo from allocating gigabytes or
stalling a step (:class:`vform_env.config.EnvConfig` checks its fields against them; each
field's doc says which applies)."""

from __future__ import annotations

from vform_model.formation import MAX_ROBOTS

__all__ = [
    "MAX_COMM_DELAY",
    "MAX_DT",
    "MAX_MOVING_SLOTS",
    "MAX_NEARBY",
    "MAX_OBSTACLE_SLOTS",
    "MAX_PHYSICS_SUBSTEPS",
    "MAX_REFERENCE_HORIZON",
    "MAX_ROBOTS",
    "MAX_SECTORS",
    "MAX_STEPS",
    "MIN_DT",
]

# The reference is tabulated at every multiple of dt (3 floats x 2 tables per row), so a
# nanosecond dt would allocate terabytes; above 10 s a period is no control loop (a ms/s mix-up).
MIN_DT, MAX_DT = 1e-3, 10.0
# Each substep is a pymunk step and a row of the preallocated velocity plan.
MAX_PHYSICS_SUBSTEPS = 1000
# An evaluated episode's record keeps every step (poses, commands, rewards, solve times of
# every robot: about 2 kB a step for five robots), so 10^6 steps (28 h at dt = 0.1 s) is ~2 GB.
MAX_STEPS = 1_000_000
# Rows of the reference handed out every step (each agent's own copy: 48 (H + 1) bytes per
# robot and step, 240 MB a step at this and MAX_ROBOTS), and tabulated twice past its end.
MAX_REFERENCE_HORIZON = 1000
# Obstacle slots are buffers of (robots, slots, 2) per step and 3 floats each per observation.
MAX_OBSTACLE_SLOTS = 10_000
# Nearby slots are (robots, slots, 3) per step; no robot can see more than the others.
MAX_NEARBY = MAX_ROBOTS - 1
# v2 observations' free-range sectors: one float each, a degree apiece at most.
MAX_SECTORS = 360
# Moving-obstacle slots are (robots, slots, 5) per step.
MAX_MOVING_SLOTS = 1000
# The channel keeps every message in flight: (delay + 1, robots, 3) per robot's sends.
MAX_COMM_DELAY = 1000
