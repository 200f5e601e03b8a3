"""Adaptive-threshold clustering and the coincidence (SPEC §3, Eqs. 3–9) against the NumPy
reference, and hand-built cases."""
import chex
import jax
import jax.numpy as jnp
import numpy as np
import pytest

from atcm_jax import Params
from atcm_jax.classification import snapshot
from atcm_jax.clustering import (cluster_scan, coincidence_tau, raster_size, uses_bit_raster,
                                 _tau_dense)
from atcm_jax.reference import cluster_scan_ref, coincidence_tau_ref

from perception_cases import B, as_ref, random_pairs, take, to_numpy

# theta0 = 0 (SPEC's bare Eq. 3) fragments walls and discs, which exercises the K limit
P = Params(theta0=0.0)
INT_FIELDS = ("valid", "beam_cluster", "point_cell", "mask", "bbox", "n_points", "overflow")
FLOAT_FIELDS = ("center", "radius")

# one compilation serves every unbatched call below (params are a traced pytree): the guard
# fails if any of them retraces
_cluster_jit = jax.jit(chex.assert_max_traces(cluster_scan, n=1))
_tau_jit = jax.jit(coincidence_tau)


def _cluster(*args):
    return to_numpy(_cluster_jit(*args))


def _tau(*args):
    return np.asarray(_tau_jit(*args))
_cluster_b_jit = jax.jit(jax.vmap(cluster_scan, in_axes=(0, 0, 0, 0, None)))
_tau_b = jax.jit(jax.vmap(coincidence_tau, in_axes=(0, 0, None)))
_snap_b = jax.jit(jax.vmap(snapshot))


def _cluster_b(ranges, poses, worlds, params):
    """Cluster a batch of scans of `worlds` (a list): NumPy leaves."""
    org = np.stack([np.asarray(w.origin) for w in worlds])
    res = np.stack([np.asarray(w.resolution) for w in worlds])
    return to_numpy(_cluster_b_jit(ranges, poses, org, res, params))


@pytest.fixture(scope="module")
def pairs():
    return random_pairs(0, P)


def _scans(pairs):
    """(world, Scan, Clusters) of every scan in `pairs`."""
    for batch in pairs:
        for step in ("first", "second"):
            s, c = batch[step][0], batch[step][1]
            for i in range(B):
                yield batch["worlds"][i], take(s, i), take(c, i)


def test_clusters_match_reference(pairs):
    checked = skipped = nan_beams = overflowing = 0
    for w, s, c in _scans(pairs):
        ref = cluster_scan_ref(s.ranges, c.pose, w.origin, w.resolution, P)
        nan_beams += int(np.isnan(s.ranges).sum())
        if ref["cell_tie"].any() or ref["break_tie"].any():
            skipped += 1        # float32 vs float64 may round a boundary case either way
            continue
        for k in INT_FIELDS:
            np.testing.assert_array_equal(np.asarray(c[k]), ref[k], err_msg=k)
        for k in FLOAT_FIELDS:
            np.testing.assert_allclose(c[k], ref[k], atol=1e-5, err_msg=k)
        overflowing += ref["overflow"] > 0
        checked += 1
    assert skipped <= 0.1 * (checked + skipped), (skipped, checked)
    assert nan_beams > 200                     # dropout was exercised
    assert overflowing > 10                    # and the K limit


def test_raster_holds_exactly_the_point_cells(pairs):
    M = P.rw + 1
    for _, s, c in _scans(pairs):
        rows = np.asarray(c.raster)
        got = {(x, q) for q in range(len(rows)) for x in range(32) if rows[q] >> x & 1}
        rel = np.asarray(c.point_cell)[np.asarray(c.valid)] - (np.asarray(c.anchor) - M)
        assert got == {tuple(v) for v in rel}


def test_fixed_k_never_corrupts_clusters(pairs):
    """K = 6 against the reference with no limit: each kept slot is exactly one of the
    reference clusters (the six largest), the rest are counted, none merged."""
    for min_points in (1, 3):
        p6 = P.replace(max_clusters=6, min_points=min_points)
        for batch in pairs:
            for step in ("first", "second"):
                s = batch[step][0]
                c = _cluster_b(s.ranges, batch[step][1].pose, batch["worlds"], p6)
                for i in range(B):
                    w, ci = batch["worlds"][i], take(c, i)
                    ref = cluster_scan_ref(s.ranges[i], ci.pose, w.origin, w.resolution,
                                           P.replace(min_points=min_points),
                                           max_clusters=P.n_beams)
                    if ref["break_tie"].any() or ref["cell_tie"].any():
                        continue
                    runs = ref["runs"]
                    assert int(ci.overflow) == max(len(runs) - 6, 0)
                    assert all(len(r) >= min_points for r in runs)
                    order = sorted(range(len(runs)), key=lambda j: (-len(runs[j]), runs[j][0]))
                    want = sorted(order[:6], key=lambda j: runs[j][0])
                    bc = np.asarray(ci.beam_cluster)
                    for slot, j in enumerate(want):
                        np.testing.assert_array_equal(np.nonzero(bc == slot)[0], runs[j])
                        np.testing.assert_array_equal(ci.bbox[slot], ref["bbox"][j])
                        np.testing.assert_allclose(ci.center[slot], ref["center"][j], atol=1e-5)
                        np.testing.assert_allclose(ci.radius[slot], ref["radius"][j], atol=1e-5)
                    assert np.sum(bc >= 0) == sum(len(runs[j]) for j in want)
                    assert int(np.sum(ci.mask)) == len(want)


