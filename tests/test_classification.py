"""Association, the Fig. 4 decision tree, motion (SPEC §3–§5), the ring buffer, and static
worlds, with the paper's Eq. 12 association and Eq. 6 centres (and the track check); issue 17's
association and partner rules, the defaults, are tested in test_perception_options.py."""
import chex
import jax
import jax.numpy as jnp
import numpy as np
import pytest

from atcm_jax import Params, World
from atcm_jax.classification import (DYNAMIC, NEW, NONE, STATIC, classify, comparison_lag,
                                     decide, history_get, history_init, history_push, snapshot)
from atcm_jax.clustering import Clusters, raster_size
from atcm_jax.reference import classify_ref, spatial_correlation_ref

from perception_cases import B, GRID, as_ref, perceive_run, random_pairs, take, to_numpy

P = Params(association="argmax", center_fit="polar", reject_static_partner=False,
           assoc_predict=False, reject_present_partner=False, track_halfway=False,
           assoc_chain=False)
K = P.max_clusters
# one compilation for every hand-made case (the comparison is always a Snapshot)
_classify_jit = jax.jit(chex.assert_max_traces(classify, n=1))


def _classify(*args):
    return to_numpy(_classify_jit(*args))


@pytest.fixture(scope="module")
def pairs():
    return random_pairs(1, P)


def test_classify_matches_reference(pairs):
    """The pipeline classified against the ring buffer's snapshot (bit raster); the reference
    against the full comparison clusters (point cells, O(N^2))."""
    labels = np.zeros(3, int)
    ties = total = 0
    for batch in pairs:
        p = batch["params"]
        c0, c1, per = batch["first"][1], batch["second"][1], batch["second"][2]
        for i in range(B):
            ref = classify_ref(as_ref(take(c1, i)), as_ref(take(c0, i)), True, p)
            pi = take(per, i)
            ok = ~ref["tie"]
            ties += int(np.sum(ref["tie"] & np.asarray(c1.mask[i])))
            total += int(np.sum(c1.mask[i]))
            np.testing.assert_array_equal(pi.label[ok], ref["label"][ok])
            np.testing.assert_array_equal(pi.assoc[ok], ref["assoc"][ok])
            for k in ("sigma_max", "delta", "xi", "velocity_raw", "velocity", "speed",
                      "robot_velocity", "robot_speed", "robot_heading"):
                np.testing.assert_allclose(pi[k][ok] if np.ndim(pi[k]) and len(pi[k]) == K
                                           else pi[k], ref[k][ok] if np.ndim(ref[k]) and
                                           len(ref[k]) == K else ref[k], atol=1e-5, err_msg=k)
            dyn = ok & (ref["label"] == DYNAMIC)
            np.testing.assert_allclose(pi.heading[dyn], ref["heading"][dyn], atol=1e-5)
            labels += np.bincount(ref["label"][ref["label"] >= 0], minlength=3)
    assert ties <= 0.01 * total
    assert labels[STATIC] > 100 and labels[DYNAMIC] > 10 and labels[NEW] > 5, labels


