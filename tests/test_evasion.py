"""The evasion rule (`atcm_jax.evasion`, Params.evade): JAX against the NumPy reference on
random cases, and what it does with a mover coming straight at the robot."""
import math
import types

import jax
import jax.numpy as jnp
import numpy as np

from atcm_jax import Params
from atcm_jax import classification as cls
from atcm_jax.clustering import cluster_scan
from atcm_jax.evasion import (Ghosts, early_lag, early_motion, escape, evade, ghosts_now,
                              ghosts_store, hold, intrusion, path_clearance, planned_path)
from atcm_jax.motion import steer, steer_reversible
from atcm_jax.perception_quality import cluster_truth
from atcm_jax.reference.evasion import (early_motion_ref, escape_ref, evade_ref, ghosts_ref,
                                        hold_ref, intrusion_ref)
from atcm_jax.scan import scan
from atcm_jax.worldgen import episode_keys, random_world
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


def _evade_cases(fn, p, n=40, seed=2):
    """The random cases of `_case`: the jitted evasion `fn` against `evade_ref` with `p`
    (asserted equal); yields each case, its window-map codes, the generator (the caller may
    draw more from it) and the reference's ``(evading, v, omega)``."""
    rng = np.random.default_rng(seed)
    origin = np.zeros(2, np.float32)
    for _ in range(n):
        case = _case(rng)
        pose, v, om, goal, center, radius, vel, moving, grid = case
        codes = neighbourhood_codes(jnp.asarray(grid), P.clear_cells)
        got = jax.device_get(fn(pose, v, om, goal, center, radius, vel, moving, codes, origin,
                                np.float32(0.5)))
        want = evade_ref(pose, float(v), float(om), goal, center, radius, vel, moving, grid,
                         origin, 0.5, p)
        assert bool(got[0]) == want[0]
        np.testing.assert_allclose([float(got[1]), float(got[2])], want[1:], atol=1e-4)
        yield case, codes, rng, want


def test_evade_matches_reference_on_random_cases():
    fired = sum(want[0] for *_, want in _evade_cases(_evade, P))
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


PH = P.replace(evade_guard="hard")


def _near_wall_case(rng):
    """A `_case` whose robot starts inside the soft guard's band of a perceived cell (within
    R + margin / 2, outside R + safety_hard_m): where only the hard guard stops some moves."""
    from atcm_jax.reference.decision import near_occupied_ref
    R = float(P.robot_radius)
    while True:
        pose, v, om, goal, center, radius, vel, moving, grid = _case(rng)
        a = rng.uniform(-math.pi, math.pi)
        q = pose[:2] + rng.uniform(0.22, 0.3) * np.array([math.cos(a), math.sin(a)])
        grid[int(q[1] / 0.5 + 0.5), int(q[0] / 0.5 + 0.5)] = True
        soft = near_occupied_ref(pose[:2], grid, np.zeros(2), 0.5, R + 0.5 * float(P.margin))
        hard = near_occupied_ref(pose[:2], grid, np.zeros(2), 0.5, R + float(P.safety_hard_m))
        if soft and not hard:
            moving[:] = moving | (rng.random(K) < 0.3)
            return pose, v, om, goal, center, radius, vel, moving, grid


