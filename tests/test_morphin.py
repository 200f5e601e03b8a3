"""Morphin arcs and Eq. 16 (SPEC §7) against the NumPy reference, and their properties."""
import math

import chex
import jax
import jax.numpy as jnp
import numpy as np
import pytest

from atcm_jax import Params
from atcm_jax.morphin import (arc_samples, entries_grid, morphin, morphin_soft, segment_entries,
                              unit_arcs)
from atcm_jax.reference.decision import entries_grid_ref, morphin_ref, segment_entries_ref

# SPEC §7's literal geometry: the fan about the centre line to the obstacle
P = Params(arc_axis="obstacle")
PH = Params()                      # the default: the fan about the robot's heading
K = 6
R_CELL = 0.5
A, S = P.n_arcs, P.arc_samples


@jax.jit
def _morphin_batch(pose, obst, target, grid, origin, r, oc, orad, ovel, odyn, params):
    f = lambda *a: morphin(*a, params)                                       # noqa: E731
    return jax.vmap(f, in_axes=(0, 0, 0, 0, None, None, 0, 0, 0, 0))(
        pose, obst, target, grid, origin, r, oc, orad, ovel, odyn)


def _run(pose, obst, target, grid, origin=(0.0, 0.0), r=R_CELL, dyn=(), params=P):
    """morphin for one robot; dyn: list of (center, radius, velocity)."""
    oc = np.zeros((K, 2), np.float32)
    orad = np.full(K, 0.3, np.float32)
    ovel = np.zeros((K, 2), np.float32)
    odyn = np.zeros(K, bool)
    for k, (c, rad, v) in enumerate(dyn):
        oc[k], orad[k], ovel[k], odyn[k] = c, rad, v, True
    f32 = np.float32
    out = _morphin_batch(np.asarray([pose], f32), np.asarray([obst], f32),
                         np.asarray([target], f32), np.asarray(grid, bool)[None],
                         np.asarray(origin, f32), f32(r), oc[None], orad[None], ovel[None],
                         odyn[None], params)
    return jax.tree_util.tree_map(lambda a: np.asarray(a)[0], out)


# ------------------------------------------------------------------ arc geometry -----------
_arc_samples = jax.jit(arc_samples)
_unit_arcs = jax.jit(unit_arcs)


def _samples(pose, obst, r=R_CELL, params=P):
    phi0, sx, sy = _arc_samples(jnp.asarray(pose, jnp.float32),
                                jnp.asarray(obst, jnp.float32), r, params)
    return float(phi0), np.asarray(sx, float), np.asarray(sy, float)


def test_kappa_zero_arc_is_straight_along_the_centre_line():
    pose = (2.3, 3.1, 0.7)
    obst = (2.3 + 3 * math.cos(1.0), 3.1 + 3 * math.sin(1.0))
    phi0, sx, sy = _samples(pose, obst)
    assert phi0 == pytest.approx(1.0, abs=1e-6)
    j = P.n_arcs_half
    dx, dy = sx[:, j] - pose[0], sy[:, j] - pose[1]
    rho = P.rw * R_CELL
    np.testing.assert_allclose(np.hypot(dx, dy), rho * np.arange(1, S + 1) / S, atol=1e-5)
    np.testing.assert_allclose(np.arctan2(dy, dx), 1.0, atol=1e-6)


