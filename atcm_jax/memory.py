"""A coarse memory of the whole map beside the fine window map (``Params.subtarget =
'memory'``; a rule beyond the paper, issues 14 and 15).

By default the window map is a local square that forgets what the robot saw outside it, and
the sub-target (SPEC §8: the free window-boundary point nearest the goal) leads into dead ends
between rooms. Here every robot also keeps

* ``Memory.grid``: bool ``[H_c, W_c]``, an occupancy grid of the whole map on cells of
  ``memory_cell`` m (`memory_resolution`), cell ``(0, 0)`` centred on the world's origin, like
  the world's own cell ``(0, 0)``. It is updated every step from the scan exactly as the window
  map is (`window.update_perceived` on the coarse grid: beams clear the cells they cross,
  then STATIC / NEW points mark theirs), so it holds only what the robot perceived; unknown
  cells are free.
* ``Memory.dist``: float32 ``[H_c, W_c]``, the path length (coarse cells) from each cell to the
  goal over the passable cells of the memory (`passable`). It is the wavefront of
  `window.wavefront` at the start (an empty memory) and then follows the memory by
  ``memory_sweeps`` Bellman sweeps a step (`bellman_sweeps`) warm-started from the last
  step's field. The sweep takes a cell's value from its neighbours only (not its own
  old value), so stale values rise again where new obstacles cut a path (a plain min-plus
  relaxation from stale values could only lower them): after ``n`` sweeps every cell whose
  true path length is below ``n`` has it, whatever the start.

The sub-target (`memory_sub_target`) follows that path: every step it is the farthest cell of
the path from the robot (within the window radius) that the robot sees along a free straight
line of the window map, so the robot leaves a dead end it has seen for the way round and
turns at doors instead of pressing on toward a boundary point behind a wall. (Ranking the
window's boundary points by path length, as first planned, picks a point behind a wall
whenever the shortest path reaches it around the wall; the robot, which steers straight at
its sub-target, then stays at the wall.) Where the path cannot start, the paper's rule
decides.
"""
from __future__ import annotations

import chex
import jax
import jax.numpy as jnp
import numpy as np

from .params import cells_for
from .window import (descent_step_fn, free_cells, goal_seed, near_occupied_xy,
                     neighbourhood_codes, pack_map, sub_target, unpack_map, update_perceived,
                     wavefront)

#: a diagonal step's length in cells (as `window`'s wavefront)
_SQRT2 = np.float32(np.sqrt(2.0))

__all__ = ["Memory", "DIST_SCALE", "DIST_INF", "store_dist", "store_memory", "memory_dist",
           "memory_grid",
           "memory_resolution", "memory_params", "memory_shape", "passable",
           "wall_cost", "bellman_sweeps", "memory_init", "memory_update", "goal_distance", "path_steps", "memory_path",
           "sight_samples", "memory_sub_target"]


@chex.dataclass(frozen=True)
class Memory:
    """One robot's coarse memory (module doc), stored compactly (it is carried by every
    robot of a batch: 24 kB instead of 120 kB on a 50 x 30 m map):

    * ``grid``: uint8 ``[H_c, ceil(W_c / 8)]``, the occupancy packed eight cells to a byte
      (`window.pack_map`; `memory_grid` unpacks it to bool ``[H_c, W_c]``);
    * ``dist``: uint16 ``[H_c, W_c]``, the goal distance estimate in coarse cells on a fixed
      point of ``1 / DIST_SCALE`` cell, ``DIST_INF`` for +inf (`store_dist`; `memory_dist`
      gives float32). Each step's sweeps run in float32 from the stored field and store their
      result rounded; lengths of ``DIST_INF / DIST_SCALE`` cells (2048) or more count as
      unreachable.

    `store_memory` makes one from a bool grid and a float32 field."""
    grid: chex.Array
    dist: chex.Array


#: the fixed point of `Memory.dist`: 1/32 of a coarse cell
DIST_SCALE = 32
#: the stored value of +inf (and of every length of 2048 cells or more)
DIST_INF = 65535


def store_dist(d):
    """uint16: the goal distance `d` (float32, coarse cells, +inf allowed) as `Memory` stores
    it: ``round(d * DIST_SCALE)`` (half to even), `DIST_INF` for +inf and beyond."""
    q = jnp.round(jnp.asarray(d, jnp.float32) * DIST_SCALE)
    return jnp.where(q < DIST_INF, q, DIST_INF).astype(jnp.uint16)