def test_hard_guard_paths_match_reference_and_change_decisions():
    """``evade_guard = "hard"``: the evasion's and the escape's candidate paths also stop where
    the hard guard would (`step.safety_stop`); JAX against the reference, robots next to a
    wall, and the guard changes some decisions (so the soft-guard paths predicted moves the
    safety layer then stopped)."""
    rng = np.random.default_rng(11)
    origin = np.zeros(2, np.float32)
    ev = jax.jit(lambda *a: evade(*a, PH, PH)[:3])
    es = jax.jit(lambda pose, goal, codes, c, rad, vel, mov: escape(
        pose, goal, codes, origin, np.float32(0.5), PH, PH, movers=(c, rad, vel, mov)))
    changed = 0
    for _ in range(30):
        pose, v, om, goal, center, radius, vel, moving, grid = _near_wall_case(rng)
        codes = neighbourhood_codes(jnp.asarray(grid), P.clear_cells)
        got = jax.device_get(ev(pose, v, om, goal, center, radius, vel, moving, codes, origin,
                                np.float32(0.5)))
        want = evade_ref(pose, float(v), float(om), goal, center, radius, vel, moving, grid,
                         origin, 0.5, PH)
        assert bool(got[0]) == want[0]
        np.testing.assert_allclose([float(got[1]), float(got[2])], want[1:], atol=1e-4)
        soft = evade_ref(pose, float(v), float(om), goal, center, radius, vel, moving, grid,
                         origin, 0.5, P)
        got = jax.device_get(es(pose, goal, codes, center, radius, vel, moving))
        want_e = escape_ref(pose, goal, grid, origin, 0.5, PH,
                            movers=(center, radius, vel, moving))
        assert bool(got[0]) == want_e[0]
        np.testing.assert_allclose([float(got[1]), float(got[2])], want_e[1:], atol=1e-4)
        soft_e = escape_ref(pose, goal, grid, origin, 0.5, P,
                            movers=(center, radius, vel, moving))
        changed += (not np.allclose(want[1:], soft[1:], atol=1e-4)) + \
            (not np.allclose(want_e[1:], soft_e[1:], atol=1e-4))
    assert changed >= 3


PGN = PG.replace(ghost_view="near", ghost_gate=0.5)


@jax.jit
def _ghosts_near(g, pose, center, vel, radius, moving, mask):
    now = ghosts_now(g, pose, PGN, center, mask)
    return now, ghosts_store(center, vel, radius, moving, g, now, PGN)


def _ghosts_beside(rng, pose, center, G):
    """G random ghosts within 4 m of `pose`, half of them lying (after one step) beside a
    cluster centre of `center`: last step's copies of a cluster of this scan."""
    gc = (pose[:2] + rng.uniform(-4, 4, (G, 2))).astype(np.float32)
    gv = rng.uniform(-1, 1, (G, 2)).astype(np.float32)
    near = rng.random(G) < 0.5
    pick = rng.integers(0, K, G)
    gc = np.where(near[:, None], center[pick] - gv * PGN.dt + rng.uniform(-0.3, 0.3, (G, 2)),
                  gc).astype(np.float32)
    return Ghosts(center=gc, velocity=gv, radius=rng.uniform(0.1, 0.4, G).astype(np.float32),
                  left=rng.integers(0, 6, G).astype(np.int32))


def _ghost_cases(rng, fn, params, mask_of, n=40):
    """`n` random cases of `_ghosts_beside` ghosts stored by the jitted `fn` and by the
    reference under `params`, their validity and time left asserted equal; yields ``(pose,
    (center, radius, vel, moving), mask, ghosts, stored, want_now, want_stored)``."""
    for _ in range(n):
        pose, _, _, _, center, radius, vel, moving, _ = _case(rng)
        mask = mask_of(moving)
        g = _ghosts_beside(rng, pose, center, params.ghost_slots)
        now, stored = jax.device_get(fn(g, pose, center, vel, radius, moving, mask))
        want_now, want_stored = ghosts_ref(tuple(g), pose, center, vel, radius, moving, params,
                                           mask=mask)
        np.testing.assert_array_equal(now[3], want_now[3])
        np.testing.assert_array_equal(stored.left, want_stored[3])
        yield pose, (center, radius, vel, moving), mask, g, stored, want_now, want_stored


