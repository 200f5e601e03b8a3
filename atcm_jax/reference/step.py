"""Reference closed loop: `atcm_jax.step` written as a plain Python loop over the reference
stages. No noise or dropout (the JAX rollout with noise_std = dropout = 0 is deterministic too).

`step_ref(world, state, params)` takes and returns a dict state; `rollout_ref` runs an episode.
A state may also be *forced* from a JAX trajectory (pose, window map, window) to compare one
step at a time, so that a single near-tie cannot make two whole episodes drift apart.
"""
from __future__ import annotations

import dataclasses
import math

import numpy as np

from .decision import (morphin_ref, near_occupied_ref, predict_ref, update_perceived_ref,
                       update_window_ref)
from .evasion import early_lag_ref, intrusion_ref
from .motion import dynamic_distance_ref, static_distance_ref, steer_ref, unicycle_ref
from .perception import (DYNAMIC_REF, NEW_REF, STATIC_REF, chain_ids_ref, chain_past_ref,
                         classify_ref, cluster_scan_ref)
from .scan import scan_ref
from .tracker import track_step_ref, tracks_init_ref

CONTINUE, WAIT, MORPHIN, BLOCKED = 0, 1, 2, 3
RUNNING, SUCCESS, COLLISION, TIMEOUT = 0, 1, 2, 3


def window_map_ref(params, world_shape):
    """((H_m, W_m), local, map params, map cell or None) of the window map
    (atcm_jax.window.window_frame): a local square of `local_map_half` cells each side of
    its centre cell, on cells of ``window_cell`` where that is coarser than the map."""
    h, w = (int(x) for x in world_shape)
    coarse = params.window_cell is not None and float(params.window_cell) > float(
        params.resolution)
    pm = params.for_resolution(float(params.window_cell)) if coarse else params
    m = 2 * pm.local_map_half + 1
    # 'auto': local where the square has fewer cells (its own) than the world
    local = params.window_map == "local" or (params.window_map == "auto" and m * m < h * w)
    if not local:
        return (h, w), False, params, None
    return (m, m), True, pm, (float(pm.resolution) if coarse else None)


def map_offset_ref(center, origin, r, params):
    """Cell (ix, iy), on the window map's grid of cell `r` aligned with the world's origin,
    of a local map's cell (0, 0), the map centred on `center`'s cell."""
    c = np.asarray(center, np.float32)
    return np.array([math.floor((float(c[k]) - float(origin[k])) / r + 0.5)
                     - params.local_map_half for k in range(2)], np.int64)


def shift_map_ref(grid, offset, new_offset):
    """A local map moved from `offset` to `new_offset`: overlap kept, the rest unknown."""
    hm, wm = grid.shape
    out = np.zeros_like(grid)
    for iy in range(hm):
        for ix in range(wm):
            sx, sy = ix + new_offset[0] - offset[0], iy + new_offset[1] - offset[1]
            if 0 <= sx < wm and 0 <= sy < hm:
                out[iy, ix] = grid[sy, sx]
    return out


def outside_ref(offset, map_shape, world_shape, scale=1.0):
    """Cells of a local map whose centre is outside every cell of the world (`scale`: the
    map's cell over the world's)."""
    hm, wm = map_shape
    h, w = world_shape
    out = np.zeros((hm, wm), bool)
    f32 = np.float32
    for iy in range(hm):
        for ix in range(wm):
            wx, wy = offset[0] + ix, offset[1] + iy
            if scale != 1.0:
                wx = math.floor(float(f32(f32(wx) * f32(scale)) + f32(0.5)))
                wy = math.floor(float(f32(f32(wy) * f32(scale)) + f32(0.5)))
            out[iy, ix] = not (0 <= wx < w and 0 <= wy < h)
    return out


def init_state_ref(world, params) -> dict:
    start = np.asarray(world.start, np.float32).astype(float)
    params = params.for_resolution(float(np.float32(world.resolution)))
    shape, local, pm, cell = window_map_ref(params, np.asarray(world.occupancy).shape)
    origin = np.asarray(world.origin, np.float32).astype(float)
    r = float(np.float32(world.resolution if cell is None else cell))
    offset = map_offset_ref(start[:2], origin, r, pm) if local else np.zeros(2, np.int64)
    return dict(t=0.0, step=0, pose=start, done=False, outcome=RUNNING,
                perceived=np.zeros(shape, bool), map_offset=offset,
                window_center=start[:2].copy(), sub_target=start[:2].copy(), history=[],
                turn_dir=0.0, turn_acc=0.0, turn_xy=start[:2].copy(),
                best_goal=math.hypot(*(start[:2] - np.asarray(world.goal, np.float32))),
                progress_step=0, recover_left=0, recover_heading=0.0)


