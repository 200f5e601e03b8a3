"""The random world generator and world sets (atcm_jax.worldgen): start and goal free, obstacles
crossing the nominal path, density, and the flood-fill feasibility / shortest path against a
NumPy Dijkstra on random grids (including grids known to be infeasible)."""
from __future__ import annotations

import heapq
import math

import jax
import jax.numpy as jnp
import numpy as np
import pytest

from atcm_jax import Params, World
from atcm_jax import worldgen as wg
from worldgen import random_occupancy

P = Params()
N = 48


# ------------------------------------------------------------------------ NumPy oracle -----
def np_inflate(occ, r, clearance, sub=1):
    """Blocked robot-centre positions on the grid `sub` times finer than the cells."""
    h, w = occ.shape
    H, W = sub * (h - 1) + 1, sub * (w - 1) + 1
    out = np.zeros((H, W), bool)
    k = int(math.ceil(clearance / r)) + 1
    for b in range(H):
        for a in range(W):
            x, y = a / sub, b / sub                     # cell units
            for jy in range(int(y) - k, int(y) + k + 2):
                for jx in range(int(x) - k, int(x) + k + 2):
                    occupied = not (0 <= jy < h and 0 <= jx < w) or occ[jy, jx]
                    if not occupied:
                        continue
                    ex, ey = max(abs(x - jx) - 0.5, 0), max(abs(y - jy) - 0.5, 0)
                    if r * math.hypot(ex, ey) < clearance:
                        out[b, a] = True
    return out


def np_dijkstra(free, start):
    """8-connected, sqrt(2) diagonals, no corner cutting; start = (ix, iy)."""
    h, w = free.shape
    dist = np.full((h, w), np.inf)
    sx, sy = start
    if not free[sy, sx]:
        return dist
    dist[sy, sx] = 0.0
    pq = [(0.0, sx, sy)]
    while pq:
        d, x, y = heapq.heappop(pq)
        if d > dist[y, x]:
            continue
        for dx in (-1, 0, 1):
            for dy in (-1, 0, 1):
                if dx == dy == 0:
                    continue
                nx, ny = x + dx, y + dy
                if not (0 <= nx < w and 0 <= ny < h) or not free[ny, nx]:
                    continue
                if dx and dy and not (free[y, nx] and free[ny, x]):
                    continue
                nd = d + (math.sqrt(2) if dx and dy else 1.0)
                if nd < dist[ny, nx]:
                    dist[ny, nx] = nd
                    heapq.heappush(pq, (nd, nx, ny))
    return dist


# ------------------------------------------------------------------------ fixtures ---------
@pytest.fixture(scope="module")
def generated():
    worlds, info = jax.jit(lambda k: wg.random_worlds(k, N, P))(jax.random.PRNGKey(7))
    return jax.device_get(worlds), jax.device_get(info)


def one(worlds, i):
    return jax.tree_util.tree_map(lambda x: np.asarray(x[i]), worlds)


# ------------------------------------------------------------------------ generator --------
def test_start_goal_free_separated_and_feasible(generated):
    worlds, info = generated
    clearance = P.robot_radius + P.margin
    min_sep = 0.5 * P.resolution * math.hypot(19, 19)
    assert info["feasible"].mean() > 0.9
    for i in range(N):
        w = one(worlds, i)
        occ = w.occupancy
        fine = np_inflate(occ, P.resolution, clearance, sub=2)
        blocked = fine[::2, ::2]
        s = np.floor(w.start[:2] / P.resolution + 0.5).astype(int)
        g = np.floor(w.goal / P.resolution + 0.5).astype(int)
        np.testing.assert_allclose(w.start[:2], s * P.resolution, atol=1e-6)  # cell centres
        assert not blocked[s[1], s[0]], i
        World.from_grid(occ, 0.5, (0, 0), w.start, w.goal)       # valid for the public API
        sep = float(np.hypot(*(w.goal - w.start[:2])))
        assert abs(sep - info["start_goal_m"][i]) < 1e-5
        d = np_dijkstra(~fine, tuple(2 * s))[2 * g[1], 2 * g[0]] / 2
        assert bool(info["feasible"][i]) == (np.isfinite(d) and sep >= min_sep - 1e-6), i
        if info["feasible"][i]:
            assert not blocked[g[1], g[0]]
            assert abs(info["shortest_m"][i] - d * P.resolution) < 1e-4
        # start heading within 45 degrees of the goal direction
        err = (w.start[2] - math.atan2(*(w.goal - w.start[:2])[::-1]) + np.pi) % (2 * np.pi) - np.pi
        assert abs(err) <= math.pi / 4 + 1e-5


