"""Random worlds for large-scale evaluation, in JAX (pure, keyed, `vmap`-able), and world sets
from files.

A random world (`random_world`) is built on the ``params.grid_shape`` grid at
``params.resolution``, with its map origin at (0, 0):

* **static obstacles**: up to `max_rects` axis-aligned rectangles (1..`max_rect` cells a
  side) at random places, added one by one until the occupied fraction of the map reaches the
  world's target density (drawn uniformly from `density` = (lo, hi), or a fixed number); the
  record keeps the density actually reached (it overshoots by at most one rectangle).
* **the robot's free space**: the map inflated by the robot (`inflate`): a cell is blocked when
  its centre lies closer than ``clearance`` (default ``R + margin``) to an occupied cell or to
  the outside of the map (the border is a wall).
* **start and goal**: cell centres free in the inflated map, at least `min_sep` apart (default
  half the map diagonal); the start heading points at the goal plus a uniform error of at most
  `heading_noise`. Up to `start_tries` start cells are drawn (vmapped); the first from which a
  far enough goal exists is kept. With ``goal_reachable=True`` (default) the goal is drawn
  among the cells the start can reach (see feasibility), so that few episodes are wasted; with
  False, among all free cells (then infeasible worlds are common on dense maps).
* **dynamic obstacles**: ``n`` of the ``D = params.max_dynamic`` slots (``n`` uniform in
  `n_dynamic` = (lo, hi), inclusive), discs or boxes (probability `box_prob`) of radius or
  half-extents uniform in `size`, speed uniform in `speed`, heading uniform over the circle.
  Each crosses the robot's nominal path: a crossing point ``P`` is drawn at a fraction
  uniform in (0.2, 0.8) of the straight segment start -> goal; the robot would be there at
  ``t_R = |P - start| / v_max``; the obstacle is at ``P`` at ``t_R + dt`` (``dt`` uniform in
  ``(-jitter, jitter)`` s, so that it may pass before, with or after the robot: scenarios 2, 3,
  4, 5 and 6), and it starts `lead` metres upstream on its heading (earlier if that would need
  ``t_on < 0``: then it starts at ``t = 0`` nearer to ``P``). An obstacle that would start on the
  robot's nominal position is dropped (its slot stays empty). With ``clip_movers=True``
  (default) an obstacle exists only while its footprint is clear of the static map, as a
  person or a cart cannot pass through a wall: it appears at its spawn point or, where its
  track upstream of ``P`` runs through an occupied cell (or off the map), where the track
  leaves it, and vanishes (``t_off``) where the track next meets one (up to ``r`` or 0.25 m,
  whichever is longer, before the contact; each piece of track is tested exactly for the
  swept footprint, `free_track`); each slot draws its crossing point and heading up to
  `MOVER_TRIES` times for one whose footprint at ``P`` is clear (else the slot stays
  empty). False: obstacles pass through walls (the worlds before Session 24). The real robot
  keeps no schedule (it waits, turns, evades): where it is within the same gap of a spawn
  point when the obstacle is due, the simulator holds the appearance back until it has left
  (``Params.spawn_hold``, `motion.hold_spawns`).
* **feasibility** (`inflate` + `grid_distance`): robot-centre positions on a grid `sub`
  (default 2) times finer than the cells (cell centres, edge midpoints and corners) are free
  when they are at least ``clearance`` from every occupied cell and from the outside of the
  map; the shortest 8-connected path on that grid (straight steps cost 1/sub cell, diagonal
  ones sqrt(2)/sub, a diagonal step only when both positions beside it are free: no corner
  cutting) from the start cell's centre to the goal cell's centre. The finer grid matters: at
  r = 0.5 m and a clearance of 0.3 m, no cell centre of a two-cell (1 m) gap is 0.3 m from both
  sides, but its middle line (a cell edge) is. A world is *feasible* when that path exists
  and start and goal are at least `min_sep` apart; ``shortest_m`` is its length in metres (the
  8-connected metric overestimates Euclidean lengths by up to 8 %, and the robot stops within
  ``goal_tol`` of the goal, so a path ratio a little under 1 is possible). Dynamic obstacles
  do not enter feasibility.

Everything is a function of the key alone: ``random_world(key, params)`` gives the same world
whatever the batch it is computed in.
"""
from __future__ import annotations

import hashlib
import io
import math
from pathlib import Path

import jax
import jax.numpy as jnp
import numpy as np

from .atomic import write_bytes
from .motion import cell_patch, segment_box_distance
from .world import BOX, DISC, World, check_arrays

__all__ = ["inflate", "grid_distance", "world_info", "random_world", "random_worlds",
           "episode_keys", "load_worlds", "save_worlds", "world_source_id", "WORLD_FIELDS",
           "DEFAULTS"]

WORLD_FIELDS = ("occupancy", "origin", "resolution", "start", "goal", "dyn_mask", "dyn_kind",
                "dyn_size", "dyn_pos", "dyn_vel", "dyn_t_on", "dyn_t_off")
