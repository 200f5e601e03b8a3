"""Collision prediction (SPEC §6) against the NumPy reference, and the six scenarios by hand."""
import math

import chex
import jax
import jax.numpy as jnp
import numpy as np
import pytest

from atcm_jax import Params
from atcm_jax.prediction import (ACTION_NAMES, CONTINUE, CROSS_AFTER, CROSS_CLEARS,
                                 CROSS_SAME_TIME, DYNAMIC, HEAD_ON, MORPHIN, NEW, NO_THREAT,
                                 SAME_DIRECTION, SCENARIO_NAMES, STATIC, STATIC_AHEAD, WAIT,
                                 predict, time_to_collision)
from atcm_jax.reference.decision import predict_ref, ttc_ref

P = Params()
K = 8


@jax.jit
def _predict_batch(pose, target, center, radius, velocity, label, mask, params):
    return jax.vmap(predict, in_axes=(0,) * 7 + (None,))(pose, target, center, radius,
                                                         velocity, label, mask, params)


def _one(obstacles, pose=(0.0, 0.0, 0.0), target=(4.0, 0.0), params=P):
    """predict for one robot; obstacles: list of (center, radius, velocity, label)."""
    n = max(K, len(obstacles))
    c = np.zeros((n, 2), np.float32)
    rad = np.full(n, 0.25, np.float32)
    vel = np.zeros((n, 2), np.float32)
    lab = np.zeros(n, np.int32)
    mask = np.zeros(n, bool)
    for k, (cc, rr, vv, ll) in enumerate(obstacles):
        c[k], rad[k], vel[k], lab[k], mask[k] = cc, rr, vv, ll, True
    out = _predict_batch(np.asarray([pose], np.float32), np.asarray([target], np.float32),
                         c[None], rad[None], vel[None], lab[None], mask[None], params)
    return jax.tree_util.tree_map(lambda a: np.asarray(a)[0], out)


