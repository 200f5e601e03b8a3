"""Window map (SPEC §1) and rolling window / sub-target (SPEC §8) against the reference."""
import math

import chex
import jax
import jax.numpy as jnp
import numpy as np
import pytest

from atcm_jax import Params, scan
from atcm_jax.prediction import DYNAMIC, NEW, STATIC
from atcm_jax.reference.decision import (crossed_cells_ref, near_occupied_ref,
                                         sub_target_ref, update_perceived_ref,
                                         update_window_ref)
from atcm_jax.window import (MARK_NUDGE, fast_atan2, near_occupied, neighbourhood_codes,
                             sub_target, update_perceived, update_window)

from worldgen import random_world, resample_world

# the paper's sub-target rule: update_window alone (the default, subtarget="memory", needs the
# robot's coarse memory: tests/test_memory.py)
P = Params(subtarget="euclid")
ORIGIN = np.array([0.0, 0.0], np.float32)


@jax.jit
def _update(perceived, pose, ranges, label, origin, r, params):
    return update_perceived(perceived, pose, ranges, label, origin, r, params)


@jax.jit
def _near(points, grid, origin, r, clearance):
    return near_occupied(points, neighbourhood_codes(grid), origin, r, clearance)


@jax.jit
def _near2(points, grid, origin, r, clearance):
    return near_occupied(points, neighbourhood_codes(grid, 2), origin, r, clearance, 2)


@jax.jit
def _window(center, target, pose, goal, grid, origin, r, force, params):
    return update_window(center, target, pose, goal, grid, origin, r, params, force=force)


@jax.jit
def _sub_target(center, goal, grid, origin, r, params):
    return sub_target(center, goal, neighbourhood_codes(grid), origin, r, params)


def test_fast_atan2():
    rng = np.random.default_rng(0)
    y, x = rng.normal(size=(2, 10000)).astype(np.float32)
    err = np.abs(np.angle(np.exp(1j * (np.asarray(fast_atan2(y, x)) - np.arctan2(y, x)))))
    assert err.max() < 2e-5
    assert float(fast_atan2(jnp.float32(0), jnp.float32(-1))) == pytest.approx(math.pi)


# ------------------------------------------------------------------ clearance test --------
@pytest.mark.parametrize("clearance,reach", [(0.3, 1), (0.5, 1), (0.12, 1), (0.8, 2)])
def test_near_occupied_matches_reference(clearance, reach):
    rng = np.random.default_rng(1)
    grid = rng.random((12, 15)) < (0.2 if reach == 1 else 0.04)
    origin = np.array([-0.7, 1.9], np.float32)
    r = 0.5
    pts = (origin + rng.uniform(-1.0, [8.0, 6.5], (3000, 2))).astype(np.float32)
    near = _near if reach == 1 else _near2        # exact up to `reach` cells of clearance
    got = np.asarray(near(pts, grid, origin, np.float32(r), np.float32(clearance)))
    occ = [(ix, iy) for iy in range(12) for ix in range(15) if grid[iy, ix]]
    n = 0
    for p, g in zip(pts, got):
        # skip points within 1e-4 cells of the decision (distance == clearance)
        u, v = (p - origin) / r + 0.5
        d = min([math.hypot(max(ix - u, 0, u - ix - 1), max(iy - v, 0, v - iy - 1))
                 for ix, iy in occ] + [max(0.0, min(u, v, 15 - u, 12 - v))])
        if abs(d - clearance / r) < 1e-4:
            continue
        n += 1
        assert g == near_occupied_ref(p, grid, origin, r, clearance, occ)
    assert n > 2900 and 0.2 < got.mean() < 0.95


@pytest.mark.parametrize("reach,shape", [(3, (41, 40)), (6, (32, 31)), (10, (90, 97)),
                                         (17, (60, 140)), (30, (160, 150))])
