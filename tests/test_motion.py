"""Unicycle, steering and the contact test against the reference (SPEC §1)."""
import jax
import pytest
import jax.numpy as jnp
import numpy as np

from atcm_jax import Params, World
from atcm_jax.motion import (PATCH, collision_patch_ok, dynamic_distance, static_distance,
                             steer, unicycle)
from atcm_jax.reference import (dynamic_distance_ref, static_distance_ref, steer_ref,
                                unicycle_ref)

from worldgen import random_world

P = Params()


def test_steer_and_unicycle_match_reference_and_respect_limits():
    rng = np.random.default_rng(0)
    poses = rng.uniform([-5, -5, -np.pi], [5, 5, np.pi], (300, 3)).astype(np.float32)
    targets = rng.uniform(-np.pi, np.pi, 300).astype(np.float32)
    speeds = rng.uniform(-0.2, 1.0, 300).astype(np.float32)
    v, w = jax.jit(jax.vmap(lambda p, h, s: steer(p, h, s, P)))(poses, targets, speeds)
    nxt = jax.jit(jax.vmap(lambda p, a, b: unicycle(p, a, b, P.dt)))(poses, v, w)
    v, w, nxt = np.asarray(v), np.asarray(w), np.asarray(nxt)
    assert np.all(v >= 0) and np.all(v <= P.v_max + 1e-6)
    assert np.all(np.abs(w) <= P.omega_max + 1e-6)
    for i in range(300):
        rv, rw = steer_ref(poses[i].astype(float), float(targets[i]), float(speeds[i]), P)
        np.testing.assert_allclose([v[i], w[i]], [rv, rw], atol=1e-5)
        ref = unicycle_ref(poses[i].astype(float), float(v[i]), float(w[i]), P.dt)
        np.testing.assert_allclose(nxt[i, :2], ref[:2], atol=1e-5)
        assert abs(np.angle(np.exp(1j * (nxt[i, 2] - ref[2])))) < 1e-5
        # it moves exactly v*dt along its new heading
        np.testing.assert_allclose(np.hypot(*(nxt[i, :2] - poses[i, :2])), v[i] * P.dt, atol=1e-5)


def _segments(rng, world, n):
    occ = np.asarray(world.occupancy)
    free = np.argwhere(~occ)
    out = []
    for _ in range(n):
        iy, ix = free[rng.integers(len(free))]
        a = np.array([ix, iy], float) * 0.5 + rng.uniform(-0.25, 0.25, 2)
        step = rng.uniform(0, P.v_max * P.dt)
        ang = rng.uniform(-np.pi, np.pi)
        out.append((a, a + step * np.array([np.cos(ang), np.sin(ang)])))
    return out


def test_static_distance_matches_dense_reference():
    rng = np.random.default_rng(1)
    assert collision_patch_ok(P, 0.5)
    f = jax.jit(jax.vmap(lambda w, a, b: static_distance(w.occupancy, w.origin, w.resolution, a, b)))
    worlds, A, B = [], [], []
    for _ in range(12):
        w = random_world(rng, density=0.3)
        for a, b in _segments(rng, w, 4):
            worlds.append(w), A.append(a), B.append(b)
    d = np.asarray(f(World.stack(worlds), jnp.asarray(np.array(A), jnp.float32),
                     jnp.asarray(np.array(B), jnp.float32)))
    cap = (PATCH - 0.5) * 0.5
    for i, (w, a, b) in enumerate(zip(worlds, A, B)):
        ref = static_distance_ref(w.occupancy, w.origin, 0.5, a, b, samples=401)
        np.testing.assert_allclose(d[i], min(ref, cap), atol=2e-4)
        # the contact decision agrees whenever it is not within the sampling error
        if abs(ref - P.robot_radius) > 1e-3:
            assert (d[i] <= P.robot_radius) == (ref <= P.robot_radius)


def test_contact_inside_a_step_is_not_missed():
    """A step whose endpoints are both clear but whose middle grazes a cell corner."""
    occ = np.zeros((10, 10), bool)
    occ[5, 5] = True                               # square [2.25, 2.75]^2
    w = World.from_grid(occ, start=(1.0, 1.0, 0.0), goal=(4.0, 4.0))
    a = jnp.asarray([2.75 + 0.15, 2.75 - 0.05 - 0.25], jnp.float32)   # right of the cell
    b = jnp.asarray([2.75 - 0.05, 2.75 + 0.15 + 0.0], jnp.float32)    # above the cell
    ends = [float(static_distance(w.occupancy, w.origin, w.resolution, p, p)) for p in (a, b)]
    assert min(ends) > 0.14
    mid = float(static_distance(w.occupancy, w.origin, w.resolution, a, b))
    assert mid < 0.08
    ref = static_distance_ref(occ, (0, 0), 0.5, np.asarray(a, float), np.asarray(b, float), 2001)
    np.testing.assert_allclose(mid, ref, atol=1e-4)


