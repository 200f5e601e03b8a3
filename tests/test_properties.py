"""Property tests over random worlds (issue 8), drawn with the strategies of atcm_jax.testing.

Every example is a batch: hypothesis draws integer seeds, the jitted, vmapped JAX functions
turn them into 64 worlds (16 episodes for the closed loop) at once, and the checks run in
NumPy on the results. Shapes are fixed, so each function compiles once for the whole file.

Which float leaves may be +inf (everything else must be finite, and nothing may be NaN):
  * ``State.min_clear_dynamic``: +inf while no dynamic obstacle has been present;
  * scan ranges: +inf where a beam has no return within range (NaN only for dropped beams,
    which never leave the scanner: they are not in the state or the trajectory).
"""
from __future__ import annotations

import os
import threading

import chex
import jax
import jax.numpy as jnp
import numpy as np
import pytest
from hypothesis import HealthCheck, given, settings
from hypothesis import strategies as st

from atcm_jax import Params, scan, scan_batch
from atcm_jax import classification as cls
from atcm_jax import testing as T
from atcm_jax.clustering import cluster_scan
from atcm_jax.step import COLLISION, RUNNING, rollout, rollout_batch
from atcm_jax.world import BOX

P = Params()
N_WORLDS = 64          # worlds per example (perception tests)
N_EP = 16              # episodes per batched rollout
STEPS = 150            # control steps per episode (as the debug-nans test: one compile)

#: ATCM_PROPERTY_SCALE=10 runs ten times as many examples (a longer, nightly-style search)
SCALE = max(1, int(os.environ.get("ATCM_PROPERTY_SCALE", "1")))
FAST = settings(max_examples=3 * SCALE, deadline=None, derandomize=False,
                suppress_health_check=[HealthCheck.too_slow, HealthCheck.data_too_large])
SLOW = settings(FAST, max_examples=1 * SCALE)   # each example is a batch of 16 episodes


def _np(tree):
    return jax.tree_util.tree_map(np.asarray, jax.device_get(tree))


def _one(tree, i):
    return jax.tree_util.tree_map(lambda x: x[i], tree)


# ------------------------------------------------------------------ compile ahead ----------
# The closed-loop tests need two compiled rollouts (batched and single: ~15 s of CPU each);
# the perception tests before them compile only small functions. So when closed-loop tests
# are selected, the rollouts compile in a background thread (XLA compiles without the GIL)
# while the perception tests run on the other core. AOT `lower().compile()` fills the same
# caches as a call with these shapes (checked: the first call then takes < 0.1 s).
_CLOSED_LOOP_TESTS = ("test_final_state_does_not_depend_on_the_batch",
                      "test_step_vmap_equals_loop",
                      "test_robot_never_ends_inside_an_obstacle_unreported",
                      "test_no_nan_in_state_or_metrics_with_beams_dropped")
_ahead: dict = {}


def _compile_closed_loop():
    ws = jax.eval_shape(lambda s: T.world_generator(P)(s)[0],
                        jax.ShapeDtypeStruct((N_WORLDS,), jnp.int32))

    def sds(shape, a):
        return jax.ShapeDtypeStruct(shape, a.dtype, weak_type=a.weak_type)

    batch = jax.tree_util.tree_map(lambda a: sds((N_EP,) + a.shape[1:], a), ws)
    one = jax.tree_util.tree_map(lambda a: sds(a.shape[1:], a), ws)
    keys = jax.ShapeDtypeStruct((N_EP, 2), jnp.uint32)
    rollout_batch.lower(batch, P, keys, STEPS, True).compile()
    rollout.lower(one, P, jax.ShapeDtypeStruct((2,), jnp.uint32), num_steps=STEPS,
                  record=True).compile()


