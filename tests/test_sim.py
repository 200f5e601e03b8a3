"""The planner-agnostic simulator (`atcm_jax.sim`): limits, motion, contact, episode end,
frozen episodes, batches, and the planners it runs (a constant command, follow-the-gap, DWA)."""
import math

import jax
import jax.numpy as jnp
import numpy as np
import pytest

from atcm_jax import Params, World
from atcm_jax.maps import paper_world
from atcm_jax.planners import Planner, get_planner
from atcm_jax.planners import dwa as D
from atcm_jax.reference import unicycle_ref
from atcm_jax.sim import (COLLISION, SUCCESS, TIMEOUT, rollout_planner,
                          rollout_planner_batch)

P = Params(max_steps=60)


def _const(v, w):
    """A planner that always commands (v, w) and records what it saw."""
    return Planner(name="const", init=lambda obs, pp, params, shape: jnp.zeros(()),
                   plan=lambda obs, st, pp, params: (jnp.asarray(v), jnp.asarray(w), st + 1,
                                                     {"n_finite": jnp.sum(jnp.isfinite(
                                                         obs.ranges)), "action": 0}))


def _open_world(goal=(9.0, 1.0), start=(1.0, 1.0, 0.0)):
    occ = np.zeros((20, 20), bool)
    occ[:, 19] = True
    return World.from_grid(occ, 0.5, (0.0, 0.0), start, goal)


def test_command_is_clipped_and_the_pose_follows_the_unicycle():
    w = _open_world()
    final, traj = rollout_planner(w, _const(3.0, 9.0), None, P, jax.random.PRNGKey(0),
                                  num_steps=5)
    assert np.allclose(np.asarray(traj.v), P.v_max)
    assert np.allclose(np.asarray(traj.omega), P.omega_max)
    pose = np.asarray(w.start, float)
    for i in range(5):
        assert np.allclose(np.asarray(traj.pose[i]), pose, atol=1e-5)
        pose = unicycle_ref(pose, P.v_max, P.omega_max, P.dt)
    assert int(final.planner) == 5                       # the planner's state is carried


def test_driving_into_the_wall_is_a_collision_and_the_episode_freezes():
    w = _open_world(goal=(1.0, 8.0), start=(5.0, 1.0, 0.0))
    final, traj = rollout_planner(w, _const(0.5, 0.0), None, P, jax.random.PRNGKey(0),
                                  num_steps=60)
    assert int(final.outcome) == COLLISION
    n = int(final.steps_to_end)
    # the wall's face is at x = 9.25: the robot (R = 0.2) touches it once x >= 9.05
    x = np.asarray(traj.new_pose[:n, 0])
    assert x[-1] + P.robot_radius >= 9.25 - 1e-4 and x[-2] + P.robot_radius < 9.25
    assert not np.asarray(traj.active[n:]).any()
    assert np.allclose(np.asarray(traj.pose[n:]), np.asarray(final.sim.pose))
    assert float(final.metrics.min_clear_static) <= 1e-4
    assert int(final.metrics.action_counts[0]) == n


def test_reaching_the_goal_is_a_success_and_a_timeout_ends_at_max_steps():
    w = _open_world(goal=(3.0, 1.0))
    final, _ = rollout_planner(w, _const(0.5, 0.0), None, P, jax.random.PRNGKey(0),
                               num_steps=40)
    assert int(final.outcome) == SUCCESS
    assert int(final.steps_to_end) == math.ceil((2.0 - P.goal_tol) / (P.v_max * P.dt) - 1e-6)
    final, _ = rollout_planner(w, _const(0.0, 0.5), None, P, jax.random.PRNGKey(0),
                               num_steps=80)
    assert int(final.outcome) == TIMEOUT and int(final.steps_to_end) == P.max_steps
    assert int(final.metrics.wait_steps) == P.max_steps


def test_batch_equals_single_episodes():
    ws = [paper_world(n, P) for n in ("static", "dynamic", "mixed")]
    keys = jax.random.split(jax.random.PRNGKey(3), 3)
    gap = get_planner("atcm_jax.planners.gap:PLANNER")
    fb, tb = rollout_planner_batch(World.stack(ws), gap, None, P, keys, num_steps=30,
                                   record=True)
    for i, w in enumerate(ws):
        f1, t1 = rollout_planner(w, gap, None, P, keys[i], num_steps=30)
        np.testing.assert_allclose(np.asarray(tb.pose[i]), np.asarray(t1.pose), atol=1e-5)
        assert int(fb.outcome[i]) == int(f1.outcome)


