"""Reference perception (SPEC §3–§5): clustering, descriptors, coincidence, association,
classification, motion, and the perception-quality measures, in plain loops over beams,
clusters and point pairs, straight from the equations. Float64 throughout; integer
quantities exact (the coincidence is computed with `fractions.Fraction`).

A cluster is described by a dict of plain NumPy arrays with the same names and meanings as
`atcm_jax.clustering.Clusters` (``valid, beam_cluster, point_cell, mask, center, bbox,
n_points, radius, pose, resolution, overflow``). The comparison scan is read through its point
cells (``valid``, ``point_cell``), the obvious O(N^2) way, instead of the JAX raster.

Float32 inputs can sit on a decision boundary that float32 and float64 decide differently (a
point on a cell face, two beams exactly at the break distance, two equal correlations). The
functions report such places in ``*_tie`` entries (within `TIE_TOL`), so that tests can tell a
rounding disagreement from a bug.
"""
from __future__ import annotations

import collections
import math
from fractions import Fraction

import numpy as np

from .scan import beam_angles_ref, beam_to_world_ref

__all__ = ["cluster_scan_ref", "coincidence_tau_ref", "coincidence_ref", "spatial_correlation_ref",
           "classify_ref", "chain_ids_ref", "chain_past_ref", "robot_motion_ref", "cluster_truth_ref", "perception_quality_ref",
           "CELL_NUDGE_REF", "TIE_TOL", "STATIC_REF", "NEW_REF", "DYNAMIC_REF", "NONE_REF"]

CELL_NUDGE_REF = 1e-2     # Eq. 2 evaluated this many cells beyond the hit along the beam
TIE_TOL = 1e-5            # (relative) distance to a decision boundary reported as a tie
CELL_TIE_TOL = 1e-5       # distance (cells) of a point to a cell face reported as a tie
STATIC_REF, NEW_REF, DYNAMIC_REF, NONE_REF = 0, 1, 2, -1


def _f(v):
    return float(np.float32(v))


# ----------------------------------------------------------------------- clustering ------
def cluster_scan_ref(ranges, pose, origin, resolution, params, max_clusters=None):
    """Eqs. 3, 6, 7 and the cluster radius, beam by beam. `max_clusters` overrides K."""
    K = params.max_clusters if max_clusters is None else max_clusters
    N = params.n_beams
    r = _f(resolution)
    ox, oy = (_f(v) for v in np.asarray(origin))
    pose = [_f(v) for v in np.asarray(pose)]
    rho = [_f(v) for v in np.asarray(ranges)]
    alpha = beam_angles_ref(params)
    dphi = math.radians(_f(params.beam_step_deg))
    lam, theta0 = _f(params.lam), _f(params.theta0)
    rw_m = float(params.window_radius)

    valid = [math.isfinite(p) and p < rw_m for p in rho]
    pts = [beam_to_world_ref(pose, rho[i], alpha[i]) if valid[i] else None for i in range(N)]

    # Eq. 3: walk the beams; a new cluster when the gap exceeds Theta_i, or after an invalid beam
    runs, cur = [], None
    break_tie = [False] * N
    for i in range(N):
        if not valid[i]:
            cur = None
            continue
        if cur is not None:
            gap = math.dist(pts[i], pts[i - 1])
            theta = lam * rho[i] * math.sin(dphi) + theta0
            if abs(gap - theta) <= TIE_TOL * max(theta, 1e-9):
                break_tie[i] = True
            if gap > theta:
                cur = None
        if cur is None:
            cur = [i]
            runs.append(cur)
        else:
            cur.append(i)

    runs = [c for c in runs if len(c) >= int(params.min_points)]
    n_runs = len(runs)
    # keep the K largest (ties: first in beam order), then number them in beam order
    order = sorted(range(n_runs), key=lambda j: (-len(runs[j]), runs[j][0]))
    kept = sorted((runs[j] for j in order[:K]), key=lambda c: c[0])
    overflow = max(n_runs - K, 0)

    # Eq. 2 (just beyond the hit along the beam, see atcm_jax.clustering)
    point_cell = np.zeros((N, 2), np.int64)
    cell_tie = [False] * N
    for i in range(N):
        if not valid[i]:
            continue
        x, y = beam_to_world_ref(pose, rho[i] + CELL_NUDGE_REF * r, alpha[i])
        u, v = (x - ox) / r + 0.5, (y - oy) / r + 0.5
        point_cell[i] = (math.floor(u), math.floor(v))
        if min(abs(u - round(u)), abs(v - round(v))) < CELL_TIE_TOL:
            cell_tie[i] = True

    beam_cluster = np.full(N, -1, np.int64)
    mask = np.zeros(K, bool)
    center = np.zeros((K, 2))
    bbox = np.zeros((K, 4), np.int64)
    n_points = np.zeros(K, np.int64)
    radius = np.zeros(K)
    for k, members in enumerate(kept):
        mask[k] = True
        n_points[k] = len(members)
        for i in members:
            beam_cluster[i] = k
        a_bar = sum(alpha[i] for i in members) / len(members)             # Eq. 6
        r_bar = sum(rho[i] for i in members) / len(members)
        center[k] = beam_to_world_ref(pose, r_bar, a_bar)                  # Eq. 1
        xs = [point_cell[i][0] for i in members]
        ys = [point_cell[i][1] for i in members]
        bbox[k] = (min(xs), max(xs), min(ys), max(ys))                     # Eq. 7
        radius[k] = max(max(math.dist(pts[i], center[k]) for i in members), r / 2)
    points = np.array([p if p is not None else (0.0, 0.0) for p in pts], float)
    fit_center, fit_tie = center.copy(), np.zeros(K, bool)
    if getattr(params, "center_fit", "polar") == "circle":
        for k, members in enumerate(kept):
            fit_center[k], fit_tie[k] = circle_fit_ref([pts[i] for i in members], center[k],
                                                       pose, params)
    return dict(valid=np.array(valid), beam_cluster=beam_cluster, point_cell=point_cell,
                points=points, fit_center=fit_center, fit_tie=fit_tie,
                mask=mask, center=center, bbox=bbox, n_points=n_points, radius=radius,
                pose=np.array(pose), resolution=r, overflow=overflow,
                runs=[list(c) for c in kept], n_runs=n_runs,
                cell_tie=np.array(cell_tie), break_tie=np.array(break_tie))


