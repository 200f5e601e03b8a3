"""Association, classification and motion of the clusters of one scan (SPEC §3–§5).

The current scan's clusters are compared with the scan taken T seconds earlier (the comparison
scan, ``lag = round(T / dt)`` control steps back), kept in a fixed ring buffer of
``history_len`` `Snapshot` s (`history_init`, `history_push`, `history_get`). The scan taken
T/2 earlier (``middle_lag``) checks every dynamic pairing (`track_supported`, a gap filled
here: ``Params.motion_gate``): a cluster paired with a different object is NEW, not DYNAMIC.

Shapes are for one scan (``K = max_clusters``); ``vmap`` adds leading axes.
"""
from __future__ import annotations

import chex
import jax
import jax.numpy as jnp
import numpy as np

from .association import associate_gated, greedy_one_to_one
from .clustering import Clusters, coincidence_observed, in_view, raster_size, uses_bit_raster

__all__ = ["STATIC", "NEW", "DYNAMIC", "NONE", "Perception", "Snapshot", "History", "snapshot",
           "history_init", "history_push", "history_get", "comparison_lag",
           "spatial_correlation", "associate", "pair_labels", "partner_present", "decide",
           "chain_ids",
           "classify", "robot_motion", "middle_lag", "track_supported", "classify_from_history"]

#: labels (Fig. 4); NONE marks an unused cluster slot
STATIC, NEW, DYNAMIC = 0, 1, 2
NONE = -1


@chex.dataclass(frozen=True)
class Snapshot:
    """What a later step compares against: the parts of `Clusters` the comparison reads, plus
    the velocities found at that step (for the optional smoothing, SPEC §5).

    pose ``[3]``, resolution ``[]``, mask ``[K]``, center ``[K, 2]``, bbox ``[K, 4]``,
    anchor ``[2]``, raster (as in `Clusters`), velocity ``[K, 2]`` (estimate at that step,
    zero unless dynamic), dynamic bool ``[K]``, fit_center ``[K, 2]`` (`Clusters.fit_center`),
    static bool ``[K]`` (labelled STATIC at that step), chain int32 ``[K]`` (`chain_ids`,
    0 without ``Params.assoc_chain``), n_points int32 ``[K]``.
    """

    pose: chex.Array
    resolution: chex.Array
    mask: chex.Array
    center: chex.Array
    bbox: chex.Array
    anchor: chex.Array
    raster: chex.Array
    velocity: chex.Array
    dynamic: chex.Array
    # the centre motion is measured between (`Clusters.fit_center`); the clusters
    # labelled STATIC at that step (``Params.reject_static_partner``)
    fit_center: chex.Array = None
    static: chex.Array = None
    # the step-to-step chain of each cluster (``Params.assoc_chain``)
    chain: chex.Array = None
    # points per cluster (``chain_young = 'own'``: views of comparable size)
    n_points: chex.Array = None
    # the scan's ranges, float16 ``[N]`` (``Params.intrusion``; None without it)
    ranges: chex.Array = None


@chex.dataclass(frozen=True)
class History:
    """Ring buffer of the last ``L = history_len`` snapshots.

    snaps: `Snapshot` with a leading ``[L]`` axis on every leaf; filled: bool ``[L]``;
    head: int32 ``[]``, the slot the next push writes; count: int32 ``[]``, pushes so far
    (fresh chain ids, `chain_ids`).
    """

    snaps: Snapshot
    filled: chex.Array
    head: chex.Array
    count: chex.Array = None


@chex.dataclass(frozen=True)
class Perception:
    """Classification and motion of the K cluster slots of the current scan.

    label:     int32 ``[K]``, STATIC / NEW / DYNAMIC, NONE for unused slots (Fig. 4).
    assoc:     int32 ``[K]``, slot of the associated comparison cluster (Eq. 12 arg-max), -1.
    sigma_max: float32 ``[K]``, Eq. 12 (0 without a comparison cluster).
    delta:     float32 ``[K]``, centre distance to the associated cluster, cells (Eq. 11).
    xi:        float32 ``[K]``, coincidence (Eq. 9).
    velocity_raw: float32 ``[K, 2]``, Eqs. 13-14 as a vector: displacement / T for dynamic
               clusters, 0 otherwise.
    velocity:  float32 ``[K, 2]``, = velocity_raw, or smoothed along the track
               (``smooth_motion``).
    speed:     float32 ``[K]``, |velocity| (Eq. 14).
    heading:   float32 ``[K]``, atan2 of velocity (Eq. 15).
    robot_velocity: float32 ``[2]``, the robot's own motion over the same interval, from its
               poses (0 without a comparison).
    robot_speed:   float32 ``[]``, its norm.
    robot_heading: float32 ``[]``, its direction.
    chain:     int32 ``[K]``, chain id (`chain_ids`; None without ``Params.assoc_chain``).
    """

    label: chex.Array
    assoc: chex.Array
    sigma_max: chex.Array
    delta: chex.Array
    xi: chex.Array
    velocity_raw: chex.Array
    velocity: chex.Array
    speed: chex.Array
    heading: chex.Array
    robot_velocity: chex.Array
    robot_speed: chex.Array
    robot_heading: chex.Array
    chain: chex.Array = None
    own: chex.Array = None


# ------------------------------------------------------------------------ ring buffer ----
def comparison_lag(params):
    """Steps between the current and the comparison scan: ``round(T / dt)``, int32 ``[]``
    (traced when T or dt are)."""
    return jnp.round(jnp.asarray(params.T, jnp.float32)
                     / jnp.asarray(params.dt, jnp.float32)).astype(jnp.int32)


def middle_lag(params):
    """Steps back to the scan half-way through the comparison interval, ``lag // 2`` (0 when
    the lag is 1: no scan in between, no track check)."""
    return comparison_lag(params) // 2


