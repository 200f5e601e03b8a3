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
larger clearance, cells farther away than `reach` are not seen. The step uses
``reach = params.clear_cells`` (``ceil(clearance_reach / r)``: 1 at 0.5 m, 10 at 0.05 m).
Reaches above 2 do not fit a bit code; there a point tests, for each of the ``2 reach + 1``
rows around it, the nearer of the row's nearest occupied cells at or left of and at or right
of its column (capped at ``reach + 2``): the nearest occupied cell of a row is the nearest of
that row's cells to the point in x, so this is the same exact test. Up to `MAX_BITS_REACH`
those cells are found in the map's bits (`_row_bits`: 32 cells of a row to a word, packed
once a step; a count of leading zeros per row, `_near_bits`); beyond it each cell carries the
two distances (`_row_distances`, ``reach + 2`` passes over the map). Both tables are stored
column by column, so the rows a point tests are one contiguous slice (one look-up).

**Perceived map update** (`update_perceived`): cells that beams cross are cleared first (if
``params.clearing``; per cell, by the beam aimed at its centre), then the cells of this scan's
STATIC / NEW points are marked, so a cell hit by one beam and crossed by another stays
occupied. Details in its docstring.

Speed notes (XLA's CPU backend): atan2 costs several times sin / cos, and both far more than
a multiply-add, so they are replaced by a polynomial (`fast_atan2`) or by rotations of constant
tables (`table_dot`); a float remainder (`jnp.mod`) and integer division do not vectorise; a
scatter is paid per index (hence clearing per cell, and one scatter of N points for the
marks).
"""
from __future__ import annotations

import jax
import jax.numpy as jnp
import numpy as np

from .clustering import CELL_NUDGE
from .params import cells_for
from .geometry import beam_angles, materialise, world_to_cell
from .prediction import NEW, STATIC
from .geometry import DIR_EPS, beam_directions, table_dot  # noqa: F401 (re-exported)

__all__ = ["window_map_shape", "window_frame", "map_offset_at", "map_origin", "shift_map", "outside_world",
           "window_due", "neighbourhood_codes", "near_occupied", "near_occupied_xy",
           "near_hard_guard", "fast_atan2",
           "beam_directions", "table_dot", "update_perceived", "sub_target", "update_window",
           "MARK_NUDGE", "CLEAR_TOL", "free_cells", "wavefront", "goal_seed",
           "wavefront_sub_target", "DESCENT_MOVES", "descent_steps", "descent_step_fn",
           "pack_map", "unpack_map"]

#: a beam's point is taken this many cells beyond its range before Eq. 2, so that a point on
#: the face of the cell it hit falls in that cell (the scanner returns the exact entry point
#: into a closed cell; Eq. 2 on the face itself would pick the cell in front half the time).
#: Clustering's CELL_NUDGE, so that the marked cell is the cluster's point cell.
MARK_NUDGE = CELL_NUDGE
#: a beam clears only cells it enters more than this many cells before its return (float32
#: rounding of the range must not clear the hit cell itself).
CLEAR_TOL = 1e-3


# ------------------------------------------------------------------ the window map's grid ---
# The window map is either the world's shape ("full") or a fixed square of
# ``params.local_map_cells`` cells around the rolling window's centre ("local", SPEC §1: memory
# independent of the map's area). A local map is a grid like any other, whose cell (0, 0) is
# world cell `offset` (int32 ``[2]``, (ix, iy)): its origin is ``origin + offset r``
# (`map_origin`), so every window-map function below takes it unchanged. When a window is
# built the map moves with it (`shift_map`): cells that leave the square are forgotten, cells
# that enter it are unknown (free). The step reads the map only within the square (see
# `Params.local_map_half`), so forgetting changes nothing until the robot comes back to where
# it was long ago. Cells of the square outside the world count as occupied (`outside_world`),
# as the outside of a full map does.


def window_map_shape(params, world_shape) -> tuple[tuple[int, int], bool]:
    """``((H_m, W_m), local)``: the window map's shape for a world of `world_shape` (static)
    under ``params.window_map``; 'auto' is local where the square covers less area."""
    return window_frame(params, world_shape)[:2]


def window_frame(params, world_shape):
    """``((H_m, W_m), local, map_params, map_cell)`` of the window map (static): its shape,
    whether it is local, the parameters bound to its grid (`Params.window_params` for a
    local map, else `params`) and its cell in metres (None: the map's own resolution)."""
    h, w = (int(x) for x in world_shape)
    wp = params.window_params
    m = wp.local_map_cells
    # 'auto': the grid of fewer cells (a full map is on the world's cells, a local one on
    # its own, `window_cell`), since the step's window-map work is per cell
    local = params.window_map == "local" or (params.window_map == "auto" and m * m < h * w)
    if not local:
        return (h, w), False, params, None
    cell = None if wp is params else float(wp.resolution)
    return (m, m), True, wp, cell


def pack_map(grid):
    """uint8 ``[..., H, ceil(W / 8)]``: a bool grid ``[..., H, W]`` eight cells to a byte along
    its rows, as `step.State` carries a local window map between steps (471² cells at
    0.03 m are 222 kB a robot as bool, 28 kB packed; docs/performance.md)."""
    return jnp.packbits(jnp.asarray(grid, bool), axis=-1)


def unpack_map(packed, width: int):
    """bool ``[..., H, width]``: the grid that `pack_map` packed (`width`: its W, static)."""
    return jnp.unpackbits(jnp.asarray(packed, jnp.uint8), axis=-1, count=int(width)).astype(bool)


def map_offset_at(center, origin, r, params, local: bool):
    """int32 ``[2]``: the world cell (ix, iy) of a local map's cell (0, 0) when the map is
    centred on the cell of `center` (Eq. 2); zeros for a full map."""
    if not local:
        return jnp.zeros(2, jnp.int32)
    cell = jnp.floor((jnp.asarray(center, jnp.float32) - origin) / r + 0.5).astype(jnp.int32)
    return cell - params.local_map_half


def map_origin(origin, offset, r):
    """World position of the centre of the window map's cell (0, 0)."""
    return jnp.asarray(origin, jnp.float32) + offset.astype(jnp.float32) * r


def shift_map(grid, offset, new_offset):
    """The map `grid` (cell (0, 0) = world cell `offset`) moved to `new_offset`: cells kept
    where the two squares overlap, unknown (False) elsewhere. Two rolls (cell (y, x) of the
    result is cell (y + dy, x + dx) of `grid`, wrapped) and a mask of the wrapped cells: under
    vmap a roll is a contiguous slice, 4x faster than the gathers of a per-cell index on the
    CPU (256 maps of 143 x 143: 1.3 vs 6.0 ms)."""
    hm, wm = grid.shape
    d = new_offset - offset
    rows = jnp.arange(hm, dtype=jnp.int32) + d[1]
    cols = jnp.arange(wm, dtype=jnp.int32) + d[0]
    ok_r = (rows >= 0) & (rows < hm)
    ok_c = (cols >= 0) & (cols < wm)
    g = jnp.roll(jnp.roll(grid, -d[1], axis=0), -d[0], axis=1)
    return g & ok_r[:, None] & ok_c[None, :]


def outside_world(offset, map_shape, world_shape, scale: float = 1.0):
    """bool ``[H_m, W_m]``: cells of the window map that lie outside the world (occupied):
    those whose centre is not in a cell of the world. `scale`: the window map's cell over
    the world's (1: the same grid; the map's cell (0, 0) is then world cell `offset`)."""
    hm, wm = map_shape
    h, w = world_shape
    iy = offset[1] + jnp.arange(hm, dtype=jnp.int32)
    ix = offset[0] + jnp.arange(wm, dtype=jnp.int32)
    if scale != 1.0:      # the world cell of each centre (world cell centres at integers)
        iy = jnp.floor(iy.astype(jnp.float32) * scale + 0.5).astype(jnp.int32)
        ix = jnp.floor(ix.astype(jnp.float32) * scale + 0.5).astype(jnp.int32)
    return ((iy < 0) | (iy >= h))[:, None] | ((ix < 0) | (ix >= w))[None, :]


def window_due(center, target, pose, params, force=False):
    """A new rolling window is due (SPEC §8): `force`, the robot within ``goal_tol`` of its
    sub-target, or farther than ``window_radius / 2`` from the window centre."""
    pr = jnp.asarray(pose, jnp.float32)[:2]
    rho = jnp.asarray(params.window_radius, jnp.float32)
    reached = jnp.sum((pr - target) ** 2) <= params.goal_tol ** 2
    left = jnp.sum((pr - center) ** 2) > (rho / 2) ** 2
    return jnp.asarray(force, bool) | reached | left


def _max_reach_check(reach: int) -> None:
    if isinstance(reach, bool) or not isinstance(reach, (int, np.integer)) or reach < 1:
        raise ValueError(f"reach must be an integer >= 1 (cells), got {reach!r}")


def _row_distances(grid, reach: int):
    """Clearance table for ``reach > 2``, stored so that the ``2 reach + 1`` rows a clearance
    test reads around a cell are one contiguous slice (`_near_rows`: one look-up of a slice
    per point instead of one per row).

    The map is padded by ``p = reach + 1`` occupied cells; entry ``(x, y)`` of the padded map
    packs two distances: the low field x minus the column of the nearest occupied cell at or
    left of (x, y) in its row, the high field that of the nearest at or right of it minus x;
    both capped at ``reach + 2`` (farther cells are beyond any tested clearance). Returns
    ``[W + 2p, H + 2p + 2 reach]``, transposed (a map column is contiguous) and with `reach`
    more rows each side holding 0 (occupied, as the padding's own entries), so that the slice
    of rows ``iy - reach .. iy + reach`` of any clipped row ``iy`` needs no clipping. Fields of
    4 bits in a uint8 up to reach 13, of 8 in an int16 up to reach 125, else 16 in an int32:
    this table is the largest array of a step on a fine map (one entry per cell)."""
    g = jnp.asarray(grid, bool)
    pad = reach + 1
    cap = reach + 2
    # [x, y] (a map row along axis 0), padded by p occupied cells, and along x by cap more,
    # so that every shifted copy below is a plain slice (a pad inside the fused loop costs a
    # bounds test per element and shift)
    occ = jnp.pad(g.T, ((pad + cap, pad + cap), (pad, pad)), constant_values=True)
    # capped distances as one elementwise pass over shifted copies of the map (the nearest
    # occupied cell at 0, 1, ... cap - 1 cells): XLA fuses it into one loop with no
    # temporary of the map's size, where a running extremum over the whole row (lax.cummax,
    # an associative scan, doubling) costs several times more time or memory on a fine map
    wp = occ.shape[0] - 2 * cap
    small = jnp.int8 if cap <= 127 else jnp.int16

    def capped(reverse):
        d = jnp.full((wp,) + occ.shape[1:], cap, small)
        for k in range(cap - 1, -1, -1):     # nearer cells last: the nearest wins
            lo = cap + k if reverse else cap - k      # the cell k to the right / left
            d = jnp.where(occ[lo:lo + wp], jnp.asarray(k, small), d)
        return d
    dtype, bits = _row_table_format(reach)
    packed = capped(False).astype(dtype) | (capped(True).astype(dtype) << bits)
    return jnp.pad(packed, ((0, 0), (reach, reach)))


def _row_table_format(reach: int):
    """(dtype, bits per field) of the `_row_distances` table for `reach` (static)."""
    cap = reach + 2
    if cap <= 15:
        return jnp.uint8, 4
    return (jnp.int16, 8) if cap <= 127 else (jnp.int32, 16)


def _near_rows(x, y, table, origin, r, clearance, reach: int):
    """`near_occupied_xy` on a `_row_distances` table (exact for clearance <= reach r)."""
    wp, hpe = table.shape
    hp = hpe - 2 * reach                  # rows of the padded map
    _, bits = _row_table_format(reach)
    low = (1 << bits) - 1
    pad = reach + 1
    n = 2 * reach + 1
    u = (x - origin[0]) / r + 0.5
    v = (y - origin[1]) / r + 0.5
    fu, fv = jnp.floor(u), jnp.floor(v)
    # clipped onto the padding, which is occupied: a point outside the map reads distance 0
    ix = jnp.clip(fu.astype(jnp.int32) + pad, 0, wp - 1)
    iy = jnp.clip(fv.astype(jnp.int32) + pad, 0, hp - 1)
    # the rows iy - reach .. iy + reach of column ix: entries iy .. iy + 2 reach of the
    # column's run (a row clipped onto the padding reads 0, as the extra rows hold)
    start = (ix * hpe + iy).reshape(-1)
    flat = table.reshape(-1)
    both = jax.vmap(lambda s: jax.lax.dynamic_slice(flat, (s,), (n,)))(start)
    both = both.reshape(jnp.shape(u) + (n,)).astype(jnp.int32)
    return _rows_hit(u, v, fu, fv, both & low, both >> bits, clearance, r, reach)


#: largest reach the bit-row clearance test (`_row_bits`) serves; beyond it, `_row_distances`
MAX_BITS_REACH = 30


def _row_bits(grid, reach: int):
    """Clearance table for ``2 < reach <= MAX_BITS_REACH``: the map's occupancy as bits, 32
    cells of a row to a uint32 word (cell ``32 k + b`` of a padded row at bit ``b`` of word
    ``k``), stored word column by word column so that the ``2 reach + 1`` rows a clearance
    test reads around a cell are contiguous (`_near_bits`).

    The map is padded by ``p = reach + 1`` occupied cells each side (the padding of
    `_row_distances`), by ``reach + 1`` more on the left (so that a test's left window
    never starts before column 0) and on the right up to whole words plus two; `reach` rows
    of occupied cells more at each end of a column. Returns uint32 ``[n_words, H + 2p + 2 reach]``.
    Building it is one pass that packs the map (one bit a cell, an eighth of the bytes of
    `_row_distances`' table), instead of ``reach + 2`` passes over the padded map: the test
    then finds the nearest occupied cell of each row with a count of leading zeros."""
    g = jnp.asarray(grid, bool)
    h, w = g.shape
    p = reach + 1
    left = 2 * p
    n_words = -(-(left + w + p) // 32) + 2
    occ = jnp.pad(g, ((p + reach, p + reach), (left, n_words * 32 - left - w)),
                  constant_values=True)
    occ = occ.reshape(occ.shape[0], n_words, 32).astype(jnp.uint32)
    words = jnp.sum(occ << jnp.arange(32, dtype=jnp.uint32), -1, dtype=jnp.uint32)
    return words.T


def _near_bits(x, y, table, origin, r, clearance, reach: int):
    """`near_occupied_xy` on a `_row_bits` table: the same distances as `_near_rows` (the
    nearest occupied cell at or left of, and at or right of, the point's column in each of
    the ``2 reach + 1`` rows, capped at ``reach + 2``), found in the row's bits.

    A point's cell is clipped onto the padding as there (any point outside the map reads
    distance 0). Its left window is the ``reach + 2`` cells ending at its column, its right
    window the ``reach + 2`` starting there; both lie in three consecutive words of each row,
    one look-up of a ``3 x (2 reach + 1)`` slice."""
    n_words, hpe = table.shape
    p = reach + 1
    hp = hpe - 2 * reach                  # rows of the padded map
    n = 2 * reach + 1
    nb = reach + 2                        # the cap, and each window's width in bits
    u = (x - origin[0]) / r + 0.5
    v = (y - origin[1]) / r + 0.5
    fu, fv = jnp.floor(u), jnp.floor(v)
    # columns of the padded map (`_row_distances`' coordinates) start at bit p of a row;
    # every column from W + p on is padding (occupied), so clipping there or at the last
    # column whose three words exist reads the same: distance 0
    ix = jnp.clip(fu.astype(jnp.int32) + p, 0, 32 * (n_words - 2) - p - 1)
    iy = jnp.clip(fv.astype(jnp.int32) + p, 0, hp - 1)
    # bit ix holds the left window's first cell (column ix - p), bit ix + p the point's own
    w0 = ix >> 5
    words = jax.vmap(lambda a, b: jax.lax.dynamic_slice(table, (a, b), (3, n)))(
        w0.reshape(-1), iy.reshape(-1)).reshape(jnp.shape(u) + (3, n))

    def window(c):                        # the nb bits from bit c of each row, at bit 0
        first = ((c >> 5) == w0)[..., None]
        lo = jnp.where(first, words[..., 0, :], words[..., 1, :])
        hi = jnp.where(first, words[..., 1, :], words[..., 2, :])
        o = (c & 31).astype(jnp.uint32)[..., None]
        val = (lo >> o) | jnp.where(o == 0, jnp.uint32(0), hi << ((32 - o) & 31))
        return val & jnp.uint32((1 << nb) - 1)

    lw, rw = window(ix), window(ix + p)
    # nearest occupied at or left: the highest set bit of the left window (bit p is the
    # point's column); at or right: the lowest set bit of the right window
    dl = jnp.where(lw == 0, nb, p - (31 - jax.lax.clz(lw).astype(jnp.int32)))
    lowest = rw & (~rw + jnp.uint32(1))
    dr = jnp.where(rw == 0, nb, 31 - jax.lax.clz(lowest).astype(jnp.int32))
    return _rows_hit(u, v, fu, fv, dl, dr, clearance, r, reach)


def _rows_hit(u, v, fu, fv, dl, dr, clearance, r, reach: int):
    """The exact test of both row tables: a point at ``(u, v)`` (cell units) hits where one of
    the ``2 reach + 1`` rows around it has its nearer occupied cell (``dl`` cells at or left,
    ``dr`` at or right of the point's column, ``[..., 2 reach + 1]``) within `clearance`."""
    au, av = (u - fu)[..., None], (v - fv)[..., None]
    c2 = (clearance / r) ** 2
    dy = np.arange(-reach, reach + 1)
    # distance along y to the closed square of each row (0 for the point's own row)
    ey = jnp.where(dy < 0, av - (dy + 1).astype(np.float32),
                   jnp.where(dy > 0, dy.astype(np.float32) - av, 0.0))
    dl = dl.astype(u.dtype)
    dr = dr.astype(u.dtype)
    ex = jnp.minimum(au + (dl - 1.0), dr - au)
    ex = jnp.where(dl == 0, 0.0, ex)                  # the cell itself is occupied
    d2 = ex * ex + ey * ey
    return jnp.any(d2 <= c2, -1)


def neighbourhood_codes(grid, reach: int = 1):
    """Bit codes of the occupancy around every cell of the map and of a one-cell border ring.

    grid: bool ``[H, W]`` -> int32 ``[H + 2, W + 2]``; entry ``[iy + 1, ix + 1]`` has bit
    ``(dy + reach) * (2 reach + 1) + (dx + reach)`` set iff cell ``(ix + dx, iy + dy)`` is
    occupied (outside the map: occupied). Indices beyond the ring are clipped onto it, whose
    own bit is set, so any point outside the map reads "occupied at distance 0".
    For ``reach > 2`` it returns a row table instead (module doc): the map's bits
    (`_row_bits`) up to `MAX_BITS_REACH`, the row distances (`_row_distances`) beyond;
    `near_occupied` takes any of them, given the same `reach`.
    """
    _max_reach_check(reach)
    if reach > MAX_BITS_REACH:
        return _row_distances(grid, reach)
    if reach > 2:
        return _row_bits(grid, reach)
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
    points = jnp.asarray(points)
    return near_occupied_xy(points[..., 0], points[..., 1], codes, origin, r, clearance, reach)


def near_hard_guard(x, y, codes, origin, r, params, reach: int = 1):
    """The safety layer's hard guard (``params.safety_hard_m``, `step.safety_stop`): whether
    points ``x, y: [...]`` lie within ``R + safety_hard_m`` of a perceived cell (False
    everywhere when it is 0; numeric, so a traced value does not recompile)."""
    return (params.safety_hard_m > 0) & near_occupied_xy(
        x, y, codes, origin, r, params.robot_radius + params.safety_hard_m, reach)


def near_occupied_xy(x, y, codes, origin, r, clearance, reach: int = 1):
    """`near_occupied` with the coordinates as two arrays ``x, y: [...]``."""
    _max_reach_check(reach)
    if reach > MAX_BITS_REACH:
        return _near_rows(x, y, codes, origin, r, clearance, reach)
    if reach > 2:
        return _near_bits(x, y, codes, origin, r, clearance, reach)
    hp, wp = codes.shape
    u = (x - origin[0]) / r + 0.5
    v = (y - origin[1]) / r + 0.5
    fu, fv = jnp.floor(u), jnp.floor(v)
    ix = jnp.clip(fu.astype(jnp.int32) + 1, 0, wp - 1)
    iy = jnp.clip(fv.astype(jnp.int32) + 1, 0, hp - 1)
    code = codes.reshape(-1)[iy * wp + ix]
    au, av = u - fu, v - fv                                # position inside the cell, [0, 1)
    c2 = (clearance / r) ** 2
    n = 2 * reach + 1
    hit = (code >> (reach * n + reach)) & 1 == 1          # own cell: distance 0
    for dy in range(-reach, reach + 1):
        # distance along y to the closed square at row offset dy (0 for dy = 0)
        ey = av - (dy + 1) if dy < 0 else (dy - av if dy > 0 else None)
        for dx in range(-reach, reach + 1):
            if dx == 0 and dy == 0:
                continue
            ex = au - (dx + 1) if dx < 0 else (dx - au if dx > 0 else None)
            d2 = (ex * ex if ex is not None else 0.0) + (ey * ey if ey is not None else 0.0)
            bit = (dy + reach) * n + (dx + reach)
            hit = hit | ((((code >> bit) & 1) == 1) & (d2 <= c2))
    return hit


def fast_atan2(y, x):
    """atan2 from a minimax polynomial (error < 1e-5 rad), elementwise; 0 at (0, 0).

    XLA's CPU atan2 costs about 20 ns an element (sin / cos about 5 ns); this is plain
    arithmetic and vectorises. Used only to choose beams, never for a decision by itself.
    """
    ax, ay = jnp.abs(x), jnp.abs(y)
    mx = jnp.maximum(ax, ay)
    a = jnp.minimum(ax, ay) / jnp.where(mx > 0, mx, 1.0)
    s = a * a
    t = ((((0.0208351 * s - 0.085133) * s + 0.180141) * s - 0.3302995) * s + 0.999866) * a
    t = jnp.where(ay > ax, jnp.pi / 2 - t, t)
    t = jnp.where(x < 0, jnp.pi - t, t)
    return jnp.where(y < 0, -t, t)


def _robot_cell(pose, origin, r):
    """The cell ``(ic, jc)`` (int32) of the robot's position (Eq. 2) and its position in cell
    units ``(u0, v0)``, cell ``i`` spanning ``[i, i + 1)``."""
    u0 = (pose[0] - origin[0]) / r + 0.5
    v0 = (pose[1] - origin[1]) / r + 0.5
    return jnp.floor(u0).astype(jnp.int32), jnp.floor(v0).astype(jnp.int32), u0, v0


def _cleared_square(pose, ranges, origin, r, params, clear_tol, corner=None):
    """Cells cleared by this scan on a ``(2L + 1)^2`` square of cells (L = scan_cells):
    ``(bool [2L+1, 2L+1], ic, jc)``, ``(ic, jc)`` the robot's cell. Entry ``[b, a]`` is cell
    ``(i0 + a, j0 + b)``, ``(i0, j0)`` = `corner` (default the square centred on the robot's
    cell, ``(ic - L, jc - L)``); any square holding every cell within L of the robot's cell
    that lies on the map clears the same cells there (none farther can be: the free length
    is at most ``range_m / r <= L`` cells).

    Rule (an approximation of "every cell a beam passes through", chosen for speed: a
    scatter of every crossing of every beam costs far more on the CPU). A cell is cleared
    when the beam aimed closest to its centre ``m`` (distance ``|m|``, angular offset
    ``delta`` from that beam) passes within half a cell of the centre,
    ``|m| |delta| < 1/2``, and its free length ``l`` (range less `clear_tol`, in cells)
    exceeds ``|m|``. The beam then runs through the disc of radius 1/2 about the centre,
    inside the cell, before its return: a cleared cell was always crossed (sound). Cells
    whose centre is hidden, or beyond the range, keep their marks; the robot's own cell is
    cleared by any beam with ``l > 0``.
    """
    f32 = jnp.float32
    L = params.scan_cells
    Lr = params.range_m / r                             # the sensor range in cells
    n = params.n_beams
    step = jnp.deg2rad(jnp.asarray(params.beam_step_deg, f32))
    half = step * (n - 1) / 2
    length = jnp.minimum(jnp.where(jnp.isinf(ranges), Lr, ranges / r), Lr) - clear_tol
    ok = ~jnp.isnan(ranges) & (length > 0)              # NaN beams clear nothing
    free = jnp.where(ok, length, -1.0)

    mid = pose[2] + jnp.deg2rad(jnp.asarray(params.fov_start_deg, f32)) + half
    cm, sm = jnp.cos(mid), jnp.sin(mid)                 # scan centre direction
    ic, jc, u0, v0 = _robot_cell(pose, origin, r)
    i0, j0 = (ic - L, jc - L) if corner is None else corner
    off = jnp.arange(2 * L + 1, dtype=f32) + 0.5
    mx = ((i0.astype(f32) + off) - u0)[None, :]         # cell centres relative to the robot
    my = ((j0.astype(f32) + off) - v0)[:, None]         # [2L+1, 2L+1] as [row, col]
    dist = jnp.sqrt(mx * mx + my * my)
    fi = (fast_atan2(my * cm - mx * sm, mx * cm + my * sm) + half) / step   # beam index
    i = jnp.round(fi)
    delta = jnp.abs(i - fi) * step + 2e-5               # + the polynomial atan2's error
    idx = jnp.clip(i.astype(jnp.int32), 0, n - 1)
    aimed = (i >= 0) & (i <= n - 1) & (dist * delta < 0.5)
    hit = aimed & (free[idx] > dist)
    own = (mx > -0.5) & (mx <= 0.5) & (my > -0.5) & (my <= 0.5)
    return jnp.where(own, jnp.any(ok), hit), ic, jc


def update_perceived(perceived, pose, ranges, beam_label, origin, r, params, *,
                     mark_nudge: float = MARK_NUDGE, clear_tol: float = CLEAR_TOL):
    """One step of the window map (SPEC §1).

    perceived: bool ``[H, W]``; pose ``[3]``; ranges ``[N]`` (m; +inf no return, NaN dropped);
    beam_label int ``[N]`` (STATIC / NEW / DYNAMIC of the beam's cluster, -1 none);
    origin ``[2]``, r: the grid's. Returns the new bool ``[H, W]``.

    * clearing (``params.clearing``, a documented approximation of "cells that beams pass
      through strictly before their return"): a cell is cleared when the beam aimed closest
      to its centre passes within half a cell of that centre and reaches beyond it before
      its return (less `clear_tol` cells, so that float32 rounding never clears the hit
      cell); a beam with no return counts up to the sensor range ``range_m``, a NaN
      beam clears nothing. Sound (only crossed cells are cleared); a cell whose centre is
      hidden keeps its mark. See `_cleared_square`. A robot outside the map clears nothing.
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

    if params.clearing:
        L = params.scan_cells
        S = 2 * L + 1
        # the square is slid inside the map (padded only where the map is narrower than the
        # square) and computed for the cells it then covers: no copy of a padded map
        ph, pw = max(0, S - h), max(0, S - w)
        padded = jnp.pad(grid, ((0, ph), (0, pw))) if ph or pw else grid
        ic, jc, _, _ = _robot_cell(pose, origin, r)
        i0 = jnp.clip(ic - L, 0, w + pw - S)
        j0 = jnp.clip(jc - L, 0, h + ph - S)
        sq, _, _ = _cleared_square(pose, ranges, origin, r, params, clear_tol,
                                   corner=(i0, j0))
        inside = (ic >= 0) & (ic < w) & (jc >= 0) & (jc < h)
        # the square written once, padded to the map's shape and rolled to (j0, i0) (it ends
        # inside the map, so nothing wraps): under vmap a roll is a contiguous slice, where a
        # slice and update at a per-robot corner are a gather and a scatter
        hp, wp = padded.shape
        clear, = materialise(sq & inside)
        clear = jnp.pad(clear, ((0, hp - S), (0, wp - S)))
        clear = jnp.roll(jnp.roll(clear, j0, axis=0), i0, axis=1)
        grid = padded & ~clear
        grid = grid[:h, :w] if ph or pw else grid

    # marking (SPEC §1): points of STATIC / NEW clusters, Eq. 1 then Eq. 2
    mark = jnp.isfinite(ranges) & ((label == STATIC) | (label == NEW))
    c, s = beam_directions(pose, params)
    rho = jnp.where(mark, ranges + mark_nudge * r, 0.0)
    pts = jnp.stack([pose[0] + rho * c, pose[1] + rho * s], -1)           # Eq. 1
    cell = world_to_cell(pts, origin, r)                                   # Eq. 2
    ok = mark & (cell[:, 0] >= 0) & (cell[:, 0] < w) & (cell[:, 1] >= 0) & (cell[:, 1] < h)
    midx = jnp.where(ok, cell[:, 1] * w + cell[:, 0], h * w)
    marked = jnp.zeros(h * w + 1, bool).at[midx].set(True)[:h * w]
    return grid | marked.reshape(h, w)


def sub_target(center, goal, codes, origin, r, params, *, reach: int | None = None):
    """Sub-target of the window centred at `center` (SPEC §8).

    center, goal: ``[2]``; codes: `neighbourhood_codes` of the perceived grid. Returns
    ``(sub_target [2], on_boundary bool)``. `reach`: of `codes` (default
    ``params.clear_cells``).

    The goal itself if ``|goal - center| <= window_radius``. Otherwise the boundary samples are
    ``center + window_radius (cos phi_k, sin phi_k)``, ``phi_k = phi_goal + 2 pi k / n_b``: sample 0
    points at the goal, and the distance to the goal grows with the angular offset
    ``min(k, n_b - k)``; the sub-target is the free sample (clearance ``R + margin`` from
    occupied perceived cells and the map's outside) of smallest offset, the counter-clockwise
    one (``k <= n_b / 2``) on a tie. Ranking by the integer offset makes ties exact instead of
    decided by rounding. If no sample is free: sample 0, the boundary point nearest the goal.
    """
    f32 = jnp.float32
    reach = params.clear_cells if reach is None else reach
    center = jnp.asarray(center, f32)
    goal = jnp.asarray(goal, f32)
    rho = jnp.asarray(params.window_radius, f32)
    d = goal - center
    dist = jnp.sqrt(d[0] * d[0] + d[1] * d[1])
    inside = dist <= rho
    n = params.boundary_samples
    k = jnp.arange(n)
    ck = np.cos(2 * np.pi * np.arange(n) / n).astype(np.float32)     # static table
    sk = np.sin(2 * np.pi * np.arange(n) / n).astype(np.float32)
    ux = jnp.where(dist > 0, d[0] / jnp.where(dist > 0, dist, 1.0), 1.0)   # toward the goal
    uy = jnp.where(dist > 0, d[1] / jnp.where(dist > 0, dist, 1.0), 0.0)
    pts = center + rho * jnp.stack([ux * ck - uy * sk, uy * ck + ux * sk], -1)   # [n_b, 2]
    free = ~near_occupied(pts, codes, origin, r, params.robot_radius + params.margin, reach)
    rank = 2 * jnp.minimum(k, n - k) + (k > n // 2)     # 0, 1 (ccw), 2 (cw), 3 (ccw), ...
    best = jnp.argmin(jnp.where(free, rank, 2 * n + 2))
    best = jnp.where(jnp.any(free), best, 0)
    target = jnp.where(inside, goal, pts[best])
    return target, ~inside


_SQRT2 = np.float32(np.sqrt(2.0))


def free_cells(codes, shape, origin, r, clearance, reach: int):
    """Cells of the wavefront: bool ``[H, W]``, True where the cell's centre is farther than
    `clearance` from every occupied closed cell and from the outside of the map (the clearance
    test of `near_occupied` on `codes`, at the centres ``origin + (ix, iy) r``). Unknown cells
    are not occupied, so they count free."""
    h, w = shape
    xs = origin[0] + jnp.arange(w, dtype=jnp.float32) * r
    ys = origin[1] + jnp.arange(h, dtype=jnp.float32) * r
    x = jnp.broadcast_to(xs[None, :], (h, w))
    y = jnp.broadcast_to(ys[:, None], (h, w))
    return ~near_occupied_xy(x, y, codes, origin, r, clearance, reach)


def wavefront(free, seed, max_iters: int | None = None):
    """Shortest 8-connected path length (cells) from the seeds over the free cells.

    free: bool ``[H, W]``; seed: float32 ``[H, W]``, a cell's start distance (+inf: not a
    seed; a seed need not be free). Returns float32 ``[H, W]``: a seed keeps its value unless
    a shorter path reaches it through free cells; a free cell gets the least ``d(u) + 1``
    (straight neighbour u) or ``d(u) + sqrt 2`` (diagonal neighbour, both cells beside the
    move free: no corner cutting); non-free, non-seed cells stay +inf. Jacobi relaxation of
    all cells at once until nothing changes (at most `max_iters` sweeps, default H W: the
    fixed point, which is Dijkstra's result also in float32, since ``fl(d + w)`` is monotone
    in d; `reference` computes it by Dijkstra)."""
    free = jnp.asarray(free, bool)
    d0 = jnp.asarray(seed, jnp.float32)
    h, w = free.shape
    fp = jnp.pad(free, 1, constant_values=False)
    side = lambda dy, dx: fp[1 + dy:1 + dy + h, 1 + dx:1 + dx + w]  # noqa: E731
    diag = [(1, 1), (1, -1), (-1, 1), (-1, -1)]
    # a diagonal move from the neighbour at (dy, dx) passes the cells (dy, 0) and (0, dx)
    dmask = {(dy, dx): side(dy, 0) & side(0, dx) for dy, dx in diag}
    max_iters = h * w if max_iters is None else max_iters

    def sweep(d):
        p = jnp.pad(d, 1, constant_values=jnp.inf)
        nb = lambda dy, dx: p[1 + dy:1 + dy + h, 1 + dx:1 + dx + w]  # noqa: E731
        best = d
        for dy, dx in ((0, 1), (0, -1), (1, 0), (-1, 0)):
            best = jnp.minimum(best, nb(dy, dx) + 1.0)
        for dy, dx in diag:
            best = jnp.minimum(best, jnp.where(dmask[(dy, dx)], nb(dy, dx) + _SQRT2, jnp.inf))
        return jnp.where(free, best, d0)

    def cond(c):
        return c[1] & (c[2] < max_iters)

    def body(c):
        d, _, i = c
        nd = sweep(d)
        return nd, jnp.any(nd != d), i + 1

    d, _, _ = jax.lax.while_loop(cond, body, (d0, jnp.asarray(True), jnp.asarray(0)))
    return d


def _seed_at(points, shape, origin, r):
    """Seed grid of points ``[P, 2]``: each point's own cell (Eq. 2) gets the distance (cells)
    from the point to the cell's centre; cells of no point +inf. Points outside the grid seed
    nothing."""
    h, w = shape
    u = (points[:, 0] - origin[0]) / r + 0.5
    v = (points[:, 1] - origin[1]) / r + 0.5
    ix, iy = jnp.floor(u).astype(jnp.int32), jnp.floor(v).astype(jnp.int32)
    ex, ey = u - (ix + 0.5), v - (iy + 0.5)
    dist = jnp.sqrt(ex * ex + ey * ey)
    ok = (ix >= 0) & (ix < w) & (iy >= 0) & (iy < h)
    at = jnp.where(ok, iy * w + ix, h * w)
    return jnp.full(h * w + 1, jnp.inf, jnp.float32).at[at].min(dist)[:h * w].reshape(h, w)


def goal_seed(goal, shape, origin, r):
    """Seeds of the wavefront to `goal` ``[2]`` on a grid of `shape` (cells, float32 ``[H, W]``):
    the goal's own cell (distance from the goal to its centre) if the goal lies in the grid;
    otherwise every border cell, with the straight-line distance from its centre to the goal
    (the grid's outside counted free and open: a local grid that does not hold the goal)."""
    h, w = shape
    inside_seed = _seed_at(jnp.asarray(goal, jnp.float32)[None], shape, origin, r)
    gu = (goal[0] - origin[0]) / r
    gv = (goal[1] - origin[1]) / r
    ex = jnp.arange(w, dtype=jnp.float32)[None, :] - gu
    ey = jnp.arange(h, dtype=jnp.float32)[:, None] - gv
    eucl = jnp.sqrt(ex * ex + ey * ey)
    yy, xx = jnp.arange(h)[:, None], jnp.arange(w)[None, :]
    border = (yy == 0) | (yy == h - 1) | (xx == 0) | (xx == w - 1)
    outside = jnp.all(jnp.isinf(inside_seed))
    return jnp.where(outside, jnp.where(border, eucl, jnp.inf), inside_seed)


#: the 8 moves (dx, dy) of the path descent, in the order that breaks ties
DESCENT_MOVES = ((1, 0), (0, 1), (-1, 0), (0, -1), (1, 1), (-1, 1), (-1, -1), (1, -1))


def descent_step_fn(d, free):
    """One move of a path descent down `d` (float32 ``[H, W]``) over the `free` cells (bool
    ``[H, W]``): ``(value, step)``. ``value(ix, iy)`` is ``d`` at a cell (+inf outside the
    grid); ``step(ix, iy)`` returns ``(nx, ny, lowers)``: the free neighbour of least ``d +
    step length`` (first of `DESCENT_MOVES` on a tie; a diagonal only with both cells beside
    it free) and whether moving there lowers ``d``."""
    h, w = d.shape
    dp = jnp.pad(d, 1, constant_values=jnp.inf)
    fp = jnp.pad(free, 1, constant_values=False)
    mv = np.asarray(DESCENT_MOVES, np.int32)
    step_w = np.where(np.abs(mv).sum(1) == 2, _SQRT2, np.float32(1.0)).astype(np.float32)

    def value(ix, iy):
        return dp[jnp.clip(iy + 1, 0, h + 1), jnp.clip(ix + 1, 0, w + 1)]

    def isfree(ix, iy):
        return fp[jnp.clip(iy + 1, 0, h + 1), jnp.clip(ix + 1, 0, w + 1)]

    def step(ix, iy):
        nx, ny = ix + mv[:, 0], iy + mv[:, 1]
        ok = isfree(nx, ny) & jnp.where(mv[:, 0] * mv[:, 1] != 0,
                                        isfree(nx, iy) & isfree(ix, ny), True)
        dn = value(nx, ny)
        j = jnp.argmin(jnp.where(ok, dn + step_w, jnp.inf))
        return nx[j], ny[j], ok[j] & (dn[j] < value(ix, iy))

    return value, step


def descent_steps(params) -> int:
    """Steps the path descent of `wavefront_sub_target` takes at most (static): four window
    radii in cells, plus a few."""
    return 4 * params.rw + 8


def wavefront_sub_target(center, goal, codes, shape, origin, r, params, *,
                         reach: int | None = None):
    """Sub-target on the shortest perceived path to the goal (``Params.subtarget =
    'wavefront'``; a rule beyond the paper, issue 15): ``(sub_target [2], on_boundary bool)``.

    A wavefront (`wavefront`) from the goal (`goal_seed`: its cell, or the grid's border when
    the grid does not hold the goal) over the free cells (`free_cells`: clearance
    ``R + margin``, unknown counted free) gives every cell its path length to the goal; the
    path is then followed down from the window centre's cell: each step moves to the allowed
    neighbour (free; a diagonal only with both cells beside it free) of least ``d + step``
    (first of `DESCENT_MOVES` on a tie) while that neighbour's ``d`` is below the current
    cell's, for at most `descent_steps` steps. The sub-target is the centre of the first path
    cell farther than ``window_radius`` from the window centre (where the path leaves the
    window: not the boundary point nearest the goal, which in a U-shaped trap lies behind
    its wall). If the path ends first: at the goal's cell, the goal; elsewhere (a border seed
    of a grid without the goal, or the step cap), the last cell's centre. If the window
    centre's cell and all its neighbours are unreachable, the paper's rule (`sub_target`).
    """
    f32 = jnp.float32
    reach = params.clear_cells if reach is None else reach
    center = jnp.asarray(center, f32)
    goal = jnp.asarray(goal, f32)
    origin = jnp.asarray(origin, f32)
    r = jnp.asarray(r, f32)
    clearance = params.robot_radius + params.margin
    free = free_cells(codes, shape, origin, r, clearance, reach)
    d = wavefront(free, goal_seed(goal, shape, origin, r))
    rho_c = jnp.asarray(params.window_radius, f32) / r          # window radius in cells
    cu = (center[0] - origin[0]) / r                              # centre, in cell-centre units
    cv = (center[1] - origin[1]) / r
    value, descend = descent_step_fn(d, free)

    def body(_, c):
        ix, iy, done, out = c
        nx, ny, lowers = descend(ix, iy)
        move = ~done & lowers
        ix, iy = jnp.where(move, nx, ix), jnp.where(move, ny, iy)
        ex, ey = ix.astype(f32) - cu, iy.astype(f32) - cv
        left = move & (ex * ex + ey * ey > rho_c * rho_c)
        return ix, iy, done | ~move | left, out | left

    u0 = jnp.floor(cu + 0.5).astype(jnp.int32)
    v0 = jnp.floor(cv + 0.5).astype(jnp.int32)
    ix, iy, _, out = jax.lax.fori_loop(0, descent_steps(params), body,
                                       (u0, v0, jnp.asarray(False), jnp.asarray(False)))
    cell_xy = origin + jnp.stack([ix, iy]).astype(f32) * r
    gu = jnp.floor((goal[0] - origin[0]) / r + 0.5).astype(jnp.int32)
    gv = jnp.floor((goal[1] - origin[1]) / r + 0.5).astype(jnp.int32)
    at_goal = ~out & (ix == gu) & (iy == gv)
    moved = (ix != u0) | (iy != v0)
    reached = moved | jnp.isfinite(value(u0, v0))
    paper, _ = sub_target(center, goal, codes, origin, r, params, reach=reach)
    target = jnp.where(at_goal, goal, jnp.where(reached, cell_xy, paper))
    on_boundary = jnp.where(reached, ~at_goal, jnp.sum((goal - center) ** 2)
                            > jnp.asarray(params.window_radius, f32) ** 2)
    return target, on_boundary


def update_window(center, target, pose, goal, perceived, origin, r, params, *, force=False,
                  codes=None, reach: int | None = None, chooser=None):
    """Rolling window (SPEC §8). Returns ``(center [2], sub_target [2], new_window bool)``.

    center, target: the current window centre and sub-target ``[2]``; pose ``[3]``; goal
    ``[2]``; perceived: bool ``[H, W]`` (the window map after this step's update); origin,
    r: the grid's; force: build a window regardless (episode start); codes: optional
    precomputed `neighbourhood_codes(perceived, reach)`; reach: default ``params.clear_cells``.
    chooser: optional ``new_center -> (sub_target, on_boundary)`` replacing the rule of
    ``params.subtarget`` (the memory's, `memory.memory_sub_target`, which needs state).

    A new window, centred at the robot, is built when ``force``, when the robot is within
    ``goal_tol`` of its sub-target, or when it is farther than ``window_radius / 2`` from the window
    centre. Rule added here: if the current sub-target has since become non-free in the
    perceived map (a newly seen obstacle within ``R + margin``), it is re-chosen on the
    *same* window (``new_window`` stays False), so the robot does not aim into a wall.
    """
    f32 = jnp.float32
    center = jnp.asarray(center, f32)
    target = jnp.asarray(target, f32)
    pr = jnp.asarray(pose, f32)[:2]
    reach = params.clear_cells if reach is None else reach
    if codes is None:
        codes = neighbourhood_codes(perceived, reach)
    new = window_due(center, target, pose, params, force)
    blocked = near_occupied(target, codes, origin, r, params.robot_radius + params.margin, reach)
    new_center = jnp.where(new, pr, center)
    if chooser is not None:                 # a rule with state of its own: the coarse memory
        candidate, _ = chooser(new_center)   # (subtarget 'memory', atcm_jax.memory)
    elif params.subtarget == "memory":
        raise ValueError("Params.subtarget: 'memory' needs the robot's coarse memory "
                         "(step.step and planners.atcm keep one); this caller has none")
    elif params.subtarget == "wavefront":   # path length over the perceived map (issue 15)
        candidate, _ = wavefront_sub_target(new_center, goal, codes, jnp.shape(perceived),
                                            origin, r, params, reach=reach)
    else:                                   # SPEC §8: the free boundary point nearest the goal
        candidate, _ = sub_target(new_center, goal, codes, origin, r, params, reach=reach)
    new_target = jnp.where(new | blocked, candidate, target)
    return new_center, new_target, new