@pytest.mark.parametrize("factor", [0.5, 1.0, 2.0])
def test_arcs_leave_the_window_exactly_at_its_circle(factor):
    params = P.replace(kappa_max_factor=factor)
    pose = (1.0, -2.0, 0.0)
    phi0, sx, sy = _samples(pose, (3.0, -1.0), params=params)
    d = np.hypot(sx - pose[0], sy - pose[1])                        # [S, A]
    rho = P.rw * R_CELL
    np.testing.assert_allclose(d[-1], rho, rtol=1e-5)               # the last sample is on it
    assert np.all(np.diff(d, axis=0) > 0) and np.all(d <= rho * (1 + 1e-6))
    # symmetric about the centre line; curvature sign: positive turns left
    k, s_end, a, b, s, off = (np.asarray(v) for v in _unit_arcs(params))
    np.testing.assert_allclose(a, a[:, ::-1], atol=1e-6)
    np.testing.assert_allclose(b, -b[:, ::-1], atol=1e-6)
    assert np.all(b[:, -1] > 0) and np.all(b[:, 0] < 0)
    # closed-form arc length of the end: (2 / |kappa|) asin(|kappa| rho / 2)
    kap = factor / rho * np.arange(-10, 11) / 10
    with np.errstate(divide="ignore", invalid="ignore"):
        expect = np.where(kap == 0, rho, 2 / np.abs(kap) * np.arcsin(np.abs(kap) * rho / 2))
    np.testing.assert_allclose(s_end * rho, expect, rtol=1e-5)
    # samples lie on circles of radius 1/|kappa| through the robot, tangent to the line
    for j in (0, 3, 15, 20):
        if kap[j] == 0:
            continue
        cx = pose[0] - math.sin(phi0) / kap[j]
        cy = pose[1] + math.cos(phi0) / kap[j]
        np.testing.assert_allclose(np.hypot(sx[:, j] - cx, sy[:, j] - cy), 1 / abs(kap[j]),
                                   rtol=1e-5)


def test_too_curved_arcs_end_on_the_half_circle():
    params = P.replace(kappa_max_factor=3.0)
    pose = (0.0, 0.0, 0.0)
    _, sx, sy = _samples(pose, (1.0, 0.0), params=params)
    d = np.hypot(sx, sy)
    rho = P.rw * R_CELL
    kap = 3.0 / rho * np.arange(-10, 11) / 10
    over = np.abs(kap) * rho / 2 > 1
    assert over.any() and not over.all()
    np.testing.assert_allclose(d[-1, over], 2 / np.abs(kap[over]), rtol=1e-5)   # diameter
    np.testing.assert_allclose(d[-1, ~over], rho, rtol=1e-5)
    np.testing.assert_allclose(sx[-1, over], 0.0, atol=1e-5)        # half circle: back at x=0


# ------------------------------------------------------------------ Eq. 16 by hand ---------
def _free_grid(n=20):
    return np.zeros((n, n), bool)


_segment_entries = jax.jit(segment_entries)


def test_empty_grid_prefers_the_arc_toward_the_sub_target():
    grid = _free_grid()
    pose = (5.0, 5.0, 0.0)
    out = _run(pose, (7.0, 5.0), (9.0, 5.0), grid)
    assert not out.blocked and not out.arc_blocked.any()
    assert out.best == P.n_arcs_half                          # straight on, toward the goal
    assert out.entries.sum() == 0
    np.testing.assert_allclose(out.length, out.length[::-1], rtol=1e-6)
    assert out.length[P.n_arcs_half] == pytest.approx(P.rw)  # P of the straight arc: rw cells
    assert out.turning[P.n_arcs_half] == 0.0
    assert out.turning[0] == pytest.approx(math.pi)           # kappa_max: a half circle
    # the sub-target to the left makes a left arc the best (kappa > 0)
    out = _run(pose, (7.0, 5.0), (7.0, 8.0), grid)
    assert out.kappa[out.best] > 0 and out.steer_heading > 0


def test_all_arcs_blocked():
    grid = _free_grid()
    grid[6:15, 6] = grid[6:15, 14] = True
    grid[6, 6:15] = grid[14, 6:15] = True                     # a closed box around the robot
    out = _run((5.0, 5.0, 0.3), (6.0, 5.5), (9.0, 9.0), grid)
    assert out.arc_blocked.all() and out.blocked
    assert np.all(np.isinf(out.cost))
    assert out.steer_heading == pytest.approx(math.atan2(0.5, 1.0), abs=1e-5)
    assert out.steer_kappa == 0.0


def test_wall_on_the_right_leaves_only_sharp_left_arcs():
    grid = _free_grid()
    grid[0:11, 8] = True                      # wall at x = 4 m, up to y = 5.25 m
    out = _run((2.0, 5.0, 0.0), (5.0, 5.0), (8.0, 6.0), grid)
    m = P.n_arcs_half
    assert out.arc_blocked[:m + 1].all()      # straight and right arcs hit the wall
    assert not out.blocked and out.best > m and out.kappa[out.best] > 0
    assert not out.arc_blocked[-1]


