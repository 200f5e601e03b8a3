"""The coarse memory of the whole map (Params.subtarget = 'memory', atcm_jax.memory) against
its reference, and its behaviour where the paper's rule holds the robot: a U-shaped trap."""
import math

import jax
import jax.numpy as jnp
import numpy as np
import pytest

from atcm_jax import Params
from atcm_jax.memory import (DIST_INF, bellman_sweeps, goal_distance, memory_dist,
                             memory_grid, memory_init, memory_shape, memory_sub_target,
                             memory_update, passable, store_memory)
from atcm_jax.reference.decision import goal_seed_ref, update_perceived_ref, wavefront_ref
from atcm_jax.reference.memory import (bellman_sweeps_ref, goal_distance_ref, memory_shape_ref,
                                       memory_sub_target_ref, passable_ref, store_dist_ref,
                                       wall_cost_ref)
from atcm_jax.window import neighbourhood_codes, sub_target, update_window

P = Params(subtarget="memory")
#: the sub-target tests: a window map of 0.125 m cells under a memory of 0.25 m cells
PF = Params(subtarget="memory", resolution=0.125, memory_cell=0.25, window_radius=2.0)
ORIGIN = np.zeros(2, np.float32)


def _same(a, b):
    a, b = np.asarray(a), np.asarray(b)
    np.testing.assert_array_equal(np.isinf(a), np.isinf(b))
    np.testing.assert_array_equal(a[np.isfinite(a)], b[np.isfinite(b)])


_sweeps = jax.jit(bellman_sweeps, static_argnums=3)


def test_bellman_sweeps_match_reference():
    rng = np.random.default_rng(0)
    for i in range(6):
        h, w = (9, 11) if i % 2 else (12, 7)
        free = rng.random((h, w)) > 0.25
        seed = np.full((h, w), np.inf, np.float32)
        seed[rng.integers(h), rng.integers(w)] = rng.uniform(0, 0.7)
        dist = np.where(rng.random((h, w)) < 0.2, np.inf, rng.uniform(0, 20, (h, w)))
        dist = dist.astype(np.float32)
        extra = np.where(rng.random((h, w)) < 0.3, 2.0, 0.0).astype(np.float32)
        _same(_sweeps(dist, free, seed, 3, extra), bellman_sweeps_ref(dist, free, seed, 3, extra))


def test_sweeps_from_stale_values_reach_the_shortest_paths():
    """Warm-started from any non-negative field, n sweeps give every cell whose path length is
    below n its path length: stale values that a new wall made too low rise again (a min-plus
    relaxation that kept a cell's own value could only lower them)."""
    rng = np.random.default_rng(1)
    h, w = 10, 12
    free = np.ones((h, w), bool)
    seed = np.full((h, w), np.inf, np.float32)
    seed[1, 1] = 0.0
    before = wavefront_ref(free, seed)           # the field of the empty grid
    free[:8, 5] = False                          # a wall seen since
    truth = wavefront_ref(free, seed)
    n = int(np.nanmax(np.where(np.isfinite(truth), truth, np.nan))) + 2
    for start in (before, np.zeros((h, w), np.float32),
                  rng.uniform(0, 3, (h, w)).astype(np.float32)):
        got = np.asarray(_sweeps(start, free, seed, n, None))
        ok = np.isfinite(truth)
        np.testing.assert_array_equal(got[ok], truth[ok])
        assert np.all(got[~free] == np.inf)
    # from the stale field, behind the wall the distances rose (the detour round it)
    got = np.asarray(_sweeps(before, free, seed, n, None))
    assert got[1, 7] > before[1, 7] + 5


def test_memory_shape_passable_wall_cost():
    for world_shape, r, c in (((300, 600), 0.05, 0.25), ((20, 20), 0.5, 0.25), ((33, 17), 0.1,
                                                                                 0.3)):
        p = Params(resolution=r, memory_cell=c, subtarget="memory")
        assert memory_shape(p, world_shape) == memory_shape_ref(p, world_shape)
    assert memory_shape(Params(resolution=0.05, memory_cell=0.25), (300, 600)) == (61, 121)
    # never finer than the map
    assert memory_shape(Params(resolution=0.5, memory_cell=0.25), (20, 20)) == (20, 20)
    rng = np.random.default_rng(2)
    g = rng.random((8, 9)) < 0.2
    p = P.replace(memory_clearance=0.2)
    np.testing.assert_array_equal(np.asarray(passable(jnp.asarray(g), p)), passable_ref(g, p))
    np.testing.assert_array_equal(passable_ref(g, P), ~g)      # 0 m: the free cells
    from atcm_jax.memory import wall_cost
    np.testing.assert_array_equal(np.asarray(wall_cost(jnp.asarray(g), P)), wall_cost_ref(g, P))


