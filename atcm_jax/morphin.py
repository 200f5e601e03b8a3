"""Morphin arcs and their evaluation, Eq. 16 (SPEC §7, paper §4).

Arcs. The centre line runs from the robot to the centre of the threatening obstacle, unit
direction ``e0`` at angle ``phi0`` (the robot's heading if the two coincide). Arc ``j = -m..m``
has curvature ``kappa_j = kappa_max j / m``, ``kappa_max = kappa_max_factor / rho``, starts at
the robot tangent to the centre line, and its point at arc length ``s`` is (closed form,
``sinc`` so that ``kappa = 0`` is the straight line)::

    p(s) = p_R + s sinc(kappa s / 2) (cos(phi0 + kappa s / 2), sin(phi0 + kappa s / 2))

(``|p(s) - p_R| = s sinc(kappa s / 2)`` is the chord). The window circle is centred at the
**robot** (``rho = window_radius``; SPEC §8: "a circular window of radius rw around the
robot"; it is also the circle
clustering uses). Why not the rolling-window centre: the robot may be up to ``rho / 2`` off
it, and then an arc of curvature ``2 / rho`` (a circle of diameter ``rho``) can lie wholly
inside the window and never leave it. From the robot, an arc with ``|kappa| rho / 2 <= 1``
leaves the circle at ``s_end = (2 / |kappa|) asin(|kappa| rho / 2)`` (``rho`` for
``kappa = 0``); an arc too curved to reach it (``kappa_max_factor > 2``) ends at its farthest
point from the robot, the half circle ``s_end = pi / |kappa|``. The ``S`` samples are at
``s_i = s_end (i + 1) / S``, ``i = 0..S-1`` (the robot's own position is not a sample: it would
block every arc whenever the robot stands close to a wall). In units of ``rho`` the
arcs depend on the parameters only, so they are computed once (`unit_arcs`) and each robot
only rotates them onto its centre line (through one `window.table_dot`, so that XLA does not
recompute the table's trigonometry for every robot).

Eq. 16. P and dL are counted in cells of the reference grid (``c = params.ref_cell``, the
paper's 0.5 m grid, origin at the map's origin), so that the weights eps keep their meaning
at any map resolution, and so is W by default (`entries_grid`: blocks of the window map of
about ``c``); the infinities read the window map at its own resolution ``r``:

* ``y_j = +inf`` if a sample is within ``R + margin`` of an occupied cell of the perceived grid
  (exact point-to-closed-square distance, `window.near_occupied`; outside the map is
  occupied), or within ``R_s`` of a dynamic obstacle's predicted position ``Z + v t_i`` at
  ``t_i = s_i / v_max``; only the `max_dynamic` dynamic obstacles nearest the robot (by
  ``|Z - p_R| - R_s``) are checked, all of them when there are no more; only the samples with
  ``s_i <= arc_check_frac s_end`` are tested (default 1: the whole arc, as SPEC), and only
  those with ``s_i <= arc_check_m`` (a clearance horizon, 0: off); with
  ``horizon_static_only`` both limits apply to the window map only, and a dynamic obstacle
  blocks an arc anywhere along it (rules beyond the paper, issue 15);
* else ``y_j = eps1 P + eps2 M + eps3 dL + eps4 W`` with ``P = s_end / c``, ``M = |kappa| s_end``
  (radians), ``dL`` = mean over samples of the distance (reference cells) from the sample's
  reference cell centre (Eq. 2 with c) to the sub-target, and ``W`` = number of free ->
  occupied steps (window map, cells of r; with ``entries_grid = 'reference'`` its blocks of
  ``k = entries_pool`` cells a side, about ``c``, `entries_grid`) in the sequence of
  cells that the straight segment from the arc's end to the sub-target passes through (exact
  traversal, `segment_entries`; cells outside the map are occupied; only the
  ``ceil(2.5 rw / k) + 3`` grid lines per axis from the segment's lower end are tested, which
  covers every segment the rolling window allows: sub-target within ``1.5 rho`` of the
  robot, arc end within ``rho``; rw = the window radius in map cells).

Selection: hard arg-min of ``y`` (ties to the lower ``j``, i.e. the right-hand arc), with
``blocked`` when every ``y`` is infinite. Steering: ``heading_j`` = direction from the robot to
the arc's first sample, ``phi0 + kappa_j s_0 / 2`` (in ``(-pi, pi]``); the controller turns
toward it within ``omega_max`` and re-plans every step. `morphin_soft` is the differentiable
relaxation.

Layout: per-sample arrays are ``[S, A]`` (samples major) and reduced over the major axis; on
XLA's CPU backend a reduction over a short minor axis is several times slower.
"""
from __future__ import annotations

