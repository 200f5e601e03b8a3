"""Reference of collision prediction, Morphin and the window map (SPEC §1, §6, §7, §8).

Plain loops over obstacles, arcs, samples and cells, straight from SPEC and the rules written
in `atcm_jax.prediction`, `atcm_jax.morphin` and `atcm_jax.window`. Where an algorithm could be
chosen it differs on purpose from the JAX one (arc points from the centre of rotation, arc end
by bisection, clearance against every occupied cell, cell traversals by slab tests on every
cell), so that agreement is evidence for both. Inputs are read as float32, computed in float64.
"""
from __future__ import annotations

import heapq
import math

import numpy as np

from .perception import CELL_NUDGE_REF as MARK_NUDGE

STATIC, NEW, DYNAMIC = 0, 1, 2
CONTINUE, WAIT, MORPHIN = 0, 1, 2
_ACTION = (CONTINUE, MORPHIN, CONTINUE, CONTINUE, WAIT, MORPHIN, MORPHIN)
DIR_EPS = 1e-6
CLEAR_TOL = 1e-3


def _f(v):
    return float(np.float32(v))


def _vec(v):
    return [float(x) for x in np.asarray(v, np.float32).reshape(-1)]


def _wrap(a):
    return math.pi - (math.pi - a) % (2 * math.pi)


# ------------------------------------------------------------------------- SPEC §6 --------
def ttc_ref(p, w, rs, horizon):
    """Smallest t in [0, horizon] with |p + w t| <= rs (quadratic formula), else inf."""
    a = w[0] ** 2 + w[1] ** 2
    b = p[0] * w[0] + p[1] * w[1]
    c = p[0] ** 2 + p[1] ** 2 - rs * rs
    if c <= 0:
        return 0.0
    if a == 0:
        return math.inf
    disc = b * b - a * c
    if disc < 0:
        return math.inf
    t1 = (-b - math.sqrt(disc)) / a
    return t1 if 0 <= t1 <= horizon else math.inf


