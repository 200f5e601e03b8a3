"""The evasion rule (`atcm_jax.evasion`, Params.evade): JAX against the NumPy reference on
random cases, and what it does with a mover coming straight at the robot."""
import math

import jax
import jax.numpy as jnp
import numpy as np

from atcm_jax import Params
from atcm_jax import classification as cls
from atcm_jax.evasion import (Ghosts, early_motion, escape, evade, ghosts_now, ghosts_store,
                              hold, path_clearance, planned_path)
from atcm_jax.reference.evasion import (early_motion_ref, escape_ref, evade_ref, ghosts_ref,
                                        hold_ref)
from atcm_jax.window import neighbourhood_codes

P = Params(evade=True, early_speed=0.3)      # early motion on, to test it too
K = 8


@jax.jit
def _early(center, label, mask, pc, pm, ps, ok, speed=None):
    prev = cls.Snapshot(pose=jnp.zeros(3), resolution=jnp.ones(()), mask=pm, center=pc,
                        bbox=jnp.zeros((K, 4), jnp.int32), anchor=jnp.zeros(2, jnp.int32),
                        raster=jnp.zeros(1), velocity=jnp.zeros((K, 2)),
                        dynamic=jnp.zeros(K, bool), static=ps)
    return early_motion(center, label, mask, prev, ok, P, speed=speed)


def test_early_motion_matches_reference():
    rng = np.random.default_rng(0)
    n_moving = 0
    for i in range(60):
        # every third case at the escape's own threshold (`speed`, escape_early_speed)
        speed = 0.15 if i % 3 == 2 else None
        c = rng.uniform(0, 8, (K, 2)).astype(np.float32)
        pc = (c + rng.normal(0, 0.25, (K, 2))).astype(np.float32)[rng.permutation(K)]
        label = rng.integers(0, 3, K).astype(np.int32)
        mask, pm, ps = rng.random(K) < 0.8, rng.random(K) < 0.8, rng.random(K) < 0.3
        ok = bool(rng.random() < 0.9)
        vel, mov = jax.device_get(_early(c, label, mask, pc, pm, ps, ok, speed))
        vr, mr = early_motion_ref(c, label, mask, pc, pm, ps, ok,
                                  P if speed is None else P.replace(early_speed=speed))
        np.testing.assert_array_equal(mov, mr)
        np.testing.assert_allclose(vel, vr, atol=1e-4)
        n_moving += int(mr.sum())
    assert n_moving > 20                          # the rule fires on some clusters, not all


_evade = jax.jit(lambda *a: evade(*a, P, P)[:3])


def _case(rng):
    grid = rng.random((20, 20)) < 0.06
    pose = np.array([rng.uniform(3, 7), rng.uniform(3, 7), rng.uniform(-math.pi, math.pi)],
                    np.float32)
    grid[int(pose[1] / 0.5 + 0.5) - 1:int(pose[1] / 0.5 + 0.5) + 2,
         int(pose[0] / 0.5 + 0.5) - 1:int(pose[0] / 0.5 + 0.5) + 2] = False
    goal = rng.uniform(0.5, 9.5, 2).astype(np.float32)
    ang = rng.uniform(-math.pi, math.pi, K)
    dist = rng.uniform(0.8, 4.0, K)
    center = (pose[:2] + np.stack([np.cos(ang), np.sin(ang)], 1) * dist[:, None]).astype(
        np.float32)
    toward = np.arctan2(pose[1] - center[:, 1], pose[0] - center[:, 0]) + rng.normal(0, 0.3, K)
    speed = rng.uniform(0.2, 1.0, K)
    vel = (np.stack([np.cos(toward), np.sin(toward)], 1) * speed[:, None]).astype(np.float32)
    radius = rng.uniform(0.1, 0.4, K).astype(np.float32)
    moving = rng.random(K) < 0.3
    v, om = np.float32(rng.choice([0.0, 0.5])), np.float32(rng.uniform(-1.5, 1.5))
    return pose, v, om, goal, center, radius, vel, moving, grid


