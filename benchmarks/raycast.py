"""Raycast throughput: beams/s of the JAX scanner at several batch sizes, and of the NumPy
reference. Compile time is measured apart (lower().compile()); throughput is the median of
repeated runs with block_until_ready.

    python benchmarks/raycast.py [--batches 1 64 1024 4096] [--out benchmarks/results/raycast.json]
                                 [--resolution 0.05]

``--resolution R``: the same random 0.5 m worlds resampled at R m per cell (same geometry,
``ceil(4 m / R)`` crossings per beam), with the Params bound to R (lengths in metres).
"""
from __future__ import annotations

import argparse
import statistics
import sys
import time
from pathlib import Path

import jax
import jax.numpy as jnp
import numpy as np

sys.path.insert(0, str(Path(__file__).resolve().parent))
sys.path.insert(0, str(Path(__file__).resolve().parents[1] / "tests"))
from common import machine_info, time_compiled, write_json  # noqa: E402
from worldgen import random_world, resample_world  # noqa: E402

from atcm_jax import Params, World, scan_batch  # noqa: E402
from atcm_jax.reference import scan_ref  # noqa: E402


def make_batch(n_unique: int, batch: int, seed: int = 0, resolution: float = 0.5):
    rng = np.random.default_rng(seed)
    worlds = [random_world(rng, density=0.15, n_dyn=4) for _ in range(n_unique)]
    if resolution != 0.5:
        worlds = [resample_world(w, resolution) for w in worlds]
    idx = np.arange(batch) % n_unique
    stacked = World.stack(worlds)
    w = jax.tree_util.tree_map(lambda x: x[idx], stacked)
    poses = jnp.stack([worlds[i].start for i in idx])
    return worlds, w, poses


def run(batches, out, ref_scans: int = 8, resolution: float = 0.5) -> dict:
    params = Params().for_resolution(resolution)
    f = jax.jit(lambda w, p: scan_batch(w, p, 0.5, params).ranges)
    rows = []
    worlds = None
    for b in batches:
        worlds, w, poses = make_batch(min(b, 64), b, resolution=resolution)
        t0 = time.perf_counter()
        compiled = f.lower(w, poses).compile()
        compile_s = time.perf_counter() - t0
        tm = time_compiled(compiled, w, poses, repeats=7, min_time=1.0)
        rate = b * params.n_beams / tm["median_s"]
        rows.append({"batch": b, "compile_s": compile_s, **tm, "beams_per_s": rate})
        print(f"jax  batch {b:6d}: {rate / 1e6:8.2f} M beams/s  "
              f"(median {tm['median_s'] * 1e3:.2f} ms, compile {compile_s:.2f} s)", flush=True)
    # the NumPy reference, one scan at a time
    times = []
    for i in range(ref_scans):
        wd = worlds[i % len(worlds)]
        t0 = time.perf_counter()
        scan_ref(wd, np.asarray(wd.start), 0.5, params)
        times.append(time.perf_counter() - t0)
    ref_rate = params.n_beams / statistics.median(times)
    print(f"numpy reference: {ref_rate / 1e6:8.4f} M beams/s (median of {ref_scans} scans)")
    best = max(rows, key=lambda r: r["batch"])
    result = {"benchmark": "raycast", "machine": machine_info(), "n_beams": params.n_beams,
              "resolution": resolution, "range_m": params.range_m,
              "scan_cells": params.scan_cells, "rows": rows,
              "reference_beams_per_s": ref_rate,
              "raycast_mbeams_per_s": best["beams_per_s"] / 1e6,
              "speedup_vs_reference": best["beams_per_s"] / ref_rate}
    print(f"| batch | M beams/s | median ms | compile s |\n|---:|---:|---:|---:|")
    for r in rows:
        print(f"| {r['batch']} | {r['beams_per_s'] / 1e6:.2f} | {r['median_s'] * 1e3:.2f} | "
              f"{r['compile_s']:.2f} |")
    print(f"| reference | {ref_rate / 1e6:.4f} | | |")
    write_json(out, result)
    return result


if __name__ == "__main__":
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--batches", type=int, nargs="+", default=[1, 64, 1024, 4096])
    ap.add_argument("--out", default=str(Path(__file__).parent / "results" / "raycast.json"))
    ap.add_argument("--resolution", type=float, default=0.5,
                    help="map resolution (m per cell) of the worlds, default 0.5")
    ap.add_argument("--ref-scans", type=int, default=8)
    a = ap.parse_args()
    run(a.batches, a.out, ref_scans=a.ref_scans, resolution=a.resolution)
