"""Where the time of the lockstep ATCM step goes, from XLA's own per-kernel trace.

Profiles the jitted ``rollout_batch`` (``record=False``), the program whose throughput the
benchmark reports, with `jax.profiler`: XLA:CPU records one event per executed kernel (a
fusion, a scatter, a dot...). Each kernel is attributed to the source line of its root
instruction (from the HLO's stack-frame tables), and lines to the pipeline stage of their
module. Kernel times are summed over both cores' threads, so their total exceeds wall time.

    python benchmarks/profile_step.py [--batch 1024] [--steps 10] [--top 25]
        [--resolution R [--window-cell C] [--no-tables]]

writes ``benchmarks/results/profile.json`` and ``benchmarks/results/profile.md``; with
``--resolution`` (the benchmark's 0.5 m worlds resampled to R, as
`benchmarks/resolution_step.py` does) ``profile_R.json`` / ``profile_R.md``.
"""
from __future__ import annotations

import argparse
import collections
import glob
import gzip
import json
import os
import re
import sys
import tempfile

import jax

sys.path.insert(0, os.path.dirname(os.path.dirname(os.path.abspath(__file__))))

from atcm_jax import Params                                   # noqa: E402
from atcm_jax.bench import bench_worlds, machine_info, timed  # noqa: E402
from atcm_jax.step import rollout_batch                       # noqa: E402

STAGES = {"scan.py": "scan", "clustering.py": "clustering", "classification.py":
          "classification", "window.py": "window", "prediction.py": "prediction",
          "morphin.py": "morphin", "motion.py": "motion", "perception_quality.py": "metrics",
          "step.py": "step (glue, freeze)", "geometry.py": "geometry (shared)",
          "world.py": "world", "evasion.py": "evasion", "memory.py": "memory",
          "association.py": "association", "tracker.py": "tracker",
          "circlefit.py": "circle fit", "decision.py": "decision"}


def _source_tables(hlo: str):
    """stack_frame_id -> innermost (file, line) of atcm_jax, from the HLO text's tables."""
    files = dict(re.findall(r'^(\d+) "([^"]+)"$', hlo.split("FunctionNames")[0], re.M))
    fl = hlo[hlo.index("FileLocations"):hlo.index("StackFrames")]
    locs = {m[0]: (os.path.basename(files[m[1]]), int(m[2])) for m in re.findall(
        r"^(\d+) \{file_name_id=(\d+) function_name_id=\d+ line=(\d+)", fl, re.M)}
    sf_start = hlo.index("StackFrames")
    sf = hlo[sf_start:hlo.index("\n\n", sf_start)]
    frames = {m[0]: (m[1], m[2]) for m in re.findall(
        r"^(\d+) \{file_location_id=(\d+) parent_frame_id=(\d+)", sf, re.M)}

    def where(fid):
        seen = set()
        while fid in frames and fid not in seen:
            seen.add(fid)
            loc, parent = frames[fid]
            f, line = locs[loc]
            if f in STAGES:
                return f, line
            fid = parent
        return None, None
    return where


def kernels(hlo: str) -> dict:
    """kernel name -> (shape, file, line) for every instruction of the optimised module."""
    where = _source_tables(hlo)
    body = hlo[hlo.index("\n\n", hlo.index("StackFrames")):]
    out = {}
    for line in body.splitlines():
        m = re.match(r"\s*(?:ROOT )?%([\w.\-]+) = (\S+)", line)
        if not m:
            continue
        sf = re.search(r"stack_frame_id=(\d+)", line)
        f, ln = where(sf.group(1)) if sf else (None, None)
        out[m.group(1)] = (m.group(2)[:48], f, ln)
    return out


def _resampled_worlds(r, batch, n_unique=16):
    """The worlds of `benchmarks/resolution_step.py` at resolution `r`, and rollout keys."""
    import numpy as np
    from atcm_jax import World
    here = os.path.dirname(os.path.dirname(os.path.abspath(__file__)))
    sys.path.insert(0, os.path.join(here, "tests"))
    from worldgen import random_world, resample_world
    rng = np.random.default_rng(0)
    base = [random_world(rng, density=0.1, n_dyn=2) for _ in range(n_unique)]
    idx = np.arange(batch) % n_unique
    worlds = World.stack([resample_world(w, r) for w in base])
    worlds = jax.tree_util.tree_map(lambda x: x[idx], worlds)
    return worlds, jax.random.split(jax.random.PRNGKey(0), batch)