def test_track_check_matches_reference_on_random_worlds():
    """At the default lag (T / dt = 10) the pipeline's labels, with the track check against
    the scan T/2 earlier, equal the reference's on random worlds with moving robots."""
    from perception_cases import random_world
    rng = np.random.default_rng(7)
    lag = int(round(P.T / P.dt))
    checked = rejected = 0
    for _ in range(2):
        wl = [random_world(rng) for _ in range(B)]
        pose0 = np.stack([np.asarray(w.start) for w in wl]).astype(np.float32)
        sp = rng.uniform(0.0, 0.5, B)
        vel = np.stack([sp * np.cos(pose0[:, 2]), sp * np.sin(pose0[:, 2]),
                        rng.uniform(-0.2, 0.2, B)], -1).astype(np.float32)
        run = perceive_run(World.stack(wl), pose0, vel, lag + 1, P)
        cl, per = run[1], run[2]
        for i in range(B):
            at = lambda s: as_ref(take(take(cl, s), i))                     # noqa: E731
            ref = classify_ref(at(lag), at(0), True, P, mid=at(lag // 2))
            bare = classify_ref(at(lag), at(0), True, P)
            pi = take(take(per, lag), i)
            ok = ~ref["tie"] & ~bare["tie"]
            np.testing.assert_array_equal(pi.label[ok], ref["label"][ok])
            checked += int(np.sum(ok & (bare["label"] == DYNAMIC)))
            rejected += int(np.sum(ok & (bare["label"] == DYNAMIC) & (ref["label"] == NEW)))
    assert checked > 20 and 0 < rejected < checked, (checked, rejected)


# ------------------------------------------------------------------ hand-built ------------
def _raster(cells, anchor):
    """Bit raster (Clusters.raster) holding `cells` (absolute), for a scan anchored at
    `anchor`."""
    R, M = raster_size(P), P.rw + 1
    rows = np.zeros(R, np.uint32)
    for x, y in cells:
        cx, cy = x - anchor[0] + M, y - anchor[1] + M
        rows[cy] |= np.uint32(1) << np.uint32(cx)
    return rows


def _clusters(centers, bboxes, points=(), comp_cells=(), pose=(2.0, 2.0, 0.0)):
    """Hand-made `Clusters`: slot k has centre centers[k] and S_k bboxes[k]; `points` lists
    (slot, (ix, iy)) point cells; `comp_cells`: this scan's point cells as a comparison."""
    N = P.n_beams
    n = len(centers)
    valid = np.zeros(N, bool)
    bc = np.full(N, -1, np.int32)
    pc = np.zeros((N, 2), np.int32)
    for i, (k, cell) in enumerate(points):
        valid[i], bc[i], pc[i] = True, k, cell
    mask = np.arange(K) < n
    center = np.zeros((K, 2), np.float32)
    center[:n] = centers
    bbox = np.zeros((K, 4), np.int32)
    bbox[:n] = bboxes
    n_points = np.bincount(bc[bc >= 0], minlength=K).astype(np.int32)
    anchor = np.floor(np.asarray(pose[:2]) / 0.5 + 0.5).astype(np.int32)
    return Clusters(valid=valid, beam_cluster=bc, point_cell=pc,
                    points=(np.asarray(pc, np.float32) * 0.5).astype(np.float32),
                    mask=mask, center=center,
                    bbox=bbox, n_points=n_points, radius=np.where(mask, 0.25, 0.0)
                    .astype(np.float32), pose=np.asarray(pose, np.float32),
                    resolution=np.float32(0.5), overflow=np.int32(0), anchor=anchor,
                    raster=_raster(comp_cells, anchor))


def test_decide_every_branch():
    s = np.array([0.9, 0.2, 0.5, 0.5, 0.5, 0.5, 0.5, 0.9], np.float32)
    d = np.array([0.0, 0.0, 0.3, 1.0, 1.0, 1.0, 1.0, 0.0], np.float32)
    xi = np.array([0.0, 0.0, 0.0, 0.5, 0.7, 0.49, 0.0, 0.0], np.float32)
    assoc = np.zeros(8, np.int32)
    mask = np.array([True] * 7 + [False])
    dec = jax.jit(decide)
    got = np.asarray(dec(s, d, xi, assoc, mask, P))
    #        sigma>s2 sigma<s1 delta<td  xi>=txi  xi>=txi  else     else    unused slot
    np.testing.assert_array_equal(got, [STATIC, NEW, STATIC, STATIC, STATIC, DYNAMIC, DYNAMIC,
                                        NONE])
    # without an associated cluster: new, even where theta_s1 = 0 would not say so
    none = np.asarray(dec(np.zeros(8, np.float32), np.full(8, np.inf, np.float32),
                          np.zeros(8, np.float32), np.full(8, -1, np.int32), np.ones(8, bool),
                          P.replace(theta_s1=0.0)))
    np.testing.assert_array_equal(none, [NEW] * 8)


def test_classify_tree_through_spatial_correlation():
    """Each branch of Fig. 4 reached through Eqs. 10-12 on hand-made clusters."""
    prev = snapshot(_clusters([(5.0, 5.0), (1.0, 1.0)], [(9, 11, 9, 11), (2, 2, 2, 2)]))
    cur = _clusters([(5.0, 5.0),                 # same as prev 0: sigma = 1 -> static
                     (5.0 + 0.15, 5.0),          # delta 0.3, S 1x1 in a 3x3... see below
                     (1.0 + 1.6, 1.0),           # 3.2 cells from prev 1, disjoint: dynamic
                     (10.0, 6.0)],               # > 9 cells from both, disjoint: new
                    [(9, 11, 9, 11), (10, 10, 10, 10), (5, 5, 2, 2), (20, 20, 12, 12)],
                    points=[(2, (5, 2))])    # slot 2's point: in the comparison scan's view
    per = _classify(cur, prev, True, P)
    sig = [spatial_correlation_ref(cur.center[k], cur.bbox[k], prev.center[j], prev.bbox[j],
                                   0.5, P) for k in range(4) for j in range(2)]
    sig = np.array([s for s, _ in sig]).reshape(4, 2)
    np.testing.assert_allclose(per.sigma_max[:4], sig.max(1), atol=1e-6)
    np.testing.assert_array_equal(per.assoc[:4], sig.argmax(1))
    # slot 1: eta = 1 - 1/9, sigma = 0.5/1.3 + 0.5/1.89 = 0.649 in the band, delta 0.3 < 0.4
    assert P.theta_s1 < per.sigma_max[1] < P.theta_s2 and per.delta[1] < P.theta_delta / P.ref_cell
    assert P.theta_s1 < per.sigma_max[2] < P.theta_s2 and per.xi[2] == 0
    assert per.sigma_max[3] < P.theta_s1
    np.testing.assert_array_equal(per.label[:5], [STATIC, STATIC, DYNAMIC, NEW, NONE])
    # motion of the dynamic one (Eqs. 13-15): 1.6 m along +x in T = 2 s
    np.testing.assert_allclose(per.velocity[2], [0.8, 0.0], atol=1e-6)
    np.testing.assert_allclose([per.speed[2], per.heading[2]], [0.8, 0.0], atol=1e-6)
    assert np.all(per.velocity[[0, 1, 3]] == 0) and np.all(per.speed[[0, 1, 3]] == 0)
    # no comparison scan, or only masked-out comparison clusters: everything is new
    for p_ok, pv in ((False, prev), (True, prev.replace(mask=np.zeros(K, bool)))):
        per = _classify(cur, pv, p_ok, P)
        np.testing.assert_array_equal(per.label[:4], [NEW] * 4)
        assert np.all(per.assoc[:4] == -1) and np.all(per.sigma_max == 0)


def test_coincidence_branch_and_heading_180():
    """Middle band, delta >= theta_delta: xi decides (>= theta_xi: static), counting only
    comparison points inside S_k(t). The cluster moves along -x: heading 180 deg."""
    cur_pts = [(0, (10, 5)), (0, (13, 5))]
    cur = _clusters([(5.5, 2.5)], [(10, 13, 5, 5)], points=cur_pts)

    def run(comp_cells, theta_xi=0.5):
        prev = snapshot(_clusters([(6.0, 2.5)], [(14, 15, 5, 5)], comp_cells=comp_cells,
                                  pose=(4.0, 2.5, 0.0)))   # both points in its view
        return _classify(cur, prev, True, P.replace(theta_xi=theta_xi))

    # delta = 1 cell, disjoint areas: sigma = 0.25 + 0.25 = 0.5
    per = run([(10, 5)])                       # taus 9 and 0: xi = 1/2 exactly -> static
    assert per.sigma_max[0] == pytest.approx(0.5) and per.delta[0] == pytest.approx(1.0)
    assert per.xi[0] == 0.5 and per.label[0] == STATIC
    assert run([(10, 5)], theta_xi=0.51).label[0] == DYNAMIC
    per = run([(9, 5)])                        # overlaps (10, 5)'s template, outside S_k
    assert per.xi[0] == 0 and per.label[0] == DYNAMIC
    np.testing.assert_allclose(per.velocity[0], [-0.25, 0.0], atol=1e-6)
    assert per.heading[0] == pytest.approx(np.pi)
    per = run([(11, 5), (12, 5), (12, 4)])     # taus max(6, 3) and max(3, 6); (12, 4) not in S_k
    assert per.xi[0] == pytest.approx(12 / 18) and per.label[0] == STATIC
    assert run([(12, 4)]).xi[0] == 0


def test_smoothing_and_robot_motion():
    cur = _clusters([(2.6, 1.0)], [(5, 5, 2, 2)], points=[(0, (5, 2))], pose=(3.0, 2.0, 0.0))
    prev = snapshot(_clusters([(1.0, 1.0)], [(2, 2, 2, 2)], pose=(2.0, 2.0, 0.1)))
    per = _classify(cur, prev, True, P)
    np.testing.assert_allclose(per.robot_velocity, [0.5, 0.0], atol=1e-6)
    assert per.robot_speed == pytest.approx(0.5) and per.robot_heading == pytest.approx(0.0)
    assert per.label[0] == DYNAMIC
    # smoothing averages with the comparison cluster's estimate when that one was dynamic
    prev = prev.replace(velocity=prev.velocity.at[0].set(jnp.array([0.6, 0.2])),
                        dynamic=prev.dynamic.at[0].set(True))
    sm = to_numpy(jax.jit(classify)(cur, prev, True, P.replace(smooth_motion=True)))
    np.testing.assert_allclose(sm.velocity_raw[0], [0.8, 0.0], atol=1e-6)
    np.testing.assert_allclose(sm.velocity[0], [0.7, 0.1], atol=1e-6)
    assert sm.speed[0] == pytest.approx(np.hypot(0.7, 0.1))
    np.testing.assert_allclose(_classify(cur, prev, True, P).velocity[0], [0.8, 0.0], atol=1e-6)


def test_track_check_rejects_a_pairing_the_middle_scan_contradicts():
    """A cluster paired (Eq. 12) with a comparison cluster 1.6 m away is dynamic by Fig. 4; the
    scan T/2 earlier decides whether that is one obstacle's track (gap filled: motion_gate).
    Cross-checked against the reference on the same cases."""
    from atcm_jax.reference import classify_ref
    cur = _clusters([(2.6, 1.0)], [(5, 5, 2, 2)], points=[(0, (5, 2))], pose=(3.0, 2.0, 0.0))
    prev_c = _clusters([(1.0, 1.0)], [(2, 2, 2, 2)], pose=(2.0, 2.0, 0.1))
    prev = snapshot(prev_c)
    cls_mid = jax.jit(chex.assert_max_traces(classify, n=1))

    def run(mid_centers, mid_pose=(1.0, 2.0, 0.0), ok=True, gate=P.motion_gate):
        mid = _clusters(mid_centers or [(9.0, 9.0)], [(0, 0, 0, 0)] * max(len(mid_centers), 1),
                        pose=mid_pose)
        if not mid_centers:
            mid = mid.replace(mask=np.zeros(K, bool))
        p = P.replace(motion_gate=gate)
        got = int(to_numpy(cls_mid(cur, prev, True, p, snapshot(mid), ok)).label[0])
        ref = classify_ref(as_ref(cur), as_ref(prev_c), True, p,
                           mid=as_ref(mid) if ok else None)
        assert got == ref["label"][0] and not ref["tie"][0]
        return got

    assert run([(1.8, 1.0)]) == DYNAMIC                 # a cluster at the midpoint: a track
    assert run([(1.8 + 0.45, 1.0)]) == DYNAMIC          # within the gate (0.5 m)
    assert run([(1.8 + 0.55, 1.0)]) == NEW              # nothing there: two objects
    assert run([]) == NEW                               # the middle scan saw nothing at all
    assert run([], ok=False) == DYNAMIC                 # no middle scan: no check
    assert run([], gate=0.0) == DYNAMIC                 # the check off
    assert run([], mid_pose=(1.0, 2.0, np.pi)) == DYNAMIC   # midpoint behind it: no evidence
    assert run([], mid_pose=(8.0, 2.0, np.pi)) == DYNAMIC     # beyond its window: no evidence
    # track_halfway: within the gate but nearer the partner's end than the midpoint (what a
    # wall beside the partner looks like) is no support
    half = P.replace(track_halfway=True)
    for c, want in (((1.8 - 0.45, 1.0), NEW), ((1.8 + 0.3, 1.0), DYNAMIC),
                    ((1.8 - 0.35, 1.0), DYNAMIC)):
        mid = _clusters([c], [(0, 0, 0, 0)], pose=(1.0, 2.0, 0.0))
        got = int(to_numpy(jax.jit(classify)(cur, prev, True, half, snapshot(mid), True))
                  .label[0])
        ref = classify_ref(as_ref(cur), as_ref(prev_c), True, half, mid=as_ref(mid))
        assert got == ref["label"][0] == want and not ref["tie"][0], c


# ------------------------------------------------------------------ ring buffer -----------
def test_ring_buffer_push_and_lag():
    L = P.history_len
    get = jax.jit(chex.assert_max_traces(history_get, n=1))
    push = jax.jit(history_push)
    h = history_init(P)
    assert h.snaps.center.shape == (L, K, 2) and h.snaps.raster.shape == (L, raster_size(P))
    base = _clusters([(0.0, 0.0)], [(0, 0, 0, 0)])
    _, ok = get(h, 1)
    assert not ok
    for n in range(1, L + 6):                  # wraps around
        h = push(h, base.replace(pose=np.array([n, 0, 0], np.float32)))
        for lag in (1, 3, L, L + 1, 0):
            snap, ok = get(h, lag)
            assert bool(ok) == (1 <= lag <= min(n, L)), (n, lag)
            if ok:
                assert float(snap.pose[0]) == n - lag + 1
    assert int(comparison_lag(P)) == 10 and int(comparison_lag(P.replace(T=1.4))) == 7


# ------------------------------------------------------------------ static worlds ---------
def _corridor_worlds(seed):
    """Static worlds: walls along the long sides, random boxes, a free corridor along x."""
    rng = np.random.default_rng(seed)
    H, W = GRID
    worlds, poses = [], []
    for _ in range(B):
        occ = np.zeros((H, W), bool)
        occ[0, :] = occ[-1, :] = True
        for _ in range(14):
            x0 = rng.integers(0, W)
            y0 = rng.choice([rng.integers(1, 6), rng.integers(11, 15)])
            occ[y0:y0 + rng.integers(1, 4), x0:x0 + rng.integers(1, 4)] = True
        occ[6:11, :] = False                                  # y in [2.75, 5.25) m: free
        pose = (1.0, 4.0 + rng.uniform(-0.4, 0.4), rng.uniform(-0.5, 0.5))
        worlds.append(World.from_grid(occ, start=pose, goal=pose[:2], max_dynamic=4))
        poses.append(pose)
    return World.stack(worlds), np.array(poses, np.float32)


def test_static_world_static_robot_never_dynamic():
    worlds, poses = _corridor_worlds(5)
    _, c, per, _ = perceive_run(worlds, poses, np.zeros_like(poses), 200, P)
    assert c.mask.sum() > 10000
    assert not np.any((per.label == DYNAMIC) & c.mask)
    assert np.all(per.label[10:][c.mask[10:]] == STATIC)


def test_static_world_moving_robot_rarely_dynamic():
    """The robot drives along the free corridor at v_max for 200 steps (T = 2 s).

    SPEC §4 as written labels 26 % of these clusters dynamic: static surface that comes into
    view has no comparison points in S_k(t), so xi = 0 at the Fig. 4 leaf. With the evidence
    rule (xi over the points the comparison scan could see, none -> NEW) it is 5.0 % (measured):
    what remains is structure that was occluded T seconds earlier, paired with some other
    cluster. The track check (motion_gate: the scan T/2 earlier must have a cluster at the
    midpoint of that 'motion') takes it to 1.6 % (measured). The bound keeps it from creeping
    up."""
    worlds, poses = _corridor_worlds(6)
    vel = np.tile(np.array([P.v_max, 0.0, 0.0], np.float32), (B, 1))
    _, c, per, _ = perceive_run(worlds, poses, vel, 200, P)
    m = np.asarray(c.mask)
    frac = np.sum((np.asarray(per.label) == DYNAMIC) & m) / m.sum()
    assert m.sum() > 5000 and frac < 0.03, frac


def test_no_evidence_at_the_xi_leaf_is_new():
    """A middle-band cluster whose points the comparison scan could not have seen (behind it,
    or beyond its window) is NEW, not DYNAMIC; one in its view with xi = 0 is DYNAMIC."""
    prev = snapshot(_clusters([(1.0, 1.0)], [(2, 2, 2, 2)], pose=(2.0, 2.0, 0.0)))

    def label_with_point(cell):
        cur = _clusters([(1.0 + 1.6, 1.0)], [(5, 5, 2, 2)], points=[(0, cell)])
        return int(_classify(cur, prev, True, P).label[0])

    assert label_with_point((5, 2)) == DYNAMIC     # (2.5, 1.0): ahead of the comparison pose
    assert label_with_point((1, 2)) == NEW         # (0.5, 1.0): behind it
    assert label_with_point((13, 4)) == NEW        # (6.5, 2.0): 4.5 m away, beyond rw r


def test_ring_buffer_push_inactive_leaves_it_unchanged():
    """A finished episode's step (active False) must not touch the buffer: the step no longer
    re-selects the whole buffer when it freezes a finished episode."""
    push = jax.jit(history_push)
    h = history_init(P)
    for n in range(3):
        h = push(h, _clusters([(float(n), 0.0)], [(n, n, 0, 0)]).replace(
            pose=np.array([n, 0, 0], np.float32)))
    other = _clusters([(9.0, 9.0)], [(9, 9, 9, 9)]).replace(pose=np.array([9, 9, 0], np.float32))
    same = push(h, other, None, False)
    chex.assert_trees_all_equal(same, h)
    moved = push(h, other, None, True)
    assert int(moved.head) == (int(h.head) + 1) % P.history_len
    assert float(history_get(moved, 1)[0].pose[0]) == 9.0