def circle_fit_ref(pts, center, pose, params):
    """Issue 17: the algebraic (Kasa) circle fit of one cluster's points, or `center` (Eq. 6)
    where it is unusable (see atcm_jax.circlefit). Returns (centre, near-boundary tie)."""
    n = len(pts)
    mx = sum(p[0] for p in pts) / n
    my = sum(p[1] for p in pts) / n
    u = [p[0] - mx for p in pts]
    v = [p[1] - my for p in pts]
    suu = sum(a * a for a in u)
    svv = sum(b * b for b in v)
    suv = sum(a * b for a, b in zip(u, v))
    ru = 0.5 * (sum(a ** 3 for a in u) + sum(a * b * b for a, b in zip(u, v)))
    rv = 0.5 * (sum(b ** 3 for b in v) + sum(b * a * a for a, b in zip(u, v)))
    det = suu * svv - suv * suv
    tr = suu + svv
    if n < int(params.fit_min_points) or not det > 1e-6 * tr * tr:
        return np.asarray(center, float), abs(det - 1e-6 * tr * tr) <= 1e-3 * tr * tr
    a = (svv * ru - suv * rv) / det
    b = (suu * rv - suv * ru) / det
    rad = math.sqrt(a * a + b * b + tr / n)
    rmax = _f(params.fit_radius_max)
    beyond = a * (mx - pose[0]) + b * (my - pose[1])
    # the fit's decision boundaries, reported within a float32-sized margin
    tie = (abs(rad - rmax) <= 1e-3 * rmax or abs(beyond) <= 1e-4 * (abs(a) + abs(b)) * rmax
           or abs(det - 1e-6 * tr * tr) <= 1e-3 * tr * tr)
    if rad > rmax or not beyond > 0:
        return np.asarray(center, float), tie
    return np.array([mx + a, my + b]), tie


# ----------------------------------------------------------------------- coincidence -----
def _overlap(c1, c2):
    """Cells shared by two 3x3 templates centred on cells c1, c2."""
    return max(0, 3 - abs(c1[0] - c2[0])) * max(0, 3 - abs(c1[1] - c2[1]))


def coincidence_tau_ref(cur, comp):
    """Eq. 8 tau_i for each beam of a kept cluster of `cur` (0 elsewhere), against every valid
    point of the comparison scan `comp` whose cell lies in S_k(t)."""
    N = len(cur["beam_cluster"])
    comp_cells = {tuple(int(v) for v in comp["point_cell"][j]) for j in range(len(comp["valid"]))
                  if comp["valid"][j]}          # a set: several points in one cell count once
    tau = np.zeros(N, np.int64)
    for k in range(len(cur["mask"])):
        if not cur["mask"][k]:
            continue
        x0, x1, y0, y1 = cur["bbox"][k]
        in_s = [c for c in comp_cells if x0 <= c[0] <= x1 and y0 <= c[1] <= y1]  # in S_k(t)
        for i in range(N):
            if cur["beam_cluster"][i] == k:
                tau[i] = max((_overlap(cur["point_cell"][i], c) for c in in_s), default=0)
    return tau


def in_view_ref(x, y, pose, r, params):
    """Point (x, y) within rw r of `pose` and inside its field of view (no occlusion)."""
    qx, qy, qth = (float(v) for v in pose)
    lo = math.radians(_f(params.fov_start_deg))
    width = math.radians(_f(params.beam_step_deg) * (params.n_beams - 1))
    dx, dy = x - qx, y - qy
    if math.hypot(dx, dy) >= float(params.window_radius):
        return False
    rel = (math.atan2(dy, dx) - qth - lo) % (2 * math.pi)     # angle past beam 0
    return rel <= width + 1e-12 or width >= 2 * math.pi


def observable_ref(cur, comp, params):
    """Points of `cur` inside the comparison scan's window and field of view (no occlusion)."""
    r = float(cur["resolution"])
    out = np.zeros(len(cur["valid"]), bool)
    for i in range(len(out)):
        if cur["valid"][i]:
            out[i] = in_view_ref(cur["points"][i][0], cur["points"][i][1], comp["pose"], r,
                                 params)
    return out


def track_supported_ref(center, prev_center, mid, r, params):
    """The track check for one association: (supported, near-tie). `mid`: the scan T/2
    earlier (dict with pose, mask, center) or None."""
    gate = _f(params.motion_gate)
    if mid is None or gate <= 0:
        return True, False
    mx = 0.5 * (center[0] + prev_center[0])
    my = 0.5 * (center[1] + prev_center[1])
    if not in_view_ref(mx, my, mid["pose"], r, params):
        return True, False
    tie = False
    cands = []
    for k in range(len(mid["mask"])):
        if not mid["mask"][k]:
            continue
        c = mid["center"][k]
        d = math.hypot(c[0] - mx, c[1] - my)
        if getattr(params, "track_halfway", False):
            # nearer the midpoint than either end of the motion (squared, as the JAX code)
            ends = [(c[0] - e[0]) ** 2 + (c[1] - e[1]) ** 2 for e in (prev_center, center)]
            if any(abs(d * d - e) < TIE_TOL for e in ends) and d <= gate + TIE_TOL:
                tie = True
            if not all(d * d < e for e in ends):
                continue
        cands.append(d)
    best = min(cands, default=math.inf)
    return best <= gate, tie or abs(best - gate) < TIE_TOL


