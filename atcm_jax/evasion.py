"""Evasion of what the robot cannot outwait (issue 15; beyond the paper, ``Params.evade``).

The paper's answers to a moving obstacle are to go on, to wait, or to follow a Morphin arc.
None of them helps when the obstacle comes at the robot itself: waiting lets it arrive, and
the arcs, which all start tangent to the line to the obstacle, stay inside its swept path
(every arc is blocked, and a blocked robot stands). Two rules, both on what the robot
perceived:

* **early motion** (`early_motion`): a cluster is NEW for the T s before Eq. 12-15 can call
  it dynamic; but the ring buffer already holds the scan ``early_lag`` steps back (T/4).
  A NEW cluster whose nearest non-STATIC cluster there (within ``obstacle_v_max * dt_e +
  assoc_slack``, ``dt_e`` the lag in seconds) lies at least ``early_speed * dt_e`` away is
  moving, at ``(Z - Z_prev) / dt_e`` (centres are in the world frame, so the robot's own motion
  is already taken out). The label stays NEW: the estimate feeds only this rule.
* **evasion** (`evade`): the moving obstacles (DYNAMIC clusters at their Eq. 13-15 velocity,
  early-moving NEW ones at theirs) are extrapolated at constant velocity for ``evade_steps``
  control steps. The step's planned command, held, gives a path; its clearance is the least
  ``|q(t) - (Z + v t)| - R_s`` over the steps and obstacles (``R_s = R + radius + margin``, as
  §6). If it is negative (the plan meets a mover), ``evade_directions`` headings evenly spaced
  round the robot and standing still are scored the same way, each path driven as the
  controller would (turn within omega_max, v_max cos of the remaining error) and stopped where
  the safety layer would stop it on the window map. The robot takes the safe candidate
  (clearance >= ``evade_margin``) whose heading is nearest the goal's, else standing if that is
  safe, else the candidate of largest clearance, and only if it beats the plan. With
  ``evade_tail_s`` > 0 a candidate is judged as well standing at its path's end for that long
  after the horizon (`end_clearance`): fleeing along a faster mover's path is not safe.

Pure JAX, one robot (``vmap`` adds the batch); the NumPy reference is
`atcm_jax.reference.evasion`.
"""
from __future__ import annotations

from typing import Any, NamedTuple

import jax
import jax.numpy as jnp
import numpy as np

from . import classification as cls
from .geometry import wrap_angle
from .motion import steer, steer_reversible
from .window import near_hard_guard, near_occupied_xy

__all__ = ["IMPROVE_M", "early_lag", "early_motion", "intrusion", "path_clearance",
           "candidate_paths", "planned_path", "evade", "hold", "escape", "Ghosts", "ghosts_on",
           "ghosts_init", "in_view", "ghosts_now", "ghosts_store", "end_clearance"]

#: least clearance gain (m) for the evasion rule to take over from the plan
IMPROVE_M = 1e-3

# the early-motion lag and the intrusion test are perception (atcm_jax.classification); they
# are named here too, where the evasion rule reads them
early_lag = cls.early_lag
intrusion = cls.intrusion