def predict_ref(pose, sub_target, center, radius, velocity, label, mask, params,
                speed_eps=1e-3):
    """Dict of per-obstacle lists and the step decision (see atcm_jax.prediction)."""
    x, y, th = _vec(pose)
    gx, gy = _vec(sub_target)
    v_max, horizon = _f(params.v_max), _f(params.horizon)
    tol = math.radians(_f(params.head_on_deg))
    dx, dy = gx - x, gy - y
    dist = math.hypot(dx, dy)
    ur = (dx / dist, dy / dist) if dist > 1e-6 else (math.cos(th), math.sin(th))
    vr = (v_max * ur[0], v_max * ur[1])
    K = len(mask)
    hit_still = []
    out = {k: [] for k in ("safety", "ttc", "t_closest", "d_closest", "threat", "crossing",
                           "cross_point", "t_robot", "t_obstacle", "scenario", "action",
                           "urgency")}
    for k in range(K):
        cx, cy = _vec(center[k])
        rs = _f(params.robot_radius) + _f(radius[k]) + _f(params.margin)
        dyn = int(label[k]) == DYNAMIC
        vo = _vec(velocity[k]) if dyn else [0.0, 0.0]
        so = math.hypot(*vo)
        moving = dyn and so > speed_eps
        p = (cx - x, cy - y)
        w = (vo[0] - vr[0], vo[1] - vr[1])
        ttc = ttc_ref(p, w, rs, horizon)
        a = w[0] ** 2 + w[1] ** 2
        b = p[0] * w[0] + p[1] * w[1]
        tca = min(max(-b / a, 0.0), horizon) if a > 0 else 0.0
        dca = math.hypot(p[0] + w[0] * tca, p[1] + w[1] * tca)
        valid = bool(mask[k])
        threat = valid and ttc <= horizon and b < 0
        crossing, cp, t_r, t_o = False, (0.0, 0.0), math.inf, math.inf
        same = in_play = False
        ov_lo = math.inf
        if valid and moving:
            uo = (vo[0] / so, vo[1] / so)
            det = ur[0] * uo[1] - ur[1] * uo[0]
            if abs(det) > 1e-6:
                crossing = True
                # solve [ur, -uo] [s, q]^T = p by Cramer's rule
                s = (p[0] * (-uo[1]) - (-uo[0]) * p[1]) / (ur[0] * (-uo[1]) - (-uo[0]) * ur[1])
                q = (ur[0] * p[1] - ur[1] * p[0]) / (ur[0] * (-uo[1]) - (-uo[0]) * ur[1])
                cp = (x + s * ur[0], y + s * ur[1])
                t_r, t_o = s / v_max, q / so
                lo_r, hi_r = t_r - rs / v_max, t_r + rs / v_max
                lo_o, hi_o = t_o - rs / so, t_o + rs / so
                ov_lo, ov_hi = max(lo_r, lo_o), min(hi_r, hi_o)
                same = ov_lo <= ov_hi and ov_hi >= 0 and ov_lo <= horizon
                in_play = hi_r >= 0 and lo_r <= horizon and hi_o >= 0 and lo_o <= horizon
        sc, urg = 0, math.inf
        if valid:
            if not moving:
                if threat:
                    sc = 1
            else:
                dpsi = abs(_wrap(math.atan2(vo[1], vo[0]) - math.atan2(ur[1], ur[0])))
                if dpsi > math.pi - tol:
                    sc = 5 if threat else 0
                elif dpsi < tol:
                    sc = 6 if (threat and v_max > so) else 0
                elif same or threat:
                    sc = 4
                elif in_play and hi_o < lo_r:
                    sc = 2
                elif in_play and lo_o > hi_r:
                    sc = 3
        if sc in (1, 5, 6):
            urg = ttc
        elif sc == 4:
            urg = min(ttc, max(ov_lo, 0.0) if same else math.inf)
        elif sc in (2, 3):
            urg = max(t_r, 0.0)
        if valid and moving and ttc_ref(p, vo, rs, horizon) <= horizon \
                and p[0] * vo[0] + p[1] * vo[1] < 0:
            hit_still.append(k)         # would reach the robot standing still
        for key, val in (("safety", rs), ("ttc", ttc if valid else math.inf),
                         ("t_closest", tca), ("d_closest", dca), ("threat", threat),
                         ("crossing", crossing), ("cross_point", cp), ("t_robot", t_r),
                         ("t_obstacle", t_o), ("scenario", sc), ("action", _ACTION[sc]),
                         ("urgency", urg)):
            out[key].append(val)
    best = -1
    for want in ((1, 4, 5, 6), (2, 3)):
        for k in range(K):
            urg = out["urgency"]
            if out["scenario"][k] in want and (best < 0 or urg[k] < urg[best]):
                best = k
        if best >= 0:
            break
    if getattr(params, "wait_safe", False) and best >= 0 and out["scenario"][best] == 4 \
            and hit_still:
        # waiting where another obstacle would reach the robot: the most urgent Morphin threat
        m = -1
        for k in range(K):
            if out["scenario"][k] in (1, 5, 6) and (m < 0 or out["urgency"][k] < out["urgency"][m]):
                m = k
        best = m if m >= 0 else best
    out["robot_velocity"] = vr
    out["step_index"] = best
    out["step_scenario"] = out["scenario"][best] if best >= 0 else 0
    out["step_action"] = out["action"][best] if best >= 0 else CONTINUE
    out["step_urgency"] = out["urgency"][best] if best >= 0 else math.inf
    out["step_crossing"] = best >= 0 and out["crossing"][best]
    return out


# ------------------------------------------------------------------------- grid helpers ----
def _cell_units(xy, origin, r):
    return (xy[0] - origin[0]) / r + 0.5, (xy[1] - origin[1]) / r + 0.5


def _occ(grid, ix, iy):
    h, w = grid.shape
    return True if not (0 <= ix < w and 0 <= iy < h) else bool(grid[iy, ix])


