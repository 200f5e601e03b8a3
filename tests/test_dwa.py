"""DWA (`atcm_jax.planners.dwa`) against its NumPy reference (`atcm_jax.reference.dwa`), stage
by stage on random grids, and in the closed loop."""
import math

import jax
import jax.numpy as jnp
import numpy as np
import pytest

from atcm_jax import Params
from atcm_jax.planners import dwa as D
from atcm_jax.reference import dwa as ref
from atcm_jax.window import neighbourhood_codes

P = Params()
PP = D.DWAParams(vx_samples=4, vth_samples=7, sim_points=9)


def _grid(rng, shape=(12, 12), p=0.15):
    g = rng.random(shape) < p
    g[5:7, 5:7] = False
    return g


@pytest.mark.parametrize("r, cells, fill, n", [(0.5, 2, 0.15, 12), (0.15, 5, 0.01, 30)])
def test_point_costs_match_reference(r, cells, fill, n):
    rng = np.random.default_rng(0)
    pp = PP.replace(inflation_cells=cells)
    origin = np.array([-1.0, 0.5])
    for _ in range(4):
        g = _grid(rng, (n, n), fill)
        pts = origin + rng.uniform(-0.5, n + 0.5, (64, 2)) * r
        got = np.asarray(jax.jit(lambda q: D.point_costs(q, jnp.asarray(g), jnp.asarray(origin),
                                                         r, pp, P))(jnp.asarray(pts)))
        want = [ref.point_cost_ref(x, y, g, origin, r, pp, P) for x, y in pts]
        np.testing.assert_allclose(got, want, rtol=1e-4, atol=1e-3)
        assert (got == D.LETHAL).any() and (got == 0).any() and \
            ((got > 0) & (got < D.INSCRIBED)).any()


def test_inflation_levels():
    """254 on a marked cell, 253 within R of one, the exponential decay up to the inflation
    radius, 0 beyond (here on a 0.1 m grid, one mark in the middle)."""
    g = np.zeros((40, 40), bool)
    g[12, 12] = True
    c = np.asarray(D.inflation_costs(jnp.asarray(g), jnp.zeros(2), 0.1,
                                     PP.replace(inflation_cells=7), P))
    assert c[12, 12] == D.LETHAL
    assert c[12, 13] == D.INSCRIBED and c[12, 14] == D.INSCRIBED  # 0.05, 0.15 m <= R
    d = 0.25                                                       # cell (12, 15): 0.25 m
    assert math.isclose(c[12, 15], 252 * math.exp(-10 * (d - 0.2)), rel_tol=1e-5)
    assert c[12, 18] > 0 and c[12, 19] == 0.0                      # 0.55 m, 0.65 m


def test_wavefront_matches_dijkstra():
    rng = np.random.default_rng(1)
    wf = jax.jit(D.wavefront)
    for _ in range(6):
        g = _grid(rng, (14, 11), 0.2)
        cost = np.asarray(D.inflation_costs(jnp.asarray(g), jnp.zeros(2), 0.5, PP, P))
        goal = (int(rng.integers(0, 11)), int(rng.integers(0, 14)))
        got = np.asarray(wf(jnp.asarray(cost), jnp.asarray(goal)))
        want = ref.wavefront_ref(cost, goal)
        assert np.array_equal(np.isinf(got), np.isinf(want))
        fin = np.isfinite(want)
        np.testing.assert_allclose(got[fin], want[fin], rtol=1e-5)


def test_global_path_descends_to_the_goal_as_the_reference():
    rng = np.random.default_rng(2)
    found = 0
    for _ in range(8):
        g = _grid(rng, (12, 12), 0.15)
        cost = D.inflation_costs(jnp.asarray(g), jnp.zeros(2), 0.5, PP, P)
        goal = jnp.asarray([5.5 * 0.5 + 0.0, 5.5 * 0.5])
        start = jnp.asarray(rng.uniform(0, 5.5, 2), jnp.float32)
        nav, path, n = D.global_plan(cost, start, goal, jnp.zeros(2), 0.5, PP)
        sc = tuple(int(v) for v in np.floor(np.asarray(start) / 0.5 + 0.5))
        if not np.isfinite(np.asarray(nav)[sc[1], sc[0]]):
            assert int(n) == 1 and np.allclose(np.asarray(path), np.asarray(goal))
            continue
        found += 1
        cells = ref.path_ref(np.asarray(nav), np.asarray(cost), sc, np.asarray(path).shape[0])
        want = np.asarray(cells, float) * 0.5
        np.testing.assert_allclose(np.asarray(path), want, atol=1e-5)
        gc = tuple(int(v) for v in np.floor(np.asarray(goal) / 0.5 + 0.5))
        assert cells[int(n) - 1] == gc                       # it gets to the goal's cell
        vals = [np.asarray(nav)[y, x] for x, y in cells[:int(n)]]
        assert all(b < a for a, b in zip(vals, vals[1:]))    # strictly downhill
    assert found >= 3


