"""Plain NumPy transcription of the DWA planner (`atcm_jax.planners.dwa`), loop by loop, in
float64: the costmap's inflation, navfn's potential by Dijkstra (a priority queue, not sweeps),
the path, the velocity samples, the trajectories and their scores. The oracle of its tests."""
from __future__ import annotations

import heapq
import math

import numpy as np

__all__ = ["cost_of_distance_ref", "point_distance_ref", "point_cost_ref", "inflation_costs_ref", "wavefront_ref",
           "path_ref", "samples_ref", "trajectory_ref", "score_ref",
           "oscillation_update_ref", "wave_cycle_ref", "coarse_grid_ref"]

LETHAL, INSCRIBED = 254.0, 253.0
NAV_COST_FACTOR = 0.8 / 50.0


def _cell(x, y, origin, r):
    return int(math.floor((x - origin[0]) / r + 0.5)), int(math.floor((y - origin[1]) / r + 0.5))


def cost_of_distance_ref(d, pp, params):
    R = float(params.robot_radius)
    if d <= 0:
        return LETHAL
    if d <= R:
        return INSCRIBED
    if d <= float(pp.inflation_radius):
        return 252.0 * math.exp(-float(pp.cost_scaling_factor) * (d - R))
    return 0.0


def point_distance_ref(x, y, perceived, origin, r, params, k=None):
    """Exact distance from a point to the nearest marked cell's square (outside the map is
    marked), over the cells within `k` (default: enough for the clearance test)."""
    grid = np.asarray(perceived, bool)
    h, w = grid.shape
    ix, iy = _cell(x, y, origin, r)
    k = int(params.clear_cells) + 1 if k is None else k
    best = math.inf
    for jy in range(iy - k, iy + k + 1):
        for jx in range(ix - k, ix + k + 1):
            if (0 <= jx < w and 0 <= jy < h) and not grid[jy, jx]:
                continue
            cx, cy = origin[0] + jx * r, origin[1] + jy * r
            best = min(best, math.hypot(max(abs(x - cx) - r / 2, 0.0),
                                        max(abs(y - cy) - r / 2, 0.0)))
    return best


def point_cost_ref(x, y, perceived, origin, r, pp, params):
    """Cost of one point: its exact distance to the nearest marked cell (a closed square;
    outside the map is marked) among the cells within `search_cells` of its own."""
    grid = np.asarray(perceived, bool)
    h, w = grid.shape
    ix, iy = _cell(x, y, origin, r)
    k = pp.search_cells(params.resolution)
    best = math.inf
    for jy in range(iy - k, iy + k + 1):
        for jx in range(ix - k, ix + k + 1):
            marked = not (0 <= jx < w and 0 <= jy < h) or grid[jy, jx]
            if not marked:
                continue
            cx, cy = origin[0] + jx * r, origin[1] + jy * r
            ex = max(abs(x - cx) - r / 2, 0.0)
            ey = max(abs(y - cy) - r / 2, 0.0)
            best = min(best, math.hypot(ex, ey))
    return cost_of_distance_ref(best, pp, params)


def inflation_costs_ref(perceived, origin, r, pp, params):
    grid = np.asarray(perceived, bool)
    h, w = grid.shape
    out = np.zeros((h, w))
    for iy in range(h):
        for ix in range(w):
            out[iy, ix] = point_cost_ref(origin[0] + ix * r, origin[1] + iy * r, grid, origin,
                                         r, pp, params)
    return out