# ------------------------------------------------------------------ time to collision -----
def test_ttc_closed_form_matches_dense_time_sampling():
    rng = np.random.default_rng(0)
    n = 400
    p = rng.uniform(-4, 4, (n, 2)).astype(np.float32)
    rs = rng.uniform(0.3, 1.0, n).astype(np.float32)
    # relative velocities roughly toward the origin for half of them, random for the rest
    w = (-p * rng.uniform(0.1, 0.6, (n, 1)) + rng.normal(0, 0.3, (n, 2))).astype(np.float32)
    w[n // 2:] = rng.uniform(-1.5, 1.5, (n - n // 2, 2))
    got = np.asarray(time_to_collision(p, w, rs, 5.0))
    ts = np.linspace(0.0, 5.0, 50001)
    dt = ts[1] - ts[0]
    n_hit = 0
    for i in range(n):
        d = np.hypot(p[i, 0] + w[i, 0] * ts, p[i, 1] + w[i, 1] * ts)
        inside = np.nonzero(d <= rs[i])[0]
        ref = ttc_ref(p[i].astype(float), w[i].astype(float), float(rs[i]), 5.0)
        if inside.size:
            n_hit += 1
            assert got[i] == pytest.approx(ts[inside[0]], abs=2 * dt)
            assert got[i] == pytest.approx(ref, abs=1e-4)
        elif np.isfinite(got[i]):
            # only a graze shorter than the sampling step can be missed by the sampling
            assert np.hypot(*(p[i] + w[i] * got[i])) == pytest.approx(rs[i], abs=1e-3)
        else:
            assert np.isinf(ref)
    assert 100 < n_hit < n - 100            # both outcomes are exercised


def test_ttc_special_cases():
    # already inside: 0; moving apart from outside: none; no relative motion: none
    assert float(time_to_collision(jnp.array([0.1, 0.0]), jnp.array([1.0, 0.0]), 0.5, 5.)) == 0.0
    assert np.isinf(time_to_collision(jnp.array([2.0, 0.0]), jnp.array([1.0, 0.0]), 0.5, 5.))
    assert np.isinf(time_to_collision(jnp.array([2.0, 0.0]), jnp.array([0.0, 0.0]), 0.5, 5.))
    # head on at closing speed 1 from 2 m with R_s 0.5: contact at t = 1.5; beyond horizon: none
    assert float(time_to_collision(jnp.array([2.0, 0.0]), jnp.array([-1.0, 0.0]), 0.5, 5.)) \
        == pytest.approx(1.5)
    assert np.isinf(time_to_collision(jnp.array([2.0, 0.0]), jnp.array([-1.0, 0.0]), 0.5, 1.))


# ------------------------------------------------------------------ the six scenarios -----
def test_scenario_1_static_ahead_morphin():
    out = _one([((2.0, 0.05), 0.3, (0.0, 0.0), STATIC)])
    assert out.scenario[0] == STATIC_AHEAD and out.action[0] == MORPHIN
    assert out.step_scenario == STATIC_AHEAD and out.step_action == MORPHIN
    assert out.step_index == 0
    # R_s = 0.2 + 0.3 + 0.1 = 0.6; the robot (0.5 m/s) meets it after (2 - ~0.6) / 0.5 s
    assert out.ttc[0] == pytest.approx((2.0 - math.sqrt(0.36 - 0.05 ** 2)) / 0.5, abs=1e-4)
    # a NEW obstacle is treated the same; one behind the robot is no threat
    assert _one([((2.0, 0.0), 0.3, (0.0, 0.0), NEW)]).scenario[0] == STATIC_AHEAD
    behind = _one([((-2.0, 0.0), 0.3, (0.0, 0.0), STATIC)])
    assert behind.scenario[0] == NO_THREAT and behind.step_index == -1
    # off the path: no collision predicted
    assert _one([((2.0, 1.5), 0.3, (0.0, 0.0), STATIC)]).scenario[0] == NO_THREAT


def test_static_and_new_velocity_is_ignored():
    out = _one([((2.0, 3.0), 0.3, (0.0, -1.5), STATIC)])   # would cross if it moved
    assert out.scenario[0] == NO_THREAT and not out.crossing[0]


def test_scenario_2_crossing_obstacle_clears_before():
    # robot reaches the crossing (3, 0) at t = 6 s; a fast obstacle passes it at t = 1 s
    out = _one([((3.0, 1.0), 0.25, (0.0, -1.0), DYNAMIC)], target=(8.0, 0.0))
    assert out.crossing[0]
    np.testing.assert_allclose(out.cross_point[0], [3.0, 0.0], atol=1e-5)
    assert out.t_robot[0] == pytest.approx(6.0) and out.t_obstacle[0] == pytest.approx(1.0)
    assert out.scenario[0] == CROSS_CLEARS and out.action[0] == CONTINUE
    assert out.step_scenario == CROSS_CLEARS and out.step_action == CONTINUE


def test_scenario_3_crossing_obstacle_arrives_after():
    # robot passes (1, 0) at t = 2 s (window [0.9, 3.1]); the obstacle reaches it at t = 5 s
    # (window [4.08, 5.92])
    out = _one([((1.0, 3.0), 0.25, (0.0, -0.6), DYNAMIC)])
    assert out.t_robot[0] == pytest.approx(2.0) and out.t_obstacle[0] == pytest.approx(5.0)
    assert not out.threat[0]
    assert out.scenario[0] == CROSS_AFTER and out.action[0] == CONTINUE
    # beyond the horizon it is not in play
    assert _one([((1.0, 4.0), 0.25, (0.0, -0.6), DYNAMIC)]).scenario[0] == NO_THREAT


def test_scenario_4_same_time_wait_until_it_has_passed():
    # both reach (2, 0) at t = 4 s
    out = _one([((2.0, 2.0), 0.25, (0.0, -0.5), DYNAMIC)])
    assert out.scenario[0] == CROSS_SAME_TIME and out.action[0] == WAIT
    assert out.step_action == WAIT and out.step_crossing
    np.testing.assert_allclose(out.step_cross_point, [2.0, 0.0], atol=1e-5)
    assert out.step_urgency == pytest.approx(4.0 - 0.55 / 0.5, abs=1e-4)   # overlap starts
    # the robot waits, its intended motion unchanged: 2 s later the windows still overlap,
    # 4 s later the obstacle's ends (t + 1.1 s) before the robot's begins (t + 2.9 s)
    later = _one([((2.0, 1.0), 0.25, (0.0, -0.5), DYNAMIC)])
    assert later.scenario[0] == CROSS_SAME_TIME and later.step_action == WAIT
    later = _one([((2.0, 0.0), 0.25, (0.0, -0.5), DYNAMIC)])
    assert later.scenario[0] == CROSS_CLEARS and later.step_action == CONTINUE


def test_scenario_5_head_on_morphin():
    out = _one([((3.0, 0.1), 0.3, (-0.8, 0.0), DYNAMIC)])
    assert out.scenario[0] == HEAD_ON and out.action[0] == MORPHIN
    # within head_on_deg (30 deg) of opposite: still head-on; beyond it: a crossing
    ang = math.radians(180 - 25)
    out = _one([((3.0, -0.6), 0.3, (0.8 * math.cos(ang), 0.8 * math.sin(ang)), DYNAMIC)])
    assert out.scenario[0] == HEAD_ON
    ang = math.radians(180 - 40)
    out = _one([((3.0, -1.2), 0.3, (0.8 * math.cos(ang), 0.8 * math.sin(ang)), DYNAMIC)])
    assert out.threat[0] and out.scenario[0] == CROSS_SAME_TIME


def test_scenario_6_same_direction_robot_faster_morphin():
    out = _one([((1.5, 0.0), 0.3, (0.2, 0.0), DYNAMIC)])
    assert out.scenario[0] == SAME_DIRECTION and out.action[0] == MORPHIN
    # the paths are parallel: no crossing point
    assert not out.crossing[0] and np.isinf(out.t_robot[0])
    # a faster obstacle ahead moves away: no threat; one overtaking from behind: no action
    assert _one([((1.5, 0.0), 0.3, (0.8, 0.0), DYNAMIC)]).scenario[0] == NO_THREAT
    overtake = _one([((-1.5, 0.0), 0.3, (1.2, 0.0), DYNAMIC)])
    assert overtake.threat[0] and overtake.scenario[0] == NO_THREAT
    assert overtake.step_action == CONTINUE


def test_crossing_with_predicted_collision_but_disjoint_windows_waits():
    # oncoming at 40 deg off head-on (crossing band): it passes the crossing (2, 0) at 2 s,
    # long before the robot (4 s), so the windows are disjoint, but the discs touch on the
    # way (t ~ 2.4 s): the robot yields
    ang = math.radians(140)
    v = 0.9 * np.array([math.cos(ang), math.sin(ang)])
    center = np.array([2.0, 0.0]) - 2.0 * v
    out = _one([(tuple(center), 0.25, tuple(v), DYNAMIC)])
    assert out.t_robot[0] == pytest.approx(4.0) and out.t_obstacle[0] == pytest.approx(2.0)
    assert out.threat[0] and out.ttc[0] == pytest.approx(2.428, abs=1e-3)
    assert out.scenario[0] == CROSS_SAME_TIME and out.action[0] == WAIT
    assert out.urgency[0] == pytest.approx(out.ttc[0])


def test_slow_dynamic_obstacle_is_static():
    out = _one([((2.0, 0.0), 0.3, (1e-4, 0.0), DYNAMIC)])
    assert out.scenario[0] == STATIC_AHEAD and not out.crossing[0]


def test_step_decision_most_urgent_actionable():
    obstacles = [((1.0, 0.5), 0.25, (0.0, -2.0), DYNAMIC),      # scenario 2 at t_R = 2 s
                 ((3.0, 0.0), 0.3, (0.0, 0.0), STATIC),         # scenario 1, t = 4.8 s
                 ((1.4, 0.0), 0.3, (0.0, 0.0), STATIC)]         # scenario 1, t = 1.6 s
    out = _one(obstacles, target=(8.0, 0.0))
    assert list(out.scenario[:3]) == [CROSS_CLEARS, STATIC_AHEAD, STATIC_AHEAD]
    np.testing.assert_allclose(out.urgency[:3], [2.0, 4.8, 1.6], atol=1e-4)
    assert out.step_index == 2 and out.step_action == MORPHIN
    assert out.step_urgency == pytest.approx(out.ttc[2])
    # an actionable threat wins over a more urgent scenario-2 record
    out = _one(obstacles[:2], target=(8.0, 0.0))
    assert out.step_index == 1 and out.step_scenario == STATIC_AHEAD
    out = _one(obstacles[:1], target=(8.0, 0.0))
    assert out.step_index == 0 and out.step_scenario == CROSS_CLEARS
    assert out.step_action == CONTINUE


def test_wait_safe_does_not_wait_in_the_path_of_another_obstacle():
    """The robot would wait for a crossing obstacle (scenario 4, the more urgent one) while a
    head-on one comes along its path and reaches it standing still within the horizon
    (ttc 4.8 s): the paper's ranking waits; with ``wait_safe`` the head-on Morphin decides."""
    obstacles = [((2.0, 2.0), 0.25, (0.0, -0.5), DYNAMIC),     # scenario 4, urgency 2.9 s
                 ((4.4, 0.2), 0.3, (-0.8, 0.0), DYNAMIC)]      # scenario 5, ttc 2.95 s
    out = _one(obstacles, target=(8.0, 0.0), params=P.replace(wait_safe=False))
    assert list(out.scenario[:2]) == [CROSS_SAME_TIME, HEAD_ON]
    assert out.step_index == 0 and out.step_action == WAIT
    out = _one(obstacles, target=(8.0, 0.0), params=P.replace(wait_safe=True))
    assert out.step_index == 1 and out.step_action == MORPHIN
    # the head-on obstacle 0.2 m farther would not reach the standing robot within 5 s: wait
    far = [obstacles[0], ((4.6, 0.2), 0.3, (-0.8, 0.0), DYNAMIC)]
    out = _one(far, target=(8.0, 0.0), params=P.replace(wait_safe=True))
    assert out.step_index == 0 and out.step_action == WAIT


def test_intended_velocity_toward_sub_target_even_if_heading_differs():
    # facing away from the sub-target: the prediction uses the intended motion
    out = _one([((2.0, 0.0), 0.3, (0.0, 0.0), STATIC)], pose=(0.0, 0.0, math.pi))
    np.testing.assert_allclose(out.robot_velocity, [0.5, 0.0], atol=1e-6)
    assert out.scenario[0] == STATIC_AHEAD
    # standing on the sub-target: the heading gives the direction
    out = _one([((2.0, 0.0), 0.3, (0.0, 0.0), STATIC)], pose=(0.0, 0.0, math.pi),
               target=(0.0, 0.0))
    np.testing.assert_allclose(out.robot_velocity, [-0.5, 0.0], atol=1e-6)
    assert out.scenario[0] == NO_THREAT


def test_masked_slots_are_ignored():
    base = [((1.4, 0.0), 0.3, (0.0, 0.0), STATIC)]
    out = _one(base)
    c = np.zeros((K, 2), np.float32)
    c[0] = (1.4, 0.0)
    c[1:] = (0.5, 0.0)                            # garbage right in front, masked out
    rad = np.full(K, 0.3, np.float32)
    lab = np.full(K, DYNAMIC, np.int32)
    lab[0] = STATIC
    vel = np.ones((K, 2), np.float32)
    mask = np.zeros(K, bool)
    mask[0] = True
    o2 = _predict_batch(np.zeros((1, 3), np.float32), np.array([[4.0, 0.0]], np.float32),
                        c[None], rad[None], vel[None], lab[None], mask[None], P)
    assert int(o2.step_index[0]) == 0 and int(o2.step_scenario[0]) == int(out.step_scenario)
    assert np.all(np.asarray(o2.scenario[0, 1:]) == NO_THREAT)
    assert np.all(np.isinf(np.asarray(o2.ttc[0, 1:])))


def test_names():
    assert len(SCENARIO_NAMES) == 7 and SCENARIO_NAMES[0] == "none"
    assert ACTION_NAMES[CONTINUE] == "continue" and ACTION_NAMES[WAIT] == "wait"
    assert ACTION_NAMES[MORPHIN] == "morphin"


# ------------------------------------------------------------------ against the reference --
def _random_batch(rng, n):
    pose = np.stack([rng.uniform(0, 10, n), rng.uniform(0, 10, n),
                     rng.uniform(-np.pi, np.pi, n)], 1)
    target = pose[:, :2] + rng.uniform(-4, 4, (n, 2))
    # obstacles around the robot's path, many of them on a collision course
    along = rng.uniform(-1, 5, (n, K, 1))
    u = (target - pose[:, :2]) / np.linalg.norm(target - pose[:, :2], axis=1, keepdims=True)
    lateral = rng.normal(0, 1.0, (n, K, 1)) * rng.choice([1.0, 2.5], (n, K, 1))
    center = pose[:, None, :2] + along * u[:, None] + lateral * u[:, None, ::-1] * [-1, 1]
    radius = rng.uniform(0.25, 0.6, (n, K))
    speed = rng.uniform(0, 1.0, (n, K, 1))
    ang = rng.uniform(-np.pi, np.pi, (n, K))
    vel = speed * np.stack([np.cos(ang), np.sin(ang)], -1)
    label = rng.integers(0, 3, (n, K))
    mask = rng.random((n, K)) < 0.85
    f = np.float32
    return (pose.astype(f), target.astype(f), center.astype(f), radius.astype(f),
            vel.astype(f), label.astype(np.int32), mask)


def _stable(args, i, params):
    """Obstacles of robot i whose classification is unchanged when the robot moves 1e-4 m:
    away from every decision boundary (float32 and float64 then agree)."""
    pose, target, center, radius, vel, label, mask = (a[i] for a in args)
    base = predict_ref(pose, target, center, radius, vel, label, mask, params)
    ok = np.ones(K, bool)
    for d in ((1e-4, 0), (-1e-4, 0), (0, 1e-4), (0, -1e-4)):
        p2 = pose.astype(float).copy()
        p2[:2] += d
        other = predict_ref(p2, target, center, radius, vel, label, mask, params)
        for key in ("scenario", "threat", "crossing"):
            ok &= np.array(base[key]) == np.array(other[key])
        ok &= np.isfinite(base["ttc"]) == np.isfinite(other["ttc"])
    return base, ok


@pytest.mark.parametrize("seed", [1, 2])
def test_predict_matches_reference_on_random_cases(seed):
    rng = np.random.default_rng(seed)
    n = 250
    args = _random_batch(rng, n)
    params = P if seed == 1 else P.replace(head_on_deg=20.0, horizon=4.0, margin=0.15,
                                           wait_safe=True)
    out = jax.tree_util.tree_map(np.asarray, _predict_batch(*args, params))
    seen = set()
    checked = 0
    for i in range(n):
        ref, ok = _stable(args, i, params)
        if not ok.all():
            continue          # the step decision needs every obstacle away from boundaries
        checked += 1
        np.testing.assert_array_equal(out.scenario[i], ref["scenario"])
        np.testing.assert_array_equal(out.action[i], ref["action"])
        np.testing.assert_array_equal(out.threat[i], ref["threat"])
        np.testing.assert_array_equal(out.crossing[i], ref["crossing"])
        for key in ("ttc", "t_closest", "d_closest", "safety", "urgency"):
            np.testing.assert_allclose(out[key][i], ref[key], rtol=1e-4, atol=1e-4,
                                       err_msg=key)
        # crossing times and points of nearly parallel paths are ill-conditioned
        near = np.abs(np.nan_to_num(np.array(ref["t_robot"]), posinf=0.0)) < 1e3
        for key in ("t_robot", "t_obstacle"):
            np.testing.assert_allclose(out[key][i][near], np.array(ref[key])[near],
                                       rtol=1e-4, atol=1e-4, err_msg=key)
        np.testing.assert_allclose(out.cross_point[i][near],
                                   np.array(ref["cross_point"])[near], rtol=1e-4, atol=1e-3)
        np.testing.assert_allclose(out.robot_velocity[i], ref["robot_velocity"], atol=1e-6)
        seen.update(ref["scenario"])
        urg = np.sort(np.array(ref["urgency"]))
        if urg.size > 1 and np.isfinite(urg[0]) and urg[1] - urg[0] < 1e-4:
            continue          # an exact tie in urgency may go either way
        assert out.step_index[i] == ref["step_index"]
        assert out.step_scenario[i] == ref["step_scenario"]
        assert out.step_action[i] == ref["step_action"]
        assert bool(out.step_crossing[i]) == ref["step_crossing"]
    assert checked > 0.7 * n
    assert seen >= {0, 1, 2, 3, 4, 5, 6}, seen


def test_no_retrace_across_parameter_values():
    rng = np.random.default_rng(3)
    args = _random_batch(rng, 4)

    @jax.jit
    @chex.assert_max_traces(n=1)
    def f(a, params):
        return jax.vmap(predict, in_axes=(0,) * 7 + (None,))(*a, params).step_scenario

    f(args, P)
    f(args, P.replace(horizon=3.0, head_on_deg=10.0, v_max=0.7))
    f(tuple(np.asarray(a) for a in args), P.replace(margin=0.3))