def test_density(generated):
    worlds, info = generated
    dens = np.asarray(worlds.occupancy).mean(axis=(1, 2))
    np.testing.assert_allclose(info["density"], dens, atol=1e-6)
    assert dens.min() >= 0.05 - 1e-6           # at least the lower target
    assert dens.max() <= 0.20 + 16 / 400 + 1e-6   # overshoot by at most one 4x4 rectangle
    assert dens.std() > 0.02                   # the target varies between worlds


def test_dynamic_obstacles_cross_the_nominal_path(generated):
    worlds, info = generated
    n_dyn = np.asarray(worlds.dyn_mask).sum(1)
    assert n_dyn.max() <= 4 and (n_dyn > 0).mean() > 0.6
    np.testing.assert_array_equal(n_dyn, info["n_dynamic"])
    kinds = set()
    for i in range(N):
        w = one(worlds, i)
        a, b = w.start[:2], w.goal
        for k in np.nonzero(w.dyn_mask)[0]:
            kinds.add(int(w.dyn_kind[k]))
            tc, t_on = info["cross_time"][i, k], w.dyn_t_on[k]
            assert 0 <= t_on <= tc + 1e-6
            at = w.dyn_pos[k] + w.dyn_vel[k] * (tc - t_on)
            np.testing.assert_allclose(at, info["cross_point"][i, k], atol=1e-4)
            # the crossing point is on the segment start -> goal, between 20 % and 80 %
            u = np.dot(at - a, b - a) / np.dot(b - a, b - a)
            assert 0.2 - 1e-4 <= u <= 0.8 + 1e-4
            assert np.linalg.norm(a + u * (b - a) - at) < 1e-4
            speed = np.hypot(*w.dyn_vel[k])
            assert 0.2 - 1e-5 <= speed <= 0.8 + 1e-5
            assert np.all((w.dyn_size[k] >= 0.15 - 1e-6) & (w.dyn_size[k] <= 0.4 + 1e-6))
            assert w.dyn_t_off[k] > tc - 1e-4     # it vanishes (clip_movers) after P
            # it does not start on the robot's nominal position
            seg = np.linalg.norm(b - a)
            robot = a + min(P.v_max * t_on, seg) * (b - a) / seg
            ext = np.hypot(*w.dyn_size[k]) if w.dyn_kind[k] else w.dyn_size[k, 0]
            assert np.linalg.norm(w.dyn_pos[k] - robot) >= P.robot_radius + ext + 0.5 - 1e-5
        spd = np.hypot(w.dyn_vel[:, 0], w.dyn_vel[:, 1])[w.dyn_mask]
        if len(spd):
            assert abs(info["mean_speed"][i] - spd.mean()) < 1e-5
        else:
            assert np.isnan(info["mean_speed"][i])
    assert kinds == {0, 1}


def np_touches(occ, r, z, kind, size, grow=0.0):
    """Whether the footprint at centre z meets an occupied cell or the outside (NumPy)."""
    h, w = occ.shape
    ext = (math.hypot(*size) if kind else size[0]) + grow
    lo = np.floor((z - ext) / r + 0.5).astype(int) - 1
    hi = np.floor((z + ext) / r + 0.5).astype(int) + 1
    for iy in range(lo[1], hi[1] + 1):
        for ix in range(lo[0], hi[0] + 1):
            if 0 <= ix < w and 0 <= iy < h and not occ[iy, ix]:
                continue
            g = np.abs(z - np.array([ix * r, iy * r])) - r / 2
            if kind and np.all(g < size + grow):
                return True
            if not kind and math.hypot(*np.maximum(g, 0)) < size[0] + grow:
                return True
    return False


def test_movers_keep_out_of_walls(generated):
    """clip_movers (default): an obstacle exists only while its footprint is clear of the
    static map (every 0.05 s of its life), and where it vanishes its track meets a wall
    within a piece (r = 0.5 m) on; with clip_movers=False the same key gives the same static
    world and obstacles that pass through walls."""
    worlds, info = generated
    through = jax.device_get(jax.jit(lambda k: wg.random_worlds(k, N, P, clip_movers=False))(
        jax.random.PRNGKey(7))[0])
    np.testing.assert_array_equal(through.occupancy, worlds.occupancy)
    np.testing.assert_array_equal(through.start, worlds.start)
    r = P.resolution
    ds = max(r, wg.TRACK_PIECE_M)
    n_in_wall = n_samples = 0
    for i in range(N):
        w, o = one(worlds, i), one(through, i)
        for k in np.nonzero(o.dyn_mask)[0]:
            for t in np.arange(o.dyn_t_on[k], o.dyn_t_on[k] + 20.0, 0.25):
                z = o.dyn_pos[k] + o.dyn_vel[k] * (t - o.dyn_t_on[k])
                n_samples += 1
                n_in_wall += np_touches(o.occupancy, r, z, o.dyn_kind[k], o.dyn_size[k])
        for k in np.nonzero(w.dyn_mask)[0]:
            kind, size, speed = w.dyn_kind[k], w.dyn_size[k], np.hypot(*w.dyn_vel[k])
            t_off = w.dyn_t_off[k]
            assert np.isfinite(t_off)             # the map's edge ends every track
            for t in np.arange(w.dyn_t_on[k], t_off, 0.05):
                z = w.dyn_pos[k] + w.dyn_vel[k] * (t - w.dyn_t_on[k])
                assert not np_touches(w.occupancy, r, z, kind, size - 1e-4), (i, k, t)
            after = [w.dyn_pos[k] + w.dyn_vel[k] * (t_off + s / speed - w.dyn_t_on[k])
                     for s in np.linspace(0, ds, 101)]
            assert any(np_touches(w.occupancy, r, z, kind, size, grow=1e-2) for z in after)
    assert n_in_wall > 0.3 * n_samples           # unclipped, they do pass through walls
    # the slots keep their obstacles: retried draws make up for those a wall would drop
    assert worlds.dyn_mask.sum() >= 0.9 * through.dyn_mask.sum()