def test_ghosts_near_a_cluster_in_view_are_kept():
    """``ghost_view = "near"``: a remembered mover the field of view covers is kept while a
    cluster of this scan (any label) lies within ghost_gate of its extrapolated centre, and
    dropped otherwise; JAX against the reference."""
    from atcm_jax.reference.evasion import in_view_ref
    rng = np.random.default_rng(13)
    kept_near = dropped = 0
    for pose, _, _, g, _, want_now, _ in _ghost_cases(
            rng, _ghosts_near, PGN, lambda moving: rng.random(K) < 0.8):
        seen = np.array([in_view_ref(pose, c, PGN) for c in want_now[0]])
        kept_near += int(np.sum(want_now[3] & seen))
        dropped += int(np.sum((g.left > 0) & seen & ~want_now[3]))
    assert kept_near >= 10 and dropped >= 10        # both branches in view are exercised


PGD = PGN.replace(ghost_dedupe=True)


@jax.jit
def _ghosts_dedupe(g, pose, center, vel, radius, moving, mask):
    now = ghosts_now(g, pose, PGD, center, mask)
    return now, ghosts_store(center, vel, radius, moving, g, now, PGD)


def test_ghosts_superseded_by_a_new_sighting_are_dropped():
    """``ghost_dedupe``: a remembered mover within ghost_gate of a mover this step stores is
    not stored again (the new sighting takes its place), so no two stored ghosts are an old
    and a new copy of one mover, and the slots freed keep other movers; JAX against the
    reference, and without the rule such copies are stored."""
    rng = np.random.default_rng(17)
    superseded = copies_without = 0
    for pose, case, mask, g, stored, want_now, want_stored in _ghost_cases(
            rng, _ghosts_dedupe, PGD, lambda moving: moving | (rng.random(K) < 0.5)):
        center, radius, vel, moving = case
        live = want_stored[3] > 0
        np.testing.assert_allclose(stored.center[live], want_stored[0][live], atol=1e-5)
        # the property: no stored old ghost lies within the gate of a mover stored fresh
        n = round(PGD.evade_persist_s / PGD.dt)
        old, fresh = stored.left < n, stored.left == n
        d = np.hypot(*(stored.center[:, None] - stored.center[None]).transpose(2, 0, 1))
        assert not np.any((old & (stored.left > 0))[:, None] & fresh[None] &
                          (d <= PGD.ghost_gate - 1e-4))
        seen = np.array([np.any(moving & (np.hypot(*(center - c).T) <= PGD.ghost_gate))
                         for c in want_now[0]])
        superseded += int(np.sum(want_now[3] & seen))
        _, plain = ghosts_ref(tuple(g), pose, center, vel, radius, moving, PGN, mask=mask)
        # old ghosts stored without the rule, less those stored with it
        copies_without += int(np.sum((plain[3] > 0) & (plain[3] < n))
                              - np.sum(live & (want_stored[3] < n)))
    assert superseded >= 10 and copies_without >= 10   # the rule acts, and changes the store


