"""The local window map (``Params.window_map``, SPEC §1): a fixed square around the rolling
window that moves with it, against the NumPy reference and against the full map."""
import jax
import jax.numpy as jnp
import numpy as np
import pytest

from atcm_jax import Params
from atcm_jax.reference.step import (init_state_ref, outside_ref, rollout_ref, shift_map_ref,
                                     step_ref)
from atcm_jax.step import rollout, window_map
from atcm_jax.window import outside_world, shift_map, window_map_shape

from worldgen import random_world

P = Params.paper(n_beams=91, beam_step_deg=2.0, max_steps=80)
#: a small window and range on 30 x 30 worlds: a 19-cell local square, so the map forgets
#: and re-centres within a short episode
PS = P.replace(window_radius=2.0, window_map="local", grid_shape=(30, 30))


def test_window_map_shape_rule():
    p = Params()
    m = p.local_map_cells
    assert m % 2 == 1 and m == 2 * p.local_map_half + 1
    assert window_map_shape(p, (20, 20)) == ((20, 20), False)     # auto: the world is smaller
    assert window_map_shape(p, (400, 400)) == ((m, m), True)
    assert window_map_shape(p.replace(window_map="full"), (400, 400)) == ((400, 400), False)
    assert window_map_shape(p.replace(window_map="local"), (10, 10)) == ((m, m), True)
    # auto counts cells: on coarser cells (window_cell) the square is local where its cells,
    # not its area, are fewer than the world's
    q = p.for_resolution(0.05).replace(window_cell=0.1)
    mq = q.window_params.local_map_cells
    side = mq + 2                       # more cells than the square, less area
    assert (side * 0.05) ** 2 < (mq * 0.1) ** 2
    assert window_map_shape(q, (side, side)) == ((mq, mq), True)
    assert window_map_shape(q, (mq - 2, mq - 2)) == ((mq - 2, mq - 2), False)
    # the square covers what the step reads: window / 2 + contact + max(window, range) + reach
    for r in (0.5, 0.15, 0.05, 0.03):
        q = p.for_resolution(r)
        need = 0.5 * q.window_radius + q.contact_reach + max(q.window_radius, q.range_m) \
            + q.clearance_reach
        assert q.local_map_half * r >= need
    with pytest.raises(ValueError, match="window_map"):
        Params(window_map="rolling")


@pytest.mark.parametrize("seed", range(6))
def test_shift_and_outside_match_the_reference(seed):
    rng = np.random.default_rng(seed)
    hm, wm = 9, 7
    g = rng.random((hm, wm)) < 0.4
    off = rng.integers(-5, 5, 2)
    new = off + rng.integers(-8, 9, 2)
    got = np.asarray(shift_map(jnp.asarray(g), jnp.asarray(off, jnp.int32),
                               jnp.asarray(new, jnp.int32)))
    np.testing.assert_array_equal(got, shift_map_ref(g, off, new))
    out = np.asarray(outside_world(jnp.asarray(new, jnp.int32), (hm, wm), (6, 8)))
    np.testing.assert_array_equal(out, outside_ref(new, (hm, wm), (6, 8)))


def _worlds():
    rng = np.random.default_rng(7)
    out = []
    while len(out) < 3:
        w = random_world(rng, shape=(30, 30), density=0.05, n_dyn=int(rng.integers(0, 3)))
        if np.hypot(*(np.asarray(w.goal) - np.asarray(w.start[:2]))) > 6.0:
            out.append(w)
    return out


WORLDS = _worlds()


@pytest.mark.parametrize("cell", [None, 1.0])
def test_local_map_forgets_and_recentres(cell):
    """The local square is smaller than the world, moves with the windows, and the JAX
    episode agrees with the reference step for step (teacher-forced poses); also on a
    coarser grid than the map's (``window_cell``)."""
    ps = PS.replace(window_cell=cell)
    m = ps.window_params.local_map_cells
    n_steps = n_same = n_moves = 0
    for w in WORLDS:
        final, traj = jax.device_get(rollout(w, ps, jax.random.PRNGKey(0), num_steps=60,
                                             record=True))
        assert window_map(final, w.occupancy.shape, ps).shape == (m, m)
        assert m * (cell or 0.5) < 15.0
        st = init_state_ref(w, ps)
        offsets = set()
        for i in range(int(np.sum(traj.active))):
            st["pose"] = np.asarray(traj.pose[i], float)
            st["t"] = float(traj.t[i])
            st, rec = step_ref(w, st, ps)
            offsets.add(tuple(int(x) for x in rec["map_offset"]))
            n_steps += 1
            if rec["action"] == int(traj.action[i]) and rec["scenario"] == int(traj.scenario[i]):
                n_same += 1
                np.testing.assert_allclose(rec["sub_target"], traj.sub_target[i], atol=1e-4)
                np.testing.assert_allclose(rec["new_pose"][:2], traj.new_pose[i][:2], atol=1e-4)
        n_moves += len(offsets) - 1
        if not final.done:
            np.testing.assert_array_equal(st["perceived"], window_map(final, w.occupancy.shape, ps))
            np.testing.assert_array_equal(st["map_offset"], final.map_offset)
    assert n_steps >= 60 and n_moves >= (3 if cell is None else 1)
    assert n_same == n_steps, f"{n_steps - n_same} of {n_steps} steps decided differently"


