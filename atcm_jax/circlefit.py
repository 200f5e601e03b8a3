"""A cluster centre that the visible arc does not bias (``Params.center_fit =
'circle'``). Shapes for one scan (``N`` points, ``K`` slots).

Eq. 6 puts a cluster's centre at the polar mean of its points: on a disc that is a point of
the visible arc's chord side, which slides round the disc as the bearing changes, and the
motion measured between two such centres (Eq. 13) carries that slide. Here each cluster gets
an algebraic (Kasa) circle fit: in coordinates relative to the points' mean (u, v), the centre
offset (a, b) solves

    [Suu Suv; Suv Svv] (a, b) = 1/2 (Suuu + Suvv, Svvv + Suuv),   rho^2 = a^2 + b^2 + (Suu + Svv)/n

(S: sums over the cluster's points). The fit is used where it is meaningful, else the Eq. 6
centre: at least ``fit_min_points`` points, a well-conditioned system, a radius of at most
``fit_radius_max`` (a flat run - a wall or a single box face - fits a huge circle), and the
centre beyond the points as seen from the robot (the visible side of a convex obstacle faces
the scanner). Two faces of a box seen at a corner fit roughly its circumscribed circle, whose
centre is the box's.
"""
from __future__ import annotations

import jax
import jax.numpy as jnp

__all__ = ["circle_centers"]


def circle_centers(points, beam_cluster, center, mask, pose, params):
    """Per slot: the fitted centre where usable, else `center` (Eq. 6). points ``[N, 2]``,
    beam_cluster int ``[N]`` (-1 none), center ``[K, 2]``, mask ``[K]``, pose ``[3]``.
    Returns ``(fit_center [K, 2], used bool [K])``."""
    K = center.shape[0]
    seg = jnp.where(beam_cluster >= 0, beam_cluster, K)

    def per_slot(v):
        return jax.ops.segment_sum(v, seg, num_segments=K + 1)[:K]

    x, y = points[:, 0], points[:, 1]
    one = (beam_cluster >= 0).astype(jnp.float32)
    s0 = per_slot(jnp.stack([one, x * one, y * one], -1))
    n = s0[:, 0]
    nn = jnp.maximum(n, 1.0)
    mx, my = s0[:, 1] / nn, s0[:, 2] / nn
    c = jnp.clip(beam_cluster, 0, K - 1)
    u = (x - mx[c]) * one
    v = (y - my[c]) * one
    s = per_slot(jnp.stack([u * u, v * v, u * v, u * u * u, v * v * v, u * v * v, v * u * u], -1))
    suu, svv, suv, suuu, svvv, suvv, svuu = (s[:, i] for i in range(7))
    det = suu * svv - suv * suv
    tr = suu + svv
    safe = jnp.where(det > 0, det, 1.0)
    ru = 0.5 * (suuu + suvv)
    rv = 0.5 * (svvv + svuu)
    a = (svv * ru - suv * rv) / safe
    b = (suu * rv - suv * ru) / safe
    rad2 = a * a + b * b + tr / nn
    fx, fy = mx + a, my + b
    # the centre lies beyond the points' mean, seen from the robot
    beyond = a * (mx - pose[0]) + b * (my - pose[1]) > 0
    rmax = jnp.asarray(params.fit_radius_max, jnp.float32)
    used = (mask & (n >= params.fit_min_points) & (det > 1e-6 * tr * tr) & beyond
            & (rad2 <= rmax * rmax))
    fit = jnp.stack([fx, fy], -1)
    return jnp.where(used[:, None], fit, center).astype(jnp.float32), used
