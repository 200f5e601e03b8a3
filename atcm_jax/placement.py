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

__all__ = ["obstacle_distance", "check_start_goal", "random_pairs", "components"]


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
            if d < c:
                what = "the edge of the map" if cell is None else \
                    f"an obstacle (cell ix={cell[0]}, iy={cell[1]})"
                inside = " (inside it)" if d == 0.0 else ""
                raise ValueError(
                    f"{at}World.{name}: ({xy[0]:g}, {xy[1]:g}) is {d:.3g} m from {what}"
                    f"{inside}, closer than robot_radius + margin = {c:g} m")