def safety_stop_ref(cand, pose, perceived, origin, r, params):
    """The safety layer (`step.safety_stop`): the move to `cand` ends within R + margin / 2
    of a perceived cell although `pose` is not (soft), or within R + safety_hard_m of one at
    all (hard, when safety_hard_m > 0)."""
    guard = float(np.float32(params.robot_radius)) + 0.5 * float(np.float32(params.margin))
    soft = near_occupied_ref(cand[:2], perceived, origin, r, guard) and \
        not near_occupied_ref(pose[:2], perceived, origin, r, guard)
    hard_m = float(np.float32(params.safety_hard_m))
    hard = hard_m > 0 and near_occupied_ref(
        cand[:2], perceived, origin, r, float(np.float32(params.robot_radius)) + hard_m)
    return soft or hard


def hold_spawns_ref(world, wait, pose, t, params):
    """`step.hold_spawns`, obstacle by obstacle: the appearance waits ``[D]`` (s) after this
    step's check."""
    D = int(np.asarray(world.dyn_mask).shape[-1])
    wait = np.zeros(D, np.float32) if wait is None else np.array(wait, np.float32)
    f32 = np.float32
    dt, gap = f32(params.dt), f32(params.spawn_hold)
    for k in range(D):
        if not bool(world.dyn_mask[k]) or gap < 0:
            continue
        t_on = f32(f32(world.dyn_t_on[k]) + wait[k])
        if not (t_on > f32(t) and t_on <= f32(f32(t) + dt)):
            continue
        sx, sy = (float(v) for v in np.asarray(world.dyn_size[k], np.float32))
        extent = math.hypot(sx, sy) if int(world.dyn_kind[k]) == 1 else sx
        x, y = (float(v) for v in np.asarray(world.dyn_pos[k], np.float32))
        if math.hypot(x - pose[0], y - pose[1]) < float(params.robot_radius) + extent + float(gap):
            wait[k] = f32(wait[k] + dt)
    return wait


def _as_numpy(world):
    """The world with NumPy arrays (the loops below index it element by element, which on
    device arrays costs a dispatch each)."""
    return world.replace(**{f.name: np.asarray(getattr(world, f.name))
                            for f in dataclasses.fields(world)
                            if hasattr(getattr(world, f.name), "__array__")})