def snapshot(clusters: Clusters, perception: "Perception | None" = None,
             ranges=None) -> Snapshot:
    """The `Snapshot` of a step (velocities from `perception`, zero without one; `ranges`
    ``[N]``, kept as float16, only with ``Params.intrusion``)."""
    chain = jnp.zeros(clusters.mask.shape, jnp.int32)
    if perception is None:
        vel = jnp.zeros(clusters.center.shape, jnp.float32)
        dyn = jnp.zeros(clusters.mask.shape, bool)
        stat = jnp.zeros(clusters.mask.shape, bool)
    else:
        vel = perception.velocity
        dyn = perception.label == DYNAMIC
        stat = perception.label == STATIC
        if getattr(perception, "chain", None) is not None:
            chain = perception.chain.astype(jnp.int32)
    return Snapshot(pose=clusters.pose, resolution=clusters.resolution, mask=clusters.mask,
                    center=clusters.center, bbox=clusters.bbox, anchor=clusters.anchor,
                    raster=clusters.raster, velocity=vel, dynamic=dyn,
                    fit_center=_fit_center(clusters), static=stat, chain=chain,
                    n_points=clusters.n_points.astype(jnp.int32),
                    ranges=None if ranges is None else _stored_ranges(ranges))


def _stored_ranges(ranges):
    """A scan's ranges as the ring buffer keeps them: float16, finite (the state holds no NaN
    or inf: `jax_debug_nans` and the property tests check it): a dropped beam (NaN) as -1, which
    the intrusion test reads as no beam, no return (+inf) as 6e4 m, which it reads as the
    sensor range."""
    r = jnp.asarray(ranges, jnp.float32)
    return jnp.where(jnp.isnan(r), -1.0, jnp.minimum(r, 6.0e4)).astype(jnp.float16)


def _empty_snapshot(params) -> Snapshot:
    K = params.max_clusters
    R = raster_size(params)
    raster = jnp.zeros((R,), jnp.uint32) if uses_bit_raster(params) else jnp.zeros((R, R), bool)
    return Snapshot(pose=jnp.zeros(3, jnp.float32), resolution=jnp.ones((), jnp.float32),
                    mask=jnp.zeros(K, bool), center=jnp.zeros((K, 2), jnp.float32),
                    bbox=jnp.zeros((K, 4), jnp.int32), anchor=jnp.zeros(2, jnp.int32),
                    raster=raster, velocity=jnp.zeros((K, 2), jnp.float32),
                    dynamic=jnp.zeros(K, bool), fit_center=jnp.zeros((K, 2), jnp.float32),
                    static=jnp.zeros(K, bool), chain=jnp.zeros(K, jnp.int32),
                    n_points=jnp.zeros(K, jnp.int32),
                    ranges=(jnp.zeros(params.n_beams, jnp.float16) if params.keeps_ranges
                            else None))


def _fit_center(c):
    """The centre motion is measured between: `fit_center`, Z_k where there is none."""
    f = getattr(c, "fit_center", None)
    return c.center if f is None else f


def _motion_center(c, params):
    """The centres Eq. 13 measures motion between: Eq. 6's (``center_fit = 'polar'``) or the
    fitted ones."""
    return c.center if params.center_fit == "polar" else _fit_center(c)


def history_init(params) -> History:
    """An empty ring buffer of ``history_len`` snapshots."""
    L = params.history_len
    snaps = jax.tree_util.tree_map(lambda x: jnp.broadcast_to(x, (L,) + x.shape),
                                   _empty_snapshot(params))
    return History(snaps=snaps, filled=jnp.zeros(L, bool), head=jnp.zeros((), jnp.int32),
                   count=jnp.zeros((), jnp.int32))


def history_push(history: History, clusters: Clusters,
                 perception: "Perception | None" = None, active=True, ranges=None) -> History:
    """Store this step's snapshot in the oldest slot; with ``active`` False (traced bool) the
    buffer is returned unchanged (a finished episode), touching one slot instead of all.
    `ranges` ``[N]``: the scan's, kept where the buffer keeps ranges (``Params.intrusion``;
    zeros where it does and none are given: no beam passed anywhere)."""
    if history.snaps.ranges is None:
        ranges = None
    elif ranges is None:
        ranges = jnp.zeros(history.snaps.ranges.shape[-1:], jnp.float16)
    snap = snapshot(clusters, perception, ranges)
    h = history.head
    L = history.filled.shape[0]
    active = jnp.asarray(active, bool)
    snaps = jax.tree_util.tree_map(
        lambda buf, x: buf.at[h].set(jnp.where(active, x.astype(buf.dtype), buf[h])),
        history.snaps, snap)
    count = jnp.zeros((), jnp.int32) if history.count is None else history.count
    return History(snaps=snaps, filled=history.filled.at[h].set(history.filled[h] | active),
                   head=jnp.where(active, (h + 1) % L, h).astype(jnp.int32),
                   count=(count + active.astype(jnp.int32)).astype(jnp.int32))


def history_get(history: History, lag):
    """The snapshot pushed `lag` pushes ago (lag = 1: the latest) and whether it exists:
    ``(Snapshot, bool [])``. `lag` may be traced; valid only for ``1 <= lag <= L``."""
    L = history.filled.shape[0]
    lag = jnp.asarray(lag, jnp.int32)
    i = jnp.mod(history.head - lag, L)
    snap = jax.tree_util.tree_map(lambda buf: buf[i], history.snaps)
    return snap, history.filled[i] & (lag >= 1) & (lag <= L)


# ---------------------------------------------------------------------- correlation ------
def _area(b):
    return (b[..., 1] - b[..., 0] + 1) * (b[..., 3] - b[..., 2] + 1)


def _pair(center, bbox, prev_center, prev_bbox, resolution, params):
    """Eqs. 10-11 for current clusters ``[..., 2]`` / ``[..., 4]`` against comparison clusters
    broadcast against them: ``(sigma, delta)``, delta in cells. Components are written out
    (no reductions over the coordinate axis, which XLA:CPU runs far slower than elementwise
    code)."""
    dx = center[..., 0] - prev_center[..., 0]
    dy = center[..., 1] - prev_center[..., 1]
    delta = jnp.sqrt(dx * dx + dy * dy) / resolution                      # Eq. 11: delta
    a, b = bbox, prev_bbox
    w = jnp.maximum(jnp.minimum(a[..., 1], b[..., 1]) - jnp.maximum(a[..., 0], b[..., 0]) + 1, 0)
    h = jnp.maximum(jnp.minimum(a[..., 3], b[..., 3]) - jnp.maximum(a[..., 2], b[..., 2]) + 1, 0)
    inter = w * h                                                          # |S ∩ S2|, cells
    union = _area(a) + _area(b) - inter                                    # |S ∪ S2|
    eta = 1.0 - inter.astype(jnp.float32) / jnp.maximum(union, 1).astype(jnp.float32)  # Eq. 11
    sigma = params.gamma_delta / (delta + 1.0) + params.gamma_eta / (eta + 1.0)         # Eq. 10
    return sigma.astype(jnp.float32), delta.astype(jnp.float32)


