"""A constant-velocity Kalman tracker beside the paper's Eqs. 13-15 (issue 17,
``Params.tracker = 'kalman'``), as ROS's obstacle_detector tracks circles. Shapes for one robot
(``M = max_tracks`` track slots, ``K`` cluster slots); fixed size with masks.

Every control step (dt apart), after the classification:

1. predict every live track with the constant-velocity model (state (x, y, vx, vy), white
   acceleration noise of spectral density ``track_q``^2);
2. associate the clusters labelled DYNAMIC with the live tracks: a pair is a candidate when
   the cluster's centre (`Clusters.fit_center`) lies within ``track_gate`` of the track's
   predicted position; pairs are taken greedily, nearest first, one-to-one
   (`association.greedy_one_to_one`);
3. update each matched track with its cluster's centre (measurement noise ``track_r``);
4. birth: a DYNAMIC cluster without a track starts one in a free slot (lowest cluster slot
   first into the lowest free slot), at its centre with the Eq. 13-14 velocity;
5. death: a track not updated for more than ``track_max_misses`` steps is freed.

A DYNAMIC cluster matched to a track that has had at least ``track_min_updates`` updates
takes the track's velocity (speed and heading by Eqs. 14-15 from it); others keep the paper's
Eq. 13 estimate. Labels are not changed. Why: Eq. 13 is a two-point finite difference over T,
so any error in either centre (the visible part changes, a split, a mis-association) goes
into the estimate whole; the filter averages many scans and rejects a jump beyond its gate.
"""
from __future__ import annotations

import chex
import jax.numpy as jnp

from .association import greedy_one_to_one

__all__ = ["Tracks", "tracks_init", "track_step"]

_DYNAMIC = 2


@chex.dataclass(frozen=True)
class Tracks:
    """alive bool ``[M]``; x float32 ``[M, 4]`` (x, y, vx, vy; m, m/s); P float32
    ``[M, 4, 4]`` covariance; updates int32 ``[M]`` (measurements taken); misses int32 ``[M]``
    (steps since the last one)."""

    alive: chex.Array
    x: chex.Array
    P: chex.Array
    updates: chex.Array
    misses: chex.Array


def tracks_init(params) -> Tracks:
    M = params.max_tracks
    return Tracks(alive=jnp.zeros(M, bool), x=jnp.zeros((M, 4), jnp.float32),
                  P=jnp.tile(jnp.eye(4, dtype=jnp.float32), (M, 1, 1)),
                  updates=jnp.zeros(M, jnp.int32), misses=jnp.zeros(M, jnp.int32))


def _predict(x, P, dt, q):
    """Constant velocity over dt; discrete white-acceleration noise
    q^2 [[dt^3/3, dt^2/2], [dt^2/2, dt]] per axis."""
    F = jnp.eye(4, dtype=jnp.float32).at[0, 2].set(dt).at[1, 3].set(dt)
    q2 = q * q
    a, b, c = q2 * dt ** 3 / 3, q2 * dt ** 2 / 2, q2 * dt
    Q = jnp.zeros((4, 4), jnp.float32)
    Q = Q.at[0, 0].set(a).at[1, 1].set(a).at[0, 2].set(b).at[2, 0].set(b)
    Q = Q.at[1, 3].set(b).at[3, 1].set(b).at[2, 2].set(c).at[3, 3].set(c)
    x1 = x @ F.T
    P1 = jnp.einsum("ij,mjk,lk->mil", F, P, F) + Q[None]
    return x1, P1


def _update(x, P, z, r):
    """Kalman update of every track with measurement z ``[M, 2]`` of its position (H = [I 0],
    noise r^2 I); the 2 x 2 innovation covariance is inverted in closed form."""
    S00 = P[:, 0, 0] + r * r
    S11 = P[:, 1, 1] + r * r
    S01 = P[:, 0, 1]
    det = S00 * S11 - S01 * S01
    inv = jnp.stack([jnp.stack([S11, -S01], -1), jnp.stack([-S01, S00], -1)], -2) / det[:, None,
                                                                                          None]
    PHt = P[:, :, :2]                                                      # [M, 4, 2]
    G = jnp.einsum("mij,mjk->mik", PHt, inv)                                # gain [M, 4, 2]
    innov = z - x[:, :2]
    x1 = x + jnp.einsum("mij,mj->mi", G, innov)
    P1 = P - jnp.einsum("mij,mkj->mik", G, PHt)                            # (I - G H) P
    P1 = 0.5 * (P1 + jnp.swapaxes(P1, 1, 2))
    return x1, P1


