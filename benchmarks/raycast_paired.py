"""Two versions of the scanner timed in ONE process, calls alternated (a fair comparison on a
loaded machine): this checkout's `atcm_jax` against another copy of the package imported
under another name (e.g. an older commit exported with ``git archive``).

    git archive COMMIT atcm_jax | tar -x -C DIR && mv DIR/atcm_jax DIR/atcm_base
    PYTHONPATH=$PWD:DIR python benchmarks/raycast_paired.py --other atcm_base \\
        --resolution 0.5 --batch 4096 [--rounds 9]

At a fine resolution (`scan.FINE_MIN_CELLS`) this checkout's scanner gets `fine_tables`.
"""
from __future__ import annotations

import argparse
import importlib
import sys
import time
from pathlib import Path

import jax
import numpy as np

sys.path.insert(0, str(Path(__file__).resolve().parent))
sys.path.insert(0, str(Path(__file__).resolve().parents[1] / "tests"))
from raycast import make_batch  # noqa: E402

from atcm_jax import Params  # noqa: E402
from atcm_jax.scan import FINE_MIN_CELLS, fine_tables, scan_batch  # noqa: E402


def main():
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--other", required=True, help="importable name of the other package")
    ap.add_argument("--resolution", type=float, default=0.5)
    ap.add_argument("--batch", type=int, default=4096)
    ap.add_argument("--rounds", type=int, default=9)
    a = ap.parse_args()
    other = importlib.import_module(a.other + ".scan")
    params = Params().for_resolution(a.resolution)
    worlds, w, poses = make_batch(min(a.batch, 64), a.batch, resolution=a.resolution)
    fns = {}
    if params.scan_cells >= FINE_MIN_CELLS:
        tab = jax.vmap(lambda o: fine_tables(o, params.scan_cells))(w.occupancy)
        fns["this"] = (jax.jit(lambda w, p, tb: scan_batch(w, p, 0.5, params, tables=tb).ranges),
                       (w, poses, tab))
    else:
        fns["this"] = (jax.jit(lambda w, p: scan_batch(w, p, 0.5, params).ranges), (w, poses))
    fns[a.other] = (jax.jit(lambda w, p: other.scan_batch(w, p, 0.5, params).ranges), (w, poses))
    comp = {}
    for k, (f, args) in fns.items():
        t0 = time.perf_counter()
        comp[k] = f.lower(*args).compile()
        print(f"{k}: compile {time.perf_counter() - t0:.2f} s", flush=True)
        comp[k](*args).block_until_ready()
    ts = {k: [] for k in fns}
    for _ in range(a.rounds):
        for k, (_, args) in fns.items():
            t0 = time.perf_counter()
            comp[k](*args).block_until_ready()
            ts[k].append(time.perf_counter() - t0)
    n = a.batch * params.n_beams
    for k, v in ts.items():
        print(f"{k}: {n / np.median(v) / 1e6:.3f} M beams/s (median), "
              f"{n / np.min(v) / 1e6:.3f} (best) of {a.rounds}")
    ratio = [b / t for t, b in zip(ts["this"], ts[a.other])]
    print(f"this / {a.other} speed, per round: median {np.median(ratio):.3f}, "
          f"[{min(ratio):.3f}, {max(ratio):.3f}]")


if __name__ == "__main__":
    main()
