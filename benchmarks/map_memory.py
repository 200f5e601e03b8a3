"""Peak memory of a batch of episodes on one large real-style map (issue 14).

A 30 x 50 m office-like floor plan at 0.03 m (`families.office_grid`: about 1.7 M cells) is
written as a ROS map; `step.rollout_batch` runs `--episodes` episodes on it in one batch
(random start and goal cells free for the inflated robot, the map's grid shared,
`World.share_grid`), for `--steps` control steps each (memory does not grow with the steps).
Each configuration runs in a fresh process, which reports its peak resident memory
(``ru_maxrss``, compilation included; the compiler's freed heap is given back before the run,
as `evaluate` does, unless ``--keep-heap``), the state bytes per robot and the time of the run:

* ``local``: the defaults (``window_map="auto"``: the local window map on such a map);
* ``coarse``: the local window map on cells of ``--window-cell`` m (``Params.window_cell``);
* ``full``: ``Params(window_map="full")``, a window map of the whole map per episode (the
  grid still shared);
* ``chunked``: the defaults, the batch stepped ``--robots-per-call`` robots at a time
  (`step.rollout_batch`'s ``robots_per_call``: the step's temporaries are those of a chunk);
* ``baseline``: the process after reading the map and drawing the pairs, before any rollout.

    python benchmarks/map_memory.py --modes baseline local   # 1024 episodes
    python benchmarks/map_memory.py --episodes 64 --resolution 0.05
    python benchmarks/map_memory.py --modes local --set '{"subtarget": "memory"}'

writes ``benchmarks/results/map_memory.json``.
"""
from __future__ import annotations

import argparse
import json
import subprocess
import sys
import tempfile
from pathlib import Path

sys.path.insert(0, str(Path(__file__).resolve().parent))
from common import machine_info, write_json        # noqa: E402

_CHILD = r"""
import json, resource, sys, time
import numpy as np
import jax, jax.numpy as jnp
cfg = json.loads(sys.argv[1])
from atcm_jax import Params, World
from atcm_jax.worldgen import inflate
p = Params(max_steps=cfg["steps"], window_map=cfg["window_map"],
           window_cell=cfg.get("window_cell"), **cfg.get("set", {}))
t0 = time.perf_counter()
from atcm_jax.mapio import read_world_file
_, (occ, r, org, _) = read_world_file(cfg["map"])
occ, r, org = np.asarray(occ, bool), float(r), np.asarray(org, np.float32)
p = p.for_resolution(r)
# starts and goals: random cells free for the inflated robot (memory does not depend on
# whether a path joins them, so the pairs skip evaluate's connectivity and path checks)
free = ~np.asarray(inflate(jnp.asarray(occ), r, 0.3, max_cells=int(np.ceil(0.3 / r)) + 1,
                           sub=1))
ys, xs = np.nonzero(free)
rng = np.random.default_rng(0)
B = cfg["episodes"]
i, j = rng.integers(0, len(xs), B), rng.integers(0, len(xs), B)
xy = lambda k: org + np.stack([xs[k], ys[k]], -1).astype(np.float32) * r  # noqa: E731
D = p.max_dynamic
z = lambda *s: jnp.zeros((B,) + s, jnp.float32)  # noqa: E731
worlds = World(occupancy=jnp.asarray(occ), origin=jnp.broadcast_to(jnp.asarray(org), (B, 2)),
               resolution=jnp.full((B,), r, jnp.float32),
               start=jnp.asarray(np.concatenate([xy(i), rng.uniform(-3, 3, (B, 1))], 1),
                                 jnp.float32),
               goal=jnp.asarray(xy(j), jnp.float32), dyn_mask=jnp.zeros((B, D), bool),
               dyn_kind=jnp.zeros((B, D), jnp.int32), dyn_size=z(D, 2), dyn_pos=z(D, 2),
               dyn_vel=z(D, 2), dyn_t_on=z(D), dyn_t_off=z(D))
keys = jax.random.split(jax.random.PRNGKey(0), B)
out = dict(cells=int(occ.size), setup_s=time.perf_counter() - t0,
           map_cells=p.window_params.local_map_cells, window_map=cfg["window_map"],
           window_cell=cfg.get("window_cell"), robots_per_call=cfg.get("robots_per_call"))
out["setup_rss_mib"] = resource.getrusage(resource.RUSAGE_SELF).ru_maxrss / 1024
if cfg["mode"] != "baseline":
    from atcm_jax.step import rollout_batch_bound
    t0 = time.perf_counter()
    run = rollout_batch_bound.lower(worlds, p, keys, num_steps=cfg["steps"],
                                    robots_per_call=cfg.get("robots_per_call")).compile()
    out["compile_s"] = time.perf_counter() - t0
    out["compile_rss_mib"] = resource.getrusage(resource.RUSAGE_SELF).ru_maxrss / 1024
    if not cfg.get("keep_heap"):
        # as `evaluate` does after compiling: the compiler's freed heap given back first
        from atcm_jax.runtime import release_freed_memory
        release_freed_memory()
    out["rss_after_compile_mib"] = (int(open("/proc/self/statm").read().split()[1])
                                    * resource.getpagesize() / 2 ** 20)
    final, _ = run(worlds, p, keys)
    jax.block_until_ready(final)
    t0 = time.perf_counter()
    final, _ = run(worlds, p, keys)
    jax.block_until_ready(final)
    out["run_s"] = time.perf_counter() - t0
    out["robot_steps_per_s"] = B * cfg["steps"] / out["run_s"]
    out["state_bytes_per_robot"] = sum(x.nbytes for x in jax.tree_util.tree_leaves(final)) / B
    stats = run.memory_analysis()
    if stats is not None:
        out["xla_temp_mib"] = stats.temp_size_in_bytes / 2 ** 20
out["peak_rss_mib"] = resource.getrusage(resource.RUSAGE_SELF).ru_maxrss / 1024
print("RESULT " + json.dumps(out))
"""