def coincidence_observed_ref(cur, comp, params):
    """Eq. 9 over the observable points only: (xi [K], exact Fractions, n_observed [K])."""
    tau = coincidence_tau_ref(cur, comp)
    obs = observable_ref(cur, comp, params)
    K = len(cur["mask"])
    xi, exact, n_obs = np.zeros(K), [Fraction(0)] * K, np.zeros(K, np.int64)
    for k in range(K):
        if not cur["mask"][k]:
            continue
        members = [i for i in range(len(tau)) if cur["beam_cluster"][i] == k and obs[i]]
        n_obs[k] = len(members)
        if members:
            exact[k] = sum(Fraction(int(tau[i]), 9) for i in members) / len(members)
            xi[k] = float(exact[k])
    return xi, exact, n_obs


def coincidence_ref(cur, comp):
    """Eq. 9: xi_k = mean zeta_i, zeta_i = tau_i / 9; returns (xi [K] float, exact Fractions)."""
    tau = coincidence_tau_ref(cur, comp)
    K = len(cur["mask"])
    xi = np.zeros(K)
    exact = [Fraction(0)] * K
    for k in range(K):
        if not cur["mask"][k]:
            continue
        members = [i for i in range(len(tau)) if cur["beam_cluster"][i] == k]
        exact[k] = sum(Fraction(int(tau[i]), 9) for i in members) / len(members)
        xi[k] = float(exact[k])
    return xi, exact


# ---------------------------------------------------------------------- classification ---
def spatial_correlation_ref(c1, b1, c2, b2, resolution, params):
    """Eqs. 10-11 for one pair: (sigma, delta in cells)."""
    delta = math.dist(c1, c2) / resolution
    w = max(0, min(b1[1], b2[1]) - max(b1[0], b2[0]) + 1)
    h = max(0, min(b1[3], b2[3]) - max(b1[2], b2[2]) + 1)
    inter = w * h
    a1 = (b1[1] - b1[0] + 1) * (b1[3] - b1[2] + 1)
    a2 = (b2[1] - b2[0] + 1) * (b2[3] - b2[2] + 1)
    eta = 1.0 - inter / (a1 + a2 - inter)
    sigma = _f(params.gamma_delta) / (delta + 1) + _f(params.gamma_eta) / (eta + 1)
    return sigma, delta


def partner_present_ref(cur, prev_center, k, params):
    """`classification.partner_present` for one pair: (a valid point of `cur` outside cluster
    k lies within present_radius of `prev_center`, whether one is near that radius)."""
    rad = _f(params.present_radius)
    best = math.inf
    for i in range(len(cur["valid"])):
        if cur["valid"][i] and cur["beam_cluster"][i] != k:
            best = min(best, math.hypot(float(cur["points"][i][0]) - prev_center[0],
                                        float(cur["points"][i][1]) - prev_center[1]))
    return best <= rad, abs(best - rad) < 1e-4


def _merged_or_split_ref(cand, pair, mode, big_prev, big_cur):
    """`classification._merged_or_split`: the current slots that start a fresh chain although
    paired with the previous step, and whether a nearest choice was near a tie. `cand`: the
    pairs ``(d, j, k)`` within the gate; `pair`: current slot -> (1, previous slot);
    `big_prev`, `big_cur`: the slots with at least chain_min_points points."""
    tie = False
    near_c, near_r = {}, {}                    # previous j -> (d, k); current k -> (d, j)
    for d, j, k in cand:
        for tab, a, b in ((near_c, j, k), (near_r, k, j)):
            if a in tab and abs(tab[a][0] - d) < TIE_TOL * max(d, 1e-9) and tab[a][1] != b:
                tie = True
            if a not in tab or d < tab[a][0] or (d == tab[a][0] and b < tab[a][1]):
                tab[a] = (d, b)
    n_c = collections.Counter(k for j, (_, k) in near_c.items() if j in big_prev)
    broken = {k for k, n in n_c.items() if n >= 2}
    if mode == "merge_split":
        n_r = collections.Counter(j for k, (_, j) in near_r.items() if k in big_cur)
        broken |= {k for k, (g, j) in pair.items() if g == 1 and n_r[j] >= 2}
    return broken, tie


