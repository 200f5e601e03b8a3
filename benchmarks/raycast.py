"""Raycast throughput: beams/s of the JAX scanner at several batch sizes, and of the NumPy
reference. Compile time is measured apart (lower().compile()); throughput is the median of
repeated runs with block_until_ready.

    python benchmarks/raycast.py [--batches 1 64 1024 4096] [--out benchmarks/results/raycast.json]
                                 [--resolution 0.5 0.05] [--no-tables] [--share-grid]

``--resolution R [R ...]``: the same random 0.5 m worlds resampled at R m per cell (same
geometry, ``ceil(4 m / R)`` cells of range), with the Params bound to R (lengths in metres);
several resolutions run in one process, and each row gives its beams/s as a fraction of the
first resolution's at the same batch. At a resolution where the range spans at least
`scan.FINE_MIN_CELLS` cells, the scanner gets each world's `scan.fine_tables`, built once per
world before the timing (their build time and bytes are recorded); ``--no-tables`` times the
crossing scanner there instead. ``--share-grid``: every robot on one grid (the first world's,
`World.share_grid`, as `evaluate` runs large maps) at random free cells.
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
from atcm_jax.scan import FINE_MIN_CELLS, fine_tables  # noqa: E402


def make_batch(n_unique: int, batch: int, seed: int = 0, resolution: float = 0.5,
               share: bool = False):
    """`batch` robots on `n_unique` random worlds repeated, each at its world's start; with
    `share`, all on the first world's grid (`World.share_grid`), at `batch` random free
    cells of it (the same cells at every resolution)."""
    rng = np.random.default_rng(seed)
    worlds = [random_world(rng, density=0.15, n_dyn=4) for _ in range(n_unique)]
    coarse0 = worlds[0]
    if resolution != 0.5:
        worlds = [resample_world(w, resolution) for w in worlds]
    idx = np.arange(batch) % n_unique
    stacked = World.stack(worlds)
    w = jax.tree_util.tree_map(lambda x: x[idx], stacked)
    poses = jnp.stack([worlds[i].start for i in idx])
    if share:
        w = World.share_grid(w, worlds[0].occupancy)
        free = np.argwhere(~np.asarray(coarse0.occupancy))
        cell = free[np.random.default_rng(seed + 1).integers(len(free), size=batch)]
        th = np.random.default_rng(seed + 2).uniform(-np.pi, np.pi, batch)
        org = np.asarray(coarse0.origin, float)
        poses = jnp.asarray(np.stack([org[0] + cell[:, 1] * 0.5, org[1] + cell[:, 0] * 0.5, th],
                                     1), jnp.float32)
    return worlds, w, poses


def run_one(batches, ref_scans: int = 8, resolution: float = 0.5, tables: bool = True,
            share: bool = False) -> dict:
    params = Params().for_resolution(resolution)
    fine = tables and params.scan_cells >= FINE_MIN_CELLS
    if fine:
        f = jax.jit(lambda w, p, tb: scan_batch(w, p, 0.5, params, tables=tb).ranges)
        build = jax.jit(jax.vmap(lambda o: fine_tables(o, params.scan_cells)))
    else:
        f = jax.jit(lambda w, p: scan_batch(w, p, 0.5, params).ranges)
    rows = []
    worlds = None
    for b in batches:
        worlds, w, poses = make_batch(min(b, 64), b, resolution=resolution, share=share)
        args = (w, poses)
        extra = {}
        if fine:
            # once per world (the batch repeats its 64 worlds): built for the unique ones
            uniq = World.stack(worlds).occupancy
            build(uniq).block_until_ready()                  # compiled outside the timing
            t0 = time.perf_counter()
            tab = build(uniq).block_until_ready()
            extra = {"tables_build_s_per_world": (time.perf_counter() - t0) / len(worlds),
                     "tables_bytes_per_world": int(tab[0].nbytes)}
            args = (w, poses, tab[0] if share else tab[np.arange(b) % len(worlds)])
        t0 = time.perf_counter()
        compiled = f.lower(*args).compile()
        compile_s = time.perf_counter() - t0
        tm = time_compiled(compiled, *args, repeats=7, min_time=1.0)
        rate = b * params.n_beams / tm["median_s"]
        rows.append({"batch": b, "compile_s": compile_s, **tm, "beams_per_s": rate, **extra})
        print(f"jax  {resolution:g} m batch {b:6d}: {rate / 1e6:8.3f} M beams/s  "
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
    return {"resolution": resolution, "range_m": params.range_m, "share_grid": share,
            "scan_cells": params.scan_cells, "method": "fine_tables" if fine else "crossings",
            "rows": rows, "reference_beams_per_s": ref_rate,
            "raycast_mbeams_per_s": best["beams_per_s"] / 1e6,
            "speedup_vs_reference": best["beams_per_s"] / ref_rate}


def run(batches, out, ref_scans: int = 8, resolution=0.5, tables: bool = True,
        share: bool = False) -> dict:
    resolutions = [resolution] if np.isscalar(resolution) else list(resolution)
    runs = [run_one(batches, ref_scans, r, tables, share) for r in resolutions]
    base = {row["batch"]: row["beams_per_s"] for row in runs[0]["rows"]}
    print(f"| resolution | method | batch | M beams/s | of {resolutions[0]:g} m | median ms | "
          f"compile s |\n|---:|---|---:|---:|---:|---:|---:|")
    for one in runs:
        for r in one["rows"]:
            r["fraction_of_first"] = r["beams_per_s"] / base[r["batch"]]
            print(f"| {one['resolution']:g} | {one['method']} | {r['batch']} | "
                  f"{r['beams_per_s'] / 1e6:.3f} | {100 * r['fraction_of_first']:.1f} % | "
                  f"{r['median_s'] * 1e3:.2f} | {r['compile_s']:.2f} |")
        print(f"| {one['resolution']:g} | reference | 1 | {one['reference_beams_per_s'] / 1e6:.4f}"
              f" | | | |")
    first = runs[0]
    result = {"benchmark": "raycast", "machine": machine_info(), "n_beams": Params().n_beams,
              **{k: first[k] for k in ("resolution", "range_m", "scan_cells", "rows",
                                       "reference_beams_per_s", "raycast_mbeams_per_s",
                                       "speedup_vs_reference")},
              "runs": runs}
    write_json(out, result)
    return result


if __name__ == "__main__":
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--batches", type=int, nargs="+", default=[1, 64, 1024, 4096])
    ap.add_argument("--out", default=str(Path(__file__).parent / "results" / "raycast.json"))
    ap.add_argument("--resolution", type=float, nargs="+", default=[0.5],
                    help="map resolution(s) (m per cell) of the worlds, default 0.5")
    ap.add_argument("--ref-scans", type=int, default=8)
    ap.add_argument("--no-tables", action="store_true",
                    help="the crossing scanner at every resolution (no fine_tables)")
    ap.add_argument("--share-grid", action="store_true",
                    help="every robot on the first world's grid (World.share_grid), at random "
                         "free cells; its tables are passed once")
    a = ap.parse_args()
    run(a.batches, a.out, ref_scans=a.ref_scans, resolution=a.resolution,
        tables=not a.no_tables, share=a.share_grid)