def test_the_stored_memory_reads_back_within_half_a_step_of_its_fixed_point():
    """`Memory.dist` is uint16 on 1/32 cell and the grid packed bits: what is read back is the
    value rounded to the fixed point (as the reference's `store_dist_ref`), +inf stays +inf,
    and lengths past the fixed point's range read as unreachable."""
    rng = np.random.default_rng(0)
    d = rng.uniform(0, 2100, (7, 13)).astype(np.float32)
    d[rng.random(d.shape) < 0.2] = np.inf
    g = rng.random(d.shape) < 0.3
    m = store_memory(g, d)
    assert m.dist.dtype == np.uint16 and m.grid.dtype == np.uint8
    back = np.asarray(memory_dist(m))
    np.testing.assert_array_equal(np.asarray(memory_grid(m)), g)
    np.testing.assert_array_equal(back, store_dist_ref(d))
    inrange = d < (DIST_INF - 0.5) / 32
    assert np.all(np.abs(back[inrange] - d[inrange]) <= 1 / 64 + 1e-4)
    assert np.all(np.isinf(back[~inrange]))


def test_memory_update_matches_reference():
    """One step of the memory: the scan cleared and marked on its cells (within the window
    map reference's ambiguity bounds), then the sweeps of its goal distance."""
    p = Params(subtarget="memory", resolution=0.1, memory_cell=0.25, window_radius=2.0,
               n_beams=91, beam_step_deg=4.0)
    world_shape = (40, 50)
    origin = np.array([0.5, -0.3], np.float32)
    goal = np.array([4.1, 2.9], np.float32)
    mem = memory_init(goal, origin, world_shape, p)
    shape = memory_grid(mem).shape
    assert shape == memory_shape_ref(p, world_shape) == mem.dist.shape
    assert mem.dist.dtype == np.uint16 and mem.grid.dtype == np.uint8     # stored compactly
    seed = goal_seed_ref(goal, shape, origin, 0.25)
    _same(memory_dist(mem), store_dist_ref(wavefront_ref(np.ones(shape, bool), seed)))
    rng = np.random.default_rng(3)
    upd = jax.jit(memory_update, static_argnums=6)
    for _ in range(2):
        pose = np.array([rng.uniform(1.5, 4.0), rng.uniform(0.5, 3.0), rng.uniform(-3, 3)],
                        np.float32)
        ranges = rng.uniform(0.3, 2.5, 91).astype(np.float32)
        ranges[rng.random(91) < 0.2] = np.inf
        label = rng.integers(-1, 3, 91)
        before = mem
        mem = upd(before, pose, ranges, label, goal, origin, p)
        c = 0.25
        mp = p.for_resolution(c)
        sure, maybe = update_perceived_ref(np.asarray(memory_grid(before)), pose, ranges, label,
                                           origin, c, mp, slack=1e-4)
        g = np.asarray(memory_grid(mem))
        assert np.all(g <= sure) and np.all(maybe <= g)
        ref = store_dist_ref(bellman_sweeps_ref(np.asarray(memory_dist(before)),
                                                passable_ref(g, p), seed, p.memory_sweeps,
                                                wall_cost_ref(g, p)))
        got = np.asarray(memory_dist(mem))
        np.testing.assert_allclose(np.where(np.isinf(ref), -1, ref),
                                   np.where(np.isinf(got), -1, got), rtol=0, atol=0)


_target = jax.jit(memory_sub_target, static_argnames=("params", "reach", "memory_of"))


def _random_case(rng):
    """A memory of 0.25 m cells (24 x 24: 6 m) with random boxes, its converged goal
    distance, and a window map of 0.125 m with the same boxes."""
    fine = np.zeros((48, 48), bool)
    for _ in range(rng.integers(2, 6)):
        x, y = rng.integers(0, 44, 2)
        fine[y:y + rng.integers(1, 5), x:x + rng.integers(1, 12)] = True
    # a coarse cell holds the fine cells whose centres fall in it (Eq. 2 on its grid)
    coarse = np.zeros((24, 24), bool)
    iy, ix = np.nonzero(fine)
    coarse[np.floor((iy * 0.125) / 0.25 + 0.5).astype(int).clip(0, 23),
           np.floor((ix * 0.125) / 0.25 + 0.5).astype(int).clip(0, 23)] = True
    goal = rng.uniform(0.3, 5.7, 2).astype(np.float32)
    free = passable_ref(coarse, PF)
    seed = goal_seed_ref(goal, coarse.shape, ORIGIN, 0.25)
    dist = bellman_sweeps_ref(wavefront_ref(free, seed), free, seed, 2,
                              wall_cost_ref(coarse, PF))
    return fine, coarse, dist, goal