def store_memory(grid, dist) -> Memory:
    """The `Memory` of an occupancy grid (bool ``[H_c, W_c]``) and a goal distance (float32,
    coarse cells), stored compactly."""
    return Memory(grid=pack_map(grid), dist=store_dist(dist))


def memory_dist(memory: Memory):
    """float32 ``[H_c, W_c]``: the memory's goal distance (coarse cells; +inf where none)."""
    d = memory.dist
    return jnp.where(d == DIST_INF, jnp.inf, d.astype(jnp.float32) / DIST_SCALE)


def memory_grid(memory: Memory):
    """bool ``[H_c, W_c]``: the memory's occupancy grid."""
    return unpack_map(memory.grid, memory.dist.shape[-1])


def memory_resolution(params) -> float:
    """The memory's cell (m, static): ``memory_cell``, never finer than the map's."""
    return max(float(params.memory_cell), float(params.resolution))


def memory_params(params):
    """`params` bound to the memory's grid (its derived counts, e.g. ``scan_cells``, are the
    memory's)."""
    return params.for_resolution(memory_resolution(params))


def memory_shape(params, world_shape) -> tuple[int, int]:
    """``(H_c, W_c)`` (static): the coarse cells (centres ``origin + (ix, iy) c``, closed
    squares of side c) that cover the world's extent ``[-r/2, (W - 1/2) r]``: the far edge
    lies in cell ``ceil((W - 1/2) r / c - 1/2)`` (W cells when c = r)."""
    h, w = (int(x) for x in world_shape)
    r, c = float(params.resolution), memory_resolution(params)
    n = lambda k: int(np.ceil((k - 0.5) * r / c - 0.5 - 1e-6)) + 1  # noqa: E731
    return n(h), n(w)


def passable(grid, params):
    """bool ``[H_c, W_c]``: memory cells the goal distance runs over, those whose centre is
    farther than ``memory_clearance`` from every occupied memory cell (`window.free_cells`,
    reach one cell; 0 m: the free cells themselves)."""
    c = jnp.float32(memory_resolution(params))
    return free_cells(neighbourhood_codes(grid, 1), grid.shape, jnp.zeros(2, jnp.float32), c,
                      params.memory_clearance, 1)


def wall_cost(grid, params):
    """float32 ``[H_c, W_c]``: the extra path length (memory cells) of entering a cell:
    ``memory_wall_cost`` m for a cell with an occupied memory cell among its
    8 neighbours, 0 elsewhere (the path keeps off walls where it can, through the middle of a
    door)."""
    g = jnp.pad(jnp.asarray(grid, bool), 1, constant_values=False)
    h, w = grid.shape
    near = jnp.zeros((h, w), bool)
    for dy in (-1, 0, 1):
        for dx in (-1, 0, 1):
            if dy or dx:
                near = near | g[1 + dy:1 + dy + h, 1 + dx:1 + dx + w]
    c = jnp.float32(memory_resolution(params))
    return jnp.where(near, jnp.asarray(params.memory_wall_cost, jnp.float32) / c, 0.0)


def bellman_sweeps(dist, free, seed, n: int, extra=None):
    """`n` Jacobi sweeps of the shortest-path operator over 8 neighbours (the moves and
    weights of `window.wavefront`: 1 straight, sqrt 2 diagonal with both cells beside the move
    free): a free cell gets ``min(seed, extra + min_u (d(u) + w(u)))`` over its neighbours u
    (`extra`: float32 ``[H, W]``, the cost of entering the cell, default 0), any other cell
    its seed (+inf where none). Unlike `window.wavefront` a cell's own old value is not kept,
    so values that a new obstacle made stale rise again (module doc). float32 ``[H, W]``.
    """
    free = jnp.asarray(free, bool)
    seed = jnp.asarray(seed, jnp.float32)
    ex = jnp.zeros(free.shape, jnp.float32) if extra is None else jnp.asarray(extra,
                                                                              jnp.float32)
    h, w = free.shape
    fp = jnp.pad(free, 1, constant_values=False)
    side = lambda dy, dx: fp[1 + dy:1 + dy + h, 1 + dx:1 + dx + w]  # noqa: E731
    diag = ((1, 1), (1, -1), (-1, 1), (-1, -1))
    dmask = {(dy, dx): side(dy, 0) & side(0, dx) for dy, dx in diag}

    def sweep(_, d):
        p = jnp.pad(d, 1, constant_values=jnp.inf)
        nb = lambda dy, dx: p[1 + dy:1 + dy + h, 1 + dx:1 + dx + w]  # noqa: E731
        best = jnp.full(free.shape, jnp.inf, jnp.float32)
        for dy, dx in ((0, 1), (0, -1), (1, 0), (-1, 0)):
            best = jnp.minimum(best, nb(dy, dx) + 1.0)
        for dy, dx in diag:
            best = jnp.minimum(best, jnp.where(dmask[(dy, dx)], nb(dy, dx) + _SQRT2, jnp.inf))
        return jnp.where(free, jnp.minimum(seed, best + ex), seed)

    return jax.lax.fori_loop(0, n, sweep, jnp.asarray(dist, jnp.float32))