import chex
import jax
import jax.numpy as jnp
import numpy as np

from .window import near_occupied_xy, neighbourhood_codes, table_dot

__all__ = ["Morphin", "morphin", "morphin_soft", "soft_select", "hard_select", "unit_arcs",
           "arc_samples", "arc_terms", "arc_frame", "wrap_offset", "segment_entries",
           "entries_grid"]


@chex.dataclass(frozen=True)
class Morphin:
    """Evaluation of the ``A = 2m + 1`` arcs (index ``j + m``).

    kappa (1/m), length (P, cells), turning (M, rad), dist (dL, cells), entries (W, int32),
    cost (y, +inf where blocked), heading (rad): ``[A]``; arc_blocked: bool ``[A]``;
    samples: ``[S, A, 2]`` world positions.
    best: int32 index of the chosen arc; blocked: bool, every arc infinite;
    steer_heading (rad), steer_kappa (1/m): of the chosen arc (centre line, 0 when blocked).
    free: int32 ``[A]``, leading free samples of each arc (S: all); turn_sign: +1 / -1, the
    side (sign of kappa, left when 0) of the arc that stays free longest, where a blocked robot
    turns in place.
    """

    kappa: chex.Array
    length: chex.Array
    turning: chex.Array
    dist: chex.Array
    entries: chex.Array
    cost: chex.Array
    heading: chex.Array
    arc_blocked: chex.Array
    samples: chex.Array
    best: chex.Array
    blocked: chex.Array
    steer_heading: chex.Array
    steer_kappa: chex.Array
    free: chex.Array
    turn_sign: chex.Array


def wrap_offset(a):
    """phi0 + an offset of at most pi / 2 wrapped to (-pi, pi] (a select, no remainder)."""
    a = jnp.where(a > jnp.pi, a - 2 * jnp.pi, a)
    return jnp.where(a <= -jnp.pi, a + 2 * jnp.pi, a)


def _sinc(x):
    return jnp.sinc(x / jnp.pi)        # sin(x) / x, 1 at 0 (jnp.sinc is the normalised one)


def _asin_over_x(x):
    """asin(x) / x for x in [0, 1], 1 at 0 (safe for autodiff)."""
    small = x < 1e-3
    xs = jnp.where(small, 0.5, x)
    return jnp.where(small, 1.0 + x * x / 6.0, jnp.arcsin(xs) / xs)


def unit_arcs(params):
    """The arcs in the centre-line frame, lengths in units of ``rho = window_radius`` (SPEC §7).

    Returns ``(k [A], s_end [A], a [S, A], b [S, A], s [S, A], off [A])``: ``k = kappa rho``,
    ``s_end`` and ``s`` (arc lengths of the end and of the samples) over ``rho``, the samples
    ``(a, b)`` along / left of the centre line over ``rho``, and the heading offset of the
    first sample ``kappa s_0 / 2`` (rad). Depends on the parameters only.
    """
    f32 = jnp.float32
    m, S = params.n_arcs_half, params.arc_samples
    k = jnp.asarray(params.kappa_max_factor, f32) * jnp.asarray(np.arange(-m, m + 1) / m, f32)
    x = jnp.abs(k) / 2
    s_end = jnp.where(x <= 1.0, _asin_over_x(jnp.minimum(x, 1.0)),
                      jnp.pi / jnp.maximum(jnp.abs(k), 1e-30))
    frac = jnp.asarray(np.arange(1, S + 1) / S, f32)[:, None]
    s = frac * s_end[None, :]                                   # [S, A]
    half = k[None, :] * s / 2
    chord = s * _sinc(half)
    return k, s_end, chord * jnp.cos(half), chord * jnp.sin(half), s, k * s[0] / 2


def arc_frame(pose, obstacle_center, axis: str = "obstacle"):
    """Unit fan-axis direction ``(ex, ey)`` and its angle phi0: the centre line to the obstacle
    (heading if degenerate), or with ``axis='heading'`` the robot's heading."""
    if axis == "heading":
        return jnp.cos(pose[2]), jnp.sin(pose[2]), pose[2]
    d = jnp.asarray(obstacle_center, jnp.float32) - pose[:2]
    n2 = d[0] * d[0] + d[1] * d[1]
    far = n2 > 1e-12
    inv = jax.lax.rsqrt(jnp.where(far, n2, 1.0))
    ex = jnp.where(far, d[0] * inv, jnp.cos(pose[2]))
    ey = jnp.where(far, d[1] * inv, jnp.sin(pose[2]))
    return ex, ey, jnp.arctan2(ey, ex)