def test_evade_matches_reference_on_random_cases():
    rng = np.random.default_rng(2)
    origin = np.zeros(2, np.float32)
    fired = 0
    for _ in range(40):
        pose, v, om, goal, center, radius, vel, moving, grid = _case(rng)
        codes = neighbourhood_codes(jnp.asarray(grid), P.clear_cells)
        got = jax.device_get(_evade(pose, v, om, goal, center, radius, vel, moving, codes,
                                    origin, np.float32(0.5)))
        want = evade_ref(pose, float(v), float(om), goal, center, radius, vel, moving, grid,
                         origin, 0.5, P)
        assert bool(got[0]) == want[0]
        np.testing.assert_allclose([float(got[1]), float(got[2])], want[1:], atol=1e-4)
        fired += want[0]
    assert 5 <= fired <= 35


PS = P.replace(evade_plan="steered")
_evade_steered = jax.jit(lambda *a: evade(*a[:-1], PS, PS, plan_heading=a[-1])[:3])
_hold = jax.jit(lambda *a: hold(*a, P, P))


def test_steered_plan_and_hold_match_reference_on_random_cases():
    """`evade_plan = "steered"` (the plan driven to its heading; NaN: held) and the evasion
    hold, JAX against the reference on the random cases above."""
    rng = np.random.default_rng(7)
    origin = np.zeros(2, np.float32)
    differ = held_ok = 0
    for i in range(30):
        pose, v, om, goal, center, radius, vel, moving, grid = _case(rng)
        codes = neighbourhood_codes(jnp.asarray(grid), P.clear_cells)
        h = np.float32(rng.uniform(-math.pi, math.pi)) if i % 4 else np.float32(np.nan)
        got = jax.device_get(_evade_steered(pose, v, om, goal, center, radius, vel, moving,
                                            codes, origin, np.float32(0.5), h))
        want = evade_ref(pose, float(v), float(om), goal, center, radius, vel, moving, grid,
                         origin, 0.5, PS, plan_heading=float(h))
        assert bool(got[0]) == want[0]
        np.testing.assert_allclose([float(got[1]), float(got[2])], want[1:], atol=1e-4)
        differ += want[0] != evade_ref(pose, float(v), float(om), goal, center, radius, vel,
                                       moving, grid, origin, 0.5, P)[0]
        hh = np.float32(rng.uniform(-math.pi, math.pi))
        got = jax.device_get(_hold(pose, hh, center, radius, vel, moving, codes, origin,
                                   np.float32(0.5)))
        want = hold_ref(pose, float(hh), center, radius, vel, moving, grid, origin, 0.5, P)
        assert bool(got[0]) == want[0]
        np.testing.assert_allclose([float(got[1]), float(got[2])], want[1:], atol=1e-4)
        held_ok += want[0]
    assert differ >= 2                       # steering the plan changes some decisions
    assert 5 <= held_ok <= 25                # the hold's check passes some headings, not all


PG = P.replace(evade_persist_s=1.0, ghost_slots=8)


@jax.jit
def _ghosts(g, pose, center, vel, radius, moving):
    now = ghosts_now(g, pose, PG)
    return now, ghosts_store(center, vel, radius, moving, g, now, PG)


