"""Morphin arcs and their evaluation, Eq. 16 (SPEC §7, paper §4).

Arcs. The centre line runs from the robot to the centre of the threatening obstacle, direction
``phi0`` (the robot's heading if the two coincide). Arc ``j = -m..m`` has curvature
``kappa_j = kappa_max j / m``, ``kappa_max = kappa_max_factor / (rw r)``, starts at the robot
tangent to the centre line, and its point at arc length ``s`` is (closed form, ``sinc`` so
that ``kappa = 0`` is the straight line)::

    p(s) = p_R + s sinc(kappa s / 2) (cos(phi0 + kappa s / 2), sin(phi0 + kappa s / 2))

(``|p(s) - p_R| = s sinc(kappa s / 2)``, the chord). The window circle is centred at the
**robot** (SPEC §8: "a circular window of radius rw around the robot"; it is also the circle
that clustering uses). Why not the rolling-window centre: the robot may be up to ``rw r / 2``
off it, and then an arc of curvature ``2 / (rw r)`` (a circle of diameter ``rw r``) can lie
wholly inside the window and never leave it. From the robot, every arc with
``|kappa| rw r / 2 <= 1`` leaves the circle at ``s_end = (2 / |kappa|) asin(|kappa| rw r / 2)``
(``rw r`` for ``kappa = 0``); an arc too curved to reach the circle (``kappa_max_factor > 2``)
ends at its farthest point from the robot, the half circle ``s_end = pi / |kappa|``.
The ``S`` samples are at ``s_i = s_end (i + 1) / S``, ``i = 0..S-1`` (the robot's own position
is not a sample: it would block every arc whenever the robot stands close to a wall).

Eq. 16, in cells (``r`` the resolution):

* ``y_j = +inf`` if a sample is within ``R + margin`` of an occupied cell of the perceived grid
  (exact point-to-closed-square distance through `window.near_occupied`; outside the map is
  occupied), or within ``R_s`` of a dynamic obstacle's predicted position ``Z + v t_i`` at
  ``t_i = s_i / v_max``; only the `max_dynamic` dynamic obstacles nearest the robot (by
  ``|Z - p_R| - R_s``) are checked, all of them when there are no more;
* else ``y_j = eps1 P + eps2 M + eps3 dL + eps4 W`` with ``P = s_end / r``, ``M = |kappa| s_end``
  (radians), ``dL`` = mean over samples of the distance (cells) from the sample's cell centre
  (Eq. 2) to the sub-target, and ``W`` = number of free -> occupied steps in the sequence of
  cells that the straight segment from the arc's end to the sub-target passes through (exact
  traversal: for every grid line crossed at ``0 < t < 1`` the cell before and after; at an
  exact grid corner the diagonal pair; cells outside the map are occupied).

Selection: hard arg-min of ``y`` (ties to the lower ``j``, i.e. the right-hand arc), with
``blocked`` when every ``y`` is infinite. Steering: ``heading_j`` = direction from the robot to
the arc's first sample, ``phi0 + kappa_j s_0 / 2``; the controller turns toward it within
``omega_max`` and re-plans every step. `morphin_soft` is the differentiable relaxation.
"""
from __future__ import annotations

import chex
import jax
import jax.numpy as jnp

from .window import near_occupied, neighbourhood_codes

__all__ = ["Morphin", "morphin", "morphin_soft", "arc_geometry", "arc_costs_terms",
           "segment_entries"]


