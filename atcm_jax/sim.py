"""The simulator for any planner: scan, command limits, unicycle, contact, episode end, metrics.

One step, for one robot (``vmap`` adds the batch axis):

    scan the true world -> Observation -> planner.plan -> clip (v, omega) to the robot's
    limits -> unicycle move -> swept contact test -> success / collision / timeout -> metrics

The simulator never imports a planner: it takes one (`atcm_jax.planners.base.Planner`). The
true `World` is read only here (scan, contact, metrics), never by the planner. A finished
episode is frozen with ``jnp.where`` while the rest of the batch goes on.
"""
from __future__ import annotations

import functools

import chex
import jax
import jax.numpy as jnp

from .motion import dynamic_distance, hold_spawns, static_distance, unicycle
from .planners.base import Observation
from .scan import bind_params, map_tables, scan, tables_axis
from .world import World

__all__ = ["SimState", "Metrics", "Episode", "SimRecord", "observe", "contact_and_end",
           "init_episode", "episode_step", "rollout_planner", "rollout_planner_batch",
           "rollout_planner_batch_bound",
           "RUNNING", "SUCCESS", "COLLISION", "TIMEOUT", "OUTCOME_NAMES"]

RUNNING, SUCCESS, COLLISION, TIMEOUT = 0, 1, 2, 3
OUTCOME_NAMES = ("running", "success", "collision", "timeout")


@chex.dataclass(frozen=True)
class SimState:
    """The simulated robot of one episode.

    Attributes:
      t:            float32 ``[]``, time (s).
      step:         int32 ``[]``, steps done.
      pose:         float32 ``[3]``, (x, y, theta).
      v, omega:     float32 ``[]``, the last command applied.
      done:         bool ``[]``, the episode has ended.
      outcome:      int32 ``[]``, RUNNING / SUCCESS / COLLISION / TIMEOUT.
      steps_to_end: int32 ``[]``, steps the episode took (0 while running).
      key:          PRNG key ``[2]`` (scan noise and dropout).
      dyn_wait:     float32 ``[D]``, seconds each dynamic obstacle's appearance has been
                    held back (``Params.spawn_hold``, `motion.hold_spawns`): the episode's
                    world is ``world.delayed(dyn_wait)``.
    """

    t: chex.Array
    step: chex.Array
    pose: chex.Array
    v: chex.Array
    omega: chex.Array
    done: chex.Array
    outcome: chex.Array
    steps_to_end: chex.Array
    key: chex.Array
    dyn_wait: chex.Array


@chex.dataclass(frozen=True)
class Metrics:
    """What the episode record is computed from (ground truth; never read by the planner).

    Attributes:
      path_length:       float32 ``[]``, metres driven.
      min_clear_static:  float32 ``[]``, least distance robot disc to a static cell (m).
      min_clear_dynamic: float32 ``[]``, least distance robot disc to a dynamic obstacle (m).
      scenario_counts:   int32 ``[7]``, steps per scenario code (planners that report one).
      action_counts:     int32 ``[4]``, steps per action (planners that report one).
      wait_steps:        int32 ``[]``, steps without translation.
    """

    path_length: chex.Array
    min_clear_static: chex.Array
    min_clear_dynamic: chex.Array
    scenario_counts: chex.Array
    action_counts: chex.Array
    wait_steps: chex.Array


@chex.dataclass(frozen=True)
class Episode:
    """One episode in flight: the simulated robot, its metrics, the planner's state and the
    planner's own ground-truth figures (``quality``: `PlannerMetrics`' dict, None without)."""

    sim: SimState
    metrics: Metrics
    planner: object
    quality: object = None

    # the fields the evaluation engine asks every episode state for
    @property
    def done(self):
        return self.sim.done

    @property
    def step(self):
        return self.sim.step

    @property
    def outcome(self):
        return self.sim.outcome

    @property
    def steps_to_end(self):
        return self.sim.steps_to_end


@chex.dataclass(frozen=True)
class SimRecord:
    """One step of the trajectory (a leading ``[num_steps]`` axis in a rollout).

    Attributes:
      t:        float32 ``[]``, time at the start of the step.
      pose:     float32 ``[3]``, before the move.
      new_pose: float32 ``[3]``, after it.
      v, omega: float32 ``[]``, the command applied (after the limits).
      done:     bool ``[]``; outcome: int32 ``[]``: after the step.
      active:   bool ``[]``, the step ran.
      planner:  the planner's record of the step (its dict).
    """

    t: chex.Array
    pose: chex.Array
    new_pose: chex.Array
    v: chex.Array
    omega: chex.Array
    done: chex.Array
    outcome: chex.Array
    active: chex.Array
    planner: dict


