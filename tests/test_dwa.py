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
    assert len(leaves) == 9 and jax.tree_util.tree_unflatten(tree, leaves) == D.DWAParams()
