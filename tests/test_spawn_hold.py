"""The simulator holds back an appearance beside the robot (`Params.spawn_hold`,
`motion.hold_spawns`): no dynamic obstacle comes into being within ``R + extent + spawn_hold``
of the robot, whatever the robot did; its whole timeline waits; JAX = reference."""
import jax
import jax.numpy as jnp
import numpy as np

from atcm_jax import Params, World
from atcm_jax.motion import hold_spawns
from atcm_jax.planners import Planner
from atcm_jax.reference.step import hold_spawns_ref
from atcm_jax.sim import rollout_planner

P = Params(max_steps=40)


def _drive(v):
    """A planner that always drives straight at `v` (no ATCM compile)."""
    return Planner(name="const", init=lambda obs, pp, params, shape: jnp.zeros(()),
                   plan=lambda obs, st, pp, params: (jnp.asarray(v), jnp.asarray(0.0), st,
                                                     {"action": 0}))


def _world(pos=(1.0, 1.8), t_on=0.5, t_off=float("inf")):
    occ = np.zeros((20, 20), bool)
    occ[:, 19] = True
    disc = {"shape": "disc", "radius": 0.3, "position": pos, "velocity": (0.0, 0.5),
            "t_on": t_on, "t_off": t_off}
    box = {"shape": "box", "size": (0.4, 0.2), "position": (8.0, 8.0), "velocity": (0.0, 0.0),
           "t_on": 0.3}
    return World.from_grid(occ, 0.5, (0.0, 0.0), (1.0, 1.0, 0.0), (8.0, 1.0),
                           dynamic=[disc, box], max_dynamic=3)


def _appearances(world, wait, poses, ts):
    """(step, robot-to-spawn distance at its start) of each obstacle's first present step."""
    w = world.delayed(wait)
    out = {}
    for i, t in enumerate(ts):
        now = np.asarray(w.dyn_present(t + P.dt)) & ~np.asarray(w.dyn_present(t))
        for k in np.flatnonzero(now):
            if k not in out:
                d = float(np.hypot(*(np.asarray(w.dyn_pos[k]) - poses[i][:2])))
                out[int(k)] = (i, d)
    return out


def test_an_appearance_beside_the_robot_waits_until_it_has_left():
    w = _world()
    reach = float(P.robot_radius) + 0.3 + float(P.spawn_hold)
    final, traj = rollout_planner(w, _drive(0.5), None, P, jax.random.PRNGKey(0), num_steps=20)
    wait = np.asarray(final.sim.dyn_wait)
    poses, ts = np.asarray(traj.pose), np.asarray(traj.t)
    app = _appearances(w, wait, poses, ts)
    # the disc spawns 0.8 m from the start: held until the robot is `reach` away (x >= 1.6)
    assert wait[0] > 0 and wait[1] == 0 and wait[2] == 0
    step, d = app[0]
    assert d >= reach
    assert np.hypot(*(np.asarray(w.dyn_pos[0]) - poses[step - 1][:2])) < reach
    # its whole timeline waited: t_off too, and it starts from its spawn point when it appears
    wd = w.delayed(wait)
    assert float(wd.dyn_t_off[0]) == np.inf
    t_app = float(wd.dyn_t_on[0])
    assert np.allclose(np.asarray(wd.dyn_centers(t_app))[0], w.dyn_pos[0], atol=1e-5)
    # the far box appears on time
    assert app[1][0] == 1
    # off: the disc appears at its own t_on, beside the robot
    final, traj = rollout_planner(w, _drive(0.5), None, P.replace(spawn_hold=-1.0),
                                  jax.random.PRNGKey(0), num_steps=20)
    assert not np.asarray(final.sim.dyn_wait).any()
    app = _appearances(w, np.zeros(3), np.asarray(traj.pose), np.asarray(traj.t))
    assert app[0][1] < reach and abs(float(traj.t[app[0][0]]) + P.dt - 0.6) < 1e-5


def test_a_standing_robot_holds_an_appearance_for_good():
    # the robot never leaves: the disc never appears (and nothing can hit it); the ATCM step
    # holds as the simulator does (tests/test_step.py: the same waits by both paths)
    w = _world()
    final, _ = rollout_planner(w, _drive(0.0), None, P, jax.random.PRNGKey(0), num_steps=30)
    wd = w.delayed(final.sim.dyn_wait)
    assert float(wd.dyn_t_on[0]) > 30 * P.dt
    assert not np.asarray(wd.dyn_present(30 * P.dt))[0]


def test_hold_matches_the_reference_on_random_cases():
    rng = np.random.default_rng(7)
    f = jax.jit(hold_spawns)
    for trial in range(60):
        D = 4
        kind = rng.integers(0, 2, D)
        size = rng.uniform(0.1, 0.5, (D, 2))
        size[kind == 0, 1] = size[kind == 0, 0]
        w = World.from_grid(np.zeros((10, 10), bool), 0.5, (0.0, 0.0), (2.0, 2.0, 0.0),
                            (4.0, 4.0), max_dynamic=D)
        w = w.replace(dyn_mask=jnp.asarray(rng.random(D) < 0.8),
                      dyn_kind=jnp.asarray(kind, jnp.int32),
                      dyn_size=jnp.asarray(size, jnp.float32),
                      dyn_pos=jnp.asarray(rng.uniform(0, 4, (D, 2)), jnp.float32),
                      dyn_t_on=jnp.asarray(rng.uniform(0, 2, D), jnp.float32))
        wait = rng.choice([0.0, 0.2, 0.6], D).astype(np.float32)
        pose = np.asarray([*rng.uniform(0, 4, 2), 0.0], np.float32)
        t = np.float32(rng.choice(np.arange(10) * 0.2))
        p = P.replace(spawn_hold=float(rng.choice([-1.0, 0.0, 0.5, 1.5])))
        got = np.asarray(f(w, jnp.asarray(wait), jnp.asarray(pose), jnp.float32(t), p))
        want = hold_spawns_ref(w, wait, pose.astype(float), float(t), p)
        np.testing.assert_array_equal(got, want, err_msg=f"trial {trial}")
