"""How robust is the mixed experiment to where D4 comes from? (issue 4)

D4 (Table 1: 0.805 m/s at 180.09 deg) starts behind the east wall at x = 10.5 m (hidden: the
border is a wall) and walks into the room. Two grids of (t_on, y), everything else as
`atcm_jax.maps`:

* coarse: t_on 6-9 s x y 4.8-5.7 m (the robot's line is y ~ 5.07 m: y <= 5.4 is dead-on);
* fine: t_on 6.5-7.5 s x y 5.6-5.8 m, around the spawn `maps` uses (7.5 s, 5.7 m).

Per spawn: the outcome, the speed error of D1-D4 against Table 1, whether the events the
tests ask for happened (>= 2 static Morphins, the wait for D3, D4 as a head-on threat), and
"all" when all of that holds (what `tests/test_scenarios.py` asserts, headings aside).

    python benchmarks/d4_spawn_sweep.py      # about 4 minutes on 2 cores
    python benchmarks/d4_spawn_sweep.py --set '{"evade": true}' --tag evade

writes ``benchmarks/results/d4_spawn_sweep[_TAG].json``.
"""
import argparse
import itertools
import json
import sys
from pathlib import Path

import jax

sys.path.insert(0, str(Path(__file__).resolve().parent))
from common import machine_info, write_json        # noqa: E402

from atcm_jax import Params                        # noqa: E402
from atcm_jax.maps import disc_obstacle, mixed_experiment  # noqa: E402
from atcm_jax.scenario import run_episode          # noqa: E402
from atcm_jax.world import World                   # noqa: E402

P = Params()
TABLE1 = {"D1": 0.450, "D2": 0.760, "D3": 0.510, "D4": 0.805}
GRIDS = {"coarse": ([6.0, 7.0, 8.0, 9.0], [4.8, 5.1, 5.4, 5.7]),
         "fine": ([6.5, 7.0, 7.5], [5.6, 5.7, 5.8])}


def one(t_on, y):
    occ, start, goal, dyn = mixed_experiment(P.grid_shape)
    d = list(dyn)
    d[3] = disc_obstacle((10.5, y), 0.805, 180.09, t_on=t_on, t_off=40.0)
    w = World.from_grid(occ, resolution=0.5, origin=(0.0, 0.0), start=start, goal=goal,
                        dynamic=d, max_dynamic=P.max_dynamic)
    _, _, s = run_episode(w, P, jax.random.PRNGKey(0))
    det = {x["obstacle"]: x["speed_mps"] for x in s["detections"]}
    err = {k: (round((det[k] - v) / v, 3) if k in det else None) for k, v in TABLE1.items()}
    ev = s["events"]
    events = {"static_morphins": sum(e["action"] == "morphin" and e["scenario"] == 1
                                     for e in ev),
              "wait_D3": any(e["obstacle"] == "D3" and e["scenario"] == 4
                             and e["action"] == "wait" for e in ev),
              "D4_threats": sorted({(e["scenario"], e["action"]) for e in s["threats"]
                                    if e["obstacle"] == "D4"})}
    ok = (s["outcome"] == "success" and events["static_morphins"] >= 2 and events["wait_D3"]
          and any(sc == 5 for sc, _ in events["D4_threats"])
          and all(e is not None and abs(e) <= 0.10 for e in err.values()))
    return {"t_on": t_on, "y": y, "outcome": s["outcome"], "time_s": s["time_s"],
            "speed_error": err, "events": events, "all": ok}


def main():
    global P
    ap = argparse.ArgumentParser()
    ap.add_argument("--set", default="{}", help="Params changes as JSON")
    ap.add_argument("--tag", default="")
    a = ap.parse_args()
    P = Params().replace(**json.loads(a.set))
    res = {"params_changes": json.loads(a.set)}
    for name, (ts, ys) in GRIDS.items():
        rows = []
        for t_on, y in itertools.product(ts, ys):
            r = one(t_on, y)
            rows.append(r)
            print(f"{name} t_on {t_on} y {y}: {r['outcome']}, speed errors {r['speed_error']}, "
                  f"{r['events']}, all: {r['all']}", flush=True)
        res[name] = rows
        print(f"{name}: {sum(r['all'] for r in rows)} of {len(rows)} meet every check; "
              f"{sum(r['outcome'] == 'collision' for r in rows)} collide", flush=True)
    res["machine"] = machine_info()
    name = "d4_spawn_sweep" + (f"_{a.tag}" if a.tag else "") + ".json"
    write_json(Path(__file__).resolve().parent / "results" / name, res)


if __name__ == "__main__":
    main()
