"""Adaptive-threshold clustering of one scan and the cluster descriptors (SPEC §3, Eqs. 3–9).

Everything is fixed-size and masked (``N = n_beams`` points, ``K = max_clusters`` clusters), pure
and jit/vmap-able; shapes below are for one scan (``vmap`` adds leading axes).

Clustering uses break flags and prefix scans instead of a sequential walk: a beam starts a
cluster when it is valid and the previous beam is invalid or too far away (Eq. 3); prefix
max / min scans give each beam the first and last beam of its run, a prefix sum numbers the
kept runs, and segment reductions over the K slots give the descriptors (O(N) work, no N x K
one-hot, which XLA:CPU runs several times slower). Clusters smaller than ``min_points`` are
dropped; of the survivors the ``K`` largest (most points; ties: first in beam order) get
slots, numbered in beam order; the others are counted in ``overflow`` and their beams get
cluster id -1 (never merged into a kept cluster). Keeping the largest rather than the first K
matters: with the paper's lambda an obliquely seen wall breaks into single points, and a
first-K rule would drop whole obstacles on the left of the scan in favour of those.

Point cells (Eq. 2): a hit point lies exactly on the face of the cell it hit, where
``floor(x / r + 1/2)`` is decided by rounding noise. We evaluate Eq. 2 at ``rho + CELL_NUDGE * r``
along the beam, i.e. on the far side of the face: the cell of a point is the cell of what was
hit (what a grid map must mark), and float32 / float64 computations agree.

The coincidence (Eqs. 8–9) does not compare point pairs (``N x N``). The comparison scan is kept
as a bit raster of its point cells over the window around the robot's cell at its time (``R``
rows of ``R`` bits, ``R = 2 (rw + 1) + 1``; every point cell of a scan lies in that square).

Grid: the cells here (point cells, S_k, templates, the raster) are those of the grid passed as
`resolution`; the step passes the reference grid ``params.ref_cell`` (the paper's 0.5 m grid,
origin at the map's origin), so that Eqs. 7-11 and their thresholds mean the same at any map
resolution, and ``rw`` above is ``params.ref_rw``, the window radius in reference cells.
A current point's ``tau`` is the best template overlap ``(3 - |dx|)(3 - |dy|)`` over the
occupied raster cells at offsets ``|dx|, |dy| <= 2`` that also lie in its cluster's area
``S_k`` (offsets farther apart overlap nowhere): the 5 x 5 neighbourhood of every window cell
is packed into a 25-bit code once per scan, then one look-up, a mask for S_k and six bit tests
per point give tau exactly.
"""
from __future__ import annotations

import chex
import jax
import jax.numpy as jnp

from .circlefit import circle_centers
from .geometry import beam_angles, beam_directions, beam_to_world, world_to_cell

__all__ = ["Clusters", "cluster_scan", "coincidence", "coincidence_observed", "observable",
           "in_view", "coincidence_tau", "raster_size", "uses_bit_raster", "CELL_NUDGE"]

#: Eq. 2 is evaluated this many cells beyond the hit point along the beam (see module doc).
CELL_NUDGE = 1e-2


def raster_size(params) -> int:
    """R = 2 (rw + 1) + 1, rw = ``params.ref_rw`` (window radius in reference cells): side of
    the square of cells around the robot's cell that holds every point cell of a scan
    (|ix - ix_R| <= rw + 1 for rho < window_radius <= rw r)."""
    return 2 * (params.ref_rw + 1) + 1


def uses_bit_raster(params) -> bool:
    """Rows fit one uint32 with two guard bits either side (rw <= 12): fast bit path. Larger
    windows use a dense bool raster ``[R, R]`` (same results, more look-ups)."""
    return raster_size(params) + 4 <= 32


