"""Relaxed-objective gradients are finite on many random worlds (issue 6).

Paper-sized worlds and scanner (`Params()`), --worlds random worlds (training seed --seed), a
relaxed rollout of --steps steps each at the paper's weights and each tau in --taus, in
batches of 16 (`atcm_jax.tune.episode_grads`). Writes benchmarks/results/tune_grad_finite.json.

    python benchmarks/tune_grad_finite.py [--worlds 1000] [--steps 30]
"""
from __future__ import annotations

import argparse
import sys
import time
from pathlib import Path

import jax.numpy as jnp
import numpy as np

ROOT = Path(__file__).resolve().parent.parent
sys.path.insert(0, str(Path(__file__).resolve().parent))
from common import machine_info, write_json  # noqa: E402

from atcm_jax import Params  # noqa: E402
from atcm_jax import tune as T  # noqa: E402
from atcm_jax import relaxed as R  # noqa: E402


def main(argv=None):
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--worlds", type=int, default=1000)
    ap.add_argument("--steps", type=int, default=30)
    ap.add_argument("--seed", type=int, default=0)
    ap.add_argument("--taus", default="0.03,0.3,3")
    ap.add_argument("--out", default=str(ROOT / "benchmarks/results/tune_grad_finite.json"))
    args = ap.parse_args(argv)
    from atcm_jax.cli.common import enable_compilation_cache
    enable_compilation_cache()
    t0 = time.perf_counter()
    params, B = Params(), 16
    n = -(-args.worlds // B) * B
    worlds, feas, keys = T.training_worlds(args.seed, n, params)
    u = T.log_weights(T.PAPER_WEIGHTS)
    res = {"machine": machine_info(), "args": vars(args), "taus": {}}
    for tau in (float(t) for t in args.taus.split(",")):
        J, G = [], []
        for i in range(0, n, B):
            w = T.jax.tree_util.tree_map(lambda x: x[i:i + B], worlds)
            j, g, _ = R.episode_grads(u, jnp.mean(u), tau, w, keys[i:i + B], params,
                                      num_steps=args.steps, record=False)
            J.append(np.asarray(j))
            G.append(np.asarray(g))
        J, G = np.concatenate(J)[:args.worlds], np.concatenate(G)[:args.worlds]
        res["taus"][str(tau)] = dict(
            worlds=int(len(J)), all_finite=bool(np.isfinite(J).all() and np.isfinite(G).all()),
            n_nonfinite=int((~np.isfinite(G)).any(1).sum()),
            n_nonzero_grad=int((G != 0).any(1).sum()),
            max_abs_grad=float(np.abs(G).max()), mean_J=float(J.mean()))
        print(tau, res["taus"][str(tau)], f"{time.perf_counter() - t0:.0f} s", flush=True)
    res["wall_s"] = time.perf_counter() - t0
    write_json(args.out, res)


if __name__ == "__main__":
    main()
