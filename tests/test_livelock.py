"""Issue 15's livelock rules: the committed turn and the safety feedback (`Params` options),
`Params.paper()`, the JAX step against the reference with the rules on, and the behaviour they
exist for: a robot facing a long wall with its goal behind it no longer turns back and forth
on one spot."""
import math

import jax
import jax.numpy as jnp
import numpy as np
import pytest

from atcm_jax import Params, World
from atcm_jax.params import PAPER_RULES
from atcm_jax.prediction import BLOCKED, HEAD_ON, SAME_DIRECTION, STATIC_AHEAD, WAIT
from atcm_jax.reference.step import init_state_ref, step_ref
from atcm_jax.step import rollout, rollout_batch

from worldgen import random_world

RULES = dict(turn_commit_deg=180.0, safety_feedback=True)


def test_paper_preset_turns_the_new_rules_off():
    p = Params.paper()
    assert p.turn_commit_deg == 0 and p.safety_feedback is False
    for k, v in PAPER_RULES.items():
        assert getattr(p, k) == v
    # everything else is the defaults'
    d, base = p.to_dict(), Params().to_dict()
    assert {k for k in d if d[k] != base[k]} <= set(PAPER_RULES)
    assert Params.paper(lam=1.5).lam == 1.5 and Params.paper(lam=1.5).turn_commit_deg == 0
    q = Params(**RULES)
    assert Params.from_dict(q.to_dict()) == q


@pytest.mark.parametrize("field,value", [("turn_commit_deg", -1.0), ("turn_commit_deg", 1e3),
                                         ("turn_commit_m", 0.0), ("turn_commit_creep", 1.5),
                                         ("safety_feedback", 1), ("safety_hard_m", -0.01),
                                         ("safety_hard_m", float("nan"))])
def test_bad_rule_values_name_the_field(field, value):
    with pytest.raises(ValueError, match=field):
        Params(**{field: value})


def _wall_world():
    # a wall 8 m long across the straight line to a goal 4 m ahead: the way round is 3-4 m
    # to either side
    occ = np.zeros((20, 20), bool)
    occ[2:18, 10] = True
    return World.from_grid(occ, resolution=0.5, origin=(0.0, 0.0), start=(3.0, 5.0, 0.0),
                           goal=(7.0, 5.0))


def _in_place_reversals(traj):
    """Steps at which a robot that did not translate in this step nor the one before turns
    the other way than in the step before (the 2-cycle's signature)."""
    n = int(np.sum(traj.active))
    moved = np.hypot(*(traj.new_pose[:n, :2] - traj.pose[:n, :2]).T) > 1e-6
    om = np.asarray(traj.omega[:n])
    act = np.asarray(traj.action[:n])
    still = ~moved & (act != WAIT)
    return [i for i in range(1, n) if still[i] and still[i - 1] and om[i] * om[i - 1] < 0]


def test_no_in_place_oscillation_in_front_of_a_wall():
    w = _wall_world()
    steps = 200
    _, paper = rollout(w, Params.paper(), jax.random.PRNGKey(0), num_steps=steps)
    # the commitment alone: the blocked escape and evasion end a commitment on purpose (they
    # drive off), and early motion can call a wall's NEW cluster a mover
    _, new = rollout(w, Params(blocked_escape=False, evade=False, **RULES),
                     jax.random.PRNGKey(0), num_steps=steps)
    paper, new = jax.device_get(paper), jax.device_get(new)
    # the paper's rules: the robot ends on one spot, alternating its turn every step
    rev = _in_place_reversals(paper)
    assert len(rev) > steps // 3
    xy = paper.new_pose[:, :2]
    assert np.max(np.hypot(*(xy[-50:] - xy[-1]).T)) < 0.1
    # committed turn: a reversal in place needs the commitment to have ended, after at least
    # turn_commit_deg of net turning: reversals are rare and far apart
    rev = _in_place_reversals(new)
    per = math.ceil(math.radians(RULES["turn_commit_deg"]) / (Params().omega_max * Params().dt))
    assert len(rev) <= steps // per
    assert all(b - a >= per - 1 for a, b in zip(rev, rev[1:]))
    # it keeps moving: over the last 50 steps of its episode (which may end at the goal)
    xy = new.new_pose[:int(np.sum(new.active)), :2]
    assert len(xy) >= 50 and np.max(np.hypot(*(xy[-50:] - xy[-1]).T)) > 0.5


