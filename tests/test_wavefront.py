"""The wavefront sub-target (Params.subtarget = 'wavefront', issue 15) against the reference,
and its behaviour where the paper's rule holds the robot: a U-shaped trap, a goal behind a
wall inside the window, a grid that does not hold the goal."""
import math

import jax
import jax.numpy as jnp
import numpy as np
import pytest

from atcm_jax import Params
from atcm_jax.reference.decision import (free_cells_ref, goal_seed_ref, near_occupied_ref,
                                         update_window_ref, wavefront_ref,
                                         wavefront_sub_target_ref)
from atcm_jax.window import (free_cells, goal_seed, neighbourhood_codes, sub_target,
                             update_window, wavefront, wavefront_sub_target)

P = Params(subtarget="wavefront")
ORIGIN = np.array([0.0, 0.0], np.float32)


@jax.jit
def _wave(free, seed):
    return wavefront(free, seed)


@jax.jit
def _wf_target(center, goal, grid, origin, r, params):
    return wavefront_sub_target(center, goal, neighbourhood_codes(grid, params.clear_cells),
                                grid.shape, origin, r, params)


@jax.jit
def _paper_target(center, goal, grid, origin, r, params):
    return sub_target(center, goal, neighbourhood_codes(grid, params.clear_cells), origin, r,
                      params)


@jax.jit
def _window(center, target, pose, goal, grid, origin, r, force, params):
    return update_window(center, target, pose, goal, grid, origin, r, params, force=force)


def _u_trap():
    """A U of walls open to the west (x 2..8 m, y 2..8 m) on a 20 x 20 grid of 0.5 m."""
    g = np.zeros((20, 20), bool)
    g[4:17, 16] = True
    g[4, 4:17] = True
    g[16, 4:17] = True
    return g


def test_wavefront_matches_dijkstra():
    rng = np.random.default_rng(0)
    for i in range(12):
        h, w = (20, 20) if i % 2 == 0 else (17, 23)
        free = rng.random((h, w)) > 0.3
        seed = np.full((h, w), np.inf, np.float32)
        for _ in range(1 + i % 3):
            seed[rng.integers(h), rng.integers(w)] = rng.uniform(0, 0.7)
        got = np.asarray(_wave(free, seed))
        ref = wavefront_ref(free, seed)
        np.testing.assert_array_equal(np.isinf(got), np.isinf(ref))
        np.testing.assert_array_equal(got[np.isfinite(got)], ref[np.isfinite(ref)])


def test_wavefront_open_grid_is_octile_and_never_cuts_corners():
    free = np.ones((9, 9), bool)
    seed = np.full((9, 9), np.inf, np.float32)
    seed[0, 0] = 0.0
    d = np.asarray(_wave(free, seed))
    iy, ix = np.mgrid[0:9, 0:9]
    octile = np.maximum(ix, iy) + (math.sqrt(2) - 1) * np.minimum(ix, iy)
    np.testing.assert_allclose(d, octile, rtol=1e-6)
    # two blocked cells touching at a corner: the diagonal between them is closed
    free = np.ones((2, 2), bool)
    free[0, 1] = free[1, 0] = False
    seed = np.full((2, 2), np.inf, np.float32)
    seed[0, 0] = 0.0
    d = np.asarray(_wave(free, seed))
    assert np.isinf(d[1, 1]) and np.isinf(d[0, 1])


@pytest.mark.parametrize("r", [0.5, 0.25])
def test_free_cells_and_goal_seed_match_reference(r):
    rng = np.random.default_rng(1)
    params = P.for_resolution(r)
    n = int(round(10 / r))
    for _ in range(4):
        grid = rng.random((n, n)) < 0.1
        codes = neighbourhood_codes(grid, params.clear_cells)
        got = np.asarray(free_cells(codes, grid.shape, jnp.asarray(ORIGIN), r, 0.3,
                                    params.clear_cells))
        np.testing.assert_array_equal(got, free_cells_ref(grid, ORIGIN, r, 0.3))
    for goal in ([3.3, 4.1], [25.0, -3.0], [-0.2, 5.0]):       # inside, outside, just outside
        goal = np.asarray(goal, np.float32)
        got = np.asarray(goal_seed(goal, (n, n), jnp.asarray(ORIGIN), np.float32(r)))
        ref = goal_seed_ref(goal, (n, n), ORIGIN, r)
        np.testing.assert_array_equal(np.isinf(got), np.isinf(ref))
        np.testing.assert_allclose(got[np.isfinite(got)], ref[np.isfinite(ref)], rtol=1e-6)
    outside = np.asarray(goal_seed(np.float32([25.0, 5.0]), (n, n), jnp.asarray(ORIGIN),
                                   np.float32(r)))
    assert np.isfinite(outside[0]).all() and np.isfinite(outside[:, -1]).all()
    assert np.isinf(outside[1:-1, 1:-1]).all()