def observe(world, sim: SimState, params, key, tables=None) -> tuple[Observation, object]:
    """The robot's observation at the start of a step, and the scan (its ``hit`` ids are
    ground truth for metrics only). `tables`: the map's `scan.map_tables`, or None."""
    s = scan(world, sim.pose, sim.t, params, key=key, tables=tables)
    obs = Observation(ranges=s.ranges, pose=sim.pose, velocity=jnp.stack([sim.v, sim.omega]),
                      goal=jnp.asarray(world.goal, jnp.float32), t=sim.t,
                      origin=jnp.asarray(world.origin, jnp.float32),
                      resolution=jnp.asarray(world.resolution, jnp.float32))
    return obs, s


def contact_and_end(world, pose, new_pose, t, step_count, params):
    """The swept contact test of the move ``pose -> new_pose`` during ``[t, t + dt]`` and the
    episode end (SPEC §1). Returns ``(d_static, d_dyn, outcome)``: the least distances of the
    swept robot centre to a static cell and to a dynamic obstacle (m), and RUNNING / SUCCESS /
    COLLISION / TIMEOUT (a contact wins over reaching the goal in the same step)."""
    origin, r = world.origin, world.resolution
    d_static = static_distance(world.occupancy, origin, r, pose[:2], new_pose[:2],
                               params.patch_cells)
    d_dyn = jnp.min(dynamic_distance(world, pose[:2], new_pose[:2], t, t + params.dt))
    R = params.robot_radius
    collided = (d_static <= R) | (d_dyn <= R)
    reached = jnp.sum((new_pose[:2] - world.goal) ** 2) <= params.goal_tol ** 2
    timeout = step_count + 1 >= params.max_steps
    outcome = jnp.where(collided, COLLISION,
                        jnp.where(reached, SUCCESS, jnp.where(timeout, TIMEOUT, RUNNING)))
    return d_static, d_dyn, outcome.astype(jnp.int32)


def _sim0(world, params, key) -> SimState:
    f32, i32 = jnp.float32, jnp.int32
    return SimState(t=jnp.zeros((), f32), step=jnp.zeros((), i32),
                    pose=jnp.asarray(world.start, f32), v=jnp.zeros((), f32),
                    omega=jnp.zeros((), f32), done=jnp.zeros((), bool),
                    outcome=jnp.asarray(RUNNING, i32), steps_to_end=jnp.zeros((), i32),
                    key=key, dyn_wait=jnp.zeros(world.dyn_mask.shape[-1], f32))


def init_episode(world, planner, pp, params, key, tables=None) -> Episode:
    """The episode before its first step: the robot at ``world.start``, the planner's state
    from the first observation (taken without noise, as a robot's start-up scan)."""
    f32, i32 = jnp.float32, jnp.int32
    sim = _sim0(world, params, key)
    obs, _ = observe(world, sim, params, None, tables)
    metrics = Metrics(path_length=jnp.zeros((), f32),
                      min_clear_static=jnp.asarray(jnp.inf, f32),
                      min_clear_dynamic=jnp.asarray(jnp.inf, f32),
                      scenario_counts=jnp.zeros(7, i32), action_counts=jnp.zeros(4, i32),
                      wait_steps=jnp.zeros((), i32))
    quality = None if planner.metrics is None else planner.metrics.init(world, params)
    return Episode(sim=sim, metrics=metrics,
                   planner=planner.init(obs, pp, params, tuple(world.occupancy.shape[-2:])),
                   quality=quality)