def _arcs(pose, obstacle_center, r, params):
    """Everything of the arcs for one robot through one `table_dot` (see there why).

    Returns ``phi0, sx [S, A], sy [S, A], t [S, A] (s_i / v_max), P [A] (reference cells),
    M [A] (rad), offset [A] (rad), kappa [A] (1/m)``. (`r` is unused: P is counted on the
    reference grid.)
    """
    pose = jnp.asarray(pose, jnp.float32)
    r = jnp.asarray(params.ref_cell, jnp.float32)
    S, A = params.arc_samples, 2 * params.n_arcs_half + 1
    k, s_end, a, b, s, off = unit_arcs(params)
    z_sa, z_a = jnp.zeros((S * A,)), jnp.zeros((A,))
    a, b, s = a.reshape(-1), b.reshape(-1), s.reshape(-1)
    table = jnp.stack([                                          # rows x columns (blocks)
        jnp.concatenate([a, z_sa, z_sa, z_a, z_a, z_a, z_a]),
        jnp.concatenate([-b, z_sa, z_sa, z_a, z_a, z_a, z_a]),
        jnp.concatenate([z_sa, a, z_sa, z_a, z_a, z_a, z_a]),
        jnp.concatenate([z_sa, b, z_sa, z_a, z_a, z_a, z_a]),
        jnp.concatenate([z_sa, z_sa, s, z_a, z_a, z_a, z_a]),
        jnp.concatenate([z_sa, z_sa, z_sa, s_end, z_a, z_a, z_a]),
        jnp.concatenate([z_sa, z_sa, z_sa, z_a, jnp.abs(k) * s_end, off, z_a]),
        jnp.concatenate([z_sa, z_sa, z_sa, z_a, z_a, z_a, k])])
    ex, ey, phi0 = arc_frame(pose, obstacle_center, params.arc_axis)
    rho = jnp.asarray(params.window_radius, jnp.float32)
    vec = jnp.stack([rho * ex, rho * ey, rho * ey, rho * ex, rho / params.v_max, rho / r,
                     jnp.ones_like(rho), 1.0 / rho])
    out = table_dot(vec, table)
    n = S * A
    sx = pose[0] + out[:n].reshape(S, A)
    sy = pose[1] + out[n:2 * n].reshape(S, A)
    t = out[2 * n:3 * n].reshape(S, A)
    length, turning, offset, kappa = (out[3 * n + i * A:3 * n + (i + 1) * A] for i in range(4))
    return phi0, sx, sy, t, length, turning, offset, kappa


def arc_samples(pose, obstacle_center, r, params):
    """Samples of every arc in the world: ``(phi0, sx [S, A], sy [S, A])``."""
    phi0, sx, sy = _arcs(pose, obstacle_center, r, params)[:3]
    return phi0, sx, sy