def spatial_correlation(center, bbox, prev_center, prev_bbox, resolution, params):
    """Eqs. 10-11 for every pair (current k, comparison k2).

    center ``[K, 2]``, bbox ``[K, 4]``, prev_center ``[K2, 2]``, prev_bbox ``[K2, 4]``.
    Returns ``(sigma, delta)``, both float32 ``[K, K2]``; delta in cells.
    """
    return _pair(center[:, None, :], bbox[:, None, :], prev_center[None, :, :],
                 prev_bbox[None, :, :], resolution, params)


def pair_labels(sigma, delta, xi, evidence, p_static, params, track_ok=None, present=None,
                chain_ok=None):
    """The label each pair (comparison k2, current k) would give its current cluster (Fig. 4
    and the checks `classify` applies after it): int32 ``[K2, K]`` from ``sigma, delta
    [K2, K]``, the current clusters' ``xi [K]`` and ``evidence [K]`` (Eq. 9 does not depend on
    the partner), ``p_static [K2]`` (the comparison clusters labelled STATIC, or None) and
    ``track_ok [K2, K]`` (`track_supported` of each pair, or None) and ``present [K2, K]``
    (`partner_present`, or None) and ``chain_ok [K2, K]`` (the pair shares a chain,
    `chain_ids`, or None). A DYNAMIC outcome that the track check contradicts, or with a
    STATIC partner (``reject_static_partner``), one still there (``present``) or one on
    another chain, is NEW."""
    K2, K = sigma.shape
    lab = decide(sigma, delta, jnp.broadcast_to(xi[None, :], (K2, K)),
                 jnp.zeros((K2, K), jnp.int32), jnp.ones((K2, K), bool), params,
                 evidence=jnp.broadcast_to(evidence[None, :], (K2, K)))
    if track_ok is not None:
        lab = jnp.where((lab == DYNAMIC) & ~track_ok, NEW, lab)
    if params.reject_static_partner and p_static is not None:
        lab = jnp.where((lab == DYNAMIC) & p_static[:, None], NEW, lab)
    if present is not None:
        lab = jnp.where((lab == DYNAMIC) & present, NEW, lab)
    if chain_ok is not None:
        lab = jnp.where((lab == DYNAMIC) & ~chain_ok, NEW, lab)
    return lab


def chain_ids(current, last, last_valid, count, params, older=()):
    """The chain id of each current cluster (gap filled here, ``Params.assoc_chain``):
    int32 ``[K]`` (0 for unused slots). The clusters of the previous control step (`last`, a
    `Snapshot`, valid where `last_valid`) and the current ones are paired greedily, nearest
    centres (Eq. 6) first, one-to-one, within ``chain_gate``; a paired cluster keeps its
    partner's chain, the others start one: ``count * K + k + 1`` (`count`: the pushes into
    the ring buffer so far, so fresh ids never repeat).

    Why: an obstacle moves at most a few cells in one control step, so its clusters form an
    unbroken chain, while a mover that has just come into view starts a chain of its own: the
    wall or obstacle Eq. 12 pairs it with T earlier lies on another one.

    `older`: ``((Snapshot, valid), ...)`` of the control steps 2, 3, ... back
    (``Params.chain_gap - 1`` of them). A cluster left unpaired may continue a chain last
    seen g steps back (absent from the g - 1 newer snapshots), within ``chain_gate +
    (g - 1) obstacle_v_max dt``, nearest first, one-to-one: an obstacle at the edge of the
    field of view, or hidden for a step behind another, drops out of one scan without
    becoming another object."""
    K = current.mask.shape[0]
    count = jnp.zeros((), jnp.int32) if count is None else jnp.asarray(count, jnp.int32)
    fresh = count * K + jnp.arange(K, dtype=jnp.int32) + 1
    chain = jnp.zeros(K, jnp.int32)
    paired = jnp.zeros(K, bool)
    newer = []                                     # (chain [K2], used [K2]) of newer steps
    gate0 = jnp.asarray(params.chain_gate, jnp.float32)
    vstep = jnp.asarray(params.obstacle_v_max, jnp.float32) * jnp.asarray(params.dt,
                                                                          jnp.float32)
    broken = jnp.zeros(K, bool)
    for g, (snap, valid) in enumerate(((last, last_valid),) + tuple(older), start=1):
        s_chain = getattr(snap, "chain", None)
        s_chain = jnp.zeros(snap.mask.shape, jnp.int32) if s_chain is None else s_chain
        rows = jnp.asarray(valid, bool) & snap.mask
        for c_new, u_new in newer:             # a chain seen since is not in a gap
            rows = rows & ~jnp.any((s_chain[:, None] == c_new[None, :]) & u_new[None, :],
                                   axis=1)
        d = snap.center[:, None, :] - current.center[None, :, :]           # [K2, K, 2]
        d2 = jnp.sum(d * d, axis=-1)
        gate = gate0 + (g - 1) * vstep
        ok = rows[:, None] & (current.mask & ~paired)[None, :] & (d2 <= gate * gate)
        pair = greedy_one_to_one(jnp.where(ok, -d2, -jnp.inf))             # [K] -> row
        got = pair >= 0
        if g == 1 and params.chain_break != "none":
            broken = _merged_or_split(ok, d2, pair, params.chain_break,
                                      snap.n_points >= params.chain_min_points,
                                      current.n_points >= params.chain_min_points)
        chain = jnp.where(got, s_chain[jnp.clip(pair, 0, snap.mask.shape[0] - 1)], chain)
        paired = paired | got
        newer.append((s_chain, jnp.asarray(valid, bool) & snap.mask))
    chain = jnp.where(paired & ~broken, chain, fresh)
    return jnp.where(current.mask, chain, 0).astype(jnp.int32)