@pytest.fixture(scope="module", autouse=True)
def _compile_ahead(request):
    here = [it.name for it in request.session.items if it.module is request.module]
    if any(n in _CLOSED_LOOP_TESTS for n in here):
        def run():
            try:
                _compile_closed_loop()
            except Exception as e:          # the tests then compile as usual
                _ahead["error"] = e
        _ahead["thread"] = threading.Thread(target=run, daemon=True)
        _ahead["thread"].start()
    yield
    _await_compiled()


def _await_compiled():
    th = _ahead.pop("thread", None)
    if th is not None:
        th.join()


# ================================================================== scanner ==============
def _dyn_state(w, t):
    """Centres [D, 2] and presence [D] of the dynamic obstacles of one (NumPy) world at t."""
    c = w.dyn_pos + w.dyn_vel * (t - w.dyn_t_on)[:, None]
    present = w.dyn_mask & (w.dyn_t_on <= t) & (t < w.dyn_t_off)
    return c, present


def _occupied_cells(w, ix, iy):
    h, wd = w.occupancy.shape
    inside = (ix >= 0) & (ix < wd) & (iy >= 0) & (iy < h)
    return ~inside | w.occupancy[np.clip(iy, 0, h - 1), np.clip(ix, 0, wd - 1)]


def _inside_something(w, t, xy, tol):
    """bool [...]: xy lies deeper than `tol` (m) inside an occupied cell, outside the map, or
    inside a present dynamic obstacle at time t."""
    r = float(w.resolution)
    u = (xy[..., 0] - w.origin[0]) / r + 0.5
    v = (xy[..., 1] - w.origin[1]) / r + 0.5
    fu, fv = u - np.floor(u), v - np.floor(v)
    e = tol / r
    deep = (fu > e) & (fu < 1 - e) & (fv > e) & (fv < 1 - e)
    inside = deep & _occupied_cells(w, np.floor(u).astype(int), np.floor(v).astype(int))
    c, present = _dyn_state(w, t)
    for k in np.nonzero(present)[0]:
        d = xy - c[k]
        hx, hy = w.dyn_size[k]
        if int(w.dyn_kind[k]) == BOX:
            inside |= (np.abs(d[..., 0]) < hx - tol) & (np.abs(d[..., 1]) < hy - tol)
        else:
            inside |= np.hypot(d[..., 0], d[..., 1]) < hx - tol
    return inside


def _check_scan(w, pose, t, ranges, hit, params, tol=2e-3):
    """SPEC §2 on one scan: ranges in (0, rho_max] or +inf, hit ids consistent, every finite
    static hit on the boundary of an occupied cell (or the map border), every dynamic hit on
    the boundary of that obstacle at time t, and nothing crossed before the hit."""
    r = float(w.resolution)
    rho_max = params.scan_cells * r
    fin = np.isfinite(ranges)
    assert not np.isnan(ranges).any()
    assert np.all(ranges[fin] > 0), ranges[fin].min()
    assert np.all(ranges[fin] <= rho_max * (1 + 1e-6))
    assert np.all(np.isposinf(ranges[~fin]))
    np.testing.assert_array_equal(hit == -1, ~fin)
    assert np.all((hit >= -1) & (hit <= w.dyn_mask.shape[0]))
    ang = pose[2] + np.deg2rad(params.fov_start_deg + params.beam_step_deg
                               * np.arange(params.n_beams))
    d = np.stack([np.cos(ang), np.sin(ang)], -1)
    p = pose[None, :2] + np.where(fin, ranges, 0.0)[:, None] * d

    # static hits: on an edge of an occupied cell (cells outside the map are occupied)
    st_hit = hit == 0
    u = (p[:, 0] - w.origin[0]) / r + 0.5
    v = (p[:, 1] - w.origin[1]) / r + 0.5
    e = tol / r
    on_edge = (np.abs(u - np.round(u)) < e) | (np.abs(v - np.round(v)) < e)
    touch = np.zeros_like(st_hit)
    for du in (-e, e):
        for dv in (-e, e):
            touch |= _occupied_cells(w, np.floor(u + du).astype(int), np.floor(v + dv).astype(int))
    bad = st_hit & ~(on_edge & touch)
    assert not bad.any(), f"static hits off any occupied cell edge: beams {np.nonzero(bad)[0]}"

    # dynamic hits: on the disc circle / box boundary of obstacle k at time t
    c, present = _dyn_state(w, t)
    for i in np.nonzero(hit > 0)[0]:
        k = hit[i] - 1
        assert present[k], (i, k)
        q = p[i] - c[k]
        hx, hy = w.dyn_size[k]
        if int(w.dyn_kind[k]) == BOX:
            gap = max(abs(q[0]) - hx, abs(q[1]) - hy)
        else:
            gap = np.hypot(*q) - hx
        assert abs(gap) < tol, (i, k, gap)

    # the first thing met: no sample before the hit (or up to rho_max) is inside anything
    end = np.where(fin, ranges - tol, rho_max)
    s = np.linspace(0.0, 1.0, 160)[None, :] * end[:, None]                    # [N, S]
    pts = pose[None, None, :2] + s[..., None] * d[:, None, :]
    crossed = _inside_something(w, t, pts, tol).any(axis=1)
    assert not crossed.any(), f"beams pass through an obstacle: {np.nonzero(crossed)[0]}"