def profile(batch: int, steps: int, top: int, resolution=None, window_cell=None,
            tables=True) -> dict:
    if resolution is None:
        params = Params()
        worlds, keys = bench_worlds(params, batch)
    else:
        params = Params(window_cell=window_cell, scan_tables=tables).for_resolution(resolution)
        worlds, keys = _resampled_worlds(resolution, batch)
    fn = jax.jit(lambda w, k: rollout_batch(w, params, k, num_steps=steps, record=False)[0].pose)
    compiled = fn.lower(worlds, keys).compile()
    wall = timed(compiled, worlds, keys, repeats=5)["median_s"]
    info = kernels(compiled.as_text())
    with tempfile.TemporaryDirectory() as tmp:
        with jax.profiler.trace(tmp):
            jax.block_until_ready(compiled(worlds, keys))
        trace = glob.glob(os.path.join(tmp, "**", "*.trace.json.gz"), recursive=True)[0]
        events = json.load(gzip.open(trace))["traceEvents"]
    ks = [e for e in events if e.get("ph") == "X" and e["name"] in info]
    # how many kernels run at once, as fractions of the traced span
    edges = sorted([(e["ts"], 1) for e in ks] + [(e["ts"] + e["dur"], -1) for e in ks])
    running, last, busy = 0, edges[0][0], collections.Counter()
    for ts, d in edges:
        busy[min(running, 2)] += ts - last
        running, last = running + d, ts
    span = edges[-1][0] - edges[0][0]
    per_kernel, calls = collections.Counter(), collections.Counter()
    for e in events:
        if e.get("ph") == "X" and e["name"] in info:
            per_kernel[e["name"]] += e["dur"] * 1e-3 / steps          # ms per lockstep step
            calls[e["name"]] += 1 / steps          # > 1: inside a loop of the step
    per_stage, per_line = collections.Counter(), collections.Counter()
    for name, ms in per_kernel.items():
        _, f, ln = info[name]
        per_stage[STAGES.get(f, "other")] += ms
        per_line[f"{f}:{ln}" if f else "other"] += ms
    total = sum(per_kernel.values())
    return {
        "machine": machine_info(), "batch": batch, "steps": steps, "resolution": resolution,
        "window_cell": window_cell, "scan_tables": tables,
        "wall_ms_per_step": wall / steps * 1e3, "kernel_ms_per_step": total,
        "kernels_per_step": len(ks) / steps,
        "concurrency": {"none": busy[0] / span, "one": busy[1] / span, "two_or_more": busy[2] / span},
        "stages": [{"stage": s, "ms": ms, "share": ms / total}
                   for s, ms in per_stage.most_common()],
        "lines": [{"line": s, "ms": ms} for s, ms in per_line.most_common(top)],
        "kernels": [{"kernel": k, "shape": info[k][0], "line": f"{info[k][1]}:{info[k][2]}",
                     "ms": ms, "calls_per_step": calls[k]}
                    for k, ms in per_kernel.most_common(top)],
    }


def markdown(res: dict) -> str:
    m = res["machine"]
    at = "" if res.get("resolution") is None else (
        f", {res['resolution']} m, window_cell {res['window_cell']}, "
        f"scan_tables {res['scan_tables']}")
    lines = [f"# Profile of the lockstep step (batch {res['batch']}{at})", "",
             f"{m['cpu']}, {m['cores']} cores; JAX {m['jax']}; {m['date']}; load "
             f"{m['load_avg_1min']:.2f}. Regenerate with `python benchmarks/profile_step.py`.",
             "", f"Wall {res['wall_ms_per_step']:.1f} ms per lockstep step; kernels "
             f"{res['kernel_ms_per_step']:.1f} ms (summed over threads); "
             f"{res['kernels_per_step']:.0f} kernels per step. Kernels running at once: none "
             f"{100 * res['concurrency']['none']:.0f} %, one "
             f"{100 * res['concurrency']['one']:.0f} %, two or more "
             f"{100 * res['concurrency']['two_or_more']:.0f} % of the time.", "",
             "| stage | kernel ms / step | share |", "|---|---:|---:|"]
    lines += [f"| {s['stage']} | {s['ms']:.2f} | {100 * s['share']:.0f}% |"
              for s in res["stages"]]
    lines += ["", "| source line (kernel root) | ms / step |", "|---|---:|"]
    lines += [f"| {s['line']} | {s['ms']:.2f} |" for s in res["lines"]]
    lines += ["", "| kernel | shape | source line | ms / step | runs / step |",
              "|---|---|---|---:|---:|"]
    lines += [f"| {k['kernel']} | `{k['shape']}` | {k['line']} | {k['ms']:.2f} | "
              f"{k.get('calls_per_step', float('nan')):.0f} |" for k in res["kernels"]]
    return "\n".join(lines) + "\n"


def main(argv=None):
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--batch", type=int, default=1024)
    ap.add_argument("--steps", type=int, default=10)
    ap.add_argument("--top", type=int, default=25)
    ap.add_argument("--resolution", type=float, default=None)
    ap.add_argument("--window-cell", type=float, default=None)
    ap.add_argument("--no-tables", action="store_true")
    ap.add_argument("--out", default=os.path.join(os.path.dirname(__file__), "results"))
    a = ap.parse_args(argv)
    res = profile(a.batch, a.steps, a.top, a.resolution, a.window_cell, not a.no_tables)
    from atcm_jax.atomic import write_json as write_json_atomic, write_text
    name = "profile" if a.resolution is None else f"profile_{a.resolution:g}"
    write_json_atomic(os.path.join(a.out, name + ".json"), res)
    md = markdown(res)
    write_text(os.path.join(a.out, name + ".md"), md)
    print(md)


if __name__ == "__main__":
    main()
