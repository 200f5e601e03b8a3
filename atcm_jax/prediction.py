"""Collision prediction and the six scenarios (SPEC §6, paper §3).

Pure, fixed-size and masked: every obstacle slot ``k < K`` is evaluated, ``mask`` says which
count. Shapes are for one robot (``vmap`` adds leading axes).

Model (SPEC §6). Obstacle ``k`` is a disc at ``Z_k`` with safety distance
``R_s = R + radius + margin``. The robot's *intended* velocity is ``v_R = v_max * u_R`` with
``u_R`` the unit vector to its current sub-target (its heading if it stands on the sub-target);
it is used also while the robot waits, so that waiting does not hide the threat. Static and new
obstacles have zero velocity; a dynamic one its estimated velocity ``v_o``. With
``p = Z - p_R``, ``w = v_o - v_R``:

* **time to collision** ``ttc`` = smallest ``t`` in ``[0, t_h]`` with ``|p + w t| <= R_s``
  (closed form below), ``+inf`` if none;
* **closest approach**: ``t_ca = clip(-p.w / |w|^2, 0, t_h)``, ``d_ca = |p + w t_ca|``;
* **crossing point** of the two paths ``p_R + s u_R = Z + q u_o`` (moving obstacle, paths not
  parallel): ``t_R = s / |v_R|``, ``t_O = q / |v_o|`` (negative: already past it).

Rules (where SPEC §6 is silent, chosen here):

* *threat* = a collision is predicted **and the bodies are closing**: ``ttc <= t_h`` and
  ``p.w < 0``. (If the robot is already within ``R_s`` but moving apart, ``ttc = 0`` yet there
  is no threat; for a static obstacle ``p.w < 0`` is exactly "ahead": ``p.u_R > 0``.)
* a DYNAMIC obstacle slower than ``speed_eps`` is treated as static.
* heading difference ``dpsi = |wrap(angle(v_o) - angle(v_R))|`` in ``[0, pi]``:
  head-on band ``dpsi > pi - head_on``, same-direction band ``dpsi < head_on``, else crossing.
* occupancy windows of the crossing point: robot ``I_R = [t_R - R_s/|v_R|, t_R + R_s/|v_R|]``,
  obstacle ``I_O = [t_O - R_s/|v_o|, t_O + R_s/|v_o|]`` (each body is within ``R_s`` of the
  crossing point along its own path). *Same time*: ``I_R`` and ``I_O`` overlap and the overlap
  meets ``[0, t_h]``. *In play*: both windows meet ``[0, t_h]``. Then, if not the same time,
  *clears before*: ``hi(I_O) < lo(I_R)``; *arrives after*: ``lo(I_O) > hi(I_R)``.

Scenario per obstacle (first rule that applies):

====  ====================================================================  =========
code  condition                                                             action
====  ====================================================================  =========
1     static / new (or dynamic slower than ``speed_eps``) and threat        MORPHIN
5     moving, head-on band, threat                                          MORPHIN
6     moving, same-direction band, threat, ``|v_R| > |v_o|``                MORPHIN
0     moving, same-direction band, threat, ``|v_R| <= |v_o|`` (it overtakes CONTINUE
      from behind: neither waiting nor an arc toward it helps)
4     moving, crossing band, *same time*                                    WAIT
4     moving, crossing band, threat although the windows miss (shallow      WAIT
      crossing, or the paths meet behind the robot): the robot yields
2     moving, crossing band, in play, clears before                         CONTINUE
3     moving, crossing band, in play, arrives after                         CONTINUE
0     anything else (no threat)                                             CONTINUE
====  ====================================================================  =========

Urgency (the time used to rank obstacles): ``ttc`` for 1, 5, 6; for 4 the smaller of ``ttc``
and the start of the window overlap (clipped at 0); for 2, 3 ``max(t_R, 0)``; ``+inf`` for 0.
The step's decision comes from the most urgent obstacle whose action is WAIT or MORPHIN
(smallest urgency, ties to the lower slot); if there is none, from the most urgent one of
scenario 2 or 3 (recorded, action CONTINUE); else scenario 0, CONTINUE, index -1.
"""
from __future__ import annotations

import chex
import jax.numpy as jnp