def test_samples_and_trajectories_match_reference():
    for v, w in ((0.0, 0.0), (0.3, -1.0), (0.5, 1.5)):
        vx, vth = D.samples(jnp.asarray([v, w]), PP, P)
        want = ref.samples_ref(v, w, PP, P)
        np.testing.assert_allclose(np.c_[vx, vth], want, atol=1e-6)
        pose = jnp.asarray([1.0, 2.0, 0.3])
        pts, th = D.trajectories(pose, vx, vth, PP)
        for j, (a, b) in enumerate(want):
            rp, rth = ref.trajectory_ref(np.asarray(pose), a, b, PP)
            np.testing.assert_allclose(np.asarray(pts[j]), rp, atol=1e-5)
            assert math.isclose(float(th[j]), rth, abs_tol=1e-5)


def test_scores_match_reference():
    rng = np.random.default_rng(3)
    origin = jnp.zeros(2)
    score = jax.jit(lambda *a: D.score(*a, origin, 0.5, PP, P))
    n_inf = n_fin = 0
    for k in range(6):
        g = _grid(rng, (12, 12), 0.12)
        cost = D.inflation_costs(jnp.asarray(g), origin, 0.5, PP, P)
        goal = jnp.asarray(rng.uniform(0.5, 5.5, 2), jnp.float32)
        pose = jnp.asarray([*rng.uniform(1.0, 5.0, 2), rng.uniform(-3, 3)], jnp.float32)
        if k == 0:
            goal = pose[:2] + 0.2                       # within forward_point_distance
        nav, path, n = D.global_plan(cost, pose[:2], goal, origin, 0.5, PP)
        vx, vth = D.samples(jnp.asarray(rng.uniform([0, -1], [0.5, 1])), PP, P)
        osc = float(rng.choice([-1.0, 0.0, 1.0]))
        codes = neighbourhood_codes(jnp.asarray(g), P.clear_cells)
        got = np.asarray(score(pose, vx, vth, codes, cost, nav, path, n, goal,
                               jnp.asarray(osc)))
        used = [tuple(p) for p in np.asarray(path)[:int(n)]]
        want = np.array([ref.score_ref(np.asarray(pose, float), float(a), float(b), g,
                                       np.asarray(nav), used, np.asarray(goal, float), osc,
                                       np.zeros(2), 0.5, PP, P)
                         for a, b in zip(np.asarray(vx), np.asarray(vth))])
        assert np.array_equal(np.isinf(got), np.isinf(want))
        fin = np.isfinite(want)
        np.testing.assert_allclose(got[fin], want[fin], rtol=1e-4, atol=1e-3)
        n_inf += int((~fin).sum())
        n_fin += int(fin.sum())
    assert n_inf > 0 and n_fin > 0


def test_dwa_params_validation_and_pytree():
    with pytest.raises(ValueError, match="DWAParams.vx_samples"):
        D.DWAParams(vx_samples=0)
    with pytest.raises(ValueError, match="DWAParams.occdist_scale"):
        D.DWAParams(occdist_scale=-1.0)
    with pytest.raises(ValueError, match="DWAParams.inflation_cells"):
        D.DWAParams(inflation_cells=0)
    # the obstacle search covers the inflation radius at any resolution
    assert D.DWAParams().search_cells(0.5) == 2 and D.DWAParams().search_cells(0.05) == 12
    with pytest.raises(ValueError, match="unknown field"):
        D.DWAParams().replace(speed=1.0)
    leaves, tree = jax.tree_util.tree_flatten(D.DWAParams())
    assert len(leaves) == 12 and jax.tree_util.tree_unflatten(tree, leaves) == D.DWAParams()


