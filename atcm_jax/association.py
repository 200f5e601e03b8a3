"""Association beyond Eq. 12 (issue 17, ``Params.association``): feasibility gate and
one-to-one assignment. Shapes for one scan (``K`` current, ``K2`` comparison slots).

Eq. 12 gives every cluster its best-correlated comparison cluster, however far: a mover next
to another obstacle or a wall is often paired with it, and its 'motion' is the distance
between two objects. Here a comparison cluster is a candidate only if it is *feasible*: its
centre lies within ``obstacle_v_max * T + assoc_slack`` of the cluster's (centres are world
coordinates computed from the robot's pose at each scan, so the robot's own motion is already
taken out; the slack covers the centre's shift as the view of an obstacle changes). With
``gated_one_to_one`` each comparison cluster partners at most one current cluster: the pairs
are taken greedily by Eq. 10's sigma, best first (ties: lowest comparison slot, then lowest
current slot); a cluster left without a partner has none (NEW, Fig. 4).

With ``Params.assoc_decisive`` only *decisive* pairs take part: a pair whose Fig. 4 outcome
(`classification.pair_labels`) is STATIC or DYNAMIC. A pair that leaves its cluster NEW
whatever the partner - no evidence (the comparison scan could not see the cluster: structure
that has just come into view), sigma < theta_s1, or a DYNAMIC outcome refused by
``reject_static_partner`` - decides nothing, so it must not take a comparison cluster from the
cluster it belongs to (without the rule a wall fragment coming into range beside a mover
claims the mover's previous cluster, which is nearer to it than the mover has travelled, and
the mover is left NEW).
"""
from __future__ import annotations

import jax
import jax.numpy as jnp

__all__ = ["feasible", "associate_gated", "greedy_one_to_one"]


def feasible(delta_cells, resolution, params):
    """bool, elementwise: a centre distance of `delta_cells` (cells) is a possible motion
    within T."""
    reach = (jnp.asarray(params.obstacle_v_max, jnp.float32) * jnp.asarray(params.T, jnp.float32)
             + jnp.asarray(params.assoc_slack, jnp.float32))
    return delta_cells * resolution <= reach


def greedy_one_to_one(s):
    """Greedy assignment on a score matrix ``s [K2, K]`` (-inf: no pair): repeatedly the largest
    remaining entry (first in row-major order on ties) is taken and its row and column removed.
    Returns int32 ``[K]``: the row assigned to each column, -1 none."""
    K2, K = s.shape
    rows = jnp.arange(K2, dtype=jnp.int32)[:, None]
    cols = jnp.arange(K, dtype=jnp.int32)[None, :]
    flat_idx = jnp.arange(K2 * K, dtype=jnp.int32).reshape(K2, K)

    def body(_, carry):
        s, assoc = carry
        # argmax as a max and a min over the indices of the maxima (the first in row-major
        # order): two plain reductions, which XLA:CPU vectorises; its argmax is not
        top = jnp.max(s)
        flat = jnp.min(jnp.where(s == top, flat_idx, K2 * K))
        j, k = flat // K, flat % K
        ok = top > -jnp.inf
        assoc = jnp.where(ok & (cols[0] == k), j, assoc)
        s = jnp.where(ok & ((rows == j) | (cols == k)), -jnp.inf, s)
        return s, assoc

    _, assoc = jax.lax.fori_loop(0, min(K, K2), body, (s, jnp.full((K,), -1, jnp.int32)))
    return assoc


def associate_gated(sigma, delta, pmask, cmask, resolution, params, one_to_one: bool,
                    choice=None, claim=None):
    """As `classification.associate` (``(sigma_max [K], assoc [K], delta [K])``) from the
    Eq. 10-11 pair matrices ``sigma, delta [K2, K]`` and the used slots ``pmask [K2]``
    (comparison, already and-ed with its validity) and ``cmask [K]``: over the feasible
    comparison clusters only, and one-to-one if asked. `choice` ``[K2, K]`` (default `sigma`):
    the score partners are chosen by (``Params.assoc_predict``: sigma against where a moving
    comparison cluster has moved to); sigma and delta of the chosen pair are returned.
    `claim` bool ``[K2, K]`` (optional, one-to-one only, ``Params.assoc_decisive``): the pairs
    that may take part in the assignment; a cluster with none left has no partner."""
    ok = pmask[:, None] & cmask[None, :] & feasible(delta, resolution, params)
    if one_to_one and claim is not None:
        ok = ok & claim
    s = jnp.where(ok, sigma if choice is None else choice, -jnp.inf)
    if one_to_one:
        assoc = greedy_one_to_one(s)
    else:
        top = jnp.max(s, axis=0)                                           # Eq. 12
        j = jnp.arange(s.shape[0], dtype=jnp.int32)[:, None]
        first = jnp.min(jnp.where(s == top[None, :], j, s.shape[0]), axis=0)
        assoc = jnp.where(top > -jnp.inf, first, -1).astype(jnp.int32)
    a = jnp.clip(assoc, 0, s.shape[0] - 1)
    k = jnp.arange(s.shape[1])
    has = cmask & (assoc >= 0)
    return (jnp.where(has, sigma[a, k], 0.0).astype(jnp.float32),
            jnp.where(has, assoc, -1).astype(jnp.int32),
            jnp.where(has, delta[a, k], jnp.inf).astype(jnp.float32))
