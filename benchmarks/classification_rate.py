"""Dynamic-classification rate against obstacle speed and the comparison interval T (SPEC §4).

Each sample: a disc (radius 0.25-0.4 m) at a random place 1.5-3 m in front of the robot and a
random heading, scanned at t0 and t0 + T; the second scan is clustered and classified against
the first (Fig. 4), the way the rollout does with its ring buffer. A sample counts when the disc
is fully in the window and the field of view at both times. Reported per (speed, T) cell:
the fraction of samples whose obstacle is classified dynamic, by its largest cluster ("main",
whose estimate the tests and the rollout's metrics use) and by any of its clusters; the median
relative speed error of the main cluster where it is dynamic. Speed 0 is a static obstacle:
its row is the false-positive rate. Conditions: robot standing still or driving at v_max
towards its heading; clustering with the default theta0 = 0 and with theta0 = 0.1 m.

    python benchmarks/classification_rate.py [--samples 384] [--out FILE.json]
"""
from __future__ import annotations

import argparse
import sys
import time
from pathlib import Path

import jax
import jax.numpy as jnp
import numpy as np

sys.path.insert(0, str(Path(__file__).resolve().parent))
from common import machine_info, write_json  # noqa: E402

from atcm_jax import Params, World, scan  # noqa: E402
from atcm_jax.classification import classify  # noqa: E402
from atcm_jax.clustering import cluster_scan  # noqa: E402
from atcm_jax.perception_quality import perception_quality  # noqa: E402

SPEEDS = [0.0, 0.1, 0.2, 0.3, 0.4, 0.5, 0.6, 0.7, 0.8, 0.9, 1.0, 1.1, 1.2]
TS = [0.5, 1.0, 1.5, 2.0, 2.5, 3.0]
CHUNK = 4096


def _base_world():
    # an empty 40 x 40 map, robot in the middle: the border walls are beyond the 4 m range
    return World.from_grid(np.zeros((40, 40), bool), start=(10.0, 10.0, 0.0), goal=(10.0, 10.0),
                           dynamic=[dict(radius=0.3, position=(12.0, 10.0))], max_dynamic=1)


def _make_eval(params):
    world0 = _base_world()

    def one(pose0, pose1, pos0, vel, radius, T):
        p = params.replace(T=T)
        w = world0.replace(dyn_pos=pos0[None], dyn_vel=vel[None],
                           dyn_size=jnp.stack([radius, radius])[None])
        s0 = scan(w, pose0, 0.0, p)
        s1 = scan(w, pose1, T, p)
        c0 = cluster_scan(s0.ranges, pose0, w.origin, w.resolution, p)
        c1 = cluster_scan(s1.ranges, pose1, w.origin, w.resolution, p)
        per = classify(c1, c0, True, p)
        q = perception_quality(c1, per, s1.hit, w, T)
        m = jnp.maximum(q.main[0], 0)
        return q.main[0] >= 0, q.main_dynamic[0], q.detected[0], per.speed[m]

    return jax.jit(jax.vmap(one))


def _samples(rng, n, speed, T, robot_v, v_max=0.5):
    """Random placements; returns inputs and a mask of samples fully visible at both times."""
    x, y = 10.0, 10.0
    th = rng.uniform(-np.pi, np.pi, n)
    d = rng.uniform(1.5, 3.0, n)
    b = th + rng.uniform(-np.radians(60), np.radians(60), n)
    mid = np.stack([x + d * np.cos(b), y + d * np.sin(b)], -1)
    hd = rng.uniform(-np.pi, np.pi, n)
    vel = speed * np.stack([np.cos(hd), np.sin(hd)], -1)
    vr = robot_v * v_max * np.stack([np.cos(th), np.sin(th)], -1)
    rob0 = np.array([x, y]) - 0.5 * T * vr
    rob1 = np.array([x, y]) + 0.5 * T * vr
    pos0, pos1 = mid - 0.5 * T * vel, mid + 0.5 * T * vel
    radius = rng.uniform(0.25, 0.4, n)
    ok = np.ones(n, bool)
    for rob, pos in ((rob0, pos0), (rob1, pos1)):
        rel = pos - rob
        dist = np.hypot(rel[:, 0], rel[:, 1])
        bear = (np.arctan2(rel[:, 1], rel[:, 0]) - th + np.pi) % (2 * np.pi) - np.pi
        # the whole disc inside the 4 m window and the front half-plane
        ok &= (dist >= 0.8) & (dist + radius <= 3.9) & \
              (np.abs(bear) + np.arcsin(np.minimum(radius / dist, 1.0)) <= np.radians(89))
    pose0 = np.concatenate([rob0, th[:, None]], -1)
    pose1 = np.concatenate([rob1, th[:, None]], -1)
    f32 = lambda a: np.asarray(a, np.float32)  # noqa: E731
    return (f32(pose0), f32(pose1), f32(pos0), f32(vel), f32(radius)), ok