def test_ghosts_match_reference_on_random_cases():
    """Movers out of view (`evade_persist_s`): extrapolated, dropped when the field of view
    should show them or their time is up, the longest-lived kept; JAX against the reference."""
    rng = np.random.default_rng(11)
    G = PG.ghost_slots
    kept = dropped_in_view = 0
    for _ in range(40):
        pose, _, _, _, center, radius, vel, moving, _ = _case(rng)
        g = Ghosts(center=(pose[:2] + rng.uniform(-5, 5, (G, 2))).astype(np.float32),
                   velocity=rng.uniform(-1, 1, (G, 2)).astype(np.float32),
                   radius=rng.uniform(0.1, 0.4, G).astype(np.float32),
                   left=rng.integers(0, 6, G).astype(np.int32))
        now, stored = jax.device_get(_ghosts(g, pose, center, vel, radius, moving))
        want_now, want_stored = ghosts_ref(tuple(g), pose, center, vel, radius, moving, PG)
        np.testing.assert_array_equal(now[3], want_now[3])
        np.testing.assert_allclose(now[0], want_now[0], atol=1e-5)
        np.testing.assert_array_equal(stored.left, want_stored[3])
        live = want_stored[3] > 0
        np.testing.assert_allclose(stored.center[live], want_stored[0][live], atol=1e-5)
        np.testing.assert_allclose(stored.velocity[live], want_stored[1][live], atol=1e-6)
        np.testing.assert_allclose(stored.radius[live], want_stored[2][live], atol=1e-6)
        kept += int(np.sum(want_now[3]))
        dropped_in_view += int(np.sum((g.left > 0) & ~want_now[3]))
    assert kept >= 20 and dropped_in_view >= 20     # both branches are exercised


def _one_disc(c, v):
    """Goal (9, 5) and one moving disc of radius 0.3 m at `c` with velocity `v` (slot 0)."""
    center = np.zeros((K, 2), np.float32)
    center[0] = c
    vel = np.zeros((K, 2), np.float32)
    vel[0] = v
    return (np.array([9.0, 5.0], np.float32), center, vel, np.full(K, 0.3, np.float32),
            np.arange(K) == 0)


def test_a_turn_toward_a_mover_is_scored_where_it_leads():
    """A robot facing away from a disc that comes at it (out of its way as long as it turns
    in place): the held command (v = 0, turning) is safe, but the plan's heading leads into
    the disc's path, and the steered plan evades."""
    pose = np.array([2.0, 5.0, math.pi], np.float32)
    goal, center, vel, radius, moving = _one_disc((5.5, 5.0), (-0.6, 0.0))
    codes = neighbourhood_codes(jnp.zeros((20, 20), bool), P.clear_cells)
    args = (pose, np.float32(0.0), np.float32(1.5), goal, center, radius, vel, moving, codes,
            np.zeros(2, np.float32), np.float32(0.5))
    held = jax.device_get(_evade(*args))
    steered = jax.device_get(_evade_steered(*args, np.float32(0.0)))
    assert not bool(held[0])          # turning in place: the disc stops short (2.4 m in 4 s)
    assert bool(steered[0])           # driving east meets it


def test_a_mover_coming_at_a_standing_robot_is_evaded_sideways():
    """A disc 3 m ahead coming straight back at 0.8 m/s: standing (the paper's blocked step)
    meets it, the rule steers off the line to a path that keeps its margin."""
    pose = np.array([2.0, 5.0, 0.0], np.float32)
    goal, center, vel, radius, moving = _one_disc((5.0, 5.0), (-0.8, 0.0))
    grid = np.zeros((20, 20), bool)
    codes = neighbourhood_codes(jnp.asarray(grid), P.clear_cells)
    ev, v, om, heading = jax.device_get(jax.jit(lambda *a: evade(*a, P, P))(
        pose, np.float32(0.0), np.float32(0.0), goal, center, radius, vel, moving, codes,
        np.zeros(2, np.float32), np.float32(0.5)))
    assert bool(ev)
    assert 20 < abs(math.degrees(float(heading))) < 160      # off the line, not back
    assert abs(float(om)) > 0                                # turning toward it
    # no mover: the plan stands
    ev0, v0, om0, _ = jax.device_get(jax.jit(lambda *a: evade(*a, P, P))(
        pose, np.float32(0.5), np.float32(0.0), goal, center, radius, vel, moving & False,
        codes, np.zeros(2, np.float32), np.float32(0.5)))
    assert not bool(ev0) and float(v0) == 0.5 and float(om0) == 0.0


