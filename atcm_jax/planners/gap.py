"""A "follow the gap" planner in twenty lines: the example of docs/planners.md.

Each step it looks only at the scan: beams whose range exceeds `clear` (or that return
nothing) are open; among the open beams it steers to the one closest to the goal's bearing,
and it slows down as the nearest return ahead comes within `slow`. No map, no memory.
Run it with ``atcm-jax evaluate --planner atcm_jax.planners.gap:PLANNER``.
"""
import jax.numpy as jnp

from ..geometry import beam_angles
from .base import Planner


def init(obs, pp, params, grid_shape):
    return jnp.zeros(())                                   # stateless


def plan(obs, state, pp, params):
    clear, slow = 1.0, 1.5                                 # metres
    alpha = beam_angles(params)                            # beam angles from the heading
    rng = jnp.where(jnp.isnan(obs.ranges), 0.0, obs.ranges)   # a dropped beam is not open
    open_ = rng > clear
    to_goal = obs.goal - obs.pose[:2]
    bearing = jnp.arctan2(to_goal[1], to_goal[0]) - obs.pose[2]
    bearing = jnp.arctan2(jnp.sin(bearing), jnp.cos(bearing))
    best = jnp.argmin(jnp.where(open_, jnp.abs(alpha - bearing), jnp.inf))
    turn = jnp.where(jnp.any(open_), alpha[best], jnp.pi)  # nothing open: turn round
    ahead = jnp.min(jnp.where(jnp.abs(alpha) < 0.35, rng, jnp.inf))
    v = params.v_max * jnp.clip((ahead - params.robot_radius) / slow, 0.0, 1.0)
    v = v * jnp.maximum(jnp.cos(turn), 0.0)
    return v, turn / params.dt, state, {"action": jnp.where(v > 0, 0, 1)}


PLANNER = Planner(name="gap", init=init, plan=plan)
