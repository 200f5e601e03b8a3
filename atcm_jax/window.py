"""The perceived window map and the rolling window with its sub-target (SPEC §1, §8).

Grid convention (as `scan.py`): in cell units ``u = (x - ox) / r + 1/2``, ``v = (y - oy) / r +
1/2`` cell ``(ix, iy)`` is the closed square ``[ix, ix+1] x [iy, iy+1]``, Eq. 2 is
``(floor(u), floor(v))``, and cells outside the map count as occupied.

**Clearance test** (``R + margin`` from occupied cells, used here for the sub-target and by
`morphin` for the arcs). Instead of distances to all cells, each cell carries a bit code of
the occupancy of the ``(2 reach + 1)^2`` cells around it (`neighbourhood_codes`, once per step,
``O(H W)``); a point reads the code of its own cell (one look-up) and tests the exact
point-to-closed-square distance to each set bit. This is exact whenever the clearance is at
most `reach` cells (default 1: ``R + margin <= r``; the defaults give 0.3 m vs 0.5 m); with a
larger clearance, cells farther away than `reach` are not seen.

**Perceived map update** (`update_perceived`): cells that beams pass through are cleared first
(if ``params.clearing``), then the cells of this scan's STATIC / NEW points are marked, so a
cell hit by one beam and crossed by another stays occupied. Details in its docstring.
"""
from __future__ import annotations

import jax.numpy as jnp

from .geometry import beam_angles, beam_to_world, world_to_cell
from .prediction import NEW, STATIC
from .scan import DIR_EPS

__all__ = ["neighbourhood_codes", "near_occupied", "update_perceived", "sub_target",
           "update_window", "MARK_NUDGE", "CLEAR_TOL"]

#: a beam's point is taken this many cells beyond its range before Eq. 2, so that a point on
#: the face of the cell it hit falls in that cell (the scanner returns the exact entry point
#: into a closed cell; Eq. 2 on the face itself would pick the cell in front half the time).
#: Same value as clustering's CELL_NUDGE, so the marked cell is the cluster's point cell.
MARK_NUDGE = 1e-3
#: a beam clears only cells it enters more than this many cells before its return (float32
#: rounding of the range must not clear the hit cell itself).
CLEAR_TOL = 1e-3


def _max_reach_check(reach: int) -> None:
    if not isinstance(reach, int) or not 1 <= reach <= 2:
        raise ValueError(f"reach must be 1 or 2 cells (a bit code of (2 reach + 1)^2 <= 25 "
                         f"cells), got {reach!r}")


def neighbourhood_codes(grid, reach: int = 1):
    """Bit codes of the occupancy around every cell of the map and of a one-cell border ring.

    grid: bool ``[H, W]`` -> int32 ``[H + 2, W + 2]``; entry ``[iy + 1, ix + 1]`` has bit
    ``(dy + reach) * (2 reach + 1) + (dx + reach)`` set iff cell ``(ix + dx, iy + dy)`` is
    occupied (outside the map: occupied). Indices beyond the ring are clipped onto it, whose
    own bit is set, so any point outside the map reads "occupied at distance 0".
    """
    _max_reach_check(reach)
    g = jnp.asarray(grid, bool)
    h, w = g.shape
    pad = reach + 1
    occ = jnp.pad(g, pad, constant_values=True).astype(jnp.int32)
    n = 2 * reach + 1
    code = jnp.zeros((h + 2, w + 2), jnp.int32)
    for dy in range(-reach, reach + 1):
        for dx in range(-reach, reach + 1):
            bit = (dy + reach) * n + (dx + reach)
            sl = occ[pad - 1 + dy:pad - 1 + dy + h + 2, pad - 1 + dx:pad - 1 + dx + w + 2]
            code = code | (sl << bit)
    return code


def near_occupied(points, codes, origin, r, clearance, reach: int = 1):
    """True where a point is within `clearance` (m) of an occupied closed cell (or outside).

    points: ``[..., 2]`` world; codes: from `neighbourhood_codes(grid, reach)`; origin ``[2]``;
    r: resolution. Exact for ``clearance <= reach * r`` (module doc). Returns bool ``[...]``.
    """
    _max_reach_check(reach)
    hp, wp = codes.shape
    u = (points[..., 0] - origin[0]) / r + 0.5
    v = (points[..., 1] - origin[1]) / r + 0.5
    fu, fv = jnp.floor(u), jnp.floor(v)
    ix = jnp.clip(fu.astype(jnp.int32) + 1, 0, wp - 1)
    iy = jnp.clip(fv.astype(jnp.int32) + 1, 0, hp - 1)
    code = codes.reshape(-1)[iy * wp + ix]
    au, av = u - fu, v - fv                                # position inside the cell, [0, 1)
    c2 = (clearance / r) ** 2
    n = 2 * reach + 1
    hit = jnp.zeros(u.shape, bool)
    for dy in range(-reach, reach + 1):
        ey = jnp.maximum(jnp.maximum(dy - av, 0.0), av - (dy + 1))   # to the closed square
        for dx in range(-reach, reach + 1):
            ex = jnp.maximum(jnp.maximum(dx - au, 0.0), au - (dx + 1))
            bit = (dy + reach) * n + (dx + reach)
            occ = ((code >> bit) & 1) == 1
            hit = hit | (occ & (ex * ex + ey * ey <= c2))
    return hit