def episode_step(world, ep: Episode, planner, pp, params,
                 tables=None) -> tuple[Episode, SimRecord]:
    """One control step of one episode with `planner` (pure).

    Args:
      world: one unbatched `World` (the truth).
      ep: the `Episode` before the step.
      planner: a `Planner` (static: closed over, not traced).
      pp: the planner's parameters.
      params: `Params` of the simulation.
      tables: the world's `scan.map_tables` (built once per map by the rollouts), or None.
    Returns:
      ``(episode, record)``; a finished episode stays unchanged (``record.active`` False).
    """
    f32, i32 = jnp.float32, jnp.int32
    sim = ep.sim
    key, k_scan = jax.random.split(sim.key)
    dyn_wait = hold_spawns(world, sim.dyn_wait, sim.pose, sim.t, params)
    world = world.delayed(dyn_wait)     # the truth this step: appearances held back so far
    obs, s = observe(world, sim, params, k_scan, tables)
    v, omega, pstate, prec = planner.plan(obs, ep.planner, pp, params)
    quality = ep.quality
    if planner.metrics is not None:     # the planner's figures against the truth
        quality = planner.metrics.update(quality, prec, s.hit, world, sim.t, sim.step)
    # the robot's limits are the simulator's: a planner cannot exceed them
    v = jnp.clip(jnp.asarray(v, f32), 0.0, params.v_max)
    omega = jnp.clip(jnp.asarray(omega, f32), -params.omega_max, params.omega_max)
    pose = sim.pose
    new_pose = unicycle(pose, v, omega, params.dt)
    d_static, d_dyn, outcome = contact_and_end(world, pose, new_pose, sim.t, sim.step, params)
    done = outcome != RUNNING
    nsim = SimState(t=sim.t + params.dt, step=sim.step + 1, pose=new_pose, v=v, omega=omega,
                    done=done, outcome=outcome,
                    steps_to_end=jnp.where(done, sim.step + 1, 0).astype(i32), key=key,
                    dyn_wait=dyn_wait)
    R = params.robot_radius
    m = ep.metrics
    act = jnp.clip(jnp.asarray(prec.get("action", -1), i32), -1, 3)
    scen = jnp.clip(jnp.asarray(prec.get("scenario", -1), i32), -1, 6)
    nm = Metrics(
        path_length=m.path_length + jnp.sqrt(jnp.sum((new_pose[:2] - pose[:2]) ** 2)),
        min_clear_static=jnp.minimum(m.min_clear_static, d_static - R),
        min_clear_dynamic=jnp.minimum(m.min_clear_dynamic, d_dyn - R),
        scenario_counts=m.scenario_counts + (jnp.arange(7) == scen).astype(i32),
        action_counts=m.action_counts + (jnp.arange(4) == act).astype(i32),
        wait_steps=m.wait_steps + (jnp.abs(v) <= 0).astype(i32))
    active = ~sim.done
    new = Episode(sim=nsim, metrics=nm, planner=pstate, quality=quality)
    new = jax.tree_util.tree_map(lambda a, b: jnp.where(active, a, b), new, ep)
    rec = SimRecord(t=sim.t, pose=pose, new_pose=new.sim.pose, v=v, omega=omega,
                    done=new.sim.done, outcome=new.sim.outcome, active=active, planner=prec)
    return new, rec


def rollout_planner(world, planner, pp, params, key, num_steps: int = 400,
                    record: bool = True):
    """One episode with `planner` for `num_steps` steps (`lax.scan`, jitted).

    Args:
      world: one unbatched `World`.
      planner: a `Planner` (static).
      pp: the planner's parameters (traced leaves).
      params: `Params`, bound to the world's resolution first (`scan.bind_params`).
      key: PRNG key ``[2]``.
    Returns:
      ``(final Episode, trajectory)``: a `SimRecord` with a leading ``[num_steps]`` axis, or
      None with ``record=False``.
    """
    return _rollout(world, planner, pp, bind_params(world, params), key, num_steps=num_steps,
                    record=record)


@functools.partial(jax.jit, static_argnames=("planner", "num_steps", "record"))
def _rollout(world, planner, pp, params, key, num_steps, record):
    tables = map_tables(world, params)          # once per map, outside the time loop
    ep = init_episode(world, planner, pp, params, key, tables)

    def body(e, _):
        ne, rec = episode_step(world, e, planner, pp, params, tables)
        return ne, (rec if record else None)

    return jax.lax.scan(body, ep, None, length=num_steps)


def rollout_planner_batch(worlds, planner, pp, params, keys, num_steps: int = 400,
                          record: bool = False):
    """`rollout_planner` of B episodes in lockstep: worlds with a leading ``[B]`` axis (one
    resolution), keys ``[B, 2]``. Returns the final `Episode` ``[B, ...]`` and the trajectory
    ``[B, num_steps, ...]`` (``record=True``) or None."""
    return rollout_planner_batch_bound(worlds, planner, pp, bind_params(worlds, params), keys,
                          num_steps=num_steps, record=record)


@functools.partial(jax.jit, static_argnames=("planner", "num_steps", "record"))
def rollout_planner_batch_bound(worlds, planner, pp, params, keys, num_steps: int = 400,
                                record: bool = False):
    """`rollout_planner_batch` for `params` already bound to the worlds' resolution (the
    jitted function itself)."""
    axes = World.batch_axes(worlds)            # a shared grid (World.share_grid) is not copied
    tables = map_tables(worlds, params)        # once per map (one for a shared grid)
    tax = tables_axis(tables)
    ep = jax.vmap(init_episode, (axes, None, None, None, 0, tax))(worlds, planner, pp, params,
                                                                  keys, tables)
    vstep = jax.vmap(episode_step, (axes, 0, None, None, None, tax))

    def body(e, _):
        ne, rec = vstep(worlds, e, planner, pp, params, tables)
        return ne, (rec if record else None)

    final, traj = jax.lax.scan(body, ep, None, length=num_steps)
    if record:
        traj = jax.tree_util.tree_map(lambda x: jnp.swapaxes(x, 0, 1), traj)
    return final, traj