def test_world_info_matches_generator(generated):
    worlds, info = generated
    wi = jax.device_get(jax.jit(jax.vmap(lambda w: wg.world_info(w, P)))(worlds))
    for k in ("feasible", "shortest_m", "density", "n_dynamic", "start_goal_m"):
        np.testing.assert_array_equal(wi[k], info[k], err_msg=k)


def test_options_are_validated():
    with pytest.raises(ValueError, match="unknown option"):
        wg.check_kwargs(P, colour="red")
    with pytest.raises(ValueError, match="density"):
        wg.check_kwargs(P, density=(0.3, 0.1))
    with pytest.raises(ValueError, match="max_dynamic"):
        wg.check_kwargs(P, n_dynamic=(0, 9))
    with pytest.raises(ValueError, match="speed"):
        wg.check_kwargs(P, speed=0.0)
    with pytest.raises(ValueError, match="clip_movers"):
        wg.check_kwargs(P, clip_movers="yes")


# ------------------------------------------------------------------------ feasibility ------
def _grids():
    rng = np.random.default_rng(11)
    grids = []
    for i in range(30):
        dens = (0.05, 0.15, 0.25, 0.35, 0.45)[i % 5]
        grids.append(random_occupancy(rng, (20, 20), dens))
    wall = np.zeros((20, 20), bool)
    wall[:, 9] = True                          # a full wall: left and right disconnected
    grids.append(wall)
    slit = np.zeros((20, 20), bool)
    slit[:, 9] = True
    slit[10, 9] = False                        # a one-cell gap: too narrow when inflated
    grids.append(slit)
    two = np.zeros((20, 20), bool)
    two[:, 9] = True
    two[9:11, 9] = False                       # two cells (1 m): the robot fits
    grids.append(two)
    gap = np.zeros((20, 20), bool)
    gap[:, 9] = True
    gap[9:12, 9] = False                       # three cells: passable
    grids.append(gap)
    diag = np.zeros((20, 20), bool)
    for k in range(20):
        diag[k, 19 - k] = True                 # a diagonal wall of cells touching by corners
    grids.append(diag)
    return grids


@pytest.mark.parametrize("sub", [1, 2])
def test_grid_distance_and_feasibility_vs_numpy_dijkstra(sub):
    grids = _grids()
    r, clearance = 0.5, 0.3
    starts = np.array([[2, 2 + (i % 10)] for i in range(len(grids))], np.int32) * sub
    inf = jax.jit(jax.vmap(lambda o: wg.inflate(o, r, clearance, sub=sub)))
    dist = jax.jit(jax.vmap(wg.grid_distance))
    blocked_all = np.asarray(inf(jnp.asarray(np.stack(grids))))
    got = np.asarray(dist(jnp.asarray(~blocked_all), jnp.asarray(starts)))
    n_inf = 0
    for g, s, b, d in zip(grids, starts, blocked_all, got):
        blocked = np_inflate(g, r, clearance, sub)
        np.testing.assert_array_equal(b, blocked)
        want = np_dijkstra(~blocked, tuple(s))
        np.testing.assert_array_equal(np.isfinite(d), np.isfinite(want))
        fin = np.isfinite(want)
        np.testing.assert_allclose(d[fin], want[fin], atol=1e-4)
        n_inf += int(np.any(~fin & ~blocked))
    assert n_inf >= 5                          # some grids have unreachable free positions
    # the known cases: the wall, the 1-cell slit and the corner-touching diagonal cut the map
    # in two; the 3-cell gap does not; the 2-cell (1 m) gap is open only on the finer grid
    for k, cut in ((-5, True), (-4, True), (-3, sub == 1), (-2, False), (-1, True)):
        assert np.isinf(got[k][10 * sub, 15 * sub]) == cut, k