def test_free_running_local_episodes_agree():
    w = WORLDS[0]
    _, traj = jax.device_get(rollout(w, PS, jax.random.PRNGKey(0), num_steps=40))
    _, recs = rollout_ref(w, PS, 40)
    for i, rec in enumerate(recs):
        if not rec["active"]:
            assert not traj.active[i]
            continue
        assert (rec["action"], rec["scenario"]) == (int(traj.action[i]), int(traj.scenario[i]))
        np.testing.assert_allclose(rec["new_pose"][:2], traj.new_pose[i][:2], atol=1e-4)


def test_a_square_that_covers_the_world_is_the_full_map():
    """A local square at least twice the world's size never forgets: the episode is the
    full map's, step for step."""
    p = P.replace(grid_shape=(12, 12))
    rng = np.random.default_rng(3)
    for _ in range(2):
        w = random_world(rng, shape=(12, 12), density=0.08, n_dyn=int(rng.integers(0, 3)))
        assert p.local_map_cells >= 2 * 12 + 1
        a = jax.device_get(rollout(w, p.replace(window_map="full"), jax.random.PRNGKey(0),
                                   num_steps=40)[1])
        b = jax.device_get(rollout(w, p.replace(window_map="local"), jax.random.PRNGKey(0),
                                   num_steps=40)[1])
        np.testing.assert_array_equal(a.action, b.action)
        np.testing.assert_allclose(a.new_pose, b.new_pose, atol=1e-5)


@pytest.mark.parametrize("r,m", [(1.0, 15), (0.5, 31), (0.15, 95), (0.05, 283), (0.05, 120)])
def test_the_slid_square_clears_as_the_centred_one(r, m):
    """`update_perceived` slides the cleared square inside the map instead of padding the map
    by its half-side: the same cells cleared as by the square centred on the robot's cell on
    the map padded by ``scan_cells`` (as before the slide), for robots near the middle, at
    the rim, and outside the map; an ``m x m`` map, narrower than the square in the last
    case (120 < 161 cells). No marks (labels -1): the clearing alone."""
    from atcm_jax.window import CLEAR_TOL, _cleared_square, update_perceived

    def centred(g, pose, rg):
        sq, ic, jc = _cleared_square(pose, rg, origin, r, p, CLEAR_TOL)
        inside = (ic >= 0) & (ic < m) & (jc >= 0) & (jc < m)
        i0, j0 = jnp.clip(ic, 0, m - 1), jnp.clip(jc, 0, m - 1)
        padded = jnp.pad(g, L)
        local = jax.lax.dynamic_slice(padded, (j0, i0), (2 * L + 1, 2 * L + 1))
        out = jax.lax.dynamic_update_slice(padded, local & ~(sq & inside), (j0, i0))
        return out[L:L + m, L:L + m]
    p = Params().for_resolution(r).replace(n_beams=91, beam_step_deg=2.0)
    L = p.scan_cells
    rng = np.random.default_rng(int(r * 100) + m)
    grid = jnp.asarray(rng.random((m, m)) < 0.2)
    origin = jnp.zeros(2, jnp.float32)
    label = jnp.full(91, -1, jnp.int32)
    f = jax.jit(lambda g, pose, rg: update_perceived(g, pose, rg, label, origin, r, p))
    g_ref = jax.jit(centred)
    cleared = 0
    for k in range(8):
        # the middle, the rim and up to 3 cells outside the map
        lo, hi = (-3 * r, (m + 3) * r) if k >= 4 else (0.3 * m * r, 0.7 * m * r)
        pose = jnp.asarray([rng.uniform(lo, hi), rng.uniform(lo, hi),
                            rng.uniform(-np.pi, np.pi)], jnp.float32)
        rg = jnp.asarray(rng.uniform(0.2, p.range_m * 1.2, 91), jnp.float32)
        got = np.asarray(f(grid, pose, rg))
        want = np.asarray(g_ref(grid, pose, rg))
        np.testing.assert_array_equal(got, want)
        cleared += int((np.asarray(grid) & ~got).sum())
    assert cleared > 0


def test_a_shared_grid_is_the_stacked_one():
    """`World.share_grid`: a batch on one map reads the one grid; the rollout is the one of
    the same worlds each holding a copy, for ATCM and for a planner through the simulator."""
    from atcm_jax import World
    from atcm_jax.planners import get_planner
    from atcm_jax.sim import rollout_planner_batch
    from atcm_jax.step import rollout_batch
    p = P.replace(grid_shape=(12, 12))
    rng = np.random.default_rng(11)
    base = random_world(rng, shape=(12, 12), density=0.08, n_dyn=1)
    starts = [(1.0, 1.0, 0.3), (1.5, 4.5, -0.2), (4.0, 1.2, 1.0)]
    worlds = World.stack([base.replace(start=jnp.asarray(s, jnp.float32)) for s in starts])
    shared = World.share_grid(worlds, base.occupancy)
    assert shared.occupancy.shape == (12, 12)
    keys = jax.random.split(jax.random.PRNGKey(0), 3)
    a, _ = rollout_batch(worlds, p, keys, num_steps=25)
    b, _ = rollout_batch(shared, p, keys, num_steps=25)
    for f in ("pose", "outcome", "step", "perceived", "action_counts"):
        np.testing.assert_array_equal(np.asarray(getattr(a, f)), np.asarray(getattr(b, f)))
    dwa = get_planner("dwa")
    a, _ = rollout_planner_batch(worlds, dwa, dwa.params, p, keys, num_steps=10)
    b, _ = rollout_planner_batch(shared, dwa, dwa.params, p, keys, num_steps=10)
    np.testing.assert_array_equal(np.asarray(a.sim.pose), np.asarray(b.sim.pose))