__all__ = ["Prediction", "predict", "time_to_collision", "STATIC", "NEW", "DYNAMIC",
           "CONTINUE", "WAIT", "MORPHIN", "BLOCKED", "ACTION_NAMES", "SCENARIO_NAMES",
           "NO_THREAT", "STATIC_AHEAD", "CROSS_CLEARS", "CROSS_AFTER", "CROSS_SAME_TIME",
           "HEAD_ON", "SAME_DIRECTION"]

#: obstacle labels of SPEC §4 (as perception emits them)
STATIC, NEW, DYNAMIC = 0, 1, 2

#: actions. BLOCKED is not produced here: the step reports it when Morphin finds every arc
#: infinite (SPEC §7: "wait this step, counted as blocked").
CONTINUE, WAIT, MORPHIN, BLOCKED = 0, 1, 2, 3
ACTION_NAMES = ("continue", "wait", "morphin", "blocked")

#: scenario codes of SPEC §6
NO_THREAT, STATIC_AHEAD, CROSS_CLEARS, CROSS_AFTER, CROSS_SAME_TIME, HEAD_ON, SAME_DIRECTION = \
    range(7)
SCENARIO_NAMES = ("none", "static_ahead", "crossing_clears_before", "crossing_arrives_after",
                  "crossing_same_time", "head_on", "same_direction")
_SCENARIO_ACTION = (CONTINUE, MORPHIN, CONTINUE, CONTINUE, WAIT, MORPHIN, MORPHIN)


@chex.dataclass(frozen=True)
class Prediction:
    """Collision prediction of one step.

    Per obstacle, ``[K]`` (``[K, 2]`` for points):
      safety:      R_s = R + radius + margin (m).
      ttc:         time to collision in [0, t_h] (s), +inf if none (or masked out).
      t_closest, d_closest: time (in [0, t_h]) and distance of closest approach.
      threat:      collision predicted and closing (see module doc).
      crossing:    bool, the paths cross (moving obstacle, non-parallel paths).
      cross_point: world position of the crossing point (0 where ``~crossing``).
      t_robot, t_obstacle: times t_R, t_O at which each reaches it (+inf where ``~crossing``).
      scenario:    int32 0..6;  action: int32 CONTINUE / WAIT / MORPHIN.
      urgency:     ranking time (s), +inf for scenario 0.
    Step (scalars unless noted):
      robot_velocity: ``[2]`` intended velocity v_R.
      step_scenario, step_action, step_index (slot of the deciding obstacle, -1 none),
      step_urgency, step_cross_point ``[2]``, step_crossing (bool).
    """

    safety: chex.Array
    ttc: chex.Array
    t_closest: chex.Array
    d_closest: chex.Array
    threat: chex.Array
    crossing: chex.Array
    cross_point: chex.Array
    t_robot: chex.Array
    t_obstacle: chex.Array
    scenario: chex.Array
    action: chex.Array
    urgency: chex.Array
    robot_velocity: chex.Array
    step_scenario: chex.Array
    step_action: chex.Array
    step_index: chex.Array
    step_urgency: chex.Array
    step_cross_point: chex.Array
    step_crossing: chex.Array


def _cross(a, b):
    return a[..., 0] * b[..., 1] - a[..., 1] * b[..., 0]


def _dot(a, b):
    return a[..., 0] * b[..., 0] + a[..., 1] * b[..., 1]


def time_to_collision(p, w, safety, horizon):
    """Smallest ``t`` in ``[0, horizon]`` with ``|p + w t| <= safety``, else +inf.

    p, w: ``[..., 2]``; safety: ``[...]``. Closed form of ``|w|^2 t^2 + 2 (p.w) t + |p|^2 -
    R_s^2 = 0``: if ``c = |p|^2 - R_s^2 <= 0`` it is 0; otherwise the earlier root, written
    ``c / (-b + sqrt(b^2 - a c))`` (no cancellation, no division by ``a = |w|^2``), exists iff
    ``b = p.w < 0`` and ``b^2 >= a c`` (for ``b >= 0`` both roots are negative).
    """
    a = _dot(w, w)
    b = _dot(p, w)
    c = _dot(p, p) - safety * safety
    disc = b * b - a * c
    denom = -b + jnp.sqrt(jnp.maximum(disc, 0.0))
    t1 = c / jnp.where(denom > 0, denom, 1.0)
    hit = (b < 0) & (disc >= 0) & (t1 <= horizon)
    return jnp.where(c <= 0, 0.0, jnp.where(hit, t1, jnp.inf))


