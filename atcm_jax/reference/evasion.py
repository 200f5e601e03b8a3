"""Plain loop-based NumPy transcription of the evasion rule (`atcm_jax.evasion`, issue 15)."""
from __future__ import annotations

import math

import numpy as np

from .decision import near_occupied_ref
from .motion import steer_ref, steer_reversible_ref, wrap

NEW = 1


def early_lag_ref(params) -> int:
    return max(int(round(float(params.T) / float(params.dt))) // 4, 1)


def early_motion_ref(center, label, mask, prev_center, prev_mask, prev_static, prev_valid,
                     params):
    """``(velocity [K, 2], moving [K])``: each NEW cluster against the nearest non-STATIC
    cluster of the scan early_lag steps back."""
    K = len(mask)
    dt_e = early_lag_ref(params) * float(params.dt)
    gate = float(params.obstacle_v_max) * dt_e + float(params.assoc_slack)
    vel = np.zeros((K, 2))
    moving = np.zeros(K, bool)
    for k in range(K):
        if not (mask[k] and label[k] == NEW and prev_valid and float(params.early_speed) > 0):
            continue
        best, bj = math.inf, -1
        for j in range(len(prev_mask)):
            if prev_mask[j] and not prev_static[j]:
                d = math.hypot(center[k][0] - prev_center[j][0], center[k][1] - prev_center[j][1])
                if d < best:
                    best, bj = d, j
        if bj >= 0 and best <= gate and best >= float(params.early_speed) * dt_e:
            moving[k] = True
            vel[k] = (np.asarray(center[k], float) - np.asarray(prev_center[bj], float)) / dt_e
    return vel, moving


def intrusion_ref(points, valid, beam_cluster, n_points, mask, prev_pose, prev_ranges,
                  prev_valid, params):
    """``(velocity [K, 2], intruding [K])``: per cluster, its points that lie at least
    intrusion_m short of the least range of the three beams of the old scan (pose
    `prev_pose`, ranges `prev_ranges`: inf reaching range_m, NaN or negative 0) nearest each
    point's bearing from the old pose; a cluster intrudes with at least intrusion_points of
    them and intrusion_frac of its points, at the mean of their capped depth toward the old
    pose per second."""
    K, N = len(mask), len(prev_ranges)
    dt_e = early_lag_ref(params) * float(params.dt)
    step = math.radians(float(params.beam_step_deg))
    rng_max = float(params.range_m)
    old = [0.0 if (math.isnan(x) or x < 0) else min(float(x), rng_max) for x in prev_ranges]
    count = np.zeros(K, int)
    push = np.zeros((K, 2))
    for i in range(len(valid)):
        k = int(beam_cluster[i])
        if not (valid[i] and k >= 0 and prev_valid):
            continue
        dx = float(points[i][0]) - float(prev_pose[0])
        dy = float(points[i][1]) - float(prev_pose[1])
        d = math.hypot(dx, dy)
        a = (math.atan2(dy, dx) - float(prev_pose[2]) - math.radians(float(params.fov_start_deg))
             + 0.5 * step) % (2 * math.pi)
        j = int(math.floor(a / step))
        if j > N - 1:
            continue
        rho = min(old[min(max(jj, 0), N - 1)] for jj in (j - 1, j, j + 1))
        if d < rho - float(params.intrusion_m):
            count[k] += 1
            depth = min(rho - d, float(params.obstacle_v_max) * dt_e)
            if d > 0:
                push[k] += (-dx / d * depth, -dy / d * depth)
    intr = np.zeros(K, bool)
    vel = np.zeros((K, 2))
    for k in range(K):
        if (mask[k] and count[k] >= int(params.intrusion_points)
                and count[k] >= float(params.intrusion_frac) * int(n_points[k])):
            intr[k] = True
            vel[k] = push[k] / (count[k] * dt_e)
    return vel, intr


def _clearance(path, center, radius, velocity, moving, params):
    """min over steps i (t = (i + 1) dt) and movers of |q_i - z(t)| - R_s."""
    dt = float(params.dt)
    out = math.inf
    for i, q in enumerate(path):
        t = (i + 1) * dt
        for k in range(len(moving)):
            if moving[k]:
                zx = center[k][0] + velocity[k][0] * t
                zy = center[k][1] + velocity[k][1] * t
                rs = float(params.robot_radius) + radius[k] + float(params.margin)
                out = min(out, math.hypot(q[0] - zx, q[1] - zy) - rs)
    return out


def _end_clearance(end, t0, t1, center, radius, velocity, moving, params):
    """min over t in [t0, t1] and movers of |end - z(t)| - R_s (a robot standing at `end`)."""
    out = math.inf
    for k in range(len(moving)):
        if moving[k]:
            px, py = end[0] - center[k][0], end[1] - center[k][1]
            vx, vy = float(velocity[k][0]), float(velocity[k][1])
            v2 = vx * vx + vy * vy
            ts = (px * vx + py * vy) / v2 if v2 > 0 else t0
            ts = min(max(ts, t0), t1)
            rs = float(params.robot_radius) + radius[k] + float(params.margin)
            out = min(out, math.hypot(px - vx * ts, py - vy * ts) - rs)
    return out


def _judged(score, path, center, radius, velocity, moving, params):
    """`score` with the stand at the path's end for evade_tail_s after the horizon."""
    tail = float(params.evade_tail_s)
    if tail <= 0:
        return score
    tn = len(path) * float(params.dt)
    return min(score, _end_clearance(path[-1], tn, tn + tail, center, radius, velocity,
                                     moving, params))


def _safety_stops(grid, origin, r, params):
    """The safety layer's stop of a move ``x -> x1`` on `grid` (outside it occupied), as the
    evasion's paths model it: `x1` within R + margin / 2 of an occupied cell while `x` is
    not (the soft guard), or, with ``evade_guard == "hard"``, `x1` within R + safety_hard_m
    of one (the hard guard, `step.safety_stop`)."""
    occupied = [(ix, iy) for iy in range(grid.shape[0]) for ix in range(grid.shape[1])
                if grid[iy, ix]]
    R = float(params.robot_radius)
    guard = R + 0.5 * float(params.margin)
    hard_m = float(params.safety_hard_m) if params.evade_guard == "hard" else 0.0

    def near(p, clearance):
        return near_occupied_ref(p, grid, origin, r, clearance, occupied)

    def stops(x, x1):
        return ((near(x1, guard) and not near(x, guard))
                or (hard_m > 0 and near(x1, R + hard_m)))
    return stops


def _drive_ref(pose, h, n, stops, params, reverse=False):
    """Positions of the n steps of the controller steering to heading `h` at v_max (backing
    toward a heading behind with `reverse`), stopped for good where the safety layer
    (`stops(x, x1)`, `_safety_stops`) stops a move."""
    dt = float(params.dt)
    ctrl = steer_reversible_ref if reverse else steer_ref
    x, th, stopped, path = np.asarray(pose[:2], float), float(pose[2]), False, []
    for _ in range(n):
        vv, om = ctrl(np.array([x[0], x[1], th]), h, float(params.v_max), params)
        th = wrap(th + om * dt)
        x1 = x + vv * dt * np.array([math.cos(th), math.sin(th)])
        if not stopped and stops(x, x1):
            stopped = True
        if not stopped:
            x = x1
        path.append(x.copy())
    return path


def evade_ref(pose, v, omega, goal, center, radius, velocity, moving, grid, origin, r, params,
              plan_heading=None):
    """``(evading, v, omega)`` of the evasion rule; `grid`: the window map the robot plans on
    (outside it occupied), `origin` / `r` its frame; `plan_heading` (finite, with
    ``evade_plan == "steered"``): the plan is driven to that heading instead of held."""
    N, J = int(params.evade_steps), int(params.evade_directions)
    dt = float(params.dt)
    stops = _safety_stops(grid, origin, r, params)

    plan, p, th = [], np.asarray(pose[:2], float), float(pose[2])
    for i in range(N):                               # the planned command, held
        th = float(pose[2]) + omega * dt * (i + 1)
        p = p + v * dt * np.array([math.cos(th), math.sin(th)])
        plan.append(p.copy())
    if params.evade_plan == "steered" and plan_heading is not None and \
            math.isfinite(plan_heading):
        plan = _drive_ref(pose, plan_heading, N, stops, params)
    c_plan = _clearance(plan, center, radius, velocity, moving, params)
    phi_goal = math.atan2(goal[1] - pose[1], goal[0] - pose[0])
    scores, headings, paths = [], [], []
    for j in range(J):
        h = phi_goal + 2 * math.pi * j / J
        path = _drive_ref(pose, h, N, stops, params, reverse=bool(params.evade_reverse))
        headings.append(h)
        scores.append(_clearance(path, center, radius, velocity, moving, params))
        paths.append(path)
    stand_path = [np.asarray(pose[:2], float)] * N
    stand = _clearance(stand_path, center, radius, velocity, moving, params)
    # which candidate: judged with the stand after the horizon (evade_tail_s); whether the
    # rule acts: on the horizon's clearance
    judged = [_judged(sc, pth, center, radius, velocity, moving, params)
              for sc, pth in zip(scores + [stand], paths + [stand_path])]
    margin = float(params.evade_margin)
    rank = [2 * min(j, J - j) + (1 if j > J // 2 else 0) for j in range(J)]
    safe = [j for j in range(J) if judged[j] >= margin]
    if safe:
        if getattr(params, "evade_rank", "goal") == "turn":
            def turn(j):
                e = abs(wrap(headings[j] - float(pose[2])))
                return min(e, math.pi - e) if params.evade_reverse else e
            choice = min(safe, key=lambda j: (turn(j), rank[j]))
        else:
            choice = min(safe, key=lambda j: rank[j])
    elif judged[J] >= margin:
        choice = J
    else:
        choice = int(np.argmax(judged))
    best = stand if choice == J else scores[choice]
    if not (c_plan < 0 and best > c_plan + 1e-3):      # evasion.IMPROVE_M
        return False, v, omega
    if choice == J:
        return True, 0.0, 0.0
    ctrl = steer_reversible_ref if params.evade_reverse else steer_ref
    ve, oe = ctrl(pose, headings[choice], float(params.v_max), params)
    return True, ve, oe


def hold_ref(pose, heading, center, radius, velocity, moving, grid, origin, r, params):
    """``(ok, v, omega)`` of the evasion hold: steering on to `heading` keeps evade_margin
    from the movers over evade_steps and the safety layer does not stop its first step."""
    N = int(params.evade_steps)
    stops = _safety_stops(grid, origin, r, params)

    path = _drive_ref(pose, heading, N, stops, params, reverse=bool(params.evade_reverse))
    clear = _judged(_clearance(path, center, radius, velocity, moving, params), path, center,
                    radius, velocity, moving, params)
    ok = clear >= float(params.evade_margin) and not np.allclose(path[0], pose[:2], rtol=0,
                                                                 atol=0)
    ctrl = steer_reversible_ref if params.evade_reverse else steer_ref
    v, om = ctrl(pose, heading, float(params.v_max), params)
    return ok, v, om


def in_view_ref(pose, z, params) -> bool:
    """`z` in the field of view (fov_start_deg over (n_beams - 1) beam_step_deg) and range."""
    dx, dy = float(z[0]) - float(pose[0]), float(z[1]) - float(pose[1])
    span = math.radians(float(params.beam_step_deg)) * (int(params.n_beams) - 1)
    a = (math.atan2(dy, dx) - float(pose[2]) - math.radians(float(params.fov_start_deg))) \
        % (2 * math.pi)
    return a <= span and dx * dx + dy * dy <= float(params.range_m) ** 2


def ghosts_ref(ghosts, pose, center, velocity, radius, moving, params, mask=None):
    """One step of the movers out of view: `ghosts` ``(center, velocity, radius, left)`` as
    stored last step; returns ``(now, stored)``: ``now`` = ``(center, velocity, radius,
    valid)`` extrapolated by dt, valid while left > 0 and out of view from `pose`; ``stored``
    = the ghost_slots longest-lived of this step's movers (evade_persist_s / dt steps to live)
    and the valid ones now (one step less; with ghost_dedupe not those within ghost_gate of
    one of this step's movers), the lower index first on a tie."""
    gc, gv, gr, gl = (np.asarray(a) for a in ghosts)
    dt = float(params.dt)
    now_c = [gc[g] + gv[g] * dt for g in range(len(gl))]
    gate = float(params.ghost_gate)

    def near(c, flags):
        # whether a centre of this scan that `flags` marks lies within ghost_gate of `c`
        return any(flags[k] and math.hypot(c[0] - center[k][0], c[1] - center[k][1]) <= gate
                   for k in range(len(flags)))

    # ghost_view "near": kept in view beside a cluster of this scan (`mask`)
    near_view = params.ghost_view == "near" and mask is not None
    valid = [bool(gl[g] > 0) and (not in_view_ref(pose, now_c[g], params)
                                  or (near_view and near(now_c[g], mask)))
             for g in range(len(gl))]
    n = int(round(float(params.evade_persist_s) / dt))
    cands = [(n if moving[k] else 0, center[k], velocity[k], radius[k])
             for k in range(len(moving))]
    # ghost_dedupe: superseded where one of this step's movers lies within ghost_gate of it
    superseded = [bool(params.ghost_dedupe) and near(c, moving) for c in now_c]
    cands += [(max(int(gl[g]) - 1, 0) if valid[g] and not superseded[g] else 0,
               now_c[g], gv[g], gr[g]) for g in range(len(gl))]
    cands = [(max(c[0], 0),) + c[1:] for c in cands]
    order = sorted(range(len(cands)), key=lambda i: -cands[i][0])[:int(params.ghost_slots)]
    stored = (np.array([cands[i][1] for i in order]), np.array([cands[i][2] for i in order]),
              np.array([cands[i][3] for i in order]), np.array([cands[i][0] for i in order]))
    return (np.array(now_c), gv, gr, np.array(valid)), stored


def movers_args(movers):
    """``(center, radius, velocity, moving)`` in `_clearance`'s order."""
    center, radius, velocity, moving = movers
    return center, radius, velocity, moving


def escape_ref(pose, goal, grid, origin, r, params, movers=None, unknown=None):
    """``(found, v, omega)`` of the blocked escape: the heading nearest the goal's along which
    the controller drives at least escape_m within escape_steps (safety stop on `grid`) and,
    with `movers` ``(center, radius, velocity, moving)``, keeps evade_margin from them over
    max(escape_steps, evade_steps) steps; with `unknown` ``(center, radius, mask)`` and
    escape_new_speed > 0, keeps evade_margin from the disc each may have reached (radius
    + escape_new_speed t) over the first escape_steps steps."""
    J, E = int(params.evade_directions), int(params.escape_steps)
    N = max(E, int(params.evade_steps)) if movers is not None else E
    stops = _safety_stops(grid, origin, r, params)

    phi_goal = math.atan2(goal[1] - pose[1], goal[0] - pose[0])
    rank = [2 * min(j, J - j) + (1 if j > J // 2 else 0) for j in range(J)]
    best = None
    for j in sorted(range(J), key=lambda j: rank[j]):
        h = phi_goal + 2 * math.pi * j / J
        path = _drive_ref(pose, h, N, stops, params)
        ok = math.hypot(path[E - 1][0] - pose[0], path[E - 1][1] - pose[1]) >= \
            float(params.escape_m)
        if ok and movers is not None:
            ok = _clearance(path, *movers_args(movers), params) >= float(params.evade_margin)
        speed = float(params.escape_new_speed)
        if ok and unknown is not None and speed > 0:
            zc, zr, zmask = unknown
            for k in range(E):
                t = (k + 1) * float(params.dt)
                for c, rad, m in zip(zc, zr, zmask):
                    if not m:
                        continue
                    gap = math.hypot(path[k][0] - c[0], path[k][1] - c[1]) - (
                        float(params.robot_radius) + float(rad) + float(params.margin)) - \
                        speed * t
                    ok = ok and gap >= float(params.evade_margin)
        if ok:
            best = h
            break
    if best is None:
        return False, 0.0, 0.0
    v, om = steer_ref(pose, best, float(params.v_max), params)
    return True, v, om