def chain_ids_ref(cur, last, last_valid, count, params, older=()):
    """`classification.chain_ids`: (chain id per slot of `cur` (0 unused), whether a choice was
    near a tie). `last`: the previous control step's clusters with their ``chain``. Pairs
    within chain_gate (centre distance, Eq. 6 centres) are taken nearest first, ties: lowest
    previous slot, then lowest current slot; each previous and current cluster once.
    `older`: ``[(clusters with chain, valid), ...]`` of 2, 3, ... steps back: the clusters
    still unpaired are then paired, the same way, with the clusters g steps back whose chain
    is in none of the g - 1 newer steps, within chain_gate + (g - 1) obstacle_v_max dt."""
    K = len(cur["mask"])
    gate0 = _f(params.chain_gate)
    vstep = _f(params.obstacle_v_max) * _f(params.dt)
    tie = False
    broken = set()                             # paired, but a merge or split: a fresh chain
    pair = {}                                  # current slot -> (g, slot g steps back)
    seen = set()                               # chains of the newer steps
    steps = [(last, last_valid)] + list(older)
    for g, (snap, valid) in enumerate(steps, start=1):
        K2 = len(snap["mask"])
        gate = gate0 + (g - 1) * vstep
        cand = []
        for j in range(K2):
            if not (valid and snap["mask"][j]) or int(snap["chain"][j]) in seen:
                continue
            for k in range(K):
                if not cur["mask"][k] or k in pair:
                    continue
                d = math.hypot(float(cur["center"][k][0]) - float(snap["center"][j][0]),
                               float(cur["center"][k][1]) - float(snap["center"][j][1]))
                if abs(d - gate) <= TIE_TOL * max(gate, 1e-9):
                    tie = True
                if d <= gate:
                    cand.append((d, j, k))
        cand.sort()
        used_j, used_k, taken = set(), set(), []
        for d, j, k in cand:
            if j in used_j or k in used_k:
                continue
            # a skipped or taken pair nearly as near as this one could have gone the other way
            if any(abs(d - d1) < TIE_TOL * max(d, 1e-9) and (j == j1 or k == k1)
                   for d1, j1, k1 in taken):
                tie = True
            used_j.add(j)
            used_k.add(k)
            pair[k] = (g, j)
            taken.append((d, j, k))
        for d, j, k in cand:
            if pair.get(k) != (g, j) and any(abs(d - d1) < TIE_TOL * max(d, 1e-9)
                                             and (j == j1 or k == k1) for d1, j1, k1 in taken):
                tie = True
        if g == 1 and params.chain_break != "none":
            mp = int(params.chain_min_points)
            broken, t2 = _merged_or_split_ref(
                cand, pair, params.chain_break,
                {j for j in range(K2) if int(snap["n_points"][j]) >= mp},
                {k for k in range(K) if int(cur["n_points"][k]) >= mp})
            tie = tie or t2
        if valid:
            seen |= {int(snap["chain"][j]) for j in range(K2) if snap["mask"][j]}
    out = np.zeros(K, np.int64)
    for k in range(K):
        if cur["mask"][k]:
            if k in pair and k not in broken:
                g, j = pair[k]
                out[k] = int(steps[g - 1][0]["chain"][j])
            else:
                out[k] = count * K + k + 1
    return out, tie


def _chain_reaches_ref(cur, prev, k) -> bool:
    """Whether current slot `k`'s chain has a cluster in the comparison scan `prev`."""
    return any(prev["mask"][j] and prev["chain"][j] == cur["chain"][k]
               for j in range(len(prev["mask"])))


def _off_chain_ref(cur, prev, k, k2, params) -> bool:
    """Whether the pair (comparison `k2`, current `k`) breaks ``assoc_chain``'s rule: the
    partner lies on another chain, and (``chain_young`` 'paper' or 'chain') the current
    cluster's chain has a cluster in the comparison scan at all."""
    if not (getattr(params, "assoc_chain", False) and cur is not None and "chain" in cur
            and "chain" in prev) or cur["chain"][k] == prev["chain"][k2]:
        return False
    if getattr(params, "chain_young", "new") in ("paper", "chain", "own"):
        return _chain_reaches_ref(cur, prev, k)
    return True


def _lag_ref(params) -> int:
    """Steps between the current and the comparison scan, ``round(T / dt)``."""
    return int(round(float(np.float32(params.T)) / float(np.float32(params.dt))))


def _pair_label_ref(s, d, k2, k, xi_exact, n_obs, prev, params, cur=None, mid=None, r=None):
    """The label pair (k2, k) would give cluster k (`classification.pair_labels`): Fig. 4,
    then the track check against `mid` and the static-partner rule. Returns (label, whether
    the track check was near its threshold)."""
    t_delta = _f(params.theta_delta) / float(params.ref_cell)
    if s > _f(params.theta_s2):
        return STATIC_REF, False
    if s < _f(params.theta_s1):
        return NEW_REF, False
    if d < t_delta:
        return STATIC_REF, False
    if n_obs[k] == 0:
        return NEW_REF, False
    if xi_exact[k] >= Fraction(_f(params.theta_xi)):
        return STATIC_REF, False
    near = False
    if cur is not None:
        ok, near = track_supported_ref(cur["center"][k], prev["center"][k2], mid, r, params)
        if not ok:
            return NEW_REF, near
    if getattr(params, "reject_static_partner", False) and "static" in prev \
            and prev["static"][k2]:
        return NEW_REF, near
    if getattr(params, "reject_present_partner", False) and cur is not None:
        pres, pnear = partner_present_ref(cur, [float(v) for v in prev["center"][k2]], k, params)
        if pres:
            return NEW_REF, near or pnear
        near |= pnear
    if _off_chain_ref(cur, prev, k, k2, params):
        return NEW_REF, near         # the partner lies on another chain
    return DYNAMIC_REF, near


