"""World families (atcm_jax.families): the BARN-style clutter family (feasible, deterministic per
key, exact initial fill within the requested range, free start and goal zones, walls, fixed
shapes) and the rectangles family at any resolution."""
from __future__ import annotations

from collections import deque

import chex
import jax
import jax.numpy as jnp
import numpy as np
import pytest

from atcm_jax import Params
from atcm_jax import families as fam
from atcm_jax import worldgen as wg
from atcm_jax.placement import check_start_goal

P = Params()
N = 12
FILL = (0.2, 0.3)


def reachable(free, s, g):
    """BFS on a bool grid, 8-connected without corner cutting; s, g = (ix, iy)."""
    h, w = free.shape
    seen = np.zeros_like(free)
    if not free[s[1], s[0]]:
        return False
    q = deque([tuple(s)])
    seen[s[1], s[0]] = True
    while q:
        x, y = q.popleft()
        if (x, y) == tuple(g):
            return True
        for dx in (-1, 0, 1):
            for dy in (-1, 0, 1):
                nx, ny = x + dx, y + dy
                if (dx or dy) and 0 <= nx < w and 0 <= ny < h and free[ny, nx] \
                        and not seen[ny, nx] and free[y, nx] and free[ny, x]:
                    seen[ny, nx] = True
                    q.append((nx, ny))
    return False


@pytest.fixture(scope="module")
def clutter():
    fn = jax.jit(chex.assert_max_traces(lambda k: fam.family_world("clutter", k, P, fill=FILL),
                                        n=1))
    keys = [jax.random.PRNGKey(i) for i in range(N)]
    out = [jax.device_get(fn(k)) for k in keys]
    return fn, keys, out


def test_clutter_worlds_are_feasible_with_a_path(clutter):
    _, _, out = clutter
    n_feasible = 0
    for w, info in out:
        r = float(w.resolution)
        free = ~np.asarray(wg.inflate(w.occupancy, r, 0.3, max_cells=3, sub=2))
        cell = lambda xy: tuple(np.floor((np.asarray(xy[:2]) - w.origin) / r + 0.5)  # noqa: E731
                                .astype(int) * 2)
        # feasible exactly when a path exists; an infeasible world only after every try
        assert reachable(free, cell(w.start), cell(w.goal)) == bool(info["feasible"])
        assert np.isfinite(info["shortest_m"]) == bool(info["feasible"])
        if not info["feasible"]:
            assert int(info["tries"]) == 16
            continue
        n_feasible += 1
        assert info["shortest_m"] >= 0.99 * info["start_goal_m"]
        check_start_goal(w, P)                          # start and goal clear of the walls
    assert n_feasible >= N - 2


def test_clutter_layout_fill_and_fixed_shapes(clutter):
    fn, keys, out = clutter
    o = fam.check_family("clutter", P)
    ny, nx = o["_shape"]
    r = o["resolution"]
    zone = int(round(o["zone"] / r))
    fields = []
    for w, info in out:
        occ = np.asarray(w.occupancy)
        assert occ.shape == (ny, nx) == (32, 50)
        assert occ[0].all() and occ[-1].all()                # walls on both sides
        assert not occ[1:-1, :zone].any() and not occ[1:-1, -zone:].any()   # free zones
        assert FILL[0] <= float(info["fill"]) <= FILL[1]
        assert 2 <= int(info["smooth_iters"]) <= 4
        assert 1 <= int(info["tries"]) <= 16
        assert float(w.start[0]) < zone * r and float(w.goal[0]) > (nx - zone) * r
        fields.append(occ[1:-1, zone:-zone])
    assert len({f.tobytes() for f in fields}) == len(fields)   # the key decides the field
    # determinism per key, in and out of a batch; one trace for all keys
    again = jax.device_get(fn(keys[3]))
    chex.assert_trees_all_equal(again, out[3])
    batch = jax.device_get(jax.vmap(lambda k: fam.family_world("clutter", k, P, fill=FILL))(
        jnp.stack(keys[:4])))
    np.testing.assert_array_equal(batch[0].occupancy[3], out[3][0].occupancy)


def test_ca_step_rule():
    rng = np.random.default_rng(1)
    g = rng.random((9, 11)) < 0.4
    got = np.asarray(fam.ca_step(jnp.asarray(g), 5, 2))
    p = np.pad(g, 1).astype(int)
    n = sum(p[1 + dy:10 + dy, 1 + dx:12 + dx] for dy in (-1, 0, 1) for dx in (-1, 0, 1)) - g
    np.testing.assert_array_equal(got, np.where(g, n >= 2, n >= 5))


