"""The closed loop (paper Algorithm 1): one ATCM control step, and rollouts with `lax.scan`.

One step, for one robot (``vmap`` adds the batch axis):

    scan -> cluster (§3) -> associate + classify against the scan T s earlier (§4) -> motion
    (§5) -> window map (§1) -> rolling window + sub-target (§8) -> collision prediction (§6)
    -> act: continue / wait / Morphin arc (§7) -> unicycle move -> contact test and episode end

The robot plans only on what it perceived (the window map and the clusters); the true `World`
is read only by the scanner, the contact test and the metrics. A finished episode is frozen
with ``jnp.where`` (its state stops changing) while the rest of the batch goes on.
"""
from __future__ import annotations

import functools
from typing import Any, NamedTuple

import chex
import jax
import jax.numpy as jnp
import numpy as np

from . import classification as cls
from .clustering import cluster_scan
from .evasion import (early_lag, early_motion, escape, evade, ghosts_init, ghosts_now,
                      ghosts_on, ghosts_store, hold, intrusion)
from .geometry import materialise
from .morphin import morphin
from .motion import collision_patch_ok, contact_reach_m, hold_spawns, steer, unicycle
from .params import cells_for, same_resolution
from .perception_quality import perception_quality
from .placement import check_start_goal
from .prediction import BLOCKED, CONTINUE, CROSS_SAME_TIME, MORPHIN, WAIT, predict
from .scan import bind_params, map_tables, scan, tables_axis
from .sim import COLLISION, OUTCOME_NAMES, RUNNING, SUCCESS, TIMEOUT, contact_and_end  # noqa: F401
from .window import (map_offset_at, map_origin, near_hard_guard, near_occupied,
                     near_occupied_xy, neighbourhood_codes, outside_world, pack_map,
                     shift_map, unpack_map, update_perceived, update_window, window_due,
                     window_frame, window_map_shape)
from .memory import goal_distance, memory_init, memory_sub_target, memory_update
from .tracker import track_step, tracks_init
from .world import World

__all__ = ["State", "StepRecord", "Perceived", "Decision", "init_state", "perceive",
           "perceive_scan", "decide", "step", "window_map", "command",
           "move", "safety_stop", "blocked_sign", "livelock_rules", "turn_update",
           "freest_heading", "progress_monitor", "rollout", "rollout_batch",
           "rollout_batch_bound", "auto_robots_per_call", "check_inputs", "check_params_at",
           "RUNNING", "SUCCESS", "COLLISION", "TIMEOUT", "OUTCOME_NAMES"]


@chex.dataclass(frozen=True)
class State:
    """Simulation state of one episode (every leaf gains a leading ``[B]`` axis under vmap).

    Attributes:
      t:                 float32 ``[]``, time (s).
      step:              int32 ``[]``, steps done.
      pose:              float32 ``[3]``, (x, y, theta).
      v, omega:          float32 ``[]``, the last command (m/s, rad/s).
      done:              bool ``[]``, the episode has ended.
      outcome:           int32 ``[]``, RUNNING / SUCCESS / COLLISION / TIMEOUT.
      steps_to_end:      int32 ``[]``, steps the episode took (0 while running).
      perceived:         the window map, the only grid the robot plans on (the world's
                         shape, or a local square: `window.window_map_shape`): bool
                         ``[H_m, W_m]`` on the world's shape; a local square (large maps)
                         uint8 ``[H_m, ceil(W_m / 8)]``, packed eight cells to a byte along
                         its rows (`window.pack_map`). `window_map` gives bool either way.
      map_offset:        int32 ``[2]``, the world cell (ix, iy) of its cell (0, 0).
      window_center:     float32 ``[2]``, centre of the current rolling window.
      sub_target:        float32 ``[2]``, the current sub-target.
      n_windows:         int32 ``[]``, windows built.
      history:           `classification.History`, ring buffer of past scans' clusters.
      key:               PRNG key ``[2]``.
      path_length:       float32 ``[]``, metres driven.
      min_clear_static:  float32 ``[]``, least distance robot disc to a static cell (m; capped
                         at the contact test's reach).
      min_clear_dynamic: float32 ``[]``, least distance robot disc to a dynamic obstacle (m).
      scenario_counts:   int32 ``[7]``, steps per scenario code 0..6.
      action_counts:     int32 ``[4]``, steps per action CONTINUE / WAIT / MORPHIN / BLOCKED.
      wait_steps:        int32 ``[]``, steps without translation (waits, blocked turns,
                         safety stops), as the simulator counts them for any planner.
      overflow:          int32 ``[]``, clusters beyond K, summed over the steps.
      n_clusters:        int32 ``[]``, clusters labelled, summed over the steps.
      n_correct:         int32 ``[]``, of those, labelled right against the ground truth.
      detected:          bool ``[D]``, true obstacle k was ever classified dynamic.
      first_detect:      int32 ``[D]``, step of its first dynamic classification (-1 never).
      speed_err_sum:     float32 ``[]``, summed speed error of dynamic clusters on moving
                         obstacles (m/s).
      heading_err_sum:   float32 ``[]``, summed heading error of the same (rad).
      motion_count:      int32 ``[]``, how many such clusters were summed.
      last_action:       int32 ``[]``, the previous step's action.
      last_scenario:     int32 ``[]``, the previous step's scenario code.
      turn_dir:          float32 ``[]``, committed turn direction (-1 / +1; 0 none;
                         ``Params.turn_commit_deg``).
      turn_acc:          float32 ``[]``, rad turned that way since the commitment began.
      turn_xy:           float32 ``[2]``, where it began.
      best_goal:         float32 ``[]``, the nearest the robot came to the goal (m;
                         ``Params.progress_s``).
      progress_step:     int32 ``[]``, step of the last progress or recovery start.
      recover_left:      int32 ``[]``, recovery steps left.
      recover_heading:   float32 ``[]``, the recovery's heading (rad).
      evade_left:        int32 ``[]``, steps the evasion's heading is still held
                         (``Params.evade_hold_s``).
      evade_heading:     float32 ``[]``, that heading (rad).
      escape_left:       int32 ``[]``, steps a blocked step may still escape at once
                         (``Params.escape_hold_s``).
      dyn_wait:          float32 ``[D]``, seconds each dynamic obstacle's appearance has
                         been held back so far (``Params.spawn_hold``; the simulator's, never
                         read by the robot): the episode's world is
                         ``world.delayed(dyn_wait)``.
      ghosts:            `evasion.Ghosts`, movers out of view, where `evasion.ghosts_on`,
                         else None.
      tracks:            `tracker.Tracks` with ``Params.tracker = 'kalman'``, else None.
      memory:            `memory.Memory`, the coarse memory of the whole map, with
                         ``Params.subtarget = 'memory'``, else None.
    """

    t: chex.Array
    step: chex.Array
    pose: chex.Array
    v: chex.Array
    omega: chex.Array
    done: chex.Array
    outcome: chex.Array
    steps_to_end: chex.Array
    perceived: chex.Array
    map_offset: chex.Array
    window_center: chex.Array
    sub_target: chex.Array
    n_windows: chex.Array
    history: cls.History
    key: chex.Array
    path_length: chex.Array
    min_clear_static: chex.Array
    min_clear_dynamic: chex.Array
    scenario_counts: chex.Array
    action_counts: chex.Array
    wait_steps: chex.Array
    overflow: chex.Array
    n_clusters: chex.Array
    n_correct: chex.Array
    detected: chex.Array
    first_detect: chex.Array
    speed_err_sum: chex.Array
    heading_err_sum: chex.Array
    motion_count: chex.Array
    last_action: chex.Array
    last_scenario: chex.Array
    turn_dir: chex.Array
    turn_acc: chex.Array
    turn_xy: chex.Array
    best_goal: chex.Array
    progress_step: chex.Array
    recover_left: chex.Array
    recover_heading: chex.Array
    evade_left: chex.Array
    evade_heading: chex.Array
    escape_left: chex.Array
    dyn_wait: chex.Array
    # the Kalman tracker's tracks (None without one)
    tracks: Any = None
    # the coarse memory of the whole map (None without subtarget 'memory')
    memory: Any = None
    # movers out of view for the evasion rule (None without it)
    ghosts: Any = None


