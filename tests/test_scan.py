"""The JAX scanner against the NumPy reference, and its properties (SPEC §2)."""
import chex
import jax
import jax.numpy as jnp
import numpy as np
import pytest

from atcm_jax import Params, World, scan, scan_batch
from atcm_jax.geometry import beam_angles, beam_to_world, world_to_cell
from atcm_jax.reference import scan_ref, beam_to_world_ref, world_to_cell_ref

from worldgen import random_world, closed_cells_free

P = Params()
N_WORLDS_PER_KIND = 60
#: finer maps (SPEC §0: any resolution; lengths in metres, so the 4 m range crosses 27 or 80
#: cells): (resolution, grid shape, worlds), larger grids so that the range stays inside
FINE = ((0.15, (30, 30), 12), (0.05, (50, 50), 8))


def _poses(rng, world, kind):
    """A pose of the given kind in `world` (cell-unit tests are done with origin (0, 0))."""
    occ = np.asarray(world.occupancy)
    r = float(world.resolution)
    org = np.asarray(world.origin, float)
    h, w = occ.shape
    for _ in range(1000):
        if kind == "random":
            x, y = rng.uniform(-0.5 * r, (w - 0.5) * r) + org[0], rng.uniform(-0.5 * r, (h - 0.5) * r) + org[1]
            th = rng.uniform(-np.pi, np.pi)
        elif kind == "near_wall":
            iy, ix = np.argwhere(occ)[rng.integers(occ.sum())] if occ.any() else (0, 0)
            d = rng.choice([1e-3, 1e-2, 0.05])
            side = rng.integers(4)
            along = rng.uniform(-0.45, 0.45) * r
            cx, cy = org[0] + ix * r, org[1] + iy * r
            x, y = [(cx + r / 2 + d, cy + along), (cx - r / 2 - d, cy + along),
                    (cx + along, cy + r / 2 + d), (cx + along, cy - r / 2 - d)][side]
            th = rng.uniform(-np.pi, np.pi)
        elif kind == "cell_edge":
            ix, iy = rng.integers(0, w), rng.integers(0, h)
            x = org[0] + (ix + 0.5) * r
            y = org[1] + (iy + rng.choice([0.5, rng.uniform(-0.5, 0.5)])) * r
            th = np.deg2rad(0.5 * rng.integers(-360, 360)) if rng.random() < 0.5 else rng.uniform(-np.pi, np.pi)
        elif kind == "grid_line":
            ix, iy = rng.integers(0, w), rng.integers(0, h)
            x = org[0] + (ix + rng.choice([0.5, 0.0, 0.25])) * r
            y = org[1] + (iy + 0.5) * r
            th = float(rng.choice([0.0, np.pi / 2, np.pi, -np.pi / 2, np.pi / 4]))
        else:
            raise ValueError(kind)
        u, v = (x - org[0]) / r + 0.5, (y - org[1]) / r + 0.5
        xf, yf = np.float32(x), np.float32(y)
        uf, vf = (float(xf) - org[0]) / r + 0.5, (float(yf) - org[1]) / r + 0.5
        if closed_cells_free(occ, uf, vf) and closed_cells_free(occ, u, v):
            return np.array([x, y, th], np.float32)
    return None


def _make_cases(seed):
    rng = np.random.default_rng(seed)
    cases = []
    for kind in ("random", "near_wall", "cell_edge", "grid_line"):
        made = 0
        while made < N_WORLDS_PER_KIND:
            if kind == "random":
                r = float(rng.choice([0.5, 0.25, 0.3]))
                origin = tuple(rng.uniform(-3, 3, 2))
            else:
                r, origin = 0.5, (0.0, 0.0)
            wld = random_world(rng, r=r, origin=origin, overlap_static=rng.random() < 0.5,
                               density=rng.uniform(0.05, 0.35))
            pose = _poses(rng, wld, kind)
            if pose is None:
                continue
            cases.append((kind, wld, pose, float(rng.uniform(0, 3))))
            made += 1
    for r, shape, n in FINE:
        made = 0
        while made < n:
            kind = ("random", "near_wall", "cell_edge", "grid_line")[made % 4]
            wld = random_world(rng, shape=shape, r=r, overlap_static=rng.random() < 0.5,
                               density=rng.uniform(0.02, 0.1))
            pose = _poses(rng, wld, kind)
            if pose is None:
                continue
            cases.append((kind, wld, pose, float(rng.uniform(0, 3))))
            made += 1
    return cases