@FAST
@given(T.scans(N_WORLDS, P, dropout=0.0))
def test_scan_ranges_and_hits_lie_on_obstacle_boundaries(sample):
    scene, s = _np(sample)
    assert scene.ok.mean() > 0.9                      # free poses found (start pose otherwise)
    for i in np.nonzero(scene.ok)[0]:
        w = _one(scene.world, i)
        _check_scan(w, scene.pose[i].astype(np.float64), float(scene.t[i]),
                    s.ranges[i].astype(np.float64), s.hit[i], P)


@FAST
@given(T.scenes(N_WORLDS, P), T.seeds, st.floats(0.0, 0.4), st.floats(0.0, 0.05))
def test_scan_vmap_equals_loop_and_dropout_only_drops(scene, seed, dropout, noise):
    """scan_batch (vmap) = a loop of scan, with noise and dropout keys; dropped beams are NaN,
    the others are the noisy scan's, hit ids are the clean ground truth."""
    p = P.replace(dropout=dropout, noise_std=noise)
    keys = jax.random.split(jax.random.PRNGKey(seed), N_WORLDS)
    batch = _np(scan_batch(scene.world, scene.pose, scene.t, p, keys))
    clean = _np(scan_batch(scene.world, scene.pose, scene.t, P, keys))
    for i in range(0, N_WORLDS, 4):
        one = _np(scan(_one(scene.world, i), scene.pose[i], scene.t[i], p, key=keys[i]))
        # Equal up to float rounding, not bit for bit: XLA:CPU evaluates the beams in 8-wide
        # AVX2/FMA loops, and the 361st beam of a lone scan falls in the scalar remainder
        # (contracted differently); the batch [B, 361] has no remainder when 8 | B. Measured:
        # 1 beam in ~6 scans differs by a few ulps; never with n_beams % 8 == 0 or
        # XLA_FLAGS=--xla_cpu_max_isa=SSE4_2. Hit ids, NaN and inf positions agree exactly.
        np.testing.assert_array_equal(one.hit, batch.hit[i])
        np.testing.assert_array_equal(np.isnan(one.ranges), np.isnan(batch.ranges[i]))
        np.testing.assert_allclose(one.ranges, batch.ranges[i], rtol=2e-6, atol=0)
    dropped = np.isnan(batch.ranges)
    np.testing.assert_array_equal(batch.hit, clean.hit)
    np.testing.assert_array_equal(np.isinf(batch.ranges), np.isinf(clean.ranges) & ~dropped)
    assert abs(dropped.mean() - dropout) < 0.02        # 23k beams: sd of the rate < 0.004
    kept = ~dropped & np.isfinite(clean.ranges)
    err = np.abs(batch.ranges[kept] - clean.ranges[kept])
    assert np.all(err <= 6 * noise + 1e-6)             # Gaussian noise, 6 sigma
    if noise == 0:
        assert np.all(err == 0)