def update_perceived(perceived, pose, ranges, beam_label, origin, r, params, *,
                     mark_nudge: float = MARK_NUDGE, clear_tol: float = CLEAR_TOL):
    """One step of the window map (SPEC §1).

    perceived: bool ``[H, W]``; pose ``[3]``; ranges ``[N]`` (m; +inf no return, NaN dropped);
    beam_label int ``[N]`` (STATIC / NEW / DYNAMIC of the beam's cluster, -1 none);
    origin ``[2]``, r: the grid's. Returns the new bool ``[H, W]``.

    * clearing (``params.clearing``): every non-NaN beam clears the cells its ray enters
      strictly before its return (more than `clear_tol` cells before it), the cell it starts in
      included; a beam with no return clears up to the sensor range ``scan_cells * r`` (longer
      noisy returns are clipped to it). Exact traversal: the start cell plus, at every crossing
      of a grid line, the cell on the far side (at an exact grid corner one of the cells that
      only touch the ray there, which is free under the closed-cell convention anyway).
    * marking: cell (Eq. 2) of the point of every finite beam labelled STATIC or NEW, taken
      `mark_nudge` cells beyond the range (`MARK_NUDGE`); points outside the map mark nothing.
      DYNAMIC points are not marked. All other cells keep their value.
    """
    f32 = jnp.float32
    grid = jnp.asarray(perceived, bool)
    h, w = grid.shape
    pose = jnp.asarray(pose, f32)
    origin = jnp.asarray(origin, f32)
    r = jnp.asarray(r, f32)
    ranges = jnp.asarray(ranges, f32)
    label = jnp.asarray(beam_label)
    alpha = beam_angles(params)
    flat = grid.reshape(-1)
    dump = h * w                                   # scatter slot for "no cell"

    def flat_index(ix, iy, ok):
        ok = ok & (ix >= 0) & (ix < w) & (iy >= 0) & (iy < h)
        return jnp.where(ok, iy * w + ix, dump)

    if params.clearing:
        ang = pose[2] + alpha
        c, s = jnp.cos(ang), jnp.sin(ang)
        c = jnp.where(jnp.abs(c) < DIR_EPS, 0.0, c)     # as the scanner: axis beams stay on axis
        s = jnp.where(jnp.abs(s) < DIR_EPS, 0.0, s)
        u0 = (pose[0] - origin[0]) / r + 0.5
        v0 = (pose[1] - origin[1]) / r + 0.5
        n_max = params.scan_cells
        length = jnp.where(jnp.isnan(ranges), -1.0,
                           jnp.minimum(jnp.where(jnp.isinf(ranges), n_max, ranges / r), n_max))
        limit = length - clear_tol                       # cells entered before this are free
        idx = [jnp.broadcast_to(flat_index(jnp.floor(u0).astype(jnp.int32),
                                           jnp.floor(v0).astype(jnp.int32), True),
                                ranges.shape)]
        idx[0] = jnp.where(limit > 0, idx[0], dump)

        def crossings(a0, b0, da, db, a_is_x):
            pos = da > 0
            first = jnp.where(pos, jnp.floor(a0) + 1.0, jnp.ceil(a0) - 1.0)
            step = jnp.where(pos, 1.0, -1.0)
            inv = 1.0 / jnp.where(da == 0, 1.0, da)
            out = []
            for k in range(n_max + 1):                   # at most n_max + 1 lines per axis
                bnd = first + step * k
                t = (bnd - a0) * inv
                ok = (da != 0) & (t < limit)
                ia = jnp.where(pos, bnd, bnd - 1.0).astype(jnp.int32)   # far side
                ib = jnp.floor(b0 + t * db).astype(jnp.int32)
                ix, iy = (ia, ib) if a_is_x else (ib, ia)
                out.append(flat_index(ix, iy, ok))
            return out

        idx += crossings(u0, v0, c, s, True) + crossings(v0, u0, s, c, False)
        cleared = jnp.zeros(h * w + 1, bool).at[jnp.concatenate(idx)].set(True)[:h * w]
        flat = flat & ~cleared

    # marking (SPEC §1): points of STATIC / NEW clusters, Eq. 1 then Eq. 2
    mark = jnp.isfinite(ranges) & ((label == STATIC) | (label == NEW))
    pts = beam_to_world(pose, ranges + mark_nudge * r, alpha)
    cell = world_to_cell(jnp.where(mark[:, None], pts, 0.0), origin, r)
    midx = flat_index(cell[:, 0], cell[:, 1], mark)
    marked = jnp.zeros(h * w + 1, bool).at[midx].set(True)[:h * w]
    return (flat | marked).reshape(h, w)


