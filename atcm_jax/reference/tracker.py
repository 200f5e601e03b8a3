"""Reference Kalman tracker (see `atcm_jax.tracker`): plain loops over tracks and
clusters, float64. Tracks are a list of dicts (alive, x [4], P [4, 4], updates, misses), one
per slot."""
from __future__ import annotations

import math

import numpy as np

__all__ = ["tracks_init_ref", "track_step_ref"]

_DYNAMIC = 2


def tracks_init_ref(params) -> list:
    return [dict(alive=False, x=np.zeros(4), P=np.eye(4), updates=0, misses=0)
            for _ in range(params.max_tracks)]


def track_step_ref(tracks, clus, perc, params):
    """One step: returns (tracks, velocity [K, 2], speed [K], heading [K], track [K], tie).
    `clus`: dict with mask, center (and fit_center); `perc`: dict with label, velocity,
    velocity_raw. `tie`: a gating or greedy decision within rounding distance of its
    boundary."""
    f = lambda v: float(np.float32(v))                     # noqa: E731
    dt, q, r = f(params.dt), f(params.track_q), f(params.track_r)
    gate, sv = f(params.track_gate), f(params.track_v0_std)
    K = len(clus["mask"])
    M = len(tracks)
    z = np.asarray(clus.get("fit_center", clus["center"]), float)
    dyn = [bool(clus["mask"][k]) and perc["label"][k] == _DYNAMIC for k in range(K)]
    F = np.eye(4)
    F[0, 2] = F[1, 3] = dt
    Q = np.zeros((4, 4))
    Q[0, 0] = Q[1, 1] = q * q * dt ** 3 / 3
    Q[0, 2] = Q[2, 0] = Q[1, 3] = Q[3, 1] = q * q * dt ** 2 / 2
    Q[2, 2] = Q[3, 3] = q * q * dt
    new = []
    for t in tracks:
        x = F @ t["x"]
        P = F @ t["P"] @ F.T + Q
        new.append(dict(alive=t["alive"], x=x, P=P, updates=t["updates"], misses=t["misses"]))
    # gated candidates, greedy nearest first (ties: lowest track slot, then cluster slot)
    tie = False
    pairs = []
    for m in range(M):
        if not new[m]["alive"]:
            continue
        for k in range(K):
            if not dyn[k]:
                continue
            d2 = (new[m]["x"][0] - z[k][0]) ** 2 + (new[m]["x"][1] - z[k][1]) ** 2
            if abs(math.sqrt(d2) - gate) < 1e-4:
                tie = True
            if d2 <= gate * gate:
                pairs.append((d2, m, k))
    pairs.sort()
    for a, b in zip(pairs, pairs[1:]):
        if abs(a[0] - b[0]) < 1e-6:
            tie = True
    used_m, assoc = set(), [-1] * K
    for d2, m, k in pairs:
        if m in used_m or assoc[k] >= 0:
            continue
        used_m.add(m)
        assoc[k] = m
    for k in range(K):
        m = assoc[k]
        if m < 0:
            continue
        t = new[m]
        S = t["P"][:2, :2] + r * r * np.eye(2)
        G = t["P"][:, :2] @ np.linalg.inv(S)
        t["x"] = t["x"] + G @ (z[k] - t["x"][:2])
        t["P"] = (np.eye(4) - G @ np.eye(2, 4)) @ t["P"]
        t["updates"] += 1
    for m in range(M):
        if m in used_m:
            new[m]["misses"] = 0
        else:
            new[m]["misses"] += 1
        if new[m]["misses"] > int(params.track_max_misses):
            new[m]["alive"] = False
    track = list(assoc)
    free = [m for m in range(M) if not new[m]["alive"]]
    born = [k for k in range(K) if dyn[k] and assoc[k] < 0]
    for k, m in zip(born, free):
        P0 = np.diag([r * r, r * r, sv * sv, sv * sv])
        new[m] = dict(alive=True, x=np.array([z[k][0], z[k][1], *perc["velocity_raw"][k]], float),
                      P=P0, updates=0, misses=0)
        track[k] = m
    vel = np.array(perc["velocity"], float)
    for k in range(K):
        m = assoc[k]
        if m >= 0 and new[m]["updates"] >= int(params.track_min_updates):
            vel[k] = new[m]["x"][2:]
    speed = np.hypot(vel[:, 0], vel[:, 1])
    heading = np.array([math.atan2(vel[k][1], vel[k][0]) if dyn[k] else 0.0 for k in range(K)])
    return new, vel, speed, heading, np.array(track), tie