def test_arc_check_fraction():
    grid = _free_grid()
    grid[8:12, 16] = True                     # a wall 2.75 m ahead: beyond half the 4 m arc
    m = P.n_arcs_half
    out = _run((5.0, 5.0, 0.0), (7.0, 5.0), (9.0, 5.0), grid)
    assert out.arc_blocked[m]
    half = _run((5.0, 5.0, 0.0), (7.0, 5.0), (9.0, 5.0), grid,
                params=P.replace(arc_check_frac=0.5))
    assert not half.arc_blocked[m]
    assert half.entries[m] == out.entries[m] and half.length[m] == out.length[m]


def test_arc_check_horizon():
    grid = _free_grid()
    grid[8:12, 16] = True                     # a wall 2.75 m ahead
    m = P.n_arcs_half
    out = _run((5.0, 5.0, 0.0), (7.0, 5.0), (9.0, 5.0), grid)
    assert out.arc_blocked[m]
    near = _run((5.0, 5.0, 0.0), (7.0, 5.0), (9.0, 5.0), grid, params=P.replace(arc_check_m=2.0))
    assert not near.arc_blocked[m]
    assert near.entries[m] == out.entries[m] and near.length[m] == out.length[m]
    far = _run((5.0, 5.0, 0.0), (7.0, 5.0), (9.0, 5.0), grid, params=P.replace(arc_check_m=3.0))
    assert far.arc_blocked[m]
    # a dynamic obstacle 3 m ahead: beyond the horizon it blocks only with horizon_static_only
    free = _free_grid()
    mover = [((8.0, 5.0), 0.3, (0.0, 0.0))]
    h = P.replace(arc_check_m=2.0)
    assert not _run((5.0, 5.0, 0.0), (7.0, 5.0), (9.5, 5.0), free, dyn=mover,
                    params=h).arc_blocked[m]
    assert _run((5.0, 5.0, 0.0), (7.0, 5.0), (9.5, 5.0), free, dyn=mover,
                params=h.replace(horizon_static_only=True)).arc_blocked[m]
    # ... while a wall beyond the horizon still does not
    assert not _run((5.0, 5.0, 0.0), (7.0, 5.0), (9.0, 5.0), grid,
                    params=h.replace(horizon_static_only=True)).arc_blocked[m]


def test_outside_the_map_is_occupied():
    grid = _free_grid()
    out = _run((2.5, 5.0, math.pi), (1.5, 5.0), (5.0, 5.0), grid)   # facing the west border
    m = P.n_arcs_half
    assert out.arc_blocked[m - 3:m + 4].all()
    assert not out.arc_blocked[0] and not out.arc_blocked[-1]


def test_dynamic_obstacle_blocks_the_arc_it_will_be_on():
    grid = _free_grid()
    pose, obst, target = (3.0, 5.0, 0.0), (5.0, 5.0), (7.0, 5.0)
    m = P.n_arcs_half
    # reaches (5, 5) after 4 s, when the robot (0.5 m/s) gets there along the straight arc
    coming = [((5.0, 7.0), 0.3, (0.0, -0.5))]
    out = _run(pose, obst, target, grid, dyn=coming)
    assert out.arc_blocked[m] and not out.blocked and out.best != m
    leaving = [((5.0, 7.0), 0.3, (0.0, 0.5))]
    assert not _run(pose, obst, target, grid, dyn=leaving).arc_blocked.any()
    # the same obstacle not flagged dynamic is not checked (static ones are in the grid)
    out = _run(pose, obst, target, grid, dyn=[])
    assert not out.arc_blocked.any()