_BATCH_FORMAT = "atcm-jax-worlds-1"

#: the generator's defaults (`random_world` keyword arguments)
DEFAULTS = dict(density=(0.05, 0.20), speed=(0.2, 0.8), n_dynamic=(0, 4), size=(0.15, 0.40),
                box_prob=0.5, lead=(1.5, 4.0), jitter=1.5, max_rects=24, max_rect=4,
                min_sep=None, heading_noise=math.pi / 4, goal_reachable=True, clearance=None,
                start_tries=4, sub=2, clip_movers=True)

_SQRT2 = math.sqrt(2.0)


# ----------------------------------------------------------------------------- grid ------
def shift_grid(a, dy: int, dx: int, fill):
    """``out[y, x] = a[y + dy, x + dx]``, `fill` outside. Static offsets (pad + slice)."""
    h, w = a.shape[-2:]
    k = max(abs(dy), abs(dx))
    if k == 0:
        return a
    pad = [(0, 0)] * (a.ndim - 2) + [(k, k), (k, k)]
    p = jnp.pad(a, pad, constant_values=fill)
    return p[..., k + dy:k + dy + h, k + dx:k + dx + w]


def inflate(occupancy, resolution, clearance, max_cells: int = 3, sub: int = 1):
    """Robot-centre positions blocked for the robot: True where the position is closer than
    `clearance` (metres, may be traced) to an occupied cell (a closed square of side
    `resolution`) or to the outside of the map.

    The positions form a grid `sub` times finer than the cells, ``[sub*(H-1)+1, sub*(W-1)+1]``,
    position ``(a, b)`` at cell coordinates ``(a/sub, b/sub)``: ``sub=1`` is the cell centres,
    ``sub=2`` adds the midpoints of cell edges and the cell corners (so that a gap two cells
    wide, whose middle line runs along a cell edge, is seen as open). Offsets up to `max_cells`
    cells are examined (static): exact while ``clearance <= (max_cells + 0.5) * resolution``."""
    occ = jnp.asarray(occupancy, bool)
    h, w = occ.shape[-2:]
    k = max_cells
    K = k + (1 if sub > 1 else 0)
    pad = [(0, 0)] * (occ.ndim - 2) + [(K, K), (K, K)]
    p = jnp.pad(occ, pad, constant_values=True)
    rows = []
    for pb in range(sub):
        row = []
        for pa in range(sub):
            if k > 3:           # many offsets: one correlation instead of an unrolled loop
                row.append(_inflate_conv(p, h, w, k, K, pa / sub, pb / sub, resolution,
                                         clearance))
                continue
            blocked = jnp.zeros(occ.shape, bool)
            for dy in range(-k, k + 1 + (1 if pb else 0)):
                for dx in range(-k, k + 1 + (1 if pa else 0)):
                    ex = max(abs(pa / sub - dx) - 0.5, 0.0)
                    ey = max(abs(pb / sub - dy) - 0.5, 0.0)
                    d = resolution * math.sqrt(ex * ex + ey * ey)
                    blocked = blocked | (p[..., K + dy:K + dy + h, K + dx:K + dx + w]
                                         & (d < clearance))
            row.append(blocked)
        rows.append(jnp.stack(row, -1))                 # [..., H, W, pa]
    full = jnp.stack(rows, -4)                          # [..., pb, H, W, pa]
    lead = full.shape[:-4]
    full = jnp.moveaxis(full, -4, -3)                   # [..., H, pb, W, pa]
    full = full.reshape(lead + (h * sub, w * sub))
    return full[..., :sub * (h - 1) + 1, :sub * (w - 1) + 1]


def _inflate_conv(p, h, w, k, K, fa, fb, resolution, clearance):
    """`inflate` for one sub-grid phase (position at cell offset (fa, fb)) as a correlation of
    the padded occupancy `p` with the 0/1 kernel of the offsets closer than `clearance`
    (sums of at most (2k+2)^2 ones: exact in float32)."""
    dys = np.arange(-k, k + 1 + (1 if fb else 0))
    dxs = np.arange(-k, k + 1 + (1 if fa else 0))
    ey = np.maximum(np.abs(fb - dys) - 0.5, 0.0)[:, None]
    ex = np.maximum(np.abs(fa - dxs) - 0.5, 0.0)[None, :]
    unit = np.sqrt(ex * ex + ey * ey).astype(np.float32)        # distance in cells
    kern = (resolution * jnp.asarray(unit) < clearance).astype(jnp.float32)
    lead = p.shape[:-2]
    x = p[..., K - k:, K - k:].astype(jnp.float32)
    x = x.reshape((-1, 1) + x.shape[-2:])
    out = jax.lax.conv_general_dilated(x, kern[None, None], (1, 1), "VALID")
    return out[:, 0, :h, :w].reshape(lead + (h, w)) > 0.5