def _escape_pattern(traj):
    """One letter per step: E an escape (a blocked step that drives), b a blocked turn in
    place, c continue, m Morphin, w wait."""
    n = int(np.sum(traj.active))
    return "".join("E" if a == BLOCKED and v > 0 else "b" if a == BLOCKED else "cwmb"[a]
                   for a, v in zip(np.asarray(traj.action[:n]), np.asarray(traj.v[:n])))


def test_escape_hold_drives_out_without_turning_between_escapes():
    """In front of the wall, without the escape hold, every escape resets the committed turn,
    so the next blocked step turns in place again before escaping (E b E b ...); with
    escape_hold_s the escapes that follow one begun by the turn rule come on consecutive
    steps. (escape_hold_s is numeric: one program for both.)"""
    w = _wall_world()
    # the fallback fan off: its tight arcs pass beside the wall, so no step is blocked
    p = Params(evade=False, arc_fallback=False)
    runs = {}
    for hold_s in (0.0, 1.0):
        _, traj = rollout(w, p.replace(escape_hold_s=hold_s), jax.random.PRNGKey(0),
                          num_steps=120)
        runs[hold_s] = _escape_pattern(jax.device_get(traj))
    assert runs[0.0].count("EbE") >= 2, runs[0.0]
    assert "EbE" not in runs[1.0] and "EEEE" in runs[1.0], runs[1.0]
    n_hold = round(1.0 / p.dt)
    assert "E" * (n_hold + 2) not in runs[1.0]          # at most n_hold escapes after one


# --------------------------------------------------------------- JAX against the reference ----
# evasion, the blocked escape and the coarse memory off: the reference step (reference/step.py)
# has the livelock rules but not those three, which tests/test_evasion.py and test_memory.py
# check against their own references; the chains off too (the reference's loops over the
# ring buffer would make these the suite's slowest tests; test_perception_options.py and
# test_step_reference.py check the chains against the reference)
P = Params(n_beams=91, beam_step_deg=2.0, max_steps=80, grid_shape=(12, 12), evade=False,
           blocked_escape=False, subtarget="euclid", arc_fallback=False, assoc_chain=False,
           **RULES)
STEPS = 70


def _cases():
    rng = np.random.default_rng(7)
    out = []
    while len(out) < 5:
        w = random_world(rng, shape=(12, 12), density=0.14, n_dyn=int(rng.integers(0, 2)))
        if np.hypot(*(np.asarray(w.goal) - np.asarray(w.start[:2]))) > 3.0:
            out.append(w)
    return out


@pytest.mark.parametrize("rule", ["commit", "monitor", "fallback", "fallback_cheaper",
                                  "fallback_cheaper_calm"])
def test_reference_agrees_with_the_rules_on(rule):
    # the progress monitor with a short patience, so that recoveries happen within the cases;
    # the fallback fan of arcs (Params.arc_fallback; with each fallback_rule)
    p = {"commit": P, "monitor": P.replace(progress_s=3.0, recover_s=2.0),
         "fallback": P.replace(arc_fallback=True, fallback_rule="blocked"),
         "fallback_cheaper": P.replace(arc_fallback=True, fallback_rule="cheaper"),
         "fallback_cheaper_calm": P.replace(arc_fallback=True, fallback_rule="cheaper_calm")}[rule]
    monitor = rule != "commit"
    cases = _cases()
    n_steps = n_same = n_rule = n_recover = 0
    for w in cases:
        final, traj = rollout(w, p, jax.random.PRNGKey(0), num_steps=STEPS)
        traj = jax.device_get(traj)
        if monitor:        # the monitor (the fallback) changed this episode's decisions
            _, plain = rollout(w, P, jax.random.PRNGKey(0), num_steps=STEPS)
            n_recover += not np.array_equal(np.asarray(plain.omega), traj.omega)
        st = init_state_ref(w, p)
        for i in range(int(np.sum(traj.active))):
            st["pose"] = np.asarray(traj.pose[i], float)      # teacher forcing (see
            st["t"] = float(traj.t[i])                         # test_step_reference)
            st, rec = step_ref(w, st, p)
            n_steps += 1
            a = int(traj.action[i])
            # a blocked step without a Morphin scenario is one that the rules turned
            n_rule += a == BLOCKED and int(traj.scenario[i]) not in (STATIC_AHEAD, HEAD_ON,
                                                                    SAME_DIRECTION)
            if rec["action"] == a and rec["scenario"] == int(traj.scenario[i]):
                n_same += 1
                np.testing.assert_allclose(rec["new_pose"][:2], traj.new_pose[i][:2],
                                           atol=1e-4)
                dth = rec["new_pose"][2] - float(traj.new_pose[i][2])
                assert abs(math.remainder(dth, 2 * math.pi)) < 1e-4
    assert n_steps >= 150
    assert n_rule >= 3, "the cases do not exercise the rules"
    assert n_recover >= 2 or not monitor, f"the cases do not exercise the rule ({rule})"
    assert n_same == n_steps, f"{n_steps - n_same} of {n_steps} steps decided differently"


