"""Where a robot may start and stop on a map: the check that a start or goal keeps the inflated
robot clear of the walls (`check_start_goal`), and random feasible start/goal pairs on a map
(`random_pairs`).

A robot-centre position is *free for the inflated robot* when it lies at least the clearance
``R + margin`` (`Params.robot_radius` + `Params.margin`) from every occupied cell (a closed
square of side r) and from the outside of the map (the border is a wall): the rule of
`worldgen.inflate`, which the random-world generator uses for its starts and goals.
"""
from __future__ import annotations

import math

import jax
import jax.numpy as jnp
import numpy as np

__all__ = ["obstacle_distance", "check_start_goal", "random_pairs", "components",
           "feasibility_options"]


def feasibility_options(params, resolution) -> dict:
    """Static options (``max_cells``, ``sub``) of `worldgen.inflate` / `worldgen.world_info`
    for maps at `resolution` (concrete): `inflate` exact at the clearance ``R + margin``, on
    the half-cell grid (sub 2) while a cell is over a quarter of the clearance (on finer maps
    a half cell changes a gap's free width by little, and the full grid costs 4 times more)."""
    c = float(params.robot_radius) + float(params.margin)
    r = float(resolution)
    return dict(max_cells=max(int(math.ceil(c / r - 0.5)), 0) + 1, sub=2 if c / r < 4 else 1)


def obstacle_distance(occupancy, origin, resolution, xy, reach: float):
    """Distance (m) from the point `xy` to the nearest occupied cell or to the outside of the
    map, capped at `reach`, and the cell ``(ix, iy)`` it comes from (None for the map's edge
    or when nothing is within `reach`). Concrete NumPy (one point of one map)."""
    occ = np.asarray(occupancy, bool)
    h, w = occ.shape
    r = float(resolution)
    org = np.asarray(origin, float)
    x, y = (np.asarray(xy, float)[:2] - org) / r           # cell coordinates (centres integer)
    edge = r * min(x + 0.5, w - 0.5 - x, y + 0.5, h - 0.5 - y)
    best, cell = min(max(edge, 0.0), reach), None
    k = int(math.ceil(reach / r)) + 1
    cx, cy = int(math.floor(x + 0.5)), int(math.floor(y + 0.5))
    x0, x1 = max(cx - k, 0), min(cx + k + 1, w)
    y0, y1 = max(cy - k, 0), min(cy + k + 1, h)
    if x0 < x1 and y0 < y1:
        sub = occ[y0:y1, x0:x1]
        if sub.any():
            iy, ix = np.nonzero(sub)
            ix, iy = ix + x0, iy + y0
            ex = np.maximum(np.abs(x - ix) - 0.5, 0.0)
            ey = np.maximum(np.abs(y - iy) - 0.5, 0.0)
            d = r * np.hypot(ex, ey)
            j = int(np.argmin(d))
            if d[j] < best:
                best, cell = float(d[j]), (int(ix[j]), int(iy[j]))
    return best, cell


def check_start_goal(world, params, clearance=None) -> None:
    """Refuse (ValueError naming ``World.start`` or ``World.goal``, the position, the
    distance and the cell) a start or goal closer than `clearance` (default
    ``params.robot_radius + params.margin``, concrete) to an obstacle or to the edge of the
    map: the robot disc inflated by the margin would start or end in contact. A batch of
    worlds (leading axes) is checked world by world; the message then names the world."""
    c = float(params.robot_radius) + float(params.margin) if clearance is None \
        else float(clearance)
    occ = np.asarray(world.occupancy)
    lead = occ.shape[:-2]
    flat = lambda a, n: np.asarray(a, float).reshape((-1,) + n)  # noqa: E731
    occs = occ.reshape((-1,) + occ.shape[-2:])
    orgs, res = flat(world.origin, (2,)), flat(world.resolution, ())
    starts, goals = flat(world.start, (3,)), flat(world.goal, (2,))
    for i in range(occs.shape[0]):
        at = f"world {int(np.ravel_multi_index(np.unravel_index(i, lead), lead))}: " \
            if lead else ""
        for name, xy in (("start", starts[i][:2]), ("goal", goals[i])):
            d, cell = obstacle_distance(occs[i], orgs[i], res[i], xy, c)
            if d < c - 1e-9:             # float32 maps: equality within rounding is allowed
                what = "the edge of the map" if cell is None else \
                    f"an obstacle (cell ix={cell[0]}, iy={cell[1]})"
                inside = " (inside it)" if d == 0.0 else ""
                raise ValueError(
                    f"{at}World.{name}: ({xy[0]:g}, {xy[1]:g}) is {d:.3g} m from {what}"
                    f"{inside}, closer than robot_radius + margin = {c:g} m")