def test_w_counts_entries_into_obstacles_on_the_line_of_sight():
    grid = _free_grid()
    grid[10, 12:14] = True             # two cells: one entry
    grid[10, 16] = True                # a separate cell: another entry
    end = np.array([4.0, 5.0])
    for target, want in (((9.5, 5.0), 2), ((6.5, 5.0), 1), ((5.5, 5.0), 0),
                         ((9.5, 9.0), 0)):
        got = _segment_entries(jnp.float32(end[0]), jnp.float32(end[1]),
                               jnp.asarray(target, jnp.float32), grid, jnp.zeros(2), 0.5)
        assert int(got) == want, target
    # leaving the map enters the outside (occupied) once
    got = _segment_entries(jnp.float32(9.0), jnp.float32(1.0), jnp.asarray([11.0, 1.0]),
                           _free_grid(), jnp.zeros(2), 0.5)
    assert int(got) == 1


# ------------------------------------------------------------------ soft-min ---------------
@jax.jit
def _soft(params, pose=(2.0, 5.0, 0.0), obst=(5.0, 5.0), target=(8.0, 6.0)):
    grid = _free_grid()
    grid[0:11, 8] = True
    oc = jnp.zeros((K, 2))
    return morphin_soft(jnp.asarray(pose), jnp.asarray(obst), jnp.asarray(target), grid,
                        jnp.zeros(2), 0.5, oc, jnp.full(K, 0.3), oc, jnp.zeros(K, bool),
                        params)


def test_soft_min_tends_to_the_hard_arg_min():
    hard = _run((2.0, 5.0, 0.0), (5.0, 5.0), (8.0, 6.0),
                np.pad(np.ones((11, 1), bool), ((0, 9), (8, 11))))
    finite = np.sort(hard.cost[np.isfinite(hard.cost)])
    assert finite[1] - finite[0] > 0.05                      # a clear winner
    w, heading, kappa, soft_cost = _soft(P.replace(tau=1e-3))
    assert int(jnp.argmax(w)) == hard.best and float(w[hard.best]) > 0.999
    assert float(heading) == pytest.approx(hard.steer_heading, abs=1e-4)
    assert float(kappa) == pytest.approx(hard.steer_kappa, rel=1e-3)
    assert float(soft_cost) == pytest.approx(finite[0], abs=1e-3)
    # warmer: the weights spread, the soft cost drops below the minimum by at most tau log A
    w2, _, _, sc2 = _soft(P.replace(tau=1.0))
    assert float(w2.max()) < float(w.max())
    assert finite[0] - math.log(A) - 1e-4 <= float(sc2) <= finite[0]
    # blocked arcs carry the finite penalty, hence (almost) no weight
    assert float(w2[:P.n_arcs_half + 1].sum()) < 1e-6


def test_soft_min_gradients_in_the_weights():
    def f(eps):
        p = P.replace(eps1=eps[0], eps2=eps[1], eps3=eps[2], eps4=eps[3], tau=0.5)
        w, heading, kappa, cost = _soft(p)
        return jnp.stack([cost, heading]), w

    eps = jnp.asarray([1.0, 1.0, 1.3, 0.6])
    jac, w = jax.jacrev(f, has_aux=True)(eps)             # one trace for both gradients
    g, gh = np.asarray(jac[0]), np.asarray(jac[1])
    assert np.all(np.isfinite(g)) and np.all(np.isfinite(gh))
    # envelope theorem: d softmin / d eps_i = sum_j w_j term_ij (blocked arcs: constant)
    hard = _run((2.0, 5.0, 0.0), (5.0, 5.0), (8.0, 6.0),
                np.pad(np.ones((11, 1), bool), ((0, 9), (8, 11))))
    ok = ~hard.arc_blocked
    terms = np.stack([hard.length, hard.turning, hard.dist, hard.entries.astype(float)])
    np.testing.assert_allclose(g, (terms[:, ok] * np.asarray(w)[ok]).sum(1), rtol=1e-4,
                               atol=1e-5)
    assert np.all(g[:3] > 0)                  # (W is 0 on every free arc here)
    assert np.any(gh != 0)                    # the steering target moves with the weights


