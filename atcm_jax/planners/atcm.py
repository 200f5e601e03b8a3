"""ATCM as a `Planner`: the paper's system on what the robot observes, run by `atcm_jax.sim`.

Each step, from the `Observation` only (the scan, the pose, the last command, the goal, the
map's frame; never the true world):

    perception (`step.perceive_scan`: clusters §3, classification §4, motion §5, window map
    §1, rolling window §8, collision prediction §6) -> decisions (`step.decide`: Morphin §7,
    command, safety layer, livelock rules, recovery) -> (v, omega)

These are the functions `step.step` runs, so the planner decides exactly as the built-in step
does; the simulator then moves the robot, tests contact and ends the episode
(`tests/test_sim.py` checks that both give the same episodes). `step.step` stays as ATCM's
fused path (``planner="atcm"``: one `State`, its perception counts); this planner is the same
system behind the planner protocol (``planner=PLANNER``, or
``--planner atcm_jax.planners.atcm:PLANNER``), with its perception-quality figures computed
by `METRICS` from its record and the simulator's ground truth.

The planner's parameters are the simulation's `Params` (``pp`` is None).
"""
from __future__ import annotations

import dataclasses
from typing import Any

import jax
import jax.numpy as jnp

from .. import classification as cls
from ..motion import unicycle
from ..perception_quality import perception_quality
from ..prediction import CONTINUE, MORPHIN
from ..step import decide, perceive_scan, turn_update
from ..evasion import ghosts_init, ghosts_on
from ..memory import memory_init
from ..tracker import tracks_init
from ..window import map_offset_at, window_frame
from .base import Planner, PlannerMetrics

__all__ = ["ATCMState", "init", "plan", "PLANNER", "METRICS"]


@dataclasses.dataclass(frozen=True)
class ATCMState:
    """The ATCM planner's state of one episode (a leading ``[B]`` under vmap); the fields of
    `step.State` that are the robot's own, under the same names.

    Attributes:
      step:            int32 ``[]``, steps planned.
      perceived:       bool ``[H_m, W_m]``, the window map (`step.State.perceived`).
      map_offset:      int32 ``[2]``, its offset in the world grid.
      window_center, sub_target: float32 ``[2]``.
      n_windows:       int32 ``[]``, windows built.
      history:         `classification.History`, the ring buffer of past scans' clusters.
      last_action, last_scenario: int32 ``[]``.
      turn_dir, turn_acc: float32 ``[]``; turn_xy: float32 ``[2]`` (turn commitment).
      best_goal:       float32 ``[]``; progress_step, recover_left: int32 ``[]``;
      recover_heading: float32 ``[]`` (progress monitor and recovery).
      evade_left:      int32 ``[]``; evade_heading: float32 ``[]`` (the evasion hold).
      escape_left:     int32 ``[]`` (the escape hold).
      tracks:          `tracker.Tracks` or None.
      memory:          `memory.Memory` (``Params.subtarget = 'memory'``) or None.
      ghosts:          `evasion.Ghosts` (`evasion.ghosts_on`) or None.
      grid_shape:      the map grid's ``(H, W)`` (static: pytree aux data).
    """

    step: Any
    perceived: Any
    map_offset: Any
    window_center: Any
    sub_target: Any
    n_windows: Any
    history: Any
    last_action: Any
    last_scenario: Any
    turn_dir: Any
    turn_acc: Any
    turn_xy: Any
    best_goal: Any
    progress_step: Any
    recover_left: Any
    recover_heading: Any
    evade_left: Any
    evade_heading: Any
    escape_left: Any
    tracks: Any = None
    memory: Any = None
    ghosts: Any = None
    grid_shape: tuple = (0, 0)

    def replace(self, **kw):
        return dataclasses.replace(self, **kw)


_DATA = [f.name for f in dataclasses.fields(ATCMState) if f.name != "grid_shape"]
jax.tree_util.register_dataclass(ATCMState, data_fields=_DATA, meta_fields=["grid_shape"])


def init(obs, pp, params, grid_shape) -> ATCMState:
    """The state before the first step: nothing perceived, the window at the robot
    (`step.init_state`'s planner half)."""
    f32, i32 = jnp.float32, jnp.int32
    grid_shape = tuple(int(x) for x in grid_shape)
    pose = jnp.asarray(obs.pose, f32)
    shape, local, pm, cell = window_frame(params, grid_shape)
    mr = obs.resolution if cell is None else cell
    return ATCMState(
        step=jnp.zeros((), i32), perceived=jnp.zeros(shape, bool),
        map_offset=map_offset_at(pose[:2], obs.origin, mr, pm, local),
        window_center=pose[:2], sub_target=pose[:2], n_windows=jnp.zeros((), i32),
        history=cls.history_init(params), last_action=jnp.asarray(CONTINUE, i32),
        last_scenario=jnp.zeros((), i32), turn_dir=jnp.zeros((), f32),
        turn_acc=jnp.zeros((), f32), turn_xy=pose[:2],
        best_goal=jnp.sqrt(jnp.sum((pose[:2] - jnp.asarray(obs.goal, f32)) ** 2)),
        progress_step=jnp.zeros((), i32), recover_left=jnp.zeros((), i32),
        recover_heading=jnp.zeros((), f32), evade_left=jnp.zeros((), i32),
        evade_heading=jnp.zeros((), f32), escape_left=jnp.zeros((), i32),
        tracks=tracks_init(params) if params.tracker != "none" else None,
        memory=(memory_init(obs.goal, obs.origin, grid_shape, params)
                if params.subtarget == "memory" else None),
        ghosts=ghosts_init(params) if ghosts_on(params) else None,
        grid_shape=grid_shape)