def run(samples, out, seed=0):
    t_start = time.time()
    rng = np.random.default_rng(seed)
    results = []
    # dt = 0.1 s so that every T of the sweep is a whole number of control periods
    for theta0 in (0.0, 0.1):
        params = Params(theta0=theta0, dt=0.1, history_len=32)
        f = _make_eval(params)
        for robot_v in (0.0, 1.0):
            # all cells of one condition in fixed-size chunks (one compilation)
            cells, inputs, Tcol, masks = [], [], [], []
            for speed in SPEEDS:
                for T in TS:
                    inp, ok = _samples(rng, samples, speed, T, robot_v)
                    cells.append((speed, T))
                    inputs.append(inp)
                    Tcol.append(np.full(samples, T, np.float32))
                    masks.append(ok)
            cat = [np.concatenate([inp[j] for inp in inputs]) for j in range(5)]
            Tall = np.concatenate(Tcol)
            n = len(Tall)
            pad = (-n) % CHUNK
            cat = [np.concatenate([a, np.repeat(a[:1], pad, 0)]) for a in cat]
            Tall = np.concatenate([Tall, np.repeat(Tall[:1], pad)])
            outs = [f(*[a[i:i + CHUNK] for a in cat], Tall[i:i + CHUNK])
                    for i in range(0, n + pad, CHUNK)]
            seen, main_dyn, any_dyn, speed_est = (np.concatenate([np.asarray(o[j]) for o in outs])
                                                  [:n] for j in range(4))
            for j, ((speed, T), ok) in enumerate(zip(cells, masks)):
                sl = slice(j * samples, (j + 1) * samples)
                valid = ok & seen[sl]
                md, ad = main_dyn[sl][valid], any_dyn[sl][valid]
                est = speed_est[sl][valid][md]
                err = (float(np.median(np.abs(est - speed) / speed))
                       if speed > 0 and len(est) else None)
                results.append(dict(theta0=theta0, robot_speed=robot_v * params.v_max,
                                    speed=speed, T=T, n=int(valid.sum()),
                                    rate_main=float(md.mean()) if len(md) else None,
                                    rate_any=float(ad.mean()) if len(ad) else None,
                                    median_rel_speed_error=err))
    elapsed = time.time() - t_start
    doc = dict(benchmark="classification_rate", samples_per_cell=samples, speeds=SPEEDS, T=TS,
               elapsed_s=elapsed, machine=machine_info(), results=results,
               notes=("rate_main: the obstacle's largest cluster is classified dynamic; "
                      "rate_any: any of its clusters is; speed 0 = static obstacle "
                      "(false positives). dt = 0.1 s in this sweep so that every T is a "
                      "multiple of it; the default dt = 0.2 s allows only the even tenths."))
    write_json(out, doc)
    print(markdown(results))
    print(f"\n{len(results)} cells x {samples} samples in {elapsed:.0f} s -> {out}")
    return doc


def markdown(results) -> str:
    lines = []
    for theta0 in (0.0, 0.1):
        for robot_speed in (0.0, 0.5):
            rows = [r for r in results if r["theta0"] == theta0 and r["robot_speed"] == robot_speed]
            robot = "still" if robot_speed == 0 else f"at {robot_speed} m/s"
            lines.append(f"\n**theta0 = {theta0} m, robot {robot}** — % of samples classified "
                         "dynamic, main cluster (any cluster)\n")
            lines.append("| speed m/s | " + " | ".join(f"T = {T} s" for T in TS) + " |")
            lines.append("|---|" + "---|" * len(TS))
            for speed in SPEEDS:
                cells = []
                for T in TS:
                    r = next(x for x in rows if x["speed"] == speed and x["T"] == T)
                    cells.append("—" if r["rate_main"] is None else
                                 f"{100 * r['rate_main']:.0f} ({100 * r['rate_any']:.0f})")
                name = "0 (static)" if speed == 0 else f"{speed:.1f}"
                lines.append(f"| {name} | " + " | ".join(cells) + " |")
    for theta0 in (0.0, 0.1):
        rows = [r for r in results if r["theta0"] == theta0 and r["robot_speed"] == 0.0]
        lines.append(f"\n**theta0 = {theta0} m, robot still** — median relative speed error of "
                     "the main cluster where it is dynamic (%)\n")
        lines.append("| speed m/s | " + " | ".join(f"T = {T} s" for T in TS) + " |")
        lines.append("|---|" + "---|" * len(TS))
        for speed in SPEEDS[1:]:
            cells = []
            for T in TS:
                r = next(x for x in rows if x["speed"] == speed and x["T"] == T)
                e = r["median_rel_speed_error"]
                cells.append("—" if e is None else f"{100 * e:.0f}")
            lines.append(f"| {speed:.1f} | " + " | ".join(cells) + " |")
    return "\n".join(lines)


def main(argv=None):
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--samples", type=int, default=384)
    ap.add_argument("--seed", type=int, default=0)
    ap.add_argument("--out", default=str(Path(__file__).resolve().parent / "results"
                                         / "classification_rate.json"))
    a = ap.parse_args(argv)
    run(a.samples, a.out, a.seed)


if __name__ == "__main__":
    main()