def _merged_or_split(ok, d2, pair, mode, big_prev, big_cur):
    """Which current clusters start a fresh chain although paired (``Params.chain_break``):
    bool ``[K]``. `ok`: the candidate pairs ``[K2, K]`` of the previous step (within the gate),
    `d2` their squared distances, `pair` the greedy pairing ``[K]``; `big_prev` ``[K2]``,
    `big_cur` ``[K]``: clusters of at least ``chain_min_points`` points. A merge: a current
    cluster is the nearest candidate of two or more big previous clusters; a split
    ('merge_split' too): a previous cluster is the nearest candidate of two or more big
    current ones, and both halves start afresh. (A point or two that joins or leaves an
    obstacle's cluster, e.g. a box's far face at a grazing angle, is no other object.)

    Why: where two obstacles meet, one cluster holds both, and the chain it keeps belongs to
    one of them; when they part, whichever half is nearer takes it, often the other obstacle
    (the crossing box of docs/perception.md), whose 'own' motion is then the distance between
    two objects."""
    K2, K = ok.shape
    dist2 = jnp.where(ok, d2, jnp.inf)
    any_r, any_c = jnp.any(ok, axis=1), jnp.any(ok, axis=0)
    near_c = jnp.argmin(dist2, axis=1)                                   # [K2]: nearest current
    merged = jnp.sum((any_r[:, None] & big_prev[:, None]
                      & (near_c[:, None] == jnp.arange(K)[None, :]))
                     .astype(jnp.int32), axis=0) >= 2                    # [K]
    if mode == "merge":
        return merged
    near_r = jnp.argmin(dist2, axis=0)                                   # [K]: nearest previous
    split = jnp.sum((any_c[:, None] & big_cur[:, None]
                     & (near_r[:, None] == jnp.arange(K2)[None, :]))
                    .astype(jnp.int32), axis=0) >= 2                     # [K2]
    return merged | ((pair >= 0) & split[jnp.clip(pair, 0, K2 - 1)])


def partner_present(current, previous, params):
    """Whether each comparison cluster is still there for each current cluster (gap filled
    here, ``Params.reject_present_partner``): bool ``[K2, K]``, True where a valid point of
    the current scan outside cluster k lies within ``present_radius`` of comparison cluster
    k2's centre Z (Eq. 6; it lies on the surface that was seen). Where nothing of the current
    scan is there (moved away, out of view, occluded) it is False: no evidence either way."""
    K = current.mask.shape[0]
    rad = jnp.asarray(params.present_radius, jnp.float32)
    dx = current.points[:, None, 0] - previous.center[None, :, 0]            # [N, K2]
    dy = current.points[:, None, 1] - previous.center[None, :, 1]
    near = (current.valid[:, None] & (dx * dx + dy * dy <= rad * rad)).astype(jnp.int32)
    seg = jnp.where(current.beam_cluster >= 0, current.beam_cluster, K)
    own = jax.ops.segment_sum(near, seg, num_segments=K + 1)[:K]             # [K, K2]
    return (jnp.sum(near, axis=0)[:, None] - own.T) > 0


def _pair_track_ok(current, previous, middle, middle_valid, params):
    """`track_supported` for every pair (comparison k2, current k): bool ``[K2, K]``."""
    K2, K = previous.center.shape[0], current.center.shape[0]
    c = jnp.broadcast_to(current.center[None, :, :], (K2, K, 2)).reshape(K2 * K, 2)
    pc = jnp.broadcast_to(previous.center[:, None, :], (K2, K, 2)).reshape(K2 * K, 2)
    return track_supported(c, pc, middle, middle_valid, params).reshape(K2, K)


def associate(current, previous, prev_valid, params, xi=None, evidence=None, track_ok=None,
              present=None, chain_ok=None):
    """Eq. 12 (with ``Params.association`` other than 'argmax': `association.associate_gated`
    instead): ``(sigma_max [K], assoc [K] int32 (-1: none), delta [K])`` over the used
    comparison clusters; sigma_max = 0 and delta = +inf where there is none.

    The pair matrix is laid out ``[K2, K]`` and reduced over its leading axis: XLA:CPU
    vectorises that along K, and a reduction is stored once, where an unrolled elementwise
    arg-max would be fused (recomputed) into every consumer of the labels.

    `xi`, `evidence` ``[K]`` (Eq. 9 and whether the comparison scan saw any of the cluster's
    points), `track_ok`, `present` and `chain_ok` ``[K2, K]`` (optional): with
    ``gated_one_to_one`` and
    ``assoc_decisive`` only the pairs `pair_labels` calls STATIC or DYNAMIC take part in the
    assignment."""
    sigma, delta = _pair(current.center[None, :, :], current.bbox[None, :, :],
                         previous.center[:, None, :], previous.bbox[:, None, :],
                         current.resolution, params)                       # [K2, K]
    pmask = previous.mask & jnp.asarray(prev_valid, bool)
    if params.association != "argmax":
        choice = sigma
        p_vel, p_dyn = getattr(previous, "velocity", None), getattr(previous, "dynamic", None)
        if params.assoc_predict and p_vel is not None and p_dyn is not None:
            # a comparison cluster that was moving is looked for where it has moved to since
            ahead = previous.center + jnp.where(p_dyn[:, None], p_vel, 0.0) * \
                jnp.asarray(params.T, jnp.float32)
            choice, _ = _pair(current.center[None, :, :], current.bbox[None, :, :],
                              ahead[:, None, :], previous.bbox[:, None, :],
                              current.resolution, params)
        claim = None
        if params.association == "gated_one_to_one" and params.assoc_decisive \
                and xi is not None and evidence is not None:
            lab = pair_labels(sigma, delta, xi, evidence, getattr(previous, "static", None),
                              params, track_ok=track_ok, present=present,
                              chain_ok=chain_ok)
            claim = lab != NEW
        return associate_gated(sigma, delta, pmask, current.mask, current.resolution, params,
                               one_to_one=params.association == "gated_one_to_one",
                               choice=choice, claim=claim)
    s = jnp.where(pmask[:, None], sigma, -jnp.inf)
    any_prev = jnp.any(pmask)
    top = jnp.max(s, axis=0)                                               # Eq. 12
    # arg-max as two plain reductions (the first maximum wins, as in argmax): XLA:CPU runs a
    # variadic (value, index) reduction several times slower
    j = jnp.arange(s.shape[0], dtype=jnp.int32)[:, None]
    assoc = jnp.min(jnp.where(s == top[None, :], j, s.shape[0]), axis=0)
    assoc = jnp.where(assoc < s.shape[0], assoc, 0)                        # all -inf: slot 0
    sig_max = jnp.where(any_prev, top, 0.0)
    d = jnp.min(jnp.where(j == assoc[None, :], delta, jnp.inf), axis=0)
    has = any_prev & current.mask
    return (jnp.where(current.mask, sig_max, 0.0).astype(jnp.float32),
            jnp.where(has, assoc, -1).astype(jnp.int32),
            jnp.where(has, d, jnp.inf).astype(jnp.float32))


