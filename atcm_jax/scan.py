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
"""
from __future__ import annotations

import chex
import jax
import jax.numpy as jnp
import numpy as np

from .geometry import DIR_EPS, beam_directions
from .world import BOX

__all__ = ["Scan", "scan", "scan_batch", "grid_tables", "DIR_EPS", "bind_params"]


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
        pos = da > 0
        first = jnp.where(pos, jnp.floor(a0) + 1.0, jnp.ceil(a0) - 1.0)
        step = jnp.where(pos, 1.0, -1.0)
        inv = 1.0 / jnp.where(da == 0, 1.0, da)
        t0 = (first - a0) * inv                       # parameter of the first crossing
        dt = step * inv                               # = 1 / |da|
        cell0 = jnp.where(pos, first, first - 1.0)    # far-side cell index along a
        b_first = b0 + t0 * db
        db_step = dt * db
        layer_off = (1 if along_x else 2) * plane     # OR-table when exactly on a b-line
        def crossing(k, best):
            b = b_first + k * db_step
            fb = jnp.floor(b)
            ca = (cell0 + k * step).astype(jnp.int32)
            cb = jnp.where(jnp.isfinite(fb), fb, 0.0).astype(jnp.int32)
            off = jnp.where(b == fb, layer_off, 0)
            occ = lookup(off, ca, cb) if along_x else lookup(off, cb, ca)
            return jnp.minimum(best, jnp.where(occ, t0 + k * dt, jnp.inf))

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


def scan(world, pose, t, params, key=None) -> Scan:
    """Scan of one unbatched world (SPEC §2): the exact first hit of every beam.

    Args:
      world: one unbatched `World` (static cells and the dynamic obstacles present at `t`).
      pose: float ``[3]``, the scanner's (x, y, theta).
      t: float ``[]``, time (s), for the dynamic obstacles.
      params: `Params` (``n_beams``, beam angles, range); bound to the world's resolution
        first (`bind_params`).
      key: optional PRNG key ``[2]``: adds Gaussian range noise (``noise_std``) to returns and
        drops beams (NaN) with probability ``dropout``; hit ids stay the ground truth.
    Returns:
      `Scan` with ``ranges`` float32 ``[n_beams]`` (+inf: nothing within range) and ``hit``
      int32 ``[n_beams]`` (-1 nothing, 0 static cell, k+1 dynamic obstacle k).

    Pure, jitted (static Params fields recompile, numeric ones do not) and vmap-able.
    """
    return _scan(world, pose, t, bind_params(world, params), key)


@jax.jit
def _scan(world, pose, t, params, key=None) -> Scan:
    pose = jnp.asarray(pose, jnp.float32)
    x, y, th = pose[0], pose[1], pose[2]
    c, s = beam_directions(pose, params)        # rotation of constant beam directions
    r = jnp.asarray(world.resolution, jnp.float32)
    u0 = (x - world.origin[0]) / r + 0.5
    v0 = (y - world.origin[1]) / r + 0.5
    L = params.scan_cells
    t_static = _grid_ray_cells(grid_tables(world.occupancy), u0, v0, c, s, L + 1) * r   # [N]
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


def scan_batch(worlds, poses, t, params, keys=None) -> Scan:
    """`scan` over a leading batch axis of worlds, poses ``[B, 3]`` and times ``[B]``."""
    return _scan_batch(worlds, poses, t, bind_params(worlds, params), keys)


@jax.jit
def _scan_batch(worlds, poses, t, params, keys=None) -> Scan:
    t = jnp.broadcast_to(jnp.asarray(t, jnp.float32), poses.shape[:1])
    if keys is None:
        return jax.vmap(lambda w, p, tt: _scan(w, p, tt, params))(worlds, poses, t)
    return jax.vmap(lambda w, p, tt, k: _scan(w, p, tt, params, k))(worlds, poses, t, keys)


# the un-jitted bodies (without the binding), for callers that jit a scan themselves
scan.__wrapped__ = _scan.__wrapped__
scan_batch.__wrapped__ = _scan_batch.__wrapped__