# ================================================================== clustering ===========
_cluster_fns = {}


def _cluster_fn(params):
    key = params.max_clusters
    if key not in _cluster_fns:
        _cluster_fns[key] = jax.jit(jax.vmap(cluster_scan, in_axes=(0, 0, 0, 0, None)))
    return _cluster_fns[key]


def _breaks(rho, valid, params, rel=1e-4):
    """Eq. 3 in float64: (break, ambiguous) per beam (for consecutive valid beams only)."""
    dphi = np.deg2rad(params.beam_step_deg)
    prev = np.concatenate([rho[:1], rho[:-1]])
    gap = np.sqrt((rho - prev) ** 2 + 4 * rho * prev * np.sin(dphi / 2) ** 2)
    theta = params.lam * rho * np.sin(dphi) + params.theta0
    pair = valid & np.concatenate([[False], valid[:-1]])
    amb = pair & (np.abs(gap - theta) <= rel * np.maximum(theta, 1e-2) + 1e-6)
    return pair & (gap > theta), amb


def _check_clusters(ranges, c, params):
    N, K = params.n_beams, params.max_clusters
    r = float(c.resolution)
    valid = np.isfinite(ranges) & (ranges < params.rw * r)
    np.testing.assert_array_equal(c.valid, valid)
    cid = c.beam_cluster
    assert np.all((cid >= -1) & (cid < K))
    assert np.all(cid[~valid] == -1), "an invalid beam is in a cluster"
    n_kept = int(c.mask.sum())
    np.testing.assert_array_equal(c.mask, np.arange(K) < n_kept)   # slots 0..n-1 in use
    rho = np.where(valid, ranges, 0.0).astype(np.float64)
    brk, amb = _breaks(rho, valid, params)
    firsts, sizes = [], []
    for k in range(n_kept):
        idx = np.nonzero(cid == k)[0]
        assert idx.size > 0
        a, b = idx[0], idx[-1]
        assert b - a + 1 == idx.size, f"cluster {k} is not a contiguous run of beams"
        assert c.n_points[k] == idx.size and idx.size >= params.min_points
        # a maximal run of Eq. 3: no break inside, a break (or an invalid beam) at both ends
        assert not (brk[a + 1:b + 1] & ~amb[a + 1:b + 1]).any(), f"cluster {k} spans a break"
        if a > 0 and valid[a - 1]:
            assert brk[a] or amb[a], f"cluster {k} could extend to beam {a - 1}"
        if b + 1 < N and valid[b + 1]:
            assert brk[b + 1] or amb[b + 1], f"cluster {k} could extend to beam {b + 1}"
        assert np.all(c.bbox[k, [0, 2]] <= c.point_cell[idx].min(0))
        assert np.all(c.bbox[k, [1, 3]] >= c.point_cell[idx].max(0))
        firsts.append(a)
        sizes.append(idx.size)
    assert firsts == sorted(firsts), "clusters are not in beam order"
    assert int(c.n_points.sum()) == int((cid >= 0).sum())
    assert not (c.n_points[~c.mask] != 0).any()
    chex.assert_tree_all_finite((c.center, c.radius))

    # beams outside every kept cluster: runs too small (< min_points) or overflowed (> K)
    free = valid & (cid == -1)
    if (amb & free).any():
        return False                                  # a tie of Eq. 3: count not decidable
    starts = free & (brk | ~np.concatenate([[False], free[:-1]]))
    run_id = np.cumsum(starts) - 1
    run_sizes = np.bincount(run_id[free], minlength=int(starts.sum())) if free.any() else []
    # a free run must not be the continuation of a kept cluster
    for i in np.nonzero(starts)[0]:
        if i > 0 and valid[i - 1] and cid[i - 1] >= 0:
            assert brk[i], f"beam {i} continues cluster {cid[i - 1]} but is unclustered"
    big = [s for s in run_sizes if s >= params.min_points]
    assert int(c.overflow) == len(big), (int(c.overflow), len(big))
    if big:
        assert n_kept == K and max(big) <= min(sizes), "overflow dropped a larger cluster"
    return True