def test_world_info_infeasible_worlds():
    occ = np.zeros((20, 20), bool)
    occ[:, 10] = True
    w_cut = World.from_grid(occ, 0.5, (0, 0), (1.0, 5.0, 0.0), (9.0, 5.0))
    w_ok = World.from_grid(np.zeros((20, 20), bool), 0.5, (0, 0), (1.0, 5.0, 0.0), (9.0, 5.0))
    w_near = World.from_grid(np.zeros((20, 20), bool), 0.5, (0, 0), (1.0, 5.0, 0.0), (2.0, 5.0))
    info = jax.device_get(jax.vmap(lambda w: wg.world_info(w, P))(
        World.stack([w_cut, w_ok, w_near])))
    assert info["feasible"].tolist() == [False, True, False]      # cut; fine; too close
    assert np.isinf(info["shortest_m"][0]) and abs(info["shortest_m"][1] - 8.0) < 1e-5
    assert abs(info["shortest_m"][2] - 1.0) < 1e-5


# ------------------------------------------------------------------------ files ------------
def test_world_sets_save_load(tmp_path, generated):
    worlds, _ = generated
    batch = jax.tree_util.tree_map(lambda x: x[:3], worlds)
    wg.save_worlds(tmp_path / "set.npz", batch)
    back = wg.load_worlds(tmp_path / "set.npz", P)
    for k in wg.WORLD_FIELDS:
        np.testing.assert_array_equal(np.asarray(getattr(back, k)), np.asarray(getattr(batch, k)))
    # a directory of ROS maps
    d = tmp_path / "maps"
    d.mkdir()
    for i in range(3):
        World.from_grid(**_from(one(worlds, i))).save(d / f"m{i}.yaml")
    maps = wg.load_worlds(d, P)
    assert maps.occupancy.shape == (3, 20, 20)
    np.testing.assert_array_equal(np.asarray(maps.occupancy), np.asarray(batch.occupancy))
    np.testing.assert_allclose(np.asarray(maps.goal), np.asarray(batch.goal))
    np.testing.assert_array_equal(np.asarray(maps.dyn_mask), np.asarray(batch.dyn_mask))
    assert wg.world_source_id(d) != wg.world_source_id(tmp_path / "set.npz")
    before = wg.world_source_id(d)
    World.from_grid(**_from(one(worlds, 4))).save(d / "m1.yaml")
    assert wg.world_source_id(d) != before     # content changes change the identity
    # single world files are a set of one
    World.from_grid(**_from(one(worlds, 0))).save(tmp_path / "w.npz")
    assert wg.load_worlds(tmp_path / "w.npz", P).occupancy.shape == (1, 20, 20)


def _from(w):
    return dict(occupancy=w.occupancy, resolution=float(w.resolution), origin=w.origin,
                start=w.start, goal=w.goal, dynamic=World.dynamic_list(
                    jax.tree_util.tree_map(jnp.asarray, w)), max_dynamic=P.max_dynamic)


def test_world_set_errors(tmp_path):
    with pytest.raises(ValueError, match="does not exist"):
        wg.load_worlds(tmp_path / "nope", P)
    (tmp_path / "empty").mkdir()
    with pytest.raises(ValueError, match="no .yaml maps"):
        wg.load_worlds(tmp_path / "empty", P)
    (tmp_path / "bad.npz").write_bytes(b"not a zip")
    with pytest.raises(ValueError, match="unreadable"):
        wg.load_worlds(tmp_path / "bad.npz", P)
    d = tmp_path / "mixed"
    d.mkdir()
    World.from_grid(np.zeros((20, 20), bool), 0.5, (0, 0), (1, 1, 0), (8, 8)).save(d / "a.yaml")
    World.from_grid(np.zeros((10, 10), bool), 0.5, (0, 0), (1, 1, 0), (4, 4)).save(d / "b.yaml")
    with pytest.raises(ValueError, match="different grid shapes"):
        wg.load_worlds(d, P)


def test_grid_distance_stops_early_with_the_exact_target_value():
    """`target_cell`: the sweeps stop once the target's distance is final; its value is the
    full relaxation's, on random grids (reachable or not)."""
    import jax.numpy as jnp
    from atcm_jax.worldgen import grid_distance
    rng = np.random.default_rng(5)
    for _ in range(12):
        free = jnp.asarray(rng.random((23, 31)) > 0.3)
        s = jnp.asarray(rng.integers(0, (31, 23)), jnp.int32)
        t = jnp.asarray(rng.integers(0, (31, 23)), jnp.int32)
        full = np.asarray(grid_distance(free, s))
        early = np.asarray(grid_distance(free, s, target_cell=t))
        assert early[int(t[1]), int(t[0])] == full[int(t[1]), int(t[0])]
