"""The paper's three experiments (SPEC §9) as worlds: what the paper reports must come out of
the algorithm. Nothing here steers the robot; the worlds only place obstacles."""
import json
import subprocess
import sys

import jax
import numpy as np
import pytest

from atcm_jax import Params
from atcm_jax.maps import paper_world
from atcm_jax.scenario import run_episode

P = Params()
TABLE1 = {"D1": (0.450, 80.83), "D2": (0.760, 62.47), "D3": (0.510, 91.05), "D4": (0.805, 180.09)}


@pytest.fixture(scope="module")
def runs():
    return {name: run_episode(paper_world(name, P), P, jax.random.PRNGKey(0))[2]
            for name in ("static", "dynamic", "mixed")}


def _has(items, **want):
    return any(all(e.get(k) == v for k, v in want.items()) for e in items)


@pytest.mark.parametrize("name", ["static", "dynamic", "mixed"])
def test_reaches_the_target_without_collision(runs, name):
    s = runs[name]
    assert s["outcome"] == "success", s["outcome"]
    assert s["min_clearance_m"] > 0.0
    assert s["windows"] >= 2                       # rolling windows V1, V2, ...


def test_static_calls_morphin_for_static_obstacles(runs):
    s = runs["static"]
    assert _has(s["events"], action="morphin", obstacle="static")
    assert s["detections"] == []                    # nothing moves, nothing is called dynamic


def test_dynamic_continue_wait_morphin(runs):
    s = runs["dynamic"]
    # Ob1 crosses and clears the path before the robot gets there: scenario 2, continue
    assert _has(s["threats"], obstacle="D1", scenario=2, action="continue")
    assert not _has(s["events"], obstacle="D1", action="wait")
    # Ob2 meets the robot at the crossing point: wait until it has passed
    assert _has(s["events"], obstacle="D2", scenario=4, action="wait")
    # Ob3 comes head-on: Morphin (a threat entry: the robot may already be on a Morphin arc,
    # for Ob3 still labelled NEW, when Ob3 becomes the head-on threat, so no new event)
    assert _has(s["threats"], obstacle="D3", scenario=5, action="morphin")
    assert {d["obstacle"] for d in s["detections"]} == {"D1", "D2", "D3"}


def test_mixed_events_and_detections(runs):
    s = runs["mixed"]
    morphin_static = [e for e in s["events"] if e["action"] == "morphin" and e["scenario"] == 1]
    assert len(morphin_static) >= 2                 # at A (S1) and at D (S3)
    assert _has(s["events"], obstacle="D3", scenario=4, action="wait")     # O1
    assert _has(s["threats"], obstacle="D4", scenario=5)                   # O2, head-on
    det = {d["obstacle"]: d for d in s["detections"]}
    assert set(det) == set(TABLE1)
    # Table 1: the speeds the robot estimated for D1-D4 are within 10 %
    for k in TABLE1:
        assert abs(det[k]["speed_mps"] - TABLE1[k][0]) <= 0.10 * TABLE1[k][0], det[k]
    # D3's and D4's headings: the track check keeps pairings of two different obstacles out
    for k in ("D3", "D4"):
        err = (det[k]["heading_deg"] - TABLE1[k][1] + 180.0) % 360.0 - 180.0
        assert abs(err) <= 25.0, det[k]


def test_scenario_cli_writes_figure_animation_and_json(tmp_path):
    out = subprocess.run([sys.executable, "-m", "atcm_jax", "scenario", "mixed", "--out",
                          str(tmp_path), "--json"], capture_output=True, text=True, timeout=600)
    assert out.returncode == 0, out.stderr
    res = json.loads(out.stdout.strip().splitlines()[-1])
    for key in ("scenario", "outcome", "steps", "time_s", "path_length_m", "min_clearance_m",
                "events", "detections"):
        assert key in res
    assert res["scenario"] == "mixed"
    for f in ("scenario_mixed.png", "scenario_mixed.gif", "mixed_trajectory.npz", "mixed.json"):
        assert (tmp_path / f).stat().st_size > 1000
    assert not [p for p in tmp_path.iterdir() if p.name.startswith(".")]
    for e in res["events"]:
        assert set(e) >= {"step", "t", "scenario", "action", "obstacle"}
        assert e["action"] in ("continue", "wait", "morphin", "blocked")
    for d in res["detections"]:
        assert set(d) >= {"obstacle", "speed_mps", "heading_deg", "first_step"}
    traj = np.load(tmp_path / "mixed_trajectory.npz")
    assert traj["pose"].shape == (res["steps"], 3)


def test_mixed_with_eq12_association_and_eq6_centres():
    """The mixed experiment with the estimator the defaults had before issue 17's options
    (Eq. 12 arg-max association, Eq. 6 centres, the paper's wait ranking; the track check at
    the midpoint kept), with the decision rules it was measured with (no blocked escape, no
    early motion, no evasion hold, movers out of view remembered for 2 s): it still succeeds
    and gives Table 1's speeds within 10 %. (With the 4 s memory of the defaults this
    estimator's wrong velocities are remembered longer and this run collides with D3:
    docs/failure_modes.md, Sessions 24-25.)"""
    p = Params(association="argmax", center_fit="polar", reject_static_partner=False,
               assoc_predict=False, reject_present_partner=False, wait_safe=False,
               track_halfway=False, assoc_chain=False, blocked_escape=False, early_speed=0.0,
               evade_hold_s=0.0, evade_persist_s=2.0)
    s = run_episode(paper_world("mixed", p), p, jax.random.PRNGKey(0))[2]
    assert s["outcome"] == "success", s["outcome"]
    det = {d["obstacle"]: d for d in s["detections"]}
    assert set(det) == set(TABLE1)
    for k, (speed, head) in TABLE1.items():
        assert abs(det[k]["speed_mps"] - speed) <= 0.10 * speed, det[k]
    for k in ("D3", "D4"):
        err = (det[k]["heading_deg"] - TABLE1[k][1] + 180.0) % 360.0 - 180.0
        assert abs(err) <= 25.0, det[k]


def test_mixed_table1_headings_with_the_defaults(runs):
    """With the defaults (issue 17's association and circle-fit centres) every Table 1 heading
    is within 5 deg as well (the Eq. 12 / Eq. 6 estimator above needs 25 deg for D3 / D4)."""
    det = {d["obstacle"]: d for d in runs["mixed"]["detections"]}
    for k, (speed, head) in TABLE1.items():
        assert abs((det[k]["heading_deg"] - head + 180.0) % 360.0 - 180.0) <= 5.0, det[k]