def _cluster_test(sample, cparams):
    scene, s = sample
    c = _np(_cluster_fn(cparams)(s.ranges, scene.pose, scene.world.origin,
                                 scene.world.resolution, cparams))
    ranges = np.asarray(s.ranges)
    decided = 0
    for i in range(N_WORLDS):
        decided += _check_clusters(ranges[i], _one(c, i), cparams)
    # Near lam = 2 sin(dphi/2) / sin(dphi) (~1.00001) with theta0 ~ 0, Eq. 3's threshold equals
    # the gap between neighbouring returns of a wall at constant range to within float32
    # rounding, so most scans hold a tie and cannot be decided (CI drew lam=1, theta0=0).
    dphi = np.deg2rad(cparams.beam_step_deg)
    tie = (abs(float(cparams.lam) - 2 * np.sin(dphi / 2) / np.sin(dphi)) < 2e-3
           and float(cparams.theta0) < 1e-3)
    if not tie:
        assert decided >= N_WORLDS // 2
    return c


@FAST
@given(T.scans(N_WORLDS, P, dropout=(0.0, 0.3), noise_std=(0.0, 0.01)),
       T.params_sets(P.replace(max_clusters=8), vary=("lam", "theta0", "min_points")))
def test_clusters_partition_valid_beams_in_order_small_k(sample, cparams):
    """K = 8: overflow is common (walls fragment), and must be accounted for exactly."""
    _cluster_test(sample, cparams)


@FAST
@given(T.scans(N_WORLDS, P, dropout=(0.0, 0.3), noise_std=(0.0, 0.01)),
       T.params_sets(P, vary=("lam", "theta0", "min_points")))
def test_clusters_partition_valid_beams_in_order(sample, cparams):
    _cluster_test(sample, cparams)


# ================================================================== classification =======
def _still(world, pose, key, params, n_scans):
    """Perceive `n_scans` times from one pose (robot at rest): labels ``[n_scans, K]``."""
    def body(hist, k):
        s = scan(world, pose, 0.0, params, key=k)
        c = cluster_scan(s.ranges, pose, world.origin, world.resolution, params)
        perc, ok = cls.classify_from_history(c, hist, params)
        return cls.history_push(hist, c, perc), (perc.label, ok)

    _, out = jax.lax.scan(body, cls.history_init(params), jax.random.split(key, n_scans))
    return out


_still_batch = jax.jit(jax.vmap(_still, in_axes=(0, 0, 0, None, None)), static_argnums=4)

_CLASSIFY_FIELDS = ("lam", "theta0", "min_points", "gamma_delta", "gamma_eta", "theta_s1",
                    "theta_s2", "theta_delta", "theta_xi", "T")


@FAST
@given(T.scenes(N_WORLDS, P), T.seeds, T.params_sets(P, vary=_CLASSIFY_FIELDS))
def test_static_world_labels_stay_static_or_new_for_a_robot_at_rest(scene, seed, params):
    """Clean scans (classification parameters drawn). With beams dropped or range noise the
    paper's test can call a static cluster dynamic now and then (a cell hit by one beam that
    was dropped in the comparison scan has xi = 0): measured 0.05 % of the cluster labels at
    dropout 0.2 and 0.16 % at noise 0.01 m, robot at rest, 64 x 3 worlds."""
    world = scene.world.replace(dyn_mask=jnp.zeros_like(scene.world.dyn_mask))  # static world
    keys = jax.random.split(jax.random.PRNGKey(seed), N_WORLDS)
    n = P.history_len + 4
    labels, has_prev = _np(_still_batch(world, scene.pose, keys, params, n))
    assert not (labels == cls.DYNAMIC).any(), np.argwhere(labels == cls.DYNAMIC)[:5]
    assert np.all(np.isin(labels, (cls.STATIC, cls.NEW, cls.NONE)))
    # without a comparison scan every cluster is new
    first = labels[:, ~has_prev[0]]
    assert np.all((first == cls.NEW) | (first == cls.NONE))