def _gated_partners(cur, prev, r, params, one_to_one, xi_exact=None, n_obs=None, mid=None):
    """Issue 17 association (see atcm_jax.association): per current slot k,
    (partner slot or -1, its sigma (0 if none), its delta, the runner-up sigma), and per slot
    whether a pair of it lies on the feasibility boundary."""
    K, K2 = len(cur["mask"]), len(prev["mask"])
    reach = _f(params.obstacle_v_max) * _f(params.T) + _f(params.assoc_slack)
    predict = getattr(params, "assoc_predict", False) and "dynamic" in prev and "velocity" in prev
    pairs = {}
    boundary = []            # pairs whose taking part is near a Fig. 4 threshold
    gate_tie = np.zeros(K, bool)
    for k in range(K):
        if not cur["mask"][k]:
            continue
        for k2 in range(K2):
            if not prev["mask"][k2]:
                continue
            s, d = spatial_correlation_ref(cur["center"][k], cur["bbox"][k], prev["center"][k2],
                                           prev["bbox"][k2], r, params)
            if abs(d * r - reach) <= TIE_TOL * max(reach, 1e-9):
                gate_tie[k] = True
            decisive = True
            if one_to_one and getattr(params, "assoc_decisive", False) and n_obs is not None:
                # a pair that leaves k NEW whatever its partner does not claim k2
                lab, near = _pair_label_ref(s, d, k2, k, xi_exact, n_obs, prev, params,
                                            cur=cur, mid=mid, r=r)
                decisive = lab != NEW_REF
                t_delta = _f(params.theta_delta) / float(params.ref_cell)
                if d * r <= reach and (near or abs(s - _f(params.theta_s1)) < TIE_TOL
                                       or abs(s - _f(params.theta_s2)) < TIE_TOL
                                       or abs(d - t_delta) < TIE_TOL):
                    boundary.append((k2, k))
            if d * r <= reach and decisive:                      # feasible within T
                choice = s
                if predict and prev["dynamic"][k2]:             # where it has moved to
                    ahead = [prev["center"][k2][i] + _f(params.T) * float(prev["velocity"][k2][i])
                             for i in (0, 1)]
                    choice, _ = spatial_correlation_ref(cur["center"][k], cur["bbox"][k], ahead,
                                                        prev["bbox"][k2], r, params)
                pairs[(k2, k)] = (s, d, choice)
    out = {k: (-1, 0.0, 0.0, -math.inf) for k in range(K)}
    if one_to_one:
        # greedy by sigma, best first; ties: lowest comparison slot, then lowest current slot
        order = sorted(pairs, key=lambda jk: (-pairs[jk][2], jk[0], jk[1]))
        used_j, used_k = set(), set()
        for j, k in order:
            if j in used_j or k in used_k:
                continue
            used_j.add(j)
            used_k.add(k)
            out[k] = (j, pairs[(j, k)][0], pairs[(j, k)][1], -math.inf)
        for j, k in boundary:
            gate_tie[k] = True
            gate_tie[[k1 for k1 in range(K) if out[k1][0] == j]] = True
        # a near-equal competing pair (any pair sharing a row or column) is a tie
        for j, k in pairs:
            for k1 in range(K):
                jj = out[k1][0]
                if jj >= 0 and (jj == j or k1 == k) and (jj, k1) != (j, k) \
                        and abs(pairs[(jj, k1)][2] - pairs[(j, k)][2]) < TIE_TOL:
                    gate_tie[k1] = True
    else:
        for k in range(K):
            cand = sorted(((pairs[(j, kk)][2], -j, j) for (j, kk) in pairs if kk == k),
                          reverse=True)
            if cand:
                j = cand[0][2]
                out[k] = (j, pairs[(j, k)][0], pairs[(j, k)][1], -math.inf)
                if len(cand) > 1 and abs(cand[0][0] - cand[1][0]) < TIE_TOL:
                    gate_tie[k] = True
    return out, gate_tie


def robot_motion_ref(pose, prev_pose, T):
    dx, dy = pose[0] - prev_pose[0], pose[1] - prev_pose[1]
    return (dx / T, dy / T), math.hypot(dx, dy) / T, math.atan2(dy, dx)


def chain_past_ref(cur, hist, params):
    """`classification.chain_past`: for each used slot of `cur` (with its ``chain``), the
    oldest cluster of its chain among the scans 1 .. T/dt - 1 back (`hist`: the snapshots,
    oldest first): ``(age [K] in steps, centre [K, 2], Eq. 6 centre [K, 2])``, 0 where
    none. With ``chain_young = 'own'`` only clusters with at least ``n_points /
    chain_view_ratio`` points count."""
    lag = _lag_ref(params)
    K = len(cur["mask"])
    age, old, surface = np.zeros(K, np.int64), np.zeros((K, 2)), np.zeros((K, 2))
    polar = getattr(params, "center_fit", "polar") == "polar"
    own = getattr(params, "chain_young", "new") == "own"
    ratio = float(np.float32(getattr(params, "chain_view_ratio", 1.0)))
    for k in range(K):
        if not cur["mask"][k]:
            continue
        for g in range(1, min(lag - 1, len(hist)) + 1):
            snap = hist[-g]
            for j in range(len(snap["mask"])):
                if own and float(np.float32(float(snap["n_points"][j]) * ratio)) \
                        < float(cur["n_points"][k]):
                    continue     # 'own': only a view of comparable size
                if snap["mask"][j] and snap["chain"][j] == cur["chain"][k]:
                    age[k] = g
                    old[k] = (snap["center"] if polar else snap["fit_center"])[j]
                    surface[k] = snap["center"][j]
    return age, old, surface