def predict(pose, sub_target, center, radius, velocity, label, mask, params, *,
            speed_eps: float = 1e-3) -> Prediction:
    """Collision prediction in the six scenarios (SPEC §6) for one robot.

    Args:
      pose: float ``[3]``, (x, y, theta).
      sub_target: float ``[2]``, where the robot intends to go (at ``v_max``).
      center: float ``[K, 2]``, obstacle centres (m).
      radius: float ``[K]``, obstacle radii (m).
      velocity: float ``[K, 2]``, estimated velocities (m/s; ignored unless DYNAMIC).
      label: int ``[K]``, STATIC / NEW / DYNAMIC.
      mask: bool ``[K]``, slots used.
      params: `Params` (``horizon``, ``margin``, ``head_on_deg``, ...).
      speed_eps: m/s; a dynamic obstacle slower than this is treated as static.
    Returns:
      `Prediction`: per obstacle ``[K]`` (time to collision, crossing times, scenario,
      action) and the step's deciding scenario, action and obstacle slot.
    """
    f32 = jnp.float32
    pose = jnp.asarray(pose, f32)
    center = jnp.asarray(center, f32)
    radius = jnp.asarray(radius, f32)
    velocity = jnp.asarray(velocity, f32)
    label = jnp.asarray(label)
    mask = jnp.asarray(mask, bool)
    horizon = jnp.asarray(params.horizon, f32)
    v_max = jnp.asarray(params.v_max, f32)
    pr = pose[:2]

    # robot intended velocity: v_max toward the sub-target (SPEC §6); heading if on it
    to_goal = jnp.asarray(sub_target, f32) - pr
    dist_goal = jnp.sqrt(_dot(to_goal, to_goal))
    u_r = jnp.where(dist_goal > 1e-6, to_goal / jnp.where(dist_goal > 1e-6, dist_goal, 1.0),
                    jnp.stack([jnp.cos(pose[2]), jnp.sin(pose[2])]))
    v_r = v_max * u_r

    dynamic = label == DYNAMIC
    v_o = jnp.where(dynamic[:, None], velocity, 0.0)    # static / new: zero (SPEC §6)
    speed_o = jnp.sqrt(_dot(v_o, v_o))
    moving = dynamic & (speed_o > speed_eps)

    safety = params.robot_radius + radius + params.margin           # R_s
    p = center - pr
    w = v_o - v_r
    ttc = time_to_collision(p, w, safety, horizon)
    a = _dot(w, w)
    b = _dot(p, w)
    t_ca = jnp.clip(-b / jnp.where(a > 0, a, 1.0), 0.0, horizon)
    t_ca = jnp.where(a > 0, t_ca, 0.0)
    d_ca = jnp.sqrt(_dot(p + w * t_ca[:, None], p + w * t_ca[:, None]))
    threat = mask & (ttc <= horizon) & (b < 0)

    # path crossing: s u_R - q u_o = p  ->  s = (p x u_o)/(u_R x u_o), q = (p x u_R)/(u_R x u_o)
    u_o = v_o / jnp.where(moving, speed_o, 1.0)[:, None]
    det = _cross(u_r[None, :], u_o)
    crossing = mask & moving & (jnp.abs(det) > 1e-6)
    safe_det = jnp.where(crossing, det, 1.0)
    s = _cross(p, u_o) / safe_det
    q = _cross(p, jnp.broadcast_to(u_r, p.shape)) / safe_det
    t_r = jnp.where(crossing, s / v_max, jnp.inf)
    t_o = jnp.where(crossing, q / jnp.where(moving, speed_o, 1.0), jnp.inf)
    cross_point = jnp.where(crossing[:, None], pr + s[:, None] * u_r, 0.0)

    # occupancy windows of the crossing point (module doc)
    half_r = safety / v_max
    half_o = safety / jnp.where(moving, speed_o, 1.0)
    lo_r, hi_r = t_r - half_r, t_r + half_r
    lo_o, hi_o = t_o - half_o, t_o + half_o
    ov_lo, ov_hi = jnp.maximum(lo_r, lo_o), jnp.minimum(hi_r, hi_o)
    same_time = crossing & (ov_lo <= ov_hi) & (ov_hi >= 0) & (ov_lo <= horizon)
    in_play = crossing & (hi_r >= 0) & (lo_r <= horizon) & (hi_o >= 0) & (lo_o <= horizon)
    clears = in_play & ~same_time & (hi_o < lo_r)
    after = in_play & ~same_time & (lo_o > hi_r)

    # heading bands by cos(dpsi) = u_R . u_o (no atan2: ~20 ns an element on XLA's CPU)
    cos_tol = jnp.cos(jnp.deg2rad(jnp.asarray(params.head_on_deg, f32)))
    cos_d = _dot(u_o, u_r[None, :])
    head_on = cos_d < -cos_tol                          # dpsi > 180 deg - head_on
    same_dir = cos_d > cos_tol                          # dpsi < head_on
    band_cross = ~head_on & ~same_dir

    sc = jnp.zeros_like(label, dtype=jnp.int32)
    sc = jnp.where(mask & moving & band_cross & after, CROSS_AFTER, sc)
    sc = jnp.where(mask & moving & band_cross & clears, CROSS_CLEARS, sc)
    sc = jnp.where(mask & moving & band_cross & (same_time | threat), CROSS_SAME_TIME, sc)
    sc = jnp.where(threat & moving & same_dir & (v_max > speed_o), SAME_DIRECTION, sc)
    sc = jnp.where(threat & moving & head_on, HEAD_ON, sc)
    sc = jnp.where(threat & ~moving, STATIC_AHEAD, sc)
    sc = jnp.where(mask, sc, NO_THREAT)
    action = jnp.asarray(_SCENARIO_ACTION, jnp.int32)[sc]

    t_overlap = jnp.where(same_time, jnp.maximum(ov_lo, 0.0), jnp.inf)
    urgency = jnp.where(sc == CROSS_SAME_TIME, jnp.minimum(ttc, t_overlap), ttc)
    urgency = jnp.where((sc == CROSS_CLEARS) | (sc == CROSS_AFTER), jnp.maximum(t_r, 0.0),
                        urgency)
    urgency = jnp.where(sc == NO_THREAT, jnp.inf, urgency)

    # step decision: most urgent WAIT/MORPHIN obstacle, else most urgent scenario 2/3 (§6)
    act = action != CONTINUE
    rec = (sc == CROSS_CLEARS) | (sc == CROSS_AFTER)
    i_act = jnp.argmin(jnp.where(act, urgency, jnp.inf))
    if params.wait_safe:
        # waiting for one obstacle where another would reach the robot standing still does
        # not avoid it: then the most urgent MORPHIN threat decides
        ttc_still = time_to_collision(p, v_o, safety, horizon)
        hit_still = mask & moving & (ttc_still <= horizon) & (_dot(p, v_o) < 0)
        morph = action == MORPHIN
        i_m = jnp.argmin(jnp.where(morph, urgency, jnp.inf))
        unsafe = (action[i_act] == WAIT) & jnp.any(hit_still) & jnp.any(morph)
        i_act = jnp.where(unsafe, i_m, i_act)
    i_rec = jnp.argmin(jnp.where(rec, urgency, jnp.inf))
    any_act, any_rec = jnp.any(act), jnp.any(rec)
    idx = jnp.where(any_act, i_act, jnp.where(any_rec, i_rec, -1)).astype(jnp.int32)
    j = jnp.maximum(idx, 0)
    found = idx >= 0
    return Prediction(
        safety=safety, ttc=jnp.where(mask, ttc, jnp.inf), t_closest=t_ca, d_closest=d_ca,
        threat=threat, crossing=crossing, cross_point=cross_point, t_robot=t_r,
        t_obstacle=t_o, scenario=sc, action=action, urgency=urgency, robot_velocity=v_r,
        step_scenario=jnp.where(found, sc[j], NO_THREAT).astype(jnp.int32),
        step_action=jnp.where(found, action[j], CONTINUE).astype(jnp.int32),
        step_index=idx,
        step_urgency=jnp.where(found, urgency[j], jnp.inf),
        step_cross_point=jnp.where(found, cross_point[j], 0.0),
        step_crossing=found & crossing[j])