@chex.dataclass(frozen=True)
class Clusters:
    """The clusters of one scan (SPEC §3, Eq. 4/5 without xi and V, which need a comparison).

    Per beam (N):
      valid:        bool ``[N]``, finite ``rho < window_radius`` (SPEC §3).
      beam_cluster: int32 ``[N]``, slot 0..K-1 of the beam's cluster; -1 invalid, dropped
                    (``< min_points``) or overflowed beams.
      points:       float32 ``[N, 2]``, world position of each point (Eq. 1; 0 if invalid).
      point_cell:   int32 ``[N, 2]``, ``(ix, iy)`` of each point (Eq. 2, see module doc);
                    0 for invalid beams.
    Per cluster slot (K):
      mask:     bool ``[K]``, slot used.
      center:   float32 ``[K, 2]``, Z_k (Eq. 6: polar means, then Eq. 1), world metres.
      bbox:     int32 ``[K, 4]``, S_k as ``(ix_min, ix_max, iy_min, iy_max)``, inclusive (Eq. 7).
      n_points: int32 ``[K]``.
      radius:   float32 ``[K]``, largest distance of a point from Z_k, at least r/2 (SPEC §6).
    Per scan:
      pose:       float32 ``[3]``, robot pose when scanned.
      resolution: float32 ``[]``, r of the grid the cells refer to.
      overflow:   int32 ``[]``, clusters (after the ``min_points`` filter) beyond K.
      anchor:     int32 ``[2]``, cell of the robot; raster cell (c, q) is cell
                  ``anchor - (rw + 1) + (c, q)``.
      raster:     the scan's point cells (all valid points, clustered or not), bit-packed:
                  uint32 ``[R]``, bit c of row q (if `uses_bit_raster`), else bool ``[R, R]``
                  indexed ``[q, c]``.
    Issue 17:
      fit_center: float32 ``[K, 2]``, the centre Eq. 13 measures motion between: Z_k, or with
                  ``Params.center_fit = 'circle'`` the circle fit (`circlefit`) where usable.
                  None (a hand-built `Clusters`) means Z_k.
    """

    valid: chex.Array
    beam_cluster: chex.Array
    points: chex.Array
    point_cell: chex.Array
    mask: chex.Array
    center: chex.Array
    bbox: chex.Array
    n_points: chex.Array
    radius: chex.Array
    pose: chex.Array
    resolution: chex.Array
    overflow: chex.Array
    anchor: chex.Array
    raster: chex.Array
    fit_center: chex.Array = None


def _breaks(rho, valid, params):
    """Eq. 3: True where beam i starts a new cluster. ``rho, valid: [N]`` -> bool ``[N]``."""
    dphi = jnp.deg2rad(jnp.asarray(params.beam_step_deg, jnp.float32))
    theta = params.lam * rho * jnp.sin(dphi) + params.theta0           # Eq. 3: Theta_i
    prev = jnp.concatenate([rho[:1], rho[:-1]])
    # ||p_i - p_{i-1}||^2 by the law of cosines in a cancellation-free form (the Cartesian
    # difference of two ~4 m vectors loses 5 digits in float32)
    gap2 = (rho - prev) ** 2 + 4.0 * rho * prev * jnp.sin(dphi / 2) ** 2
    prev_valid = jnp.concatenate([jnp.zeros((1,), bool), valid[:-1]])
    far = gap2 > theta * theta                     # ||p_i - p_{i-1}|| > Theta_i (Theta_i >= 0)
    return valid & (~prev_valid | far)