def decide(sigma_max, delta, xi, assoc, mask, params, evidence=None):
    """Fig. 4 decision tree, elementwise: int32 labels. Without an associated comparison
    cluster a cluster is new (sigma_max = 0 < theta_s1 in the paper's tree; explicit here so
    that theta_s1 = 0 cannot make it dynamic). `evidence` (bool, optional): whether the
    comparison scan could have seen any of the cluster's points; at the xi leaf a cluster
    without evidence is NEW (it may be structure that has just come into view)."""
    xi_leaf = jnp.where(xi >= params.theta_xi, STATIC, DYNAMIC)
    if evidence is not None:
        xi_leaf = jnp.where(evidence, xi_leaf, NEW)
    label = jnp.where(sigma_max > params.theta_s2, STATIC,
                      jnp.where(sigma_max < params.theta_s1, NEW,
                                jnp.where(delta < params.theta_delta / params.ref_cell,
                                          STATIC, xi_leaf)))
    label = jnp.where(assoc < 0, NEW, label)
    return jnp.where(mask, label, NONE).astype(jnp.int32)


def robot_motion(pose, prev_pose, T):
    """Eqs. 13-15 for the robot: ``(velocity [2], speed [], heading [])`` from its poses T
    seconds apart."""
    d = pose[:2] - prev_pose[:2]                                           # displacement
    v = d / T
    return v, jnp.linalg.norm(d) / T, jnp.arctan2(d[1], d[0])              # Eqs. 14-15


def track_supported(center, prev_center, middle, middle_valid, params):
    """The constant-velocity check of an association (gap filled here, ``motion_gate``).

    A cluster at `center` ``[K, 2]`` associated with `prev_center` ``[K, 2]`` (T earlier)
    moved, if it is one obstacle, through the midpoint at T/2. The association is supported
    unless the scan taken then (`middle`, a `Snapshot` / `Clusters`) could see the midpoint
    (within its window and field of view) and has no cluster centre within ``motion_gate``
    of it (with ``Params.track_halfway``: within ``motion_gate`` of it and nearer to it than
    to either end). Returns bool ``[K]`` (all True without a middle scan or with
    ``motion_gate = 0``).

    Why: Eq. 12 associates every cluster with its best comparison cluster, however poor; an
    obstacle that has just come into view (from behind a wall, or out of range) is paired with
    whatever was nearest T earlier, often another obstacle 1-2 m away, and its 'motion' is the
    distance between two different objects."""
    mid = 0.5 * (center + prev_center)                                      # [K, 2]
    dx = middle.center[:, None, 0] - mid[None, :, 0]                        # [K3, K]
    dy = middle.center[:, None, 1] - mid[None, :, 1]
    gate = jnp.asarray(params.motion_gate, jnp.float32)
    d2 = dx * dx + dy * dy
    ok = middle.mask[:, None] & (d2 <= gate * gate)
    if params.track_halfway:
        # half-way: a wall beside the partner supports any pairing up to 2 x motion_gate long
        # through its own centre, which stays at the partner's place
        def to(c):
            ex = middle.center[:, None, 0] - c[None, :, 0]
            ey = middle.center[:, None, 1] - c[None, :, 1]
            return ex * ex + ey * ey
        ok = ok & (d2 < to(prev_center)) & (d2 < to(center))
    near = jnp.any(ok, axis=0)
    seen = in_view(mid, middle.pose, middle.resolution, params)
    check = jnp.asarray(middle_valid, bool) & (gate > 0)
    return ~check | ~seen | near