def _group_scan(cases, params):
    """Scan every case, one `scan_batch` per (resolution, grid shape) with `params` bound to
    that resolution (a batch has one resolution; its cell counts are static)."""
    groups = {}
    for i, c in enumerate(cases):
        groups.setdefault((float(c[1].resolution), np.asarray(c[1].occupancy).shape), []).append(i)
    ranges = [None] * len(cases)
    hits = [None] * len(cases)
    for (r, _), idx in groups.items():
        pr = params.for_resolution(r)
        worlds = World.stack([cases[i][1] for i in idx])
        poses = jnp.stack([cases[i][2] for i in idx])
        ts = jnp.asarray([cases[i][3] for i in idx], jnp.float32)
        out = jax.jit(lambda w, p, t: scan_batch(w, p, t, pr))(worlds, poses, ts)
        for j, i in enumerate(idx):
            ranges[i], hits[i] = np.asarray(out.ranges[j]), np.asarray(out.hit[j])
    return np.stack(ranges), np.stack(hits)


CASES = _make_cases(1234)


@pytest.fixture(scope="module")
def jax_scans():
    return _group_scan(CASES, P)


def _close(a, b, tol):
    both_inf = np.isinf(a) & np.isinf(b)
    with np.errstate(invalid="ignore"):
        return both_inf | (np.isfinite(a) & np.isfinite(b) & (np.abs(a - b) <= tol))


def test_scan_matches_reference_on_random_worlds(jax_scans):
    """>= 200 worlds; every beam equal within 1e-5 m, except beams that the reference itself
    shows to be ill-conditioned (their range jumps under a 1e-5 m pose perturbation), which
    must still fall inside the perturbed reference's range of values and stay very rare."""
    ranges, hits = jax_scans
    assert len(CASES) >= 200
    assert {round(float(c[1].resolution), 6) for c in CASES} >= {0.5, 0.25, 0.15, 0.05}
    n_beams = n_ill = 0
    kinds_seen = set()
    for i, (kind, wld, pose, t) in enumerate(CASES):
        ref_r, ref_h = scan_ref(wld, pose, t, P)
        ok = _close(ranges[i], ref_r, 1e-5)
        n_beams += ok.size
        kinds_seen.add(kind)
        bad = np.nonzero(~ok)[0]
        if bad.size:
            alts = []
            for dp in ([1e-5, 0, 0], [-1e-5, 0, 0], [0, 1e-5, 0], [0, -1e-5, 0], [0, 0, 1e-6],
                       [0, 0, -1e-6]):
                alts.append(scan_ref(wld, pose.astype(float) + dp, t, P, beams=bad)[0][bad])
            alts = np.stack(alts)
            spread = ~np.all(_close(alts, alts[:1], 1e-5), axis=0)
            assert np.all(spread), (f"{kind} world {i}: beams {bad[~spread]} differ: "
                                    f"jax {ranges[i][bad[~spread]]} ref {ref_r[bad[~spread]]}")
            big = np.where(np.isinf(alts), 1e9, alts)
            mine = np.where(np.isinf(ranges[i][bad]), 1e9, ranges[i][bad])
            assert np.all((mine >= big.min(0) - 1e-5) & (mine <= big.max(0) + 1e-5))
            n_ill += bad.size
        good = ok & ~np.isin(np.arange(ok.size), bad)
        np.testing.assert_array_equal(hits[i][good], ref_h[good], err_msg=f"{kind} world {i}")
    assert kinds_seen == {"random", "near_wall", "cell_edge", "grid_line"}
    assert n_ill <= 1e-3 * n_beams, f"{n_ill} ill-conditioned beams of {n_beams}"


def test_ranges_are_positive_or_inf_and_hits_consistent(jax_scans):
    ranges, hits = jax_scans
    rmax = np.full((len(CASES), 1), P.range_m)         # metres at every resolution
    finite = np.isfinite(ranges)
    # zero only when the robot stands inside a (moving) obstacle: start cells are free
    zero = ranges == 0
    assert np.all(hits[zero] >= 1)
    for i in np.nonzero(zero.any(1))[0]:
        assert zero[i].all(), "inside an obstacle, every beam returns 0"
    assert np.all(ranges[finite & ~zero] > 0)
    assert np.all(ranges[finite] <= rmax.repeat(ranges.shape[1], 1)[finite] + 1e-6)
    assert np.all(np.isposinf(ranges[~finite]))
    assert np.array_equal(hits == -1, ~finite)
    assert np.all(hits <= P.max_dynamic)


def test_finite_static_hits_lie_on_an_occupied_cell_boundary(jax_scans):
    ranges, hits = jax_scans
    alpha = np.asarray(beam_angles(P), float)
    for i, (kind, wld, pose, t) in enumerate(CASES[:80]):
        occ = np.pad(np.asarray(wld.occupancy), 1, constant_values=True)
        r = float(wld.resolution)
        org = np.asarray(wld.origin, float)
        sel = hits[i] == 0
        ang = float(pose[2]) + alpha[sel]
        px = pose[0] + ranges[i][sel] * np.cos(ang)
        py = pose[1] + ranges[i][sel] * np.sin(ang)
        u, v = (px - org[0]) / r + 0.5 + 1, (py - org[1]) / r + 0.5 + 1   # padded cell units
        for uu, vv in zip(u, v):
            near = [(int(np.floor(uu + du)), int(np.floor(vv + dv)))
                    for du in (-1e-4, 1e-4) for dv in (-1e-4, 1e-4)]
            on_edge = min(abs(uu - round(uu)), abs(vv - round(vv))) < 1e-4
            assert on_edge and any(occ[b, a] for a, b in near
                                   if 0 <= b < occ.shape[0] and 0 <= a < occ.shape[1])