def test_coincidence_matches_reference(pairs):
    """tau of every point (Eq. 8), from the bit raster of the comparison scan's snapshot and
    from the dense raster path, against the O(N^2) reference."""
    seen = np.zeros(10, int)
    tau_dense_b = jax.jit(jax.vmap(lambda cur, prev: _dense_tau(cur, prev, P)))
    for batch in pairs:
        # the scan T earlier of the same world, and (for offsets of every size and far-apart
        # robot cells) the first scan of another world on the same grid; theta0 = 0.3 m makes
        # clusters that span rows and columns
        for theta0, shift in ((0.0, 0), (0.3, 0), (0.3, 3)):
            p = P.replace(theta0=theta0)
            c1, c0 = (_cluster_b(batch[k][0].ranges, batch[k][1].pose, batch["worlds"], p)
                      for k in ("second", "first"))
            c0 = jax.tree_util.tree_map(lambda x: np.roll(x, -shift, axis=0), c0)
            tau = np.asarray(_tau_b(c1, _snap_b(c0), P))
            tau_d = np.asarray(tau_dense_b(c1, c0))
            for i in range(B):
                want = coincidence_tau_ref(as_ref(take(c1, i)), as_ref(take(c0, i)))
                np.testing.assert_array_equal(tau[i], want)
                np.testing.assert_array_equal(tau_d[i], want)
                seen += np.bincount(want[np.asarray(c1.beam_cluster[i]) >= 0], minlength=10)
    # the cases cover the overlaps of offsets 0, 1 and 2 along both axes, straight and diagonal
    assert all(seen[v] > 0 for v in (0, 2, 3, 4, 6, 9)), seen


def _dense_tau(cur, prev, params):
    """The dense-raster path on a bit raster unpacked to bool [R, R]."""
    R = raster_size(params)
    dense = (prev.raster[:, None] >> jnp.arange(R, dtype=jnp.uint32)[None, :]) & 1
    M = params.rw + 1
    rel = cur.point_cell - (cur.anchor - M)[None, :]
    K = params.max_clusters
    bb = cur.bbox[jnp.clip(cur.beam_cluster, 0, K - 1)]
    lo = jnp.stack([bb[:, 0], bb[:, 2]], -1) - (cur.anchor - M)[None, :]
    hi = jnp.stack([bb[:, 1], bb[:, 3]], -1) - (cur.anchor - M)[None, :]
    tau = _tau_dense(cur, prev.replace(raster=dense.astype(bool)), params, rel, lo, hi)
    return jnp.where(cur.beam_cluster >= 0, tau, 0)


def test_dense_raster_for_large_windows(pairs):
    """rw = 13 needs more than 32 bits a row: the dense path, same result as the reference."""
    p = P.replace(rw=13)
    assert not uses_bit_raster(p) and uses_bit_raster(P)
    batch = pairs[0]
    c0, c1 = (_cluster_b(batch[k][0].ranges, batch[k][1].pose, batch["worlds"], p)
              for k in ("first", "second"))
    assert c0.raster.shape == (B, raster_size(p), raster_size(p))
    tau = np.asarray(_tau_b(c1, c0, p))
    for i in range(B):
        want = coincidence_tau_ref(as_ref(take(c1, i)), as_ref(take(c0, i)))
        np.testing.assert_array_equal(tau[i], want)


# ------------------------------------------------------------------ hand-built -------------
ORIGIN = np.zeros(2, np.float32)
RES = np.float32(0.5)


def _ranges(spec):
    """Ranges [361] from (first_beam, last_beam, value) triples; +inf elsewhere."""
    r = np.full(P.n_beams, np.inf, np.float32)
    for a, b, v in spec:
        r[a:b + 1] = v
    return r