def near_occupied_ref(point, grid, origin, r, clearance, occupied=None):
    """Within `clearance` of any occupied closed cell or of the outside of the map.
    `occupied`: optional precomputed list of the occupied (ix, iy)."""
    h, w = grid.shape
    u, v = _cell_units(point, origin, r)
    c = clearance / r
    if u <= c or v <= c or u >= w - c or v >= h - c:       # outside, or that close to it
        return True
    if occupied is None:
        occupied = [(ix, iy) for iy in range(h) for ix in range(w) if grid[iy, ix]]
    for ix, iy in occupied:
        ex = max(ix - u, 0.0, u - (ix + 1))
        ey = max(iy - v, 0.0, v - (iy + 1))
        if ex * ex + ey * ey <= c * c:
            return True
    return False


def _interior_cells(u0, v0, u1, v1, t_lo, t_hi):
    """Cells whose open interior the segment p(t) = (u0,v0) + t (u1-u0, v1-v0) meets for
    t in (t_lo, t_hi) with positive length; sorted by entry parameter. Slab test per cell."""
    du, dv = u1 - u0, v1 - v0
    lo_u = math.floor(min(u0 + t_lo * du, u0 + t_hi * du)) - 1
    hi_u = math.floor(max(u0 + t_lo * du, u0 + t_hi * du)) + 1
    lo_v = math.floor(min(v0 + t_lo * dv, v0 + t_hi * dv)) - 1
    hi_v = math.floor(max(v0 + t_lo * dv, v0 + t_hi * dv)) + 1
    cells = []
    for iy in range(lo_v, hi_v + 1):
        for ix in range(lo_u, hi_u + 1):
            lo, hi = t_lo, t_hi
            for p, d, a in ((u0, du, ix), (v0, dv, iy)):
                if d == 0:
                    if not (a < p < a + 1):
                        lo, hi = 1.0, 0.0
                else:
                    t1, t2 = (a - p) / d, (a + 1 - p) / d
                    lo, hi = max(lo, min(t1, t2)), min(hi, max(t1, t2))
            if hi > lo:
                cells.append((lo, ix, iy))
    cells.sort()
    return [(ix, iy) for _, ix, iy in cells]


def segment_entries_ref(start, end, grid, origin, r):
    """W of Eq. 16: free -> occupied steps along the cells the segment passes through."""
    u0, v0 = _cell_units(start, origin, r)
    u1, v1 = _cell_units(end, origin, r)
    seq = _interior_cells(u0, v0, u1, v1, 0.0, 1.0)
    occ = [_occ(grid, ix, iy) for ix, iy in seq]
    return sum(1 for a, b in zip(occ, occ[1:]) if not a and b)