def test_ghost_sources_follow_ghost_from():
    """`step.ghost_sources`: 'movers_busy' remembers every mover only while a cluster of the
    ring buffer's filled scans was DYNAMIC (`step.busy`, the gate of fallback_rule
    'cheaper_calm'), or in at least ``ghost_busy_scans`` of them, else the DYNAMIC ones;
    'movers' and 'dynamic' as named."""
    from atcm_jax.step import busy, ghost_sources
    rng = np.random.default_rng(5)
    base = cls.history_init(P)
    L, Kc = base.filled.shape[0], P.max_clusters
    n_busy = n_two = n_many = 0
    for _ in range(12):
        dyn_h = rng.random((L, Kc)) < 0.004
        mask_h = rng.random((L, Kc)) < 0.5
        filled = rng.random(L) < 0.7
        h = base.replace(snaps=base.snaps.replace(dynamic=jnp.asarray(dyn_h),
                                                  mask=jnp.asarray(mask_h)),
                         filled=jnp.asarray(filled))
        want_busy = bool(np.any(dyn_h & mask_h & filled[:, None]))
        assert bool(busy(h)) == want_busy
        n_busy += want_busy
        n_scans = int(np.sum(np.any(dyn_h & mask_h, axis=1) & filled))
        for m in (1, 2, 3):                     # ghost_busy_scans: that many scans or more
            assert bool(busy(h, m)) == (n_scans >= m)
        n_two += n_scans == 1
        n_many += n_scans >= 2
        dynamic = rng.random(Kc) < 0.2
        movers = dynamic | (rng.random(Kc) < 0.3)
        for mode, want in (("movers", movers), ("dynamic", dynamic),
                           ("movers_busy", movers if want_busy else dynamic)):
            got = ghost_sources(jnp.asarray(dynamic), jnp.asarray(movers), h,
                                P.replace(ghost_from=mode, ghost_busy_scans=1))
            np.testing.assert_array_equal(np.asarray(got), want)
        got = ghost_sources(jnp.asarray(dynamic), jnp.asarray(movers), h,
                            P.replace(ghost_from="movers_busy", ghost_busy_scans=2))
        np.testing.assert_array_equal(np.asarray(got), movers if n_scans >= 2 else dynamic)
    assert 2 <= n_busy <= 10                      # both sides of the gate
    assert n_two >= 1 and n_many >= 1             # one scan: busy for 1, not for 2


_intrusion = jax.jit(lambda pts, valid, bc, npts, mask, pose, rng, ok, p: intrusion(
    types.SimpleNamespace(points=pts, valid=valid, beam_cluster=bc, n_points=npts, mask=mask),
    types.SimpleNamespace(pose=pose, ranges=rng), ok, p))