def _left_its_place_ref(cur, k, old, params):
    """`classification.left_its_place` for slot k and its chain's old Eq. 6 centre `old`:
    (gone, near a tie)."""
    N = len(cur["valid"])
    px, py, th = (float(v) for v in cur["pose"])
    dx, dy = float(old[0]) - px, float(old[1]) - py
    dist = math.hypot(dx, dy)
    step = math.radians(_f(params.beam_step_deg))
    a = (math.atan2(dy, dx) - th - math.radians(_f(params.fov_start_deg))) % (2 * math.pi)
    q = a / step
    tie = abs(q - math.floor(q) - 0.5) < 1e-3 or abs(q - (N - 1)) < 1e-3
    idx = int(np.round(q))
    if idx > N - 1:
        return False, tie
    rho = [math.hypot(float(cur["points"][i][0]) - px, float(cur["points"][i][1]) - py)
           if cur["valid"][i] else math.inf for i in range(N)]
    m = _f(params.present_radius)
    reach = _f(params.window_radius)
    nb = [min(max(idx + o, 0), N - 1) for o in (-1, 0, 1)]
    tie = tie or any(abs(rho[i] - dist - m) < TIE_TOL for i in nb) \
        or abs(dist + m - reach) < TIE_TOL or abs(rho[idx] - dist + m) < TIE_TOL
    through = all(rho[i] > dist + m for i in nb) and dist + m < reach
    ahead = cur["beam_cluster"][idx] == k and rho[idx] < dist - m
    return through or ahead, tie


def _slides_ref(cur, k, d, params):
    """`classification.slides_along_itself` for slot k displaced by `d`: (slides, near a
    tie). The spread across the principal axis is the smaller eigenvalue's root of the
    points' covariance (about their mean)."""
    pts = np.array([[float(cur["points"][i][0]) - float(cur["center"][k][0]),
                     float(cur["points"][i][1]) - float(cur["center"][k][1])]
                    for i in range(len(cur["valid"]))
                    if cur["valid"][i] and cur["beam_cluster"][i] == k])
    c = np.cov(pts.T, bias=True) if len(pts) > 1 else np.zeros((2, 2))
    lam, vec = np.linalg.eigh(c)
    thick = math.sqrt(max(lam[0], 0.0))
    axis = vec[:, 1]
    dn = math.hypot(d[0], d[1])
    cos = abs(d[0] * axis[0] + d[1] * axis[1]) / max(dn, 1e-6)
    t_th, t_cos = _f(params.slide_thick_m), _f(params.slide_cos)
    # float32 sums of squares in JAX: a spread near the threshold, or a near-round cluster
    # (no principal axis), is a tie
    tie = abs(thick - t_th) < 2e-3 or abs(cos - t_cos) < 1e-2 \
        or (abs(lam[1] - lam[0]) < 1e-3 * max(lam[1], 1e-12) and thick < t_th)
    return thick < t_th and cos > t_cos, tie


