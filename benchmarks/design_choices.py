"""Measure the gap-filling defaults of the closed loop on default random worlds: the Morphin fan
axis (`arc_axis`) and how much of each arc must be free (`arc_check_frac`).

    python benchmarks/design_choices.py [--episodes 256] [--out benchmarks/results/design_choices.json]

Every configuration runs the same worlds and keys (episode i: world and rollout keys from
(seed, i)); rates are over feasible worlds with Wilson 95 % intervals.
"""
from __future__ import annotations

import argparse
import json
import math
import sys
import time
from pathlib import Path

import jax
import jax.numpy as jnp
import numpy as np

from atcm_jax import Params
from atcm_jax.step import COLLISION, SUCCESS, TIMEOUT, rollout_batch
from atcm_jax.worldgen import random_worlds

sys.path.insert(0, str(Path(__file__).resolve().parent))
from common import machine_info, write_json  # noqa: E402


def wilson(k, n, z=1.96):
    if n == 0:
        return (0.0, 1.0)
    p = k / n
    den = 1 + z * z / n
    c = (p + z * z / (2 * n)) / den
    h = z * math.sqrt(p * (1 - p) / n + z * z / (4 * n * n)) / den
    return (max(0.0, c - h), min(1.0, c + h))


def run(configs, episodes, seed=0, chunk=256):
    rows = []
    base = Params()
    worlds, info = random_worlds(jax.random.PRNGKey(seed), episodes, base)
    feas = np.asarray(info["feasible"]) if isinstance(info, dict) else np.asarray(info.feasible)
    keys = jax.random.split(jax.random.PRNGKey(seed + 1), episodes)
    for name, changes in configs:
        p = base.replace(**changes)
        t0 = time.perf_counter()
        outs = []
        for i in range(0, episodes, chunk):
            sl = slice(i, i + chunk)
            w = jax.tree_util.tree_map(lambda x: x[sl], worlds)
            final, _ = rollout_batch(w, p, keys[sl], num_steps=int(p.max_steps), record=False)
            outs.append(np.asarray(final.outcome))
        out = np.concatenate(outs)[feas]
        n = len(out)
        row = {"config": name, "changes": changes, "feasible_episodes": int(n),
               "seconds": time.perf_counter() - t0}
        for lab, code in (("success", SUCCESS), ("collision", COLLISION), ("timeout", TIMEOUT)):
            k = int(np.sum(out == code))
            row[f"{lab}_rate"] = k / max(n, 1)
            row[f"{lab}_ci95"] = wilson(k, n)
        rows.append(row)
        print(f"{name:34s} success {row['success_rate']:.3f} "
              f"[{row['success_ci95'][0]:.3f}, {row['success_ci95'][1]:.3f}]  collision "
              f"{row['collision_rate']:.3f}  timeout {row['timeout_rate']:.3f}  "
              f"({n} feasible, {row['seconds']:.0f} s)", flush=True)
    return rows


CONFIGS = [
    ("heading axis, whole arc (default)", {}),
    ("heading axis, first half of arc", {"arc_check_frac": 0.5}),
    ("obstacle axis (SPEC), whole arc", {"arc_axis": "obstacle"}),
    ("obstacle axis (SPEC), first half", {"arc_axis": "obstacle", "arc_check_frac": 0.5}),
]

if __name__ == "__main__":
    ap = argparse.ArgumentParser()
    ap.add_argument("--episodes", type=int, default=256)
    ap.add_argument("--out", default=str(Path(__file__).parent / "results" / "design_choices.json"))
    a = ap.parse_args()
    rows = run(CONFIGS, a.episodes)
    write_json(a.out, {"benchmark": "design_choices", "machine": machine_info(),
                       "episodes": a.episodes, "rows": rows})