# ------------------------------------------------------------------- the hard safety guard ----
@pytest.mark.parametrize("res", [0.5, 0.05])
def test_hard_guard_stops_what_the_soft_guard_lets_through(res):
    """A robot already within R + margin / 2 of a perceived cell may translate under the soft
    guard alone, also into the cell; with safety_hard_m it never ends a step within
    R + safety_hard_m of one, and still moves away or along. JAX and the reference agree on
    random poses near the cell."""
    from atcm_jax.reference.motion import unicycle_ref
    from atcm_jax.reference.step import safety_stop_ref
    from atcm_jax.step import safety_stop
    from atcm_jax.window import neighbourhood_codes
    base = Params(resolution=res)
    n = int(round(5.0 / res))
    grid = np.zeros((n, n), bool)
    c = n // 2
    grid[c, c] = True                            # one occupied cell, its centre at (c r, c r)
    origin = np.zeros(2, np.float32)
    reach = base.clear_cells
    codes = neighbourhood_codes(jnp.asarray(grid), reach)
    face = c * res - res / 2                     # the cell's west face
    rng = np.random.default_rng(3)
    for hard in (0.0, 0.025):
        p = base.replace(safety_hard_m=hard)
        # 0.01 m inside the soft guard, facing the cell: the full step ends in contact
        pose = jnp.asarray([face - 0.24, c * res, 0.0], jnp.float32)
        stop = bool(safety_stop(pose, p.v_max, 0.0, codes, origin, res, p))
        assert stop == (hard > 0), (hard, stop)
        # facing away: never stopped
        away = pose.at[2].set(math.pi)
        assert not bool(safety_stop(away, p.v_max, 0.0, codes, origin, res, p))
        m = 200
        q = np.stack([face - rng.uniform(0.18, 0.4, m), c * res + rng.uniform(-0.3, 0.3, m),
                      rng.uniform(-math.pi, math.pi, m)], -1).astype(np.float32)
        v = rng.uniform(0, p.v_max, m).astype(np.float32)
        vstop = jax.vmap(safety_stop, in_axes=(0, 0) + (None,) * 5)
        jax_stop = np.asarray(vstop(jnp.asarray(q), jnp.asarray(v), 0.0, codes, origin, res, p))
        ref_stop = np.array([
            safety_stop_ref(unicycle_ref(qi.astype(float), float(vi), 0.0, float(p.dt)),
                            qi.astype(float), grid, origin, res, p) for qi, vi in zip(q, v)])
        agree, stops = int(np.sum(jax_stop == ref_stop)), int(jax_stop.sum())
        assert agree >= m - 1 and stops > 0, (agree, stops)  # float32 ties at the guard aside


def test_safety_feedback_leaves_no_frozen_step():
    """The safety layer's stop reported (``safety_feedback``, the default): a continue or
    Morphin step whose translation it stops turns in place as a blocked step, so no such step
    of a running episode stands with neither translation nor turn (without the rule such
    steps happen, and a robot frozen that way can stay so: docs/failure_modes.md's
    livelock/morphin)."""
    from atcm_jax.prediction import CONTINUE, MORPHIN
    rng = np.random.default_rng(20)
    worlds = World.stack([random_world(rng) for _ in range(16)])
    keys = jax.random.split(jax.random.PRNGKey(3), 16)
    frozen = {}
    for fb in (True, False):
        # (60 steps: without the rule the first frozen steps come at step 16 of world 5)
        _, tr = rollout_batch(worlds, Params(safety_feedback=fb), keys, num_steps=60,
                              record=True)
        tr = jax.device_get(tr)
        go = (np.asarray(tr.action) == CONTINUE) | (np.asarray(tr.action) == MORPHIN)
        still = (np.asarray(tr.v) <= 0) & (np.asarray(tr.omega) == 0)
        # (the evasion's steps, reported as Morphin, may stand on purpose: its candidate
        # paths stop where the safety layer would)
        plan = go & ~np.asarray(tr.evade)
        frozen[fb] = int(np.sum(np.asarray(tr.active) & plan & still & ~np.asarray(tr.done)))
    assert frozen[True] == 0 and frozen[False] > 0, frozen