def classify_ref(cur, prev, prev_valid, params, mid=None, chain_past=None, intruding=None):
    """Eq. 12, the Fig. 4 tree and Eqs. 13-15 for each used slot of `cur`.

    `prev` may carry ``velocity`` / ``dynamic`` (for ``smooth_motion``); `mid`: the scan T/2
    earlier, for the track check (``motion_gate``), or None; `chain_past`: `chain_past_ref`
    (``chain_young = 'chain'`` or 'own'); `intruding`: bool ``[K]`` (`intrusion_ref`), what
    shows a chain moved with ``chain_override_by = 'intrusion'``."""
    K = len(cur["mask"])
    T = _f(params.T)
    s1, s2 = _f(params.theta_s1), _f(params.theta_s2)
    # theta_delta in metres, delta in cells of the clusters' (reference) grid
    t_delta, t_xi = _f(params.theta_delta) / float(params.ref_cell), _f(params.theta_xi)
    r = _f(cur["resolution"])
    out = dict(label=np.full(K, NONE_REF, np.int64), assoc=np.full(K, -1, np.int64),
               sigma_max=np.zeros(K), delta=np.zeros(K), xi=np.zeros(K),
               velocity_raw=np.zeros((K, 2)), velocity=np.zeros((K, 2)), speed=np.zeros(K),
               heading=np.zeros(K), tie=np.zeros(K, bool),
               robot_velocity=np.zeros(2), robot_speed=0.0, robot_heading=0.0)
    if prev_valid:
        xi, exact, n_obs = coincidence_observed_ref(cur, prev, params)
    else:
        xi, exact, n_obs = np.zeros(K), [Fraction(0)] * K, np.zeros(K, np.int64)
    mode = getattr(params, "association", "argmax")
    partners = None
    if prev_valid and mode != "argmax":
        partners, gate_tie = _gated_partners(cur, prev, r, params, mode == "gated_one_to_one",
                                             xi_exact=exact, n_obs=n_obs, mid=mid)
    for k in range(K):
        if not cur["mask"][k]:
            continue
        best, best_k, best_delta, second = 0.0, -1, 0.0, -math.inf
        if partners is not None:
            best_k, best, best_delta, second = partners[k]
            if gate_tie[k]:
                second = best            # a near-boundary gate decision counts as a tie
        elif prev_valid:
            for k2 in range(len(prev["mask"])):
                if not prev["mask"][k2]:
                    continue
                s, d = spatial_correlation_ref(cur["center"][k], cur["bbox"][k],
                                               prev["center"][k2], prev["bbox"][k2], r, params)
                if best_k < 0 or s > best:                       # Eq. 12, first arg-max
                    second = best if best_k >= 0 else -math.inf
                    best, best_k, best_delta = s, k2, d
                elif s > second:
                    second = s
        tie = abs(best - second) < TIE_TOL
        # Fig. 4
        if best_k < 0:
            label = NEW_REF
        elif best > s2:
            label = STATIC_REF
        elif best < s1:
            label = NEW_REF
        elif best_delta < t_delta:
            label = STATIC_REF
        elif n_obs[k] == 0:
            label = NEW_REF          # the comparison scan could not have seen it: no evidence
        elif exact[k] >= Fraction(t_xi):
            label = STATIC_REF
        else:
            label = DYNAMIC_REF
        if label == DYNAMIC_REF:
            ok, near_tie = track_supported_ref(cur["center"][k], prev["center"][best_k], mid, r,
                                               params)
            tie |= near_tie
            if not ok:
                label = NEW_REF      # the scan T/2 earlier contradicts the track
            elif getattr(params, "reject_static_partner", False) and "static" in prev \
                    and prev["static"][best_k]:
                label = NEW_REF      # the partner was static structure
            if label == DYNAMIC_REF and getattr(params, "reject_present_partner", False):
                pres, pnear = partner_present_ref(
                    cur, [float(v) for v in prev["center"][best_k]], k, params)
                tie |= pnear
                if pres:
                    label = NEW_REF  # what was at the partner's place is still there
            if label == DYNAMIC_REF and _off_chain_ref(cur, prev, k, best_k, params):
                label = NEW_REF      # the partner lies on another chain of associations
        if best_k >= 0:
            tie |= (abs(best - s2) < TIE_TOL or abs(best - s1) < TIE_TOL
                    or abs(best_delta - t_delta) < TIE_TOL)
        out["label"][k], out["assoc"][k], out["sigma_max"][k] = label, best_k, best
        out["delta"][k], out["xi"][k], out["tie"][k] = (best_delta if best_k >= 0 else 0.0,
                                                        xi[k], tie)
        if label == DYNAMIC_REF:
            c1, c0 = cur["center"][k], prev["center"][best_k]
            if getattr(params, "center_fit", "polar") != "polar":
                c1, c0 = cur["fit_center"][k], prev["fit_center"][best_k]
                # fit ties exist only where the reference fitted the centres itself
                tie |= bool(cur.get("fit_tie", np.zeros(K, bool))[k]
                            or prev.get("fit_tie", np.zeros(len(prev["mask"]), bool))[best_k])
            dx = c1[0] - c0[0]                                                 # Eq. 13
            dy = c1[1] - c0[1]
            v = np.array([dx / T, dy / T])                                     # Eq. 14
            out["velocity_raw"][k] = v
            if params.smooth_motion and "dynamic" in prev and prev["dynamic"][best_k]:
                v = 0.5 * (v + np.asarray(prev["velocity"][best_k], float))
            out["velocity"][k] = v
            out["speed"][k] = math.hypot(v[0], v[1])
            out["heading"][k] = math.atan2(v[1], v[0])                         # Eq. 15
    own_rule = getattr(params, "chain_young", "new") == "own"
    if chain_past is not None and getattr(params, "assoc_chain", False) and own_rule:
        # chain_young = 'own': a slot whose chain has no cluster T back is judged by its own
        # chain alone (unless Fig. 4 calls it STATIC)
        age, old, surface = chain_past
        override = getattr(params, "chain_override", False)
        dt = np.float32(params.dt)
        min_steps = max(float(np.round(np.float32(params.chain_min_age) / dt)), 1.0)
        polar = getattr(params, "center_fit", "polar") == "polar"
        t_move = _f(params.theta_delta)
        for k in range(K):
            if not cur["mask"][k] or not prev_valid:
                continue     # (no comparison scan yet: the paper's NEW)
            reaches = _chain_reaches_ref(cur, prev, k)
            if reaches and not (override and out["label"][k] != DYNAMIC_REF):
                continue     # judged by Fig. 4
            if not reaches and out["label"][k] == STATIC_REF:
                continue
            span = float(np.float32(np.float32(max(age[k], 1)) * dt))
            c1 = (cur["center"] if polar else cur["fit_center"])[k]
            d = (c1[0] - old[k][0], c1[1] - old[k][1])
            moved = math.hypot(d[0], d[1])
            v_lim = float(np.float32(params.obstacle_v_max)) * span
            # one obstacle wholly in reach: small, enough points, no point near the range limit
            members = [i for i in range(len(cur["beam_cluster"]))
                       if cur["beam_cluster"][i] == k and cur["valid"][i]]
            far = max((math.hypot(float(cur["points"][i][0]) - float(cur["pose"][0]),
                                  float(cur["points"][i][1]) - float(cur["pose"][1]))
                       for i in members), default=0.0)
            reach = _f(params.window_radius) - _f(params.chain_edge_m)
            whole = (float(cur["radius"][k]) <= _f(params.chain_max_radius) and far < reach
                     and cur["n_points"][k] >= params.chain_min_points)
            # still there: a point of this scan within present_radius of the chain's old centre
            pr = _f(params.present_radius)
            gaps = [math.hypot(float(cur["points"][i][0]) - float(old[k][0]),
                               float(cur["points"][i][1]) - float(old[k][1]))
                    for i in range(len(cur["valid"])) if cur["valid"][i]]
            still = any(g < pr for g in gaps)
            if age[k] >= min_steps:
                out["tie"][k] |= (abs(moved - t_move) < TIE_TOL or abs(moved - v_lim) < TIE_TOL
                                  or abs(far - reach) < TIE_TOL
                                  or abs(float(cur["radius"][k]) - _f(params.chain_max_radius))
                                  < TIE_TOL or any(abs(g - pr) < TIE_TOL for g in gaps))
            ok = age[k] >= min_steps and whole and not still and t_move <= moved <= v_lim
            if reaches:
                # chain_override: Fig. 4's label stands unless the chain's own motion, the
                # scan's view of its old place and its shape say it moved
                if not ok:
                    continue
                if getattr(params, "chain_override_by", "place") == "intrusion":
                    if intruding is None or not intruding[k]:
                        continue
                else:
                    gone, t1 = _left_its_place_ref(cur, k, surface[k], params)
                    slide, t2 = _slides_ref(cur, k, d, params)
                    out["tie"][k] |= t1 or t2
                    if not gone or slide:
                        continue
            for f in ("velocity_raw", "velocity"):
                out[f][k] = 0.0
            out["speed"][k] = out["heading"][k] = 0.0
            if ok:
                v = np.array([d[0] / span, d[1] / span])
                out["label"][k] = DYNAMIC_REF
                out["velocity_raw"][k] = out["velocity"][k] = v
                out["speed"][k] = math.hypot(v[0], v[1])
                out["heading"][k] = math.atan2(v[1], v[0])
            else:
                out["label"][k] = NEW_REF
    elif chain_past is not None and getattr(params, "assoc_chain", False):
        # chain_young = 'chain': a DYNAMIC slot whose chain has no cluster T back moves as its
        # chain does over the chain's age, or is NEW where the chain is younger than T/2
        lag = _lag_ref(params)
        age, old, _ = chain_past
        polar = getattr(params, "center_fit", "polar") == "polar"
        for k in range(K):
            if out["label"][k] != DYNAMIC_REF or _chain_reaches_ref(cur, prev, k):
                continue
            if age[k] < lag // 2:
                out["label"][k] = NEW_REF
                for f in ("velocity_raw", "velocity"):
                    out[f][k] = 0.0
                out["speed"][k] = out["heading"][k] = 0.0
                continue
            span = float(np.float32(np.float32(age[k]) * np.float32(params.dt)))
            c1 = (cur["center"] if polar else cur["fit_center"])[k]
            v = np.array([(c1[0] - old[k][0]) / span, (c1[1] - old[k][1]) / span])
            out["velocity_raw"][k] = out["velocity"][k] = v
            out["speed"][k] = math.hypot(v[0], v[1])
            out["heading"][k] = math.atan2(v[1], v[0])
    if prev_valid:
        v, s, h = robot_motion_ref(cur["pose"], prev["pose"], T)
        out["robot_velocity"], out["robot_speed"], out["robot_heading"] = np.array(v), s, h
    return out