def test_oscillation_flags_match_reference():
    """OscillationCostFunction's rotation flags along random command sequences: a slow turn
    against the last slow turn's direction locks that direction until the robot has moved or
    turned far enough; JAX and the reference agree step by step."""
    rng = np.random.default_rng(4)
    pp = D.DWAParams()
    upd = jax.jit(lambda *a: D.oscillation_update(*a, pp))
    n_locked = n_reset = 0
    for _ in range(6):
        js = (jnp.zeros(()), jnp.zeros(()), jnp.zeros(3))
        rs = (0.0, 0.0, (0.0, 0.0, 0.0))
        pose = np.zeros(3)
        for _ in range(40):
            v = float(rng.choice([0.0, 0.05, 0.3]))
            w = float(rng.choice([-1.0, -0.5, 0.0, 0.5, 1.0]))
            valid = bool(rng.random() < 0.9)
            js = upd(*js, jnp.asarray(pose, jnp.float32), jnp.asarray(v), jnp.asarray(w),
                     jnp.asarray(valid))
            before = rs[0]
            rs = ref.oscillation_update_ref(*rs, pose, v, w, valid, pp)
            assert float(js[0]) == rs[0] and float(js[1]) == rs[1]
            np.testing.assert_allclose(np.asarray(js[2]), rs[2], atol=1e-6)
            n_locked += rs[0] != 0
            n_reset += before != 0 and rs[0] == 0
            # the move of the step: small steps and turns, so that flags live a while
            pose = pose + np.array([*rng.normal(0, 0.02, 2), rng.normal(0, 0.1)])
    assert n_locked > 0 and n_reset > 0


def test_no_sample_slower_than_both_minimum_speeds():
    """ROS's generator: standing still (and creeping while turning slowly) is never a
    candidate, in an empty map from rest."""
    g = np.zeros((12, 12), bool)
    origin = jnp.zeros(2)
    pose = jnp.asarray([3.0, 3.0, 0.0])
    goal = jnp.asarray([4.0, 3.0])
    cost = D.inflation_costs(jnp.asarray(g), origin, 0.5, PP, P)
    nav, path, n = D.global_plan(cost, pose[:2], goal, origin, 0.5, PP)
    vx, vth = D.samples(jnp.zeros(2), PP, P)
    codes = neighbourhood_codes(jnp.asarray(g), P.clear_cells)
    total = np.asarray(D.score(pose, vx, vth, codes, cost, nav, path, n, goal,
                               jnp.asarray(0.0), origin, 0.5, PP, P))
    slow = (np.abs(np.asarray(vx)) < PP.min_vel_trans) & (np.abs(np.asarray(vth))
                                                          < PP.min_vel_theta)
    assert slow.any() and np.isinf(total[slow]).all() and np.isfinite(total[~slow]).all()


@pytest.mark.parametrize("r, cells, fill, shape", [(0.5, 2, 0.15, (9, 13)),
                                                   (0.15, 5, 0.04, (24, 30))])
def test_inflation_layer_matches_reference(r, cells, fill, shape):
    """The separable inflation layer equals the reference's cell-by-cell window search."""
    rng = np.random.default_rng(5)
    pp = PP.replace(inflation_cells=cells)
    origin = np.array([0.3, -0.2])
    f = jax.jit(lambda g: D.inflation_costs(g, jnp.asarray(origin), r, pp, P))
    for _ in range(3):
        g = _grid(rng, shape, fill)
        got = np.asarray(f(jnp.asarray(g)))
        want = ref.inflation_costs_ref(g, origin, r, pp, P)
        np.testing.assert_allclose(got, want, rtol=1e-4, atol=1e-3)
        assert (got == D.LETHAL).any() and (got == 0).any() and ((got > 0) & (got < D.LETHAL)).any()


