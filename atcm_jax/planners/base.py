"""The planner protocol: what a planner sees, and the three things it provides.

A planner is a pure function of what a real robot has, never of the true world:

    state  = init(obs, planner_params, params, grid_shape)
    v, omega, state, record = plan(obs, state, planner_params, params)

* `obs` is an `Observation`: this step's laser scan, the robot's pose and last command
  (odometry), the goal, the time, and the frame of the map grid (origin, resolution); `init`
  also gets the grid's shape ``(H, W)`` (static), for maps the planner builds on that grid.
* `state` is the planner's own pytree (maps it builds, paths, memories), fixed in shape.
* `record` is a dict of arrays of fixed shapes (the trajectory keeps one per step); the keys
  ``action`` (0..3: continue / wait / morphin / blocked, as ATCM counts them) and
  ``scenario`` (0..6) are counted into the episode record when present.
* `planner_params` is the planner's parameter pytree (numeric leaves traced, so `vmap` can
  sweep them); ``params`` the simulation's `Params` (robot radius, limits, dt, scanner).

A planner may also bring `PlannerMetrics`: figures that need the ground truth beside its record
(ATCM's perception quality), accumulated by the simulator, which alone holds the truth:

    acc = metrics.init(world, params)
    acc = metrics.update(acc, record, hit, world, t, step)    # hit: the scan's hit ids

The simulator (`atcm_jax.sim`) clips the command to the robot's limits, moves the robot, tests
contact and ends the episode; the planner never does any of that.
"""
from __future__ import annotations

from typing import Any, Callable, NamedTuple

import chex

__all__ = ["Observation", "Planner", "PlannerMetrics"]


@chex.dataclass(frozen=True)
class Observation:
    """What the robot knows at the start of a control step (leading ``[B]`` under vmap).

    Attributes:
      ranges:     float32 ``[n_beams]``, the scan (+inf: no return within range; NaN: dropped).
      pose:       float32 ``[3]``, (x, y, theta), from localisation.
      velocity:   float32 ``[2]``, the last command (v, omega), from odometry.
      goal:       float32 ``[2]``, the global goal.
      t:          float32 ``[]``, time (s).
      origin:     float32 ``[2]``, world position of the centre of map cell (0, 0).
      resolution: float32 ``[]``, metres per map cell.
    """

    ranges: chex.Array
    pose: chex.Array
    velocity: chex.Array
    goal: chex.Array
    t: chex.Array
    origin: chex.Array
    resolution: chex.Array


class PlannerMetrics(NamedTuple):
    """Figures of a planner scored against ground truth (module docstring): ``init(world,
    params) -> acc`` and ``update(acc, record, hit, world, t, step) -> acc``, `acc` a dict
    of fixed-shape arrays (the episode's `sim.Episode.quality`)."""

    init: Callable[..., Any]
    update: Callable[..., Any]


class Planner(NamedTuple):
    """A planner: its name, its default parameters and its two functions (module docstring),
    and optionally its ground-truth figures (`PlannerMetrics`).

    `params` must be a hashable pytree whose static parts are aux data (as `Params` and
    `DWAParams` are), or None.
    """

    name: str
    init: Callable[..., Any]
    plan: Callable[..., Any]
    params: Any = None
    metrics: Any = None