@chex.dataclass(frozen=True)
class StepRecord:
    """What one step did (the trajectory is this with a leading ``[num_steps]`` axis).

    Attributes:
      t:             float32 ``[]``, time at the start of the step (s).
      pose:          float32 ``[3]``, pose before the move.
      new_pose:      float32 ``[3]``, pose after it.
      v, omega:      float32 ``[]``, the command applied.
      sub_target:    float32 ``[2]``, the sub-target steered to.
      window_center: float32 ``[2]``, the rolling window's centre.
      new_window:    bool ``[]``, a window was built this step.
      scenario:      int32 ``[]``, the deciding scenario code, 0 (no threat) .. 6.
      action:        int32 ``[]``, CONTINUE / WAIT / MORPHIN / BLOCKED.
      threat:        int32 ``[]``, the deciding cluster slot (-1 none).
      threat_truth:  int32 ``[]``, its ground-truth id (0 static, k+1 dynamic k, -1 none).
      cross_point:   float32 ``[2]``, the predicted path crossing point of the threat.
      mask:          bool ``[K]``, cluster slots used.
      label:         int32 ``[K]``, STATIC / NEW / DYNAMIC per cluster.
      center:        float32 ``[K, 2]``, cluster centres Z_k (m).
      velocity:      float32 ``[K, 2]``, estimated velocities (m/s; 0 unless DYNAMIC).
      truth:         int32 ``[K]``, ground-truth id of each cluster's majority of points.
      det:           bool ``[D]``, true obstacle k's main cluster is DYNAMIC.
      det_speed:     float32 ``[D]``, that cluster's speed estimate (m/s).
      det_heading:   float32 ``[D]``, its heading estimate (rad).
      arc:           int32 ``[]``, the Morphin arc followed (-1 none).
      done:          bool ``[]``, the episode has ended after this step.
      outcome:       int32 ``[]``, the outcome after this step.
      active:        bool ``[]``, the step ran (the episode was not over before it).
      assoc:         int32 ``[K]``, slot of each cluster's Eq. 12 partner in the comparison
                     scan (the record ``round(T / dt)`` steps earlier), -1 none.
      n_points:      int32 ``[K]``, points per cluster.
      evade:         bool ``[]``, the evasion rule took the step (``Params.evade``; its
                     action is reported as MORPHIN).
    """

    t: chex.Array
    pose: chex.Array
    new_pose: chex.Array
    v: chex.Array
    omega: chex.Array
    sub_target: chex.Array
    window_center: chex.Array
    new_window: chex.Array
    scenario: chex.Array
    action: chex.Array
    threat: chex.Array
    threat_truth: chex.Array
    cross_point: chex.Array
    mask: chex.Array
    label: chex.Array
    center: chex.Array
    velocity: chex.Array
    truth: chex.Array
    det: chex.Array
    det_speed: chex.Array
    det_heading: chex.Array
    arc: chex.Array
    done: chex.Array
    outcome: chex.Array
    active: chex.Array
    # what the per-cause perception analysis reads (benchmarks/perception_causes.py)
    assoc: chex.Array
    n_points: chex.Array
    evade: chex.Array = None


def check_params_at(params, resolution: float) -> None:
    """Concrete checks of `params` for a map of `resolution` (m per cell) that the jitted step
    cannot make: the contact and clearance tests reach far enough (their reaches are static
    lengths, `Params.contact_reach` / `clearance_reach`, turned into cells at `resolution`).
    Raises ValueError."""
    r = float(resolution)
    R, v, dt = float(params.robot_radius), float(params.v_max), float(params.dt)
    if not collision_patch_ok(params, r):
        raise ValueError(f"Params.contact_reach: R + v_max*dt = {R + v * dt:g} m exceeds the "
                         f"contact test's reach of {contact_reach_m(params, r):g} m at "
                         f"resolution {r:g} m; raise contact_reach")
    clear = R + float(params.margin)
    reach = params.for_resolution(r).clear_cells * r      # exact up to this many metres
    if clear > reach + 1e-9:
        raise ValueError(f"Params.clearance_reach: R + margin = {clear:g} m exceeds the "
                         f"clearance test's reach of {reach:g} m at resolution {r:g} m; "
                         "raise clearance_reach")


def check_inputs(world, params) -> None:
    """The host-side checks of a world against the parameters before it is stepped (`params`
    bound to the world's resolution, `Params.for_resolution`): the resolution, the reaches
    (`check_params_at`), the number of obstacle slots, and a start or goal too close to an
    obstacle for the inflated robot (`placement.check_start_goal`). Raises ValueError."""
    r = float(world.resolution)
    if not same_resolution(r, params.resolution):
        raise ValueError(f"Params.resolution: {params.resolution} m but the world's is {r} m "
                         "(bind with params.for_resolution(world.resolution))")
    check_params_at(params, r)
    if world.max_dynamic != params.max_dynamic:
        raise ValueError(f"World.max_dynamic: world has {world.max_dynamic} obstacle slots but "
                         f"Params.max_dynamic is {params.max_dynamic}")
    check_start_goal(world, params)


def init_state(world, params, key) -> State:
    """The state before the first step: robot at the world's start, nothing perceived."""
    f32, i32 = jnp.float32, jnp.int32
    D = world.dyn_mask.shape[-1]
    pose = jnp.asarray(world.start, f32)
    shape, local, pm, cell = window_frame(params, world.occupancy.shape[-2:])
    mr = world.resolution if cell is None else cell
    return State(
        t=jnp.zeros((), f32), step=jnp.zeros((), i32), pose=pose,
        v=jnp.zeros((), f32), omega=jnp.zeros((), f32),
        done=jnp.zeros((), bool), outcome=jnp.asarray(RUNNING, i32),
        steps_to_end=jnp.zeros((), i32),
        perceived=_store_map(jnp.zeros(shape, bool), local),
        map_offset=map_offset_at(pose[:2], world.origin, mr, pm, local),
        window_center=pose[:2], sub_target=pose[:2], n_windows=jnp.zeros((), i32),
        history=cls.history_init(params), key=key,
        path_length=jnp.zeros((), f32), min_clear_static=jnp.asarray(jnp.inf, f32),
        min_clear_dynamic=jnp.asarray(jnp.inf, f32),
        scenario_counts=jnp.zeros(7, i32), action_counts=jnp.zeros(4, i32),
        wait_steps=jnp.zeros((), i32), overflow=jnp.zeros((), i32),
        n_clusters=jnp.zeros((), i32), n_correct=jnp.zeros((), i32),
        detected=jnp.zeros(D, bool), first_detect=jnp.full(D, -1, i32),
        speed_err_sum=jnp.zeros((), f32), heading_err_sum=jnp.zeros((), f32),
        motion_count=jnp.zeros((), i32),
        last_action=jnp.asarray(CONTINUE, i32), last_scenario=jnp.zeros((), i32),
        turn_dir=jnp.zeros((), f32), turn_acc=jnp.zeros((), f32), turn_xy=pose[:2],
        best_goal=jnp.sqrt(jnp.sum((pose[:2] - jnp.asarray(world.goal, f32)) ** 2)),
        progress_step=jnp.zeros((), i32), recover_left=jnp.zeros((), i32),
        recover_heading=jnp.zeros((), f32), evade_left=jnp.zeros((), i32),
        evade_heading=jnp.zeros((), f32), escape_left=jnp.zeros((), i32),
        dyn_wait=jnp.zeros(D, f32),
        tracks=tracks_init(params) if params.tracker != "none" else None,
        memory=(memory_init(world.goal, world.origin, world.occupancy.shape[-2:], params)
                if params.subtarget == "memory" else None),
        ghosts=ghosts_init(params) if ghosts_on(params) else None)