# ------------------------------------------------------------------ against the reference --
def _random_cases(rng, n, shape=(30, 30)):
    h, w = shape
    grids, poses, obst, targets, oc, orad, ovel, odyn = ([] for _ in range(8))
    origin = np.array([-1.3, 0.7], np.float32)
    while len(grids) < n:
        g = rng.random(shape) < rng.uniform(0.005, 0.04)
        for _ in range(rng.integers(0, 4)):
            x0, y0 = rng.integers(0, w - 2), rng.integers(0, h - 2)
            g[y0:y0 + rng.integers(1, 5), x0:x0 + rng.integers(1, 4)] = True
        free = np.argwhere(~g[8:h - 8, 8:w - 8]) + 8          # away from the border
        iy, ix = free[rng.integers(len(free))]
        p = origin + R_CELL * np.array([ix, iy]) + rng.uniform(-0.2, 0.2, 2)
        th = rng.uniform(-np.pi, np.pi)
        a = rng.uniform(-np.pi, np.pi)
        o = p + rng.uniform(0.8, 3.0) * np.array([np.cos(a), np.sin(a)])
        b = a + rng.normal(0, 1.0)
        tgt = p + rng.uniform(1.0, 5.0) * np.array([np.cos(b), np.sin(b)])
        c = p + rng.uniform(-4, 4, (K, 2))
        grids.append(g)
        poses.append([p[0], p[1], th])
        obst.append(o)
        targets.append(tgt)
        oc.append(c)
        orad.append(rng.uniform(0.25, 0.5, K))
        ovel.append(rng.uniform(-0.8, 0.8, (K, 2)))
        odyn.append(rng.random(K) < 0.6)
    f = np.float32
    return (np.array(poses, f), np.array(obst, f), np.array(targets, f), np.array(grids),
            origin, f(R_CELL), np.array(oc, f), np.array(orad, f), np.array(ovel, f),
            np.array(odyn))


def _arc_margins(out_i, case, params):
    """Per arc: True if every discrete decision is away from its boundary by > 1e-4, so that
    float32 and float64 must agree (samples are compared separately)."""
    pose, obst, target, grid, origin, r, oc, orad, ovel, odyn = case
    sx, sy = out_i.samples[..., 0].astype(float), out_i.samples[..., 1].astype(float)
    u = (sx - origin[0]) / r + 0.5
    v = (sy - origin[1]) / r + 0.5
    ok = np.ones(A, bool)
    for q in (u, v):                                           # Eq. 2 cells of the samples
        ok &= (np.abs(q - np.round(q)) > 1e-4).all(0)
    c = (params.robot_radius + params.margin) / r              # clearance test
    h, w = grid.shape
    occ = np.argwhere(grid)
    ex = np.maximum(np.maximum(occ[:, 1][:, None, None] - u, 0), u - occ[:, 1][:, None, None] - 1)
    ey = np.maximum(np.maximum(occ[:, 0][:, None, None] - v, 0), v - occ[:, 0][:, None, None] - 1)
    d = np.sqrt(ex ** 2 + ey ** 2) if len(occ) else np.full((1,) + u.shape, np.inf)
    d = np.minimum(d.min(0), np.minimum(np.minimum(u, v), np.minimum(w - u, h - v)))
    ok &= (np.abs(d - c) > 1e-4).all(0)
    s_i = np.asarray(_unit_arcs(params)[4]) * params.rw * r / params.v_max
    for k in np.nonzero(odyn)[0]:
        rs = params.robot_radius + orad[k] + params.margin
        dd = np.hypot(sx - (oc[k, 0] + ovel[k, 0] * s_i), sy - (oc[k, 1] + ovel[k, 1] * s_i))
        ok &= (np.abs(dd - rs) > 1e-4).all(0)
    # W: the segment end -> target must not pass within 1e-4 of a grid corner, nor start or
    # end within 1e-4 of a grid line
    ue, ve = u[-1], v[-1]
    ut, vt = (target[0] - origin[0]) / r + 0.5, (target[1] - origin[1]) / r + 0.5
    for j in range(A):
        for q0 in (ue[j], ve[j], ut, vt):
            ok[j] &= abs(q0 - round(q0)) > 1e-4
        du, dv = ut - ue[j], vt - ve[j]
        lo, hi = math.floor(min(ue[j], ut)), math.ceil(max(ue[j], ut))
        for a in range(lo, hi + 1):
            if du != 0:
                tt = (a - ue[j]) / du
                if 0 < tt < 1:
                    vv = ve[j] + tt * dv
                    ok[j] &= abs(vv - round(vv)) > 1e-4
    return ok


