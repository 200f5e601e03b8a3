"""Peak memory of a batch of episodes on one large real-style map (issue 14).

A 30 x 50 m office-like floor plan at 0.03 m (`families.office_grid`: about 1.7 M cells) is
written as a ROS map; `evaluate` runs `--episodes` episodes of random feasible start/goal pairs
on it in one batch, for `--steps` control steps each (memory does not grow with the steps).
Each configuration runs in a fresh process, which reports its peak resident memory
(``ru_maxrss``, compilation included) and the time of the run:

* ``local``: today's defaults (the local window map, the map's grid shared by the batch);
* ``full``: ``Params(window_map="full")``, a window map of the whole map per episode (the
  grid still shared);
* ``baseline``: the process after building the map and its pairs, before any rollout.

    python benchmarks/map_memory.py                      # 1024 episodes, about 10 minutes
    python benchmarks/map_memory.py --episodes 64 --resolution 0.05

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
cfg = json.loads(sys.argv[1])
from atcm_jax import Params
from atcm_jax.evaluate import evaluate
from atcm_jax.worldsets import load_map_set
p = Params(max_steps=cfg["steps"], window_map=cfg["window_map"])
t0 = time.perf_counter()
groups, n, _ = load_map_set(cfg["map"], p, pairs=cfg["episodes"], seed=1)
setup = time.perf_counter() - t0
out = dict(cells=int(np.prod(np.shape(groups[0]["maps"].occupancy)[1:])), setup_s=setup)
if cfg["mode"] != "baseline":
    t0 = time.perf_counter()
    s = evaluate(cfg["episodes"], p, batch=cfg["episodes"], worlds=cfg["map"],
                 pairs=cfg["episodes"], seed=1, num_steps=cfg["steps"], engine="batch")
    out.update(wall_s=time.perf_counter() - t0, compile_s=s["compile_s"],
               episodes=s["episodes_run"],
               map_cells=p.for_resolution(cfg["resolution"]).local_map_cells)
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
    ap.add_argument("--modes", nargs="+", default=["baseline", "local", "full"])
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
                       resolution=a.resolution,
                       window_map="full" if mode == "full" else "auto")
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
                           resolution=a.resolution, results=rows))


if __name__ == "__main__":
    main()
