"""Running one episode end to end and summarising it as INTERFACE.md's `scenario` JSON."""
from __future__ import annotations

import math

import jax
import numpy as np

from .prediction import ACTION_NAMES
from .step import OUTCOME_NAMES, check_inputs, rollout

__all__ = ["run_episode", "run_planner_episode", "summarize", "events_of", "threats_of",
           "detections_of", "obstacle_name"]


def obstacle_name(truth: int):
    """Ground-truth id -> name: 0 'static', k+1 -> 'D{k+1}' (1-based, as the paper's D1..D4)."""
    if truth < 0:
        return None
    return "static" if truth == 0 else f"D{truth}"


def run_episode(world, params, key=None, num_steps: int | None = None):
    """Roll out one episode (recording the trajectory) and return (final, traj, summary).
    `params` is bound to the world's resolution first (`Params.for_resolution`)."""
    params = params.for_resolution(float(world.resolution))
    check_inputs(world, params)
    key = jax.random.PRNGKey(0) if key is None else key
    n = int(params.max_steps) if num_steps is None else int(num_steps)
    final, traj = rollout(world, params, key, num_steps=n, record=True)
    final, traj = jax.device_get((final, traj))
    return final, traj, summarize(final, traj, params, world)


def _active_steps(traj) -> int:
    return int(np.sum(np.asarray(traj.active)))


def events_of(traj, params) -> list[dict]:
    """One event each time the action changes (the first step's action included)."""
    out = []
    last = None
    n = _active_steps(traj)
    for i in range(n):
        a = int(traj.action[i])
        if a != last:
            out.append({"step": i, "t": round(float(traj.t[i]), 4),
                        "scenario": int(traj.scenario[i]), "action": ACTION_NAMES[a],
                        "obstacle": obstacle_name(int(traj.threat_truth[i])),
                        "position": [round(float(v), 3) for v in traj.pose[i][:2]]})
            last = a
    return out


def threats_of(traj) -> list[dict]:
    """One entry each time the deciding (scenario, obstacle) pair changes: the threats the
    robot reacted to, including those it met with 'continue' (scenarios 2 and 3)."""
    out = []
    last = None
    for i in range(_active_steps(traj)):
        key = (int(traj.scenario[i]), int(traj.threat_truth[i]))
        if key != last and key[0] != 0:
            out.append({"step": i, "t": round(float(traj.t[i]), 4), "scenario": key[0],
                        "action": ACTION_NAMES[int(traj.action[i])],
                        "obstacle": obstacle_name(key[1])})
        last = key
    return out


def detections_of(traj, world) -> list[dict]:
    """For each moving ground-truth obstacle classified dynamic at some step: the first step,
    and the median speed / circular-mean heading of its estimates over the steps it was."""
    n = _active_steps(traj)
    det = np.asarray(traj.det[:n])
    out = []
    for k in range(det.shape[1]):
        frames = np.nonzero(det[:, k])[0]
        if frames.size == 0:
            continue
        sp = np.asarray(traj.det_speed[:n, k])[frames]
        hd = np.asarray(traj.det_heading[:n, k])[frames]
        vel = np.asarray(world.dyn_vel[k], float)
        mean_h = math.atan2(np.mean(np.sin(hd)), np.mean(np.cos(hd)))
        out.append({"obstacle": f"D{k + 1}", "speed_mps": round(float(np.median(sp)), 4),
                    "heading_deg": round(math.degrees(mean_h) % 360.0, 2),
                    "first_step": int(frames[0]), "frames": int(frames.size),
                    "true_speed_mps": round(float(np.hypot(*vel)), 4),
                    "true_heading_deg": round(math.degrees(math.atan2(vel[1], vel[0])) % 360, 2)})
    return out


def summarize(final, traj, params, world, name: str = "") -> dict:
    steps = int(final.steps_to_end) if bool(final.done) else _active_steps(traj)
    outcome = OUTCOME_NAMES[int(final.outcome)]
    if outcome == "running":
        outcome = "timeout"          # ran out of recorded steps before max_steps
    clear = min(float(final.min_clear_static), float(final.min_clear_dynamic))
    return {
        "scenario": name, "outcome": outcome, "steps": steps,
        "time_s": round(steps * float(params.dt), 4),
        "path_length_m": round(float(final.path_length), 4),
        "min_clearance_m": round(clear, 4),
        "min_clearance_static_m": round(float(final.min_clear_static), 4),
        "min_clearance_dynamic_m": (round(float(final.min_clear_dynamic), 4)
                                    if math.isfinite(float(final.min_clear_dynamic)) else None),
        "windows": int(final.n_windows),
        "wait_steps": int(final.wait_steps),
        "action_counts": {a: int(c) for a, c in zip(ACTION_NAMES, final.action_counts)},
        "scenario_counts": [int(c) for c in final.scenario_counts],
        "cluster_overflow": int(final.overflow),
        "label_accuracy": round(int(final.n_correct) / max(int(final.n_clusters), 1), 4),
        "events": events_of(traj, params),
        "threats": threats_of(traj),
        "detections": detections_of(traj, world),
    }


def run_planner_episode(world, planner, planner_params, params, key=None,
                        num_steps: int | None = None):
    """One episode of another planner than ATCM (`atcm_jax.sim`): ``(final, traj, summary)``
    with the summary keys of `summarize` that any planner has (outcome, steps, time, path,
    clearances; the events from the planner's ``action`` record when it reports one;
    no detections: the planner is not ATCM's perception)."""
    from .sim import rollout_planner
    params = params.for_resolution(float(world.resolution))
    check_inputs(world, params)
    key = jax.random.PRNGKey(0) if key is None else key
    n = int(params.max_steps) if num_steps is None else int(num_steps)
    final, traj = rollout_planner(world, planner, planner_params, params, key, num_steps=n)
    final, traj = jax.device_get((final, traj))
    active = int(np.sum(np.asarray(traj.active)))
    steps = int(final.steps_to_end) if bool(final.done) else active
    outcome = OUTCOME_NAMES[int(final.outcome)]
    outcome = "timeout" if outcome == "running" else outcome
    m = final.metrics
    cd = float(m.min_clear_dynamic)
    events = []
    if "action" in traj.planner:
        last = None
        for i in range(active):
            a = int(traj.planner["action"][i])
            if a != last and 0 <= a < len(ACTION_NAMES):
                sc = int(traj.planner["scenario"][i]) if "scenario" in traj.planner else 0
                events.append({"step": i, "t": round(float(traj.t[i]), 4), "scenario": sc,
                               "action": ACTION_NAMES[a], "obstacle": None,
                               "position": [round(float(v), 3) for v in traj.pose[i][:2]]})
            last = a
    summary = {
        "scenario": "", "planner": planner.name, "outcome": outcome, "steps": steps,
        "time_s": round(steps * float(params.dt), 4),
        "path_length_m": round(float(m.path_length), 4),
        "min_clearance_m": round(min(float(m.min_clear_static), cd), 4),
        "min_clearance_static_m": round(float(m.min_clear_static), 4),
        "min_clearance_dynamic_m": round(cd, 4) if math.isfinite(cd) else None,
        "wait_steps": int(m.wait_steps),
        "action_counts": {a: int(c) for a, c in zip(ACTION_NAMES, m.action_counts)},
        "events": events, "detections": [],
    }
    return final, traj, summary