def segment_entries(x0, y0, end, grid, origin, r, *, max_lines: int | None = None):
    """W of Eq. 16: free -> occupied steps along the segments ``(x0, y0) -> end``.

    x0, y0: ``[...]`` world starts; end ``[2]`` the common end; grid bool ``[H, W]``. Returns
    int32 ``[...]``. At every crossing ``0 < t < 1`` of a grid line the cells just before and
    after it are compared (one look-up of a pair table); each pair of consecutive cells of the
    traversal is one crossing, so this counts the steps of the cell sequence. Lines outside
    the map never count (a step into an occupied cell needs a free cell before it). Only the
    `max_lines` lines per axis from the segment's lower end are tested (default: all
    ``W + 1`` / ``H + 1``); at an exact grid corner (measure zero) the cells on the
    non-negative side of both lines are used.
    """
    f32 = jnp.float32
    g = jnp.pad(jnp.asarray(grid, bool), 1, constant_values=True)       # [H+2, W+2]
    hp, wp = g.shape

    def entry_table(lo, hi):
        # bit 0: free -> occupied moving up the index (lo -> hi), bit 1: moving down
        # int8: two bits per grid line (these tables span the whole window map)
        return ((~lo & hi).astype(jnp.int8) | ((lo & ~hi).astype(jnp.int8) << 1)).reshape(-1)

    tab_u = entry_table(g[:, :-1], g[:, 1:])             # [H+2, W+1]: u-line a, row
    tab_v = entry_table(g[:-1, :], g[1:, :])             # [H+1, W+2]: v-line b, column
    org = jnp.asarray(origin, f32)
    u0 = (x0 - org[0]) / r + 0.5
    v0 = (y0 - org[1]) / r + 0.5
    du = (end[0] - org[0]) / r + 0.5 - u0
    dv = (end[1] - org[1]) / r + 0.5 - v0
    count = jnp.zeros(u0.shape, jnp.int32)
    for along_u in (True, False):
        a0, da, b0, db = (u0, du, v0, dv) if along_u else (v0, dv, u0, du)
        n_all = (wp - 1) if along_u else (hp - 1)                  # lines 0..W (or 0..H)
        n = n_all if max_lines is None else min(max_lines, n_all)
        if n < n_all:                                              # a window of the lines
            first = jnp.clip(jnp.floor(jnp.minimum(a0, a0 + da)) + 1, 0, n_all - n)
        else:
            first = 0.0
        inv = 1.0 / jnp.where(da == 0, 1.0, da)
        shift = jnp.where(da > 0, 0, 1)
        b_max = (hp if along_u else wp) - 1
        # all n lines at once on a leading axis (one gather, one sum over a major axis; an
        # unrolled loop traced 46 x 25 equations per robot step)
        line = first + jnp.arange(n, dtype=f32).reshape((n,) + (1,) * jnp.ndim(a0))
        t = (line - a0) * inv
        ok = (da != 0) & (t > 0) & (t < 1)
        ib = jnp.clip(jnp.floor(b0 + t * db).astype(jnp.int32) + 1, 0, b_max)
        il = line.astype(jnp.int32)
        e = tab_u[ib * (wp - 1) + il] if along_u else tab_v[il * wp + ib]
        count = count + jnp.sum((ok & (((e >> shift) & 1) == 1)).astype(jnp.int32), 0)
    return count


