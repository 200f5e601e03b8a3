"""The scanner's run-length tables in the rollouts (`Params.scan_tables`, `scan.map_tables`):
built once per map on fine maps, none on the paper's 0.5 m maps, and the ranges, hence the
whole closed loop, bit-identical to the crossing scanner's."""
import jax
import jax.numpy as jnp
import numpy as np
import pytest

from atcm_jax import Params, World, scan_batch
from atcm_jax.scan import FINE_MIN_CELLS, fine_tables, map_tables, tables_axis

from worldgen import random_world, resample_world

#: a cheap program at 0.05 m: few beams, clusters and arcs, one dynamic obstacle slot
P_SMALL = Params().replace(n_beams=91, beam_step_deg=2.0, max_clusters=8, n_arcs_half=4,
                           arc_samples=6, boundary_samples=24, max_dynamic=2)


def _worlds(r, n, shape=(10, 10), seed=3, n_dyn=2):
    rng = np.random.default_rng(seed)
    return [resample_world(random_world(rng, shape=shape, density=0.12, n_dyn=n_dyn,
                                        max_dynamic=2), r) for _ in range(n)]


def test_map_tables_static_rule():
    """Tables where the range spans FINE_MIN_CELLS cells and scan_tables is on: one ``[S]``
    for a single or shared grid, ``[B, S]`` for a batch of grids; none at 0.5 m."""
    w05 = World.stack(_worlds(0.5, 2))
    assert map_tables(w05, P_SMALL) is None                   # 8 cells of range
    ws = World.stack(_worlds(0.05, 2))
    p = P_SMALL.for_resolution(0.05)
    assert p.scan_cells >= FINE_MIN_CELLS
    tb = map_tables(ws, p)
    one = fine_tables(ws.occupancy[1], p.scan_cells)
    assert tb.shape == (2,) + one.shape and tables_axis(tb) == 0
    np.testing.assert_array_equal(np.asarray(tb[1]), np.asarray(one))
    shared = World.share_grid(ws, ws.occupancy[1])
    np.testing.assert_array_equal(np.asarray(map_tables(shared, p)), np.asarray(one))
    assert tables_axis(map_tables(shared, p)) is None
    assert map_tables(ws, p.replace(scan_tables=False)) is None
    with pytest.raises(ValueError, match="scan_tables"):
        Params(scan_tables="yes")


@pytest.mark.parametrize("r", [0.15, 0.05])
def test_fine_ranges_are_bit_identical_to_the_crossings(r):
    """Random poses, a quarter of them on cell centres, lines and corners with headings in
    steps of 45 degrees: every range and hit id of the fine path equals the crossing
    scanner's exactly (not only within rounding)."""
    ws = _worlds(r, 8, shape=(14, 14), seed=7, n_dyn=0)
    W = World.stack(ws)
    p = P_SMALL.for_resolution(r)
    rng = np.random.default_rng(11)
    n = 32
    idx = rng.integers(0, len(ws), n)
    Wb = jax.tree_util.tree_map(lambda x: x[idx], W)
    side = W.occupancy.shape[-1] * r
    poses = np.stack([rng.uniform(0, side - r, n), rng.uniform(0, side - r, n),
                      rng.uniform(-np.pi, np.pi, n)], 1).astype(np.float32)
    poses[:8, :2] = np.round(poses[:8, :2] / r * 2) * r / 2
    poses[:8, 2] = np.deg2rad(rng.integers(-4, 4, 8) * 45.0)
    with_t = scan_batch(Wb, poses, 0.0, p, tables=map_tables(Wb, p))
    without = scan_batch(Wb, poses, 0.0, p)
    a, b = np.asarray(with_t.ranges), np.asarray(without.ranges)
    assert 0.3 < np.isfinite(b).mean() < 1.0
    np.testing.assert_array_equal(a, b)
    np.testing.assert_array_equal(np.asarray(with_t.hit), np.asarray(without.hit))


def test_closed_loop_at_fine_resolution_is_the_same_with_and_without_tables():
    """A short lockstep ATCM rollout at 0.05 m (two worlds with dynamic obstacles; the
    paper's rules, the cheapest program) with the tables (the default), and with every
    crossing tested and the batch stepped one robot at a time (``robots_per_call=1``): every
    leaf of the final states and of the trajectories is identical. (One comparison for both
    options, to compile two programs rather than four; the ranges alone are compared above.)
    A chunk that does not divide the batch is refused."""
    from atcm_jax.step import rollout_batch
    W = World.stack(_worlds(0.05, 2))
    keys = jax.random.split(jax.random.PRNGKey(1), 2)
    p = Params.paper(n_beams=91, beam_step_deg=2.0, max_clusters=8, n_arcs_half=4,
                     arc_samples=6, boundary_samples=24, max_dynamic=2).for_resolution(0.05)
    a = jax.device_get(rollout_batch(W, p, keys, num_steps=10, record=True))
    b = jax.device_get(rollout_batch(W, p.replace(scan_tables=False), keys, num_steps=10,
                                     record=True, robots_per_call=1))
    moved = np.abs(a[1].new_pose[:, -1] - a[1].pose[:, 0])
    assert moved[:, :2].max() > 0.05 and moved[:, 2].max() > 0.5   # they drove and turned
    assert np.isfinite(a[1].center).any()                         # and saw obstacles
    la, lb = jax.tree_util.tree_leaves(a), jax.tree_util.tree_leaves(b)
    assert len(la) == len(lb)
    for x, y in zip(la, lb):
        np.testing.assert_array_equal(np.asarray(x), np.asarray(y))
    with pytest.raises(ValueError, match="robots_per_call"):
        rollout_batch(W, p, keys, num_steps=10, robots_per_call=3)


def test_automatic_robots_per_call():
    """Without robots_per_call, `rollout_batch` steps the whole batch at once unless the
    window maps' estimated temporaries exceed the budget: then the largest divisor of the
    batch that fits (1024 robots on the 1.7 M-cell map at 0.03 m: 128), never a chunk far
    below what fits (a prime batch runs at once)."""
    from atcm_jax.step import AUTO_CHUNK_BYTES, TEMP_BYTES_PER_MAP_CELL, auto_robots_per_call
    p5, p3 = Params(), Params().for_resolution(0.03)
    assert auto_robots_per_call(p5, (20, 20), 4096) == 4096
    per = p3.local_map_cells ** 2 * TEMP_BYTES_PER_MAP_CELL
    n = auto_robots_per_call(p3, (1000, 1667), 1024)
    assert n == 128 and n * per <= AUTO_CHUNK_BYTES < 2 * n * per
    assert auto_robots_per_call(p3, (1000, 1667), 8) == 8          # fits at once
    assert auto_robots_per_call(p3, (1000, 1667), 1021) == 1021    # prime: no tiny chunks