def test_wave_cycles_match_reference_and_bound_the_potential():
    """One relaxation cycle equals the reference's loops; from the goal's seed every cycle's
    values are costs of real paths (never below the Dijkstra potential), never rise, and the
    cycles reach the potential."""
    rng = np.random.default_rng(6)
    cyc = jax.jit(D.wave_cycle)
    for _ in range(4):
        g = _grid(rng, (14, 17), 0.2)
        cost = np.asarray(D.inflation_costs(jnp.asarray(g), jnp.zeros(2), 0.5, PP, P))
        goal = (int(rng.integers(0, 17)), int(rng.integers(0, 14)))
        free, weight, d = D._wave_setup(jnp.asarray(cost), jnp.asarray(goal))
        want = ref.wavefront_ref(cost, goal)
        dr = np.asarray(d, float)
        for _ in range(30):
            nd = cyc(d, free, weight)
            dr = ref.wave_cycle_ref(dr, cost)
            assert np.array_equal(np.isinf(np.asarray(nd)), np.isinf(dr))
            fin = np.isfinite(dr)
            np.testing.assert_allclose(np.asarray(nd)[fin], dr[fin], rtol=1e-5)
            assert (np.asarray(nd) <= np.asarray(d)).all()
            assert (np.asarray(nd)[fin] >= want[fin] * (1 - 1e-5)).all()
            d = nd
        fin = np.isfinite(want)
        assert np.array_equal(np.isinf(np.asarray(d)), ~fin)
        np.testing.assert_allclose(np.asarray(d)[fin], want[fin], rtol=1e-5)


@pytest.mark.parametrize("f, shape", [(2, (9, 13)), (3, (10, 7)), (4, (16, 16))])
def test_coarse_grid_matches_reference(f, shape):
    """The coarse plan grid: a cell of f x f map cells is marked where any of them is, or
    where its block reaches beyond the map; its centre is the block's."""
    rng = np.random.default_rng(7)
    for _ in range(3):
        g = _grid(rng, shape, 0.05)
        occ, o, r = D.coarse_grid(jnp.asarray(g), jnp.asarray([0.3, -0.2]), 0.1, f)
        assert np.array_equal(np.asarray(occ), ref.coarse_grid_ref(g, f))
        assert math.isclose(float(r), 0.1 * f, rel_tol=1e-6)
        np.testing.assert_allclose(np.asarray(o), [0.3 + 0.05 * (f - 1), -0.2 + 0.05 * (f - 1)],
                                   atol=1e-6)


P1 = P.for_resolution(0.1)


def _fine_case(rng, n=48, fill=0.03):
    g = _grid(rng, (n, n), fill)
    g[:, 0] = g[:, -1] = g[0, :] = g[-1, :] = True
    return g


def test_scores_on_a_coarse_plan_match_reference():
    """On a 0.1 m map with the plan on 0.4 m cells (`plan_resolution`): the potential and
    path of the coarse grid, the trajectories' costs counted in map cells, as the
    reference."""
    rng = np.random.default_rng(8)
    pp = PP.replace(plan_resolution=0.4)
    f = pp.plan_factor(0.1)
    assert f == 4
    origin = jnp.zeros(2)
    score = jax.jit(lambda *a: D.score(*a[:10], origin, 0.1, pp, P1, nav_origin=a[10],
                                       nav_r=a[11]))
    n_inf = n_fin = 0
    for k in range(3):
        g = _fine_case(rng)
        occ_c, po, pr = D.coarse_grid(jnp.asarray(g), origin, 0.1, f)
        cost_c = D.inflation_costs(occ_c, po, pr, pp, P1, cells=pp.search_cells(pr))
        cost = D.inflation_costs(jnp.asarray(g), origin, 0.1, pp, P1)
        pose = jnp.asarray([*rng.uniform(1.0, 3.7, 2), rng.uniform(-3, 3)], jnp.float32)
        goal = jnp.asarray(rng.uniform(1.0, 3.7, 2), jnp.float32)
        nav, path, n = D.global_plan(cost_c, pose[:2], goal, po, pr, pp,
                                     n_cells=pp.local_cells(pr))
        vx, vth = D.samples(jnp.asarray(rng.uniform([0, -1], [0.5, 1])), pp, P1)
        codes = neighbourhood_codes(jnp.asarray(g), P1.clear_cells)
        got = np.asarray(score(pose, vx, vth, codes, cost, nav, path, n, goal, jnp.asarray(0.0),
                               po, pr))
        used = [tuple(p) for p in np.asarray(path)[:int(n)]]
        want = np.array([ref.score_ref(np.asarray(pose, float), float(a), float(b), g,
                                       np.asarray(nav), used, np.asarray(goal, float), 0.0,
                                       np.zeros(2), 0.1, pp, P1, nav_origin=np.asarray(po),
                                       nav_r=float(pr))
                         for a, b in zip(np.asarray(vx), np.asarray(vth))])
        assert np.array_equal(np.isinf(got), np.isinf(want))
        fin = np.isfinite(want)
        np.testing.assert_allclose(got[fin], want[fin], rtol=1e-4, atol=1e-3)
        n_inf += int((~fin).sum())
        n_fin += int(fin.sum())
    assert n_fin > 0


