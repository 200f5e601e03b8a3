"""Step throughput and memory per robot of the planners on the same random worlds.

For each planner (ATCM's own step, DWA and follow-the-gap through `atcm_jax.sim`) and batch
size: the median wall time of a jitted, vmapped rollout chunk of `--steps` lockstep steps
(compiled first, `block_until_ready`), as robot-steps per second, and the bytes of one
robot's episode state (the scan is recomputed each step, so the state is what a batch keeps).
With ``--office``, the same on a 0.05 m office floor plan (`families.office_grid`, 16 x 11 m,
320 x 220 cells) with random start/goal pairs, instead of the default random worlds.
Writes ``benchmarks/results/planners.json`` (``planners_office.json`` with ``--office``).

    python benchmarks/planners.py [--batch 256 1024] [--steps 20] [--repeats 5] [--office]
                                  [--dwa-plan-resolution 0.2]
"""
from __future__ import annotations

import argparse
import os
import sys
import time

sys.path.insert(0, os.path.dirname(os.path.abspath(__file__)))
sys.path.insert(0, os.path.dirname(os.path.dirname(os.path.abspath(__file__))))

import jax  # noqa: E402
import numpy as np  # noqa: E402

from common import machine_info, write_json  # noqa: E402

from atcm_jax import Params  # noqa: E402
from atcm_jax import sim  # noqa: E402
from atcm_jax.bench import bench_worlds  # noqa: E402
from atcm_jax.planners import get_planner  # noqa: E402
from atcm_jax.step import init_state, step  # noqa: E402


def _state_bytes(state, batch: int) -> int:
    leaves = jax.tree_util.tree_leaves(state)
    return int(sum(np.asarray(x).nbytes for x in leaves) // batch)


def office_worlds(params, batch: int, seed: int = 0):
    """`batch` episodes on one 0.05 m office map (`families.office_grid`), start/goal pairs
    from `placement.random_pairs`, and rollout keys; params bound to 0.05 m."""
    import jax.numpy as jnp
    from atcm_jax.families import office_grid
    from atcm_jax.placement import random_pairs
    from atcm_jax.world import World
    r = 0.05
    params = params.for_resolution(r)
    occ = office_grid(seed=3, resolution=r) != 0          # walls and unknown: occupied
    starts, goals, ok = random_pairs(jax.random.PRNGKey(seed), occ, (0.0, 0.0), r, batch, params)
    s0, g0 = np.asarray(starts[0], float), np.asarray(goals[0], float)
    base = World.from_grid(occ, resolution=r, start=tuple(s0), goal=tuple(g0),
                           max_dynamic=params.max_dynamic)
    worlds = jax.tree_util.tree_map(lambda x: jnp.broadcast_to(x, (batch,) + x.shape), base)
    worlds = worlds.replace(start=starts.astype(jnp.float32), goal=goals.astype(jnp.float32))
    keys = jax.random.split(jax.random.PRNGKey(seed + 1), batch)
    return worlds, keys, params


def run(batches, steps: int, repeats: int, office: bool = False,
        dwa_plan_resolution: float | None = None) -> dict:
    params = Params()
    rows = []
    names = ["atcm", "dwa", "atcm_jax.planners.gap:PLANNER"]
    if dwa_plan_resolution is not None:
        names.insert(2, f"dwa:plan_resolution={dwa_plan_resolution:g}")
    for B in batches:
        if office:
            worlds, keys, params = office_worlds(Params(), B)
        else:
            worlds, keys = bench_worlds(params, B)
        for name in names:
            if name.startswith("dwa:plan_resolution="):
                base = get_planner("dwa")
                pl = base._replace(params=base.params.replace(
                    plan_resolution=float(dwa_plan_resolution)))
            else:
                pl = get_planner(name)
            if pl is None:
                st = jax.jit(jax.vmap(init_state, (0, None, 0)))(worlds, params, keys)

                def chunk(w, s):
                    def body(c, _):
                        return jax.vmap(lambda ww, ss: step(ww, ss, params)[0])(w, c), None
                    return jax.lax.scan(body, s, None, length=steps)[0]
            else:
                st = jax.jit(jax.vmap(lambda w, k: sim.init_episode(w, pl, pl.params, params,
                                                                    k)))(worlds, keys)

                def chunk(w, s, pl=pl):
                    def body(c, _):
                        return jax.vmap(lambda ww, ss: sim.episode_step(
                            ww, ss, pl, pl.params, params)[0])(w, c), None
                    return jax.lax.scan(body, s, None, length=steps)[0]
            f = jax.jit(chunk)
            t0 = time.perf_counter()
            s1 = jax.block_until_ready(f(worlds, st))          # compile + warm-up
            compile_s = time.perf_counter() - t0
            times = []
            for _ in range(repeats):
                t0 = time.perf_counter()
                jax.block_until_ready(f(worlds, s1))
                times.append(time.perf_counter() - t0)
            med = float(np.median(times))
            rows.append({"planner": name, "batch": B, "steps": steps,
                         "robot_steps_per_s": B * steps / med, "median_s": med,
                         "compile_s": compile_s, "state_bytes_per_robot": _state_bytes(st, B)})
            print(f"{name:32s} batch {B:5d}: {B * steps / med:9.0f} robot-steps/s, "
                  f"{rows[-1]['state_bytes_per_robot']:7d} B/robot", flush=True)
    return {"machine": machine_info(), "rows": rows}


def main(argv=None):
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--batch", type=int, nargs="+", default=[256, 1024])
    ap.add_argument("--steps", type=int, default=20)
    ap.add_argument("--repeats", type=int, default=5)
    ap.add_argument("--office", action="store_true", help="a 0.05 m office map instead")
    ap.add_argument("--dwa-plan-resolution", type=float, default=None, metavar="M",
                    help="also DWA with DWAParams.plan_resolution M (the global plan on "
                         "M-metre cells, a rolling local costmap)")
    a = ap.parse_args(argv)
    res = run(a.batch, a.steps, a.repeats, a.office, a.dwa_plan_resolution)
    res["worlds"] = "office 0.05 m" if a.office else "default random"
    out = os.path.join(os.path.dirname(os.path.abspath(__file__)), "results",
                       "planners_office.json" if a.office else "planners.json")
    write_json(out, res)
    print(f"wrote {out}")


if __name__ == "__main__":
    main()