def early_motion(center, label, mask, prev, prev_valid, params, speed=None):
    """Velocities of the NEW clusters that move (module docstring) by at least `speed` m/s
    (default ``params.early_speed``; 0: none).

    Args:
      center: float32 ``[K, 2]``, this scan's cluster centres; label: int32 ``[K]``;
      mask: bool ``[K]``.
      prev: the `classification.Snapshot` ``early_lag`` steps back; prev_valid: bool ``[]``.
    Returns:
      ``(velocity [K, 2], moving bool [K])`` (velocity 0 where not moving).
    """
    f32 = jnp.float32
    speed = jnp.asarray(params.early_speed if speed is None else speed, f32)
    dt_e = early_lag(params).astype(f32) * jnp.asarray(params.dt, f32)
    dx = center[:, 0, None] - prev.center[None, :, 0]                            # [K, K']
    dy = center[:, 1, None] - prev.center[None, :, 1]
    d2 = dx * dx + dy * dy              # x and y apart: vectorises (see `path_clearance`)
    ok = prev.mask & ~prev.static
    d2 = jnp.where(ok[None, :], d2, jnp.inf)
    j = jnp.argmin(d2, axis=1)
    best = jnp.take_along_axis(d2, j[:, None], 1)[:, 0]
    gate = params.obstacle_v_max * dt_e + params.assoc_slack
    step = jnp.sqrt(jnp.where(jnp.isfinite(best), best, 0.0))
    moving = (mask & (label == cls.NEW) & jnp.asarray(prev_valid, bool)
              & (best <= gate * gate) & (step >= speed * dt_e) & (speed > 0))
    vel = (center - prev.center[j]) / dt_e
    return jnp.where(moving[:, None], vel, 0.0).astype(f32), moving


def path_clearance(q, t, z, vz, radius, mask, params):
    """Least clearance of robot positions `q` ``[N, C, 2]`` at times `t` ``[N]`` to the
    obstacles ``z + vz t`` (``[M, 2]`` each, `mask` ``[M]``): ``min |q - z(t)| - R_s``,
    ``R_s = R + radius + margin``, per candidate ``[C]`` (+inf without obstacles)."""
    # x and y apart, the least squared distance over time first and one square root per
    # (candidate, obstacle): the same values (sqrt is monotonic), but a trailing axis of 2
    # keeps XLA:CPU from vectorising the [N, C, M] loop (4-5x slower, most of the step)
    zx = z[None, :, 0] + vz[None, :, 0] * t[:, None]                              # [N, M]
    zy = z[None, :, 1] + vz[None, :, 1] * t[:, None]
    dx = q[:, :, 0, None] - zx[:, None, :]                                         # [N, C, M]
    dy = q[:, :, 1, None] - zy[:, None, :]
    d2 = jnp.min(dx * dx + dy * dy, axis=0)                                        # [C, M]
    rs = params.robot_radius + radius + params.margin
    gap = jnp.where(mask[None, :], jnp.sqrt(d2) - rs[None, :], jnp.inf)
    return jnp.min(gap, axis=1)


def end_clearance(ends, t0, t1, z, vz, radius, mask, params):
    """Least clearance of a robot standing at `ends` ``[C, 2]`` from time `t0` to `t1` to the
    obstacles ``z + vz t`` (``[M, 2]`` each, `mask` ``[M]``): ``min |e - z(t)| - R_s`` per
    candidate ``[C]`` (+inf without obstacles). Closed form: each obstacle's nearest approach
    to ``e``, its time clamped to ``[t0, t1]`` (``Params.evade_tail_s``)."""
    px = ends[:, 0, None] - z[None, :, 0]                                          # [C, M]
    py = ends[:, 1, None] - z[None, :, 1]
    vx, vy = vz[None, :, 0], vz[None, :, 1]
    v2 = vx * vx + vy * vy
    ts = jnp.where(v2 > 0, (px * vx + py * vy) / jnp.where(v2 > 0, v2, 1.0), t0)
    ts = jnp.clip(ts, t0, t1)
    dx, dy = px - vx * ts, py - vy * ts
    rs = params.robot_radius + radius + params.margin
    gap = jnp.where(mask[None, :], jnp.sqrt(dx * dx + dy * dy) - rs[None, :], jnp.inf)
    return jnp.min(gap, axis=1)


def _judged(score, ends, t, center, velocity, radius, moving, params):
    """`score` ``[C]`` (the paths' clearance over the horizon `t`) with the stand at each
    path's end `ends` ``[C, 2]`` for ``evade_tail_s`` after it (unchanged where that is 0)."""
    tail_s = jnp.asarray(params.evade_tail_s, jnp.float32)
    tail = end_clearance(ends, t[-1], t[-1] + tail_s, center, velocity, radius, moving,
                         params)
    return jnp.where(tail_s > 0, jnp.minimum(score, tail), score)