def classify(current: Clusters, previous, prev_valid, params, middle=None,
             middle_valid=False, chain=None, chain_past=None, intruding=None) -> Perception:
    """Classify the clusters of a scan and estimate their motion (SPEC §4-5, Fig. 4,
    Eqs. 9-15).

    Args:
      current: `Clusters` of this scan (K slots).
      previous: the comparison scan, taken T seconds earlier on the same grid: a `Snapshot`
        or a `Clusters` (K2 slots).
      prev_valid: bool ``[]``, whether there is one (none: every cluster is NEW).
      params: `Params` (thresholds, ``T``, ``motion_gate``).
      middle: optional `Snapshot` of the scan T/2 earlier; a DYNAMIC cluster whose track it
        contradicts (`track_supported`) is NEW.
      middle_valid: bool ``[]``, whether `middle` holds a scan.
      chain: optional int32 ``[K]``, the current clusters' chain ids (`chain_ids`); a DYNAMIC
        cluster whose partner's chain (``previous.chain``) differs is NEW
        (``Params.chain_young``: where its chain reaches back T).
      chain_past: optional ``(age int32 [K], center float32 [K, 2], surface float32 [K, 2])``,
        the oldest cluster of each current cluster's chain less than T back (`chain_past`;
        ``chain_young = 'chain'`` or 'own').
      intruding: optional bool ``[K]`` (`intrusion`), what shows a chain moved with
        ``chain_override_by = 'intrusion'``.
    Returns:
      `Perception`: labels, association, Eq. 9-12 terms and velocities, ``[K]`` each.

    Pure, jit/vmap-able."""
    prev_valid = jnp.asarray(prev_valid, bool)
    xi, n_obs = coincidence_observed(current, previous, params)              # Eq. 9
    xi = jnp.where(prev_valid, xi, 0.0)
    track_ok = None
    if middle is not None and params.association == "gated_one_to_one" \
            and params.assoc_decisive:
        track_ok = _pair_track_ok(current, previous, middle, middle_valid, params)
    present = partner_present(current, previous, params) if params.reject_present_partner \
        else None
    p_chain = getattr(previous, "chain", None)
    chain_ok = None
    if chain is not None and p_chain is not None:
        chain_ok = p_chain[:, None] == chain[None, :]                        # [K2, K]
        if params.chain_young in ("paper", "chain", "own"):
            # a chain with no cluster T back binds nothing: the paper's partner choice
            reaches = jnp.any(chain_ok & previous.mask[:, None], axis=0) & prev_valid  # [K]
            chain_ok = chain_ok | ~reaches[None, :]
    sigma_max, assoc, delta = associate(current, previous, prev_valid, params, xi=xi,
                                        evidence=n_obs > 0, track_ok=track_ok, present=present,
                                        chain_ok=chain_ok)
    label = decide(sigma_max, delta, xi, assoc, current.mask, params, evidence=n_obs > 0)
    a = jnp.clip(assoc, 0, previous.center.shape[0] - 1)
    partner = previous.center[a]
    if middle is not None:
        ok = track_supported(current.center, partner, middle, middle_valid, params)
        label = jnp.where((label == DYNAMIC) & ~ok, NEW, label)
    p_static = getattr(previous, "static", None)
    if params.reject_static_partner and p_static is not None:
        # the partner was static structure in its own scan: not this obstacle's past
        label = jnp.where((label == DYNAMIC) & p_static[a], NEW, label)
    if present is not None:
        # what was at the partner's place is still there: not this obstacle's past
        label = jnp.where((label == DYNAMIC) & present[a, jnp.arange(a.shape[0])], NEW, label)
    if chain_ok is not None:
        # the partner lies on another chain of step-to-step associations: another object
        on_chain = chain_ok[a, jnp.arange(a.shape[0])]
        label = jnp.where((label == DYNAMIC) & ~on_chain, NEW, label)
    dyn = label == DYNAMIC

    T = jnp.asarray(params.T, jnp.float32)
    disp = _motion_center(current, params) - _motion_center(previous, params)[a]  # Eq. 13
    v_est = disp / T                                                        # Eq. 14
    if params.chain_young == "chain" and chain_past is not None and chain_ok is not None:
        # chain_young = 'chain': a DYNAMIC cluster whose chain does not reach back T moves
        # as its own chain does, over the chain's age (at least T/2), else it is NEW
        age, old, _ = chain_past
        young = dyn & ~reaches
        long_enough = age >= middle_lag(params)
        span = jnp.maximum(age, 1).astype(jnp.float32) * jnp.asarray(params.dt, jnp.float32)
        v_chain = (_motion_center(current, params) - old) / span[:, None]
        v_est = jnp.where((young & long_enough)[:, None], v_chain, v_est)
        label = jnp.where(young & ~long_enough, NEW, label)
        dyn = label == DYNAMIC
    own = jnp.zeros(label.shape, bool)
    if params.chain_young == "own" and chain_past is not None and chain_ok is not None:
        # chain_young = 'own': a cluster whose chain does not reach back T is judged by its own
        # chain (once a comparison scan exists: in an episode's first T all is Fig. 4's
        # NEW): DYNAMIC once the chain is chain_min_age old and has moved theta_delta (the
        # Eq. 12 threshold, here along the chain) at a feasible speed; else NEW (or STATIC
        # where Fig. 4 says so: its points lie on the comparison scan's)
        age, old, surface = chain_past
        dt = jnp.asarray(params.dt, jnp.float32)
        young = current.mask & ~reaches & prev_valid
        min_steps = jnp.maximum(jnp.round(jnp.asarray(params.chain_min_age, jnp.float32) / dt),
                                1.0)
        span = jnp.maximum(age, 1).astype(jnp.float32) * dt
        d_chain = _motion_center(current, params) - old
        moved = jnp.linalg.norm(d_chain, axis=-1)
        v_chain = d_chain / span[:, None]
        # only what could be one obstacle, wholly inside the sensor's reach: a cluster cut
        # by the range limit (or a long stretch of wall) slides as its visible part changes
        K = current.mask.shape[0]
        d_pt = jnp.linalg.norm(current.points - current.pose[None, :2], axis=-1)     # [N]
        seg = jnp.where(current.beam_cluster >= 0, current.beam_cluster, K)
        far = jax.ops.segment_max(jnp.where(current.valid, d_pt, 0.0), seg,
                                  num_segments=K + 1)[:K]
        whole = ((current.radius <= jnp.asarray(params.chain_max_radius, jnp.float32))
                 & (far < jnp.asarray(params.window_radius, jnp.float32)
                    - jnp.asarray(params.chain_edge_m, jnp.float32)))
        whole = whole & (current.n_points >= params.chain_min_points)
        # what was at the chain's old centre is still there (a point of this scan within
        # present_radius of it, as `partner_present` for the comparison partner): the chain
        # slid along structure (a wall's fragment), it did not move
        ex = current.points[:, None, 0] - old[None, :, 0]
        ey = current.points[:, None, 1] - old[None, :, 1]
        pr = jnp.asarray(params.present_radius, jnp.float32)
        still = jnp.any(current.valid[:, None] & (ex * ex + ey * ey < pr * pr), axis=0)  # [K]
        own_ok = (whole & ~still & (age >= min_steps)
                  & (moved >= jnp.asarray(params.theta_delta, jnp.float32))
                  & (moved <= jnp.asarray(params.obstacle_v_max, jnp.float32) * span))
        own = young & own_ok & (label != STATIC)
        label = jnp.where(young & (label != STATIC), jnp.where(own, DYNAMIC, NEW), label)
        if params.chain_override:
            # chain_override: a chain that reaches back T but that Fig. 4 (or a partner rule)
            # does not call DYNAMIC - a slow mover's points coincide with its old ones (the
            # xi leaf), a mover near the robot - is judged by its own chain as well, where
            # this scan shows it gone from its old place and it is not a straight run of
            # points sliding along itself (a wall's visible part)
            if params.chain_override_by == "intrusion":
                # it stands where the scan T/4 back saw free space (`intrusion`)
                gone = (jnp.zeros(current.mask.shape, bool) if intruding is None
                        else intruding)
            else:
                gone = (left_its_place(current, surface, params)
                        & ~slides_along_itself(current, d_chain, params))
            over = current.mask & reaches & prev_valid & own_ok & gone & (label != DYNAMIC)
            label = jnp.where(over, DYNAMIC, label)
            own = own | over
        v_est = jnp.where(own[:, None], v_chain, v_est)
        dyn = label == DYNAMIC
    v_raw = jnp.where(dyn[:, None], v_est, 0.0)                             # Eq. 14
    if params.smooth_motion:
        # along the track: average with the comparison cluster's own estimate when it was
        # dynamic too (an exponential filter with weight 1/2 at interval T)
        p_vel = getattr(previous, "velocity", jnp.zeros_like(previous.center))
        p_dyn = getattr(previous, "dynamic", jnp.zeros(previous.center.shape[:1], bool))
        use = dyn & ~own & p_dyn[a]          # an 'own' chain's partner is not its past
        vel = jnp.where(use[:, None], 0.5 * (v_raw + p_vel[a]), v_raw)
    else:
        vel = v_raw
    speed = jnp.linalg.norm(vel, axis=-1)                                   # Eq. 14
    heading = jnp.where(dyn, jnp.arctan2(vel[:, 1], vel[:, 0]), 0.0)        # Eq. 15, atan2
    rv, rs, rh = robot_motion(current.pose, previous.pose, T)
    return Perception(label=label, assoc=assoc, sigma_max=sigma_max,
                      delta=jnp.where(assoc >= 0, delta, 0.0).astype(jnp.float32), xi=xi,
                      velocity_raw=v_raw.astype(jnp.float32), velocity=vel.astype(jnp.float32),
                      speed=speed.astype(jnp.float32), heading=heading.astype(jnp.float32),
                      robot_velocity=jnp.where(prev_valid, rv, 0.0).astype(jnp.float32),
                      robot_speed=jnp.where(prev_valid, rs, 0.0).astype(jnp.float32),
                      robot_heading=jnp.where(prev_valid, rh, 0.0).astype(jnp.float32),
                      chain=chain, own=own)