def wavefront_ref(cost, goal_cell):
    """Dijkstra from the goal cell over the cells below the inscribed cost; entering a cell
    costs the step's length times 1 + NAV_COST_FACTOR * its cost; diagonal steps need both
    cells beside them free."""
    cost = np.asarray(cost, float)
    h, w = cost.shape
    free = cost < INSCRIBED
    d = np.full((h, w), math.inf)
    gx, gy = int(goal_cell[0]), int(goal_cell[1])
    if not (0 <= gx < w and 0 <= gy < h) or not free[gy, gx]:
        return d
    d[gy, gx] = 0.0
    pq = [(0.0, gx, gy)]
    while pq:
        dist, x, y = heapq.heappop(pq)
        if dist > d[y, x]:
            continue
        for dy in (-1, 0, 1):
            for dx in (-1, 0, 1):
                if dx == 0 and dy == 0:
                    continue
                nx, ny = x + dx, y + dy
                if not (0 <= nx < w and 0 <= ny < h) or not free[ny, nx]:
                    continue
                if dx and dy and not (free[y, nx] and free[ny, x]):
                    continue
                # a step between c and its neighbour n costs n's weight (the cell farther
                # from the goal) times the step's length
                nd = dist + (1.0 + NAV_COST_FACTOR * cost[ny, nx]) * math.hypot(dx, dy)
                if nd < d[ny, nx]:
                    d[ny, nx] = nd
                    heapq.heappush(pq, (nd, nx, ny))
    return d


def path_ref(nav, cost, start_cell, n_cells):
    """Steepest descent of `nav` from `start_cell`: the list of `n_cells` cells (repeating the
    last where no neighbour is lower); a diagonal step needs both cells beside it below the
    inscribed cost."""
    nav = np.asarray(nav, float)
    h, w = nav.shape
    free = np.asarray(cost) < INSCRIBED
    x, y = int(start_cell[0]), int(start_cell[1])
    cells = [(x, y)]
    for _ in range(n_cells - 1):
        here = nav[y, x] if (0 <= x < w and 0 <= y < h) else math.inf
        best, bx, by = math.inf, x, y
        for dx, dy in ((1, 0), (-1, 0), (0, 1), (0, -1), (1, 1), (1, -1), (-1, 1), (-1, -1)):
            nx, ny = x + dx, y + dy
            if not (0 <= nx < w and 0 <= ny < h):
                continue
            if dx and dy and not (0 <= y < h and 0 <= x < w and free[y, nx] and free[ny, x]):
                continue
            if nav[ny, nx] < best:
                best, bx, by = nav[ny, nx], nx, ny
        if best < here:
            x, y = bx, by
        cells.append((x, y))
    return cells


def samples_ref(v, w, pp, params):
    dt = float(params.dt)
    vlo = max(0.0, v - float(pp.acc_lim_x) * dt)
    vhi = min(float(params.v_max), v + float(pp.acc_lim_x) * dt)
    wlo = max(-float(params.omega_max), w - float(pp.acc_lim_theta) * dt)
    whi = min(float(params.omega_max), w + float(pp.acc_lim_theta) * dt)
    nx, nw = int(pp.vx_samples), int(pp.vth_samples)
    vxs = [vlo + (vhi - vlo) * i / (nx - 1) for i in range(nx)] if nx > 1 else [vhi]
    ws = [wlo + (whi - wlo) * i / (nw - 1) for i in range(nw)] if nw > 1 else \
        [(wlo + whi) / 2]
    if wlo < 0 < whi:
        j = min(range(nw), key=lambda i: abs(ws[i]))
        ws[j] = 0.0
    return [(a, b) for a in vxs for b in ws]


def trajectory_ref(pose, vx, vth, pp):
    """Euler steps at constant velocity: the K points after each step, the final heading."""
    x, y, th = (float(v) for v in pose)
    K = int(pp.sim_points)
    h = float(pp.sim_time) / K
    pts = []
    for _ in range(K):
        x += vx * math.cos(th) * h
        y += vx * math.sin(th) * h
        th += vth * h
        pts.append((x, y))
    return pts, th


def _seg_dist(p, a, b):
    ax, ay = a
    bx, by = b
    px, py = p
    L2 = (bx - ax) ** 2 + (by - ay) ** 2
    s = 0.0 if L2 == 0 else min(max(((px - ax) * (bx - ax) + (py - ay) * (by - ay)) / L2, 0), 1)
    return math.hypot(ax + s * (bx - ax) - px, ay + s * (by - ay) - py)