def entries_grid_ref(grid, origin, r, k):
    """(grid, origin, r) of W's grid (Params.entries_grid): blocks of k x k cells from cell
    (0, 0), occupied where any of its cells is; blocks past the map's edge hold only the
    map's cells there."""
    if k == 1:
        return grid, origin, r
    h, w = grid.shape
    hc, wc = -(-h // k), -(-w // k)
    out = np.zeros((hc, wc), bool)
    for jc in range(hc):
        for ic in range(wc):
            out[jc, ic] = bool(np.any(grid[jc * k:(jc + 1) * k, ic * k:(ic + 1) * k]))
    f32 = np.float32
    org = tuple(float(f32(f32(origin[i]) + f32(f32(0.5 * (k - 1)) * f32(r)))) for i in range(2))
    return out, org, float(f32(f32(k) * f32(r)))


# ------------------------------------------------------------------------- SPEC §7 --------
def arc_ref(pose, obstacle_center, r, params):
    """phi0, kappas, s_end, samples [A][S] (x, y), s_i [A][S] via the centre of rotation."""
    x, y, th = _vec(pose)
    ox, oy = _vec(obstacle_center)
    rho = float(params.window_radius)
    if params.arc_axis == "heading":
        phi0 = th                              # the fan about the robot's heading
    elif (ox - x) ** 2 + (oy - y) ** 2 > 1e-12:
        phi0 = math.atan2(oy - y, ox - x)
    else:
        phi0 = th
    m, S = params.n_arcs_half, params.arc_samples
    kmax = _f(params.kappa_max_factor) / rho
    kappas, ends, samples, svals = [], [], [], []
    for j in range(-m, m + 1):
        kap = kmax * j / m

        def point(s):
            if kap == 0:
                return x + s * math.cos(phi0), y + s * math.sin(phi0)
            # centre of rotation on the left normal (kappa > 0 turns left)
            cx, cy = x - math.sin(phi0) / kap, y + math.cos(phi0) / kap
            a = phi0 + kap * s
            return cx + math.sin(a) / kap, cy - math.cos(a) / kap

        if kap == 0:
            s_end = rho
        elif abs(kap) * rho / 2 > 1:
            s_end = math.pi / abs(kap)                 # never reaches the circle: half circle
        else:
            lo, hi = 0.0, math.pi / abs(kap)           # distance from start grows on [0, pi/k]
            for _ in range(200):
                mid = (lo + hi) / 2
                px, py = point(mid)
                was = (lo, hi)
                if math.hypot(px - x, py - y) < rho:
                    lo = mid
                else:
                    hi = mid
                if (lo, hi) == was:    # converged: every further halving would repeat this
                    break
            s_end = (lo + hi) / 2
        ss = [s_end * (i + 1) / S for i in range(S)]
        kappas.append(kap)
        ends.append(s_end)
        samples.append([point(s) for s in ss])
        svals.append(ss)
    return phi0, kappas, ends, samples, svals


def morphin_ref(pose, obstacle_center, sub_target, perceived, origin, r, obs_center,
                obs_radius, obs_velocity, obs_dynamic, params, max_dynamic=None,
                check_dist=None):
    """Dict with per-arc lists (kappa, length, turning, dist, entries, cost, heading,
    arc_blocked, samples) and best, blocked, steer_heading (see atcm_jax.morphin)."""
    grid = np.asarray(perceived, bool)
    r = _f(r)
    org = _vec(origin)
    x, y, _ = _vec(pose)
    gx, gy = _vec(sub_target)
    R, margin, v_max = _f(params.robot_radius), _f(params.margin), _f(params.v_max)
    eps = [_f(params.eps1), _f(params.eps2), _f(params.eps3), _f(params.eps4)]
    phi0, kappas, ends, samples, svals = arc_ref(pose, obstacle_center, r, params)
    # dynamic obstacles, nearest first by the gap |Z - p_R| - R_s
    dyn = []
    for k in range(len(obs_dynamic)):
        if bool(obs_dynamic[k]):
            cx, cy = _vec(obs_center[k])
            rs = R + _f(obs_radius[k]) + margin
            dyn.append((math.hypot(cx - x, cy - y) - rs, cx, cy, _vec(obs_velocity[k]), rs))
    dyn = sorted(dyn, key=lambda d: d[0])[:params.max_dynamic if max_dynamic is None
                                          else max_dynamic]
    res = {k: [] for k in ("kappa", "length", "turning", "dist", "entries", "cost", "heading",
                           "arc_blocked", "samples")}
    occupied = [(ix, iy) for iy in range(grid.shape[0]) for ix in range(grid.shape[1])
                if grid[iy, ix]]
    res["free"] = []
    w_grid = entries_grid_ref(grid, org, r, params.entries_pool)     # W's grid
    for a, kap in enumerate(kappas):
        pts, ss = samples[a], svals[a]
        blocked = False
        free = None                            # leading free samples, over the whole arc
        for i, ((px, py), s) in enumerate(zip(pts, ss)):
            hit = near_occupied_ref((px, py), grid, org, r, R + margin, occupied)
            hit_dyn = False
            t = s / v_max
            for _, cx, cy, vo, rs in dyn:
                if math.hypot(px - (cx + vo[0] * t), py - (cy + vo[1] * t)) <= rs:
                    hit = hit_dyn = True
            if hit and free is None:
                free = i
            # Params.horizon_static_only: a dynamic hit blocks anywhere on the arc
            if params.horizon_static_only and hit_dyn and \
                    (check_dist is None or s <= check_dist):
                blocked = True
            # only the first arc_check_frac of the arc is checked for Eq. 16's infinity
            if hit and (i + 1) / len(pts) <= _f(params.arc_check_frac) + 1e-6 and \
                    (check_dist is None or s <= check_dist) and \
                    (_f(params.arc_check_m) <= 0 or s <= _f(params.arc_check_m)):
                blocked = True
        res["free"].append(len(pts) if free is None else free)
        c = float(params.ref_cell)               # P and dL in cells of the reference grid
        P = ends[a] / c
        M = abs(kap) * ends[a]
        dsum = 0.0
        for px, py in pts:
            ix = math.floor((px - org[0]) / c + 0.5)
            iy = math.floor((py - org[1]) / c + 0.5)
            dsum += math.hypot(org[0] + ix * c - gx, org[1] + iy * c - gy) / c
        dL = dsum / len(pts)
        W = segment_entries_ref(pts[-1], (gx, gy), *w_grid)
        cost = math.inf if blocked else eps[0] * P + eps[1] * M + eps[2] * dL + eps[3] * W
        first = pts[0]
        heading = math.atan2(first[1] - y, first[0] - x)
        for key, val in (("kappa", kap), ("length", P), ("turning", M), ("dist", dL),
                         ("entries", W), ("cost", cost), ("heading", heading),
                         ("arc_blocked", blocked), ("samples", pts)):
            res[key].append(val)
    finite = [c for c in res["cost"] if c < math.inf]
    res["blocked"] = not finite
    res["best"] = 0 if not finite else res["cost"].index(min(finite))
    res["steer_heading"] = phi0 if not finite else res["heading"][res["best"]]
    res["steer_kappa"] = 0.0 if not finite else res["kappa"][res["best"]]
    longest = res["free"].index(max(res["free"]))
    res["turn_sign"] = -1.0 if res["kappa"][longest] < 0 else 1.0
    res["phi0"] = phi0
    return res


# ------------------------------------------------------------------------- SPEC §1, §8 ----
def crossed_cells_ref(shape, pose, ranges, origin, r, params, grow=0.0):
    """Every cell whose open interior (grown by `grow` cells; negative shrinks) some beam's
    free segment ``[0, l + grow)`` meets with a positive length (``l``: range less CLEAR_TOL,
    up to the sensor range; NaN beams none): the exact set that clearing approximates.
    Slab test of every beam on every cell. bool ``shape``."""
    h, w = shape
    ranges = _vec(ranges)
    r = _f(r)
    x, y, th = _vec(pose)
    u0, v0 = _cell_units((x, y), _vec(origin), r)
    n_max = params.range_m / r               # the sensor range in cells
    cleared = np.zeros((h, w), bool)
    for i in range(params.n_beams):
        if math.isnan(ranges[i]):
            continue
        a = th + math.radians(_f(params.fov_start_deg) + _f(params.beam_step_deg) * i)
        length = (n_max if math.isinf(ranges[i]) else min(ranges[i] / r, n_max)) - CLEAR_TOL
        if length <= 0:
            continue
        c, s = math.cos(a), math.sin(a)
        c = 0.0 if abs(c) < DIR_EPS else c
        s = 0.0 if abs(s) < DIR_EPS else s
        u1, v1 = u0 + (length + grow) * c, v0 + (length + grow) * s
        for iy in range(max(0, math.floor(min(v0, v1)) - 1), min(h, math.floor(max(v0, v1)) + 2)):
            for ix in range(max(0, math.floor(min(u0, u1)) - 1),
                            min(w, math.floor(max(u0, u1)) + 2)):
                lo, hi = 0.0, length + grow
                for p, d, e in ((u0, c, ix), (v0, s, iy)):
                    e0, e1 = e - grow, e + 1 + grow
                    if d == 0:
                        if not (e0 < p < e1):
                            lo, hi = 1.0, 0.0
                    else:
                        t1, t2 = (e0 - p) / d, (e1 - p) / d
                        lo, hi = max(lo, min(t1, t2)), min(hi, max(t1, t2))
                if hi > lo:
                    cleared[iy, ix] = True
    return cleared


def update_perceived_ref(perceived, pose, ranges, beam_label, origin, r, params, slack=None):
    """New perceived grid (atcm_jax.window.update_perceived): clear by the centre-beam rule,
    then mark the cells of STATIC / NEW points.

    With `slack`, returns ``(sure, maybe)``: the grids when only the unambiguous clears are
    applied and when the ambiguous ones are too; a correct implementation lies between
    (``maybe <= result <= sure`` as occupancy)."""
    grid = np.array(perceived, bool)
    h, w = grid.shape
    x, y, th = _vec(pose)
    org = _vec(origin)
    r = _f(r)
    rng = _vec(ranges)
    n, L = params.n_beams, params.range_m / r    # the sensor range in cells
    step = math.radians(_f(params.beam_step_deg))
    start = math.radians(_f(params.fov_start_deg))

    def marked(g):
        g = g.copy()
        for i in range(n):
            if math.isfinite(rng[i]) and int(beam_label[i]) in (STATIC, NEW):
                a = th + start + step * i
                rho = rng[i] + MARK_NUDGE * r
                ix = math.floor((x + rho * math.cos(a) - org[0]) / r + 0.5)
                iy = math.floor((y + rho * math.sin(a) - org[1]) / r + 0.5)
                if 0 <= ix < w and 0 <= iy < h:
                    g[iy, ix] = True
        return g

    if not params.clearing:
        out = marked(grid)
        return out if slack is None else (out, out)
    eps = 0.0 if slack is None else slack
    free = []
    for i in range(n):
        if math.isnan(rng[i]):
            free.append(-1.0)
            continue
        length = (L if math.isinf(rng[i]) else min(rng[i] / r, L)) - CLEAR_TOL
        free.append(length if length > 0 else -1.0)
    u0, v0 = _cell_units((x, y), org, r)
    ic, jc = math.floor(u0), math.floor(v0)
    sure_c = np.zeros_like(grid)
    maybe_c = np.zeros_like(grid)
    mid = th + start + step * (n - 1) / 2
    for iy in range(h):
        for ix in range(w):
            if ix == ic and iy == jc:                    # the robot's own cell
                sure_c[iy, ix] = maybe_c[iy, ix] = any(f > 0 for f in free)
                continue
            mx, my = ix + 0.5 - u0, iy + 0.5 - v0
            dist = math.hypot(mx, my)
            fi = (_wrap(math.atan2(my, mx) - mid) + step * (n - 1) / 2) / step
            results = set()
            for cand in {round(fi - eps), round(fi), round(fi + eps)}:
                if not 0 <= cand <= n - 1:
                    results.add(False)
                    continue
                delta = abs(cand - fi) * step
                for d_off in (-eps, 0.0, eps):
                    aimed = dist * (delta + 2e-5) + d_off < 0.5
                    for l_off in (-eps, 0.0, eps):
                        results.add(aimed and free[cand] + l_off > dist)
            sure_c[iy, ix] = all(results)
            maybe_c[iy, ix] = any(results)
    sure = marked(grid & ~sure_c)
    maybe = marked(grid & ~maybe_c)
    return sure if slack is None else (sure, maybe)


def sub_target_ref(center, goal, perceived, origin, r, params):
    """(sub-target (x, y), on_boundary) of the window at `center` (SPEC §8)."""
    grid = np.asarray(perceived, bool)
    cx, cy = _vec(center)
    gx, gy = _vec(goal)
    r = _f(r)
    org = _vec(origin)
    rho = float(params.window_radius)
    if math.hypot(gx - cx, gy - cy) <= rho:
        return (gx, gy), False
    n = params.boundary_samples
    phig = math.atan2(gy - cy, gx - cx)
    pts = [(cx + rho * math.cos(phig + 2 * math.pi * k / n),
            cy + rho * math.sin(phig + 2 * math.pi * k / n)) for k in range(n)]
    clear = _f(params.robot_radius) + _f(params.margin)
    # candidates in order of growing angular offset, counter-clockwise first on a tie
    order = [0]
    for off in range(1, n // 2 + 1):
        order += [off] if off == n - off else [off, n - off]
    for k in order:
        if not near_occupied_ref(pts[k], grid, org, r, clear):
            return pts[k], True
    return pts[0], True


# -------------------------------------------- wavefront sub-target (issue 15) -----------
# float32 arithmetic on purpose: the sub-target is an arg-min of sums of path lengths, so the
# reference reproduces JAX's rounding (Dijkstra instead of JAX's Jacobi sweeps: both give
# the least fl32 path sum, fl(d + w) being monotone in d).
_F = np.float32
_SQRT2_32 = np.float32(np.sqrt(2.0))


def free_cells_ref(grid, origin, r, clearance):
    """Cells whose centre ``origin + (ix, iy) r`` is farther than `clearance` from every
    occupied cell and the map's outside (unknown cells count free)."""
    grid = np.asarray(grid, bool)
    h, w = grid.shape
    org = _vec(origin)
    r32 = _f(r)
    occupied = [(ix, iy) for iy in range(h) for ix in range(w) if grid[iy, ix]]
    out = np.zeros((h, w), bool)
    for iy in range(h):
        for ix in range(w):
            c = (_f(org[0] + _F(ix) * _F(r32)), _f(org[1] + _F(iy) * _F(r32)))
            out[iy, ix] = not near_occupied_ref(c, grid, org, r32, clearance, occupied)
    return out


def wavefront_ref(free, seed):
    """Dijkstra over 8 neighbours (diagonal only with both side cells free), float32 sums;
    seeds keep their value unless a shorter path reaches them; only free cells are
    relaxed (`atcm_jax.window.wavefront`)."""
    free = np.asarray(free, bool)
    h, w = free.shape
    d = np.asarray(seed, np.float32).copy()
    heap = [(float(d[iy, ix]), iy, ix) for iy in range(h) for ix in range(w)
            if np.isfinite(d[iy, ix])]
    heapq.heapify(heap)
    done = np.zeros((h, w), bool)

    def isfree(iy, ix):
        return 0 <= iy < h and 0 <= ix < w and free[iy, ix]
    while heap:
        _, iy, ix = heapq.heappop(heap)
        if done[iy, ix]:
            continue
        done[iy, ix] = True
        for dy in (-1, 0, 1):
            for dx in (-1, 0, 1):
                if dy == 0 and dx == 0:
                    continue
                jy, jx = iy + dy, ix + dx
                if not isfree(jy, jx) or done[jy, jx]:
                    continue
                if dy != 0 and dx != 0:
                    # the move from (iy, ix) to (jy, jx) passes (iy, jx) and (jy, ix)
                    if not (isfree(iy, jx) and isfree(jy, ix)):
                        continue
                    nd = np.float32(d[iy, ix] + _SQRT2_32)
                else:
                    nd = np.float32(d[iy, ix] + np.float32(1.0))
                if nd < d[jy, jx]:
                    d[jy, jx] = nd
                    heapq.heappush(heap, (float(nd), jy, jx))
    return d


def _cell_offset32(xy, origin, r):
    """(ix, iy, distance from the point to its cell's centre in cells), float32."""
    r32 = _F(r)
    u = _F(_F(_F(xy[0]) - _F(origin[0])) / r32) + _F(0.5)
    v = _F(_F(_F(xy[1]) - _F(origin[1])) / r32) + _F(0.5)
    ix, iy = int(math.floor(u)), int(math.floor(v))
    ex, ey = _F(u - _F(ix + 0.5)), _F(v - _F(iy + 0.5))
    return ix, iy, np.sqrt(_F(ex * ex + ey * ey))


def seed_at_ref(xy, shape, origin, r):
    h, w = shape
    s = np.full((h, w), np.inf, np.float32)
    ix, iy, e = _cell_offset32(xy, origin, r)
    if 0 <= ix < w and 0 <= iy < h:
        s[iy, ix] = e
    return s


def goal_seed_ref(goal, shape, origin, r):
    """The goal's cell, or (goal outside the grid) every border cell at its straight-line
    distance to the goal (`atcm_jax.window.goal_seed`)."""
    h, w = shape
    s = seed_at_ref(goal, shape, origin, r)
    if np.isfinite(s).any():
        return s
    r32 = _F(r)
    gu = _F(_F(_F(goal[0]) - _F(origin[0])) / r32)
    gv = _F(_F(_F(goal[1]) - _F(origin[1])) / r32)
    for iy in range(h):
        for ix in range(w):
            if iy in (0, h - 1) or ix in (0, w - 1):
                ex, ey = _F(_F(ix) - gu), _F(_F(iy) - gv)
                s[iy, ix] = np.sqrt(_F(ex * ex + ey * ey))
    return s


_MOVES = ((1, 0), (0, 1), (-1, 0), (0, -1), (1, 1), (-1, 1), (-1, -1), (1, -1))


def descent_move_ref(ix, iy, isfree, val):
    """One move of a path descent: the free neighbour of least ``val + step`` (a diagonal
    only between two free cells; first of `_MOVES` on a tie), or None where none lowers
    ``val`` (`window.wavefront_sub_target`'s rule)."""
    best, bval = None, np.float32(np.inf)
    for dx, dy in _MOVES:
        nx, ny = ix + dx, iy + dy
        if not isfree(nx, ny):
            continue
        if dx and dy and not (isfree(nx, iy) and isfree(ix, ny)):
            continue
        c = np.float32(val(nx, ny) + (_SQRT2_32 if dx and dy else np.float32(1.0)))
        if c < bval:
            best, bval = (nx, ny), c
    if best is None or not val(*best) < val(ix, iy):
        return None
    return best


def wavefront_sub_target_ref(center, goal, perceived, origin, r, params):
    """(sub-target, on_boundary): the path descent of `atcm_jax.window.wavefront_sub_target`
    on a Dijkstra wavefront from the goal."""
    grid = np.asarray(perceived, bool)
    h, w = grid.shape
    cx, cy = _vec(center)
    gx, gy = _vec(goal)
    org = _vec(origin)
    r32 = _F(_f(r))
    clear = _f(params.robot_radius) + _f(params.margin)
    free = free_cells_ref(grid, org, float(r32), clear)
    d = wavefront_ref(free, goal_seed_ref((gx, gy), grid.shape, org, float(r32)))

    def val(ix, iy):
        return d[iy, ix] if (0 <= ix < w and 0 <= iy < h) else np.float32(np.inf)

    def isfree(ix, iy):
        return 0 <= ix < w and 0 <= iy < h and bool(free[iy, ix])
    rho_c = _F(_F(params.window_radius) / r32)
    cu = _F(_F(_F(cx) - _F(org[0])) / r32)
    cv = _F(_F(_F(cy) - _F(org[1])) / r32)
    ix0, iy0 = int(math.floor(cu + _F(0.5))), int(math.floor(cv + _F(0.5)))
    ix, iy, out = ix0, iy0, False
    for _ in range(4 * params.rw + 8):
        best = descent_move_ref(ix, iy, isfree, val)
        if best is None:
            break
        ix, iy = best
        ex, ey = _F(_F(ix) - cu), _F(_F(iy) - cv)
        if _F(ex * ex + ey * ey) > _F(rho_c * rho_c):
            out = True
            break
    gu = int(math.floor(_F(_F(_F(gx) - _F(org[0])) / r32) + _F(0.5)))
    gv = int(math.floor(_F(_F(_F(gy) - _F(org[1])) / r32) + _F(0.5)))
    if not out and (ix, iy) == (gu, gv):
        return (gx, gy), False
    if (ix, iy) != (ix0, iy0) or np.isfinite(val(ix0, iy0)):
        return (_f(org[0] + _F(ix) * r32), _f(org[1] + _F(iy) * r32)), True
    return sub_target_ref(center, goal, perceived, origin, r, params)


def update_window_ref(center, target, pose, goal, perceived, origin, r, params, force=False):
    """(center, sub_target, new_window) (SPEC §8, rules of atcm_jax.window.update_window)."""
    grid = np.asarray(perceived, bool)
    x, y, _ = _vec(pose)
    c, t = _vec(center), _vec(target)
    r32 = _f(r)
    rho = float(params.window_radius)
    reached = math.hypot(x - t[0], y - t[1]) <= _f(params.goal_tol)
    left = math.hypot(x - c[0], y - c[1]) > rho / 2
    new = bool(force) or reached or left
    if new:
        c = [x, y]
    blocked = near_occupied_ref(t, grid, _vec(origin), r32,
                                _f(params.robot_radius) + _f(params.margin))
    if new or blocked:
        rule = wavefront_sub_target_ref if params.subtarget == "wavefront" else sub_target_ref
        t, _ = rule(c, goal, grid, origin, r, params)
    return tuple(c), tuple(t), new