@pytest.mark.parametrize("seed", [0, 1, 2])
def test_morphin_matches_reference_on_random_cases(seed):
    rng = np.random.default_rng(seed)
    n = 16
    # max_dynamic = 4 < K: only the 4 nearest dynamic obstacles are checked
    params = P.replace(max_dynamic=4)
    if seed == 1:                           # numeric fields only: the same compiled function
        params = params.replace(eps1=0.7, eps3=2.0, eps4=1.5, margin=0.05,
                                kappa_max_factor=1.5, v_max=0.8, arc_check_frac=0.6)
    if seed == 2:                           # arcs of omega_max / v_max and a 1.3 m horizon
        params = params.replace(kappa_max_factor=12.566, arc_check_m=1.3, arc_check_frac=0.8,
                                horizon_static_only=True)
    case = _random_cases(rng, n)
    out = jax.tree_util.tree_map(np.asarray, _morphin_batch(*case, params))
    n_finite = n_blocked_arcs = n_best = 0
    for i in range(n):
        ci = tuple(c if j in (4, 5) else c[i] for j, c in enumerate(case))
        pose, obst, target, grid, origin, r, oc, orad, ovel, odyn = ci
        ref = morphin_ref(pose, obst, target, grid, origin, r, oc, orad, ovel, odyn, params)
        oi = jax.tree_util.tree_map(lambda a: a[i], out)
        np.testing.assert_allclose(oi.samples.transpose(1, 0, 2), np.array(ref["samples"]),
                                   atol=2e-5)
        np.testing.assert_allclose(oi.kappa, ref["kappa"], rtol=1e-5, atol=1e-7)
        np.testing.assert_allclose(oi.length, ref["length"], rtol=1e-5)
        np.testing.assert_allclose(oi.turning, ref["turning"], rtol=1e-5, atol=1e-6)
        d = np.angle(np.exp(1j * (oi.heading - np.array(ref["heading"]))))
        np.testing.assert_allclose(d, 0.0, atol=1e-5)
        ok = _arc_margins(oi, ci, params)
        np.testing.assert_array_equal(oi.arc_blocked[ok], np.array(ref["arc_blocked"])[ok])
        np.testing.assert_array_equal(oi.entries[ok], np.array(ref["entries"])[ok])
        np.testing.assert_allclose(oi.dist[ok], np.array(ref["dist"])[ok], rtol=1e-5)
        np.testing.assert_allclose(oi.cost[ok], np.array(ref["cost"])[ok], rtol=1e-5)
        n_finite += int(np.isfinite(oi.cost[ok]).sum())
        n_blocked_arcs += int(oi.arc_blocked[ok].sum())
        if ok.all():
            assert bool(oi.blocked) == ref["blocked"]
            finite = np.sort(np.array(ref["cost"])[np.isfinite(ref["cost"])])
            if finite.size == 0 or finite.size == 1 or finite[1] - finite[0] > 1e-3:
                n_best += 1
                assert oi.best == ref["best"] or ref["blocked"]
                dh = np.angle(np.exp(1j * (oi.steer_heading - ref["steer_heading"])))
                assert abs(dh) < 1e-5
    assert n_finite > 50 and n_blocked_arcs > 50 and n_best > n // 2