def memory_init(goal, origin, world_shape, params) -> Memory:
    """The memory before the first step: nothing perceived, and the goal distance over the
    empty grid (the full wavefront)."""
    shape = memory_shape(params, world_shape)
    c = jnp.float32(memory_resolution(params))
    grid = jnp.zeros(shape, bool)
    seed = goal_seed(jnp.asarray(goal, jnp.float32), shape, jnp.asarray(origin, jnp.float32), c)
    return store_memory(grid, wavefront(passable(grid, params), seed))


def memory_update(memory: Memory, pose, ranges, beam_label, goal, origin, params) -> Memory:
    """One step of the memory: the scan cleared and marked into the coarse grid as into the
    window map (SPEC §1, `window.update_perceived`), then ``memory_sweeps`` sweeps of the goal
    distance (`bellman_sweeps`)."""
    mp = memory_params(params)
    c = jnp.float32(memory_resolution(params))
    origin = jnp.asarray(origin, jnp.float32)
    grid = update_perceived(memory_grid(memory), pose, ranges, beam_label, origin, c, mp)
    seed = goal_seed(jnp.asarray(goal, jnp.float32), grid.shape, origin, c)
    dist = bellman_sweeps(memory_dist(memory), passable(grid, params), seed,
                          params.memory_sweeps, wall_cost(grid, params))
    return store_memory(grid, dist)


def goal_distance(point, memory: Memory, world_origin, params):
    """The memory's path length (m) from `point` ``[2]`` to the goal: the least ``d + w`` over
    its memory cell (w = 0) and that cell's 8 neighbours (so a point in a marked cell beside
    a wall still has one); +inf where none is finite."""
    c = jnp.float32(memory_resolution(params))
    cell = jnp.floor((jnp.asarray(point, jnp.float32) - jnp.asarray(world_origin, jnp.float32))
                     / c + 0.5).astype(jnp.int32)
    h, w = memory.dist.shape
    dp = jnp.pad(memory_dist(memory), 1, constant_values=jnp.inf)
    best = jnp.asarray(jnp.inf, jnp.float32)
    for dy in (-1, 0, 1):
        for dx in (-1, 0, 1):
            v = dp[jnp.clip(cell[1] + dy + 1, 0, h + 1), jnp.clip(cell[0] + dx + 1, 0, w + 1)]
            best = jnp.minimum(best, v + (0.0 if dx == dy == 0 else
                                          (float(_SQRT2) if dx and dy else 1.0)))
    return best * c


def path_steps(params) -> int:
    """Cells (static) the path descent of `memory_path` takes at most: two window radii in
    memory cells, and four."""
    return 2 * cells_for(params.window_radius, memory_resolution(params)) + 4


