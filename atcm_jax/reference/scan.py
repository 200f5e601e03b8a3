"""Reference scanner (SPEC §2): one beam at a time, tested against every occupied cell.

Each occupied cell (and each cell of the one-cell border around the map, which counts as
occupied) is a closed square; a beam's static range is the smallest ray parameter at which it
touches any of them (slab test). This is a different algorithm from the JAX grid traversal on
purpose: agreement of the two is evidence that both are right.
"""
from __future__ import annotations

import math

import numpy as np

DIR_EPS = 1e-6  # same snapping of axis-aligned directions as atcm_jax.scan


def beam_angles_ref(params):
    return np.array([math.radians(float(np.float32(params.fov_start_deg))
                                  + float(np.float32(params.beam_step_deg)) * i)
                     for i in range(params.n_beams)])


def beam_to_world_ref(pose, rho, alpha):
    """Eq. 1."""
    x, y, th = (float(v) for v in pose)
    return x + rho * math.cos(th + alpha), y + rho * math.sin(th + alpha)


def world_to_cell_ref(xy, origin, resolution):
    """Eq. 2."""
    return (math.floor((xy[0] - origin[0]) / resolution + 0.5),
            math.floor((xy[1] - origin[1]) / resolution + 0.5))


def _ray_box(px, py, c, s, boxes):
    """Ray parameter at which p + t (c, s), t >= 0, first touches each closed box (``[n, 4]``:
    x0, x1, y0, y1 per row; +inf where it misses): the slab test, elementwise in float64."""
    def slab(p, d, lo, hi):
        # parameter interval in which p + t d lies in [lo, hi]
        if d == 0.0:
            inside = (lo <= p) & (p <= hi)
            return np.where(inside, -math.inf, math.inf), np.where(inside, math.inf, -math.inf)
        t1, t2 = (lo - p) / d, (hi - p) / d
        return np.minimum(t1, t2), np.maximum(t1, t2)
    lx, hx = slab(px, c, boxes[:, 0], boxes[:, 1])
    ly, hy = slab(py, s, boxes[:, 2], boxes[:, 3])
    lo, hi = np.maximum(lx, ly), np.minimum(hx, hy)
    lo0 = np.maximum(lo, 0.0)
    return np.where(hi >= lo0, lo0, math.inf)


def _ray_disc(px, py, c, s, cx, cy, a):
    qx, qy = px - cx, py - cy
    b = c * qx + s * qy
    cc = qx * qx + qy * qy - a * a
    if cc <= 0:
        return 0.0
    disc = b * b - cc
    if disc < 0:
        return math.inf
    t = -b - math.sqrt(disc)
    return t if t >= 0 else math.inf


def scan_ref(world, pose, t, params, beams=None):
    """Ranges [n_beams] (float64, +inf for no return) and hit ids [n_beams] (int).

    `beams`: optional indices of the beams to compute (the others stay +inf / -1)."""
    occ = np.asarray(world.occupancy, bool)
    h, w = occ.shape
    r = float(np.float32(world.resolution))
    ox, oy = (float(v) for v in np.asarray(world.origin, np.float32))
    x, y, th = (float(v) for v in np.asarray(pose, np.float32))
    rmax = params.range_m
    # occupied squares in metres: map cells plus the border ring, only those within range
    padded = np.pad(occ, 1, constant_values=True)
    boxes = []
    for iy in range(h + 2):
        for ix in range(w + 2):
            if not padded[iy, ix]:
                continue
            cx, cy = ox + (ix - 1) * r, oy + (iy - 1) * r
            # distance from the robot to the square
            dx = max(abs(x - cx) - r / 2, 0.0)
            dy = max(abs(y - cy) - r / 2, 0.0)
            if math.hypot(dx, dy) <= rmax + r:
                # in cell units, as the JAX side measures (converted to metres per beam)
                x0, x1, y0, y1 = cx - r / 2, cx + r / 2, cy - r / 2, cy + r / 2
                boxes.append(((x0 - ox) / r, (x1 - ox) / r, (y0 - oy) / r, (y1 - oy) / r))
    boxes = np.asarray(boxes, np.float64).reshape(-1, 4)
    dyn = []
    for k in range(int(np.asarray(world.dyn_mask).shape[0])):
        if not bool(world.dyn_mask[k]):
            continue
        t_on, t_off = float(world.dyn_t_on[k]), float(world.dyn_t_off[k])
        if not (t_on <= t < t_off):
            continue
        px, py = (float(v) for v in np.asarray(world.dyn_pos[k], np.float32))
        vx, vy = (float(v) for v in np.asarray(world.dyn_vel[k], np.float32))
        cx, cy = px + vx * (t - t_on), py + vy * (t - t_on)
        sx, sy = (float(v) for v in np.asarray(world.dyn_size[k], np.float32))
        dyn.append((k, int(world.dyn_kind[k]), cx, cy, sx, sy))

    alphas = beam_angles_ref(params)
    ranges = np.full(params.n_beams, np.inf)
    hits = np.full(params.n_beams, -1, dtype=np.int64)
    for i in (range(params.n_beams) if beams is None else beams):
        a = alphas[i]
        c, s = math.cos(th + a), math.sin(th + a)
        c = 0.0 if abs(c) < DIR_EPS else c
        s = 0.0 if abs(s) < DIR_EPS else s
        # every square at once (`_ray_box` is elementwise)
        best, best_id = math.inf, -1
        if len(boxes):
            tt = float(np.min(_ray_box((x - ox) / r, (y - oy) / r, c, s, boxes))) * r
            if tt < best:
                best, best_id = tt, 0
        for (k, kind, cx, cy, sx, sy) in dyn:
            if kind == 0:
                tt = _ray_disc(x, y, c, s, cx, cy, sx)
            else:
                tt = float(_ray_box(x, y, c, s, np.array([[cx - sx, cx + sx, cy - sy,
                                                           cy + sy]]))[0])
            if tt < best:            # ties go to the static cell, as in the JAX scanner
                best, best_id = tt, k + 1
        if best <= rmax:
            ranges[i], hits[i] = best, best_id
    return ranges, hits