def candidate_paths(pose, headings, codes, origin, r, params, map_params, n_steps: int,
                    reverse: bool = False):
    """Positions ``[n_steps, C, 2]`` of the robot steering to each heading ``[C]`` (the
    controller's `steer` at v_max, `unicycle` moves; with `reverse`, `steer_reversible`:
    backing toward a heading behind), each path stopping for good where the
    safety layer would stop it on the window map (`codes`, of `map_params`' grid): its soft
    guard, and with ``params.evade_guard == "hard"`` its hard guard too."""
    ctrl = steer_reversible if reverse else steer
    C = headings.shape[0]
    reach = map_params.clear_cells
    guard = params.robot_radius + 0.5 * params.margin

    def near(px, py):
        return near_occupied_xy(px, py, codes, origin, r, guard, reach)

    def body(c, _):
        # near_x: the safety layer's test at x, carried from the step before (x is either
        # that step's end or, once stopped, its start), so each step tests one point; x and
        # y apart (a trailing axis of 2 does not vectorise, see `path_clearance`)
        px, py, th, stopped, near_x = c
        v, om = ctrl(jnp.stack([px, py, th], -1), headings, params.v_max, params)
        th1 = wrap_angle(th + om * params.dt)
        px1 = px + (v * params.dt) * jnp.cos(th1)
        py1 = py + (v * params.dt) * jnp.sin(th1)
        near_x1 = near(px1, py1)
        # `step.safety_stop` of the move x -> x1: the soft guard, and the hard one (which
        # stops a step ending in its band wherever it began) where evade_guard models it
        stopped = stopped | (near_x1 & ~near_x)
        if params.evade_guard == "hard":
            stopped = stopped | near_hard_guard(px1, py1, codes, origin, r, params, reach)
        px1 = jnp.where(stopped, px, px1)
        py1 = jnp.where(stopped, py, py1)
        near_x = jnp.where(stopped, near_x, near_x1)
        return (px1, py1, th1, stopped, near_x), (px1, py1)

    init = (jnp.broadcast_to(pose[0], (C,)), jnp.broadcast_to(pose[1], (C,)),
            jnp.broadcast_to(pose[2], (C,)), jnp.zeros(C, bool),
            jnp.broadcast_to(near(pose[0], pose[1]), (C,)))
    _, (qx, qy) = jax.lax.scan(body, init, None, length=n_steps)
    return jnp.stack([qx, qy], -1)


def planned_path(pose, v, omega, params, n_steps: int):
    """Positions ``[n_steps, 1, 2]`` of the robot holding the command ``(v, omega)``."""
    k = jnp.arange(1, n_steps + 1, dtype=jnp.float32)
    th = pose[2] + omega * params.dt * k
    step = v * params.dt * jnp.stack([jnp.cos(th), jnp.sin(th)], -1)              # [N, 2]
    return (pose[:2] + jnp.cumsum(step, 0))[:, None, :]