def memory_path(start, memory: Memory, world_origin, params, max_dist=None):
    """The shortest path to the goal over the memory, followed down ``Memory.dist`` from the
    memory cell of `start` ``[2]``: each step moves to the neighbour of least ``d + w`` (the
    moves of `window.DESCENT_MOVES`, first on a tie; a diagonal only with both cells beside it
    passable) while its ``d`` is below the current cell's, for at most `path_steps` steps and
    while the cell's centre is within `max_dist` (m; default the window radius) of `start`.
    Returns ``(cells int32 [N + 1, 2] (ix, iy), n int32)``: the start's cell and the ``n`` cells
    moved to (entries after the ``n``-th repeat the last)."""
    f32 = jnp.float32
    c = jnp.float32(memory_resolution(params))
    start = jnp.asarray(start, f32) - jnp.asarray(world_origin, f32)
    lim = jnp.asarray(params.window_radius if max_dist is None else max_dist, f32) / c
    _, descend = descent_step_fn(memory_dist(memory), passable(memory_grid(memory), params))
    su, sv = start[0] / c, start[1] / c                    # cell-centre units

    def body(c_, i):
        ix, iy, done, n = c_
        nx, ny, lowers = descend(ix, iy)
        ex, ey = nx.astype(f32) - su, ny.astype(f32) - sv
        move = ~done & lowers & (ex * ex + ey * ey <= lim * lim)
        ix, iy = jnp.where(move, nx, ix), jnp.where(move, ny, iy)
        n = n + move.astype(jnp.int32)
        return (ix, iy, done | ~move, n), jnp.stack([ix, iy])

    ix0 = jnp.floor(su + 0.5).astype(jnp.int32)
    iy0 = jnp.floor(sv + 0.5).astype(jnp.int32)
    (_, _, _, n), cells = jax.lax.scan(body, (ix0, iy0, jnp.asarray(False), jnp.asarray(0)),
                                       None, length=path_steps(params))
    return jnp.concatenate([jnp.stack([ix0, iy0])[None], cells], 0), n


def sight_samples(params) -> int:
    """Samples (static) of a line of sight in `memory_sub_target`: two per reference cell of
    the window radius (a sample every ``ref_cell / 2`` of a full-radius line at most, less
    than the clearance ``R + margin`` tested at each, so no occupied cell between two samples
    is missed at the defaults)."""
    return 2 * params.ref_rw


def memory_sub_target(pose, goal, codes, origin, r, memory: Memory, world_origin, params, *,
                      reach: int | None = None, memory_of=None):
    """Sub-target on the memory's path (``Params.subtarget = 'memory'``; module doc):
    ``(sub_target [2], reachable bool)``.

    pose ``[3]`` (or ``[2]``), goal ``[2]``; codes, origin, r: the window map's
    (`window.neighbourhood_codes`, the position of its cell (0, 0), its cell); memory: the
    robot's `Memory` after this step's update; world_origin: the world's (the memory's cell
    (0, 0)); params: the window map's (`Params.window_params`); memory_of: the parameters the
    memory was made with (default `params`).

    The path (`memory_path`, from the robot, within the window radius of it) is followed as
    far as the robot sees along it: the sub-target is the centre of the farthest path cell
    whose straight line from the robot is free on the window map (`sight_samples` points of
    it, each farther than ``R + margin`` from occupied cells; the goal itself for the goal's
    cell), or the first path cell when none is. When the path cannot leave the robot's cell
    (nothing reachable: every neighbour at least as far, or the memory's distance is +inf
    there), the paper's rule (`window.sub_target`, around the robot).
    """
    f32 = jnp.float32
    reach = params.clear_cells if reach is None else reach
    mpar = params if memory_of is None else memory_of
    p0 = jnp.asarray(pose, f32)[:2]
    goal = jnp.asarray(goal, f32)
    wo = jnp.asarray(world_origin, f32)
    c = jnp.float32(memory_resolution(mpar))
    cells, n = memory_path(p0, memory, wo, mpar, max_dist=params.window_radius)
    pts = wo + cells.astype(f32) * c                                      # [N + 1, 2]
    gcell = jnp.floor((goal - wo) / c + 0.5).astype(jnp.int32)
    is_goal = jnp.all(cells == gcell[None], -1)
    pts = jnp.where(is_goal[:, None], goal[None], pts)
    m = sight_samples(params)
    t = jnp.asarray(np.arange(1, m + 1) / m, f32)                         # (0, 1]
    x = p0[0] + t[None, :] * (pts[:, 0:1] - p0[0])                        # [N + 1, M]
    y = p0[1] + t[None, :] * (pts[:, 1:2] - p0[1])
    hit = near_occupied_xy(x, y, codes, origin, r, params.robot_radius + params.margin, reach)
    k = jnp.arange(pts.shape[0])
    seen = ~jnp.any(hit, -1) & (k >= 1) & (k <= n)
    best = jnp.where(jnp.any(seen), jnp.max(jnp.where(seen, k, 0)), 1)
    paper, _ = sub_target(p0, goal, codes, origin, r, params, reach=reach)
    reachable = n >= 1
    return jnp.where(reachable, pts[best], paper), reachable