def test_segment_entries_match_reference():
    rng = np.random.default_rng(5)
    grid = rng.random((20, 20)) < 0.3
    n = 300
    x0 = rng.uniform(-1.0, 10.5, n).astype(np.float32)
    y0 = rng.uniform(-1.0, 10.5, n).astype(np.float32)
    end = np.array([4.3, 6.1], np.float32)
    got = np.asarray(_segment_entries(x0, y0, end, grid, np.zeros(2, np.float32), 0.5))
    checked = 0
    for i in range(n):
        u0, v0 = x0[i] / 0.5 + 0.5, y0[i] / 0.5 + 0.5
        u1, v1 = end[0] / 0.5 + 0.5, end[1] / 0.5 + 0.5
        # skip segments within 1e-4 cells of a grid corner (the conventions differ there)
        ts = np.linspace(0, 1, 20001)
        uu, vv = u0 + ts * (u1 - u0), v0 + ts * (v1 - v0)
        if np.min(np.hypot(uu - np.round(uu), vv - np.round(vv))) < 1e-3:
            continue
        checked += 1
        assert got[i] == segment_entries_ref((float(x0[i]), float(y0[i])),
                                             (float(end[0]), float(end[1])), grid, (0, 0), 0.5)
    assert checked > 250 and got.max() >= 3


def test_segment_entries_line_window_on_a_larger_map():
    # only max_lines lines from the segment's lower end are tested: exact for segments that
    # span fewer lines (the rolling window guarantees it for the arcs)
    rng = np.random.default_rng(6)
    grid = rng.random((40, 50)) < 0.3
    n = 200
    x0, y0 = rng.uniform(0, 24, (2, n)).astype(np.float32)
    ang = rng.uniform(-np.pi, np.pi, n)
    ln = rng.uniform(0, 10, n)
    ends = np.stack([x0 + ln * np.cos(ang), y0 + ln * np.sin(ang)], -1).astype(np.float32)
    f = jax.jit(jax.vmap(lambda a, b, e, m: segment_entries(a, b, e, grid, jnp.zeros(2), 0.5,
                                                            max_lines=m),
                         in_axes=(0, 0, 0, None)), static_argnums=3)
    full = np.asarray(f(x0, y0, ends, None))
    np.testing.assert_array_equal(np.asarray(f(x0, y0, ends, 23)), full)
    assert full.max() >= 3
    short = np.asarray(f(x0, y0, ends, 4))      # too few lines: entries are missed
    assert np.all(short <= full) and np.any(short < full)


