"""The closed loop: rollouts are pure, batched rollouts equal single ones, finished episodes
stay frozen, contacts are never missed, and JAX agrees with the reference step by step."""
import chex
import jax
import jax.numpy as jnp
import numpy as np
import pytest

from atcm_jax import Params, World
from atcm_jax.motion import static_distance
from atcm_jax.step import COLLISION, RUNNING, SUCCESS, TIMEOUT, rollout, rollout_batch

from worldgen import random_world

P = Params(max_steps=120)
STEPS = 120


def _worlds(seed, n, **kw):
    rng = np.random.default_rng(seed)
    return [random_world(rng, n_dyn=int(rng.integers(0, 4)), density=0.08, **kw) for _ in range(n)]


@pytest.fixture(scope="module")
def batch():
    worlds = _worlds(0, 12)
    keys = jax.random.split(jax.random.PRNGKey(1), len(worlds))
    final, traj = rollout_batch(World.stack(worlds), P, keys, num_steps=STEPS, record=True)
    return worlds, keys, jax.device_get(final), jax.device_get(traj)


def test_batched_rollout_equals_single_rollouts(batch):
    worlds, keys, final, traj = batch
    for i in (0, 5, 11):
        f1, t1 = rollout(worlds[i], P, keys[i], num_steps=STEPS, record=True)
        for name in ("pose", "action", "scenario", "label", "sub_target"):
            np.testing.assert_array_equal(np.asarray(getattr(t1, name)), traj[name][i],
                                          err_msg=name)
        assert int(f1.outcome) == int(final.outcome[i])


def test_atcm_as_a_planner_through_the_simulator_gives_the_same_episodes(batch):
    """ATCM behind the planner protocol (`planners.atcm`, run by `sim`) decides exactly as the
    fused step: the same poses, actions, scenarios, outcomes, metrics and perception counts."""
    from atcm_jax.planners.atcm import PLANNER
    from atcm_jax.sim import rollout_planner_batch
    worlds, keys, final, traj = batch
    fs, ts = jax.device_get(rollout_planner_batch(World.stack(worlds), PLANNER, None, P, keys,
                                                  num_steps=STEPS, record=True))
    np.testing.assert_array_equal(ts.pose, traj.pose)
    np.testing.assert_array_equal(ts.new_pose, traj.new_pose)
    # the decisions of the steps that ran; a finished episode's later records are computed on
    # its frozen state, which the two paths freeze differently (step skips the scan history)
    act = np.asarray(traj.active)
    np.testing.assert_array_equal(ts.active, act)
    assert 0 < act.sum() < act.size                               # some episodes end early
    for name in ("action", "scenario", "sub_target", "window_center", "threat", "arc", "evade"):
        np.testing.assert_array_equal(np.asarray(ts.planner[name])[act],
                                      np.asarray(traj[name])[act], err_msg=name)
    np.testing.assert_array_equal(np.asarray(ts.planner["perception"].label)[act],
                                  np.asarray(traj.label)[act])
    for name in ("outcome", "steps_to_end", "dyn_wait"):
        np.testing.assert_array_equal(getattr(fs.sim, name), final[name], err_msg=name)
    assert (np.asarray(final.dyn_wait) > 0).any()     # some appearance was held (spawn_hold)
    for name in ("path_length", "min_clear_static", "min_clear_dynamic", "action_counts",
                 "scenario_counts"):
        np.testing.assert_array_equal(getattr(fs.metrics, name), final[name], err_msg=name)
    for name in ("overflow", "n_clusters", "n_correct", "detected", "first_detect",
                 "speed_err_sum", "heading_err_sum", "motion_count"):
        np.testing.assert_array_equal(fs.quality[name], final[name], err_msg=name)
    assert len(set(np.asarray(final.outcome).tolist())) >= 2      # not one trivial outcome
    assert np.asarray(traj.action).max() >= 2                     # Morphin / blocked happen


def test_states_are_finite_and_outcomes_consistent(batch):
    worlds, keys, final, traj = batch
    chex.assert_tree_all_finite((traj.pose, traj.new_pose, traj.sub_target, traj.center,
                                 traj.velocity, final.path_length))
    out = np.asarray(final.outcome)
    done = np.asarray(final.done)
    assert np.array_equal(done, out != RUNNING)
    assert set(out.tolist()) <= {RUNNING, SUCCESS, COLLISION, TIMEOUT}
    act = np.asarray(traj.active)
    # active steps are a prefix, and their count is the episode length when it ended
    for i in range(len(worlds)):
        n = act[i].sum()
        assert act[i, :n].all() and not act[i, n:].any()
        if done[i]:
            assert int(final.steps_to_end[i]) == n


def test_finished_episodes_are_frozen(batch):
    worlds, keys, final, traj = batch
    act = np.asarray(traj.active)
    for i in range(len(worlds)):
        n = act[i].sum()
        if n < STEPS:
            after = traj.new_pose[i, n:]
            assert np.all(after == traj.new_pose[i, n - 1])
            assert np.all(traj.outcome[i, n - 1:] == final.outcome[i])


def test_robot_never_ends_inside_an_obstacle_unreported(batch):
    worlds, keys, final, traj = batch
    f = jax.jit(jax.vmap(lambda w, p: static_distance(w.occupancy, w.origin, w.resolution, p, p)))
    for i, w in enumerate(worlds):
        n = int(np.asarray(traj.active[i]).sum())
        poses = jnp.asarray(traj.new_pose[i, :n, :2])
        ws = jax.tree_util.tree_map(lambda x: jnp.broadcast_to(x, (n,) + x.shape), w)
        d = np.asarray(f(ws, poses))
        inside = d <= P.robot_radius
        if inside.any():
            first = int(np.argmax(inside))
            assert int(traj.outcome[i, first]) == COLLISION


def test_contact_from_behind_is_detected():
    """The scanner sees only the front half-plane: an obstacle overtaking from behind is never
    perceived, and the contact test must still report the collision."""
    occ = np.zeros((20, 20), bool)
    dyn = [dict(shape="disc", radius=0.3, position=(-0.5 + 0.0, 5.0), velocity=(1.5, 0.0))]
    w = World.from_grid(occ, start=(2.0, 5.0, 0.0), goal=(9.0, 5.0), dynamic=dyn)
    final, traj = rollout(w, P, jax.random.PRNGKey(0), num_steps=40)
    assert int(final.outcome) == COLLISION
    assert float(final.min_clear_dynamic) <= 0.0


def test_rollout_compiles_once_per_shape():
    worlds = _worlds(3, 2)

    @jax.jit
    @chex.assert_max_traces(n=1)
    def run(w, p, k):
        return rollout.__wrapped__(w, p, k, 10, False)[0].pose

    chex.clear_trace_counter()
    run(worlds[0], P, jax.random.PRNGKey(0))
    run(worlds[1], P.replace(eps3=2.0, v_max=0.4), jax.random.PRNGKey(1))