def test_bit_rows_equal_the_distance_table(reach, shape):
    """The clearance test on the map's bits (`_row_bits`, reaches 3..MAX_BITS_REACH) answers
    exactly as the per-cell distance table (`_row_distances`, beyond): random maps, points
    inside, on cell faces and outside the map (both exact for clearances up to `reach`
    cells; the table is checked against the brute-force reference in test_motion.py)."""
    from atcm_jax.window import _near_bits, _near_rows, _row_bits, _row_distances
    rng = np.random.default_rng(reach)
    h, w = shape
    r = np.float32(0.5 / reach)
    grids = rng.random((4, h, w)) < 0.02 / reach ** 2
    grids[0, h // 2, :] = True                     # a wall across the map
    origin = jnp.array([0.3, -0.2], jnp.float32)
    lo, hi = -3 * reach * r, (np.array([w, h]) + 3 * reach) * r
    pts = rng.uniform(lo, hi, (4, 3000, 2)).astype(np.float32)
    pts[:, :400, 0] = np.round(pts[:, :400, 0] / r) * r + 0.3 - 0.5 * r      # on cell faces
    pts[:, 400:800, 1] = np.round(pts[:, 400:800, 1] / r) * r - 0.2 - 0.5 * r
    for clearance in (reach * r, np.float32(0.93 * reach * r), np.float32(0.3 * reach * r)):
        def both(g, p, c=clearance):
            x, y = p[:, 0], p[:, 1]
            return (_near_bits(x, y, _row_bits(g, reach), origin, r, c, reach),
                    _near_rows(x, y, _row_distances(g, reach), origin, r, c, reach))
        got, want = (np.asarray(a) for a in jax.jit(jax.vmap(both))(grids, pts))
        np.testing.assert_array_equal(got, want)
        assert 0.2 < want.mean() < 0.99


def test_near_occupied_exact_distances():
    grid = np.zeros((10, 10), bool)
    grid[5, 5] = True                          # the square [2.25, 2.75]^2 at r = 0.5
    r, c = np.float32(0.5), np.float32(0.3)
    pts = np.array([[2.5, 2.5], [2.0, 2.5], [1.94, 2.5], [2.5, 3.04], [2.5, 3.06],
                    [2.75 + 0.21, 2.75 + 0.21], [2.75 + 0.22, 2.75 + 0.22],   # corner: 0.297, 0.311
                    [0.04, 3.0], [-1.0, 3.0], [4.0, 4.0]], np.float32)
    want = [True, True, False, True, False, True, False, True, True, False]
    assert list(np.asarray(_near(pts, grid, ORIGIN, r, c))) == want


# ------------------------------------------------------------------ window map ------------
def _scan_case(rng, params=P):
    while True:
        world = random_world(rng, n_dyn=int(rng.integers(0, 3)))
        occ = np.asarray(world.occupancy)
        free = np.argwhere(~occ)
        iy, ix = free[rng.integers(len(free))]
        pose = np.array([ix * 0.5 + rng.uniform(-0.2, 0.2), iy * 0.5 + rng.uniform(-0.2, 0.2),
                         rng.uniform(-np.pi, np.pi)], np.float32)
        ranges = np.asarray(scan(world, pose, 0.5, params).ranges).copy()
        if np.median(ranges) > 1.0:            # not boxed in (or inside a moving obstacle)
            break
    ranges[rng.random(ranges.shape) < 0.05] = np.nan
    label = rng.integers(-1, 3, ranges.shape).astype(np.int32)
    return world, occ, pose, ranges, label


def test_update_perceived_matches_reference():
    rng = np.random.default_rng(2)
    for trial in range(6):
        world, occ, pose, ranges, label = _scan_case(rng)
        before = rng.random(occ.shape) < 0.4
        r = np.float32(world.resolution)
        got = np.asarray(_update(before, pose, ranges, label, world.origin, r, P))
        sure, maybe = update_perceived_ref(before, pose, ranges, label, world.origin, r, P,
                                           slack=1e-4)
        assert np.all(maybe <= got) and np.all(got <= sure), trial
        assert (before & ~got).any()                     # something was cleared
        # marks: every STATIC / NEW point's cell (Eq. 2, just beyond the hit) is occupied
        ok = np.isfinite(ranges) & np.isin(label, [STATIC, NEW])
        a = pose[2] + np.deg2rad(-90 + 0.5 * np.arange(361))
        rho = ranges + MARK_NUDGE * r
        cells = np.floor((pose[:2, None] + rho * np.stack([np.cos(a), np.sin(a)])) / r + 0.5)
        for ix, iy in cells[:, ok].T.astype(int):
            if 0 <= ix < occ.shape[1] and 0 <= iy < occ.shape[0]:
                assert got[iy, ix]


def test_clearing_is_sound_and_keeps_true_walls():
    rng = np.random.default_rng(3)
    for trial in range(4):
        world, occ, pose, ranges, _ = _scan_case(rng)
        r = np.float32(world.resolution)
        everything = np.ones_like(occ)
        none = np.full(ranges.shape, -1, np.int32)
        cleared = ~np.asarray(_update(everything, pose, ranges, none, world.origin, r, P))
        crossed = crossed_cells_ref(occ.shape, pose, ranges, world.origin, r, P, grow=1e-4)
        assert not (cleared & ~crossed).any()            # only cells a beam passed through
        assert not (cleared & occ).any()                 # never a true wall cell
        exact = crossed_cells_ref(occ.shape, pose, ranges, world.origin, r, P)
        assert cleared.sum() >= 0.4 * exact.sum() > 0    # and most of those


def test_clearing_an_open_field():
    # no obstacle in range: every cell whose centre lies within the sensor range in the
    # scanned half plane is cleared; behind the robot nothing is
    grid = np.ones((40, 40), bool)
    pose = np.array([10.1, 9.9, 0.4], np.float32)
    ranges = np.full(361, np.inf, np.float32)
    out = np.asarray(_update(grid, pose, ranges, np.full(361, -1, np.int32), ORIGIN,
                             np.float32(0.5), P))
    iy, ix = np.mgrid[0:40, 0:40]
    mx, my = ix * 0.5 - pose[0], iy * 0.5 - pose[1]
    dist = np.hypot(mx, my) / 0.5
    ahead = mx * math.cos(0.4) + my * math.sin(0.4)
    inside = (dist < P.rw - 0.01) & (ahead > 0.3)
    assert not out[inside].any()
    assert out[(dist > P.rw + 0.01) | (ahead < -0.8)].all()


def test_dynamic_points_are_not_marked_and_marks_persist():
    rng = np.random.default_rng(4)
    world, occ, pose, ranges, label = _scan_case(rng)
    r = np.float32(world.resolution)
    empty = np.zeros_like(occ)
    dyn = np.full_like(label, DYNAMIC)
    assert not np.asarray(_update(empty, pose, ranges, dyn, world.origin, r, P)).any()
    static = np.full_like(label, STATIC)
    marked = np.asarray(_update(empty, pose, ranges, static, world.origin, r, P))
    assert marked.any()
    # without clearing, old marks stay and new ones are added
    noclear = P.replace(clearing=False)
    old = rng.random(occ.shape) < 0.3
    out = np.asarray(_update(old, pose, ranges, static, world.origin, r, noclear))
    np.testing.assert_array_equal(out, old | marked)
    # NaN beams clear nothing and mark nothing
    nan = np.full_like(ranges, np.nan)
    np.testing.assert_array_equal(
        np.asarray(_update(old, pose, nan, static, world.origin, r, P)), old)


# ------------------------------------------------------------------ rolling window --------
def test_sub_target_goal_inside_and_outside():
    grid = np.zeros((20, 20), bool)
    c = np.array([3.0, 3.0], np.float32)
    r = np.float32(0.5)
    tgt, boundary = _sub_target(c, np.array([5.0, 4.0], np.float32), grid, ORIGIN, r, P)
    np.testing.assert_allclose(tgt, [5.0, 4.0])
    assert not bool(boundary)
    goal = np.array([9.0, 9.0], np.float32)                 # 8.5 m away: outside
    tgt, boundary = _sub_target(c, goal, grid, ORIGIN, r, P)
    assert bool(boundary)
    np.testing.assert_allclose(tgt, c + 4.0 * (goal - c) / np.linalg.norm(goal - c), atol=1e-5)
    # the point toward the goal is blocked: the nearest free boundary sample, ccw on a tie
    blocked = grid.copy()
    blocked[12, 12] = True                                 # cell of (6, 6): on that point
    tgt2, _ = _sub_target(c, goal, blocked, ORIGIN, r, P)
    ang = math.atan2(*(np.asarray(tgt2) - c)[::-1]) - math.pi / 4
    assert abs(np.hypot(*(np.asarray(tgt2) - c)) - 4.0) < 1e-5
    k = round(math.degrees(ang) / 5)
    assert k == 2 and abs(math.degrees(ang) - 10.0) < 1e-3   # 0, +-5 deg blocked; +10 free
    assert not near_occupied_ref(tgt2, blocked, ORIGIN, 0.5, 0.3)
    # every boundary point blocked: fall back to the one toward the goal
    full = np.ones((20, 20), bool)
    tgt3, _ = _sub_target(c, goal, full, ORIGIN, r, P)
    np.testing.assert_allclose(tgt3, tgt, atol=1e-6)


def test_sub_target_matches_reference():
    rng = np.random.default_rng(5)
    n_checked = 0
    for _ in range(40):
        grid = rng.random((20, 20)) < 0.25
        c = rng.uniform(0, 9.5, 2).astype(np.float32)
        goal = rng.uniform(-2, 12, 2).astype(np.float32)
        params = P if rng.random() < 0.5 else P.replace(boundary_samples=37, rw=6)
        tgt, bnd = _sub_target(c, goal, grid, ORIGIN, np.float32(0.5), params)
        ref, rbnd = sub_target_ref(c, goal, grid, ORIGIN, 0.5, params)
        if abs(np.linalg.norm(goal - c) - params.rw * 0.5) < 1e-4:
            continue
        n_checked += 1
        assert bool(bnd) == rbnd
        np.testing.assert_allclose(np.asarray(tgt), ref, atol=2e-5)
    assert n_checked > 35


def test_update_window_rules():
    grid = np.zeros((20, 20), bool)
    r = np.float32(0.5)
    goal = np.array([9.0, 9.0], np.float32)
    c0 = np.array([2.0, 2.0], np.float32)
    t0 = np.asarray(_sub_target(c0, goal, grid, ORIGIN, r, P)[0])
    pose_in = np.array([2.5, 2.0, 0.0], np.float32)         # 0.5 m from the centre
    c, t, new = _window(c0, t0, pose_in, goal, grid, ORIGIN, r, False, P)
    assert not bool(new)
    np.testing.assert_array_equal(c, c0)
    np.testing.assert_array_equal(t, t0)
    # forced (episode start): a window at the robot
    c, t, new = _window(c0, t0, pose_in, goal, grid, ORIGIN, r, True, P)
    assert bool(new)
    np.testing.assert_allclose(c, pose_in[:2])
    # leaving the inner half (> 2 m from the centre)
    pose_out = np.array([4.1, 2.0, 0.0], np.float32)
    c, t, new = _window(c0, t0, pose_out, goal, grid, ORIGIN, r, False, P)
    assert bool(new) and np.allclose(c, pose_out[:2])
    np.testing.assert_allclose(np.hypot(*(np.asarray(t) - pose_out[:2])), 4.0, rtol=1e-5)
    # reaching the sub-target (within goal_tol) while still in the inner half
    near_t = np.array([3.0, 3.0], np.float32)
    pose_t = np.array([3.1, 3.1, 0.0], np.float32)
    c, t, new = _window(c0, near_t, pose_t, goal, grid, ORIGIN, r, False, P)
    assert bool(new) and np.allclose(c, pose_t[:2])
    # the sub-target has become blocked in the window map: re-chosen on the same window
    blocked = grid.copy()
    blocked[np.floor(t0[1] / 0.5 + 0.5).astype(int), np.floor(t0[0] / 0.5 + 0.5).astype(int)] = 1
    c, t, new = _window(c0, t0, pose_in, goal, blocked, ORIGIN, r, False, P)
    assert not bool(new)
    np.testing.assert_array_equal(c, c0)
    assert not np.allclose(t, t0)
    assert not near_occupied_ref(np.asarray(t), blocked, ORIGIN, 0.5, 0.3)
    np.testing.assert_allclose(np.hypot(*(np.asarray(t) - c0)), 4.0, rtol=1e-5)


def test_update_window_matches_reference():
    rng = np.random.default_rng(6)
    n_new = 0
    for _ in range(30):
        grid = rng.random((20, 20)) < 0.15
        c = rng.uniform(1, 9, 2).astype(np.float32)
        goal = rng.uniform(0, 9.5, 2).astype(np.float32)
        t = np.asarray(_sub_target(c, goal, grid, ORIGIN, np.float32(0.5), P)[0])
        pose = np.concatenate([c + rng.normal(0, 1.5, 2), [0.0]]).astype(np.float32)
        if abs(np.hypot(*(pose[:2] - c)) - 2.0) < 1e-3:
            continue
        grid2 = grid | (rng.random((20, 20)) < 0.05)       # newly seen obstacles
        force = bool(rng.random() < 0.1)
        got = _window(c, t, pose, goal, grid2, ORIGIN, np.float32(0.5), force, P)
        ref = update_window_ref(c, t, pose, goal, grid2, ORIGIN, 0.5, P, force=force)
        assert bool(got[2]) == ref[2]
        np.testing.assert_allclose(got[0], ref[0], atol=1e-6)
        np.testing.assert_allclose(got[1], ref[1], atol=2e-5)
        n_new += ref[2]
    assert 5 < n_new < 28


def test_no_retrace_across_parameter_values():
    rng = np.random.default_rng(7)
    world, occ, pose, ranges, label = _scan_case(rng)
    r = np.float32(world.resolution)

    @jax.jit
    @chex.assert_max_traces(n=1)
    def f(grid, params):
        g = update_perceived(grid, pose, ranges, label, world.origin, r, params)
        return update_window(pose[:2], pose[:2], pose, world.goal, g, world.origin, r, params)

    f(occ, P)
    f(occ, P.replace(robot_radius=0.25, margin=0.2, goal_tol=0.1, beam_step_deg=0.4))


@pytest.mark.parametrize("r,trials", [(0.15, 3), (0.05, 1)])
def test_update_perceived_and_sub_target_match_reference_on_fine_maps(r, trials):
    """The window map and the sub-target at the resolutions of real maps (the paper-scale
    worlds resampled; the sensor range stays 4 m, 27 or 80 cells), against the reference."""
    rng = np.random.default_rng(11)
    pr = P.for_resolution(r)
    for trial in range(trials):
        world, _, pose, ranges, label = _scan_case(rng)
        fine = resample_world(world, r)
        occ = np.asarray(fine.occupancy)
        ranges = np.asarray(scan(fine, pose, 0.5, P).ranges).copy()   # bound to r inside
        ranges[rng.random(ranges.shape) < 0.05] = np.nan
        before = rng.random(occ.shape) < 0.3
        rr = np.float32(fine.resolution)
        org = np.asarray(fine.origin, np.float32)
        got = np.asarray(_update(before, pose, ranges, label, org, rr, pr))
        sure, maybe = update_perceived_ref(before, pose, ranges, label, org, rr, pr, slack=1e-4)
        assert np.all(maybe <= got) and np.all(got <= sure), trial
        assert (before & ~got).any()
        # the sub-target of a window at the robot on that map (clearance R + margin, 6 cells
        # at 0.05 m: the row-distance clearance test)
        goal = pose[:2] + np.array([6.0, 1.0], np.float32)
        codes = neighbourhood_codes(jnp.asarray(got), pr.clear_cells)
        t, on = jax.jit(lambda c, g: sub_target(c, g, codes, org, rr, pr))(pose[:2], goal)
        t_ref, on_ref = sub_target_ref(pose[:2], goal, got, org, rr, pr)
        assert bool(on) == on_ref
        np.testing.assert_allclose(np.asarray(t), t_ref, atol=1e-4)