def early_lag(params):
    """Steps back to the early-motion scan: ``max(1, round(T / dt) // 4)`` (int32 ``[]``)."""
    return jnp.maximum(comparison_lag(params) // 4, 1)


def intrusion(clusters, prev, prev_valid, params):
    """The clusters that stand where the scan ``early_lag`` steps back saw free space
    (``Params.intrusion``, ``chain_override_by = 'intrusion'``): a point intrudes when it lies
    at least ``intrusion_m`` short of the least range of the three beams of that scan nearest
    its bearing from that scan's pose (a beam with no return reaching ``range_m``; the least of
    three, so that a static surface seen at a grazing angle, or an edge that one beam just
    missed, never intrudes). Nothing static can stand where a beam passed freely; a mover
    entering that space does at once, before Eqs. 10-15 (T s) or early motion (a partner in
    that scan) can say so.

    Args:
      clusters: this scan's `Clusters` (points, valid, beam_cluster, n_points, mask).
      prev: the `classification.Snapshot` ``early_lag`` steps back, with ``ranges``;
      prev_valid: bool ``[]``.
    Returns:
      ``(velocity [K, 2], intruding bool [K])``: a cluster intrudes with at least
      ``intrusion_points`` intruding points and ``intrusion_frac`` of its points; its velocity
      is the mean over those points of their depth into the old free space (capped at
      ``obstacle_v_max`` times the lag) toward the old pose, per second (0 elsewhere).
    """
    f32, i32 = jnp.float32, jnp.int32
    K = clusters.mask.shape[-1]
    N = prev.ranges.shape[-1]
    dt_e = early_lag(params).astype(f32) * jnp.asarray(params.dt, f32)
    px = clusters.points[:, 0] - prev.pose[0]
    py = clusters.points[:, 1] - prev.pose[1]
    d = jnp.sqrt(px * px + py * py)
    step = jnp.deg2rad(jnp.asarray(params.beam_step_deg, f32))
    a = jnp.mod(jnp.arctan2(py, px) - prev.pose[2] - jnp.deg2rad(params.fov_start_deg)
                + 0.5 * step, 2 * np.pi)
    j = jnp.floor(a / step).astype(i32)                  # the old beam nearest the bearing
    inside = j <= N - 1
    old = prev.ranges.astype(f32)
    # a dropped beam (NaN, or -1 as the ring buffer keeps it) passed nowhere
    old = jnp.where(jnp.isnan(old) | (old < 0), 0.0,
                    jnp.minimum(old, jnp.asarray(params.range_m, f32)))
    rho = jnp.minimum(jnp.minimum(old[jnp.clip(j - 1, 0, N - 1)], old[jnp.clip(j, 0, N - 1)]),
                      old[jnp.clip(j + 1, 0, N - 1)])
    hit = (clusters.valid & inside & jnp.asarray(prev_valid, bool)
           & (d < rho - params.intrusion_m))
    seg = jnp.where(clusters.beam_cluster >= 0, clusters.beam_cluster, K)
    n_in = jax.ops.segment_sum(hit.astype(i32), seg, num_segments=K + 1)[:K]
    intr = (clusters.mask & (n_in >= params.intrusion_points)
            & (n_in.astype(f32) >= params.intrusion_frac * clusters.n_points.astype(f32)))
    # each intruding point came at least its depth toward the old pose (capped)
    depth = jnp.minimum(rho - d, params.obstacle_v_max * dt_e)
    inv = jnp.where(d > 0, 1.0 / jnp.where(d > 0, d, 1.0), 0.0)
    wx = jnp.where(hit, -px * inv * depth, 0.0)
    wy = jnp.where(hit, -py * inv * depth, 0.0)
    sx = jax.ops.segment_sum(wx, seg, num_segments=K + 1)[:K]
    sy = jax.ops.segment_sum(wy, seg, num_segments=K + 1)[:K]
    den = jnp.maximum(n_in, 1).astype(f32) * dt_e
    vel = jnp.stack([sx / den, sy / den], -1)
    return jnp.where(intr[:, None], vel, 0.0).astype(f32), intr


def left_its_place(current: Clusters, old, params):
    """Whether this scan shows each cluster gone from the place `old` ``[K, 2]`` (its chain's
    old Eq. 6 centre, on the surface then seen; gap filled here, ``Params.chain_override``):
    bool ``[K]``. Gone where the beams at the old centre's bearing (the nearest and its two
    neighbours) reach more than ``present_radius`` beyond it (seen through: nothing is there
    now), or where the nearest ends on the cluster itself more than ``present_radius`` short
    of it (it has come nearer and stands in front of its old place); False outside the field
    of view. A wall fragment whose visible part slid fails both: the beam ends on the wall,
    at the old centre."""
    N, K = current.valid.shape[0], current.mask.shape[0]
    pose = current.pose
    d = old - pose[None, :2]
    dist = jnp.linalg.norm(d, axis=-1)                                          # [K]
    step = jnp.deg2rad(jnp.asarray(params.beam_step_deg, jnp.float32))
    a = jnp.mod(jnp.arctan2(d[:, 1], d[:, 0]) - pose[2]
                - jnp.deg2rad(jnp.asarray(params.fov_start_deg, jnp.float32)), 2 * jnp.pi)
    idx = jnp.round(a / step).astype(jnp.int32)                                 # SPEC §2 beams
    rho = jnp.where(current.valid, jnp.linalg.norm(current.points - pose[None, :2], axis=-1),
                    jnp.inf)                                                    # [N]
    margin = jnp.asarray(params.present_radius, jnp.float32)
    nb = jnp.clip(idx[:, None] + jnp.arange(-1, 2)[None, :], 0, N - 1)         # [K, 3]
    through = (jnp.all(rho[nb] > dist[:, None] + margin, axis=1)
               & (dist + margin < jnp.asarray(params.window_radius, jnp.float32)))
    b = jnp.clip(idx, 0, N - 1)
    ahead = (current.beam_cluster[b] == jnp.arange(K)) & (rho[b] < dist - margin)
    return (idx <= N - 1) & (through | ahead)


def slides_along_itself(current: Clusters, d, params):
    """Whether each cluster is a straight run of points (its spread across the principal axis
    of its points under ``slide_thick_m``) displaced along that axis (|cos| of the angle between
    `d` ``[K, 2]`` and the axis above ``slide_cos``): what the visible part of a wall does as
    the view of it changes. bool ``[K]``."""
    K = current.mask.shape[0]
    seg = jnp.where(current.beam_cluster >= 0, current.beam_cluster, K)
    w = (current.valid & (current.beam_cluster >= 0)).astype(jnp.float32)
    rel = current.points - current.center[jnp.clip(current.beam_cluster, 0, K - 1)]  # [N, 2]
    x, y = rel[:, 0], rel[:, 1]

    def total(v):
        return jax.ops.segment_sum(v * w, seg, num_segments=K + 1)[:K]

    n = jnp.maximum(total(jnp.ones_like(x)), 1.0)
    mx, my = total(x) / n, total(y) / n
    sxx = total(x * x) / n - mx * mx
    syy = total(y * y) / n - my * my
    sxy = total(x * y) / n - mx * my
    half = 0.5 * (sxx + syy)
    lam_min = jnp.maximum(half - jnp.sqrt(jnp.maximum(half * half - (sxx * syy - sxy * sxy),
                                                      0.0)), 0.0)
    ang = 0.5 * jnp.arctan2(2.0 * sxy, sxx - syy)                               # principal axis
    dn = jnp.linalg.norm(d, axis=-1)
    cos = jnp.abs(d[:, 0] * jnp.cos(ang) + d[:, 1] * jnp.sin(ang)) / jnp.maximum(dn, 1e-6)
    return ((jnp.sqrt(lam_min) < jnp.asarray(params.slide_thick_m, jnp.float32))
            & (cos > jnp.asarray(params.slide_cos, jnp.float32)))


def classify_from_history(current: Clusters, history: History, params, intruding=None):
    """`classify` against the ring buffer: the scan T earlier as comparison, the one T/2
    earlier for the track check. Returns ``(Perception, bool [] whether a comparison
    existed)``; the buffer is not pushed. `intruding`: `intrusion`'s flags for `current`
    where the caller has them (computed here otherwise, where the override needs them)."""
    prev, prev_ok = history_get(history, comparison_lag(params))
    mid, mid_ok = history_get(history, middle_lag(params))
    chain = past = None
    if params.assoc_chain:
        last, last_ok = history_get(history, 1)
        older = tuple(history_get(history, g) for g in range(2, params.chain_gap + 1))
        chain = chain_ids(current, last, last_ok, history.count, params, older=older)
        if params.chain_young in ("chain", "own"):
            past = chain_past(current.mask, chain, history, params,
                              n_points=current.n_points if params.chain_young == "own"
                              else None)
    if (params.chain_override and params.chain_override_by == "intrusion"
            and intruding is None):
        intruding = intrusion_from_history(current, history, params)[1]
    return classify(current, prev, prev_ok, params, middle=mid, middle_valid=mid_ok,
                    chain=chain, chain_past=past, intruding=intruding), prev_ok


def intrusion_from_history(current: Clusters, history: History, params):
    """`intrusion` of `current` against the ring buffer before this scan's push (the scan
    early_lag steps back is early_lag pushes ago): ``(velocity [K, 2], intruding [K])``."""
    snap_e, ok_e = history_get(history, early_lag(params))
    return intrusion(current, snap_e, ok_e, params)


def chain_past(mask, chain, history: History, params, n_points=None):
    """The oldest cluster of each current cluster's chain among the scans 1 .. T/dt - 1 steps
    back: ``(age int32 [K], center float32 [K, 2], surface float32 [K, 2])`` (age in steps,
    0 and centres 0 where the chain has no earlier cluster; center: the one motion is measured
    between, Eq. 6 or the fitted one; surface: its Eq. 6 centre). `mask`, `chain`: the
    current clusters' ``[K]``. With `n_points` (the current clusters' ``[K]``), only a view
    of comparable size counts: at least
    ``n_points / chain_view_ratio`` points (an obstacle coming into view shows a growing
    part of itself, whose centre is not yet its centre)."""
    lag = comparison_lag(params)
    snaps = history.snaps
    L, K2 = history.filled.shape[0], snaps.mask.shape[-1]
    # every buffered scan at once (one [K, L, K2] comparison, not L gathers): slot i holds
    # the scan pushed g = (head - i) mod L pushes ago (1 .. L)
    g = jnp.mod(history.head - jnp.arange(L, dtype=jnp.int32) - 1, L) + 1          # [L]
    ok = history.filled & (g < lag)                                                 # [L]
    m = ((snaps.chain[None] == chain[:, None, None]) & snaps.mask[None]
         & mask[:, None, None] & ok[None, :, None])                                 # [K, L, K2]
    if n_points is not None:
        ratio = jnp.asarray(params.chain_view_ratio, jnp.float32)
        m = m & (snaps.n_points[None].astype(jnp.float32) * ratio
                 >= n_points[:, None, None].astype(jnp.float32))
    # the oldest scan with a member, and in it the first such slot
    score = jnp.where(m, g[None, :, None] * (K2 + 1) + (K2 - jnp.arange(K2)), -1)
    best = jnp.argmax(score.reshape(score.shape[0], L * K2), axis=1)
    hit = jnp.any(m, axis=(1, 2))
    age = jnp.where(hit, g[best // K2], 0).astype(jnp.int32)
    centers = _motion_center(snaps, params)                                         # [L, K2, 2]
    old = jnp.where(hit[:, None], centers[best // K2, best % K2], 0.0).astype(jnp.float32)
    surface = jnp.where(hit[:, None], snaps.center[best // K2, best % K2], 0.0)
    return age, old, surface.astype(jnp.float32)