def test_dynamic_distance_matches_dense_reference():
    rng = np.random.default_rng(2)
    f = jax.jit(jax.vmap(lambda w, a, b, t: dynamic_distance(w, a, b, t, t + P.dt)))
    worlds, A, B, T = [], [], [], []
    for _ in range(40):
        w = random_world(rng, n_dyn=3, density=0.1)
        (a, b), = _segments(rng, w, 1)
        worlds.append(w), A.append(a), B.append(b), T.append(rng.uniform(0, 3))
    d = np.asarray(f(World.stack(worlds), jnp.asarray(np.array(A), jnp.float32),
                     jnp.asarray(np.array(B), jnp.float32), jnp.asarray(T, jnp.float32)))
    for i in range(40):
        ref = dynamic_distance_ref(worlds[i], A[i], B[i], T[i], T[i] + P.dt, samples=801)
        fin = np.isfinite(ref)
        assert np.array_equal(fin, np.isfinite(d[i]))
        # inside a disc the reference is negative too; inside a box both are 0
        np.testing.assert_allclose(d[i][fin], ref[fin], atol=3e-4)


# ------------------------------------------------------------------ any resolution ----
def _near_wall_segments(rng, occ, r, n):
    """Steps of length <= v_max dt from free points near occupied cells (within ~R + step of
    one), so that many of them touch or nearly touch a cell."""
    h, w = occ.shape
    occupied = np.argwhere(occ)
    out = []
    while len(out) < n:
        iy, ix = occupied[rng.integers(len(occupied))]
        a = np.array([ix, iy], float) * r + rng.uniform(-1, 1, 2) * (0.5 * r + 0.35)
        if not (0 <= a[0] / r + 0.5 < w and 0 <= a[1] / r + 0.5 < h):
            continue
        step = rng.uniform(0, P.v_max * P.dt)
        ang = rng.uniform(-np.pi, np.pi)
        out.append((a, a + step * np.array([np.cos(ang), np.sin(ang)])))
    return out


@pytest.mark.parametrize("r,shape", [(0.5, (12, 12)), (0.15, (24, 24)), (0.05, (40, 40))])
def test_swept_contact_is_exact_at_any_resolution(r, shape):
    """The contact test's patch (params.patch_cells at the map's resolution) sees every cell a
    step can touch: its distance equals the dense reference's over the whole map (up to the
    reach it reports), and no contact goes unreported."""
    pr = P.for_resolution(r)
    assert collision_patch_ok(pr, r)
    rng = np.random.default_rng(int(r * 1000))
    f = jax.jit(jax.vmap(lambda w, a, b: static_distance(w.occupancy, w.origin, w.resolution,
                                                          a, b, pr.patch_cells)))
    worlds, A, B = [], [], []
    for _ in range(6):
        w = random_world(rng, shape=shape, r=r, density=0.08)
        for a, b in _near_wall_segments(rng, np.asarray(w.occupancy), r, 8):
            worlds.append(w), A.append(a), B.append(b)
    d = np.asarray(f(World.stack(worlds), jnp.asarray(np.array(A), jnp.float32),
                     jnp.asarray(np.array(B), jnp.float32)))
    cap = (pr.patch_cells - 0.5) * r
    assert cap >= P.robot_radius + P.v_max * P.dt
    R = P.robot_radius
    touched = 0
    for i, (w, a, b) in enumerate(zip(worlds, A, B)):
        ref = static_distance_ref(w.occupancy, w.origin, r, a, b, samples=201)
        np.testing.assert_allclose(d[i], min(ref, cap), atol=2e-4)
        if ref <= R - 1e-3:
            touched += 1
            assert d[i] <= R, "an unreported contact"
        if ref > R + 1e-3:
            assert d[i] > R
    assert touched >= 3                       # the property was exercised


@pytest.mark.parametrize("r", [0.5, 0.15, 0.05])
def test_clearance_test_is_exact_at_any_resolution(r):
    """`window.near_occupied` at reach params.clear_cells (bit codes up to 2 cells, row
    distances beyond) equals the brute-force reference for R + margin and the safety guard."""
    from atcm_jax.reference import near_occupied_ref
    from atcm_jax.window import near_occupied, neighbourhood_codes
    pr = P.for_resolution(r)
    reach = pr.clear_cells
    rng = np.random.default_rng(7 + int(r * 100))
    h = w = int(round(3.0 / r))
    occ = rng.random((h, w)) < 0.03
    occ[h // 3, :w // 2] = True
    codes = neighbourhood_codes(jnp.asarray(occ), reach)
    pts = rng.uniform(-0.2, w * r, (400, 2))
    for clearance in (P.robot_radius + P.margin, P.robot_radius + 0.5 * P.margin, 0.05):
        got = np.asarray(jax.jit(lambda p: near_occupied(p, codes, jnp.zeros(2), r, clearance,
                                                         reach))(jnp.asarray(pts, jnp.float32)))
        for i, p in enumerate(pts):
            want = near_occupied_ref(p, occ, (0.0, 0.0), r, clearance)
            if got[i] != want:       # only a float32 tie at the clearance itself may differ
                u, v = p / r + 0.5
                assert abs(_dist_cells(occ, u, v) - clearance / r) < 1e-3, (p, got[i], want)


def _dist_cells(occ, u, v):
    h, w = occ.shape
    best = min(u, v, w - u, h - v)
    for iy, ix in np.argwhere(occ):
        ex = max(ix - u, 0.0, u - (ix + 1))
        ey = max(iy - v, 0.0, v - (iy + 1))
        best = min(best, float(np.hypot(ex, ey)))
    return best
