"""Full-step throughput (robot-steps/s of `rollout_batch`) of the same random worlds at several
map resolutions (the 0.5 m worlds resampled: same geometry, finer cells; Params bound to each
resolution, lengths in metres). Compile time is measured apart; throughput is the median of
repeated runs.

    PYTHONPATH=$PWD python benchmarks/resolution_step.py [--resolutions 0.5 0.05] [--batch 256]
        [--steps 20] [--no-tables] [--out benchmarks/results/resolution_step.json]

``--no-tables`` also runs every fine resolution with ``Params(scan_tables=False)`` (the
scanner testing every crossing, as before the tables were wired into the rollouts), in the
same process, for a before/after pair.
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
from atcm_jax.scan import FINE_MIN_CELLS, map_tables  # noqa: E402
from atcm_jax.step import rollout_batch_bound  # noqa: E402


def run(resolutions, batch, steps, out, n_unique=16, no_tables=False, window_cell=None) -> dict:
    rng = np.random.default_rng(0)
    base = [random_world(rng, density=0.1, n_dyn=2) for _ in range(n_unique)]
    idx = np.arange(batch) % n_unique
    rows = []
    runs = []
    for r in resolutions:
        runs.append((r, True))
        if no_tables and Params().for_resolution(r).scan_cells >= FINE_MIN_CELLS:
            runs.append((r, False))
    for r, tables in runs:
        worlds = base if r == 0.5 else [resample_world(w, r) for w in base]
        w = jax.tree_util.tree_map(lambda x: x[idx], World.stack(worlds))
        keys = jax.random.split(jax.random.PRNGKey(0), batch)
        p = Params(scan_tables=tables, window_cell=window_cell).for_resolution(r)
        f = jax.jit(lambda ww, kk: rollout_batch_bound(ww, p, kk, num_steps=steps,
                                                  record=False)[0].pose)
        t0 = time.perf_counter()
        compiled = f.lower(w, keys).compile()
        compile_s = time.perf_counter() - t0
        tm = time_compiled(compiled, w, keys, repeats=3, min_time=1.0)
        rate = batch * steps / tm["median_s"]
        # the rollout builds the scanner's tables once, before its time loop: timed alone,
        # for the rate of the steps themselves
        build = jax.jit(lambda ww: map_tables(ww, p))
        build_s = (time_compiled(build.lower(w).compile(), w, repeats=3)["median_s"]
                   if p.scan_tables and p.scan_cells >= FINE_MIN_CELLS else 0.0)
        step_rate = batch * steps / max(tm["median_s"] - build_s, 1e-9)
        rows.append({"resolution": r, "grid": list(np.asarray(worlds[0].occupancy).shape),
                     "scan_cells": p.scan_cells, "scan_tables": tables,
                     "window_cell": window_cell, "batch": batch, "steps": steps,
                     "compile_s": compile_s, **tm, "robot_steps_per_s": rate,
                     "tables_build_s": build_s, "robot_steps_per_s_without_build": step_rate})
        print(f"r {r:5.3f} m  tables {tables!s:5}  grid {rows[-1]['grid']}  "
              f"{rate:10.0f} robot-steps/s ({step_rate:.0f} without the tables' build "
              f"{build_s:.2f} s)  "
              f"(median {tm['median_s']:.3f} s, compile {compile_s:.1f} s)", flush=True)
    result = {"benchmark": "resolution_step", "machine": machine_info(), "rows": rows}
    write_json(out, result)
    return result


if __name__ == "__main__":
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--resolutions", type=float, nargs="+", default=[0.5, 0.05])
    ap.add_argument("--batch", type=int, default=256)
    ap.add_argument("--steps", type=int, default=20)
    ap.add_argument("--no-tables", action="store_true",
                    help="also run fine resolutions with Params(scan_tables=False)")
    ap.add_argument("--window-cell", type=float, default=None,
                    help="Params.window_cell (default None: the map's own cells)")
    ap.add_argument("--out", default=str(Path(__file__).parent / "results" /
                                         "resolution_step.json"))
    a = ap.parse_args()
    run(a.resolutions, a.batch, a.steps, a.out, no_tables=a.no_tables,
        window_cell=a.window_cell)