def test_intrusion_matches_reference():
    """Random old scans and points in front of, on and behind the old beams' ends."""
    p = Params(intrusion=True)
    N = p.n_beams
    rng = np.random.default_rng(3)
    n_hit = n_clear = 0
    for i in range(40):
        pose = np.array([rng.uniform(2, 8), rng.uniform(2, 8), rng.uniform(-3, 3)], np.float32)
        old = rng.uniform(0.5, 4.5, N).astype(np.float32)
        old[rng.random(N) < 0.1] = np.inf
        old[rng.random(N) < 0.03] = np.nan
        old = old.astype(np.float16)                       # as the ring buffer keeps them
        # points along bearings anywhere round the old pose, at depths about the old ranges
        bear = pose[2] + np.deg2rad(rng.uniform(-120, 120, N))
        beam = np.clip(np.round((bear - pose[2] + np.pi / 2) / np.deg2rad(0.5)), 0, N - 1)
        ref = np.nan_to_num(np.minimum(old.astype(np.float32)[beam.astype(int)], 4.0),
                            nan=1.0)
        d = np.maximum(ref + rng.uniform(-0.6, 0.3, N), 0.05)
        pts = (pose[:2] + np.stack([np.cos(bear), np.sin(bear)], 1) * d[:, None]).astype(
            np.float32)
        valid = rng.random(N) < 0.9
        bc = np.where(valid, np.minimum(np.arange(N) // 40, K - 1), -1).astype(np.int32)
        bc[rng.random(N) < 0.05] = -1
        npts = np.array([(bc == k).sum() for k in range(K)], np.int32)
        mask = npts > 0
        ok = bool(rng.random() < 0.9)
        pp = p.replace(intrusion_frac=float(rng.choice([0.0, 0.3, 0.6])),
                       intrusion_points=int(rng.choice([1, 2, 5])))
        vel, intr = jax.device_get(_intrusion(pts, valid, bc, npts, mask, pose, old, ok, pp))
        vr, ir = intrusion_ref(pts, valid, bc, npts, mask, pose, old.astype(np.float32), ok, pp)
        np.testing.assert_array_equal(intr, ir)
        np.testing.assert_allclose(vel, vr, atol=1e-3)
        n_hit += int(ir.sum())
        n_clear += int((mask & ~ir).sum())
    assert n_hit > 30 and n_clear > 30                  # both outcomes are exercised


def test_intrusion_calls_no_static_cell_and_most_approaching_movers():
    """Two scans 0.4 s apart (the early-motion lag) of random worlds, the robot driving on:
    no cluster wholly on static cells intrudes (nothing static stands where a beam passed), and most
    clusters of movers that came 0.1 m or more nearer do."""
    p = Params(intrusion=True)
    lag_s = int(early_lag(p)) * p.dt
    keys = jax.vmap(lambda i: episode_keys(11, i)[0])(jnp.arange(48))
    worlds, _ = jax.jit(jax.vmap(lambda k: random_world(k, p)))(keys)   # one compile

    def at(w, t0):
        # the robot drives 0.5 m/s toward the goal from its start
        to = w.goal - w.start[:2]
        th = jnp.arctan2(to[1], to[0])
        u = jnp.stack([jnp.cos(th), jnp.sin(th)])
        pa = jnp.concatenate([w.start[:2] + 0.5 * t0 * 0.2 * u, th[None]])
        pb = jnp.concatenate([pa[:2] + 0.5 * lag_s * u, th[None]])
        sa, sb = scan(w, pa, t0, p), scan(w, pb, t0 + lag_s, p)
        c = cluster_scan(sb.ranges, pb, w.origin, p.ref_cell, p)
        snap = types.SimpleNamespace(pose=pa, ranges=sa.ranges.astype(jnp.float16))
        _, intr = intrusion(c, snap, True, p)
        truth = cluster_truth(c.beam_cluster, sb.hit, p.max_clusters, w.dyn_mask.shape[-1])
        obs = jnp.clip(truth - 1, 0, w.dyn_mask.shape[-1] - 1)
        za, zb = w.dyn_centers(t0)[obs], w.dyn_centers(t0 + lag_s)[obs]
        closer = (jnp.linalg.norm(za - pa[:2], axis=-1)
                  - jnp.linalg.norm(zb - pb[:2], axis=-1)) >= 0.1
        moving = jnp.linalg.norm(w.dyn_vel[obs], axis=-1) > 0
        # only clusters wholly on static cells (a mover merged into a wall's cluster
        # intrudes with its own points)
        bc = jnp.where(c.beam_cluster >= 0, c.beam_cluster, p.max_clusters)
        n_other = jax.ops.segment_sum((sb.hit != 0).astype(jnp.int32), bc,
                                      num_segments=p.max_clusters + 1)[:-1]
        static = c.mask & (truth == 0) & (n_other == 0)
        approach = c.mask & (truth >= 1) & moving & closer & (c.n_points >= 3)
        return jnp.stack([jnp.sum(static & intr), jnp.sum(static), jnp.sum(approach & intr),
                          jnp.sum(approach)])

    def one(w):
        # the three times at once (one traced body, not three unrolled ones)
        return jnp.sum(jax.vmap(lambda t0: at(w, t0))(jnp.asarray([1.0, 3.0, 5.0])), axis=0)

    false_static, n_static, caught, n_approach = (int(x) for x in jnp.sum(
        jax.jit(jax.vmap(one))(worlds), axis=0))
    assert n_static > 500 and n_approach > 10
    assert false_static == 0
    assert caught >= 0.6 * n_approach


PR = P.replace(evade_reverse=True)
_evade_rev = jax.jit(lambda *a: evade(*a, PR, PR)[:3])
_hold_rev = jax.jit(lambda *a: hold(*a, PR, PR))


def test_reversing_evasion_and_hold_match_reference():
    """`evade_reverse`: candidates behind the robot are backed toward; JAX against the
    reference on the random cases of `test_evade_matches_reference_on_random_cases`, and the
    rule then backs off in some of them (v < 0)."""
    origin = np.zeros(2, np.float32)
    backs = fired = 0
    for case, codes, rng, want in _evade_cases(_evade_rev, PR):
        pose, _, _, _, center, radius, vel, moving, grid = case
        fired += want[0]
        backs += want[0] and want[1] < 0
        hh = np.float32(rng.uniform(-math.pi, math.pi))
        got = jax.device_get(_hold_rev(pose, hh, center, radius, vel, moving, codes, origin,
                                       np.float32(0.5)))
        want = hold_ref(pose, float(hh), center, radius, vel, moving, grid, origin, 0.5, PR)
        assert bool(got[0]) == want[0]
        np.testing.assert_allclose([float(got[1]), float(got[2])], want[1:], atol=1e-4)
    assert fired >= 5 and backs >= 2


def test_steer_reversible_backs_toward_a_heading_behind():
    pose = jnp.array([0.0, 0.0, 0.0])
    p = Params()
    v, om = steer_reversible(pose, jnp.float32(math.pi), p.v_max, p)     # straight behind
    assert float(v) == -p.v_max and abs(float(om)) < 1e-6
    v, om = steer_reversible(pose, jnp.float32(0.2), p.v_max, p)         # ahead: as steer
    np.testing.assert_allclose([float(v), float(om)],
                               [float(x) for x in steer(pose, jnp.float32(0.2), p.v_max, p)])
    v, om = steer_reversible(pose, jnp.float32(2.0), p.v_max, p)         # behind, to the left
    assert float(v) < 0 and float(om) < 0          # the rear turns toward it (clockwise)


PT = P.replace(evade_rank="turn")
_evade_turn = jax.jit(lambda *a: evade(*a, PT, PT)[:3])


def test_turn_ranked_evasion_matches_reference_and_turns_less():
    """`evade_rank = "turn"`: the safe heading the robot turns least to reach; JAX against the
    reference on the random cases above, and its command never needs more turning than the
    goal-ranked one's, and in some cases less."""
    less = 0
    for case, _, _, want in _evade_cases(_evade_turn, PT):
        pose, v, om, goal, center, radius, vel, moving, grid = case
        by_goal = evade_ref(pose, float(v), float(om), goal, center, radius, vel, moving, grid,
                            np.zeros(2, np.float32), 0.5, P)
        if want[0] and by_goal[0]:
            assert abs(want[2]) <= abs(by_goal[2]) + 1e-6
            less += abs(want[2]) < abs(by_goal[2]) - 1e-6
    assert less >= 2


PTAIL = P.replace(evade_tail_s=2.0)
_evade_tail = jax.jit(lambda *a: evade(*a, PTAIL, PTAIL)[:3])
_hold_tail = jax.jit(lambda *a: hold(*a, PTAIL, PTAIL))


def test_tail_judged_evasion_and_hold_match_reference_on_random_cases():
    """``evade_tail_s`` (each candidate also judged standing at its end after the horizon),
    the rule and the hold, JAX against the reference; it changes some choices (with the
    tail 0, the default, the other tests of this file hold the rule to the reference)."""
    changed = held_ok = 0
    for case, codes, rng, want in _evade_cases(_evade_tail, PTAIL, n=40, seed=5):
        pose, v, om, goal, center, radius, vel, moving, grid = case
        plain = evade_ref(pose, float(v), float(om), goal, center, radius, vel, moving, grid,
                          np.zeros(2), 0.5, P)
        changed += want != plain
        hh = np.float32(rng.uniform(-math.pi, math.pi))
        got = jax.device_get(_hold_tail(pose, hh, center, radius, vel, moving, codes,
                                        np.zeros(2, np.float32), np.float32(0.5)))
        want_h = hold_ref(pose, float(hh), center, radius, vel, moving, grid, np.zeros(2), 0.5,
                          PTAIL)
        assert bool(got[0]) == want_h[0]
        np.testing.assert_allclose([float(got[1]), float(got[2])], want_h[1:], atol=1e-4)
        held_ok += want_h[0]
    assert changed >= 2 and held_ok >= 3, (changed, held_ok)


def test_a_faster_mover_from_behind_is_stepped_aside_from_with_the_tail():
    """A disc 2.5 m behind a standing robot (the goal straight ahead), coming along the
    robot's line at 0.8 m/s, faster than the robot's 0.5: fleeing toward the goal keeps the
    margin for the 4 s horizon, so the rule alone takes it; judged standing at its end for
    2 s more (``evade_tail_s``), that path is the mover's, and the rule steps off the line."""
    pose = np.array([2.0, 5.0, 0.0], np.float32)
    goal, center, vel, radius, moving = _one_disc((-0.5, 5.0), (0.8, 0.0))
    codes = neighbourhood_codes(jnp.asarray(np.zeros((20, 20), bool)), P.clear_cells)
    out = {}
    for name, p in (("plain", P), ("tail", PTAIL)):
        out[name] = jax.device_get(jax.jit(lambda *a, p=p: evade(*a, p, p))(
            pose, np.float32(0.0), np.float32(0.0), goal, center, radius, vel, moving, codes,
            np.zeros(2, np.float32), np.float32(0.5)))
        assert bool(out[name][0]), name                     # standing meets it: the rule acts
    assert abs(float(out["plain"][3])) < 1e-6               # along the line, to the goal
    assert 10 < abs(math.degrees(float(out["tail"][3]))) < 90   # aside, still forward


def test_unmapped_movers_are_movers_marks_and_nothing_else():
    """``unmap_movers``: the points of NEW clusters that the evasion takes for movers (early
    motion, intrusion) stay out of the window map. A robot driving toward the goal through
    random worlds, perceived from the same ring buffer and map with the option off and on
    at each step: the map with it is the map without it less some marks, and those marks lie
    on free cells of the true grid (the movers' places), not on walls."""
    from atcm_jax.step import init_state, perceive, window_map

    p0 = Params()
    p1 = p0.replace(unmap_movers=True)
    keys = jax.vmap(lambda i: episode_keys(23, i)[0])(jnp.arange(24))
    worlds, _ = jax.jit(jax.vmap(lambda k: random_world(k, p0)))(keys)   # one compile

    def one(w):
        st = init_state(w, p0, jnp.zeros(2, jnp.uint32))
        to = w.goal - w.start[:2]
        th = jnp.arctan2(to[1], to[0])
        u = jnp.stack([jnp.cos(th), jnp.sin(th)])
        shape = w.occupancy.shape[-2:]

        def body(c, k):
            hist, grid, center, target, offset, mem = c
            t = k.astype(jnp.float32) * p0.dt
            pose = jnp.concatenate([w.start[:2] + 0.3 * t * u, th[None]])
            args = (w, pose, t, None, hist, grid, center, target, k == 0)
            a = perceive(*args, p0, map_offset=offset, memory=mem)
            b = perceive(*args, p1, map_offset=offset, memory=mem)
            extra = a.perceived & ~b.perceived          # marked without the option only
            wrong = jnp.sum(b.perceived & ~a.perceived)
            on_wall = jnp.sum(extra & w.occupancy)
            out = jnp.stack([jnp.sum(extra), on_wall, wrong])
            return (a.history, a.perceived, a.window_center, a.sub_target, a.map_offset,
                    a.memory), out

        c0 = (st.history, window_map(st, shape, p0), st.window_center, st.sub_target,
              st.map_offset, st.memory)
        _, out = jax.lax.scan(body, c0, jnp.arange(30))
        return jnp.sum(out, axis=0)

    unmarked, on_wall, wrong = (int(x) for x in jnp.sum(jax.jit(jax.vmap(one))(worlds), 0))
    assert wrong == 0
    assert unmarked >= 20, unmarked                   # the option changes some maps
    # (197 marks, 7 on walls: a mover's points against a wall mark its cell)
    assert on_wall <= 0.1 * unmarked, (on_wall, unmarked)