def score_ref(pose, vx, vth, perceived, nav, path, goal, osc_sign, origin, r, pp, params,
              nav_origin=None, nav_r=None):
    """The cost of one trajectory (+inf: illegal); `path`: the used path points (world);
    `nav` on its own grid (`nav_origin`, `nav_r`; default the map's), in its own cells."""
    nav = np.asarray(nav, float)
    no = np.asarray(origin if nav_origin is None else nav_origin, float)
    nr = float(r if nav_r is None else nav_r)
    h, w = np.asarray(perceived).shape
    pts, th_end = trajectory_ref(pose, vx, vth, pp)
    # legal: the robot disc grown by half the margin clear of every marked cell at every
    # point (exact)
    clear = float(params.robot_radius) + 0.5 * float(params.margin)
    if any(point_distance_ref(px, py, perceived, origin, r, params) <= clear for px, py in pts):
        return math.inf
    # the inflation layer at the cell centre of each point (outside the map lethal)
    grid = np.asarray(perceived, bool)
    occ = 0.0
    for px, py in pts:
        ix, iy = _cell(px, py, origin, r)
        if 0 <= ix < w and 0 <= iy < h:
            c = point_cost_ref(origin[0] + ix * r, origin[1] + iy * r, grid, origin, r, pp,
                               params)
        else:
            c = LETHAL
        occ = max(occ, c)
    if osc_sign != 0 and np.sign(vth) == -osc_sign:
        return math.inf
    # ROS's generator makes no sample slower than both minimum speeds
    if abs(vx) + 1e-4 < float(pp.min_vel_trans) and abs(vth) + 1e-4 < float(pp.min_vel_theta):
        return math.inf
    fpd = float(pp.forward_point_distance)
    end = pts[-1]
    front = (end[0] + fpd * math.cos(th_end), end[1] + fpd * math.sin(th_end))
    path = list(path)[:pp.local_cells(params.resolution)]       # the local part of the plan
    segs = list(zip(path[:-1], path[1:])) if len(path) > 1 else [(path[0], path[0])]

    def path_dist(p):
        return min(_seg_dist(p, a, b) for a, b in segs) / r

    gx, gy = _cell(goal[0], goal[1], no, nr)
    nh, nw = nav.shape

    def goal_dist(p):
        # the potential's cells around p (its grid), its values counted in cells of r
        cx, cy = _cell(p[0], p[1], no, nr)
        g = math.inf
        for jy in range(cy - 1, cy + 2):
            for jx in range(cx - 1, cx + 2):
                if 0 <= jx < nw and 0 <= jy < nh and math.isfinite(nav[jy, jx]):
                    g = min(g, nav[jy, jx] * nr / r + math.hypot(p[0] - no[0] - jx * nr,
                                                                 p[1] - no[1] - jy * nr) / r)
        straight = math.hypot(p[0] - goal[0], p[1] - goal[1]) / r
        if max(abs(cx - gx), abs(cy - gy)) <= 1:
            g = min(g, straight)
        return g if math.isfinite(g) else straight

    ang = math.atan2(goal[1] - pose[1], goal[0] - pose[0])
    gf = (goal[0] + fpd * math.cos(ang), goal[1] + fpd * math.sin(ang))

    def front_dist(p):
        cx, cy = _cell(p[0], p[1], no, nr)
        if max(abs(cx - gx), abs(cy - gy)) <= 1:
            return math.hypot(p[0] - gf[0], p[1] - gf[1]) / r
        return goal_dist(p) + fpd / r

    near = (pose[0] - goal[0]) ** 2 + (pose[1] - goal[1]) ** 2 <= fpd ** 2
    half = 0.5 * r
    total = (half * float(pp.path_distance_bias) * path_dist(end)
             + half * float(pp.goal_distance_bias) * goal_dist(end)
             + (0.0 if near else half * float(pp.path_distance_bias) * path_dist(front))
             + half * float(pp.goal_distance_bias) * front_dist(front)
             + float(pp.occdist_scale) * occ)
    return total