def plan(obs, st: ATCMState, pp, params):
    """One ATCM step on the observation: ``(v, omega, state, record)``.

    The record holds ``action`` and ``scenario`` (counted by the simulator), the step's
    sub-target, window centre, threat slot and Morphin arc, and the ``clusters`` and
    ``perception`` that `METRICS` scores against ground truth."""
    i32 = jnp.int32
    pose = obs.pose
    pc = perceive_scan(obs.ranges, pose, obs.goal, obs.origin, obs.resolution, st.grid_shape,
                       st.history, st.perceived, st.window_center, st.sub_target,
                       st.step == 0, params, tracks=st.tracks, map_offset=st.map_offset,
                       memory=st.memory)
    dc = decide(pose, obs.goal, st.step, obs.velocity[1], pc, st, params, st.grid_shape,
                obs.resolution)
    v = jnp.where(dc.unsafe, 0.0, dc.v)          # the safety layer's stop (`step.move`)
    # the commitment ends by the move this command makes (the simulator's unicycle)
    new_pose = unicycle(pose, v, dc.omega, params.dt)
    turn_dir, turn_acc = turn_update(new_pose, dc.omega, dc.turn_dir, dc.turn_acc, dc.turn_xy,
                                     params)
    pred = pc.pred
    new = st.replace(
        step=st.step + 1, perceived=pc.perceived, map_offset=pc.map_offset,
        window_center=pc.window_center, sub_target=pc.sub_target,
        n_windows=st.n_windows + pc.new_window.astype(i32), history=pc.history,
        last_action=dc.action, last_scenario=pred.step_scenario.astype(i32),
        turn_dir=turn_dir, turn_acc=turn_acc, turn_xy=dc.turn_xy, best_goal=dc.best_goal,
        progress_step=dc.progress_step, recover_left=dc.recover_left,
        recover_heading=dc.recover_heading, evade_left=dc.evade_left,
        evade_heading=dc.evade_heading, escape_left=dc.escape_left, tracks=pc.tracks, memory=pc.memory,
        ghosts=dc.ghosts)
    record = dict(action=dc.action, scenario=pred.step_scenario.astype(i32),
                  sub_target=pc.sub_target, window_center=pc.window_center,
                  new_window=pc.new_window, threat=pred.step_index.astype(i32),
                  arc=jnp.where(dc.action == MORPHIN, dc.arcs.best, -1).astype(i32),
                  evade=dc.evade,
                  clusters=pc.clusters, perception=pc.perception)
    return v, dc.omega, new, record


def _metrics_init(world, params):
    f32, i32 = jnp.float32, jnp.int32
    D = world.dyn_mask.shape[-1]
    z = jnp.zeros((), i32)
    return dict(overflow=z, n_clusters=z, n_correct=z, detected=jnp.zeros(D, bool),
                first_detect=jnp.full(D, -1, i32), speed_err_sum=jnp.zeros((), f32),
                heading_err_sum=jnp.zeros((), f32), motion_count=z)


def _metrics_update(acc, record, hit, world, t, step_count):
    """The perception counts of `step.State` from the record and the scan's hit ids."""
    i32 = jnp.int32
    clusters, perc = record["clusters"], record["perception"]
    q = perception_quality(clusters, perc, hit, world, t)
    return dict(
        overflow=acc["overflow"] + clusters.overflow,
        n_clusters=acc["n_clusters"] + q.n_clusters,
        n_correct=acc["n_correct"] + q.n_correct,
        detected=acc["detected"] | q.detected,
        first_detect=jnp.where((acc["first_detect"] < 0) & q.detected,
                               step_count.astype(i32), acc["first_detect"]),
        speed_err_sum=acc["speed_err_sum"] + jnp.sum(q.speed_error),
        heading_err_sum=acc["heading_err_sum"] + jnp.sum(q.heading_error),
        motion_count=acc["motion_count"] + jnp.sum(q.motion_mask.astype(i32)))


#: ATCM's perception-quality figures (planner record + the simulator's ground truth)
METRICS = PlannerMetrics(init=_metrics_init, update=_metrics_update)

#: the paper's system as a planner (its parameters are the simulation's `Params`)
PLANNER = Planner(name="atcm", init=init, plan=plan, params=None, metrics=METRICS)