def grid_distance(free, start_cell, diagonal: bool = True, max_iters: int | None = None,
                  target_cell=None):
    """Shortest grid distance (in cells) from `start_cell` (ix, iy) to every cell through
    `free` cells ``[H, W]``: 8-connected with sqrt(2) diagonal steps and no corner cutting
    (4-connected with ``diagonal=False``); +inf where unreachable (and everywhere if the start
    cell is not free). A Bellman-Ford relaxation by 8 shifted minima per sweep, in a
    `lax.while_loop` that stops when a sweep changes nothing (at most `max_iters`, default
    H*W sweeps: enough for any grid). With `target_cell`, it stops as soon as that cell's
    distance is final, and only that value is exact: after i sweeps every path of at most i
    steps is counted, and any other is longer than i (a step is at least 1), so a distance
    d <= i can no longer fall."""
    free = jnp.asarray(free, bool)
    h, w = free.shape
    ix, iy = start_cell[0], start_cell[1]
    inside = (ix >= 0) & (ix < w) & (iy >= 0) & (iy < h)
    yy = jnp.arange(h)[:, None]
    xx = jnp.arange(w)[None, :]
    d0 = jnp.where((yy == iy) & (xx == ix) & free & inside, 0.0, jnp.inf).astype(jnp.float32)
    straight = [(0, 1), (0, -1), (1, 0), (-1, 0)]
    diag = [(1, 1), (1, -1), (-1, 1), (-1, -1)] if diagonal else []
    # a diagonal move from the neighbour at (dy, dx) needs both cells beside it free
    dmask = {(dy, dx): shift_grid(free, dy, 0, False) & shift_grid(free, 0, dx, False)
             for dy, dx in diag}
    max_iters = h * w if max_iters is None else max_iters

    def sweep(d):
        p = jnp.pad(d, 1, constant_values=jnp.inf)
        nb = lambda dy, dx: p[1 + dy:1 + dy + h, 1 + dx:1 + dx + w]  # noqa: E731
        best = d
        for dy, dx in straight:
            best = jnp.minimum(best, nb(dy, dx) + 1.0)
        for dy, dx in diag:
            best = jnp.minimum(best, jnp.where(dmask[(dy, dx)], nb(dy, dx) + _SQRT2, jnp.inf))
        return jnp.where(free, best, jnp.inf)

    def cond(c):
        d, changed, i = c
        go = changed & (i < max_iters)
        if target_cell is not None:
            go = go & ~(value_at(d, target_cell, jnp.inf) <= i.astype(jnp.float32))
        return go

    def body(c):
        d, _, i = c
        nd = sweep(d)
        return nd, jnp.any(nd != d), i + 1

    d, _, _ = jax.lax.while_loop(cond, body, (d0, jnp.asarray(True), jnp.asarray(0)))
    return d


def _cell(xy, origin, r):
    return jnp.floor((xy - origin) / r + 0.5).astype(jnp.int32)


def value_at(grid, cell, fill):
    h, w = grid.shape
    ok = (cell[0] >= 0) & (cell[0] < w) & (cell[1] >= 0) & (cell[1] < h)
    v = grid[jnp.clip(cell[1], 0, h - 1), jnp.clip(cell[0], 0, w - 1)]
    return jnp.where(ok, v, fill)


def _default_min_sep(shape, r):
    h, w = shape
    return 0.5 * r * math.sqrt((w - 1) ** 2 + (h - 1) ** 2)


def world_info(world: World, params, clearance=None, min_sep=None, diagonal: bool = True,
               max_cells: int = 3, sub: int = 2) -> dict:
    """Per-world facts for the records of one (unbatched; `vmap` for batches) world:
    ``feasible`` (bool), ``shortest_m`` (shortest grid path start cell -> goal cell in the
    inflated map, inf if none), ``density`` (occupied fraction of the map), ``n_dynamic`` and
    ``mean_speed`` (of the used dynamic obstacles; NaN without any), ``start_goal_m``.
    `min_sep` defaults to half the map diagonal: set 0 to ignore the separation. The path
    runs on the `inflate` grid `sub` times finer than the cells, from the start cell's centre
    to the goal cell's centre."""
    r = world.resolution
    clearance = params.robot_radius + params.margin if clearance is None else clearance
    free = ~inflate(world.occupancy, r, clearance, max_cells, sub)
    sc = _cell(world.start[:2], world.origin, r)
    gc = _cell(world.goal, world.origin, r)
    dist = grid_distance(free, sc * sub, diagonal, target_cell=gc * sub)
    dg = value_at(dist, gc * sub, jnp.inf) / sub
    sep = jnp.sqrt(jnp.sum((world.goal - world.start[:2]) ** 2))
    if min_sep is None:
        h, w = world.occupancy.shape
        min_sep = 0.5 * r * math.sqrt((w - 1) ** 2 + (h - 1) ** 2)
    return world_facts(world, dg * r, sep, min_sep)