def test_path_clearance_of_a_held_command():
    """Driving straight at 0.5 m/s toward a disc coming back at 0.5 m/s from 4 m: they meet
    (clearance < 0); a disc moving away never comes closer than where it starts."""
    pose = jnp.array([0.0, 0.0, 0.0])
    q = planned_path(pose, 0.5, 0.0, P, 20)
    t = jnp.arange(1, 21, dtype=jnp.float32) * P.dt
    z = jnp.array([[4.0, 0.0]])
    rad = jnp.array([0.3])
    c_meet = path_clearance(q, t, z, jnp.array([[-0.5, 0.0]]), rad, jnp.array([True]), P)
    c_away = path_clearance(q[:, :, :] * 0, t, z, jnp.array([[0.5, 0.0]]), rad,
                            jnp.array([True]), P)
    assert float(c_meet[0]) < 0
    np.testing.assert_allclose(float(c_away[0]), 4.0 + 0.5 * P.dt - (0.2 + 0.3 + 0.1),
                               atol=1e-5)


def test_blocked_escape_matches_reference_on_random_cases():
    """The escape heading (nearest the goal's with escape_m of free driving) and its command,
    JAX against the reference, on cluttered window maps where some headings are shut."""
    from atcm_jax.reference.motion import steer_ref
    rng = np.random.default_rng(4)
    origin = np.zeros(2, np.float32)
    pe = P.replace(escape_m=0.45)       # below the 0.5 m of five full steps: no tie
    f = jax.jit(lambda pose, goal, codes: escape(pose, goal, codes, origin, np.float32(0.5),
                                                 pe, pe))
    g = jax.jit(lambda pose, goal, codes, c, rad, vel, mov: escape(
        pose, goal, codes, origin, np.float32(0.5), pe, pe, movers=(c, rad, vel, mov)))
    pn = pe.replace(escape_new_speed=0.5)
    h = jax.jit(lambda pose, goal, codes, c, rad, mov: escape(
        pose, goal, codes, origin, np.float32(0.5), pn, pn, unknown=(c, rad, mov)))
    aside = ruled_out = 0
    for i in range(30):
        pose, _, _, goal, center, radius, vel, moving, grid = _case(rng)
        grid = grid | (rng.random(grid.shape) < 0.3)
        iy, ix = int(pose[1] / 0.5 + 0.5), int(pose[0] / 0.5 + 0.5)
        grid[iy - 1:iy + 2, ix - 1:ix + 2] = False
        codes = neighbourhood_codes(jnp.asarray(grid), P.clear_cells)
        if i % 3 == 2:                # NEW clusters, whose reach at escape_new_speed counts
            got = jax.device_get(h(pose, goal, codes, center, radius, moving))
            want = escape_ref(pose, goal, grid, origin, 0.5, pn,
                              unknown=(center, radius, moving))
            ruled_out += want[1:] != escape_ref(pose, goal, grid, origin, 0.5, pe)[1:]
        elif i % 3:                              # with movers: their paths rule headings out
            got = jax.device_get(g(pose, goal, codes, center, radius, vel, moving))
            want = escape_ref(pose, goal, grid, origin, 0.5, pe,
                              movers=(center, radius, vel, moving))
        else:
            got = jax.device_get(f(pose, goal, codes))
            want = escape_ref(pose, goal, grid, origin, 0.5, pe)
        assert bool(got[0]) == want[0]
        np.testing.assert_allclose([float(got[1]), float(got[2])], want[1:], atol=1e-4)
        direct = steer_ref(pose, math.atan2(goal[1] - pose[1], goal[0] - pose[0]), 0.5, pe)
        aside += want[0] and not np.allclose(want[1:], direct, atol=1e-4)
    assert aside >= 5                        # the goal's own heading is shut in some cases
    assert ruled_out >= 2                    # and NEW clusters' reach shuts others
