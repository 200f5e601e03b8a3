"""Statistics of a world family over many keys: feasible fraction, initial fill, final density,
tries, smoothing iterations, and the time per world (batched, after compilation).

    PYTHONPATH=$PWD python benchmarks/families_stats.py --family clutter --n 1000 --batch 250
"""
from __future__ import annotations

import argparse
import json
import time

import jax
import numpy as np

from atcm_jax import Params
from atcm_jax import families as fam


def main():
    ap = argparse.ArgumentParser()
    ap.add_argument("--family", default="clutter")
    ap.add_argument("--n", type=int, default=1000)
    ap.add_argument("--batch", type=int, default=250)
    ap.add_argument("--seed", type=int, default=0)
    ap.add_argument("--max-tries", type=int, default=None)
    ap.add_argument("--resolution", type=float, default=None)
    a = ap.parse_args()
    p = Params()
    kw = {}
    if a.max_tries is not None:
        kw["max_tries"] = a.max_tries
    if a.resolution is not None:
        kw["resolution"] = a.resolution
    fn = jax.jit(lambda k: fam.family_worlds(a.family, k, a.batch, p, **kw))
    t0 = time.perf_counter()
    jax.block_until_ready(fn(jax.random.PRNGKey(10 ** 6)))
    compile_s = time.perf_counter() - t0
    infos, occ_shape = [], None
    t0 = time.perf_counter()
    for b in range(a.n // a.batch):
        w, info = jax.device_get(fn(jax.random.fold_in(jax.random.PRNGKey(a.seed), b)))
        occ_shape = w.occupancy.shape[1:]
        infos.append(info)
    run_s = time.perf_counter() - t0
    cat = {k: np.concatenate([np.atleast_1d(i[k]) for i in infos]) for k in infos[0]
           if np.ndim(infos[0][k]) == 1}
    feas = cat["feasible"].astype(bool)
    q = lambda x: [round(float(v), 4) for v in np.quantile(x, [0, 0.05, 0.5, 0.95, 1])]  # noqa
    out = dict(family=a.family, options=kw, n=int(feas.size), shape=list(occ_shape),
               feasible_fraction=round(float(feas.mean()), 4),
               compile_s=round(compile_s, 2), ms_per_world=round(1000 * run_s / feas.size, 3),
               density_q=q(cat["density"]), density_feasible_mean=round(float(
                   cat["density"][feas].mean()), 4))
    if "fill" in cat:
        out.update(fill_q=q(cat["fill"]), tries_q=q(cat["tries"]),
                   tries_mean=round(float(cat["tries"].mean()), 3),
                   smooth_iters_counts=np.bincount(cat["smooth_iters"]).tolist(),
                   shortest_over_straight_q=q(cat["shortest_m"][feas] / cat["start_goal_m"][feas]))
    print(json.dumps(out))


if __name__ == "__main__":
    main()