def main(argv=None):
    ap = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    ap.add_argument("--episodes", type=int, default=1024)
    ap.add_argument("--steps", type=int, default=10)
    ap.add_argument("--resolution", type=float, default=0.03)
    ap.add_argument("--size", type=float, nargs=2, default=(49.0, 29.0),
                    help="building size (m); the map adds a 0.5 m unknown band")
    ap.add_argument("--modes", nargs="+", default=["baseline", "local", "coarse"],
                    help="of baseline, local, coarse, full, chunked")
    ap.add_argument("--robots-per-call", type=int, default=128,
                    help="robots per call of the step in mode chunked")
    ap.add_argument("--window-cell", type=float, default=0.1)
    ap.add_argument("--set", default="{}", help="JSON object of Params fields for every mode "
                    "(e.g. '{\"subtarget\": \"memory\"}')")
    ap.add_argument("--keep-heap", action="store_true",
                    help="do not give the compiler's freed heap back before the run (as "
                    "before `runtime.release_freed_memory`; evaluate gives it back)")
    ap.add_argument("--out", default=str(Path(__file__).parent / "results" / "map_memory.json"))
    a = ap.parse_args(argv)
    from atcm_jax.families import office_grid
    from atcm_jax.mapio import write_ros_map
    rows = []
    with tempfile.TemporaryDirectory() as d:
        m = Path(d) / "office.yaml"
        v = office_grid(seed=3, resolution=a.resolution, size=tuple(a.size))
        write_ros_map(m, v, a.resolution)
        for mode in a.modes:
            cfg = dict(map=str(m), episodes=a.episodes, steps=a.steps, mode=mode,
                       window_map="full" if mode == "full" else "auto",
                       window_cell=a.window_cell if mode == "coarse" else None,
                       robots_per_call=a.robots_per_call if mode == "chunked" else None,
                       set=json.loads(a.set), keep_heap=a.keep_heap)
            r = subprocess.run([sys.executable, "-c", _CHILD, json.dumps(cfg)],
                               capture_output=True, text=True)
            line = [x for x in r.stdout.splitlines() if x.startswith("RESULT ")]
            if r.returncode != 0 or not line:
                tail = (r.stderr or r.stdout).strip().splitlines()[-3:]
                res = dict(error=f"exit {r.returncode}: " + " | ".join(tail))
            else:
                res = json.loads(line[0][7:])
            res.update(mode=mode, map_shape=list(v.shape))
            print(json.dumps(res), flush=True)
            rows.append(res)
    write_json(a.out, dict(machine=machine_info(), episodes=a.episodes, steps=a.steps,
                           resolution=a.resolution, set=json.loads(a.set), results=rows))


if __name__ == "__main__":
    main()