def track_step(tracks: Tracks, clusters, perception, params):
    """One tracker step (see the module doc). Returns ``(Tracks, Perception, track [K])``: the
    tracks after the step, the perception with the tracked velocities of the DYNAMIC clusters
    that have a mature track, and each cluster's track slot (-1 none)."""
    M = tracks.alive.shape[0]
    f32 = jnp.float32
    dt = jnp.asarray(params.dt, f32)
    q = jnp.asarray(params.track_q, f32)
    r = jnp.asarray(params.track_r, f32)
    z = getattr(clusters, "fit_center", None)
    z = clusters.center if z is None else z                                # [K, 2]
    dyn = clusters.mask & (perception.label == _DYNAMIC)

    x, P = _predict(tracks.x, tracks.P, dt, q)
    dx = x[:, None, 0] - z[None, :, 0]
    dy = x[:, None, 1] - z[None, :, 1]
    d2 = dx * dx + dy * dy                                                 # [M, K]
    gate = jnp.asarray(params.track_gate, f32)
    ok = tracks.alive[:, None] & dyn[None, :] & (d2 <= gate * gate)
    assoc = greedy_one_to_one(jnp.where(ok, -d2, -jnp.inf))                # [K] -> track
    hit = jnp.zeros(M, bool).at[jnp.where(assoc >= 0, assoc, M)].set(True, mode="drop")
    zm = jnp.zeros((M, 2), f32).at[jnp.where(assoc >= 0, assoc, M)].set(z, mode="drop")
    xu, Pu = _update(x, P, zm, r)
    x = jnp.where(hit[:, None], xu, x)
    P = jnp.where(hit[:, None, None], Pu, P)
    updates = jnp.where(hit, tracks.updates + 1, tracks.updates)
    misses = jnp.where(hit, 0, tracks.misses + 1)
    alive = tracks.alive & (misses <= params.track_max_misses)

    # births: the n-th unmatched dynamic cluster into the n-th free slot
    born = dyn & (assoc < 0)
    c_rank = jnp.cumsum(born.astype(jnp.int32)) - 1                        # [K]
    free = ~alive
    s_rank = jnp.cumsum(free.astype(jnp.int32)) - 1                        # [M]
    match = born[None, :] & free[:, None] & (c_rank[None, :] == s_rank[:, None])   # [M, K]
    new = jnp.any(match, axis=1)
    src = jnp.argmax(match, axis=1)
    sv = jnp.asarray(params.track_v0_std, f32)
    x0 = jnp.concatenate([z[src], perception.velocity_raw[src]], -1)
    P0 = jnp.zeros((M, 4, 4), f32)
    P0 = P0.at[:, 0, 0].set(r * r).at[:, 1, 1].set(r * r).at[:, 2, 2].set(sv * sv) \
        .at[:, 3, 3].set(sv * sv)
    x = jnp.where(new[:, None], x0, x)
    P = jnp.where(new[:, None, None], P0, P)
    updates = jnp.where(new, 0, updates)
    misses = jnp.where(new, 0, misses)
    alive = alive | new
    slot_of = jnp.where(jnp.any(match, axis=0), jnp.argmax(match, axis=0), -1)
    track = jnp.where(assoc >= 0, assoc, slot_of).astype(jnp.int32)

    tr = jnp.clip(assoc, 0, M - 1)
    mature = (assoc >= 0) & (updates[tr] >= params.track_min_updates)
    vel = jnp.where(mature[:, None], x[tr, 2:], perception.velocity)
    speed = jnp.sqrt(vel[:, 0] ** 2 + vel[:, 1] ** 2)                       # Eq. 14
    heading = jnp.where(dyn, jnp.arctan2(vel[:, 1], vel[:, 0]), 0.0)        # Eq. 15
    out = perception.replace(velocity=vel.astype(f32), speed=speed.astype(f32),
                             heading=heading.astype(f32))
    return (Tracks(alive=alive, x=x.astype(f32), P=P.astype(f32), updates=updates.astype(jnp.int32),
                   misses=misses.astype(jnp.int32)), out, track)