def world_facts(world, shortest_m, sep, min_sep):
    speed = jnp.sqrt(jnp.sum(world.dyn_vel ** 2, -1))
    n = jnp.sum(world.dyn_mask.astype(jnp.int32))
    mean_speed = jnp.where(n > 0, jnp.sum(jnp.where(world.dyn_mask, speed, 0.0))
                           / jnp.maximum(n, 1), jnp.nan)
    return dict(feasible=jnp.isfinite(shortest_m) & (sep >= min_sep),
                shortest_m=shortest_m.astype(jnp.float32),
                density=jnp.mean(world.occupancy.astype(jnp.float32)),
                n_dynamic=n, mean_speed=mean_speed.astype(jnp.float32),
                start_goal_m=sep.astype(jnp.float32))


# ----------------------------------------------------------------------------- random ----
def value_range(v):
    if isinstance(v, (tuple, list)):
        if len(v) != 2:
            raise ValueError(f"worldgen: expected a number or a (lo, hi) pair (got {v!r})")
        return float(v[0]), float(v[1])
    return float(v), float(v)


def check_kwargs(params, **kw) -> dict:
    """Validate generator keyword arguments (concrete values) and fill in the defaults."""
    unknown = sorted(set(kw) - set(DEFAULTS))
    if unknown:
        raise ValueError(f"worldgen: unknown option(s) {unknown}")
    out = dict(DEFAULTS, **kw)
    lo, hi = value_range(out["density"])
    if not 0 <= lo <= hi < 1:
        raise ValueError(f"worldgen.density: need 0 <= lo <= hi < 1 (got {out['density']!r})")
    lo, hi = value_range(out["speed"])
    if not 0 < lo <= hi or not math.isfinite(hi):
        raise ValueError(f"worldgen.speed: need 0 < lo <= hi (got {out['speed']!r})")
    lo, hi = value_range(out["n_dynamic"])
    if not (lo == int(lo) and hi == int(hi) and 0 <= lo <= hi):
        raise ValueError(f"worldgen.n_dynamic: need integers 0 <= lo <= hi "
                         f"(got {out['n_dynamic']!r})")
    if hi > params.max_dynamic:
        raise ValueError(f"worldgen.n_dynamic: {int(hi)} exceeds Params.max_dynamic="
                         f"{params.max_dynamic}")
    lo, hi = value_range(out["size"])
    if not 0 < lo <= hi:
        raise ValueError(f"worldgen.size: need 0 < lo <= hi (got {out['size']!r})")
    lo, hi = value_range(out["lead"])
    if not 0 <= lo <= hi:
        raise ValueError(f"worldgen.lead: need 0 <= lo <= hi (got {out['lead']!r})")
    if not 0 <= float(out["box_prob"]) <= 1:
        raise ValueError("worldgen.box_prob: must be in [0, 1]")
    if float(out["jitter"]) < 0:
        raise ValueError("worldgen.jitter: must be >= 0")
    if out["min_sep"] is not None and not float(out["min_sep"]) >= 0:
        raise ValueError("worldgen.min_sep: must be None or >= 0")
    if out["clearance"] is not None and not float(out["clearance"]) > 0:
        raise ValueError("worldgen.clearance: must be None or > 0")
    if not 0 <= float(out["heading_noise"]) <= math.pi:
        raise ValueError("worldgen.heading_noise: must be in [0, pi]")
    for k in ("goal_reachable", "clip_movers"):
        if not isinstance(out[k], bool):
            raise ValueError(f"worldgen.{k}: must be True or False")
    for k in ("max_rects", "max_rect", "start_tries", "sub"):
        if int(out[k]) != out[k] or out[k] < 1:
            raise ValueError(f"worldgen.{k}: must be an integer >= 1")
    return out


def _uniform(key, rng, shape=()):
    lo, hi = value_range(rng)
    return jax.random.uniform(key, shape, jnp.float32, lo, hi)


def pick_cell(key, cand):
    """A uniformly random True cell of `cand` [H, W] (flat index), and whether there was one."""
    g = jax.random.gumbel(key, cand.shape, jnp.float32)
    flat = jnp.where(cand, g, -jnp.inf).reshape(-1)
    return jnp.argmax(flat), jnp.any(cand)


def random_world(key, params, **kw):
    """One random world (see the module docstring) and its facts: ``(World, info)``, info as
    `world_info` plus ``cross_point`` ``[D, 2]`` and ``cross_time`` ``[D]`` (where and when
    each dynamic obstacle meets the nominal path). Pure and `vmap`-able over `key`; the
    keyword arguments (`DEFAULTS`) are concrete Python values."""
    o = check_kwargs(params, **kw)
    return rect_world(key, params, o, params.grid_shape, params.resolution, 1,
                      int(o["max_rect"]), max_cells=3)