def _fan(pose, goal, J: int):
    """``J`` headings evenly spaced from the goal's ``[J]``, and the rank of each by its
    angular offset from it ``[J]`` (0 the goal's own, counter-clockwise first on a tie, as
    `step.freest_heading` ranks)."""
    f32 = jnp.float32
    to_goal = goal - pose[:2]
    phi_goal = jnp.arctan2(to_goal[1], to_goal[0])
    headings = (phi_goal + jnp.asarray(2 * np.pi * np.arange(J) / J, f32)).astype(f32)
    k = np.arange(J)
    return headings, jnp.asarray(2 * np.minimum(k, J - k) + (k > J // 2))


def evade(pose, v, omega, goal, center, radius, velocity, moving, codes, origin, r, params,
          map_params, plan_heading=None):
    """The evasion rule (module docstring) for the step's command ``(v, omega)``.

    Args:
      pose: float32 ``[3]``; v, omega: the planned command (the safety layer's stop applied);
      goal: ``[2]``; center, radius, velocity: the clusters' ``[K, 2]``, ``[K]``, ``[K, 2]``;
      moving: bool ``[K]``, the movers to evade; codes, origin, r: the window map's
      neighbourhood codes and frame; map_params: `Params` of its grid;
      plan_heading: float32 ``[]``, the heading the plan steers to (NaN: none, the command is
      held), read with ``params.evade_plan == "steered"``.
    Returns:
      ``(evading bool [], v, omega, heading)``: whether the rule takes over, and then its
      command (heading: the candidate's, NaN for standing still).
    """
    f32 = jnp.float32
    N, J = params.evade_steps, params.evade_directions
    t = (jnp.arange(1, N + 1, dtype=f32) * params.dt)
    q_plan = planned_path(pose, v, omega, params, N)
    if params.evade_plan == "steered" and plan_heading is not None:
        # a step that turns toward the plan's heading leads where the controller takes it,
        # not round the circle of its held command (which would call the turn safe and let
        # the next step turn back: evade / continue alternating)
        steered = candidate_paths(pose, jnp.nan_to_num(plan_heading)[None], codes, origin, r,
                                  params, map_params, N)
        q_plan = jnp.where(jnp.isfinite(plan_heading), steered, q_plan)
    plan = path_clearance(q_plan, t, center, velocity, radius, moving, params)[0]
    headings, rank = _fan(pose, goal, J)        # rank: nearest the goal's first
    q = candidate_paths(pose, headings, codes, origin, r, params, map_params, N,
                        reverse=params.evade_reverse)
    stand = jnp.broadcast_to(pose[:2], (N, 1, 2))
    score = path_clearance(jnp.concatenate([q, stand], 1), t, center, velocity, radius,
                           moving, params)                                         # [J + 1]
    # which candidate: judged with the stand after the horizon (evade_tail_s); whether the
    # rule acts: on the horizon's clearance, as the plan's
    ends = jnp.concatenate([q[-1], pose[None, :2]], 0)                             # [J + 1, 2]
    judged = _judged(score, ends, t, center, velocity, radius, moving, params)
    safe = judged >= params.evade_margin
    if params.evade_rank == "turn":
        # the safe heading the robot turns least to reach (it moves sooner), then the goal's
        turn = jnp.abs(wrap_angle(headings - pose[2]))
        if params.evade_reverse:
            turn = jnp.minimum(turn, np.pi - turn)
        least = jnp.min(jnp.where(safe[:J], turn, jnp.inf))
        pick_safe = jnp.argmin(jnp.where(safe[:J] & (turn <= least), rank, 4 * J))
    else:
        pick_safe = jnp.argmin(jnp.where(safe[:J], rank, 4 * J))
    choice = jnp.where(jnp.any(safe[:J]), pick_safe,
                       jnp.where(safe[J], J, jnp.argmax(judged))).astype(jnp.int32)
    # an improvement of at least IMPROVE_M: standing, scored as a candidate, equals a standing
    # plan up to rounding, which must not decide (the record would differ across batches)
    evading = (plan < 0) & (score[choice] > plan + IMPROVE_M)
    heading = jnp.where(choice < J, headings[jnp.minimum(choice, J - 1)], jnp.nan)
    ctrl = steer_reversible if params.evade_reverse else steer
    ve, oe = ctrl(pose, headings[jnp.minimum(choice, J - 1)], params.v_max, params)
    ve = jnp.where(choice < J, ve, 0.0)
    oe = jnp.where(choice < J, oe, 0.0)
    return evading, jnp.where(evading, ve, v), jnp.where(evading, oe, omega), heading


class Ghosts(NamedTuple):
    """Movers out of view (``Params.evade_persist_s``), at the time of the step that stored
    them: ``center`` / ``velocity`` float32 ``[G, 2]``, ``radius`` float32 ``[G]``, ``left``
    int32 ``[G]`` (steps each may still persist; 0: an empty slot)."""
    center: Any
    velocity: Any
    radius: Any
    left: Any


def ghosts_on(params) -> bool:
    """Whether the step keeps movers out of view (static: evasion on, ``ghost_slots`` > 0)."""
    return bool(params.evade) and params.ghost_slots > 0


def ghosts_init(params) -> Ghosts:
    G = params.ghost_slots
    f32 = jnp.float32
    return Ghosts(center=jnp.zeros((G, 2), f32), velocity=jnp.zeros((G, 2), f32),
                  radius=jnp.zeros(G, f32), left=jnp.zeros(G, jnp.int32))


def in_view(pose, z, params):
    """Whether points `z` ``[..., 2]`` lie in the scanner's field of view and range from
    `pose` (SPEC §2: beams from fov_start_deg over (n_beams - 1) beam_step_deg)."""
    d = z - pose[:2]
    bearing = jnp.arctan2(d[..., 1], d[..., 0])
    span = jnp.deg2rad(params.beam_step_deg) * (params.n_beams - 1)
    a = jnp.mod(bearing - pose[2] - jnp.deg2rad(params.fov_start_deg), 2 * np.pi)
    return (a <= span) & (jnp.sum(d * d, -1) <= params.range_m ** 2)


def _near_any(points, center, mask, gate):
    """Whether each of `points` ``[G, 2]`` lies within `gate` of a centre ``[K, 2]`` where
    `mask` ``[K]``: bool ``[G]``."""
    dx = points[:, 0, None] - center[None, :, 0]                                   # [G, K]
    dy = points[:, 1, None] - center[None, :, 1]
    return jnp.any(mask[None, :] & (dx * dx + dy * dy <= gate ** 2), axis=1)


def ghosts_now(ghosts: Ghosts, pose, params, center=None, mask=None):
    """The stored movers extrapolated one step on, those still persisting and out of the
    field of view from `pose` (one in view would be in the scan if it were there), or, with
    ``params.ghost_view == "near"``, in view with a cluster of this scan (`center` ``[K, 2]``,
    `mask` ``[K]``) within ``ghost_gate`` of it (the scan shows it but no longer calls it a
    mover): ``(center [G, 2], velocity, radius, valid bool [G])``."""
    c = ghosts.center + ghosts.velocity * params.dt
    keep = ~in_view(pose, c, params)
    if params.ghost_view == "near" and center is not None:
        keep = keep | _near_any(c, center, mask, params.ghost_gate)
    valid = (ghosts.left > 0) & keep
    return c, ghosts.velocity, ghosts.radius, valid


def ghosts_store(center, velocity, radius, moving, ghosts: Ghosts, now, params) -> Ghosts:
    """The next step's `Ghosts`: this step's movers (``[K]``, `evade_persist_s` to live) and
    the valid ghosts `now` (`ghosts_now` of `ghosts`; their time left, one step less), the
    longest-lived first (the lower index on a tie), ``ghost_slots`` of them. With
    ``params.ghost_dedupe`` a ghost within ``ghost_gate`` of one of this step's movers is
    dropped: the new sighting supersedes it."""
    gc, gv, gr, gvalid = now
    if params.ghost_dedupe:
        gvalid = gvalid & ~_near_any(gc, center, moving, params.ghost_gate)
    n = jnp.round(params.evade_persist_s / params.dt).astype(jnp.int32)
    left = jnp.concatenate([jnp.where(moving, n, 0),
                            jnp.where(gvalid, ghosts.left - 1, 0)])
    left = jnp.maximum(left, 0)
    _, idx = jax.lax.top_k(left, params.ghost_slots)
    pick = lambda a, b: jnp.concatenate([a, b])[idx]
    return Ghosts(center=pick(center, gc), velocity=pick(velocity, gv),
                  radius=pick(radius, gr), left=left[idx].astype(jnp.int32))


def hold(pose, heading, center, radius, velocity, moving, codes, origin, r, params,
         map_params):
    """The evasion hold (``Params.evade_hold_s``): whether steering on to the last evasion's
    `heading` keeps ``evade_margin`` from the movers (as `evade` takes them) over
    ``evade_steps`` and is not stopped by the safety layer at once; ``(ok bool [], v, omega)``,
    the command toward it."""
    N = params.evade_steps
    t = jnp.arange(1, N + 1, dtype=jnp.float32) * params.dt
    q = candidate_paths(pose, heading[None], codes, origin, r, params, map_params, N,
                        reverse=params.evade_reverse)
    clear = path_clearance(q, t, center, velocity, radius, moving, params)
    clear = _judged(clear, q[-1], t, center, velocity, radius, moving, params)[0]
    moves = jnp.sum((q[0, 0] - pose[:2]) ** 2) > 0           # not stopped on the first step
    ctrl = steer_reversible if params.evade_reverse else steer
    v, om = ctrl(pose, heading, params.v_max, params)
    return (clear >= params.evade_margin) & moves, v, om


def escape(pose, goal, codes, origin, r, params, map_params, movers=None, unknown=None):
    """The blocked escape (``Params.blocked_escape``): when every Morphin arc is blocked by
    the window map, the heading nearest the goal's, of ``evade_directions`` evenly spaced from
    it, along which the controller would drive at least ``escape_m`` within ``escape_steps``
    steps before the safety layer stops it (`candidate_paths`) and, with `movers` (``(center,
    radius, velocity, moving)`` as `evade` takes them), whose path over ``evade_steps`` keeps
    ``evade_margin`` from every mover; with `unknown` (``(center, radius, mask)``: the NEW
    clusters) and ``escape_new_speed`` > 0, whose first ``escape_steps`` steps keep it from
    the disc each may have reached, ``|q(t) - z| - R_s - escape_new_speed t``. Returns
    ``(found bool [], v, omega, heading)``: the command toward it (0, 0 when none is
    found) and its heading."""
    f32 = jnp.float32
    J = params.evade_directions
    headings, rank = _fan(pose, goal, J)
    n = max(params.escape_steps, params.evade_steps) if movers is not None else \
        params.escape_steps
    q = candidate_paths(pose, headings, codes, origin, r, params, map_params, n)
    travel = jnp.sqrt(jnp.sum((q[params.escape_steps - 1] - pose[:2]) ** 2, -1))  # [J]
    ok = travel >= params.escape_m
    if movers is not None:
        center, radius, velocity, moving = movers
        t = jnp.arange(1, n + 1, dtype=f32) * params.dt
        ok = ok & (path_clearance(q, t, center, velocity, radius, moving, params)
                   >= params.evade_margin)
    if unknown is not None:
        # a NEW cluster's motion is not known yet (T s of history): keep off every place it
        # could reach at escape_new_speed
        zc, zr, zmask = unknown
        E = params.escape_steps
        t = jnp.arange(1, E + 1, dtype=f32) * params.dt
        s = jnp.asarray(params.escape_new_speed, f32)
        dx = q[:E, :, 0, None] - zc[None, None, :, 0]                            # [E, J, K]
        dy = q[:E, :, 1, None] - zc[None, None, :, 1]
        gap = (jnp.sqrt(dx * dx + dy * dy) - (params.robot_radius + zr + params.margin)
               - s * t[:, None, None])
        gap = jnp.min(jnp.where(zmask[None, None, :], gap, jnp.inf), axis=(0, 2))   # [J]
        ok = ok & ((s <= 0) | (gap >= params.evade_margin))
    j = jnp.argmin(jnp.where(ok, rank, 4 * J))
    v, om = steer(pose, headings[j], params.v_max, params)
    found = jnp.any(ok)
    return found, jnp.where(found, v, 0.0), jnp.where(found, om, 0.0), headings[j]