def test_rolling_window_scores_equal_the_full_map():
    """The rolling local costmap (`local_window`, `window_half`) gives every trajectory the
    cost it has on the whole map, next to the map's edge too."""
    rng = np.random.default_rng(9)
    pp = PP.replace(plan_resolution=0.4, local_path=1.0)
    half = D.window_half(pp, P1)
    g = _fine_case(rng, n=64)
    assert 2 * half + 1 < g.shape[0]
    origin = jnp.asarray([0.2, -0.3])

    def both(pose, goal, velocity):
        perceived = jnp.asarray(g)
        occ_c, po, pr = D.coarse_grid(perceived, origin, 0.1, 4)
        cost_c = D.inflation_costs(occ_c, po, pr, pp, P1, cells=pp.search_cells(pr))
        nav, path, n = D.global_plan(cost_c, pose[:2], goal, po, pr, pp,
                                     n_cells=pp.local_cells(pr))
        vx, vth = D.samples(velocity, pp, P1)
        full = D.score(pose, vx, vth, neighbourhood_codes(perceived, P1.clear_cells),
                       D.inflation_costs(perceived, origin, 0.1, pp, P1), nav, path, n, goal,
                       jnp.asarray(0.0), origin, 0.1, pp, P1, nav_origin=po, nav_r=pr)
        win, lo = D.local_window(perceived, pose[:2], origin, 0.1, half)
        local = D.score(pose, vx, vth, neighbourhood_codes(win, P1.clear_cells),
                        D.inflation_costs(win, lo, 0.1, pp, P1), nav, path, n, goal,
                        jnp.asarray(0.0), lo, 0.1, pp, P1, nav_origin=po, nav_r=pr)
        return full, local

    f = jax.jit(both)
    n_fin = 0
    for k in range(6):
        xy = rng.uniform(0.3, 6.0, 2) if k % 2 else rng.choice([0.35, 5.9], 2)  # edges too
        pose = jnp.asarray([*(np.asarray(origin) + xy), rng.uniform(-3, 3)], jnp.float32)
        goal = jnp.asarray(np.asarray(origin) + rng.uniform(0.3, 6.0, 2), jnp.float32)
        full, local = f(pose, goal, jnp.asarray(rng.uniform([0, -1], [0.5, 1]), jnp.float32))
        np.testing.assert_array_equal(np.asarray(local), np.asarray(full))
        n_fin += int(np.isfinite(np.asarray(full)).sum())
    assert n_fin > 0


def test_plan_on_a_coarse_grid_keeps_small_potentials():
    """With `plan_resolution`, the state's potentials are on the coarse grid (memory 1/f^2 of
    the map's) and a step in an open room drives toward the goal."""
    pp = D.DWAParams(plan_resolution=0.4, local_path=1.0)     # a window smaller than the map
    assert (2 * D.window_half(pp, P1) + 1) < 64
    with pytest.raises(ValueError, match="DWAParams.plan_resolution"):
        D.DWAParams(plan_resolution=0.0)
    assert D.DWAParams().plan_factor(0.05) == 1 and pp.plan_factor(0.05) == 8
    from atcm_jax.planners.base import Observation
    n = 64
    obs = Observation(ranges=jnp.full(P1.n_beams, jnp.inf), pose=jnp.asarray([1.0, 3.2, 0.0]),
                      velocity=jnp.zeros(2), goal=jnp.asarray([5.0, 3.2]), t=jnp.zeros(()),
                      origin=jnp.zeros(2), resolution=jnp.asarray(0.1))
    st = D.init(obs, pp, P1, (n, n))
    assert st.nav.shape == (16, 16) and st.work.shape == (16, 16)
    step = jax.jit(lambda o, s: D.plan(o, s, pp, P1))
    v = w = None
    for _ in range(3):
        v, w, st, rec = step(obs, st)
    assert bool(rec["replanned"]) or int(st.since) > 0
    assert float(v) > 0 and abs(float(w)) < 0.5