class Perceived(NamedTuple):
    """What `perceive` returns (one robot): the scan, its `Clusters` and `Perception`, the
    pushed ring buffer, the window map and its neighbourhood codes, the window centre,
    sub-target and whether a new window was built, the vector and distance to the sub-target,
    whether that is the global goal, and the `Prediction`; `tracks`: the tracker's
    tracks after the step (None without a tracker); `map_offset`: the window map's offset
    after the step; `map_origin`: the position of its cell (0, 0), the origin for every
    window-map query (`codes`, `known`); `known`: the map with the world's outside occupied,
    as the step's queries see it; `memory`: the coarse memory after the step (None
    without one); `goal_dist`: the memory's path length from the robot to the goal (m),
    which the progress monitor then measures progress by (None without a memory);
    `intrusion`: `classification.intrusion`'s ``(velocity, intruding)`` for this scan (None
    unless ``Params.keeps_ranges``); `early`: `evasion.early_motion`'s ``(velocity [K, 2],
    moving [K])`` for this scan (None without ``Params.evade``)."""
    scan: Any
    clusters: Any
    perception: Any
    history: Any
    perceived: Any
    codes: Any
    window_center: Any
    sub_target: Any
    new_window: Any
    to_target: Any
    dist_target: Any
    at_goal: Any
    pred: Any
    tracks: Any = None
    map_offset: Any = None
    map_origin: Any = None
    known: Any = None
    memory: Any = None
    goal_dist: Any = None
    intrusion: Any = None
    early: Any = None


def perceive(world, pose, t, key, history, perceived, window_center, sub_target, first, params,
             active=True, tracks=None, map_offset=None, memory=None, tables=None) -> Perceived:
    """Sense (SPEC §2), perceive (§3-§5), update the window map (§1) and the rolling window
    (§8), and predict collisions (§6): everything of a step before the Morphin arcs and the
    move (shared by `step` and the tuner's relaxed step). `first`: the episode's first step
    (always builds a window); `active` False leaves the ring buffer as it was; `map_offset`:
    the window map's (`State.map_offset`; None: a full map at offset 0); `tables`: the map's
    `scan.map_tables` (None: the scanner tests every crossing)."""
    s = scan(world, pose, t, params, key=key, tables=tables)
    pc = perceive_scan(s.ranges, pose, world.goal, world.origin, world.resolution,
                       world.occupancy.shape[-2:], history, perceived, window_center,
                       sub_target, first, params, active=active, tracks=tracks,
                       map_offset=map_offset, memory=memory)
    return pc._replace(scan=s)


def perceive_scan(ranges, pose, goal, origin, r, world_shape, history, perceived,
                  window_center, sub_target, first, params, active=True, tracks=None,
                  map_offset=None, memory=None) -> Perceived:
    """`perceive` from a scan's `ranges` and what the robot knows (its pose, the goal, the
    map's frame: `origin`, resolution `r`, static `world_shape`), without the world: the
    perception of the ATCM planner (`atcm_jax.planners.atcm`). ``Perceived.scan`` is None.
    `memory`: the robot's coarse memory (`memory.Memory`; ``Params.subtarget = 'memory'``)."""
    # clusters are described on the reference grid (SPEC §0: the paper's cells, any map)
    clusters = cluster_scan(ranges, pose, origin, params.ref_cell, params)
    # the intrusion test once, for the override (classification) and the evasion (`decide`)
    intr = cls.intrusion_from_history(clusters, history, params) if params.keeps_ranges \
        else None
    perc, _ = cls.classify_from_history(clusters, history, params,
                                        intruding=None if intr is None else intr[1])
    if tracks is not None:                 # tracked velocities (Params.tracker)
        tracks, perc, _ = track_step(tracks, clusters, perc, params)
    history = cls.history_push(history, clusters, perc, active=active,
                               ranges=ranges if params.keeps_ranges else None)
    K = params.max_clusters
    bc = clusters.beam_cluster
    # beams of clusters beyond K (overflow) or below min_points are still obstacles that were
    # seen: they enter the window map as NEW points (only DYNAMIC points stay unmapped)
    beam_label = jnp.where(bc >= 0, perc.label[jnp.clip(bc, 0, K - 1)],
                           jnp.where(clusters.valid, cls.NEW, -1))
    early = None
    if params.evade:
        # the early motion of the NEW clusters (since the scan early_lag back; the buffer
        # already holds this step's, hence the + 1), once: `decide` evades them
        prev, prev_ok = cls.history_get(history, early_lag(params) + 1)
        early = early_motion(clusters.center, perc.label, clusters.mask, prev, prev_ok, params)
    if params.unmap_movers and params.evade:
        # the NEW clusters that the evasion takes for movers (early motion, intrusion within
        # intrusion_range, as `decide` takes them) are evaded, not mapped: their points stay
        # unmarked, as DYNAMIC ones
        moving = early[1]
        if intr is not None and params.intrusion:
            moving = moving | (intr[1] & _within(clusters.center, pose, params.intrusion_range)
                               & (perc.label == cls.NEW))
        beam_label = jnp.where((bc >= 0) & moving[jnp.clip(bc, 0, K - 1)], cls.DYNAMIC,
                               beam_label)

    # window map (§1) and rolling window (§8): planning uses only what was perceived
    # the window map's grid: the world's, or a local square (of its own cell, `pm` and `mr`)
    _, local, pm, cell = window_frame(params, world_shape)
    mr = r if cell is None else jnp.float32(cell)
    scale = 1.0 if cell is None else cell / float(params.resolution)
    offset = jnp.zeros(2, jnp.int32) if map_offset is None else map_offset
    perceived = update_perceived(perceived, pose, ranges, beam_label,
                                 map_origin(origin, offset, mr), mr, pm)
    if local:
        # the local map follows the window: re-centred on the robot when a window is built
        outside = outside_world(offset, perceived.shape, world_shape, scale)
        due = window_due(window_center, sub_target, pose, params, force=first)
        new_offset = jnp.where(due, map_offset_at(pose[:2], origin, mr, pm, True), offset)
        perceived = shift_map(perceived & ~outside, offset, new_offset)
        offset = new_offset
        known = perceived | outside_world(offset, perceived.shape, world_shape, scale)
        # both written once: XLA would fuse the shift's gathers (a transpose) into each of
        # their consumers (the clearance table, Morphin's tables, the packed state) and
        # recompute them there (0.05 m, window_cell 0.1: 3 x 26 ms a step at batch 256)
        perceived, known = materialise(perceived, known)
    else:
        known = perceived
    m_origin = map_origin(origin, offset, mr)
    codes = neighbourhood_codes(known, pm.clear_cells)
    chooser = goal_dist = None
    if memory is not None:
        # the coarse memory of the whole map takes the same scan (SPEC §1's update on its
        # cells); the sub-target follows its path to the goal, re-chosen every step on the
        # same window (atcm_jax.memory)
        memory = memory_update(memory, pose, ranges, beam_label, goal, origin, params)
        follow = memory_sub_target(pose, goal, codes, m_origin, mr, memory, origin, pm,
                                   reach=pm.clear_cells, memory_of=params)
        chooser = lambda _center: follow  # noqa: E731
        goal_dist = goal_distance(pose[:2], memory, origin, params)
    center, target, new_window = update_window(
        window_center, sub_target, pose, goal, known, m_origin, mr, pm,
        force=first, codes=codes, reach=pm.clear_cells, chooser=chooser)
    if memory is not None:
        target = follow[0]

    # collision prediction (§6). The robot stops at the global goal, so when the goal is its
    # sub-target nothing it would meet only beyond the goal is a threat.
    to_target = target - pose[:2]
    dist_target = jnp.sqrt(jnp.sum(to_target * to_target))
    at_goal = jnp.all(target == goal)
    horizon = jnp.where(at_goal, jnp.minimum(params.horizon, dist_target / params.v_max
                                             + params.dt), params.horizon)
    pred = predict(pose, target, clusters.center, clusters.radius, perc.velocity, perc.label,
                   clusters.mask, params.replace(horizon=horizon))
    return Perceived(scan=None, clusters=clusters, perception=perc, history=history,
                     perceived=perceived, codes=codes, window_center=center, sub_target=target,
                     new_window=new_window, to_target=to_target, dist_target=dist_target,
                     at_goal=at_goal, pred=pred, tracks=tracks, map_offset=offset,
                     map_origin=m_origin, known=known, memory=memory,
                     goal_dist=goal_dist, intrusion=intr, early=early)