def test_memory_sub_target_matches_reference():
    rng = np.random.default_rng(4)
    n = 0
    for _ in range(8):
        fine, coarse, dist, goal = _random_case(rng)
        codes = neighbourhood_codes(jnp.asarray(fine), PF.clear_cells)
        mem = store_memory(coarse, dist)
        dist = store_dist_ref(dist)                       # what the memory holds
        for _ in range(3):
            pose = np.array([*rng.uniform(0.3, 5.7, 2), 0.0], np.float32)
            t, ok = _target(pose, goal, codes, ORIGIN, np.float32(0.125), mem, ORIGIN, PF)
            tr, okr = memory_sub_target_ref(pose, goal, fine, ORIGIN, 0.125, coarse, dist,
                                            ORIGIN, PF)
            assert bool(ok) == okr
            np.testing.assert_allclose(np.asarray(t), tr, atol=1e-5)
            n += okr
    assert n >= 12          # most cases follow a path (not the paper's fallback)
    gd = goal_distance(jnp.asarray([2.0, 3.0]), mem, ORIGIN, PF)
    assert math.isclose(float(gd), goal_distance_ref((2.0, 3.0), dist, ORIGIN, PF), rel_tol=1e-6)


def test_u_trap_memory_leads_out_where_the_paper_rule_pushes_into_the_wall():
    """A U of walls open to the west, the goal just behind its closed east side: the paper's
    sub-target lies behind the wall; the memory's path, once the U is in the memory, leads
    west out of the opening (the shapes of the reference test: compiled once)."""
    fine = np.zeros((48, 48), bool)
    fine[12:37, 36] = True                 # east wall x = 4.5 m, y 1.5 .. 4.5 m
    fine[12, 12:37] = True                 # south wall
    fine[36, 12:37] = True                 # north wall
    coarse = np.zeros((24, 24), bool)
    iy, ix = np.nonzero(fine)
    coarse[np.floor(iy * 0.5 + 0.5).astype(int), np.floor(ix * 0.5 + 0.5).astype(int)] = True
    goal = np.array([5.25, 3.0], np.float32)
    pose = np.array([3.0, 3.0, 0.0], np.float32)
    free = passable_ref(coarse, PF)
    seed = goal_seed_ref(goal, coarse.shape, ORIGIN, 0.25)
    dist = bellman_sweeps_ref(wavefront_ref(free, seed), free, seed, 2,
                              wall_cost_ref(coarse, PF))
    codes = neighbourhood_codes(jnp.asarray(fine), PF.clear_cells)
    mem = store_memory(coarse, dist)
    t, ok = _target(pose, goal, codes, ORIGIN, np.float32(0.125), mem, ORIGIN, PF)
    paper, _ = sub_target(pose[:2], goal, codes, ORIGIN, np.float32(0.125), PF)
    assert bool(ok) and float(t[0]) < 3.0             # toward the opening
    assert float(paper[0]) > 4.5                      # behind the east wall
    # the memory's distance from the robot is the way round, not the straight 2.25 m
    assert float(goal_distance(pose[:2], mem, ORIGIN, PF)) > 6.0


def test_state_and_callers():
    with pytest.raises(ValueError, match="subtarget"):
        Params(subtarget="memoryless")
    with pytest.raises(ValueError, match="memory_clearance"):
        Params(memory_clearance=0.3, memory_cell=0.25)
    with pytest.raises(ValueError, match="memory_cell"):
        Params(memory_cell=0.0)
    with pytest.raises(ValueError, match="memory_sweeps"):
        Params(memory_sweeps=0)
    g = jnp.zeros((20, 20), bool)
    with pytest.raises(ValueError, match="subtarget"):
        update_window(jnp.zeros(2), jnp.zeros(2), jnp.zeros(3), jnp.ones(2), g,
                      jnp.zeros(2), 0.5, Params(subtarget="memory"))


def test_step_and_planner_keep_a_memory():
    """`step.init_state` and the ATCM planner start the same memory with subtarget 'memory'
    (a closed-loop step is not compiled here: tens of seconds for a new static option)."""
    from types import SimpleNamespace

    from atcm_jax import World
    from atcm_jax.planners import atcm as planner
    from atcm_jax.step import init_state
    p = Params(subtarget="memory")
    g = np.zeros((20, 20), bool)
    g[4:17, 16] = True
    g[4, 4:17] = True
    g[16, 4:17] = True
    w = World.from_grid(g, resolution=0.5, origin=(0.0, 0.0), start=(5.0, 5.0, 0.0),
                        goal=(9.5, 5.0))
    key = jax.random.PRNGKey(0)
    st = init_state(w, p, key)
    assert memory_grid(st.memory).shape == (20, 20) and not np.asarray(st.memory.grid).any()
    assert np.all(np.isfinite(np.asarray(memory_dist(st.memory))))
    assert init_state(w, Params(subtarget="euclid"), key).memory is None
    obs = SimpleNamespace(pose=w.start, origin=w.origin, resolution=w.resolution, goal=w.goal)
    ps = planner.init(obs, None, p, (20, 20))
    np.testing.assert_array_equal(np.asarray(ps.memory.dist), np.asarray(st.memory.dist))