def entries_grid(grid, origin, r, k: int):
    """The grid W is counted on (``Params.entries_grid``): ``(grid, origin, r)`` unchanged
    for ``k = 1``, else blocks of ``k x k`` cells of `grid` (bool ``[H, W]``) from its cell
    (0, 0), each occupied where any of its cells is: bool ``[ceil(H / k), ceil(W / k)]``,
    the centre of its cell (0, 0) and its cell ``k r``. Blocks at the far edges are filled
    out with free cells (beyond them, as beyond any map, all is occupied)."""
    if k == 1:
        return grid, origin, r
    g = jnp.asarray(grid, bool)
    h, w = g.shape
    hc, wc = -(-h // k), -(-w // k)
    g = jnp.pad(g, ((0, hc * k - h), (0, wc * k - w)))
    g = jnp.any(g.reshape(hc, k, wc, k), axis=(1, 3))
    return g, jnp.asarray(origin, jnp.float32) + 0.5 * (k - 1) * r, k * r


def arc_terms(pose, obstacle_center, sub_target, perceived, origin, r, obs_center, obs_radius,
              obs_velocity, obs_dynamic, params, *, codes=None, reach: int | None = None,
              max_dynamic: int | None = None, check_dist=None):
    """Terms of Eq. 16 for every arc (see `morphin` for the arguments; `check_dist` (m): only
    samples at arc length <= check_dist can block, e.g. the distance to a goal the robot stops
    at).

    Returns ``(phi0, sx [S, A], sy [S, A], P [A], M [A], dL [A], W [A], blocked [A],
    offset [A], kappa [A])``.
    """
    f32 = jnp.float32
    r = jnp.asarray(r, f32)
    origin = jnp.asarray(origin, f32)
    pose = jnp.asarray(pose, f32)
    goal = jnp.asarray(sub_target, f32)
    phi0, sx, sy, t_i, length, turning, offset, kappa = _arcs(pose, obstacle_center, r,
                                                              params)
    reach = params.clear_cells if reach is None else reach
    if codes is None:
        codes = neighbourhood_codes(perceived, reach)

    # dL: sample cells (Eq. 2) to the sub-target, in cells of the reference grid
    c = jnp.asarray(params.ref_cell, f32)
    dcx = jnp.floor((sx - origin[0]) / c + 0.5) + (origin[0] - goal[0]) / c
    dcy = jnp.floor((sy - origin[1]) / c + 0.5) + (origin[1] - goal[1]) / c
    dist = jnp.mean(jnp.sqrt(dcx * dcx + dcy * dcy), 0)
    # W: the rolling window keeps the sub-target within 1.5 rho of the robot
    # (on blocks of `entries_pool` cells, `entries_grid`: a segment of 2.5 rho crosses at
    # most 2.5 rw / k + 1 of their lines per axis)
    k = params.entries_pool
    entries = segment_entries(sx[-1], sy[-1], goal, *entries_grid(perceived, origin, r, k),
                              max_lines=int(np.ceil(2.5 * params.rw / k)) + 3)

    # Eq. 16 infinities: perceived cells within R + margin ...
    hit = near_occupied_xy(sx, sy, codes, origin, r, params.robot_radius + params.margin,
                           reach)
    # ... or a dynamic obstacle within R_s when the robot gets there at v_max
    oc = jnp.asarray(obs_center, f32)
    ov = jnp.asarray(obs_velocity, f32)
    safety = params.robot_radius + jnp.asarray(obs_radius, f32) + params.margin
    dyn = jnp.asarray(obs_dynamic, bool)
    if max_dynamic is None:
        max_dynamic = params.max_dynamic
    if oc.shape[0] > max_dynamic:
        gap = jnp.sqrt(jnp.sum((oc - pose[:2]) ** 2, -1)) - safety
        _, sel = jax.lax.top_k(jnp.where(dyn, -gap, -jnp.inf), max_dynamic)
        oc, ov, safety, dyn = oc[sel], ov[sel], safety[sel], dyn[sel]
    hit_static = hit
    hit_dyn = jnp.zeros_like(hit)
    for j in range(oc.shape[0]):
        qx = sx - (oc[j, 0] + ov[j, 0] * t_i)
        qy = sy - (oc[j, 1] + ov[j, 1] * t_i)
        hit_dyn = hit_dyn | (dyn[j] & (qx * qx + qy * qy <= safety[j] * safety[j]))
    hit = hit_static | hit_dyn
    # only the first arc_check_frac of each arc (from the robot) must be free (default: all)
    frac = jnp.asarray(np.arange(1, params.arc_samples + 1) / params.arc_samples, f32)
    checked = (frac <= params.arc_check_frac + 1e-6)[:, None]
    # ... and only to a clearance horizon of arc_check_m metres of arc (default 0: off)
    checked = checked & ((params.arc_check_m <= 0) | (t_i * params.v_max <= params.arc_check_m))
    if params.horizon_static_only:
        # the horizon shortens the check against the window map only: a dynamic obstacle's
        # predicted path blocks the arc wherever along it the robot would meet it
        full = jnp.ones_like(checked) if check_dist is None else \
            jnp.broadcast_to(t_i * params.v_max <= check_dist, hit.shape)
        if check_dist is not None:
            checked = checked & (t_i * params.v_max <= check_dist)
        blocked = jnp.any((hit_static & checked) | (hit_dyn & full), 0)
    else:
        if check_dist is not None:
            checked = checked & (t_i * params.v_max <= check_dist)
        blocked = jnp.any(hit & checked, 0)
    # leading free samples of each arc: where to turn when every arc is blocked
    free = jnp.argmax(jnp.concatenate([hit, jnp.ones_like(hit[:1])], 0), 0).astype(jnp.int32)
    return phi0, sx, sy, length, turning, dist, entries, blocked, offset, kappa, free


def _weighted(params, length, turning, dist, entries):
    return (params.eps1 * length + params.eps2 * turning + params.eps3 * dist
            + params.eps4 * entries.astype(jnp.float32))


def morphin(pose, obstacle_center, sub_target, perceived, origin, r, obs_center, obs_radius,
            obs_velocity, obs_dynamic, params, *, codes=None, reach: int | None = None,
            max_dynamic: int | None = None, check_dist=None) -> Morphin:
    """Hard Morphin (SPEC §7, Eq. 16) for one robot: score the ``A = 2m + 1`` arcs, pick the
    cheapest finite one.

    Args:
      pose: float ``[3]``.
      obstacle_center: float ``[2]``, the threatening obstacle (the centre line's end).
      sub_target: float ``[2]``.
      perceived: bool ``[H, W]``, the window map (the only grid the robot plans on).
      origin: float ``[2]``; r: float ``[]``: the grid's origin and resolution.
      obs_center: float ``[K, 2]``; obs_radius: float ``[K]``; obs_velocity: float
        ``[K, 2]``: the obstacles of this step.
      obs_dynamic: bool ``[K]``, which are tracked dynamic obstacles (DYNAMIC and used).
      params: `Params` (``eps1..eps4``, ``n_arcs_half``, ``arc_samples``, ...).
      codes: optional precomputed `window.neighbourhood_codes(perceived, reach)`.
      reach: see `window` (default ``params.clear_cells``).
      max_dynamic: how many dynamic obstacles (nearest first) are checked against the arcs
        (default ``params.max_dynamic``).
      check_dist: float ``[]``, arcs are checked only this far (the goal's distance when it
        is the sub-target: nothing beyond a goal the robot stops at blocks an arc).
    Returns:
      `Morphin`: the terms and cost of every arc ``[A]``, the chosen arc, and ``blocked``
      (every arc infinite).
    """
    phi0, sx, sy, length, turning, dist, entries, arc_blocked, offset, kappa, free = arc_terms(
        pose, obstacle_center, sub_target, perceived, origin, r, obs_center, obs_radius,
        obs_velocity, obs_dynamic, params, codes=codes, reach=reach, max_dynamic=max_dynamic,
        check_dist=check_dist)
    cost = jnp.where(arc_blocked, jnp.inf, _weighted(params, length, turning, dist, entries))
    heading = wrap_offset(phi0 + offset)                            # direction to the first sample
    best = jnp.argmin(cost).astype(jnp.int32)
    blocked = jnp.all(arc_blocked)
    return Morphin(kappa=kappa, length=length, turning=turning, dist=dist, entries=entries,
                   cost=cost, heading=heading, arc_blocked=arc_blocked,
                   samples=jnp.stack([sx, sy], -1), best=best, blocked=blocked,
                   steer_heading=jnp.where(blocked, phi0, heading[best]),
                   steer_kappa=jnp.where(blocked, 0.0, kappa[best]), free=free,
                   turn_sign=jnp.where(kappa[jnp.argmax(free)] < 0, -1.0, 1.0))


def morphin_soft(pose, obstacle_center, sub_target, perceived, origin, r, obs_center,
                 obs_radius, obs_velocity, obs_dynamic, params, *, codes=None,
                 reach: int | None = None, max_dynamic: int | None = None, check_dist=None):
    """Differentiable Morphin (SPEC §7): soft-min over arcs at temperature ``params.tau``.

    Same arguments as `morphin`. Blocked arcs cost ``params.inf_penalty`` instead of +inf;
    ``weights = softmax(-y / tau)``. Returns ``(weights [A], heading, kappa, soft_cost)``:
    the weighted heading (weighted offsets from the centre line, so no angle wraps), the
    weighted curvature and ``-tau logsumexp(-y / tau)``. Differentiable in eps1..eps4 and tau
    (the geometric terms do not depend on them); as ``tau -> 0`` it tends to the hard arg-min.
    """
    phi0, sx, sy, length, turning, dist, entries, arc_blocked, offset, kappa, _ = arc_terms(
        pose, obstacle_center, sub_target, perceived, origin, r, obs_center, obs_radius,
        obs_velocity, obs_dynamic, params, codes=codes, reach=reach, max_dynamic=max_dynamic,
        check_dist=check_dist)
    return soft_select(params, phi0, length, turning, dist, entries, arc_blocked, offset, kappa)


def soft_select(params, phi0, length, turning, dist, entries, arc_blocked, offset, kappa):
    """The soft-min of `morphin_soft` on precomputed `arc_terms` (so that a caller can hold
    the geometry fixed and differentiate only this). Returns ``(weights [A], heading, kappa,
    soft_cost)``."""
    y = jnp.where(arc_blocked, params.inf_penalty,
                  _weighted(params, length, turning, dist, entries))
    z = -y / params.tau
    weights = jax.nn.softmax(z)
    return (weights, wrap_offset(phi0 + jnp.sum(weights * offset)), jnp.sum(weights * kappa),
            -params.tau * jax.nn.logsumexp(z))


def hard_select(params, phi0, length, turning, dist, entries, arc_blocked, offset, kappa):
    """The arg-min of `morphin` on precomputed `arc_terms`: ``(best, blocked, steer_heading,
    steer_kappa)``, equal to the fields of the same names of `morphin`."""
    cost = jnp.where(arc_blocked, jnp.inf, _weighted(params, length, turning, dist, entries))
    heading = wrap_offset(phi0 + offset)
    best = jnp.argmin(cost).astype(jnp.int32)
    blocked = jnp.all(arc_blocked)
    return (best, blocked, jnp.where(blocked, phi0, heading[best]),
            jnp.where(blocked, 0.0, kappa[best]))