@chex.dataclass(frozen=True)
class Morphin:
    """Evaluation of the ``A = 2m + 1`` arcs (index ``j + m``).

    kappa, length (P, cells), turning (M, rad), dist (dL, cells), entries (W), cost (y, +inf
    where blocked), heading (rad): ``[A]``; arc_blocked: bool ``[A]``; samples: ``[A, S, 2]``.
    best: int32 index of the chosen arc; blocked: bool, every arc infinite;
    steer_heading, steer_kappa: of the chosen arc (the centre line, kappa 0, when blocked).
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


def _sinc(x):
    return jnp.sinc(x / jnp.pi)        # sin(x) / x, 1 at 0 (jnp.sinc is the normalised one)


def _asin_over_x(x):
    """asin(x) / x for x in [0, 1], 1 at 0 (safe for autodiff)."""
    small = x < 1e-3
    xs = jnp.where(small, 0.5, x)
    return jnp.where(small, 1.0 + x * x / 6.0, jnp.arcsin(xs) / xs)


def arc_geometry(pose, obstacle_center, r, params):
    """Arcs of SPEC §7. pose ``[3]``, obstacle_center ``[2]``, r resolution.

    Returns ``(phi0, kappa [A], s_end [A], samples [A, S, 2], s_i [A, S])``.
    """
    f32 = jnp.float32
    pose = jnp.asarray(pose, f32)
    m, S = params.n_arcs_half, params.arc_samples
    rho = params.rw * jnp.asarray(r, f32)                       # window radius (m)
    d = jnp.asarray(obstacle_center, f32) - pose[:2]
    far = d[0] * d[0] + d[1] * d[1] > 1e-12
    phi0 = jnp.where(far, jnp.arctan2(jnp.where(far, d[1], 0.0), jnp.where(far, d[0], 1.0)),
                     pose[2])
    kappa_max = params.kappa_max_factor / rho
    kappa = kappa_max * (jnp.arange(-m, m + 1, dtype=f32) / m)  # [A]
    x = jnp.abs(kappa) * rho / 2
    s_end = jnp.where(x <= 1.0, rho * _asin_over_x(jnp.minimum(x, 1.0)),
                      jnp.pi / jnp.maximum(jnp.abs(kappa), 1e-30))
    s_i = s_end[:, None] * (jnp.arange(1, S + 1, dtype=f32) / S)[None, :]   # [A, S]
    half = kappa[:, None] * s_i / 2
    chord = s_i * _sinc(half)
    ang = phi0 + half
    samples = pose[:2] + jnp.stack([chord * jnp.cos(ang), chord * jnp.sin(ang)], -1)
    return phi0, kappa, s_end, samples, s_i


def segment_entries(start, end, grid, origin, r):
    """W of Eq. 16: free -> occupied steps along the segment ``start -> end``.

    start, end: ``[..., 2]`` world; grid: bool ``[H, W]``. Returns int32 ``[...]``.
    Every grid line ``u = a`` (``a = 0..W``) and ``v = b`` (``b = 0..H``) is tested once (a
    step into an occupied cell needs a free cell before it, so lines outside the map never
    count); at a crossing ``0 < t < 1`` the cells just before and after are looked up. At an
    exact corner (both lines at the same ``t``) the ``v`` crossing is skipped and the ``u``
    crossing compares the diagonal pair.
    """
    f32 = jnp.float32
    g = jnp.pad(jnp.asarray(grid, bool), 1, constant_values=True)
    hp, wp = g.shape
    flat = g.reshape(-1)
    org = jnp.asarray(origin, f32)
    u0 = (start[..., 0] - org[0]) / r + 0.5
    v0 = (start[..., 1] - org[1]) / r + 0.5
    du = (end[..., 0] - org[0]) / r + 0.5 - u0
    dv = (end[..., 1] - org[1]) / r + 0.5 - v0

    def occ(ix, iy):
        ix = jnp.clip(ix + 1, 0, wp - 1)
        iy = jnp.clip(iy + 1, 0, hp - 1)
        return flat[iy * wp + ix]

    def before_after(b, db):
        """Cell index along the other axis just before / after, b at the crossing."""
        fb = jnp.floor(b)
        on = b == fb
        before = jnp.where(on & (db > 0), fb - 1, fb)
        after = jnp.where(on & (db < 0), fb - 1, fb)
        return before.astype(jnp.int32), after.astype(jnp.int32)

    count = jnp.zeros(u0.shape, jnp.int32)
    for along_u, n_lines in ((True, wp - 1), (False, hp - 1)):
        a0, da, b0, db = (u0, du, v0, dv) if along_u else (v0, dv, u0, du)
        inv = 1.0 / jnp.where(da == 0, 1.0, da)
        for a in range(n_lines):                   # lines 0..W (or 0..H)
            t = (a - a0) * inv
            ok = (da != 0) & (t > 0) & (t < 1)
            b = b0 + t * db
            bb, ba = before_after(b, db)
            if not along_u:
                ok = ok & (b != jnp.floor(b))      # corner: counted by the u crossing
            ia_b = jnp.where(da > 0, a - 1, a)
            ia_a = jnp.where(da > 0, a, a - 1)
            if along_u:
                step = ~occ(ia_b, bb) & occ(ia_a, ba)
            else:
                step = ~occ(bb, ia_b) & occ(ba, ia_a)
            count = count + (ok & step).astype(jnp.int32)
    return count


def arc_costs_terms(pose, obstacle_center, sub_target, perceived, origin, r,
                    obs_center, obs_radius, obs_velocity, obs_dynamic, params, *,
                    codes=None, reach: int = 1, max_dynamic: int = 8):
    """Terms of Eq. 16 for every arc: ``(geometry, P, M, dL, W, arc_blocked)``.

    See `morphin` for the arguments; geometry is `arc_geometry`'s tuple.
    """
    f32 = jnp.float32
    r = jnp.asarray(r, f32)
    origin = jnp.asarray(origin, f32)
    pose = jnp.asarray(pose, f32)
    sub_target = jnp.asarray(sub_target, f32)
    phi0, kappa, s_end, samples, s_i = arc_geometry(pose, obstacle_center, r, params)
    if codes is None:
        codes = neighbourhood_codes(perceived, reach)

    length = s_end / r                                               # P (cells)
    turning = jnp.abs(kappa) * s_end                                 # M (rad)
    cells = jnp.floor((samples - origin) / r + 0.5)                  # Eq. 2
    dc = origin + cells * r - sub_target
    dist = jnp.mean(jnp.sqrt(jnp.sum(dc * dc, -1)), -1) / r          # dL (cells)
    entries = segment_entries(samples[:, -1], sub_target, perceived, origin, r)   # W

    # Eq. 16 infinities: perceived cells within R + margin ...
    hit = near_occupied(samples, codes, origin, r, params.robot_radius + params.margin, reach)
    blocked = jnp.any(hit, -1)
    # ... or a dynamic obstacle within R_s at the time the robot gets there at v_max
    oc = jnp.asarray(obs_center, f32)
    K = oc.shape[0]
    safety = params.robot_radius + jnp.asarray(obs_radius, f32) + params.margin
    dyn = jnp.asarray(obs_dynamic, bool)
    if K > max_dynamic:
        gap = jnp.sqrt(jnp.sum((oc - pose[:2]) ** 2, -1)) - safety
        _, sel = jax.lax.top_k(jnp.where(dyn, -gap, -jnp.inf), max_dynamic)
        dyn_sel = dyn[sel]
        oc, ov, safety = oc[sel], jnp.asarray(obs_velocity, f32)[sel], safety[sel]
    else:
        dyn_sel, ov = dyn, jnp.asarray(obs_velocity, f32)
    t_i = s_i / params.v_max                                         # [A, S]
    for k in range(oc.shape[0]):
        q = samples - (oc[k] + ov[k] * t_i[..., None])
        near = jnp.sum(q * q, -1) <= safety[k] ** 2
        blocked = blocked | (dyn_sel[k] & jnp.any(near, -1))
    return (phi0, kappa, s_end, samples, s_i), length, turning, dist, entries, blocked


def _weighted(params, length, turning, dist, entries):
    return (params.eps1 * length + params.eps2 * turning + params.eps3 * dist
            + params.eps4 * entries.astype(jnp.float32))


def morphin(pose, obstacle_center, sub_target, perceived, origin, r, obs_center, obs_radius,
            obs_velocity, obs_dynamic, params, *, codes=None, reach: int = 1,
            max_dynamic: int = 8) -> Morphin:
    """Hard Morphin (SPEC §7, Eq. 16) for one robot.

    pose ``[3]``; obstacle_center ``[2]``: the threatening obstacle (centre line);
    sub_target ``[2]``; perceived bool ``[H, W]`` (the window map: the only grid the robot
    plans on); origin ``[2]``, r: the grid's; obs_center ``[K, 2]``, obs_radius ``[K]``,
    obs_velocity ``[K, 2]``: all obstacles of this step; obs_dynamic bool ``[K]``: which are
    tracked dynamic obstacles (label DYNAMIC and mask). codes: optional precomputed
    `window.neighbourhood_codes(perceived, reach)`; reach: see `window`; max_dynamic: how many
    dynamic obstacles (nearest first) are checked against the arcs.
    """
    geo, length, turning, dist, entries, arc_blocked = arc_costs_terms(
        pose, obstacle_center, sub_target, perceived, origin, r, obs_center, obs_radius,
        obs_velocity, obs_dynamic, params, codes=codes, reach=reach, max_dynamic=max_dynamic)
    phi0, kappa, s_end, samples, s_i = geo
    cost = jnp.where(arc_blocked, jnp.inf, _weighted(params, length, turning, dist, entries))
    heading = phi0 + kappa * s_i[:, 0] / 2                    # direction to the first sample
    best = jnp.argmin(cost).astype(jnp.int32)
    blocked = jnp.all(arc_blocked)
    return Morphin(kappa=kappa, length=length, turning=turning, dist=dist, entries=entries,
                   cost=cost, heading=heading, arc_blocked=arc_blocked, samples=samples,
                   best=best, blocked=blocked,
                   steer_heading=jnp.where(blocked, phi0, heading[best]),
                   steer_kappa=jnp.where(blocked, 0.0, kappa[best]))


def morphin_soft(pose, obstacle_center, sub_target, perceived, origin, r, obs_center,
                 obs_radius, obs_velocity, obs_dynamic, params, *, codes=None, reach: int = 1,
                 max_dynamic: int = 8):
    """Differentiable Morphin (SPEC §7): soft-min over arcs at temperature ``params.tau``.

    Same arguments as `morphin`. Blocked arcs cost ``params.inf_penalty`` instead of +inf;
    ``weights = softmax(-y / tau)``. Returns ``(weights [A], heading, kappa, soft_cost)``:
    the weighted heading (as an offset from the centre line, so no angle wraps), the weighted
    curvature and ``-tau logsumexp(-y / tau)``. Differentiable in eps1..eps4 and tau (the
    geometry terms do not depend on them); as ``tau -> 0`` it tends to the hard arg-min.
    """
    geo, length, turning, dist, entries, arc_blocked = arc_costs_terms(
        pose, obstacle_center, sub_target, perceived, origin, r, obs_center, obs_radius,
        obs_velocity, obs_dynamic, params, codes=codes, reach=reach, max_dynamic=max_dynamic)
    phi0, kappa, s_end, samples, s_i = geo
    y = jnp.where(arc_blocked, params.inf_penalty,
                  _weighted(params, length, turning, dist, entries))
    z = -y / params.tau
    weights = jax.nn.softmax(z)
    offset = kappa * s_i[:, 0] / 2
    heading = phi0 + jnp.sum(weights * offset)
    return weights, heading, jnp.sum(weights * kappa), -params.tau * jax.nn.logsumexp(z)