def _largest_k(sizes, K, N):
    """bool ``[N]``: the K largest positive `sizes` (ties: lowest index), all if fewer.

    The K-th largest size s* comes from a bisection on ``count(sizes >= s)`` (log2(N / K)
    vectorised passes, no sort); then every run larger than s* and the first ones equal to it.
    """
    def count_ge(s):
        return jnp.sum((sizes >= s).astype(jnp.int32))

    # runs are disjoint, so K runs of s points need K s <= N: s* <= N // K
    lo, hi = jnp.int32(1), jnp.int32(N // K + 1)     # count_ge(lo) >= K > count_ge(hi)
    for _ in range(max(1, (N // K).bit_length())):
        mid = (lo + hi) // 2
        ok = count_ge(mid) >= K
        lo, hi = jnp.where(ok, mid, lo), jnp.where(ok, hi, mid)
    need = K - count_ge(lo + 1)
    eq = sizes == lo
    take = (sizes > lo) | (eq & (jnp.cumsum(eq.astype(jnp.int32)) <= need))
    return jnp.where(count_ge(1) <= K, sizes > 0, take)


def _directions(pose, params):
    """World unit vectors of the beams, ``[N, 2]``: (cos, sin)(theta_R + alpha_i), the
    scanner's rotation of the constant beam table (`beam_directions`; the table's trig is not
    recomputed per robot under vmap)."""
    c, s = beam_directions(pose, params)
    return jnp.stack([c, s], -1)


def _cells(pose, rho, dirs, origin, resolution):
    """Eq. 2 of each point, evaluated just beyond it along the beam: int32 ``[N, 2]``."""
    xy = pose[None, :2] + (rho + CELL_NUDGE * resolution)[:, None] * dirs     # Eq. 1
    return world_to_cell(xy, origin, resolution)


def _bit_raster(rel, valid, R):
    """uint32 ``[R]``: bit c of row q set iff some valid point has relative cell (c, q)."""
    grid = _dense_raster(rel, valid, R).astype(jnp.uint32)             # [R, R], one scatter
    return jnp.sum(jnp.left_shift(grid, jnp.arange(R, dtype=jnp.uint32)[None, :]), axis=1,
                   dtype=jnp.uint32)


def _dense_raster(rel, valid, R):
    """bool ``[R, R]`` indexed ``[q, c]``."""
    q = jnp.where(valid, rel[:, 1], R)   # out of bounds: dropped
    c = jnp.where(valid, rel[:, 0], R)
    return jnp.zeros((R, R), bool).at[q, c].set(True, mode="drop")


def cluster_scan(ranges, pose, origin, resolution, params) -> Clusters:
    """Cluster one scan with the adaptive threshold (SPEC §3, Eqs. 3-9 less xi).

    Args:
      ranges: float ``[N]``, N = ``n_beams`` (+inf / NaN allowed: invalid beams end a cluster).
      pose: float ``[3]``, the robot pose when scanned.
      origin: float ``[2]``, world position of cell (0, 0)'s centre.
      resolution: float ``[]``, m per cell of the grid the cells are counted on, the
        reference grid ``params.ref_cell`` (module doc).
      params: `Params` (``lam``, ``theta0``, ``max_clusters`` K, ``min_points``, window).
    Returns:
      `Clusters`: per beam ``[N]``, per cluster slot ``[K]`` (masked), overflow counted.
    """
    N, K = params.n_beams, params.max_clusters
    M = params.ref_rw + 1
    R = raster_size(params)
    pose = jnp.asarray(pose, jnp.float32)
    origin = jnp.asarray(origin, jnp.float32)
    r = jnp.asarray(resolution, jnp.float32)
    rho_in = jnp.asarray(ranges, jnp.float32)
    alpha = beam_angles(params)

    valid = jnp.isfinite(rho_in) & (rho_in < params.window_radius)   # SPEC §3: inside window
    rho = jnp.where(valid, rho_in, 0.0)                                # keep NaN out of sums

    # -- runs: break flags -> prefix scans -> slots -------------------------------------
    start = _breaks(rho, valid, params)
    idx = jnp.arange(N, dtype=jnp.int32)
    nxt_start = jnp.concatenate([start[1:], jnp.ones((1,), bool)])
    nxt_valid = jnp.concatenate([valid[1:], jnp.zeros((1,), bool)])
    end = valid & (nxt_start | ~nxt_valid)
    scan = jax.lax.associative_scan
    first = scan(jnp.maximum, jnp.where(start, idx, -1))               # start of my run
    last = scan(jnp.minimum, jnp.where(end, idx, N), reverse=True)     # end of my run
    size = last - first + 1
    cand = start & (size >= params.min_points)                         # runs that count
    n_runs = jnp.sum(cand.astype(jnp.int32))
    kept_start = cand & _largest_k(jnp.where(cand, size, 0), K, N)
    overflow = jnp.maximum(n_runs - K, 0).astype(jnp.int32)
    keep_run = valid & kept_start[jnp.maximum(first, 0)]
    rank = scan(jnp.add, kept_start.astype(jnp.int32)) - 1             # slots in beam order
    cid = jnp.where(keep_run, rank, -1).astype(jnp.int32)

    # -- per-cluster descriptors: segment reductions (slot K collects unclustered beams) ----
    seg = jnp.where(cid >= 0, cid, K)

    def per_slot(op, v):
        return op(v, seg, num_segments=K + 1)[:K]

    sums = per_slot(jax.ops.segment_sum, jnp.stack([jnp.ones_like(rho), rho, alpha], -1))
    n_points = jnp.round(sums[:, 0]).astype(jnp.int32)
    mask = n_points > 0
    cnt = jnp.maximum(sums[:, 0], 1.0)
    rho_bar, alpha_bar = sums[:, 1] / cnt, sums[:, 2] / cnt                     # Eq. 6
    center = beam_to_world(pose, rho_bar, alpha_bar)                            # Eq. 6 -> Eq. 1
    center = jnp.where(mask[:, None], center, 0.0)

    dirs = _directions(pose, params)
    cells = _cells(pose, rho, dirs, origin, r)                                  # Eq. 2
    cells = jnp.where(valid[:, None], cells, 0)
    pts = pose[None, :2] + rho[:, None] * dirs                                  # Eq. 1
    own = center[jnp.minimum(seg, K - 1)]
    dist = jnp.sqrt((pts[:, 0] - own[:, 0]) ** 2 + (pts[:, 1] - own[:, 1]) ** 2)
    ext = per_slot(jax.ops.segment_min, jnp.concatenate([cells, -cells], -1))   # Eq. 7
    bbox = jnp.stack([ext[:, 0], -ext[:, 2], ext[:, 1], -ext[:, 3]], -1)
    bbox = jnp.where(mask[:, None], bbox, 0).astype(jnp.int32)
    radius = per_slot(jax.ops.segment_max, jnp.where(cid >= 0, dist, 0.0))
    radius = jnp.where(mask, jnp.maximum(radius, r / 2), 0.0)                   # SPEC §6

    # -- raster of this scan's point cells, for later comparisons (Eqs. 8-9) -------------
    anchor = world_to_cell(pose[:2], origin, r)
    rel = cells - (anchor - M)[None, :]
    if uses_bit_raster(params):
        raster = _bit_raster(rel, valid, R)
    else:
        raster = _dense_raster(rel, valid, R)

    if params.center_fit == "circle":
        fit_center, _ = circle_centers(pts, cid, center, mask, pose, params)
    else:
        fit_center = center

    return Clusters(valid=valid, beam_cluster=cid,
                    points=jnp.where(valid[:, None], pts, 0.0).astype(jnp.float32),
                    point_cell=cells.astype(jnp.int32),
                    mask=mask, center=center.astype(jnp.float32), bbox=bbox,
                    n_points=n_points.astype(jnp.int32), radius=radius.astype(jnp.float32),
                    pose=pose, resolution=r, overflow=overflow,
                    anchor=anchor.astype(jnp.int32), raster=raster,
                    fit_center=fit_center.astype(jnp.float32))


# ------------------------------------------------------------------------ coincidence ----
_OFFSETS = (-2, -1, 0, 1, 2)


def _weight_masks():
    """Bit 5 (dy + 2) + (dx + 2) of a 25-bit neighbourhood code is offset (dx, dy); grouped by
    the template overlap (3 - |dx|)(3 - |dy|) (Eq. 8), largest first."""
    masks = {}
    for dy in _OFFSETS:
        for dx in _OFFSETS:
            w = (3 - abs(dx)) * (3 - abs(dy))
            masks[w] = masks.get(w, 0) | 1 << (5 * (dy + 2) + dx + 2)
    return tuple(sorted(masks.items(), reverse=True))


_WEIGHT_MASKS = _weight_masks()
_REPLICATE5 = sum(1 << (5 * j) for j in range(5))         # copies a 5-bit row mask 5 times


def _span_mask(lo, hi, width):
    """uint32 with bits [width lo, width (hi + 1)) set; lo, hi clipped to 0 .. 4."""
    lo = jnp.clip(lo, 0, 5).astype(jnp.uint32) * width
    hi = (jnp.clip(hi, -1, 4) + 1).astype(jnp.uint32) * width
    one = jnp.uint32(1)
    return (jnp.left_shift(one, hi) - one) & ~(jnp.left_shift(one, lo) - one)


def _tau_bits(current, comparison, params, rel, lo_rel, hi_rel):
    """Eq. 8 tau per point from a bit raster. rel: ``[N, 2]`` point cells relative to the
    current raster frame; lo_rel/hi_rel: ``[N, 2]`` their cluster's S_k bounds, same frame."""
    R = raster_size(params)
    # Re-express the comparison raster in the current frame, padded by 2 rows / 2 bits on the
    # low side: bit (c + 2) of row (q + 2) is current cell (c, q), c, q in -2 .. R + 1.
    s = current.anchor - comparison.anchor                      # current frame -> old frame
    q_old = jnp.arange(R + 4, dtype=jnp.int32) - 2 + s[1]
    in_rows = (q_old >= 0) & (q_old < R)
    rows = jnp.where(in_rows, comparison.raster[jnp.clip(q_old, 0, R - 1)], jnp.uint32(0))
    a = 2 - s[0]                                                # shift left by a bits
    au = jnp.abs(a).astype(jnp.uint32)
    shifted = jnp.where(a >= 0, jnp.left_shift(rows, jnp.minimum(au, 31)),
                        jnp.right_shift(rows, jnp.minimum(au, 31)))
    rows = jnp.where(jnp.abs(a) >= 32, jnp.uint32(0), shifted)  # [R + 4]
    # the 5 x 5 neighbourhood of every current cell (c, q) as a 25-bit code: [R, R], built from
    # whole rows (no per-point look-ups), then one look-up per point
    cols = jnp.arange(R, dtype=jnp.uint32)
    code = jnp.zeros((R, R), jnp.uint32)
    for j in range(5):                                          # row offset dy = j - 2
        win = jnp.right_shift(rows[j:j + R, None], cols[None, :]) & jnp.uint32(31)
        code = code | jnp.left_shift(win, jnp.uint32(5 * j))
    x, y = rel[:, 0], rel[:, 1]
    nb = code.reshape(-1)[jnp.clip(y, 0, R - 1) * R + jnp.clip(x, 0, R - 1)]
    # keep only the neighbours inside S_k (Eq. 8: comparison points whose cell is in S_k(t))
    in_s = (_span_mask(lo_rel[:, 0] - x + 2, hi_rel[:, 0] - x + 2, 1) * jnp.uint32(_REPLICATE5)
            & _span_mask(lo_rel[:, 1] - y + 2, hi_rel[:, 1] - y + 2, 5))
    nb = nb & in_s
    tau = jnp.zeros(x.shape, jnp.int32)
    for w, m in reversed(_WEIGHT_MASKS):                        # largest overlap wins
        tau = jnp.where((nb & jnp.uint32(m)) != 0, w, tau)
    return tau


def _tau_dense(current, comparison, params, rel, lo_rel, hi_rel):
    """Same as `_tau_bits` from a dense bool raster ``[R, R]`` (windows with rw > 12)."""
    R = raster_size(params)
    s = current.anchor - comparison.anchor
    best = jnp.zeros(rel.shape[:1], jnp.int32)
    for dy in _OFFSETS:
        for dx in _OFFSETS:
            cx, cy = rel[:, 0] + dx, rel[:, 1] + dy
            ox, oy = cx + s[0], cy + s[1]                       # in the comparison frame
            inside = (ox >= 0) & (ox < R) & (oy >= 0) & (oy < R)
            occ = comparison.raster[jnp.clip(oy, 0, R - 1), jnp.clip(ox, 0, R - 1)] & inside
            in_s = ((cx >= lo_rel[:, 0]) & (cx <= hi_rel[:, 0])
                    & (cy >= lo_rel[:, 1]) & (cy <= hi_rel[:, 1]))             # cell in S_k
            w = (3 - abs(dx)) * (3 - abs(dy))                                   # Eq. 8 overlap
            best = jnp.maximum(best, jnp.where(occ & in_s, w, 0))
    return best


def coincidence_tau(current: Clusters, comparison, params):
    """Eq. 8: tau_i in 0..9 for every point of a kept cluster of `current` (0 elsewhere):
    int32 ``[N]``. `comparison`: the `Clusters` (or `Snapshot`) of the comparison scan, on the
    same grid (origin, resolution)."""
    K = params.max_clusters
    M = params.ref_rw + 1
    cid = current.beam_cluster
    frame = current.anchor - M
    rel = current.point_cell - frame[None, :]
    bb = current.bbox[jnp.clip(cid, 0, K - 1)]                  # [N, 4] S_k of my cluster
    lo_rel = jnp.stack([bb[:, 0], bb[:, 2]], -1) - frame[None, :]
    hi_rel = jnp.stack([bb[:, 1], bb[:, 3]], -1) - frame[None, :]
    if uses_bit_raster(params):
        tau = _tau_bits(current, comparison, params, rel, lo_rel, hi_rel)
    else:
        tau = _tau_dense(current, comparison, params, rel, lo_rel, hi_rel)
    return jnp.where(cid >= 0, tau, 0).astype(jnp.int32)


def coincidence(current: Clusters, comparison, params):
    """Eq. 9: xi_k = mean over the cluster's points of zeta_i = tau_i / 9: float32 ``[K]``
    (0 for empty slots). The sum of tau is an exact integer, so ``xi >= theta_xi`` ties are
    decided exactly."""
    K = params.max_clusters
    tau = coincidence_tau(current, comparison, params)
    seg = jnp.where(current.beam_cluster >= 0, current.beam_cluster, K)
    total = jax.ops.segment_sum(tau, seg, num_segments=K + 1)[:K]
    n = jnp.maximum(current.n_points, 1)
    xi = total.astype(jnp.float32) / (9.0 * n.astype(jnp.float32))          # Eq. 9
    return jnp.where(current.mask, xi, 0.0)


def in_view(points, pose, resolution, params):
    """bool ``[...]``: `points` ``[..., 2]`` lie within ``window_radius`` of `pose` and inside
    the field of view (the beams' angular span about its heading). Occlusion is not modelled.
    (`resolution` is unused, kept for the signature.)"""
    d0, d1 = points[..., 0] - pose[0], points[..., 1] - pose[1]
    near = d0 * d0 + d1 * d1 < params.window_radius ** 2           # no minor-axis sum
    a0 = pose[2] + jnp.deg2rad(params.fov_start_deg)
    width = jnp.deg2rad(params.beam_step_deg * (params.n_beams - 1))
    a1 = a0 + width
    c0 = jnp.cos(a0) * d1 - jnp.sin(a0) * d0 >= 0                  # counter-clockwise of a0
    c1 = d0 * jnp.sin(a1) - d1 * jnp.cos(a1) >= 0                  # clockwise of a1
    in_fov = jnp.where(width <= jnp.pi, c0 & c1, c0 | c1)
    return near & in_fov


def observable(current: Clusters, comparison, params):
    """Which points of `current` the comparison scan could have seen at all: bool ``[N]``:
    within its window (``rw r`` of its pose) and inside its field of view (`in_view`)."""
    return current.valid & in_view(current.points, comparison.pose, current.resolution, params)


def coincidence_observed(current: Clusters, comparison, params):
    """Eq. 9 over the points the comparison scan could have seen (`observable`): returns
    ``(xi [K], n_observed [K] int32)``. A point outside the comparison scan's window or field of
    view carries no evidence either way, so it does not vote (gap filled here: without it, every
    cluster of newly seen static structure has xi = 0 and falls to the 'dynamic' leaf)."""
    K = params.max_clusters
    tau = coincidence_tau(current, comparison, params)
    obs = observable(current, comparison, params) & (current.beam_cluster >= 0)
    seg = jnp.where(obs, current.beam_cluster, K)
    both = jax.ops.segment_sum(jnp.stack([tau, jnp.ones_like(tau)], -1), seg,
                               num_segments=K + 1)[:K]
    total, n_obs = both[:, 0], both[:, 1]
    xi = total.astype(jnp.float32) / (9.0 * jnp.maximum(n_obs, 1).astype(jnp.float32))
    return jnp.where(current.mask, xi, 0.0), jnp.where(current.mask, n_obs, 0).astype(jnp.int32)
