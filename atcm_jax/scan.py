"""The laser scanner (SPEC §2): exact raycasting into the grid and onto dynamic obstacles.

Geometry convention (shared with the NumPy reference): cells are *closed* squares; a beam's
range is the smallest ``t >= 0`` at which the ray point lies in an occupied cell, in a cell
outside the map (the border is a wall), or in a present dynamic obstacle. Grazing an occupied
corner therefore counts as a hit, and a beam can never slip along the seam between two
occupied cells.

Grid traversal is exact (no fixed-step march): in cell units ``u = (x - ox)/r + 1/2`` the cell
boundaries are the integers, and the ray crosses at most ``L + 1`` of them per axis within the
range ``L = scan_cells`` (the sensor range in cells of the map, rounded up). Every crossing is evaluated at once (fixed shape ``[n_beams, 2(L+1)]``),
looking up the cell(s) on the far side; the hit is the earliest crossing that meets an occupied
cell. A crossing exactly at a grid corner must see two cells; a precomputed OR-table of
vertically (horizontally) adjacent cells makes that one lookup.

On fine maps (at least `FINE_MIN_CELLS` cells of range) a caller that passes the map's
`fine_tables` (built once per map) gets `_fine_ray_cells` instead: the same ranges from row
runs looked up in run-length tables, with band skipping (docs/performance.md).
"""
from __future__ import annotations

import chex
import jax
import jax.numpy as jnp
import numpy as np

from .geometry import DIR_EPS, beam_directions, materialise
from .world import BOX, World

__all__ = ["Scan", "scan", "scan_batch", "grid_tables", "fine_tables", "map_tables",
           "tables_axis", "DIR_EPS", "bind_params"]


def bind_params(world, params):
    """`params` bound to the world's resolution (`Params.for_resolution`) when that is a
    concrete value (all equal over a batch); unchanged under a trace. The cell counts of the
    static fields (the scanner's crossings, the window map's squares, patches) then match the
    grid; inside your own `jit`, pass parameters already bound."""
    r = getattr(world, "resolution", None)
    if r is None or isinstance(r, jax.core.Tracer):
        return params
    try:
        vals = np.unique(np.asarray(r, np.float64))
    except Exception:  # noqa: BLE001 - anything not a plain array: leave it alone
        return params
    if vals.size != 1:
        raise ValueError("World.resolution: a batch mixes resolutions "
                         f"{sorted(float(v) for v in vals)}; run one resolution per batch")
    return params.for_resolution(float(vals[0]))


@chex.dataclass(frozen=True)
class Scan:
    """One scan. ranges: float32 ``[..., n_beams]`` (+inf: no return within range; NaN:
    dropped beam). hit: int32 ``[..., n_beams]``: -1 nothing, 0 static cell, k+1 dynamic
    obstacle k (ground truth, for evaluation only)."""

    ranges: chex.Array
    hit: chex.Array


def grid_tables(occupancy) -> jnp.ndarray:
    """Lookup tables of a grid padded by one occupied border cell: ``[3, H+2, W+2]`` bool.

    0: the cell; 1: the cell or the one below (row iy-1); 2: the cell or the one to its left.
    """
    occ = jnp.pad(jnp.asarray(occupancy, bool), 1, constant_values=True)
    below = jnp.pad(occ[:-1, :], ((1, 0), (0, 0)), constant_values=True)
    left = jnp.pad(occ[:, :-1], ((0, 0), (1, 0)), constant_values=True)
    return jnp.stack([occ, occ | below, occ | left])


def _axis_crossings(a0, b0, da, db):
    """The crossings of a beam from ``(a0, b0)`` (cell units) along ``(da, db)`` with the
    integer lines of axis a: ``(t0, dt, step, cell0, b_first, db_step)``, the parameter of
    the first crossing and between crossings, the far-side cell index of the first along a,
    and the b coordinate at the first crossing and between crossings."""
    pos = da > 0
    first = jnp.where(pos, jnp.floor(a0) + 1.0, jnp.ceil(a0) - 1.0)
    step = jnp.where(pos, 1.0, -1.0)
    inv = 1.0 / jnp.where(da == 0, 1.0, da)
    t0 = (first - a0) * inv                       # parameter of the first crossing
    dt = step * inv                               # = 1 / |da|
    cell0 = jnp.where(pos, first, first - 1.0)    # far-side cell index along a
    return t0, dt, step, cell0, b0 + t0 * db, dt * db