def step_ref(world, state: dict, params, contact_samples: int = 201):
    """One ATCM step (see atcm_jax.step.step). Returns (new state, record dict)."""
    if state["done"]:
        return state, dict(active=False)
    world = _as_numpy(world)
    origin = np.asarray(world.origin, np.float32).astype(float)
    r = float(np.float32(world.resolution))
    goal = np.asarray(world.goal, np.float32).astype(float)
    pose, t = np.asarray(state["pose"], float), float(state["t"])
    # the simulator holds back what would appear beside the robot (Params.spawn_hold)
    wait = hold_spawns_ref(world, state.get("dyn_wait"), pose, t, params)
    world = _as_numpy(world.delayed(np.asarray(wait, np.float32)))
    ranges, hits = scan_ref(world, pose, t, params)
    cur = cluster_scan_ref(ranges, pose, origin, float(params.ref_cell), params)  # ref grid
    lag = int(round(float(params.T) / float(params.dt)))
    hist = state["history"]
    prev = hist[-lag] if len(hist) >= lag else None
    mid = hist[-(lag // 2)] if 1 <= lag // 2 <= len(hist) else None
    if getattr(params, "assoc_chain", False):             # chains of step-to-step pairs
        last = hist[-1] if hist else dict(mask=np.zeros(0, bool))
        older = [(hist[-g], True) for g in range(2, getattr(params, "chain_gap", 1) + 1)
                 if g <= len(hist)]
        ids, _ = chain_ids_ref(cur, last, bool(hist), state.get("pushes", 0), params,
                               older=older)
        cur = dict(cur, chain=ids)
    past = None
    if getattr(params, "assoc_chain", False) and getattr(params, "chain_young", "new") in ("chain",
                                                                                       "own"):
        past = chain_past_ref(cur, hist, params)
    intruding = None
    if getattr(params, "chain_override", False) and \
            getattr(params, "chain_override_by", "place") == "intrusion":
        el = early_lag_ref(params)
        if len(hist) >= el:
            old = hist[-el]
            _, intruding = intrusion_ref(cur["points"], cur["valid"], cur["beam_cluster"],
                                         cur["n_points"], cur["mask"], old["pose"],
                                         old["ranges"], True, params)
        else:
            intruding = np.zeros(len(cur["mask"]), bool)
    perc = classify_ref(cur, prev, prev is not None, params, mid=mid, chain_past=past,
                        intruding=intruding)
    tracks = state.get("tracks")
    if getattr(params, "tracker", "none") != "none":              # the Kalman tracker
        if tracks is None:
            tracks = tracks_init_ref(params)
        tracks, vel, speed, heading, _, _ = track_step_ref(tracks, cur, perc, params)
        perc = dict(perc, velocity=vel, speed=speed, heading=heading)
    snap = dict(cur, velocity=perc["velocity"], dynamic=perc["label"] == DYNAMIC_REF,
                static=perc["label"] == STATIC_REF,
                # as the ring buffer keeps them (float16)
                ranges=np.asarray(ranges, np.float16).astype(float))
    history = (hist + [snap])[-params.history_len:]

    beam_label = np.where(cur["beam_cluster"] >= 0,
                          perc["label"][np.clip(cur["beam_cluster"], 0, None)],
                          np.where(cur["valid"], NEW_REF, -1))
    world_origin, world_r, world_params = origin, r, params
    world_shape = np.asarray(world.occupancy).shape
    _, local, pm, cell = window_map_ref(params, world_shape)
    # the window map's grid: cell mr, parameters pm (counts on its grid)
    mr = r if cell is None else float(np.float32(cell))
    scale = 1.0 if cell is None else cell / float(params.resolution)
    offset = np.asarray(state.get("map_offset", np.zeros(2)), np.int64)
    f32 = np.float32
    frame = lambda off: np.array([float(f32(f32(origin[k]) + f32(f32(off[k]) * f32(mr))))  # noqa: E731
                                  for k in range(2)])
    perceived = update_perceived_ref(state["perceived"], pose, ranges, beam_label,
                                     frame(offset), mr, pm)
    if local:
        # the local window map: forget what lies outside the world, then follow the window
        perceived = perceived & ~outside_ref(offset, perceived.shape, world_shape, scale)
        c0 = np.asarray(state["window_center"], float)
        t0 = np.asarray(state["sub_target"], float)
        rho = float(np.float32(params.window_radius))
        tol = float(np.float32(params.goal_tol))
        due = (state["step"] == 0 or math.hypot(*(pose[:2] - t0)) <= tol
               or math.hypot(*(pose[:2] - c0)) > rho / 2)
        if due:
            new_offset = map_offset_ref(pose[:2], origin, mr, pm)
            perceived = shift_map_ref(perceived, offset, new_offset)
            offset = new_offset
        known = perceived | outside_ref(offset, perceived.shape, world_shape, scale)
    else:
        known = perceived
    state_perceived = perceived
    # every window-map query below reads the map in its own frame
    perceived, origin, r, params = known, frame(offset), mr, pm
    center, target, new_window = update_window_ref(
        state["window_center"], state["sub_target"], pose, goal, perceived, origin, r, params,
        force=state["step"] == 0)
    center, target = np.asarray(center, float), np.asarray(target, float)

    dist_target = math.hypot(target[0] - pose[0], target[1] - pose[1])
    at_goal = bool(np.all(np.asarray(target, np.float32) == np.asarray(goal, np.float32)))
    v_max, dt = float(params.v_max), float(params.dt)
    horizon = min(float(params.horizon), dist_target / v_max + dt) if at_goal else None
    pp = params if horizon is None else params.replace(horizon=horizon)
    pred = predict_ref(pose, target, cur["center"], cur["radius"], perc["velocity"],
                       perc["label"], cur["mask"], pp)
    action = pred["step_action"]
    heading_target = math.atan2(target[1] - pose[1], target[0] - pose[0])
    heading = heading_target
    arc = -1
    turn_dir = float(state.get("turn_dir", 0.0))
    commit_on = float(params.turn_commit_deg) > 0

    def arcs():
        k = max(pred["step_index"], 0)
        dyn = cur["mask"] & (perc["label"] == DYNAMIC_REF)
        def fan(p):
            return morphin_ref(pose, cur["center"][k], target, perceived, origin, r,
                               cur["center"], cur["radius"], perc["velocity"], dyn, p,
                               max_dynamic=params.max_dynamic,
                               check_dist=dist_target if at_goal else None)
        m = fan(params)
        rule = getattr(params, "fallback_rule", "blocked")
        cheaper = (rule == "cheaper"
                   # 'cheaper_calm': no cluster DYNAMIC in the buffer's scans, this one's too
                   or (rule == "cheaper_calm" and not any(
                       bool(np.any(np.asarray(s["dynamic"]) & np.asarray(s["mask"])))
                       for s in history)))
        if params.arc_fallback and (m["blocked"] or cheaper):
            # Params.arc_fallback: the paper's fan blocked (or, fallback_rule 'cheaper' or a
            # calm 'cheaper_calm', costlier than the second fan's best), a tighter one checked
            # nearer
            m2 = fan(params.fallback_fan())
            best = lambda f: min(f["cost"])                          # noqa: E731
            if not m2["blocked"] and (m["blocked"] or best(m2) < best(m)):
                m = m2
        return m

    def turn_heading(m):
        """Blocked: turn in place; the committed side, else keep turning the same way, else
        the side whose arc stays free longest."""
        if turn_dir != 0:
            sign = turn_dir
        elif state.get("last_action") == BLOCKED and state.get("omega", 0.0) != 0.0:
            sign = math.copysign(1.0, state["omega"])
        else:
            sign = m["turn_sign"]
        return pose[2] + sign * float(params.omega_max) * float(params.dt)

    m = None
    if action == MORPHIN:
        m = arcs()
        if m["blocked"]:
            action = BLOCKED
            heading = turn_heading(m)
        else:
            arc = m["best"]
            if params.arc_axis == "heading":      # follow the arc's curvature this step
                heading = pose[2] + m["steer_kappa"] * float(params.v_max) * float(params.dt)
            else:
                heading = m["steer_heading"]
    speed = min(v_max, dist_target / dt) if at_goal else v_max
    if action in (WAIT, BLOCKED):
        speed = 0.0
    if dist_target <= 1e-6 and action == CONTINUE:
        heading = pose[2]
    v, omega = steer_ref(pose, heading, speed, params)
    cand = unicycle_ref(pose, v, omega, dt)
    unsafe = safety_stop_ref(cand, pose, perceived, origin, r, params)
    # livelock rule: a continue / Morphin step that cannot translate turns in place as a blocked
    # step when the safety layer stopped it (safety_feedback) or a turn is committed
    if action in (CONTINUE, MORPHIN) and (
            (params.safety_feedback and unsafe)
            or (commit_on and turn_dir != 0
                and (unsafe or v < float(np.float32(params.turn_commit_creep))
                     * float(np.float32(params.v_max))))):
        action, arc, unsafe = BLOCKED, -1, False
        v, omega = steer_ref(pose, turn_heading(m if m is not None else arcs()), 0.0, params)
    # progress monitor (progress_s > 0): no approach to the goal by progress_m for
    # progress_s starts a recovery drive toward the freest direction of the window map, in
    # the steps that no dynamic obstacle decides (scenarios 0 to 3)
    step_i = state["step"]
    best = float(state.get("best_goal", math.inf))
    since = int(state.get("progress_step", 0))
    rec_left = int(state.get("recover_left", 0))
    rec_heading = float(state.get("recover_heading", 0.0))
    d_goal = math.hypot(pose[0] - goal[0], pose[1] - goal[1])
    if d_goal < best - float(params.progress_m):
        best, since = d_goal, step_i
    if float(params.progress_s) > 0 and rec_left <= 0 and \
            step_i - since >= round(float(params.progress_s) / dt):
        rec_left = round(float(params.recover_s) / dt)
        rec_heading = freest_heading_ref(pose, goal, perceived, origin, r, params)
        since = step_i
    if rec_left > 0 and pred["step_scenario"] < 4:
        action, arc = CONTINUE, -1
        v, omega = steer_ref(pose, rec_heading, v_max, params)
        cand = unicycle_ref(pose, v, omega, dt)
        unsafe = safety_stop_ref(cand, pose, perceived, origin, r, params)
        rec_left = 0 if unsafe else rec_left - 1
        turn_dir = 0.0                 # a recovery drops a committed turn
    if unsafe:
        v = 0.0                    # safety layer: no translation into a perceived cell's reach
    new_pose = unicycle_ref(pose, v, omega, dt)
    # committed turn: begins at a blocked step, ends after turn_commit_deg (net) or
    # turn_commit_m of translation from where it began
    turn_acc = float(state.get("turn_acc", 0.0))
    turn_xy = np.asarray(state.get("turn_xy", pose[:2]), float)
    if commit_on and action == BLOCKED and turn_dir == 0:
        turn_dir, turn_acc, turn_xy = math.copysign(1.0, omega), 0.0, pose[:2].copy()
    turn_acc += turn_dir * omega * dt
    if turn_dir != 0 and (
            turn_acc >= math.radians(float(params.turn_commit_deg)) - 1e-3
            or math.hypot(*(new_pose[:2] - turn_xy)) >= float(params.turn_commit_m)):
        turn_dir, turn_acc = 0.0, 0.0

    R = float(params.robot_radius)
    d_static = static_distance_ref(world.occupancy, world_origin, world_r, pose[:2],
                                   new_pose[:2],
                                   samples=contact_samples)
    d_dyn = float(np.min(dynamic_distance_ref(world, pose[:2], new_pose[:2], t, t + dt,
                                              samples=contact_samples)))
    collided = d_static <= R or d_dyn <= R
    reached = math.hypot(new_pose[0] - goal[0], new_pose[1] - goal[1]) <= float(params.goal_tol)
    timeout = state["step"] + 1 >= int(params.max_steps)
    outcome = COLLISION if collided else SUCCESS if reached else TIMEOUT if timeout else RUNNING
    new = dict(t=t + dt, step=state["step"] + 1, pushes=state.get("pushes", 0) + 1,
               pose=new_pose, done=outcome != RUNNING,
               last_action=action, omega=omega, turn_dir=turn_dir, turn_acc=turn_acc,
               turn_xy=turn_xy, best_goal=best, progress_step=since, recover_left=rec_left,
               recover_heading=rec_heading,
               outcome=outcome, perceived=state_perceived, map_offset=offset,
               window_center=center, sub_target=target,
               history=history, tracks=tracks, dyn_wait=wait)
    rec = dict(active=True, t=t, pose=pose, new_pose=new_pose, sub_target=target,
               window_center=center, new_window=bool(new_window),
               scenario=int(pred["step_scenario"]), action=int(action),
               threat=int(pred["step_index"]), arc=int(arc), label=perc["label"],
               mask=cur["mask"], center=cur["center"], perceived=state_perceived,
               map_offset=offset, outcome=outcome,
               d_static=d_static, d_dyn=d_dyn)
    return new, rec


def freest_heading_ref(pose, goal, perceived, origin, r, params, n=16, per_cell=2):
    """Recovery direction (atcm_jax.step.freest_heading): of n directions evenly spaced from
    the one to the goal, the one whose straight line keeps clearance R + margin from the
    window map for the most samples (every 1/per_cell reference cell, ref_cell, up to rw r);
    ties to the smaller angular offset from the goal direction, counter-clockwise first."""
    grid = np.asarray(perceived, bool)
    clear = float(np.float32(params.robot_radius)) + float(np.float32(params.margin))
    S = per_cell * max(1, math.ceil(params.window_radius / params.ref_cell - 1e-6))  # 2 x 8
    rho = params.rw * r
    phig = math.atan2(goal[1] - pose[1], goal[0] - pose[0])
    occupied = [(ix, iy) for iy in range(grid.shape[0]) for ix in range(grid.shape[1])
                if grid[iy, ix]]
    order = [0]
    for off in range(1, n // 2 + 1):
        order += [off] if off == n - off else [off, n - off]
    best_k, best_free = 0, -1
    for k in order:                        # rank order: the first maximum wins the tie
        phi = phig + 2 * math.pi * k / n
        free = 0
        for i in range(1, S + 1):
            s = rho * i / S
            if near_occupied_ref((pose[0] + s * math.cos(phi), pose[1] + s * math.sin(phi)),
                                 grid, origin, r, clear, occupied):
                break
            free += 1
        if free > best_free:
            best_k, best_free = k, free
    return phig + 2 * math.pi * best_k / n


def rollout_ref(world, params, num_steps: int):
    """Free-running reference episode: list of step records (inactive ones after the end)."""
    state = init_state_ref(world, params)
    recs = []
    for _ in range(num_steps):
        state, rec = step_ref(world, state, params)
        recs.append(rec)
    return state, recs