def _within(center, pose, dist):
    """bool ``[K]``: the cluster centres ``[K, 2]`` within `dist` (m) of the robot."""
    return jnp.sum((center - pose[None, :2]) ** 2, -1) <= jnp.asarray(dist, jnp.float32) ** 2


def blocked_sign(turn_sign, last_action, last_omega, turn_dir=None):
    """The side (-1 / +1) a blocked step turns to: a committed turn's (`turn_dir` != 0),
    else the last step's if that was a blocked turn, else `turn_sign` (the side whose arc
    stays free longest)."""
    sign = jnp.where((last_action == BLOCKED) & (last_omega != 0), jnp.sign(last_omega),
                     turn_sign)
    if turn_dir is not None:
        sign = jnp.where(turn_dir != 0, turn_dir, sign)
    return sign


def command(pose, heading_target, dist_target, at_goal, action, arc_heading, turn_sign,
            last_action, last_omega, params, turn_dir=None):
    """``(v, omega)`` for the step's action (shared by `step` and the tuner's relaxed step):
    continue / wait toward the sub-target, Morphin along `arc_heading`, blocked: turn in place
    (to the side of `blocked_sign`; `turn_dir`: the committed turn, None or 0 for none).
    """
    heading = jnp.where(action == MORPHIN, arc_heading, heading_target)
    # blocked (every arc infinite): stay put, turning in place toward the side whose arc stays
    # free longest, so that the next fan of arcs differs (waiting alone never ends a static block)
    # (keep turning the same way while the block lasts, or the fan would swing back and forth)
    sign = blocked_sign(turn_sign, last_action, last_omega, turn_dir)
    heading = jnp.where(action == BLOCKED, pose[2] + sign * params.omega_max * params.dt,
                        heading)
    # without a threat, slow down so as not to overshoot the global goal
    speed = jnp.where(at_goal, jnp.minimum(params.v_max, dist_target / params.dt), params.v_max)
    speed = jnp.where((action == WAIT) | (action == BLOCKED), 0.0, speed)
    heading = jnp.where((dist_target > 1e-6) | (action != CONTINUE), heading, pose[2])
    return steer(pose, heading, speed, params)


def safety_stop(pose, v, omega, codes, origin, r, params):
    """Whether the safety layer stops this step's translation: the move ``(v, omega)`` would
    end within ``R + margin / 2`` of a perceived cell (window-map `codes`) although the robot
    is not there now (the soft guard), or within ``R + safety_hard_m`` of one at all (the hard
    guard, ``params.safety_hard_m > 0``). A discrete guard: no gradient."""
    guard = params.robot_radius + 0.5 * params.margin
    cand = jax.lax.stop_gradient(unicycle(pose, v, omega, params.dt))
    here = jax.lax.stop_gradient(pose)
    reach = params.clear_cells
    soft = near_occupied(cand[:2], codes, origin, r, guard, reach) & \
        ~near_occupied(here[:2], codes, origin, r, guard, reach)
    # the hard guard (safety_hard_m > 0): never end a step within R + safety_hard_m of a
    # perceived cell, wherever the robot starts (numeric: 0 makes the test empty)
    hard = near_hard_guard(cand[0], cand[1], codes, origin, r, params, reach)
    return soft | hard


def livelock_rules(pose, action, v, omega, blocked_cmd, unsafe, state, params):
    """The livelock rules between the command and the move: ``(action, v, omega, unsafe,
    turn_dir, turn_acc, turn_xy)`` before the move (the commitment's end is `turn_update`'s).

    * safety feedback (``params.safety_feedback``): a continue / Morphin step whose
      translation the safety layer stops becomes a blocked step (it turns in place, to the
      side of `blocked_sign`) instead of standing with its heading command, so the decision
      knows the stop;
    * committed turn (``params.turn_commit_deg`` > 0): while a turn is committed, a continue /
      Morphin step that would hardly translate (v below ``turn_commit_creep v_max`` from
      steering, or stopped by the safety layer) turns the committed way too, so that
      in-place steps cannot alternate between the two sides. A blocked step with no
      commitment starts one (its side, here, its pose).
    `blocked_cmd`: ``(v, omega)`` of the blocked turn of this step.
    """
    committed = state.turn_dir != 0
    go = (action == CONTINUE) | (action == MORPHIN)
    still = unsafe | (v < params.turn_commit_creep * params.v_max)
    to_block = go & (committed & (params.turn_commit_deg > 0) & still)
    if params.safety_feedback:
        to_block = to_block | (go & unsafe)
    action = jnp.where(to_block, BLOCKED, action).astype(jnp.int32)
    v = jnp.where(to_block, blocked_cmd[0], v)
    omega = jnp.where(to_block, blocked_cmd[1], omega)
    unsafe = unsafe & ~to_block
    start = (params.turn_commit_deg > 0) & (action == BLOCKED) & ~committed
    turn_dir = jnp.where(start, jnp.sign(omega), state.turn_dir)
    turn_acc = jnp.where(start, 0.0, state.turn_acc)
    turn_xy = jnp.where(start, pose[:2], state.turn_xy)
    return action, v, omega, unsafe, turn_dir, turn_acc, turn_xy


def turn_update(new_pose, omega, turn_dir, turn_acc, turn_xy, params):
    """After the move: the turn accumulated in the committed direction, and the commitment's
    end once it reaches ``turn_commit_deg`` (1e-3 rad tolerance, so that an exact multiple
    of ``omega_max dt`` ends it on both float32 and float64) or the robot is
    ``turn_commit_m`` from where it began. Returns ``(turn_dir, turn_acc)``."""
    acc = turn_acc + turn_dir * omega * params.dt
    d2 = jnp.sum((new_pose[:2] - turn_xy) ** 2)
    end = (acc >= jnp.deg2rad(params.turn_commit_deg) - 1e-3) | (d2 >= params.turn_commit_m ** 2)
    end = end | (params.turn_commit_deg <= 0)
    return jnp.where(end, 0.0, turn_dir), jnp.where(end, 0.0, acc)


#: directions the recovery compares, and samples along each per reference cell (`ref_cell`,
#: 0.5 m) of the window radius: every 0.25 m at any map resolution (on a 0.05 m map, per map
#: cell, they were 2560 clearance tests a step, two thirds of the step's)
RECOVER_DIRECTIONS = 16
RECOVER_SAMPLES_PER_CELL = 2