def _crossing_cells(geo, k):
    """Crossing `k` (a count, float or int) of `_axis_crossings`: the far-side cell
    ``(ca, cb)`` (int32; cb clamped to 0 where b is not finite) and whether it lies exactly
    on a b-line (then the cells on both sides of it count)."""
    _, _, step, cell0, b_first, db_step = geo
    b = b_first + k * db_step
    fb = jnp.floor(b)
    ca = (cell0 + k * step).astype(jnp.int32)
    cb = jnp.where(jnp.isfinite(fb), fb, 0.0).astype(jnp.int32)
    return ca, cb, b == fb


def _crossing_t(geo, k):
    """The parameter (cells along the beam) of crossing `k` of `_axis_crossings`."""
    t0, dt = geo[0], geo[1]
    return t0 + k * dt


#: up to this many crossings per axis the scanner's loop is unrolled (the paper's 0.5 m map
#: has 9), beyond it a `fori_loop` (a 0.05 m map has 81)
UNROLL_CROSSINGS = 32


def _grid_ray_cells(tables, u0, v0, c, s, n_cross):
    """Distance in cells to the first occupied (closed) cell along each beam, or +inf.

    tables: ``[3, H+2, W+2]``; u0, v0: scalars (cell units); c, s: ``[N]`` direction.
    The crossings are unrolled into running minima over ``[N]`` arrays: XLA's CPU backend
    vectorises those but not a reduction over a short minor axis (much slower).
    """
    _, hp, wp = tables.shape
    flat = tables.reshape(-1)
    plane = hp * wp

    def lookup(layer_off, ix, iy):
        ix = jnp.clip(ix + 1, 0, wp - 1)   # +1: padding; clipped cells are border (occupied)
        iy = jnp.clip(iy + 1, 0, hp - 1)
        return flat[layer_off + iy * wp + ix]

    def first_hit(a0, b0, da, db, along_x):
        """Earliest crossing of the integer lines of axis a whose far-side cell is occupied."""
        geo = _axis_crossings(a0, b0, da, db)
        layer_off = (1 if along_x else 2) * plane     # OR-table when exactly on a b-line
        def crossing(k, best):
            ca, cb, on_line = _crossing_cells(geo, k)
            off = jnp.where(on_line, layer_off, 0)
            occ = lookup(off, ca, cb) if along_x else lookup(off, cb, ca)
            return jnp.minimum(best, jnp.where(occ, _crossing_t(geo, k), jnp.inf))

        best = jnp.full(da.shape, jnp.inf, jnp.float32)
        if n_cross <= UNROLL_CROSSINGS:                # static, small: unrolled
            for k in range(n_cross):
                best = crossing(k, best)
        else:
            # a fine map's hundreds of crossings as a loop: the unrolled program's compile
            # time and memory grow with them (the same operations, k as a float)
            best = jax.lax.fori_loop(0, n_cross, lambda k, b: crossing(
                k.astype(jnp.float32), b), best)
        return jnp.where(da == 0, jnp.inf, best)

    t_hit = jnp.minimum(first_hit(u0, v0, c, s, True), first_hit(v0, u0, s, c, False))
    # the start point itself: every closed cell containing it (up to four)
    cu = (jnp.floor(u0).astype(jnp.int32), (jnp.ceil(u0) - 1).astype(jnp.int32))
    cv = (jnp.floor(v0).astype(jnp.int32), (jnp.ceil(v0) - 1).astype(jnp.int32))
    inside = (lookup(0, cu[0], cv[0]) | lookup(0, cu[1], cv[0])
              | lookup(0, cu[0], cv[1]) | lookup(0, cu[1], cv[1]))
    return jnp.where(inside, 0.0, t_hit)