def test_clutter_at_another_resolution_is_the_same_field_in_metres(clutter):
    _, keys, out = clutter
    i = next(j for j, (_, info) in enumerate(out) if int(info["tries"]) == 1)
    w15, i15 = out[i]
    w05, i05 = jax.jit(lambda k: fam.family_world("clutter", k, P, fill=FILL, max_tries=1,
                                                  resolution=0.05))(keys[i])
    assert w05.occupancy.shape == (96, 150)
    # every 0.05 m cell takes the value of the 0.15 m cell it lies in
    np.testing.assert_array_equal(np.repeat(np.repeat(np.asarray(w15.occupancy), 3, 0), 3, 1),
                                  np.asarray(w05.occupancy))
    assert float(i05["fill"]) == float(i15["fill"])


def test_rectangles_family():
    k = jax.random.PRNGKey(2)
    # without the options of any resolution, the family is today's generator itself
    assert fam.check_family("rectangles", P, density=0.1)["_plain"]
    assert not fam.check_family("rectangles", P, resolution=0.5)["_plain"]
    w, info = jax.jit(lambda k: fam.family_world("rectangles", k, P, resolution=0.25))(k)
    assert w.occupancy.shape == (40, 40) and float(w.resolution) == 0.25
    assert bool(info["feasible"])
    check_start_goal(w, P)
    free = ~np.asarray(wg.inflate(w.occupancy, 0.25, 0.3, max_cells=3, sub=2))
    cell = lambda xy: tuple(np.floor(np.asarray(xy[:2]) / 0.25 + 0.5).astype(int) * 2)  # noqa
    assert reachable(free, cell(w.start), cell(w.goal))
    shapes = jax.eval_shape(lambda k: fam.family_world("rectangles", k, P, resolution=0.1,
                                                       map_size=(6.0, 4.0), rect=(0.3, 0.6)), k)
    assert shapes[0].occupancy.shape == (40, 60)


@pytest.mark.parametrize("name,kw,match", [
    ("mazes", {}, "unknown family"),
    ("clutter", dict(fill=(0.4, 0.2)), "clutter.fill"),
    ("clutter", dict(smooth=(1.5, 2)), "clutter.smooth"),
    ("clutter", dict(birth=10), "clutter.birth"),
    ("clutter", dict(resolution=-1.0), "clutter.resolution"),
    ("clutter", dict(max_tries=0), "clutter.max_tries"),
    ("clutter", dict(density=0.3), "clutter.density"),
    ("clutter", dict(colour=1), "unknown option"),
    ("rectangles", dict(resolution=0.0), "rectangles.resolution"),
    ("rectangles", dict(map_size=(0.1, 5.0), resolution=0.1), "rectangles.map_size"),
    ("headon", dict(speed=(0.9, 0.5)), "headon.speed"),
    ("headon", dict(spawn_x=(0.5, 3.0)), "headon.spawn_x"),
    ("headon", dict(length=20.0), "headon.length"),
    ("headon", dict(density=0.1), "headon.density"),
])
def test_options_are_validated(name, kw, match):
    with pytest.raises(ValueError, match=match):
        fam.check_family(name, P, **kw)


def test_headon_movers_come_straight_down_the_robots_line():
    """One disc per world, ahead of the robot on its start-goal line (within `offset`),
    moving back along it at a speed in range; open space on both sides; the meeting point
    lies between them."""
    o = fam.HEADON_DEFAULTS
    w, info = jax.device_get(fam.family_worlds("headon", jax.random.PRNGKey(3), 64, P))
    assert not np.asarray(w.occupancy).any() and np.asarray(w.occupancy).shape == (64, 20, 20)
    mask = np.asarray(w.dyn_mask)
    assert mask[:, 0].all() and not mask[:, 1:].any()
    start, goal = np.asarray(w.start), np.asarray(w.goal)
    pos, vel = np.asarray(w.dyn_pos)[:, 0], np.asarray(w.dyn_vel)[:, 0]
    np.testing.assert_allclose(goal[:, 1], start[:, 1])
    np.testing.assert_allclose(goal[:, 0] - start[:, 0], o["length"])
    assert np.all(np.abs(start[:, 1] - 5.0) <= o["lane"] / 2 + 1e-6)
    assert np.all(np.abs(pos[:, 1] - start[:, 1]) <= o["offset"] + 1e-6)
    assert np.all((pos[:, 0] >= o["spawn_x"][0]) & (pos[:, 0] <= o["spawn_x"][1]))
    speed = np.linalg.norm(vel, axis=1)
    assert np.all((speed >= 0.5 - 1e-6) & (speed <= 0.9 + 1e-6))
    heading = np.arctan2(vel[:, 1], vel[:, 0])
    assert np.all(np.abs(np.abs(heading) - np.pi) <= o["heading_jitter"] + 1e-5)
    cp = np.asarray(info["cross_point"])[:, 0]
    assert np.all((cp[:, 0] > start[:, 0]) & (cp[:, 0] < pos[:, 0]))
    assert np.asarray(info["feasible"]).all()