# ----------------------------------------------------------------------------- pairs -------
def components(free):
    """Connected components of the bool grid `free` ``[h, w]`` under the moves of
    `worldgen.grid_distance` (8-connected, a diagonal step only when both cells beside it
    are free): int32 labels, the largest flat index of the component, -1 where not free.
    Label propagation (largest label over the neighbours) with pointer jumping (a cell takes
    the label of the cell its label names, which lies in the same component), in a
    `lax.while_loop` until nothing changes."""
    from .worldgen import shift_grid
    free = jnp.asarray(free, bool)
    h, w = free.shape
    lab0 = jnp.where(free, jnp.arange(h * w, dtype=jnp.int32).reshape(h, w), -1)
    straight = [(0, 1), (0, -1), (1, 0), (-1, 0)]
    diag = [(1, 1), (1, -1), (-1, 1), (-1, -1)]
    dmask = {(dy, dx): shift_grid(free, dy, 0, False) & shift_grid(free, 0, dx, False)
             for dy, dx in diag}

    def sweep(lab):
        best = lab
        for dy, dx in straight:
            best = jnp.maximum(best, shift_grid(lab, dy, dx, -1))
        for dy, dx in diag:
            best = jnp.maximum(best, jnp.where(dmask[(dy, dx)], shift_grid(lab, dy, dx, -1), -1))
        best = jnp.where(free, best, -1)
        flat = best.reshape(-1)
        jump = jnp.where(best >= 0, flat[jnp.maximum(best, 0)], -1)
        return jnp.where(free, jnp.maximum(best, jump), -1)

    def body(c):
        lab, _ = c
        new = sweep(lab)
        return new, jnp.any(new != lab)

    lab, _ = jax.lax.while_loop(lambda c: c[1], body, (lab0, jnp.asarray(True)))
    return lab


def random_pairs(key, occupancy, origin, resolution, n: int, params, min_dist=None,
                 clearance=None, heading_noise: float = math.pi / 4, tries: int = 8,
                 sub: int = 2):
    """`n` random start/goal pairs on a map: ``(starts [n, 3], goals [n, 2], ok [n])``.

    Each start and goal is a cell centre free for the inflated robot (`worldgen.inflate` at
    `clearance`, default ``R + margin``, on the grid `sub` times finer than the cells); the
    goal lies in the start's connected component of that grid (`components`: a path exists,
    the feasibility rule of `worldgen`) and at least `min_dist` metres from the start (default
    a quarter of the map's diagonal). Per pair, `tries` start cells are drawn and the first
    with such a goal is kept (``ok`` False if none had one). The start heading points at the
    goal plus a uniform error of at most `heading_noise`. Pure JAX, keyed (pair k from
    ``fold_in(key, k)``); `resolution`, `n`, `tries` and `sub` are concrete (shapes),
    `occupancy` a concrete-shaped ``[H, W]`` grid."""
    from .worldgen import pick_cell, inflate
    occ = jnp.asarray(occupancy, bool)
    H, W = occ.shape
    r = float(resolution)
    c = float(params.robot_radius) + float(params.margin) if clearance is None \
        else float(clearance)
    if min_dist is None:
        min_dist = 0.25 * r * math.hypot(W - 1, H - 1)
    max_cells = max(int(math.ceil(c / r - 0.5)), 0) + 1
    fine = ~inflate(occ, r, c, max_cells=max_cells, sub=sub)
    lab = components(fine)[::sub, ::sub]                 # labels at the cell centres
    free = lab >= 0
    org = jnp.asarray(origin, jnp.float32)
    yy, xx = jnp.mgrid[0:H, 0:W]
    cxy = org + jnp.stack([xx, yy], -1).astype(jnp.float32) * r

    def one(k):
        ks, kg, kh = jax.random.split(k, 3)

        def try_start(kt):
            s_flat, _ = pick_cell(kt, free)
            s_xy = cxy.reshape(-1, 2)[s_flat]
            far = jnp.sqrt(jnp.sum((cxy - s_xy) ** 2, -1)) >= min_dist
            pool = free & (lab == lab.reshape(-1)[s_flat]) & far
            return jnp.any(pool), s_flat, pool

        good, s_flat, pools = jax.vmap(try_start)(jax.random.split(ks, tries))
        first = jnp.argmax(good)
        g_flat, _ = pick_cell(kg, pools[first])
        s_xy = cxy.reshape(-1, 2)[s_flat[first]]
        g_xy = cxy.reshape(-1, 2)[g_flat]
        d = g_xy - s_xy
        th = jnp.arctan2(d[1], d[0]) + jax.random.uniform(kh, (), jnp.float32, -heading_noise,
                                                          heading_noise)
        th = jnp.arctan2(jnp.sin(th), jnp.cos(th))
        return jnp.concatenate([s_xy, th[None]]), g_xy, good[first]

    keys = jax.vmap(lambda i: jax.random.fold_in(key, i))(jnp.arange(n))
    return jax.lax.map(one, keys)