def test_vmap_equals_loop_and_one_trace_per_shape():
    rng = np.random.default_rng(7)
    worlds = [random_world(rng) for _ in range(6)]
    poses = jnp.stack([w.start for w in worlds])

    @jax.jit
    @chex.assert_max_traces(n=1)
    def one(w, p, t):
        return scan(w, p, t, P)

    chex.clear_trace_counter()
    loop = [one(w, p, 0.5) for w, p in zip(worlds, poses)]
    batched = jax.jit(lambda w, p: scan_batch(w, p, 0.5, P))(World.stack(worlds), poses)
    for i, s in enumerate(loop):
        np.testing.assert_array_equal(np.asarray(batched.ranges[i]), np.asarray(s.ranges))
        np.testing.assert_array_equal(np.asarray(batched.hit[i]), np.asarray(s.hit))
    # a new numeric parameter value reuses the compiled function
    one(worlds[0], poses[0], 0.7)


def test_numeric_params_are_traced_and_vmappable():
    rng = np.random.default_rng(3)
    w = random_world(rng)
    f = jax.jit(chex.assert_max_traces(n=1)(lambda p: scan(w, w.start, 0.0, p).ranges))
    chex.clear_trace_counter()
    a = f(P)
    b = f(P.replace(fov_start_deg=-80.0))
    assert not np.array_equal(np.asarray(a), np.asarray(b))
    sweep = jax.vmap(lambda s: scan(w, w.start, 0.0, P.replace(beam_step_deg=s)).ranges)(
        jnp.asarray([0.5, 0.25]))
    np.testing.assert_allclose(np.asarray(sweep[0]), np.asarray(a), atol=1e-5)


def test_noise_and_dropout():
    rng = np.random.default_rng(5)
    w = random_world(rng, density=0.4, n_dyn=0)
    p = P.replace(noise_std=0.01, dropout=0.2)
    clean = np.asarray(scan(w, w.start, 0.0, p).ranges)
    keys = jax.random.split(jax.random.PRNGKey(0), 400)
    noisy = np.asarray(jax.vmap(lambda k: scan(w, w.start, 0.0, p, key=k).ranges)(keys))
    dropped = np.isnan(noisy)
    assert abs(dropped.mean() - 0.2) < 0.01
    fin = np.isfinite(clean)
    assert fin.sum() > 20
    err = (noisy - clean)[:, fin][~dropped[:, fin]]
    assert abs(err.std() - 0.01) < 1e-3 and abs(err.mean()) < 1e-3
    assert np.all(np.isinf(noisy[:, ~fin][~dropped[:, ~fin]]))
    # the same key gives the same scan
    a = scan(w, w.start, 0.0, p, key=keys[3]).ranges
    np.testing.assert_array_equal(np.asarray(a), noisy[3])


def test_dynamic_obstacles_move_and_switch_on_and_off():
    occ = np.zeros((20, 20), bool)
    dyn = [dict(shape="disc", radius=0.3, position=(4.0, 1.0), velocity=(0.0, 0.5), t_on=1.0,
                t_off=5.0)]
    w = World.from_grid(occ, start=(1.0, 3.0, 0.0), goal=(8, 8), dynamic=dyn)
    mid = P.n_beams // 2        # straight ahead
    r_before = scan(w, w.start, 0.5, P)
    r_on = scan(w, w.start, 5.0 - 1e-3, P)       # at t=5 the disc is at y=3: dead ahead
    r_during = scan(w, w.start, 4.999, P)
    r_after = scan(w, w.start, 5.0, P)
    assert int(r_before.hit[mid]) == -1 and int(r_after.hit[mid]) == -1
    assert int(r_on.hit[mid]) == 1
    np.testing.assert_allclose(float(r_during.ranges[mid]), 4.0 - 1.0 - 0.3, atol=1e-3)