# ================================================================== closed loop ==========
_CLOSED_LOOP_FIELDS = T.DEFAULT_VARY + ("max_steps",)
_LOOP_PARAMS = T.params_sets(P, vary=_CLOSED_LOOP_FIELDS,
                             ranges={"max_steps": (40, STEPS + 20), "dropout": (0.0, 0.2)})
_episodes = st.tuples(T.world_batches(N_WORLDS, P), st.lists(T.seeds, min_size=N_WORLDS,
                                                             max_size=N_WORLDS))


def _keys(seeds):
    return jax.vmap(jax.random.PRNGKey)(jnp.asarray(seeds, jnp.int32))


def _take(tree, idx):
    return jax.tree_util.tree_map(lambda x: x[jnp.asarray(idx)], tree)


@SLOW
@given(_episodes, _LOOP_PARAMS, st.randoms(use_true_random=False))
def test_final_state_does_not_depend_on_the_batch(episodes, params, rnd):
    """The same (world, key) ends in the same state in batches of different composition, and
    alone (unbatched)."""
    _await_compiled()
    worlds, seeds = episodes
    keys = _keys(seeds)
    a = list(range(N_EP))
    b = rnd.sample(a, N_EP // 2) + list(range(N_EP, N_WORLDS))[:N_EP // 2]   # shuffled + new
    fa, _ = rollout_batch(_take(worlds, a), params, keys[np.asarray(a)], STEPS, True)
    fb, _ = rollout_batch(_take(worlds, b), params, keys[np.asarray(b)], STEPS, True)
    fa, fb = _np(fa), _np(fb)
    for j, i in enumerate(b[:N_EP // 2]):
        chex.assert_trees_all_equal(_one(fa, i), _one(fb, j))
    for i in rnd.sample(a, 1):
        f1, _ = rollout(_one(worlds, i), params, keys[i], num_steps=STEPS, record=True)
        chex.assert_trees_all_equal(_np(f1), _one(fa, i))


@SLOW
@given(_episodes, _LOOP_PARAMS, st.randoms(use_true_random=False))
def test_step_vmap_equals_loop(episodes, params, rnd):
    """Every step's record of a batched rollout (vmap of the step) equals that of the episode
    run alone (the unbatched step in a loop)."""
    _await_compiled()
    worlds, seeds = episodes
    keys = _keys(seeds)
    final, traj = _np(rollout_batch(_take(worlds, range(N_EP)), params, keys[:N_EP], STEPS,
                                    True))
    for i in rnd.sample(range(N_EP), 3):
        f1, t1 = _np(rollout(_one(worlds, i), params, keys[i], num_steps=STEPS, record=True))
        chex.assert_trees_all_equal(t1, _one(traj, i))
        chex.assert_trees_all_equal(f1, _one(final, i))


def _true_clearance(w, xy, t):
    """Distance (m) from each point xy [S, 2] at times t [S] to the nearest occupied cell (a
    closed square), the outside of the map, or a present dynamic obstacle (brute force)."""
    r = float(w.resolution)
    h, wd = w.occupancy.shape
    iy, ix = np.nonzero(w.occupancy)
    centres = w.origin[None, :] + np.stack([ix, iy], 1) * r                 # [C, 2]
    d = np.full(len(xy), np.inf)
    if len(centres):
        gap = np.maximum(np.abs(xy[:, None, :] - centres[None]) - r / 2, 0.0)
        d = np.min(np.hypot(gap[..., 0], gap[..., 1]), axis=1)
    lo = w.origin - r / 2
    hi = w.origin + (np.array([wd, h]) - 0.5) * r
    border = np.min(np.concatenate([xy - lo, hi - xy], 1), axis=1)
    d = np.minimum(d, np.maximum(border, 0.0))
    for k in np.nonzero(w.dyn_mask)[0]:
        c = w.dyn_pos[k] + w.dyn_vel[k] * (t - w.dyn_t_on[k])[:, None]
        present = (w.dyn_t_on[k] <= t) & (t < w.dyn_t_off[k])
        q = xy - c
        if int(w.dyn_kind[k]) == BOX:
            g = np.maximum(np.abs(q) - w.dyn_size[k], 0.0)
            dk = np.hypot(g[:, 0], g[:, 1])
        else:
            dk = np.hypot(q[:, 0], q[:, 1]) - w.dyn_size[k, 0]
        d = np.minimum(d, np.where(present, dk, np.inf))
    return d


@SLOW
@given(_episodes, _LOOP_PARAMS)
def test_robot_never_ends_inside_an_obstacle_unreported(episodes, params):
    _await_compiled()
    worlds, seeds = episodes
    keys = _keys(seeds)
    ws = _take(worlds, range(N_EP))
    final, traj = _np(rollout_batch(ws, params, keys[:N_EP], STEPS, True))
    ws = _np(ws)
    R = params.robot_radius
    for i in range(N_EP):
        w = _one(ws, i)
        n = int(traj.active[i].sum())
        t1 = traj.t[i, :n].astype(np.float64) + params.dt
        d = _true_clearance(w, traj.new_pose[i, :n, :2].astype(np.float64), t1)
        inside = d < R - 1e-4
        if inside.any():
            s = int(np.argmax(inside))
            assert traj.outcome[i, s] == COLLISION, (i, s, d[s])
            assert s == n - 1 and final.outcome[i] == COLLISION
        if final.outcome[i] != COLLISION and n:
            assert not inside.any()


def _float_leaves(tree, prefix):
    flat = jax.tree_util.tree_flatten_with_path(tree)[0]
    return {prefix + jax.tree_util.keystr(p): np.asarray(x) for p, x in flat
            if np.issubdtype(np.asarray(x).dtype, np.floating)}


#: float leaves that may be +inf (never NaN): see the module docstring
MAY_BE_INF = ("final.min_clear_dynamic",
              "final.memory.dist")    # the coarse memory's goal distance: +inf where cut off


@SLOW
@given(_episodes, T.params_sets(P, vary=_CLOSED_LOOP_FIELDS,
                                ranges={"max_steps": (40, STEPS + 20), "dropout": (0.2, 0.2)}))
def test_no_nan_in_state_or_metrics_with_beams_dropped(episodes, params):
    _await_compiled()
    assert params.dropout == 0.2
    worlds, seeds = episodes
    keys = _keys(seeds)
    final, traj = _np(rollout_batch(_take(worlds, range(N_EP)), params, keys[:N_EP], STEPS,
                                    True))
    leaves = {**_float_leaves(final, "final"), **_float_leaves(traj, "traj")}
    assert "final.min_clear_dynamic" in leaves
    for name, x in leaves.items():
        assert not np.isnan(x).any(), f"NaN in {name}"
        if name not in MAY_BE_INF:
            chex.assert_tree_all_finite(x)
        else:
            assert not np.isneginf(x).any(), name
    # +inf exactly for the episodes in which no dynamic obstacle was ever present (generated
    # obstacles never leave: t_off = inf; the last contact test runs at final.t)
    ws = _np(_take(worlds, range(N_EP)))
    ever = np.any(ws.dyn_mask & (ws.dyn_t_on <= final.t[:, None]), axis=1)
    np.testing.assert_array_equal(np.isinf(final.min_clear_dynamic), ~ever)
    assert np.all(final.done == (final.outcome != RUNNING))