@pytest.mark.parametrize("r", [0.5, 0.25])
def test_wavefront_sub_target_matches_reference(r):
    rng = np.random.default_rng(2)
    params = P.for_resolution(r)
    n = int(round(10 / r))
    kinds = set()
    for i in range(30):
        grid = rng.random((n, n)) < (0.1 if i % 2 else 0.25)
        c = rng.uniform(0.3, 9.5, 2).astype(np.float32)
        goal = rng.uniform(-3, 13, 2).astype(np.float32)
        tgt, bnd = _wf_target(c, goal, grid, ORIGIN, np.float32(r), params)
        ref, rbnd = wavefront_sub_target_ref(c, goal, grid, ORIGIN, r, params)
        assert bool(bnd) == rbnd
        np.testing.assert_allclose(np.asarray(tgt), ref, atol=2e-5)
        kinds.add("goal" if not rbnd else
                  "cell" if abs(ref[0] / r - round(ref[0] / r)) < 1e-4 else "paper")
    assert {"goal", "cell"} <= kinds


def test_u_trap_leaves_by_the_opening():
    g = _u_trap()
    c = np.array([6.0, 5.0], np.float32)
    goal = np.array([6.5, 8.8], np.float32)        # beyond the U's top wall, inside the window
    paper, _ = _paper_target(c, goal, g, ORIGIN, np.float32(0.5), P)
    np.testing.assert_allclose(paper, goal)      # the paper aims through the wall
    tgt, bnd = _wf_target(c, goal, g, ORIGIN, np.float32(0.5), P)
    tgt = np.asarray(tgt)
    assert bool(bnd)
    assert tgt[0] <= 2.0 + 1e-6                 # toward the opening (x 1.75 m)
    assert np.hypot(*(tgt - c)) > 4.0
    assert not near_occupied_ref(tgt, g, ORIGIN, 0.5, 0.3)
    # goal far to the east (outside the window): the paper's point lies behind the east wall
    goal = np.array([30.0, 5.0], np.float32)
    paper, _ = _paper_target(c, goal, g, ORIGIN, np.float32(0.5), P)
    assert np.asarray(paper)[0] > 8.0
    tgt, _ = _wf_target(c, goal, g, ORIGIN, np.float32(0.5), P)
    assert np.asarray(tgt)[0] <= 2.0 + 1e-6


def test_open_space_goal_and_direction():
    g = np.zeros((20, 20), bool)
    c = np.array([2.0, 2.0], np.float32)
    near = np.array([4.0, 3.0], np.float32)
    tgt, bnd = _wf_target(c, near, g, ORIGIN, np.float32(0.5), P)
    np.testing.assert_array_equal(tgt, near)
    assert not bool(bnd)
    far = np.array([9.0, 9.0], np.float32)
    tgt, bnd = _wf_target(c, far, g, ORIGIN, np.float32(0.5), P)
    tgt = np.asarray(tgt)
    assert bool(bnd) and 4.0 < np.hypot(*(tgt - c)) < 4.0 + 0.5 * math.sqrt(2)
    ang = math.degrees(math.atan2(*(tgt - c)[::-1]))
    assert abs(ang - 45.0) < 10.0


def test_grid_without_the_goal_heads_for_it():
    """A local grid (here 10 x 10 m) that does not hold the goal: seeded on its border."""
    g = np.zeros((20, 20), bool)
    g[5:15, 12] = True                          # a wall across x = 6 m, y 2.25..7.25 m
    c = np.array([4.0, 5.0], np.float32)
    goal = np.array([40.0, 5.0], np.float32)
    tgt, bnd = _wf_target(c, goal, g, ORIGIN, np.float32(0.5), P)
    ref, _ = wavefront_sub_target_ref(c, goal, g, ORIGIN, 0.5, P)
    np.testing.assert_allclose(tgt, ref, atol=1e-5)
    tgt = np.asarray(tgt)
    assert bool(bnd)
    assert tgt[1] < 2.25 or tgt[1] > 7.25       # around an end of the wall, not into it
    paper, _ = _paper_target(c, goal, g, ORIGIN, np.float32(0.5), P)
    assert 2.25 < np.asarray(paper)[1] < 7.25   # the paper's point: straight behind it


def test_update_window_uses_the_rule_and_matches_reference():
    g = _u_trap()
    goal = np.array([9.6, 9.0], np.float32)
    c0 = np.array([6.0, 5.0], np.float32)
    pose = np.array([6.0, 5.0, 0.0], np.float32)
    for params in (P, Params(subtarget="euclid")):
        c, t, new = _window(c0, c0, pose, goal, g, ORIGIN, np.float32(0.5), True, params)
        rc, rt, rnew = update_window_ref(c0, c0, pose, goal, g, ORIGIN, 0.5, params, force=True)
        assert bool(new) == rnew
        np.testing.assert_allclose(np.asarray(t), rt, atol=2e-5)
        assert (np.asarray(t)[0] <= 2.0 + 1e-6) == (params.subtarget == "wavefront")


def test_params_option():
    assert Params().subtarget in ("euclid", "wavefront", "memory")
    assert Params.paper().subtarget == "euclid"
    with pytest.raises(ValueError, match="subtarget"):
        Params(subtarget="astar")
