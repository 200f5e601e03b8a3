"""Full-step throughput (robot-steps/s of `rollout_batch`) of the same random worlds at several
map resolutions (the 0.5 m worlds resampled: same geometry, finer cells; Params bound to each
resolution, lengths in metres). Compile time is measured apart; throughput is the median of
repeated runs.

    PYTHONPATH=$PWD python benchmarks/resolution_step.py [--resolutions 0.5 0.05] [--batch 256]
        [--steps 20] [--out benchmarks/results/resolution_step.json]
"""
from __future__ import annotations

import argparse
import sys
import time
from pathlib import Path

import jax
import numpy as np

sys.path.insert(0, str(Path(__file__).resolve().parent))
sys.path.insert(0, str(Path(__file__).resolve().parents[1] / "tests"))
from common import machine_info, time_compiled, write_json  # noqa: E402
from worldgen import random_world, resample_world  # noqa: E402

from atcm_jax import Params, World  # noqa: E402
from atcm_jax.step import rollout_batch_bound  # noqa: E402


def run(resolutions, batch, steps, out, n_unique=16) -> dict:
    rng = np.random.default_rng(0)
    base = [random_world(rng, density=0.1, n_dyn=2) for _ in range(n_unique)]
    idx = np.arange(batch) % n_unique
    rows = []
    for r in resolutions:
        worlds = base if r == 0.5 else [resample_world(w, r) for w in base]
        w = jax.tree_util.tree_map(lambda x: x[idx], World.stack(worlds))
        keys = jax.random.split(jax.random.PRNGKey(0), batch)
        p = Params().for_resolution(r)
        f = jax.jit(lambda ww, kk: rollout_batch_bound(ww, p, kk, num_steps=steps,
                                                  record=False)[0].pose)
        t0 = time.perf_counter()
        compiled = f.lower(w, keys).compile()
        compile_s = time.perf_counter() - t0
        tm = time_compiled(compiled, w, keys, repeats=3, min_time=1.0)
        rate = batch * steps / tm["median_s"]
        rows.append({"resolution": r, "grid": list(np.asarray(worlds[0].occupancy).shape),
                     "scan_cells": p.scan_cells, "batch": batch, "steps": steps,
                     "compile_s": compile_s, **tm, "robot_steps_per_s": rate})
        print(f"r {r:5.3f} m  grid {rows[-1]['grid']}  {rate:10.0f} robot-steps/s  "
              f"(median {tm['median_s']:.3f} s, compile {compile_s:.1f} s)", flush=True)
    result = {"benchmark": "resolution_step", "machine": machine_info(), "rows": rows}
    write_json(out, result)
    return result


if __name__ == "__main__":
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--resolutions", type=float, nargs="+", default=[0.5, 0.05])
    ap.add_argument("--batch", type=int, default=256)
    ap.add_argument("--steps", type=int, default=20)
    ap.add_argument("--out", default=str(Path(__file__).parent / "results" /
                                         "resolution_step.json"))
    a = ap.parse_args()
    run(a.resolutions, a.batch, a.steps, a.out)
