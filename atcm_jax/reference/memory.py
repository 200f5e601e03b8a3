"""Reference of the coarse memory of the whole map (`atcm_jax.memory`, ``Params.subtarget =
'memory'``): loops over cells, float32 sums where the JAX side ranks by them (as the wavefront
reference of `decision`), the window map's own reference for the scan update and the
clearance tests."""
from __future__ import annotations

import math

import numpy as np

from ..params import cells_for
from .decision import (descent_move_ref, free_cells_ref, goal_seed_ref, near_occupied_ref,
                       sub_target_ref, update_perceived_ref)

_F = np.float32
_SQRT2 = np.float32(np.sqrt(2.0))


def memory_cell_ref(params) -> float:
    return max(float(params.memory_cell), float(params.resolution))


def memory_shape_ref(params, world_shape):
    """Coarse cells whose centres cover the world's extent ``[-r/2, (n - 1/2) r]``."""
    r, c = float(params.resolution), memory_cell_ref(params)
    out = []
    for n in world_shape:
        edge = (n - 0.5) * r                 # the world's far edge; coarse cell k: (k +- 1/2) c
        k = 0
        while (k + 0.5) * c < edge - 1e-6 * c:
            k += 1
        out.append(k + 1)
    return tuple(out)


def passable_ref(grid, params):
    return free_cells_ref(grid, (0.0, 0.0), memory_cell_ref(params),
                          float(_F(params.memory_clearance)))


def wall_cost_ref(grid, params):
    grid = np.asarray(grid, bool)
    h, w = grid.shape
    cost = _F(_F(params.memory_wall_cost) / _F(memory_cell_ref(params)))
    out = np.zeros((h, w), np.float32)
    for iy in range(h):
        for ix in range(w):
            if any(grid[jy, jx] for jy in range(max(iy - 1, 0), min(iy + 2, h))
                   for jx in range(max(ix - 1, 0), min(ix + 2, w)) if (jy, jx) != (iy, ix)):
                out[iy, ix] = cost
    return out


def bellman_sweeps_ref(dist, free, seed, n, extra=None):
    """`n` Jacobi sweeps: a free cell takes ``min(seed, extra + min over neighbours of d + w)``
    (diagonal only with both cells beside the move free), any other cell its seed."""
    free = np.asarray(free, bool)
    seed = np.asarray(seed, np.float32)
    h, w = free.shape
    ex = np.zeros((h, w), np.float32) if extra is None else np.asarray(extra, np.float32)
    d = np.asarray(dist, np.float32).copy()

    def isfree(iy, ix):
        return 0 <= iy < h and 0 <= ix < w and free[iy, ix]
    for _ in range(n):
        nd = seed.copy()
        for iy in range(h):
            for ix in range(w):
                if not free[iy, ix]:
                    continue
                best = np.float32(np.inf)
                for dy in (-1, 0, 1):
                    for dx in (-1, 0, 1):
                        jy, jx = iy + dy, ix + dx
                        if (dy == 0 and dx == 0) or not (0 <= jy < h and 0 <= jx < w):
                            continue
                        if dy and dx:
                            if not (isfree(iy + dy, ix) and isfree(iy, ix + dx)):
                                continue
                            v = np.float32(d[jy, jx] + _SQRT2)
                        else:
                            v = np.float32(d[jy, jx] + np.float32(1.0))
                        best = min(best, v)
                nd[iy, ix] = min(seed[iy, ix], np.float32(best + ex[iy, ix]))
        d = nd
    return d


def store_dist_ref(d):
    """float32: the goal distance as the memory stores it (`atcm_jax.memory.store_dist`),
    read back: rounded to 1/32 cell (half to even), +inf from 65535/32 cells on."""
    q = np.round(np.asarray(d, np.float32) * _F(32))
    return np.where(q < 65535, q / _F(32), np.inf).astype(np.float32)


def memory_update_ref(grid, dist, pose, ranges, beam_label, goal, origin, params):
    """``(grid, dist)`` after one step (`atcm_jax.memory.memory_update`; `dist` as stored,
    `store_dist_ref`)."""
    c = memory_cell_ref(params)
    mp = params.for_resolution(c)
    g = update_perceived_ref(grid, pose, ranges, beam_label, origin, c, mp)
    seed = goal_seed_ref(goal, g.shape, origin, c)
    d = bellman_sweeps_ref(dist, passable_ref(g, params), seed, params.memory_sweeps,
                           wall_cost_ref(g, params))
    return g, store_dist_ref(d)


