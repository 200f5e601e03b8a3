"""What the robot was doing when it collided, on random worlds (issue 4 follow-up).

Rolls --episodes default random worlds (`atcm_jax.worldgen`) out with the hard policy and,
for every collision, records whether it was with a dynamic obstacle or a static cell
(which clearance reached 0) and the action of the step that ended the episode.

    python benchmarks/collision_causes.py [--episodes 1024] [--steps 400] [--seed S]
        [--motion-gate M] [--out PATH]

Also reports the perception quality over the same episodes: label accuracy, and the mean
speed / heading error of the clusters labelled dynamic on moving obstacles (with how many
there were), and the share of the collisions whose last step was a WAIT or a BLOCKED one
(issue 15's measure of collisions "while standing"). Writes
``benchmarks/results/collision_causes.json`` (``..._gate<M>`` with a non-default
``--motion-gate``, ``..._seed<S>`` with a non-default ``--seed``; ``--out`` names the file).
"""
from __future__ import annotations

import argparse
import collections
import json
import sys
from pathlib import Path

import jax
import numpy as np

sys.path.insert(0, str(Path(__file__).resolve().parent.parent))
sys.path.insert(0, str(Path(__file__).resolve().parent))
from common import machine_info, write_json        # noqa: E402
from failure_modes import WAIT_OR_BLOCKED          # noqa: E402

from atcm_jax import Params                        # noqa: E402
from atcm_jax.prediction import ACTION_NAMES       # noqa: E402
from atcm_jax.step import COLLISION, OUTCOME_NAMES, rollout_batch  # noqa: E402
from atcm_jax.worldgen import random_worlds        # noqa: E402


def main(argv=None):
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--episodes", type=int, default=1024)
    ap.add_argument("--steps", type=int, default=400)
    ap.add_argument("--seed", type=int, default=0)
    ap.add_argument("--motion-gate", type=float, default=None,
                    help="Params.motion_gate (m; 0: the track check off)")
    ap.add_argument("--out", type=Path, default=None,
                    help="the JSON file to write (default: benchmarks/results/, named as above)")
    a = ap.parse_args(argv)
    p = Params() if a.motion_gate is None else Params(motion_gate=a.motion_gate)
    worlds, info = random_worlds(jax.random.PRNGKey(a.seed), a.episodes, p)
    keys = jax.random.split(jax.random.PRNGKey(a.seed + 1), a.episodes)
    final, _ = rollout_batch(worlds, p, keys, num_steps=a.steps, record=False)
    final = jax.device_get(final)
    feasible = np.asarray(info["feasible"]) if isinstance(info, dict) and "feasible" in info \
        else np.ones(a.episodes, bool)
    out = np.asarray(final.outcome)[feasible]
    # "running": neither success nor collision within --steps (max_steps may be larger)
    counts = collections.Counter(OUTCOME_NAMES[int(o)] for o in out)
    col = out == COLLISION
    dyn = (np.asarray(final.min_clear_dynamic)[feasible] <= 0) & col
    last = np.asarray(final.last_action)[feasible]
    by_action = collections.Counter(
        (("dynamic" if d else "static"), ACTION_NAMES[int(x)])
        for d, x, c in zip(dyn, last, col) if c)
    res = {"episodes": int(feasible.sum()), "steps": a.steps, "outcomes": dict(counts),
           "collisions_dynamic": int(dyn.sum()), "collisions_static": int(col.sum() - dyn.sum()),
           "collisions_by_kind_and_last_action": {f"{k[0]} / {k[1]}": v
                                                  for k, v in by_action.most_common()}}
    standing = sum(v for k, v in by_action.items() if k[1] in WAIT_OR_BLOCKED)
    res["collisions_wait_or_blocked"] = standing
    res["collisions_wait_or_blocked_share"] = round(standing / max(int(col.sum()), 1), 4)
    f = jax.tree_util.tree_map(lambda x: np.asarray(x)[feasible], final)
    n_motion = int(f.motion_count.sum())
    res["perception"] = {
        "motion_gate_m": float(p.motion_gate),
        "label_accuracy": round(float(f.n_correct.sum() / max(f.n_clusters.sum(), 1)), 4),
        "dynamic_clusters_on_moving_obstacles": n_motion,
        "mean_speed_error_mps": round(float(f.speed_err_sum.sum() / max(n_motion, 1)), 4),
        "mean_heading_error_deg": round(float(np.degrees(f.heading_err_sum.sum()
                                                         / max(n_motion, 1))), 2)}
    res["machine"] = machine_info()
    name = ("collision_causes" + ("" if a.motion_gate is None else f"_gate{a.motion_gate:g}")
            + ("" if a.seed == 0 else f"_seed{a.seed}") + ".json")
    res["seed"] = a.seed
    write_json(a.out or Path(__file__).resolve().parent / "results" / name, res)
    print(json.dumps(res, indent=1))


if __name__ == "__main__":
    main()
