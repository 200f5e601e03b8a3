"""Full-step throughput (robot-steps/s of `rollout_batch`) of the same random worlds at several
map resolutions (the 0.5 m worlds resampled: same geometry, finer cells; Params bound to each
resolution, lengths in metres). Compile time is measured apart; every configuration is
compiled first and then timed once a round, in turn, for ``--rounds`` rounds: throughput is
the median over the rounds, and the ratio to the first resolution is taken within each round
(the load of a shared machine drifts within minutes) and reported as the median of the rounds.

    PYTHONPATH=$PWD python benchmarks/resolution_step.py [--resolutions 0.5 0.05] [--batch 256]
        [--steps 20] [--rounds 5] [--variant NAME=JSON ...] [--no-tables]
        [--out benchmarks/results/resolution_step.json]

``--no-tables`` also runs every fine resolution with ``Params(scan_tables=False)`` (the
scanner testing every crossing, as before the tables were wired into the rollouts), in the
same process, for a before/after pair.
"""
from __future__ import annotations

import argparse
import json
import sys
import time
from pathlib import Path

import jax
import numpy as np

sys.path.insert(0, str(Path(__file__).resolve().parent))
sys.path.insert(0, str(Path(__file__).resolve().parents[1] / "tests"))
from common import machine_info, write_json  # noqa: E402
from worldgen import random_world, resample_world  # noqa: E402

from atcm_jax import Params, World  # noqa: E402
from atcm_jax.scan import FINE_MIN_CELLS, map_tables  # noqa: E402
from atcm_jax.step import rollout_batch_bound  # noqa: E402


def run(resolutions, batch, steps, out, n_unique=16, no_tables=False, window_cell=None,
        rounds=5, variants=None) -> dict:
    """`variants`: ``{name: {Params field: value}}``, each run at every resolution (default
    ``{"defaults": {}}``); the ratios are to the first configuration (first variant, first
    resolution)."""
    variants = variants or {"defaults": {}}
    rng = np.random.default_rng(0)
    base = [random_world(rng, density=0.1, n_dyn=2) for _ in range(n_unique)]
    idx = np.arange(batch) % n_unique
    runs = []
    for name, fields in variants.items():
        for r in resolutions:
            runs.append((r, True, name, fields))
            if no_tables and Params().for_resolution(r).scan_cells >= FINE_MIN_CELLS:
                runs.append((r, False, name, fields))
    # every configuration compiled first, then timed in turn, round after round: on a shared
    # machine the load drifts within minutes, and the ratios are taken within a round
    cases = []
    for r, tables, name, fields in runs:
        worlds = base if r == 0.5 else [resample_world(w, r) for w in base]
        w = jax.tree_util.tree_map(lambda x: x[idx], World.stack(worlds))
        keys = jax.random.split(jax.random.PRNGKey(0), batch)
        p = Params(**{"scan_tables": tables, "window_cell": window_cell,
                      **fields}).for_resolution(r)
        f = jax.jit(lambda ww, kk, p=p: rollout_batch_bound(ww, p, kk, num_steps=steps,
                                                            record=False)[0].pose)
        t0 = time.perf_counter()
        compiled = f.lower(w, keys).compile()
        compile_s = time.perf_counter() - t0
        # the rollout builds the scanner's tables once, before its time loop: timed alone,
        # for the rate of the steps themselves
        build = None
        if p.scan_tables and p.scan_cells >= FINE_MIN_CELLS:
            build = jax.jit(lambda ww, p=p: map_tables(ww, p)).lower(w).compile()
        cases.append(dict(r=r, tables=tables, name=name, fields=fields, p=p, w=w, keys=keys,
                          compiled=compiled, build=build, compile_s=compile_s, grid=list(
                              np.asarray(worlds[0].occupancy).shape), call_s=[], build_s=[]))
    def once(fn, *args):
        t0 = time.perf_counter()
        jax.block_until_ready(fn(*args))
        return time.perf_counter() - t0

    for c in cases:                                   # warm-up calls
        once(c["compiled"], c["w"], c["keys"])
        if c["build"] is not None:
            once(c["build"], c["w"])
    for k in range(rounds):
        for c in cases:
            c["call_s"].append(once(c["compiled"], c["w"], c["keys"]))
            c["build_s"].append(float(np.median([once(c["build"], c["w"]) for _ in range(3)]))
                                if c["build"] is not None else 0.0)
        print(f"round {k + 1}: " + "  ".join(
            f"{c['name']} {c['r']:.3f} m {batch * steps / c['call_s'][-1]:.0f}" for c in cases),
              flush=True)
    rows = []
    ref = cases[0]
    for c in cases:
        call, bld = np.asarray(c["call_s"]), np.asarray(c["build_s"])
        rate = batch * steps / call
        step_rate = batch * steps / np.maximum(call - bld, 1e-9)
        ratio = rate / (batch * steps / np.asarray(ref["call_s"]))
        ratio_wo = step_rate / (batch * steps / np.asarray(ref["call_s"]))
        rows.append({"variant": c["name"], "params": c["fields"], "resolution": c["r"],
                     "grid": c["grid"], "scan_cells": c["p"].scan_cells,
                     "scan_tables": c["tables"], "window_cell": window_cell, "batch": batch,
                     "steps": steps, "rounds": rounds, "compile_s": c["compile_s"],
                     "median_s": float(np.median(call)), "call_s": call.tolist(),
                     "robot_steps_per_s": float(np.median(rate)),
                     "tables_build_s": float(np.median(bld)),
                     "robot_steps_per_s_without_build": float(np.median(step_rate)),
                     "ratio_to_first": float(np.median(ratio)),
                     "ratio_to_first_without_build": float(np.median(ratio_wo)),
                     "ratio_to_first_rounds": ratio.tolist()})
        print(f"{c['name']}: r {c['r']:5.3f} m  tables {c['tables']!s:5}  grid {c['grid']}  "
              f"{rows[-1]['robot_steps_per_s']:10.0f} robot-steps/s "
              f"({rows[-1]['robot_steps_per_s_without_build']:.0f} without the tables' build "
              f"{rows[-1]['tables_build_s']:.2f} s); to {ref['name']} {ref['r']} m, "
              f"median of the rounds "
              f"{100 * rows[-1]['ratio_to_first']:.1f} % "
              f"({100 * rows[-1]['ratio_to_first_without_build']:.1f} %) "
              f"(compile {c['compile_s']:.1f} s)", flush=True)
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
    ap.add_argument("--variant", action="append", default=[], metavar="NAME=JSON",
                    help="Params fields of a variant, run at every resolution (repeatable; "
                         "default: the defaults alone)")
    ap.add_argument("--rounds", type=int, default=5,
                    help="rounds of timing, every configuration once a round (ratios per round)")
    ap.add_argument("--out", default=str(Path(__file__).parent / "results" /
                                         "resolution_step.json"))
    a = ap.parse_args()
    run(a.resolutions, a.batch, a.steps, a.out, no_tables=a.no_tables,
        window_cell=a.window_cell, rounds=a.rounds,
        variants={k: json.loads(v) for k, v in (x.split("=", 1) for x in a.variant)} or None)