def rect_world(key, params, o, shape, resolution, side_lo: int, side_hi: int,
               max_cells: int = 3):
    """`random_world` on a grid of static `shape` (H, W) at `resolution` (may be traced)
    with rectangle sides of `side_lo`..`side_hi` cells; `o`: checked options
    (`check_kwargs`); `inflate` examines `max_cells` cells (static: exact while the clearance
    is at most ``(max_cells + 0.5) * resolution``)."""
    H, W = shape
    r = jnp.asarray(resolution, jnp.float32)
    origin = jnp.zeros(2, jnp.float32)
    k_den, k_rect, k_start, k_goal, k_head, k_ndyn, k_dyn = jax.random.split(key, 7)

    # static rectangles until the target density is reached
    target = _uniform(k_den, o["density"])
    M = int(o["max_rects"])
    kr = jax.random.split(k_rect, 4)
    x0 = jax.random.randint(kr[0], (M,), 0, W)
    y0 = jax.random.randint(kr[1], (M,), 0, H)
    rw = jax.random.randint(kr[2], (M,), side_lo, side_hi + 1)
    rh = jax.random.randint(kr[3], (M,), side_lo, side_hi + 1)
    yy = jnp.arange(H)[:, None]
    xx = jnp.arange(W)[None, :]
    occ = jnp.zeros((H, W), bool)
    chosen = occ
    done = target <= 0.0
    for m in range(M):                      # unrolled: M is small and static
        occ = occ | ((xx >= x0[m]) & (xx < x0[m] + rw[m]) & (yy >= y0[m]) & (yy < y0[m] + rh[m]))
        chosen = jnp.where(done, chosen, occ)
        done = done | (jnp.mean(occ.astype(jnp.float32)) >= target)

    # start and goal in the robot's free space
    clearance = (params.robot_radius + params.margin) if o["clearance"] is None else o["clearance"]
    sub = int(o["sub"])
    fine = ~inflate(chosen, r, clearance, max_cells=max_cells, sub=sub)  # sub x finer
    free = fine[::sub, ::sub]                           # ... at the cell centres
    cx = origin[0] + xx.astype(jnp.float32) * r
    cy = origin[1] + yy.astype(jnp.float32) * r
    min_sep = _default_min_sep((H, W), resolution) if o["min_sep"] is None else o["min_sep"]
    # up to `start_tries` start cells: keep the first from which a far enough goal exists
    def try_start(kt):
        s_flat, any_free = pick_cell(kt, free)
        sc = jnp.stack([s_flat % W, s_flat // W]).astype(jnp.int32)
        start_xy = origin + sc.astype(jnp.float32) * r
        dist = grid_distance(fine, sc * sub)[::sub, ::sub] / sub
        sep = jnp.sqrt((cx - start_xy[0]) ** 2 + (cy - start_xy[1]) ** 2)
        pool = (jnp.isfinite(dist) if o["goal_reachable"] else free)
        return jnp.any(pool & (sep >= min_sep)), any_free, sc, start_xy, dist, sep, pool

    tries = jax.vmap(try_start)(jax.random.split(k_start, int(o["start_tries"])))
    first = jnp.argmax(tries[0])           # the first try that works (0 if none does)
    _, any_free, sc, start_xy, dist, sep, pool = jax.tree_util.tree_map(lambda a: a[first], tries)
    g_flat, any_far = pick_cell(k_goal, pool & (sep >= min_sep))
    far_flat = jnp.argmax(jnp.where(pool, sep, -1.0).reshape(-1))   # fallback: farthest
    g_flat = jnp.where(any_far, g_flat, far_flat)
    gc = jnp.stack([g_flat % W, g_flat // W]).astype(jnp.int32)
    goal = origin + gc.astype(jnp.float32) * r
    start, dyn, P, t_cross = start_pose_and_dynamics(k_head, k_ndyn, k_dyn, o, start_xy, goal,
                                                     params, static=(chosen, origin, resolution))
    world = World(occupancy=chosen, origin=origin, resolution=r, start=start, goal=goal, **dyn)
    dg = jnp.where(any_free, value_at(dist, gc, jnp.inf), jnp.inf)
    sep_g = jnp.sqrt(jnp.sum((goal - start_xy) ** 2))
    info = world_facts(world, dg * r, sep_g, min_sep)
    info["cross_point"] = P.astype(jnp.float32)
    info["cross_time"] = t_cross.astype(jnp.float32)
    return world, info


def start_pose_and_dynamics(k_head, k_ndyn, k_dyn, o, start_xy, goal, params, static=None):
    """The start pose (heading at the goal plus a uniform error of at most
    ``o["heading_noise"]``) and the dynamic obstacles crossing the nominal path (the module
    docstring; options `o` as `check_kwargs` gives them). `static`: ``(occupancy [H, W],
    origin [2], resolution)`` (the resolution a concrete float), the static map the obstacles
    are kept out of with ``o["clip_movers"]`` (`free_track`); None: not clipped. Returns
    ``(start [3], World dynamic fields, cross points [D, 2], cross times [D])``."""
    D = params.max_dynamic
    goal = goal.astype(jnp.float32)
    path = goal - start_xy
    seg = jnp.sqrt(jnp.sum(path ** 2))
    path_angle = jnp.arctan2(path[1], path[0])
    noise = float(o["heading_noise"])
    theta = path_angle + jax.random.uniform(k_head, (), jnp.float32, -noise, noise)
    theta = jnp.arctan2(jnp.sin(theta), jnp.cos(theta))
    start = jnp.concatenate([start_xy, theta[None]])

    # dynamic obstacles crossing the nominal path
    n_lo, n_hi = (int(v) for v in value_range(o["n_dynamic"]))
    n_dyn = jax.random.randint(k_ndyn, (), n_lo, n_hi + 1)
    kd = jax.random.split(k_dyn, 8)
    frac = jax.random.uniform(kd[0], (D,), jnp.float32, 0.2, 0.8)
    heading = jax.random.uniform(kd[2], (D,), jnp.float32, -math.pi, math.pi)
    jit_ = float(o["jitter"])
    jitter = jax.random.uniform(kd[1], (D,), jnp.float32, -jit_, jit_)
    speed = _uniform(kd[3], o["speed"], (D,))
    lead = _uniform(kd[4], o["lead"], (D,))
    is_box = jax.random.uniform(kd[5], (D,)) < float(o["box_prob"])
    sz = _uniform(kd[6], o["size"], (D, 2))
    size = jnp.where(is_box[:, None], sz, sz[:, :1])
    extent = jnp.where(is_box, jnp.sqrt(jnp.sum(size ** 2, -1)), size[:, 0])
    clip = static is not None and bool(o.get("clip_movers", False))
    if clip:
        occ, origin, res = static
        size_max = float(value_range(o["size"])[1])
        s_max = float(value_range(o["lead"])[1])

    def place(frac, heading):
        """One draw per slot ``[D]``: crossing point, times, spawn and whether it is kept
        (not on the robot's nominal position; with `clip`, clear of the static map at P and
        appearing where its track upstream leaves the static map, if it does)."""
        P = start_xy[None, :] + frac[:, None] * path[None, :]
        t_cross = jnp.maximum(frac * seg / params.v_max + jitter, 0.0)
        u = jnp.stack([jnp.cos(heading), jnp.sin(heading)], -1)
        vel = u * speed[:, None]
        t_on = jnp.maximum(t_cross - lead / speed, 0.0)
        ok = jnp.ones((D,), bool)
        if clip:
            # x(t) = P + vel (t - t_cross) exists from where its track last leaves the
            # static map upstream of P (arc length s_lo <= 0)
            s_lo, clear = jax.vmap(lambda p, uu, b, z: free_track(
                occ, origin, res, p, uu, b, z, s_max, size_max, "up"))(P, u, is_box, size)
            t_on = jnp.maximum(t_on, t_cross + s_lo / speed)
            ok = clear
        pos0 = P - vel * (t_cross - t_on)[:, None]
        robot_then = start_xy[None, :] + jnp.minimum(params.v_max * t_on, seg)[:, None] \
            * (path / jnp.maximum(seg, 1e-6))[None, :]
        gap = jnp.sqrt(jnp.sum((pos0 - robot_then) ** 2, -1))
        ok = ok & (gap >= params.robot_radius + extent + 0.5)
        return dict(P=P, t_cross=t_cross, u=u, vel=vel, t_on=t_on, pos0=pos0, ok=ok)

    if clip:
        # up to MOVER_TRIES (crossing point, heading) draws per slot, the first that is kept
        # (the first draw is the unclipped generator's)
        ka, kh = jax.random.split(jax.random.fold_in(k_dyn, 1))
        A = MOVER_TRIES
        frac_a = jnp.concatenate([frac[None], jax.random.uniform(
            ka, (A - 1, D), jnp.float32, 0.2, 0.8)])                           # [A, D]
        head_a = jnp.concatenate([heading[None], jax.random.uniform(
            kh, (A - 1, D), jnp.float32, -math.pi, math.pi)])
        tries = jax.vmap(place)(frac_a, head_a)
        first = jnp.argmax(tries["ok"], axis=0)
        pl = jax.tree_util.tree_map(
            lambda x: jnp.take_along_axis(x, first.reshape((1, D) + (1,) * (x.ndim - 2)),
                                          0)[0], tries)
        # ... and it vanishes where its track next meets the static map downstream
        s_hi, _ = jax.vmap(lambda p, uu, b, z: free_track(
            occ, origin, res, p, uu, b, z, s_max, size_max, "down"))(pl["P"], pl["u"],
                                                                     is_box, size)
        t_off = jnp.where(jnp.isfinite(s_hi), pl["t_cross"] + s_hi / speed, jnp.inf)
        keep = pl["ok"] & (t_off > pl["t_on"])
    else:
        pl = place(frac, heading)
        t_off = jnp.full((D,), jnp.inf, jnp.float32)
        keep = pl["ok"]
    P, t_cross, vel, t_on, pos0 = pl["P"], pl["t_cross"], pl["vel"], pl["t_on"], pl["pos0"]
    mask = (jnp.arange(D) < n_dyn) & keep
    dyn = dict(dyn_mask=mask, dyn_kind=jnp.where(is_box, BOX, DISC).astype(jnp.int32),
               dyn_size=size.astype(jnp.float32),
               dyn_pos=jnp.where(mask[:, None], pos0, 0.0).astype(jnp.float32),
               dyn_vel=jnp.where(mask[:, None], vel, 0.0).astype(jnp.float32),
               dyn_t_on=jnp.where(mask, t_on, 0.0).astype(jnp.float32),
               dyn_t_off=jnp.where(mask, t_off, jnp.inf).astype(jnp.float32))
    return start.astype(jnp.float32), dyn, P, t_cross


#: draws of (crossing point, heading) per dynamic slot with ``clip_movers``
MOVER_TRIES = 8
#: the least length (m) of the pieces `free_track` tests a track in
TRACK_PIECE_M = 0.25


def _patch_half(r: float, ds: float, size_max: float) -> int:
    """Cells each side of a piece's middle that its swept footprint can reach (static)."""
    return int(math.ceil((0.5 * ds + math.sqrt(2.0) * size_max) / r)) + 1


def _touches(occupancy, origin, r: float, a, b, is_box, size, half: int):
    """Whether the footprint (disc of radius ``size[0]``, or with `is_box` the box of
    half-extents `size`) swept with its centre along a-b meets an occupied cell or the
    outside of the map, over the ``(2 half + 1)^2`` cells round the segment's middle: a disc
    where the segment comes within its radius of a cell's square, a box where the segment
    meets the cell's square grown by the half-extents (exact)."""
    occ, centre = cell_patch(occupancy, origin, r, 0.5 * (a + b), half)
    grow = jnp.where(is_box, size, 0.0)
    d = segment_box_distance(a, b, centre - 0.5 * r - grow, centre + 0.5 * r + grow)  # [P, P]
    touch = jnp.where(is_box, d <= 0.0, d < size[0])
    return jnp.any(occ & touch)


def free_track(occupancy, origin, resolution: float, p, u, is_box, size, s_max: float,
               size_max: float, side: str):
    """How far a straight track from `p` stays clear of the static map (``clip_movers``):
    the footprint (a disc of radius ``size[0]``, or with `is_box` an axis-aligned box of
    half-extents `size`) centred at ``p + s u``, upstream (`side` "up": ``s`` from ``-(s_max +
    2 size_max)`` to 0) or downstream ("down": from 0 to beyond the map's far corner), in pieces
    of ``ds = max(resolution, TRACK_PIECE_M)`` m, each tested exactly for its swept footprint
    against the occupied cells and the outside of the map (`_touches`). `resolution` is a
    concrete float (it sizes the static patch); `side` is static.

    Returns ``(s, clear)``: "up": ``s`` the start of the clear run that ends at `p` (the end of
    the last piece upstream that meets the map; -inf if none does); "down": the start of the
    first piece from `p` on that meets it (+inf if none); ``clear``: whether the footprint at
    `p` itself is clear (False: ``s`` means nothing)."""
    h, w = occupancy.shape
    r = float(resolution)
    ds = max(r, TRACK_PIECE_M)
    up = side == "up"
    reach = (s_max + 2 * size_max) if up else (math.hypot(h * r, w * r) + 2 * size_max)
    n = int(math.ceil(reach / ds))
    j = jnp.arange(n)
    s0 = (j - n if up else j).astype(jnp.float32) * ds          # piece j: [s0_j, s0_j + ds]
    a = p[None, :] + s0[:, None] * u[None, :]                     # [n, 2]
    b = a + ds * u[None, :]
    half = _patch_half(r, ds, size_max)
    blocked = jax.vmap(lambda a_, b_: _touches(occupancy, origin, r, a_, b_, is_box, size,
                                               half))(a, b)      # [n]
    if up:
        k = jnp.max(jnp.where(blocked, j, -1))                    # the last blocked piece
        s = jnp.where(k >= 0, s0[jnp.maximum(k, 0)] + ds, -jnp.inf)
    else:
        k = jnp.min(jnp.where(blocked, j, n))                     # the first blocked piece
        s = jnp.where(k < n, s0[jnp.minimum(k, n - 1)], jnp.inf)
    clear = ~_touches(occupancy, origin, r, p, p, is_box, size, _patch_half(r, 0.0, size_max))
    return s, clear


def random_worlds(key, n: int, params, **kw):
    """`n` random worlds (a batch with a leading axis) from `key`: world i uses
    ``jax.random.fold_in(key, i)``. Returns ``(World, info)`` batched."""
    keys = jax.vmap(lambda i: jax.random.fold_in(key, i))(jnp.arange(n))
    return jax.vmap(lambda k: random_world(k, params, **kw))(keys)


def episode_keys(seed, index):
    """(world key, rollout key) of episode `index` of a run with `seed`: a function of
    (seed, index) alone, so an episode is the same in any batch, chunk, device or process."""
    k = jax.random.fold_in(jax.random.PRNGKey(seed), index)
    kw, kr = jax.random.split(k)
    return kw, kr


# ----------------------------------------------------------------------------- files -----
def load_worlds(path, params=None, unknown: str = "occupied") -> World:
    """A world set from files, as one batch with a leading axis: a directory of ROS maps
    (``*.yaml``/``*.yml``, sorted by name, each with ``start`` and ``goal``), an ``.npz`` batch
    written by `save_worlds`, or a single world file (``.yaml`` or ``.npz`` of `World.save`).
    All worlds must have the same grid shape and number of dynamic slots. `unknown`: what the
    unknown cells of ROS maps are (``"occupied"`` or ``"free"``, `mapio.read_ros_map`)."""
    path = Path(path)
    D = 8 if params is None else params.max_dynamic
    if not path.exists():
        raise ValueError(f"worlds {path}: does not exist")
    if path.is_dir():
        files = sorted([*path.glob("*.yaml"), *path.glob("*.yml")])
        if not files:
            raise ValueError(f"worlds {path}: no .yaml maps in this directory")
        worlds = [World.load(f, max_dynamic=D, unknown=unknown) for f in files]
        shapes = {w.shape for w in worlds}
        if len(shapes) > 1:
            raise ValueError(f"worlds {path}: maps of different grid shapes {sorted(shapes)} "
                             "cannot run in one batch")
        return World.stack(worlds)
    if path.suffix.lower() == ".npz":
        try:
            with np.load(path, allow_pickle=False) as z:
                fmt = str(z["format"]) if "format" in z else ""
                missing = [k for k in WORLD_FIELDS if k not in z]
                data = {k: z[k] for k in WORLD_FIELDS if k in z}
        except Exception as e:  # zip / format errors
            raise ValueError(f"worlds {path}: unreadable .npz ({e.__class__.__name__})") from None
        if missing:
            raise ValueError(f"worlds {path}: not an atcm-jax world set (missing {missing[0]})")
        if fmt != _BATCH_FORMAT or data["occupancy"].ndim == 2:
            return World.stack([World.load(path, max_dynamic=D)])
        return _checked_batch(data, path)
    if path.suffix.lower() in (".yaml", ".yml"):
        return World.stack([World.load(path, max_dynamic=D, unknown=unknown)])
    raise ValueError(f"worlds {path}: use a directory of .yaml maps or an .npz")


def _checked_batch(d, path) -> World:
    # every world of the set by the rules of World.from_grid (shapes, dtypes, NaN, 0/1
    # occupancy, start/goal in free cells of the map, obstacle kinds, sizes, t_off): a set
    # used to be taken as is, NaN cells and start poses inside walls included
    d = check_arrays(d, f"worlds {path}", batched=True)
    return World(**{k: jnp.asarray(d[k]) for k in WORLD_FIELDS})


def save_worlds(path, worlds: World) -> None:
    """Write a world batch (leading axis) to an ``.npz`` that `load_worlds` reads. Atomic."""
    path = Path(path)
    if path.suffix.lower() != ".npz":
        raise ValueError(f"save_worlds {path}: use an .npz file name")
    if np.asarray(worlds.occupancy).ndim != 3:
        raise ValueError("save_worlds: a batch of worlds (leading axis) is required")
    buf = io.BytesIO()
    np.savez_compressed(buf, format=np.asarray(_BATCH_FORMAT),
                        **{k: np.asarray(getattr(worlds, k)) for k in WORLD_FIELDS})
    write_bytes(path, buf.getvalue())


def world_source_id(path) -> str:
    """Identity of a world set on disk: its resolved path and a SHA-256 of the files' bytes
    (a resumed run must read the same worlds)."""
    path = Path(path).resolve()
    h = hashlib.sha256()
    if path.is_dir():
        files = sorted([*path.glob("*.yaml"), *path.glob("*.yml")])
        extra = []
        for f in files:
            try:
                import yaml
                meta = yaml.safe_load(f.read_text())
                if isinstance(meta, dict) and isinstance(meta.get("image"), str):
                    extra.append(f.parent / meta["image"])
            except Exception:
                pass
        files = files + sorted(set(extra))
    else:
        files = [path]
    for f in files:
        h.update(f.name.encode() + b"\0")
        try:
            h.update(f.read_bytes())
        except OSError:
            pass
    return f"{path}#sha256={h.hexdigest()[:16]}"