@pytest.mark.parametrize("r,k", [(0.05, 10), (0.15, 3)])
def test_w_on_blocks_of_the_reference_grid_matches_the_reference(r, k):
    # entries_grid = 'reference': W counted on k x k blocks of a fine map, as the reference
    # pools and counts them (random fine grids whose sides are not multiples of k)
    rng = np.random.default_rng(int(r * 100))
    p = Params(entries_grid="reference").for_resolution(r)
    assert p.entries_pool == k and Params(entries_grid="map").for_resolution(r).entries_pool == 1
    assert Params().for_resolution(0.5).entries_pool == 1       # the paper's grid: unchanged
    h, w = 7 * k + 3, 7 * k - 1
    origin = np.array([-0.7, 1.1], np.float32)
    f32 = np.float32
    grid = rng.random((h, w)) < 0.3 / k ** 2       # about 3 blocks in 10 occupied
    pooled = jax.jit(lambda g: entries_grid(g, jnp.asarray(origin), f32(r), k))(grid)
    ref = entries_grid_ref(grid, origin, f32(r), k)
    np.testing.assert_array_equal(np.asarray(pooled[0]), ref[0])
    np.testing.assert_allclose(np.asarray(pooled[1]), ref[1], rtol=0, atol=1e-6)
    assert float(pooled[2]) == pytest.approx(ref[2], rel=1e-7) and ref[0].any()
    n = 200
    x0 = rng.uniform(origin[0], origin[0] + w * r, n).astype(f32)
    y0 = rng.uniform(origin[1], origin[1] + h * r, n).astype(f32)
    jc, ic = np.argwhere(~ref[0])[len(np.argwhere(~ref[0])) // 2]     # in a free block
    end = (np.asarray(ref[1]) + ref[2] * np.array([ic + 0.3, jc + 0.6])).astype(f32)
    got = np.asarray(jax.jit(segment_entries)(x0, y0, end, *pooled))
    for i in range(n):
        assert got[i] == segment_entries_ref((float(x0[i]), float(y0[i])),
                                             (float(end[0]), float(end[1])), *ref)
    assert got.max() >= 2


def test_w_on_the_reference_grid_does_not_depend_on_where_marks_fall_in_its_cells():
    # a 0.5 m grid drawn at 0.05 m as a perceived map draws it, a few marked cells in each
    # occupied 0.5 m cell: W on blocks of the reference grid counts the 0.5 m grid's entries
    # arc by arc, where on the fine cells a segment steps in and out between the marks
    rng = np.random.default_rng(11)
    case = _random_cases(rng, 8)
    pose, obst, target, grids, origin, r, oc, orad, ovel, odyn = case
    fine = np.repeat(np.repeat(grids, 10, 1), 10, 2) & (rng.random((8, 300, 300)) < 0.2)
    b, jc, ic = np.nonzero(grids)                 # one mark at least in each occupied cell
    fine[b, 10 * jc + rng.integers(0, 10, len(b)), 10 * ic + rng.integers(0, 10, len(b))] = True
    f_origin = (origin - 0.25 + 0.025).astype(np.float32)      # the same cell faces
    coarse = np.asarray(_morphin_batch(*case, PH).entries)
    w = {g: np.asarray(_morphin_batch(pose, obst, target, fine, f_origin, np.float32(0.05), oc,
                                      orad, ovel, odyn,
                                      PH.replace(entries_grid=g).for_resolution(0.05)).entries)
         for g in ("map", "reference")}
    assert (w["reference"] == coarse).mean() > 0.97 and coarse.max() >= 1
    assert (w["map"] != coarse).mean() > 0.1


def test_no_retrace_across_parameter_values():
    case = _random_cases(np.random.default_rng(9), 1)

    @jax.jit
    @chex.assert_max_traces(n=1)
    def f(c, params):
        return morphin(*(x if j in (4, 5) else x[0] for j, x in enumerate(c)), params).best

    f(case, P)
    f(case, P.replace(eps1=2.0, tau=0.3, kappa_max_factor=1.0, margin=0.2, v_max=0.3))
    f(case, P.replace(robot_radius=0.25, horizon=2.0))


def test_heading_axis_fans_about_the_robot_heading_and_reports_free_prefixes():
    """arc_axis='heading' (the default): the same arcs, rotated onto the robot's heading; a wall
    ahead blocks the straight arcs first, so the arc that stays free longest is a curved one."""
    pose = (2.0, 2.0, 0.3)
    obst = (4.0, 5.0)                       # off the heading: ignored by the heading fan
    phi0, sx, sy = arc_samples(jnp.asarray(pose, jnp.float32), jnp.asarray(obst, jnp.float32),
                               0.5, PH)
    assert float(phi0) == pytest.approx(0.3, abs=1e-6)
    m = PH.n_arcs_half
    np.testing.assert_allclose(np.arctan2(np.asarray(sy[:, m]) - 2.0, np.asarray(sx[:, m]) - 2.0),
                               0.3, atol=1e-5)
    grid = np.zeros((20, 20), bool)
    grid[2:7, 7] = True                     # a wall 1.5 m ahead of the robot at (1, 2) facing +x
    res = morphin(jnp.asarray([1.0, 2.0, 0.0]), jnp.asarray([3.5, 2.0]), jnp.asarray([8.0, 2.0]),
                  jnp.asarray(grid), jnp.zeros(2), 0.5, jnp.zeros((4, 2)), jnp.zeros(4),
                  jnp.zeros((4, 2)), jnp.zeros(4, bool), PH)
    free = np.asarray(res.free)
    assert free[m] < free.max()             # the straight arc meets the wall first
    ref = morphin_ref((1.0, 2.0, 0.0), (3.5, 2.0), (8.0, 2.0), grid, (0.0, 0.0), 0.5,
                      np.zeros((4, 2)), np.zeros(4), np.zeros((4, 2)), np.zeros(4, bool), PH)
    assert free.tolist() == ref["free"] and float(res.turn_sign) == ref["turn_sign"]
    assert float(res.turn_sign) == (-1.0 if np.asarray(res.kappa)[np.argmax(free)] < 0 else 1.0)