# ------------------------------------------------------------------ fine maps ----------------
#: from this many cells of range on, the scanner runs `_fine_ray_cells` (row segments with
#: band skipping) instead of testing every crossing (`_grid_ray_cells`)
FINE_MIN_CELLS = 20
#: rows (columns) per band of the skipping level of `_fine_ray_cells`
FINE_BAND = 3
#: beams per scan that one pass of the exact fallback takes (the beams whose first two
#: candidate bands were both false alarms); more of them take further passes
FINE_FALLBACK = 16
_BIG = 1e30
_INV_SQRT2 = 0.70711        # a bound on |minor component| of a unit vector in float32


def _band(n_cells):
    """Rows per band: `FINE_BAND`, or more when the beam's bands would overflow the int32
    bitmask of `_fine_ray_cells` (over 31 bands: a long range in cells)."""
    B = FINE_BAND
    while _n_bands(n_cells, B) > 31:
        B += 1
    return B


def _n_bands(n_cells, B):
    """Bands of B rows that a beam of `n_cells` can touch (its minor extent is at most
    ``n_cells / sqrt 2`` cells, from anywhere in a band)."""
    return int(np.floor(n_cells * _INV_SQRT2 / B)) + 2


def _fine_layout(shape, n_cells):
    """Static layout of `fine_tables` for a grid of `shape` ``(H, W)``: per mode (0: rows of
    the padded grid, 1: its columns) ``(rows, cols, bands, offsets of [fwd, bwd, band fwd,
    band bwd])``, the total size, the dtype (int8 when the clipped distances fit) and the
    clip."""
    hq, wq = shape[0] + 2, shape[1] + 2
    B = _band(n_cells)
    modes, off = [], 0
    for rows, cols in ((hq, wq), (wq, hq)):
        bands = -(-rows // B)
        offs = (off, off + rows * cols, off + 2 * rows * cols, off + (2 * rows + bands) * cols)
        off += (2 * rows + 2 * bands) * cols
        modes.append((rows, cols, bands, offs))
    clip = n_cells + 3
    return modes, off, (jnp.int8 if clip <= 127 else jnp.int16), clip


def fine_tables(occupancy, n_cells: int) -> jnp.ndarray:
    """Run-length tables of a grid for `_fine_ray_cells`, one flat array (`_fine_layout`).

    For the grid padded by one occupied border cell, along its rows (mode 0) and its columns
    (mode 1): ``fwd[p, i]`` = free cells from cell i on, towards increasing i, before the next
    occupied one in row p (0: cell i is occupied); ``bwd`` the same towards decreasing i,
    stored mirrored (``bwd[p, cols-1-i]``) so that both are read alike; and per band of
    B rows (`_band`: `FINE_BAND`, more on a long range) their minimum over the band's rows.
    Distances are clipped at ``n_cells + 3``: a clipped distance puts the cell beyond the
    range. Built once per map (jit-able) and passed as ``scan(..., tables=)``:
    ``2 (2 + 2 / B)`` entries per cell of the padded grid, int8 up to 124 cells of range,
    int16 beyond.
    """
    occ = jnp.pad(jnp.asarray(occupancy, bool), 1, constant_values=True)
    modes, _, dtype, clip = _fine_layout(occupancy.shape[-2:], n_cells)
    parts = []
    for (rows, cols, bands, _), grid in zip(modes, (occ, occ.T)):
        idx = jnp.arange(cols, dtype=jnp.int32)
        big = jnp.int32(cols + clip + 1)
        fwd = jnp.minimum(jax.lax.cummin(jnp.where(grid, idx, big), axis=1, reverse=True)
                          - idx, clip)
        rev = grid[:, ::-1]
        bwd = jnp.minimum(jax.lax.cummin(jnp.where(rev, idx, big), axis=1, reverse=True)
                          - idx, clip)
        B = _band(n_cells)
        padr = bands * B - rows              # rows past the padding, never reached first
        band = lambda d: jnp.pad(d, ((0, padr), (0, 0)), constant_values=0).reshape(  # noqa
            bands, B, cols).min(1)
        parts += [fwd, bwd, band(fwd), band(bwd)]
    return jnp.concatenate([p.reshape(-1).astype(dtype) for p in parts])


def map_tables(worlds, params):
    """The scanner's `fine_tables` that a rollout builds once per map, before its time loop,
    and passes to every `scan` of it; None where the scanner would not use them
    (``params.scan_tables`` False, or a range under `FINE_MIN_CELLS` cells, as on the paper's
    0.5 m maps: their program is unchanged). Static decision on `params` bound to the map's
    resolution. A grid of rank 2 (one world, or one grid shared by a batch,
    `World.share_grid`) gives ``[S]``, a batch of grids ``[B, S]`` (`tables_axis`)."""
    L = params.scan_cells
    if not params.scan_tables or L < FINE_MIN_CELLS:
        return None
    occ = worlds.occupancy
    if occ.ndim == 2:
        return fine_tables(occ, L)
    return jax.vmap(lambda o: fine_tables(o, L))(occ)


def tables_axis(tables):
    """``vmap`` in_axes of `map_tables`' result over a batch: 0 per world, None for one
    shared grid's (or none)."""
    return None if tables is None or tables.ndim == 1 else 0


def _take(flat, idx):
    """``flat[idx]`` for indices >= 0, clamped at the end (no negative-index wrapping)."""
    return jax.lax.gather(flat, idx[..., None], jax.lax.GatherDimensionNumbers(
        offset_dims=(), collapsed_slice_dims=(0,), start_index_map=(0,)), (1,),
        mode=jax.lax.GatherScatterMode.CLIP)


def _segment(tables, a0m, A, A_next, off):
    """One row (band) segment of the beams: the part between the minor-axis lines where its
    mirrored major coordinate is `A` and `A_next` (from the start `a0m` on), looked up in the
    run-length row that starts at flat offset `off`. Returns ``(may, a_hit)``: whether the
    segment holds an occupied cell, and the major coordinate where the beam first meets one.
    Rows and cells past the padded border are not clipped: the beam meets the border first."""
    S = jnp.maximum(a0m, A)
    i_lo = jnp.ceil(S) - 1.0                 # closed cells: both cells at an integer S
    n = jnp.floor(A_next) - i_lo             # cells of the run after the first
    d = _take(tables, off + i_lo.astype(jnp.int32)).astype(jnp.float32)
    may = (S <= A_next) & (d <= n)
    return may, jnp.maximum(S, i_lo + d)


def _fine_ray_cells(tables, shape, u0, v0, c, s, n_cells):
    """`_grid_ray_cells` for long ranges: distance in cells to the first occupied (closed)
    cell along each beam (exact up to ``n_cells``; beyond, anything larger or +inf).

    A beam mostly along x (``|c| >= |s|``) is cut by the horizontal grid lines into row
    segments, each a run of consecutive cells of one row (closed: the cells at both ends, and
    both rows on a line); the row's run-length table (`fine_tables`) says in one lookup
    whether the run holds an occupied cell, and which is first. A beam mostly along y does
    the same on columns, and a beam going to -x (-y) reads the mirrored tables in mirrored
    coordinates. The bands of B rows (`_band`) are tested first on the band tables (a
    superset of the beam's cells in the band); only the first two bands that may hold a hit
    are tested row by row. The few beams left without a hit with more candidate bands are
    finished exactly by `_fine_fallback`. A beam along a grid line (minor component 0) is one
    run, in one row or the two rows beside the line.
    """
    modes, _, _, _ = _fine_layout(shape, n_cells)
    (r0, c0, _, o0), (_, c1, _, o1) = modes
    B = _band(n_cells)
    colmode = jnp.abs(s) > jnp.abs(c)
    sel = lambda m1, m0: jnp.where(colmode, m1, m0)  # noqa: E731
    a0 = sel(v0, u0) + 1.0                   # +1: padded cell units
    b0 = sel(u0, v0) + 1.0
    da, db = sel(s, c), sel(c, s)
    posa = da > 0
    cols = sel(c1, c0)
    fine = jnp.where(posa, sel(o1[0], o0[0]), sel(o1[1], o0[1]))
    band = jnp.where(posa, sel(o1[2], o0[2]), sel(o1[3], o0[3]))
    a0m = jnp.where(posa, a0, cols.astype(jnp.float32) - a0)   # increasing along the beam
    adir = jnp.abs(da)
    flat = db == 0
    ratio = adir / jnp.where(flat, 1.0, jnp.abs(db))           # major per minor cell
    sb = jnp.where(db < 0, -1, 1).astype(jnp.int32)
    j0 = jnp.where(db < 0, jnp.floor(b0), jnp.ceil(b0) - 1.0).astype(jnp.int32)
    J0 = j0 // B
    # band k of the beam: J0 + k sb, entered at its line (J0 + k) B (sb > 0) / (J0 + 1 - k) B
    line0 = ((J0 + jnp.where(db < 0, 1, 0)) * B).astype(jnp.float32)
    AB0 = jnp.where(flat, -_BIG, a0m + (line0 - b0) * sb.astype(jnp.float32) * ratio)
    dAB = jnp.where(flat, 0.0, B * ratio)
    dA = jnp.where(flat, 0.0, ratio)
    boff0 = band + J0 * cols                 # band k's row: boff0 + k dboff
    dboff = sb * cols
    roff0 = fine + (J0 * B + jnp.where(sb < 0, B - 1, 0)) * cols   # its first row in order
    # a beam along a line: the whole run in row j0, and in row j0 + 1 when b0 is on its line
    flat_off = (jnp.where(flat, fine + j0 * cols, -1),
                jnp.where(flat & (b0 == (j0 + 1).astype(jnp.float32)), fine + (j0 + 1) * cols,
                          -1))
    flat_off0, flat_off1 = flat_off

    # phase 1: the bands along the beam, and the first two that may hold a hit
    nb = _n_bands(n_cells, B)
    assert nb <= 31                          # the band bitmask is an int32 (`_band`)
    mask = jnp.zeros(c.shape, jnp.int32)                # bit k: band k may hold a hit
    for k in range(nb):
        A = AB0 + k * dAB
        may, _ = _segment(tables, a0m, A, A + dAB, boff0 + k * dboff)
        mask = mask | (may.astype(jnp.int32) << k)
    mask, = materialise(mask)

    def lowest(m):                           # index of the lowest set bit, -1 for none
        return jnp.where(m == 0, -1, 31 - jax.lax.clz(m & -m))
    cand1 = lowest(mask)
    rest = mask & (mask - 1)
    cand2 = lowest(rest)
    more = (rest & (rest - 1)) != 0          # a third candidate band

    # phase 2: the rows of those two bands, in the beam's order
    def band_rows(k, best):
        A = AB0 + k.astype(jnp.float32) * dAB
        off = roff0 + k * B * dboff
        for q in range(B):
            may, ah = _segment(tables, a0m, A + q * dA, A + (q + 1) * dA, off + q * dboff)
            best = jnp.minimum(best, jnp.where(may & (k >= 0), ah, jnp.inf))
        return best
    best = band_rows(cand2, band_rows(cand1, jnp.full(c.shape, jnp.inf, jnp.float32)))
    for off in (flat_off0, flat_off1):
        may, ah = _segment(tables, a0m, a0m, jnp.full_like(a0m, _BIG), jnp.maximum(off, 0))
        best = jnp.minimum(best, jnp.where(may & (off >= 0), ah, jnp.inf))
    best, = materialise(best)
    left = jnp.isinf(best) & more
    best = _fine_fallback(tables, (a0m, AB0, dAB, dA, roff0, dboff), best, left, mask, B)
    # the start point itself, once per scan: every closed cell containing it (up to four;
    # a fwd distance 0 is an occupied cell). The segments see it too, but a segment that
    # starts exactly there is cut from the line crossings' rounding.
    cu = (jnp.floor(u0) + 1.0, jnp.ceil(u0))          # padded column indices
    cv = (jnp.floor(v0) + 1.0, jnp.ceil(v0))
    inside = jnp.zeros((), bool)
    for iu in cu:
        for iv in cv:
            cell = (jnp.clip(iv, 0, r0 - 1) * c0 + jnp.clip(iu, 0, c0 - 1)).astype(jnp.int32)
            inside = inside | (_take(tables, o0[0] + cell) == 0)
    t = _snap_to_crossings(tables, modes, u0, v0, c, s, (best - a0m) / adir, n_cells + 1)
    return jnp.where(inside, 0.0, t)


def _snap_to_crossings(tables, modes, u0, v0, c, s, t_fine, n_cross):
    """The range of `_grid_ray_cells` from the fine path's `t_fine` (cells): the same
    grid crossing, computed as the crossing scanner computes it (`_axis_crossings`), so
    that the ranges are bit-identical to the crossings' and a rollout's trajectory does not
    depend on which scanner ran. Per axis, the crossing nearest `t_fine` (they are at least
    a cell apart; `t_fine` is within rounding of the true one) is tested as the crossing
    scanner tests it: its far-side cell, or on a line both cells beside it, which is one
    lookup of a run-length table (the cell before it or it is occupied: at most 1 free cell
    from the one before on). The earlier of the occupied ones is the range; `t_fine` where
    neither is (beyond the range, or a beam that a rounding of the pose would move)."""
    (_, c0, _, o0), (_, c1, _, o1) = modes
    hp, wp = c1, c0                          # the padded grid's rows and columns
    t_best = jnp.full(c.shape, jnp.inf, jnp.float32)
    for a0, b0, da, db, along_x in ((u0, v0, c, s, True), (v0, u0, s, c, False)):
        geo = _axis_crossings(a0, b0, da, db)
        k = jnp.round((t_fine - geo[0]) / geo[1])
        ok = jnp.isfinite(k) & (k >= 0) & (k < n_cross) & (da != 0)
        k = jnp.where(ok, k, 0.0)
        ca, cb, on_line = _crossing_cells(geo, k)
        ix, iy = (ca, cb) if along_x else (cb, ca)
        ix = jnp.clip(ix + 1, 0, wp - 1)      # +1: padding; clipped cells are border
        iy = jnp.clip(iy + 1, 0, hp - 1)
        on = on_line.astype(jnp.int32)
        if along_x:                          # on a row line: the cell below too (column run)
            idx = o1[0] + ix * c1 + jnp.maximum(iy - on, 0)
        else:                                # on a column line: the cell to its left too
            idx = o0[0] + iy * c0 + jnp.maximum(ix - on, 0)
        occ = ok & (_take(tables, idx).astype(jnp.int32) <= on)
        t_best = jnp.minimum(t_best, jnp.where(occ, _crossing_t(geo, k), jnp.inf))
    return jnp.where(jnp.isfinite(t_best), t_best, t_fine)


def _fine_fallback(tables, geo, best, left, mask, B):
    """Exact finish of the beams in `left`: the rows of their further candidate bands (the
    set bits of `mask` after the lowest two), band by band until one holds the hit, in
    passes over `FINE_FALLBACK` beams of a scan at a time (gathered), while any is left."""
    n = best.shape[0]
    F = min(FINE_FALLBACK, n)

    def one_pass(carry):
        best, left = carry
        idx = jnp.nonzero(left, size=F, fill_value=n)[0]
        ii = jnp.minimum(idx, n - 1)
        a0m, AB0, dAB, dA, roff0, dboff = (g[ii] for g in geo)
        m = mask[ii]
        m = m & (m - 1)
        m = jnp.where(idx < n, m & (m - 1), 0)          # the bands after the first two

        def band(carry):
            got, m = carry
            k = 31 - jax.lax.clz(m & -m)
            A = AB0 + k.astype(jnp.float32) * dAB
            off = roff0 + k * B * dboff
            for q in range(B):
                may, ah = _segment(tables, a0m, A + q * dA, A + (q + 1) * dA, off + q * dboff)
                got = jnp.minimum(got, jnp.where(may & (m != 0), ah, jnp.inf))
            return got, jnp.where(jnp.isinf(got), m & (m - 1), 0)
        got, _ = jax.lax.while_loop(lambda c: jnp.any(c[1] != 0), band,
                                    (jnp.full((F,), jnp.inf, jnp.float32), m))
        best = best.at[idx].set(got, mode="drop")       # the fill index n is dropped
        left = left.at[idx].set(False, mode="drop")
        return best, left

    best, _ = jax.lax.while_loop(lambda cl: jnp.any(cl[1]), one_pass, (best, left))
    return best


def _dynamic_ray(world, x, y, c, s, t):
    """Distance (m) along each beam to the nearest present dynamic obstacle, and its slot:
    ``([N], [N] int32, -1 for none)``. Unrolled over the D slots (see `_grid_ray_cells`)."""
    centers = world.dyn_centers(t)                       # [D, 2]
    present = world.dyn_present(t)                       # [D]
    inv_c = 1.0 / jnp.where(c == 0, 1.0, c)
    inv_s = 1.0 / jnp.where(s == 0, 1.0, s)
    best = jnp.full(c.shape, jnp.inf, jnp.float32)
    best_k = jnp.full(c.shape, -1, jnp.int32)

    def slab(p, d, inv, h):
        """Closed slab |p + t d| <= h: parameter interval (lo, hi)."""
        t1 = (-h - p) * inv
        t2 = (h - p) * inv
        inside = jnp.abs(p) <= h
        lo = jnp.where(d == 0, jnp.where(inside, -jnp.inf, jnp.inf), jnp.minimum(t1, t2))
        hi = jnp.where(d == 0, jnp.where(inside, jnp.inf, -jnp.inf), jnp.maximum(t1, t2))
        return lo, hi

    for k in range(world.dyn_mask.shape[-1]):
        px = x - centers[k, 0]                           # ray origin relative to the centre
        py = y - centers[k, 1]
        hx, hy = world.dyn_size[k, 0], world.dyn_size[k, 1]
        # disc, radius hx: |p + t d|^2 = a^2 with d a unit vector
        bq = c * px + s * py
        cq = px * px + py * py - hx * hx
        disc = bq * bq - cq
        t_disc = -bq - jnp.sqrt(jnp.maximum(disc, 0.0))
        t_disc = jnp.where(cq <= 0, 0.0, jnp.where((disc >= 0) & (t_disc >= 0), t_disc, jnp.inf))
        # axis-aligned box with half-extents (hx, hy): slab method
        lo_x, hi_x = slab(px, c, inv_c, hx)
        lo_y, hi_y = slab(py, s, inv_s, hy)
        lo = jnp.maximum(jnp.maximum(lo_x, lo_y), 0.0)
        t_box = jnp.where(jnp.minimum(hi_x, hi_y) >= lo, lo, jnp.inf)
        tk = jnp.where(world.dyn_kind[k] == BOX, t_box, t_disc)
        tk = jnp.where(present[k], tk, jnp.inf)
        closer = tk < best
        best = jnp.where(closer, tk, best)
        best_k = jnp.where(closer, k, best_k)
    return best, best_k


def scan(world, pose, t, params, key=None, tables=None) -> Scan:
    """Scan of one unbatched world (SPEC §2): the exact first hit of every beam.

    Args:
      world: one unbatched `World` (static cells and the dynamic obstacles present at `t`).
      pose: float ``[3]``, the scanner's (x, y, theta).
      t: float ``[]``, time (s), for the dynamic obstacles.
      params: `Params` (``n_beams``, beam angles, range); bound to the world's resolution
        first (`bind_params`).
      key: optional PRNG key ``[2]``: adds Gaussian range noise (``noise_std``) to returns and
        drops beams (NaN) with probability ``dropout``; hit ids stay the ground truth.
      tables: optional `fine_tables` of the world's grid for the params' ``scan_cells``,
        built once per map. On a fine map (``scan_cells >= FINE_MIN_CELLS``) the scanner
        then runs `_fine_ray_cells` (the same ranges, faster); without them, or on coarser
        maps, it tests every crossing (building the tables inside every scan would cost more
        than they save on a batch of per-robot grids).
    Returns:
      `Scan` with ``ranges`` float32 ``[n_beams]`` (+inf: nothing within range) and ``hit``
      int32 ``[n_beams]`` (-1 nothing, 0 static cell, k+1 dynamic obstacle k).

    Pure, jitted (static Params fields recompile, numeric ones do not) and vmap-able.
    """
    return _scan(world, pose, t, bind_params(world, params), key, tables)


@jax.jit
def _scan(world, pose, t, params, key=None, tables=None) -> Scan:
    pose = jnp.asarray(pose, jnp.float32)
    x, y, th = pose[0], pose[1], pose[2]
    c, s = beam_directions(pose, params)        # rotation of constant beam directions
    r = jnp.asarray(world.resolution, jnp.float32)
    u0 = (x - world.origin[0]) / r + 0.5
    v0 = (y - world.origin[1]) / r + 0.5
    L = params.scan_cells
    if tables is not None and L >= FINE_MIN_CELLS:   # static: skip a fine map's free rows
        t_static = _fine_ray_cells(tables, world.occupancy.shape, u0, v0, c, s, L) * r
    else:
        t_static = _grid_ray_cells(grid_tables(world.occupancy), u0, v0, c, s, L + 1) * r
    t_dmin, k_dyn = _dynamic_ray(world, x, y, c, s, t)                            # [N]
    static_first = t_static <= t_dmin
    rng = jnp.where(static_first, t_static, t_dmin)
    hit = jnp.where(static_first, 0, k_dyn + 1).astype(jnp.int32)
    within = rng <= params.range_m
    ranges = jnp.where(within, rng, jnp.inf).astype(jnp.float32)
    hit = jnp.where(within, hit, -1)
    if key is not None:
        def corrupt(rg):
            k_noise, k_drop = jax.random.split(key)
            noise = params.noise_std * jax.random.normal(k_noise, rg.shape)
            noisy = jnp.maximum(rg + noise, 1e-6)
            rg = jnp.where(jnp.isfinite(rg), noisy, rg)
            drop = jax.random.uniform(k_drop, rg.shape) < params.dropout
            return jnp.where(drop, jnp.nan, rg)
        # drawing 2 x n_beams random numbers dominates a clean scan: skip it when both are 0
        # (a real branch as long as the parameters are not batched)
        noisy = (params.noise_std > 0) | (params.dropout > 0)
        ranges = jax.lax.cond(noisy, corrupt, lambda rg: rg, ranges)
    return Scan(ranges=ranges, hit=hit)


def scan_batch(worlds, poses, t, params, keys=None, tables=None) -> Scan:
    """`scan` over a leading batch axis of worlds, poses ``[B, 3]`` and times ``[B]``.
    `tables`: `fine_tables` per world ``[B, S]``, or ``[S]`` of a grid the batch shares."""
    return _scan_batch(worlds, poses, t, bind_params(worlds, params), keys, tables)


@jax.jit
def _scan_batch(worlds, poses, t, params, keys=None, tables=None) -> Scan:
    t = jnp.broadcast_to(jnp.asarray(t, jnp.float32), poses.shape[:1])
    tax = None if tables is None or tables.ndim == 1 else 0
    if keys is None:
        return jax.vmap(lambda w, p, tt, tb: _scan(w, p, tt, params, None, tb),
                        in_axes=(World.batch_axes(worlds), 0, 0, tax))(worlds, poses, t, tables)
    return jax.vmap(lambda w, p, tt, k, tb: _scan(w, p, tt, params, k, tb),
                    in_axes=(World.batch_axes(worlds), 0, 0, 0, tax))(worlds, poses, t, keys,
                                                                       tables)


# the un-jitted bodies (without the binding), for callers that jit a scan themselves
scan.__wrapped__ = _scan.__wrapped__
scan_batch.__wrapped__ = _scan_batch.__wrapped__