def sub_target(center, goal, codes, origin, r, params, *, reach: int = 1):
    """Sub-target of the window centred at `center` (SPEC §8).

    center, goal: ``[2]``; codes: `neighbourhood_codes` of the perceived grid. Returns
    ``(sub_target [2], on_boundary bool)``.

    The goal itself if ``|goal - center| <= rw r``. Otherwise the boundary samples are
    ``center + rw r (cos phi_k, sin phi_k)``, ``phi_k = phi_goal + 2 pi k / n_b``: sample 0
    points at the goal, and the distance to the goal grows with the angular offset
    ``min(k, n_b - k)``; the sub-target is the free sample (clearance ``R + margin`` from
    occupied perceived cells and the map's outside) of smallest offset, the counter-clockwise
    one (``k <= n_b / 2``) on a tie. Ranking by the integer offset makes ties exact instead of
    decided by rounding. If no sample is free: sample 0, the boundary point nearest the goal.
    """
    f32 = jnp.float32
    center = jnp.asarray(center, f32)
    goal = jnp.asarray(goal, f32)
    rho = params.rw * jnp.asarray(r, f32)
    d = goal - center
    dist = jnp.sqrt(d[0] * d[0] + d[1] * d[1])
    inside = dist <= rho
    n = params.boundary_samples
    k = jnp.arange(n)
    phi = jnp.arctan2(d[1], d[0]) + (2 * jnp.pi / n) * k.astype(f32)
    pts = center + rho * jnp.stack([jnp.cos(phi), jnp.sin(phi)], -1)            # [n_b, 2]
    free = ~near_occupied(pts, codes, origin, r, params.robot_radius + params.margin, reach)
    rank = 2 * jnp.minimum(k, n - k) + (k > n // 2)     # 0, 1 (ccw), 2 (cw), 3 (ccw), ...
    best = jnp.argmin(jnp.where(free, rank, 2 * n + 2))
    best = jnp.where(jnp.any(free), best, 0)
    target = jnp.where(inside, goal, pts[best])
    return target, ~inside


def update_window(center, target, pose, goal, perceived, origin, r, params, *, force=False,
                  codes=None, reach: int = 1):
    """Rolling window (SPEC §8). Returns ``(center [2], sub_target [2], new_window bool)``.

    center, target: the current window centre and sub-target ``[2]``; pose ``[3]``; goal
    ``[2]``; perceived: bool ``[H, W]`` (the window map after this step's update); origin,
    r: the grid's; force: build a window regardless (episode start); codes: optional
    precomputed `neighbourhood_codes(perceived, reach)`.

    A new window, centred at the robot, is built when ``force``, when the robot is within
    ``goal_tol`` of its sub-target, or when it is farther than ``rw r / 2`` from the window
    centre. Rule added here: if the current sub-target has since become non-free in the
    perceived map (a newly seen obstacle within ``R + margin``), it is re-chosen on the
    *same* window (``new_window`` stays False), so the robot does not aim into a wall.
    """
    f32 = jnp.float32
    center = jnp.asarray(center, f32)
    target = jnp.asarray(target, f32)
    pr = jnp.asarray(pose, f32)[:2]
    if codes is None:
        codes = neighbourhood_codes(perceived, reach)
    rho = params.rw * jnp.asarray(r, f32)
    reached = jnp.sum((pr - target) ** 2) <= params.goal_tol ** 2
    left = jnp.sum((pr - center) ** 2) > (rho / 2) ** 2
    new = jnp.asarray(force, bool) | reached | left
    blocked = near_occupied(target, codes, origin, r, params.robot_radius + params.margin, reach)
    new_center = jnp.where(new, pr, center)
    candidate, _ = sub_target(new_center, goal, codes, origin, r, params, reach=reach)
    new_target = jnp.where(new | blocked, candidate, target)
    return new_center, new_target, new