def test_eq1_and_eq2_match_reference():
    rng = np.random.default_rng(11)
    pose = rng.uniform(-5, 5, 3)
    rho, alpha = rng.uniform(0, 4, 50), rng.uniform(-np.pi, np.pi, 50)
    jx = np.asarray(beam_to_world(jnp.asarray(pose, jnp.float32), jnp.asarray(rho, jnp.float32),
                                  jnp.asarray(alpha, jnp.float32)))
    rx = np.array([beam_to_world_ref(pose, a, b) for a, b in zip(rho, alpha)])
    np.testing.assert_allclose(jx, rx, atol=1e-5)
    xy = rng.uniform(-5, 5, (200, 2)).astype(np.float32)
    jc = np.asarray(world_to_cell(jnp.asarray(xy), jnp.asarray([0.1, -0.2]), 0.5))
    rc = np.array([world_to_cell_ref(q.astype(float), (0.1, -0.2), 0.5) for q in xy])
    # float32 vs float64 may round a point within 1e-6 of a cell edge differently
    edge = np.abs(((xy - [0.1, -0.2]) / 0.5 + 0.5) % 1.0) < 1e-5
    np.testing.assert_array_equal(jc[~edge.any(1)], rc[~edge.any(1)])
    # Eq. 2 on exact cell centres and edges
    assert np.asarray(world_to_cell(jnp.asarray([[0.0, 0.0], [0.25, -0.25], [0.74, 0.76]]), (0, 0), 0.5)).tolist() == [[0, 0], [1, 0], [1, 2]]


def test_one_trace_per_resolution_and_mixed_batches_refused():
    """The cell counts are static per resolution: two maps of one resolution share a trace
    (the public `scan` binds the Params to the world's resolution); a batch mixing
    resolutions is refused rather than scanned with the wrong number of crossings."""
    rng = np.random.default_rng(8)
    worlds = [random_world(rng, shape=(30, 30), r=0.15, density=0.05) for _ in range(2)]

    @jax.jit
    @chex.assert_max_traces(n=1)
    def one(w, p):
        return scan(w, w.start, 0.0, p).ranges

    chex.clear_trace_counter()
    p15 = P.for_resolution(0.15)
    a = [np.asarray(one(w, p15)) for w in worlds]
    for w, ra in zip(worlds, a):
        np.testing.assert_array_equal(ra, np.asarray(scan(w, w.start, 0.0, P).ranges))
    # beyond 8 cells (1.2 m): the range is 4 m, not the old 8 cells
    assert max(np.max(np.where(np.isfinite(ra), ra, 0.0)) for ra in a) > 1.5
    occ = np.zeros((10, 10), bool)
    mixed = World.stack([World.from_grid(occ, resolution=r, start=(1.0, 1.0, 0.0),
                                         goal=(2.0, 2.0)) for r in (0.5, 0.25)])
    with pytest.raises(ValueError, match="World.resolution"):
        scan_batch(mixed, jnp.zeros((2, 3)), 0.0, P)


def test_fine_tables_path_equals_the_crossings(jax_scans):
    """`scan(..., tables=fine_tables(...))` (row runs with band skipping, `_fine_ray_cells`)
    on the 0.05 m cases of `CASES` (every kind of pose, 361 beams each): every beam equals
    the crossing scanner (checked against the reference above) within 1e-5 m, but for beams
    that the reference itself shows to be ill-conditioned (a 1e-5 m / 1e-6 rad pose change
    moves their range); hit ids equal."""
    from atcm_jax.scan import fine_tables
    idx = [i for i, c in enumerate(CASES) if abs(float(c[1].resolution) - 0.05) < 1e-9]
    pr = P.for_resolution(0.05)
    assert pr.scan_cells == 80 and len(idx) == 8
    assert {CASES[i][0] for i in idx} == {"random", "near_wall", "cell_edge", "grid_line"}
    W = World.stack([CASES[i][1] for i in idx])
    poses = jnp.stack([CASES[i][2] for i in idx])
    ts = jnp.asarray([CASES[i][3] for i in idx], jnp.float32)
    tab = jax.vmap(lambda o: fine_tables(o, pr.scan_cells))(W.occupancy)
    got = scan_batch(W, poses, ts, pr, tables=tab)
    got_r, want = np.asarray(got.ranges), jax_scans[0][idx]
    assert np.mean(np.isfinite(want)) > 0.5
    ok = _close(got_r, want, 1e-5)
    for b in np.nonzero(~ok.all(1))[0]:
        bad = np.nonzero(~ok[b])[0]
        alts = np.stack([scan_ref(CASES[idx[b]][1], np.asarray(poses[b], float) + dp,
                                  float(ts[b]), P, beams=bad)[0][bad]
                         for dp in ([1e-5, 0, 0], [-1e-5, 0, 0], [0, 1e-5, 0], [0, -1e-5, 0],
                                    [0, 0, 1e-6], [0, 0, -1e-6])])
        assert np.all(~np.all(_close(alts, alts[:1], 1e-5), axis=0)), (b, bad)
    assert (~ok).sum() <= 1e-3 * ok.size
    np.testing.assert_array_equal(np.asarray(got.hit)[ok], jax_scans[1][idx][ok])