# -------------------------------------------------------------------- quality ------------
def cluster_truth_ref(beam_cluster, hit, K):
    """Majority hit id of each slot's beams (ties: smallest id); -1 for unused slots."""
    truth = np.full(K, -1, np.int64)
    for k in range(K):
        counts = {}
        for i in range(len(beam_cluster)):
            if beam_cluster[i] == k and hit[i] >= 0:
                counts[int(hit[i])] = counts.get(int(hit[i]), 0) + 1
        if counts:
            truth[k] = min(counts, key=lambda h: (-counts[h], h))
    return truth


def perception_quality_ref(clus, perc, hit, world, t, moving_eps=1e-6):
    """Label correctness, detection and motion errors (see atcm_jax.perception_quality)."""
    K = len(clus["mask"])
    D = int(np.asarray(world.dyn_mask).shape[0])
    truth = cluster_truth_ref(clus["beam_cluster"], hit, K)
    vel = np.asarray(world.dyn_vel, float)
    moving_obs = [bool(world.dyn_mask[d]) and math.hypot(*vel[d]) > moving_eps
                  for d in range(D)]
    present = []
    for d in range(D):
        present.append(bool(world.dyn_mask[d]) and float(world.dyn_t_on[d]) <= t
                       < float(world.dyn_t_off[d]))
    correct = np.zeros(K, bool)
    moving = np.zeros(K, bool)
    detected = np.zeros(D, bool)
    speed_err = np.zeros(K)
    heading_err = np.zeros(K)
    motion_mask = np.zeros(K, bool)
    for k in range(K):
        if not clus["mask"][k]:
            continue
        lab = perc["label"][k]
        is_moving = truth[k] >= 1 and moving_obs[truth[k] - 1]
        moving[k] = is_moving
        correct[k] = (lab == DYNAMIC_REF) if is_moving else lab in (STATIC_REF, NEW_REF)
        if lab == DYNAMIC_REF and truth[k] >= 1:
            detected[truth[k] - 1] = True
        if lab == DYNAMIC_REF and is_moving:
            v = vel[truth[k] - 1]
            motion_mask[k] = True
            speed_err[k] = abs(perc["speed"][k] - math.hypot(v[0], v[1]))
            dh = perc["heading"][k] - math.atan2(v[1], v[0])
            heading_err[k] = abs(math.atan2(math.sin(dh), math.cos(dh)))
    # per obstacle: its largest cluster stands for it
    main = np.full(D, -1, np.int64)
    for k in range(K):
        if clus["mask"][k] and truth[k] >= 1:
            d = truth[k] - 1
            if main[d] < 0 or clus["n_points"][k] > clus["n_points"][main[d]]:
                main[d] = k
    main_dynamic = np.array([main[d] >= 0 and perc["label"][main[d]] == DYNAMIC_REF
                             for d in range(D)])
    main_speed_err = np.array([speed_err[main[d]] if main_dynamic[d] else 0.0
                               for d in range(D)])
    main_heading_err = np.array([heading_err[main[d]] if main_dynamic[d] else 0.0
                                 for d in range(D)])
    n = int(np.sum(clus["mask"]))
    return dict(truth=truth, moving=moving, correct=correct, n_clusters=n,
                n_correct=int(np.sum(correct)), accuracy=(np.sum(correct) / n if n else 0.0),
                present=np.array(present), moving_obstacle=np.array(moving_obs),
                detected=detected, speed_error=speed_err, heading_error=heading_err,
                motion_mask=motion_mask, main=main, main_dynamic=main_dynamic,
                main_speed_error=main_speed_err, main_heading_error=main_heading_err)
