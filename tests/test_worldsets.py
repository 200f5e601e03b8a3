"""Maps as users have them: a 0.05 m office-like ROS map made in the tests (rooms, doors, a
corridor, an unmapped band around it), random feasible start/goal pairs on it
(`placement.random_pairs`), and `evaluate` over a directory of maps of different sizes and
resolutions, grouped so that each group compiles once, with the maps' own start/goal or
random pairs."""
from __future__ import annotations

import chex
import jax
import jax.numpy as jnp
import numpy as np
import pytest

from atcm_jax import Params, World
from atcm_jax import evaluate as ev_mod
from atcm_jax import worldgen as wg
from atcm_jax.families import house_grid, office_grid, warehouse_grid
from atcm_jax.mapio import read_ros_map, write_ros_map
from atcm_jax.placement import check_start_goal, components, random_pairs

P = Params()
OFFICE_R = 0.05


@pytest.fixture(scope="module")
def office(tmp_path_factory):
    d = tmp_path_factory.mktemp("office")
    v = office_grid(seed=3, resolution=OFFICE_R)
    write_ros_map(d / "office.yaml", v, OFFICE_R, origin=(-1.0, -2.0))
    return d / "office.yaml", v


def test_office_map_round_trip_and_unknown(office):
    path, v = office
    assert 200 <= min(v.shape) and max(v.shape) <= 400          # a few hundred cells a side
    assert (v == -1).any() and (v == 100).any() and (v == 0).mean() > 0.5
    occ, res, origin, meta = read_ros_map(path)
    assert res == OFFICE_R and origin == pytest.approx((-1.0 + 0.025, -2.0 + 0.025))
    np.testing.assert_array_equal(occ, v != 0)                  # unknown band -> occupied
    occ_free, *_ = read_ros_map(path, unknown="free")
    np.testing.assert_array_equal(occ_free, v == 100)
    free_xy = np.argwhere(v == 0)[len(np.argwhere(v == 0)) // 2]
    xy = (origin[0] + free_xy[1] * res, origin[1] + free_xy[0] * res)
    w = World.load(path, start=(*xy, 0.0), goal=xy)
    assert w.occupancy.shape == v.shape


@pytest.mark.parametrize("make", [house_grid, warehouse_grid])
def test_house_and_warehouse_maps_join_every_room(make):
    # the inflated robot (R + margin = 0.3 m) reaches nearly all of the free floor from any
    # free cell: every door and aisle is open to it (a 0.8 m door leaves 0.2 m), and what it
    # cannot reach are pockets behind furniture; at 0.1 m to keep the grids small
    sizes = set()
    for seed in range(4):
        v = make(seed=seed, resolution=0.1)
        sizes.add(v.shape)
        assert set(np.unique(v)) == {-1, 0, 100}
        assert (v[0] == -1).all() and (v[:, -1] == -1).all()     # the unmapped band
        fine = ~np.asarray(wg.inflate(jnp.asarray(v != 0), 0.1, 0.3, max_cells=4, sub=2))
        lab = np.asarray(components(jnp.asarray(fine)))
        sizes_c = np.bincount(lab[lab >= 0])
        assert sizes_c.max() >= 0.97 * fine.sum(), (make.__name__, seed)
        assert fine.mean() > 0.3
    assert len(sizes) == 1                   # one shape a family: one compile in evaluate
    a, b = make(seed=0, resolution=0.1), make(seed=1, resolution=0.1)
    assert not np.array_equal(a, b) and np.array_equal(a, make(seed=0, resolution=0.1))


def test_components_match_a_bfs():
    rng = np.random.default_rng(4)
    free = rng.random((23, 31)) > 0.35
    lab = np.asarray(components(jnp.asarray(free)))
    h, w = free.shape
    for _ in range(40):                       # same label <=> joined, on random cell pairs
        a, b = rng.integers(0, h * w, 2)
        (ay, ax), (by, bx) = divmod(int(a), w), divmod(int(b), w)
        if not (free[ay, ax] and free[by, bx]):
            continue
        d = np.asarray(wg.grid_distance(jnp.asarray(free), jnp.asarray([ax, ay])))
        assert np.isfinite(d[by, bx]) == (lab[ay, ax] == lab[by, bx])
    assert np.all((lab >= 0) == free)


def test_random_pairs_on_the_office_map(office):
    path, v = office
    occ, res, origin, _ = read_ros_map(path)
    fn = jax.jit(chex.assert_max_traces(
        lambda k, o: random_pairs(k, o, origin, res, 6, P, min_dist=4.0), n=1))
    s, g, ok = jax.device_get(fn(jax.random.PRNGKey(0), occ))
    s2, g2, _ = jax.device_get(fn(jax.random.PRNGKey(0), occ))
    s3, _, _ = jax.device_get(fn(jax.random.PRNGKey(1), occ))
    np.testing.assert_array_equal(s, s2)                    # the key decides the pairs
    np.testing.assert_array_equal(g, g2)
    assert not np.array_equal(s, s3)
    assert ok.all() and s.shape == (6, 3) and g.shape == (6, 2)
    assert np.all(np.linalg.norm(s[:, :2] - g, axis=1) >= 4.0)
    fine = ~np.asarray(wg.inflate(occ, res, 0.3, max_cells=7, sub=1))
    dist = jax.jit(lambda c: wg.grid_distance(jnp.asarray(fine), c))
    for k in range(6):
        world = World.from_grid(occ, res, origin, start=s[k], goal=g[k])
        check_start_goal(world, P)                           # free for the inflated robot
        if k < 2:                                           # joined by a path
            cs = np.floor((s[k, :2] - origin) / res + 0.5).astype(int)
            cg = np.floor((g[k] - origin) / res + 0.5).astype(int)
            assert np.isfinite(np.asarray(dist(jnp.asarray(cs)))[cg[1], cg[0]])


def _small_map(path, with_start_goal):
    occ = np.zeros((20, 20), bool)
    occ[8:12, 6:14] = True
    kw = dict(start=(1.0, 1.0, 0.0), goal=(8.5, 8.5)) if with_start_goal else {}
    write_ros_map(path, occ, 0.5, **kw)


@pytest.fixture(scope="module", autouse=True)
def _fresh_compiler_state():
    # this module compiles engines for fine maps; in a long test session the executables of
    # every earlier module are still held (jit caches, evaluate's engine cache), and XLA has
    # aborted for want of memory while compiling here: let them go first
    import gc
    ev_mod._ENGINES.clear()
    jax.clear_caches()
    gc.collect()
    yield


def test_evaluate_over_maps_of_different_sizes_and_resolutions(tmp_path):
    # an office at 0.1 m (the 0.05 m one is read and paired above) beside two 0.5 m rooms
    v = office_grid(seed=3, resolution=0.1)
    write_ros_map(tmp_path / "a_office.yaml", v, 0.1, origin=(-1.0, -2.0))
    _small_map(tmp_path / "b_room.yaml", True)
    _small_map(tmp_path / "c_room.yaml", False)
    # a robot small and slow enough for the contact test at 0.05 m (until lengths are metres)
    p = Params(robot_radius=0.05, margin=0.05, v_max=0.1)
    before = len(ev_mod._ENGINES)
    s = ev_mod.evaluate(14, params=p, batch=4, worlds=str(tmp_path), pairs=3, num_steps=3,
                        seed=5, min_dist=2.0)
    assert s["groups"] == 2 and len(ev_mod._ENGINES) - before == 2   # one engine per group
    assert "#pairs=3" in s["worlds"]
    recs = sorted(s["records"], key=lambda r: r["episode"])
    n_worlds = 3 + 1 + 3                     # office: 3 pairs, b_room: its own, c_room: 3 pairs
    assert [r["world_index"] for r in recs] == [i % n_worlds for i in range(14)]
    strip = lambda r: {k: v for k, v in r.items() if k != "episode"}  # noqa: E731
    for i in range(n_worlds):                # world i is the same world in every episode
        assert strip(recs[i]) == strip(recs[i + n_worlds])
    assert recs[3]["start_goal_m"] == pytest.approx(np.hypot(7.5, 7.5), abs=1e-4)
    pair_recs = [r for r in recs if r["world_index"] != 3]
    assert all(r["start_goal_m"] >= 2.0 - 1e-5 for r in pair_recs)
    assert all(r["feasible"] == 1 for r in recs)
    # the pairs come from the seed: a second run with the same seed gives the same records
    s2 = ev_mod.evaluate(7, params=p, batch=4, worlds=str(tmp_path), pairs=3, num_steps=3,
                         seed=5, min_dist=2.0)
    assert [strip(r) for r in sorted(s2["records"], key=lambda r: r["episode"])] \
        == [strip(r) for r in recs[:7]]


def test_map_set_errors(tmp_path):
    _small_map(tmp_path / "a.yaml", False)
    with pytest.raises(ValueError, match=r"a\.yaml: no start.*pairs"):
        ev_mod.evaluate(2, params=P, worlds=str(tmp_path), num_steps=2)
    write_ros_map(tmp_path / "b.yaml", np.ones((6, 6), bool), 0.5)
    with pytest.raises(ValueError, match=r"b\.yaml: no feasible start/goal pair"):
        ev_mod.evaluate(2, params=P, worlds=str(tmp_path), pairs=2, num_steps=2)
    with pytest.raises(ValueError, match="pairs"):
        ev_mod.evaluate(2, params=P, pairs=2, num_steps=2)
    with pytest.raises(ValueError, match="family"):
        ev_mod.evaluate(2, params=P, worlds=str(tmp_path), family="clutter", num_steps=2)
    with pytest.raises(ValueError, match="unknown"):
        ev_mod.evaluate(2, params=P, worlds=str(tmp_path), unknown="grey", num_steps=2)


def test_evaluate_clutter_family():
    # the clutter family at 0.15 m with a robot the contact test accepts there
    p = Params(robot_radius=0.1, v_max=0.25)
    s = ev_mod.evaluate(4, params=p, batch=4, family="clutter", num_steps=3, seed=1)
    assert s["worlds"] == "family:clutter" and s["episodes"] == 4
    assert all(r["feasible"] == 1 for r in s["records"])
    assert all(0.0 < r["density"] < 0.5 for r in s["records"])
