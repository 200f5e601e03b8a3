"""Cost of building random worlds, movers clipped to the free space or not (`clip_movers`).

    PYTHONPATH=$PWD python benchmarks/worldgen_cost.py [--worlds 64] [--resolutions 0.5 0.05]

The default random worlds at 0.5 m (`worldgen.random_world`), the rectangles family at other
resolutions (10 m x 10 m); median wall time of one jitted, vmapped call after compiling, both
variants in one process. Writes ``benchmarks/results/worldgen_cost.json``.
"""
from __future__ import annotations

import argparse
import sys
from pathlib import Path

import jax

sys.path.insert(0, str(Path(__file__).resolve().parent.parent))
sys.path.insert(0, str(Path(__file__).resolve().parent))
from common import machine_info, time_compiled, write_json     # noqa: E402

from atcm_jax import Params, families, worldgen                 # noqa: E402


def builder(res: float, clip: bool, p: Params):
    if abs(res - float(p.resolution)) < 1e-9:
        return jax.jit(jax.vmap(lambda k: worldgen.random_world(k, p, clip_movers=clip)[0]))
    o = families.check_family("rectangles", p, resolution=res, clip_movers=clip)
    pr = p.for_resolution(res)
    return jax.jit(jax.vmap(lambda k: families.family_world_checked("rectangles", k, pr, o)[0]))


def main(argv=None):
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--worlds", type=int, default=64)
    ap.add_argument("--resolutions", type=float, nargs="+", default=[0.5])
    ap.add_argument("--repeats", type=int, default=3)
    ap.add_argument("--out", default=str(Path(__file__).resolve().parent / "results"
                                         / "worldgen_cost.json"))
    a = ap.parse_args(argv)
    p = Params()
    keys = jax.random.split(jax.random.PRNGKey(0), a.worlds)
    rows = []
    for res in a.resolutions:
        row = dict(resolution=res)
        for clip in (False, True):
            f = builder(res, clip, p)
            w = jax.block_until_ready(f(keys))                   # compile
            row["shape"] = list(w.occupancy.shape[1:])
            row["clip" if clip else "through"] = time_compiled(f, keys, repeats=a.repeats)
        row["ratio_clip_through"] = row["clip"]["median_s"] / row["through"]["median_s"]
        rows.append(row)
        print(res, row["shape"], f"through {row['through']['median_s'] * 1e3:.0f} ms, clip "
              f"{row['clip']['median_s'] * 1e3:.0f} ms / {a.worlds} worlds, ratio "
              f"{row['ratio_clip_through']:.2f}", flush=True)
    write_json(a.out, dict(command="python benchmarks/worldgen_cost.py " + " ".join(
        argv if argv is not None else sys.argv[1:]), worlds=a.worlds, rows=rows,
        machine=machine_info()))


if __name__ == "__main__":
    main()