def goal_distance_ref(point, dist, origin, params):
    c = _F(memory_cell_ref(params))
    h, w = dist.shape
    ix = int(math.floor(_F(_F(_F(point[0]) - _F(origin[0])) / c) + _F(0.5)))
    iy = int(math.floor(_F(_F(_F(point[1]) - _F(origin[1])) / c) + _F(0.5)))
    best = np.float32(np.inf)
    for dy in (-1, 0, 1):
        for dx in (-1, 0, 1):
            if 0 <= ix + dx < w and 0 <= iy + dy < h:
                wgt = np.float32(0.0) if dx == dy == 0 else (_SQRT2 if dx and dy
                                                             else np.float32(1.0))
                best = min(best, np.float32(dist[iy + dy, ix + dx] + wgt))
    return float(np.float32(best * c))


def memory_path_ref(start, grid, dist, origin, params, max_dist):
    """The descent of `atcm_jax.memory.memory_path`: the list of cells (ix, iy) from the
    start's cell."""
    c = _F(memory_cell_ref(params))
    free = passable_ref(grid, params)
    h, w = free.shape
    su = _F(_F(_F(start[0]) - _F(origin[0])) / c)
    sv = _F(_F(_F(start[1]) - _F(origin[1])) / c)
    lim = _F(_F(max_dist) / c)

    def val(ix, iy):
        return dist[iy, ix] if (0 <= ix < w and 0 <= iy < h) else np.float32(np.inf)

    def isfree(ix, iy):
        return 0 <= ix < w and 0 <= iy < h and bool(free[iy, ix])
    ix, iy = int(math.floor(su + _F(0.5))), int(math.floor(sv + _F(0.5)))
    cells = [(ix, iy)]
    steps = 2 * cells_for(params.window_radius, float(c)) + 4
    for _ in range(steps):
        best = descent_move_ref(ix, iy, isfree, val)
        if best is None:
            break
        ex, ey = _F(_F(best[0]) - su), _F(_F(best[1]) - sv)
        if not _F(ex * ex + ey * ey) <= _F(lim * lim):
            break
        ix, iy = best
        cells.append(best)
    return cells


def memory_sub_target_ref(pose, goal, perceived, porigin, r, grid, dist, origin, params,
                          memory_of=None):
    """``(sub_target, reachable)`` of `atcm_jax.memory.memory_sub_target`: the farthest path
    cell in sight of the robot on the window map `perceived` (origin `porigin`, cell `r`)."""
    mp = params if memory_of is None else memory_of
    c = _F(memory_cell_ref(mp))
    p0 = (float(_F(pose[0])), float(_F(pose[1])))
    cells = memory_path_ref(p0, grid, dist, origin, mp, params.window_radius)
    if len(cells) < 2:
        t, _ = sub_target_ref(p0, goal, perceived, porigin, r, params)
        return tuple(t), False
    gx = int(math.floor(_F(_F(_F(goal[0]) - _F(origin[0])) / c) + _F(0.5)))
    gy = int(math.floor(_F(_F(_F(goal[1]) - _F(origin[1])) / c) + _F(0.5)))
    pts = []
    for ix, iy in cells:
        if (ix, iy) == (gx, gy):
            pts.append((float(_F(goal[0])), float(_F(goal[1]))))
        else:
            pts.append((float(_F(_F(origin[0]) + _F(ix) * c)),
                        float(_F(_F(origin[1]) + _F(iy) * c))))
    m = 2 * params.ref_rw
    clear = float(_F(params.robot_radius) + _F(params.margin))
    grid_p = np.asarray(perceived, bool)
    occupied = [(ix, iy) for iy in range(grid_p.shape[0]) for ix in range(grid_p.shape[1])
                if grid_p[iy, ix]]
    best = 1
    for k in range(1, len(pts)):
        seen = True
        for i in range(1, m + 1):
            t = _F(i / m)
            x = _F(_F(p0[0]) + _F(t * _F(_F(pts[k][0]) - _F(p0[0]))))
            y = _F(_F(p0[1]) + _F(t * _F(_F(pts[k][1]) - _F(p0[1]))))
            if near_occupied_ref((float(x), float(y)), grid_p, porigin, r, clear, occupied):
                seen = False
                break
        if seen:
            best = k
    return pts[best], True