def test_get_planner_names_and_refusals():
    assert get_planner("atcm") is None
    assert get_planner("dwa").name == "dwa"
    assert get_planner("atcm-sim").name == "atcm" and get_planner("atcm-sim").metrics
    assert get_planner("atcm_jax.planners.gap:PLANNER").name == "gap"
    for bad, match in (("nope", "MODULE:ATTR"), ("no_such_module_x:P", "cannot import"),
                       ("atcm_jax.planners.gap:NOPE", "no attribute"),
                       ("atcm_jax.planners.gap:init", "not an atcm_jax.planners.Planner")):
        with pytest.raises(ValueError, match=match):
            get_planner(bad)


def test_dwa_reaches_the_goal_of_the_static_experiment_without_contact():
    w = paper_world("static", Params())
    final, traj = rollout_planner(w, D.PLANNER, D.DWAParams(), Params(),
                                  jax.random.PRNGKey(0), num_steps=300, record=False)
    assert int(final.outcome) == SUCCESS
    assert float(final.metrics.min_clear_static) > 0.1


def test_evaluate_runs_a_planner_with_both_engines_and_records_it(tmp_path):
    """`evaluate(planner=...)`: the same records from both engines, the planner in the run's
    identity (a resume with another planner is refused), and `compare` pairs the runs."""
    import json
    from atcm_jax.compare import compare
    from atcm_jax.evaluate import evaluate
    from atcm_jax.store import Store
    P40 = Params(max_steps=40)
    gap = "atcm_jax.planners.gap:PLANNER"
    runs = {}
    for eng in ("stream", "batch"):
        s = evaluate(12, P40, batch=4, seed=9, num_steps=40, engine=eng, planner=gap,
                     out=tmp_path / eng)
        assert s["planner"] == gap
        with Store.open(s["store"], readonly=True) as st:
            runs[eng] = list(st.records())
            info = st.run_info()
    assert runs["stream"] == runs["batch"]
    assert json.loads(info["params"])["planner"] == gap
    assert sum(r["act_continue"] + r["act_wait"] for r in runs["stream"]) > 0
    with pytest.raises(ValueError, match="params differ"):
        evaluate(12, P40, batch=4, seed=9, num_steps=40, planner="dwa", out=tmp_path / "batch",
                 resume=True)
    c = compare(tmp_path / "stream", tmp_path / "batch")
    assert c["paired"] == sum(r["feasible"] for r in runs["stream"])
    assert c["success_diff"] == 0 and c["mcnemar_p"] == 1.0
    assert c["a"]["planner"] == gap


def test_scenario_command_runs_another_planner(tmp_path):
    """`atcm-jax scenario static --planner MODULE:ATTR --json`: the summary of INTERFACE.md
    with the planner named, its figure and trajectory written."""
    import json
    import subprocess
    import sys
    env = dict(__import__("os").environ, MPLBACKEND="Agg", JAX_PLATFORMS="cpu",
               ATCM_JAX_CACHE="")
    p = subprocess.run([sys.executable, "-m", "atcm_jax", "scenario", "static", "--planner",
                        "atcm_jax.planners.gap:PLANNER", "--steps", "40", "--out",
                        str(tmp_path), "--json"], capture_output=True, text=True, env=env)
    assert p.returncode == 0, p.stderr
    s = json.loads(p.stdout.strip().splitlines()[-1])
    assert s["planner"] == "atcm_jax.planners.gap:PLANNER" and s["detections"] == []
    for k in ("scenario", "outcome", "steps", "time_s", "path_length_m", "min_clearance_m",
              "events"):
        assert k in s
    assert s["outcome"] in ("success", "collision", "timeout") and 1 <= s["steps"] <= 40
    assert all(e["action"] in ("continue", "wait", "morphin", "blocked") for e in s["events"])
    import os
    assert os.path.exists(s["files"]["figure"]) and os.path.exists(s["files"]["trajectory"])