def freest_heading(pose, goal, codes, origin, r, params):
    """The recovery direction: of `RECOVER_DIRECTIONS` directions evenly spaced from the one
    to the goal, the one with the most leading free samples (clearance ``R + margin`` on the
    window map, every half reference cell up to ``rw r``); ties to the smaller angular offset
    from the goal direction, counter-clockwise first (as `window.sub_target` ranks)."""
    f32 = jnp.float32
    n = RECOVER_DIRECTIONS
    S = RECOVER_SAMPLES_PER_CELL * cells_for(params.window_radius, params.ref_cell)
    d = jnp.asarray(goal, f32) - pose[:2]
    phi = jnp.arctan2(d[1], d[0]) + jnp.asarray(2 * np.pi * np.arange(n) / n, f32)   # [n]
    s = params.rw * jnp.asarray(r, f32) * jnp.asarray(np.arange(1, S + 1) / S, f32)  # [S]
    x = pose[0] + s[:, None] * jnp.cos(phi)[None, :]
    y = pose[1] + s[:, None] * jnp.sin(phi)[None, :]
    hit = near_occupied_xy(x, y, codes, origin, r, params.robot_radius + params.margin,
                           params.clear_cells)
    free = jnp.argmax(jnp.concatenate([hit, jnp.ones_like(hit[:1])], 0), 0)        # [n]
    k = np.arange(n)
    rank = jnp.asarray(2 * np.minimum(k, n - k) + (k > n // 2))
    best = jnp.argmax(free * (2 * n + 2) - rank)
    return phi[best]


def progress_monitor(pose, goal, step_count, state, params, goal_dist=None):
    """Progress monitor (``params.progress_s`` > 0): progress is coming ``progress_m`` closer
    to the goal than ever before; after ``progress_s`` without progress (counted in steps) a
    recovery of ``recover_s`` begins (and the clock restarts). Returns ``(best_goal,
    progress_step, trigger)``. `goal_dist`: the distance to measure by instead of the
    straight line (the memory's path length, ``Params.subtarget = 'memory'``, where finite);
    where it has grown more than ``4 progress_m`` beyond the best (a path the memory has since
    seen closed, not the robot rocking across a cell border) the best follows it up, the
    clock running on."""
    d = jnp.sqrt(jnp.sum((pose[:2] - goal) ** 2))
    best0 = state.best_goal
    if goal_dist is not None:
        d = jnp.where(jnp.isfinite(goal_dist), goal_dist, d)
        best0 = jnp.where(d > best0 + 4 * params.progress_m, d, best0)
    improved = d < best0 - params.progress_m
    best = jnp.where(improved, d, best0)
    since = jnp.where(improved, step_count, state.progress_step)
    n = jnp.round(params.progress_s / params.dt).astype(jnp.int32)
    trigger = (params.progress_s > 0) & (state.recover_left <= 0) & (step_count - since >= n)
    return best, jnp.where(trigger, step_count, since), trigger


def move(world, pose, t, step_count, v, omega, codes, params, unsafe=None, map_origin=None):
    """The safety layer, the unicycle move, the swept contact test and the episode end (§1).

    Returns ``(new_pose, v, unsafe, d_static, d_dyn, outcome)``. `unsafe` (the safety layer
    stopped the translation) is decided on the window map `codes`, or replayed when given; it
    is a discrete guard and carries no gradient. `map_origin`: the window map's (`perceive`;
    default the world's)."""
    # safety layer on the window map: never translate into the robot's own clearance of a cell
    # it has perceived (walls beside or behind it are out of the scanner's view, so prediction,
    # which reads only this scan's clusters, cannot see them)
    origin = world.origin if map_origin is None else map_origin
    if unsafe is None:
        _, _, pm, cell = window_frame(params, world.occupancy.shape[-2:])
        mr = world.resolution if cell is None else jnp.float32(cell)
        unsafe = safety_stop(pose, v, omega, codes, origin, mr, pm)
    v = jnp.where(unsafe, 0.0, v)
    new_pose = unicycle(pose, v, omega, params.dt)
    # contact during the step (exact swept test) and episode end: the simulator's
    d_static, d_dyn, outcome = contact_and_end(world, pose, new_pose, t, step_count, params)
    return new_pose, v, unsafe, d_static, d_dyn, outcome


class Decision(NamedTuple):
    """What `decide` returns (one robot): the action and command ``(v, omega)`` (the safety
    layer's stop not yet applied: `unsafe`), the Morphin `arcs`, and the decision's memories
    after the step (the turn commitment before `turn_update`, the progress monitor and the
    recovery; `State`'s fields of the same names)."""
    action: Any
    v: Any
    omega: Any
    unsafe: Any
    arcs: Any
    turn_dir: Any
    turn_acc: Any
    turn_xy: Any
    best_goal: Any
    progress_step: Any
    recover_left: Any
    recover_heading: Any
    evade: Any = None
    evade_left: Any = None
    evade_heading: Any = None
    ghosts: Any = None
    escape_left: Any = None


def busy(history, min_scans=1):
    """bool ``[]``: a cluster was DYNAMIC in at least `min_scans` of the ring buffer's scans
    (this step's included) (``fallback_rule = "cheaper_calm"``: 1; ``ghost_from =
    "movers_busy"``: ``ghost_busy_scans``, so that one stray DYNAMIC label on a wall does not
    make every early-moving NEW cluster a remembered mover)."""
    snaps = history.snaps
    scans = jnp.any(snaps.dynamic & snaps.mask, axis=-1) & history.filled
    return jnp.sum(scans.astype(jnp.int32)) >= min_scans


def ghost_sources(dynamic, movers, history, params):
    """bool ``[K]``: the clusters the evasion remembers out of view (``params.ghost_from``):
    the DYNAMIC ones, every mover (DYNAMIC or early-moving NEW), or every mover only while
    the buffer is `busy`."""
    if params.ghost_from == "dynamic":
        return dynamic
    if params.ghost_from == "movers_busy":
        return jnp.where(busy(history, params.ghost_busy_scans), movers, dynamic)
    return movers


def decide(pose, goal, step_count, last_omega, pc: Perceived, memory, params, world_shape,
           r) -> Decision:
    """The step's decisions on what was perceived (`perceive` / `perceive_scan`): Morphin
    arcs (§7), the action of collision prediction (§6), the command, the safety layer, the
    livelock rules and the progress monitor's recovery. Shared by `step` and the ATCM
    planner (`atcm_jax.planners.atcm`), so both decide alike.

    Args:
      pose: float32 ``[3]``; goal: ``[2]``; step_count: int32 ``[]`` (steps done);
      last_omega: the last command's omega.
      pc: the step's `Perceived`.
      memory: the decision's memories before the step, with the attributes ``last_action,
        turn_dir, turn_acc, turn_xy, best_goal, progress_step, recover_left,
        recover_heading, evade_left, evade_heading, ghosts, escape_left`` (a `State`, or the planner's
        state).
      world_shape: the map grid's ``(H, W)`` (static); r: its resolution.
    """
    i32 = jnp.int32
    clusters, perc, codes, pred = pc.clusters, pc.perception, pc.codes, pc.pred
    target, to_target, dist_target, at_goal = pc.sub_target, pc.to_target, pc.dist_target, \
        pc.at_goal
    # every window-map query below reads the map in its own frame (a local map's origin,
    # cell `mr` and parameters `pm`)
    origin, known = pc.map_origin, pc.known
    _, _, pm, cell = window_frame(params, world_shape)
    mr = r if cell is None else jnp.float32(cell)
    K = params.max_clusters
    idx = jnp.clip(pred.step_index, 0, K - 1)
    dynamic = clusters.mask & (perc.label == cls.DYNAMIC)
    fan = functools.partial(morphin, pose, clusters.center[idx], target, known, origin, mr,
                            clusters.center, clusters.radius, perc.velocity, dynamic,
                            codes=codes, reach=pm.clear_cells, max_dynamic=params.max_dynamic,
                            check_dist=jnp.where(at_goal, dist_target, jnp.inf))
    arcs = fan(pm)
    if params.arc_fallback:
        # every arc of the paper's fan blocked: a tighter fan checked nearer the robot
        # against the window map (a door the 4 m arcs cannot pass), movers on all of it
        arcs_f = fan(pm.fallback_fan())
        use_f = arcs.blocked & ~arcs_f.blocked
        if params.fallback_rule in ("cheaper", "cheaper_calm"):
            # also where its best free arc costs less (Eq. 16); 'cheaper_calm' only while no
            # cluster of the buffer's scans (this one's too) was DYNAMIC: with movers about,
            # the paper's fan, checked to the window boundary, keeps its wider berth (a
            # mover hidden behind an obstacle the tight arcs pass close to, docs/failure_modes.md)
            cheaper = ~arcs_f.blocked & (arcs_f.cost[arcs_f.best] < arcs.cost[arcs.best])
            if params.fallback_rule == "cheaper_calm":
                cheaper = cheaper & ~busy(pc.history)
            use_f = use_f | cheaper
        arcs = jax.tree_util.tree_map(lambda a, b: jnp.where(use_f, b, a), arcs, arcs_f)
    action = pred.step_action
    action = jnp.where((action == MORPHIN) & arcs.blocked, BLOCKED, action).astype(i32)
    heading_target = jnp.arctan2(to_target[1], to_target[0])
    if params.arc_axis == "heading":
        # follow the chosen arc: its curvature from the current heading over this step
        arc_heading = pose[2] + arcs.steer_kappa * params.v_max * params.dt
    else:
        arc_heading = arcs.steer_heading
    cmd = (pose, heading_target, dist_target, at_goal)
    ctx = (arc_heading, arcs.turn_sign, memory.last_action, last_omega, params)
    v, omega = command(*cmd, action, *ctx, turn_dir=memory.turn_dir)
    unsafe = safety_stop(pose, v, omega, codes, origin, mr, pm)
    blocked_cmd = command(*cmd, BLOCKED, *ctx, turn_dir=memory.turn_dir)
    action, v, omega, unsafe, turn_dir, turn_acc, turn_xy = livelock_rules(
        pose, action, v, omega, blocked_cmd, unsafe, memory, params)
    # the heading the step's plan steers to (NaN: it stands or turns in place), for the
    # evasion rule's `evade_plan = "steered"`
    plan_heading = jnp.where(action == CONTINUE, heading_target,
                             jnp.where(action == MORPHIN, arc_heading, jnp.nan))
    plan_heading = jnp.where(at_goal, jnp.nan, plan_heading)
    # progress monitor and recovery: drive toward the freest direction of the window map
    # unless a dynamic obstacle decides the step (a wait, or a Morphin for one)
    best_goal, progress_step, trigger = progress_monitor(pose, goal, step_count, memory,
                                                         params, goal_dist=pc.goal_dist)
    rec_left = jnp.where(trigger, jnp.round(params.recover_s / params.dt).astype(i32),
                         memory.recover_left)
    rec_heading = jnp.where(trigger, freest_heading(pose, goal, codes, origin, mr, pm),
                            memory.recover_heading)
    recovering = (rec_left > 0) & (pred.step_scenario < CROSS_SAME_TIME)  # 0 .. 3
    v_rec, omega_rec = steer(pose, rec_heading, params.v_max, params)
    unsafe_rec = safety_stop(pose, v_rec, omega_rec, codes, origin, mr, pm)
    action = jnp.where(recovering, CONTINUE, action).astype(i32)
    v, omega = jnp.where(recovering, v_rec, v), jnp.where(recovering, omega_rec, omega)
    unsafe = jnp.where(recovering, unsafe_rec, unsafe)
    plan_heading = jnp.where(recovering, rec_heading, plan_heading)
    # a recovery ends when its time is up or the safety layer stops it; it drops a commitment
    rec_left = jnp.where(recovering, jnp.where(unsafe_rec, 0, rec_left - 1), rec_left)
    turn_dir = jnp.where(recovering, 0.0, turn_dir)
    if params.blocked_escape or params.evade:
        # the scan early_lag steps back, for early motion (pc.history already holds this
        # step's, hence the + 1)
        prev, prev_ok = cls.history_get(pc.history, early_lag(params) + 1)
    if ghosts_on(params):
        # movers out of view (evade_persist_s), extrapolated to this step
        g_now = ghosts_now(memory.ghosts, pose, params, clusters.center, clusters.mask)
    if params.blocked_escape:
        # every arc blocked by the window map and no mover deciding: drive out along the
        # free heading nearest the goal's instead of turning on in place (atcm_jax.evasion);
        # movers: DYNAMIC clusters, and NEW ones moving by escape_early_speed
        x_vel, x_early = early_motion(clusters.center, perc.label, clusters.mask, prev, prev_ok,
                                      params, speed=params.escape_early_speed)
        x_movers = (clusters.center, clusters.radius,
                    jnp.where(dynamic[:, None], perc.velocity, x_vel), dynamic | x_early)
        if ghosts_on(params):
            gc, gv, gr, gvalid = g_now
            x_movers = tuple(jnp.concatenate([a, b]) for a, b in
                             zip(x_movers, (gc, gr, gv, gvalid)))
        found, v_x, omega_x, heading_x = escape(pose, goal, codes, origin, mr, params, pm,
                                     movers=x_movers,
                                     unknown=(clusters.center, clusters.radius,
                                              clusters.mask & (perc.label == cls.NEW)))
        # only a block that persists: the robot has already turned escape_turn_deg in place
        # under the committed turn (a brief block keeps the paper's turn)
        held = (turn_dir != 0) & (turn_acc >= jnp.deg2rad(params.escape_turn_deg) - 1e-3)
        # escape_hold_s: an escape resets the commitment, so without this the next blocked
        # step would turn in place again before escaping (a 2-cycle of turn and drive)
        going = memory.escape_left > 0
        esc = (action == BLOCKED) & (pred.step_scenario < CROSS_SAME_TIME) & found & \
            ~recovering & (held | going)
        n_esc = jnp.round(params.escape_hold_s / params.dt).astype(i32)
        esc_left = jnp.where(esc, jnp.where(held, n_esc, memory.escape_left - 1), 0)
        esc_left = jnp.maximum(esc_left, 0).astype(i32)
        v, omega = jnp.where(esc, v_x, v), jnp.where(esc, omega_x, omega)
        unsafe = jnp.where(esc, safety_stop(pose, v_x, omega_x, codes, origin, mr, pm), unsafe)
        turn_dir = jnp.where(esc, 0.0, turn_dir)
        plan_heading = jnp.where(esc, heading_x, plan_heading)
    else:
        esc_left = jnp.zeros((), i32)
    evading = jnp.zeros((), bool)
    ev_left, ev_heading, ghosts = jnp.zeros((), i32), memory.evade_heading, memory.ghosts
    if params.evade:
        # evasion of movers (atcm_jax.evasion): DYNAMIC clusters at their Eq. 13-15 velocity,
        # NEW ones at their early motion; reported as a Morphin step (it leaves the line)
        ev_vel, early = pc.early
        movers = dynamic | early
        vel = jnp.where(dynamic[:, None], perc.velocity, ev_vel)
        if params.intrusion:
            # clusters within intrusion_range standing where the scan T/4 back saw free
            # space: movers at the rate they came toward that scan's pose, where neither rule
            # above calls them one (farther ones are left to the paper's answers)
            i_vel, intr = (pc.intrusion if pc.intrusion is not None
                           else intrusion(clusters, prev, prev_ok, params))
            intr = intr & _within(clusters.center, pose, params.intrusion_range)
            vel = jnp.where((intr & ~movers)[:, None], i_vel, vel)
            movers = movers | intr
        a_center, a_radius = clusters.center, clusters.radius
        if ghosts_on(params):
            ghosts = ghosts_store(clusters.center, vel, clusters.radius,
                                  ghost_sources(dynamic, movers, pc.history, params),
                                  memory.ghosts, g_now, params)
            # the movers in view and those out of it
            gc, gv, gr, gvalid = g_now
            a_center = jnp.concatenate([a_center, gc])
            a_radius = jnp.concatenate([a_radius, gr])
            vel, movers = jnp.concatenate([vel, gv]), jnp.concatenate([movers, gvalid])
        evading, v_e, omega_e, heading_e = evade(
            pose, jnp.where(unsafe, 0.0, v), omega, goal, a_center, a_radius,
            vel, movers, codes, origin, mr, params, pm,
            plan_heading=jnp.where(unsafe, jnp.nan, plan_heading))
        # the hold (evade_hold_s): the last evasion's heading while its path stays clear of
        # the movers in view; a turn away can take a mover out of the field of view, and the
        # plan would turn straight back to it
        ok_h, v_h, omega_h = hold(pose, memory.evade_heading, a_center, a_radius, vel,
                                  movers, codes, origin, mr, params, pm)
        keep = (memory.evade_left > 0) & ok_h & ~at_goal
        n_hold = jnp.round(params.evade_hold_s / params.dt).astype(i32)
        fresh = evading & ~keep & jnp.isfinite(heading_e)
        ev_left = jnp.where(keep, memory.evade_left - 1, jnp.where(fresh, n_hold - 1, 0))
        ev_left = jnp.maximum(ev_left, 0).astype(i32)
        ev_heading = jnp.where(fresh, heading_e, memory.evade_heading)
        evading = evading | keep
        v_e, omega_e = jnp.where(keep, v_h, v_e), jnp.where(keep, omega_h, omega_e)
        unsafe_e = safety_stop(pose, v_e, omega_e, codes, origin, mr, pm)
        action = jnp.where(evading, MORPHIN, action).astype(i32)
        v, omega = jnp.where(evading, v_e, v), jnp.where(evading, omega_e, omega)
        unsafe = jnp.where(evading, unsafe_e, unsafe)
        turn_dir = jnp.where(evading, 0.0, turn_dir)
    return Decision(action=action, v=v, omega=omega, unsafe=unsafe, arcs=arcs,
                    turn_dir=turn_dir, turn_acc=turn_acc, turn_xy=turn_xy, best_goal=best_goal,
                    progress_step=progress_step, recover_left=rec_left,
                    recover_heading=rec_heading, evade=evading, evade_left=ev_left,
                    evade_heading=ev_heading, ghosts=ghosts, escape_left=esc_left)


def _store_map(grid, local: bool):
    """The window map as `State` carries it: packed bits for a local square (on large maps it
    is most of a robot's state), the bool grid itself on the world's shape (small maps)."""
    return pack_map(grid) if local else grid


def window_map(state: State, world_shape, params):
    """bool ``[H_m, W_m]``: the state's window map (`State.perceived`, unpacked)."""
    (_, w), local = window_map_shape(params, world_shape)
    return unpack_map(state.perceived, w) if local else state.perceived


def step(world, state: State, params, tables=None) -> tuple[State, StepRecord]:
    """One ATCM control step of one episode (pure; see the module docstring).

    Args:
      world: one unbatched `World` (the truth: scanned, collision-checked, scored; never
        planned on).
      state: the episode's `State` before the step.
      params: `Params`.
      tables: the world's `scan.map_tables` (built once per map by the rollouts), or None
        (every grid crossing tested: the same ranges, slower on fine maps).
    Returns:
      ``(state, record)``: the `State` after the step (unchanged once the episode is over)
      and its `StepRecord`.
    """
    i32 = jnp.int32
    r = world.resolution
    pose, t = state.pose, state.t
    key, k_scan = jax.random.split(state.key)
    dyn_wait = hold_spawns(world, state.dyn_wait, pose, t, params)
    world = world.delayed(dyn_wait)     # the truth this step: appearances held back so far

    active = ~state.done
    pc = perceive(world, pose, t, k_scan, state.history,
                  window_map(state, world.occupancy.shape[-2:], params), state.window_center,
                  state.sub_target, state.step == 0, params, active=active,
                  tracks=state.tracks, map_offset=state.map_offset, memory=state.memory,
                  tables=tables)
    s, clusters, perc, history, perceived = (pc.scan, pc.clusters, pc.perception, pc.history,
                                             pc.perceived)
    center, target, new_window, pred = pc.window_center, pc.sub_target, pc.new_window, pc.pred
    K = params.max_clusters
    idx = jnp.clip(pred.step_index, 0, K - 1)
    dc = decide(pose, world.goal, state.step, state.omega, pc, state, params,
                world.occupancy.shape[-2:], r)
    action, v, omega, unsafe, arcs = dc.action, dc.v, dc.omega, dc.unsafe, dc.arcs
    turn_dir, turn_acc, turn_xy = dc.turn_dir, dc.turn_acc, dc.turn_xy
    best_goal, progress_step = dc.best_goal, dc.progress_step
    rec_left, rec_heading = dc.recover_left, dc.recover_heading
    origin = pc.map_origin
    new_pose, v, _, d_static, d_dyn, outcome = move(world, pose, t, state.step, v, omega,
                                                    pc.codes, params, unsafe=unsafe,
                                                    map_origin=origin)
    turn_dir, turn_acc = turn_update(new_pose, omega, turn_dir, turn_acc, turn_xy, params)
    t1 = t + params.dt
    R = params.robot_radius
    done = outcome != RUNNING

    # metrics against ground truth (never read by the robot)
    q = perception_quality(clusters, perc, s.hit, world, t)
    det_now = q.main_dynamic & q.moving_obstacle
    main = jnp.clip(q.main, 0, K - 1)
    threat_truth = jnp.where(pred.step_index >= 0, q.truth[idx], -1)
    step_i = state.step.astype(i32)
    new = State(
        t=t1, step=state.step + 1, pose=new_pose, v=v, omega=omega, done=done,
        outcome=outcome.astype(i32), steps_to_end=jnp.where(done, step_i + 1, 0).astype(i32),
        perceived=_store_map(perceived, window_map_shape(params, world.occupancy.shape[-2:])[1]),
        map_offset=pc.map_offset, window_center=center,
        sub_target=target,
        n_windows=state.n_windows + new_window.astype(i32), history=history, key=key,
        path_length=state.path_length + jnp.sqrt(jnp.sum((new_pose[:2] - pose[:2]) ** 2)),
        min_clear_static=jnp.minimum(state.min_clear_static, d_static - R),
        min_clear_dynamic=jnp.minimum(state.min_clear_dynamic, d_dyn - R),
        scenario_counts=state.scenario_counts.at[pred.step_scenario].add(1),
        action_counts=state.action_counts.at[action].add(1),
        wait_steps=state.wait_steps + (jnp.abs(v) <= 0).astype(i32),  # as `sim` counts
        overflow=state.overflow + clusters.overflow,
        n_clusters=state.n_clusters + q.n_clusters, n_correct=state.n_correct + q.n_correct,
        detected=state.detected | q.detected,
        first_detect=jnp.where((state.first_detect < 0) & q.detected, step_i,
                               state.first_detect),
        speed_err_sum=state.speed_err_sum + jnp.sum(q.speed_error),
        heading_err_sum=state.heading_err_sum + jnp.sum(q.heading_error),
        motion_count=state.motion_count + jnp.sum(q.motion_mask.astype(i32)),
        last_action=action, last_scenario=pred.step_scenario.astype(i32),
        turn_dir=turn_dir, turn_acc=turn_acc, turn_xy=turn_xy, best_goal=best_goal,
        progress_step=progress_step, recover_left=rec_left, recover_heading=rec_heading,
        evade_left=dc.evade_left, evade_heading=dc.evade_heading, escape_left=dc.escape_left,
        dyn_wait=dyn_wait, tracks=pc.tracks, memory=pc.memory, ghosts=dc.ghosts)
    # a finished episode stays exactly as it ended (the ring buffer, the largest part of the
    # state, was already left alone by history_push: a select over all of it is not free)
    frozen = jax.tree_util.tree_map(lambda a, b: jnp.where(active, a, b),
                                    new.replace(history=state.history), state)
    new = frozen.replace(history=history)
    rec = StepRecord(
        t=t, pose=pose, new_pose=new.pose, v=v, omega=omega, sub_target=target,
        window_center=center, new_window=new_window, scenario=pred.step_scenario.astype(i32),
        action=action, threat=pred.step_index.astype(i32), threat_truth=threat_truth,
        cross_point=pred.step_cross_point, mask=clusters.mask, label=perc.label,
        center=clusters.center, velocity=perc.velocity, truth=q.truth, det=det_now,
        det_speed=perc.speed[main], det_heading=perc.heading[main],
        arc=jnp.where(action == MORPHIN, arcs.best, -1).astype(i32),
        done=new.done, outcome=new.outcome, active=active,
        assoc=perc.assoc, n_points=clusters.n_points, evade=dc.evade)
    return new, rec


def rollout(world, params, key, num_steps: int = 400, record: bool = True):
    """Run one episode for `num_steps` control steps with `lax.scan`.

    Args:
      world: one unbatched `World`.
      params: `Params`, first bound to the world's resolution (`scan.bind_params`).
      key: a PRNG key ``[2]`` (scan noise and dropout).
      num_steps: control steps.
      record: return the trajectory.
    Returns:
      ``(final, traj)``: the final `State`, and a `StepRecord` with a leading ``[num_steps]``
      axis (None with ``record=False``). Steps after the end (success, collision, timeout)
      leave the state unchanged and are recorded with ``active`` False.
    """
    return _rollout(world, bind_params(world, params), key, num_steps=num_steps,
                    record=record)


@functools.partial(jax.jit, static_argnames=("num_steps", "record"))
def _rollout(world, params, key, num_steps: int = 400, record: bool = True):
    state = init_state(world, params, key)
    tables = map_tables(world, params)          # once per map, outside the time loop

    def body(st, _):
        nst, rec = step(world, st, params, tables)
        return nst, (rec if record else None)

    final, traj = jax.lax.scan(body, state, None, length=num_steps)
    return final, traj


def rollout_batch(worlds, params, keys, num_steps: int = 400, record: bool = False,
                  robots_per_call: int | None = None):
    """`rollout` of B episodes in lockstep (jitted; one resolution per batch).

    Args:
      worlds: a `World` batch, every leaf with a leading ``[B]`` axis (`World.stack`), or
        one ``[H, W]`` grid shared by all (`World.share_grid`).
      params: `Params` (numeric fields traced; shape fields static), bound to the worlds'
        resolution (`scan.bind_params`).
      keys: PRNG keys ``[B, 2]``, one per episode.
      num_steps: control steps (static).
      record: also return the trajectory (static; memory grows with B * num_steps).
      robots_per_call: n (a divisor of B, static): each control step runs the batch n
        robots at a time (`lax.map`), so the step's temporaries are those of n robots, not
        B (for large window maps; the same results, a little slower); B: the whole batch at
        once; None (default): `auto_robots_per_call` (the whole batch unless its window maps
        are large, e.g. 128 of 1024 robots on a 471-cell local map).
    Returns:
      ``(final, traj)``: the final `State` with leading ``[B]``, and the `StepRecord`
      trajectory ``[B, num_steps, ...]`` (as ``vmap(rollout)`` would give) or None.

    The batch axis is inside the time loop (a `lax.scan` of the vmapped step), not around it:
    vmapping a scan makes JAX trace its body several more times to find which carries are
    batched."""
    return rollout_batch_bound(worlds, bind_params(worlds, params), keys, num_steps=num_steps,
                          record=record, robots_per_call=robots_per_call)


#: `rollout_batch` without `robots_per_call` steps the batch in chunks when the step's
#: temporaries for the whole batch would exceed this many bytes (estimated from the window
#: map's cells, `TEMP_BYTES_PER_MAP_CELL`)
AUTO_CHUNK_BYTES = 512 * 2 ** 20
#: the step's XLA temporaries per cell of a robot's window map, in bytes (an upper estimate
#: from `memory_analysis` of the compiled rollout on a 471-cell local map: docs/performance.md)
TEMP_BYTES_PER_MAP_CELL = 12


def auto_robots_per_call(params, world_shape, B: int) -> int:
    """The robots per call `rollout_batch` uses when none is given (static): the whole batch
    B where its window maps (`window.window_map_shape` of `params` on `world_shape`) keep the
    step's temporaries within `AUTO_CHUNK_BYTES`, else the largest divisor of B that does; B
    if that divisor is below an eighth of the chunk that would fit (a batch of few divisors
    would otherwise step a robot or two at a time)."""
    (hm, wm), _ = window_map_shape(params, tuple(int(x) for x in world_shape))
    per_robot = hm * wm * TEMP_BYTES_PER_MAP_CELL
    if B * per_robot <= AUTO_CHUNK_BYTES:
        return B
    fit = max(1, AUTO_CHUNK_BYTES // per_robot)
    n = max(d for d in range(1, min(B, fit) + 1) if B % d == 0)
    return n if 8 * n >= fit else B


def _in_chunks(vstep, axes, tax, B: int, n: int):
    """`vstep` (the vmapped step) over the batch n robots at a time (`lax.map` over chunks
    sliced from the batch; a shared grid and shared tables are not sliced)."""
    if isinstance(n, bool) or not isinstance(n, (int, np.integer)) or n < 1 or B % n:
        raise ValueError(f"rollout_batch: robots_per_call must be a positive divisor of the "
                         f"batch {B}, got {n!r}")

    def run(worlds, st, params, tables):
        def one(i):
            take = lambda x: jax.lax.dynamic_slice_in_dim(x, i * n, n, 0)  # noqa: E731
            w = jax.tree_util.tree_map(lambda a, x: x if a is None else take(x), axes,
                                       worlds, is_leaf=lambda a: a is None)
            return vstep(w, jax.tree_util.tree_map(take, st), params,
                         tables if tax is None else take(tables))
        out = jax.lax.map(one, jnp.arange(B // n))
        return jax.tree_util.tree_map(lambda x: x.reshape((B,) + x.shape[2:]), out)
    return run


@functools.partial(jax.jit, static_argnames=("num_steps", "record", "robots_per_call"))
def rollout_batch_bound(worlds, params, keys, num_steps: int = 400, record: bool = False,
                        robots_per_call: int | None = None):
    """`rollout_batch` for `params` already bound to the worlds' resolution: the jitted
    function itself (``.lower(...).compile()`` ahead of time, as `evaluate` does)."""
    # vmap of the jitted step: its jaxpr is traced once, unbatched, then batched as a whole
    # (less tracing than batching every nested jnp call as it is traced)
    axes = World.batch_axes(worlds)            # a shared grid (World.share_grid) is not copied
    tables = map_tables(worlds, params)        # once per map (one for a shared grid)
    vstep = jax.vmap(jax.jit(step), in_axes=(axes, 0, None, tables_axis(tables)))
    B = keys.shape[0]
    if robots_per_call is None:
        robots_per_call = auto_robots_per_call(params, worlds.occupancy.shape[-2:], B)
    if robots_per_call != B:
        vstep = _in_chunks(vstep, axes, tables_axis(tables), B, robots_per_call)
    state = jax.vmap(init_state, in_axes=(axes, None, 0))(worlds, params, keys)

    def body(st, _):
        nst, rec = vstep(worlds, st, params, tables)
        return nst, (rec if record else None)

    final, traj = jax.lax.scan(body, state, None, length=num_steps)
    if record:
        traj = jax.tree_util.tree_map(lambda x: jnp.swapaxes(x, 0, 1), traj)
    return final, traj


# the un-jitted bodies (without the binding), for callers that jit a rollout themselves
rollout.__wrapped__ = _rollout.__wrapped__
rollout_batch.__wrapped__ = rollout_batch_bound.__wrapped__