def test_eq3_breaks_and_invalid_beams():
    # equal ranges: neighbours 2 rho sin(0.25 deg) apart < 1.2 rho sin(0.5 deg): one cluster;
    # NaN, inf and rho >= rw r (4 m) end clusters; a 1 m jump starts one
    r = _ranges([(0, 99, 2.0), (100, 100, np.nan), (101, 150, 2.0), (151, 200, 3.0),
                 (211, 220, 3.999), (221, 230, 4.0), (231, 240, 3.5)])
    c = _cluster(r, np.array([1.0, 1.0, 0.3], np.float32), ORIGIN, RES, P)
    bc = np.asarray(c.beam_cluster)
    expect = np.full(P.n_beams, -1)
    for k, (a, b) in enumerate([(0, 99), (101, 150), (151, 200), (211, 220), (231, 240)]):
        expect[a:b + 1] = k
    np.testing.assert_array_equal(bc, expect)
    assert int(c.overflow) == 0 and int(c.mask.sum()) == 5
    np.testing.assert_array_equal(c.n_points[:5], [100, 50, 50, 10, 10])
    # Eq. 6: polar means taken to the world with Eq. 1
    a_bar = np.deg2rad(-90 + 0.5 * 49.5)
    np.testing.assert_allclose(c.center[0], [1 + 2 * np.cos(0.3 + a_bar),
                                             1 + 2 * np.sin(0.3 + a_bar)], atol=1e-5)


def test_eq3_convention_lambda_and_theta0():
    """A new cluster starts when the gap EXCEEDS the threshold: lambda below 1 splits an arc
    of equal ranges into single points; theta0 joins a small range step."""
    r = _ranges([(0, 19, 2.0)])
    pose = np.array([1.0, 1.0, 0.0], np.float32)
    one = _cluster(r, pose, ORIGIN, RES, P)
    split = _cluster(r, pose, ORIGIN, RES, P.replace(lam=0.9))
    assert int(one.mask.sum()) == 1 and int(one.n_points[0]) == 20
    assert int(split.mask.sum()) == 20 and np.all(np.asarray(split.n_points[:20]) == 1)
    step = _ranges([(0, 9, 2.0), (10, 19, 2.05)])
    assert int(_cluster(step, pose, ORIGIN, RES, P).mask.sum()) == 2
    assert int(_cluster(step, pose, ORIGIN, RES, P.replace(theta0=0.06)).mask.sum()) == 1


def test_overflow_keeps_the_largest():
    # 40 runs of 3 points and one of 30 at the end: K = 32 keeps the big one and 31 small ones
    spec = [(8 * j, 8 * j + 2, 2.0 + 0.01 * j) for j in range(40)] + [(330, 359, 3.0)]
    c = _cluster(_ranges(spec), np.array([1.0, 1.0, 0.0], np.float32), ORIGIN, RES, P)
    bc = np.asarray(c.beam_cluster)
    assert int(c.overflow) == 41 - 32
    assert np.all(bc[330:360] == 31)                              # slots in beam order
    for j in range(40):                                           # ties: first in beam order
        assert np.all(bc[8 * j:8 * j + 3] == (j if j < 31 else -1))


def test_coincidence_hand_built():
    """Current cluster: an arc over cells (6, 1) (6, 2) (6, 3); comparison points placed by
    hand. tau = max (3 - |dx|)(3 - |dy|) over comparison cells inside S_k = [6..6] x [1..3]."""
    pose = np.array([1.0, 1.0, 0.0], np.float32)
    cur = _cluster(_ranges([(150, 210, 2.0)]), pose, ORIGIN, RES, P)
    np.testing.assert_array_equal(cur.bbox[0], [6, 6, 1, 3])
    cells = np.asarray(cur.point_cell)[150:211]

    def tau_against(comp_pose, rho):
        comp = _cluster(_ranges([(180, 180, rho)]), comp_pose, ORIGIN, RES, P)
        return _tau(cur, snapshot(comp), P)[150:211], comp

    # a comparison point in cell (6, 3), scanned from another robot cell (raster shifted)
    tau, comp = tau_against(np.array([1.0, 1.5, 0.0], np.float32), 2.0)
    np.testing.assert_array_equal(comp.point_cell[180], [6, 3])
    np.testing.assert_array_equal(tau, 9 - 3 * np.abs(cells[:, 1] - 3))
    # in cell (5, 2): overlaps the templates but lies outside S_k -> no contribution
    tau, comp = tau_against(pose, 1.5)
    np.testing.assert_array_equal(comp.point_cell[180], [5, 2])
    assert np.all(tau == 0)
    # no comparison point at all
    tau, _ = tau_against(pose, np.inf)
    assert np.all(tau == 0)


def test_shapes_fixed_and_no_retrace():
    """New ranges, poses and numeric parameters reuse the one compilation of `_cluster`."""
    rng = np.random.default_rng(3)
    for lam in (1.2, 1.5, 2.0):
        r = rng.uniform(0.5, 5.0, P.n_beams).astype(np.float32)
        pose = rng.uniform(0, 3, 3).astype(np.float32)
        c = _cluster(r, pose, ORIGIN, RES, P.replace(lam=lam, theta0=0.01, min_points=2))
        assert c.beam_cluster.shape == (P.n_beams,) and c.center.shape == (P.max_clusters, 2)
        assert c.bbox.shape == (P.max_clusters, 4) and c.raster.shape == (raster_size(P),)