def coarse_grid_ref(perceived, f):
    """The obstacle layer on cells of f x f map cells: a coarse cell is marked where any of
    its map cells is, or where its block reaches beyond the map."""
    grid = np.asarray(perceived, bool)
    h, w = grid.shape
    hc, wc = -(-h // f), -(-w // f)
    out = np.zeros((hc, wc), bool)
    for cy in range(hc):
        for cx in range(wc):
            for y in range(cy * f, cy * f + f):
                for x in range(cx * f, cx * f + f):
                    if not (y < h and x < w) or grid[y, x]:
                        out[cy, cx] = True
    return out


def oscillation_update_ref(osc_sign, rot_prev, osc_pose, pose, v, w, valid, pp):
    """OscillationCostFunction::updateOscillationFlags (rotation only: v >= 0 here):
    returns the new (osc_sign, rot_prev, osc_pose)."""
    if not valid:
        return osc_sign, rot_prev, tuple(osc_pose)
    osc_pose = tuple(float(x) for x in osc_pose)
    if abs(v) <= float(pp.min_vel_trans):
        if w < 0:
            if rot_prev > 0:                   # rotating_pos_ -> rot_neg_only_
                osc_sign, osc_pose = -1.0, tuple(float(x) for x in pose)
            rot_prev = -1.0
        elif w > 0:
            if rot_prev < 0:
                osc_sign, osc_pose = 1.0, tuple(float(x) for x in pose)
            rot_prev = 1.0
    if osc_sign != 0:
        dth = float(pose[2]) - osc_pose[2]
        dth = math.atan2(math.sin(dth), math.cos(dth))
        if (math.hypot(pose[0] - osc_pose[0], pose[1] - osc_pose[1])
                > float(pp.oscillation_reset_dist) or abs(dth) > float(pp.oscillation_reset_angle)):
            osc_sign, rot_prev = 0.0, 0.0
    return osc_sign, rot_prev, osc_pose


def wave_cycle_ref(d, cost):
    """One relaxation cycle of the wavefront (`dwa.wave_cycle`), loop by loop: a Jacobi
    Bellman-Ford sweep over the 8 neighbours (diagonals without corner cutting), then the
    Gauss-Seidel line passes +x, -x, +y, -y (each cell from its predecessor on the line)."""
    cost = np.asarray(cost, float)
    d = np.asarray(d, float)
    h, w = d.shape
    free = cost < INSCRIBED
    wt = np.where(free, 1.0 + NAV_COST_FACTOR * cost, math.inf)
    out = d.copy()
    for y in range(h):
        for x in range(w):
            if not free[y, x]:
                out[y, x] = math.inf
                continue
            for dy in (-1, 0, 1):
                for dx in (-1, 0, 1):
                    ny, nx = y + dy, x + dx
                    if (dx == 0 and dy == 0) or not (0 <= nx < w and 0 <= ny < h):
                        continue
                    if dx and dy and not (free[ny, x] and free[y, nx]):
                        continue
                    out[y, x] = min(out[y, x], d[ny, nx] + wt[y, x] * math.hypot(dx, dy))
    for y in range(h):
        for x in range(1, w):
            out[y, x] = min(out[y, x], out[y, x - 1] + wt[y, x])
        for x in range(w - 2, -1, -1):
            out[y, x] = min(out[y, x], out[y, x + 1] + wt[y, x])
    for x in range(w):
        for y in range(1, h):
            out[y, x] = min(out[y, x], out[y - 1, x] + wt[y, x])
        for y in range(h - 2, -1, -1):
            out[y, x] = min(out[y, x], out[y + 1, x] + wt[y, x])
    return out
