"""Motion-estimate error by cause (issue 17), on random worlds with the robot moving (closed
loop) and on named cases (open loop, the robot driving straight).

Every dynamic cluster on a moving obstacle is attributed to one cause
(`atcm_jax.perception_causes`): association with another obstacle, association with a wall,
splitting / occlusion, centre bias (disc / box); lag is reported as the part of the error a
finite difference misses. Also the first-detection latency and the label accuracy.

    PYTHONPATH=$PWD python benchmarks/perception_causes.py [--episodes 512] [--steps 400]
        [--seed 0] [--set '{"assoc_one_to_one": true}'] [--world '{"clip_movers": false}']
        [--tag NAME] [--cases-only]

Writes ``benchmarks/results/perception_causes[_TAG].json`` (with every feasible episode's
outcome, for a paired comparison: ``benchmarks/perception_paired.py``) and prints markdown
tables.
"""
from __future__ import annotations

import argparse
import json
import math
import sys
import time
from pathlib import Path

import jax
import jax.numpy as jnp
import numpy as np

sys.path.insert(0, str(Path(__file__).resolve().parent.parent))
sys.path.insert(0, str(Path(__file__).resolve().parent))
from common import machine_info, write_json        # noqa: E402

from atcm_jax import Params, World                 # noqa: E402
from atcm_jax import perception_causes as pc       # noqa: E402
from atcm_jax.classification import comparison_lag  # noqa: E402
from atcm_jax.step import OUTCOME_NAMES, init_state, perceive, rollout_batch, window_map  # noqa: E402
from atcm_jax.perception_quality import perception_quality     # noqa: E402
from atcm_jax.worldgen import episode_keys, random_world       # noqa: E402

WORLD_KEYS = _WORLD_KEYS = ("dyn_mask", "dyn_kind", "dyn_pos", "dyn_vel", "dyn_t_on")
REC_KEYS = _REC_KEYS = ("t", "active", "pose", "mask", "label", "truth", "assoc", "n_points", "center", "velocity")


# ------------------------------------------------------------------ random worlds ---------
def random_runs(p: Params, episodes: int, steps: int, seed: int, chunk: int = 64,
                world_opts=None):
    """Closed-loop episodes ``seed, 0 .. episodes-1`` (worlds and keys as `evaluate`; options
    `world_opts` of `random_world`): per episode the attribution rows, latencies, and the
    episode's State counters."""
    rows, lat, n_cl, n_ok, n_mo, s_err, h_err = [], [], 0, 0, 0, 0.0, 0.0
    conf, past, buckets = {}, {}, {}
    outcomes = {}
    lag, T = int(comparison_lag(p)), float(p.T)
    wo = dict(world_opts or {})
    gen = jax.jit(jax.vmap(lambda i: random_world(episode_keys(seed, i)[0], p, **wo)))
    for lo in range(0, episodes, chunk):
        idx = jnp.arange(lo, min(lo + chunk, episodes))
        worlds, info = gen(idx)
        keys = jax.vmap(lambda i: episode_keys(seed, i)[1])(idx)
        final, traj = rollout_batch(worlds, p, keys, num_steps=steps, record=True)
        # the worlds as the episodes met them (appearances held back, `motion.hold_spawns`)
        worlds = worlds.delayed(final.dyn_wait)
        # the true centres at each step's time (for the label buckets' motion since sighting)
        centres = jax.vmap(lambda w, ts: jax.vmap(w.dyn_centers)(ts))(worlds, traj.t)
        final, traj, worlds, info, centres = jax.device_get((final, traj, worlds, info,
                                                             centres))
        feas = np.asarray(info["feasible"], bool)
        for b in np.flatnonzero(feas):
            rec = {k: np.asarray(getattr(traj, k)[b]) for k in _REC_KEYS}
            w = {k: np.asarray(getattr(worlds, k)[b]) for k in _WORLD_KEYS}
            rows += pc.attribute(rec, w, lag, T)
            la = pc.first_detection_latency(rec, w, float(p.dt))
            lat += la
            conf = pc.merge_confusion(conf, pc.label_confusion(rec, w))
            past = pc.merge_confusion(past, pc.moving_by_past(rec, w, lag))
            buckets = pc.merge_confusion(buckets, pc.mover_buckets(rec, w, centres[b], p))
            n_cl += int(final.n_clusters[b])
            n_ok += int(final.n_correct[b])
            n_mo += int(final.motion_count[b])
            s_err += float(final.speed_err_sum[b])
            h_err += float(final.heading_err_sum[b])
            outcomes[int(idx[b])] = OUTCOME_NAMES[int(final.outcome[b])]
        print(f"  episodes {lo}..{lo + len(idx) - 1} done", file=sys.stderr, flush=True)
    return dict(rows=rows, latency_s=lat, outcomes=outcomes, label_confusion=conf,
                label_accuracy=n_ok / max(n_cl, 1), moving_by_past=past,
                mover_buckets=buckets,
                label_accuracy_fig4=pc.fig4_accuracy(conf, past) if conf else None,
                motion_count=n_mo, mean_speed_error_mps=s_err / max(n_mo, 1),
                mean_heading_error_deg=math.degrees(h_err / max(n_mo, 1)))


#: first-detection latency histogram bins (s); the last bin collects everything from 6 s
LAT_EDGES = [0.0, 0.5, 1.0, 1.5, 2.0, 2.5, 3.0, 3.5, 4.0, 5.0, 6.0, 1e9]


# ------------------------------------------------------------------ named cases -----------
GRID = (16, 48)          # 8 m x 24 m at 0.5 m
ROBOT = (4.0, 4.0, 0.0)
ROBOT_SPEED = 0.2        # m/s along +x


def _pol(speed, deg):
    h = math.radians(deg)
    return (speed * math.cos(h), speed * math.sin(h))


def named_cases():
    """name -> (World, robot velocity [3]). The robot drives along +x at ROBOT_SPEED."""
    free = np.zeros(GRID, bool)
    free[0, :] = free[-1, :] = free[:, 0] = free[:, -1] = True       # border walls
    cases = {}
    # a disc and a box a little slower than it, on headings 125 deg apart, crossing ahead
    vd, vb = _pol(0.6, 80.0), _pol(0.5, 205.0)
    meet, tm = np.array([7.2, 3.6]), 3.5
    cases["two movers crossing"] = World.from_grid(
        free, start=ROBOT, goal=ROBOT[:2], max_dynamic=4, dynamic=[
            dict(shape="disc", radius=0.3, position=tuple(meet - tm * np.array(vd)), velocity=vd),
            dict(shape="box", size=(0.5, 0.5), position=tuple(meet - tm * np.array(vb)),
                 velocity=vb)])
    # a disc coming the other way 0.7 m to the robot's left
    cases["mover passing close"] = World.from_grid(
        free, start=ROBOT, goal=ROBOT[:2], max_dynamic=4, dynamic=[
            dict(shape="disc", radius=0.25, position=(9.5, 4.7), velocity=(-0.5, 0.0))])
    # a box crossing ahead: it shows its -x and +y faces, then its -x and -y faces
    cases["box turning its faces"] = World.from_grid(
        free, start=ROBOT, goal=ROBOT[:2], max_dynamic=4, dynamic=[
            dict(shape="box", size=(0.8, 0.4), position=(7.5, 2.2), velocity=(0.0, 0.5))])
    # a disc coming out from behind a wall segment ahead-left
    walled = free.copy()
    walled[10:14, 14] = True                      # cells x 7.0, y 5.0 .. 6.5
    cases["mover emerging from behind a wall"] = World.from_grid(
        walled, start=ROBOT, goal=ROBOT[:2], max_dynamic=4, dynamic=[
            dict(shape="disc", radius=0.3, position=(8.3, 7.2), velocity=(0.0, -0.5))])
    return cases


def _perceive_one(world, pose, t, key, hist, perceived, wc, st, first, p, tracks, offset):
    out = perceive(world, pose, t, key, hist, perceived, wc, st, first, p, tracks=tracks,
                   map_offset=offset)
    q = perception_quality(out.clusters, out.perception, out.scan.hit, world, t)
    return out, q


def run_case(world, p: Params, steps: int = 40, robot_speed: float = ROBOT_SPEED):
    """Open loop: the robot drives straight at `robot_speed`; the step's perception (the same
    `perceive` as the closed loop) every dt. Returns the record dict (attribution input) and
    the main cluster's estimates per step. (The robot's motion is scripted, so its
    sub-target is not used: with ``subtarget='memory'``, which `perceive` cannot follow
    without the step's coarse memory, the window's own rule is taken instead.)"""
    if p.subtarget == "memory":
        p = p.replace(subtarget="euclid")
    st = init_state(world, p, jax.random.PRNGKey(0))
    f = jax.jit(_perceive_one)
    hist, wc, sub = st.history, st.window_center, st.sub_target
    perceived = window_map(st, world.occupancy.shape[-2:], p)
    tracks, offset = st.tracks, st.map_offset
    recs = {k: [] for k in _REC_KEYS}
    main = []
    for i in range(steps):
        t = i * float(p.dt)
        pose = jnp.asarray([ROBOT[0] + robot_speed * t, ROBOT[1], ROBOT[2]], jnp.float32)
        out, q = f(world, pose, jnp.float32(t), jax.random.PRNGKey(i), hist, perceived, wc, sub,
                   i == 0, p, tracks, offset)
        hist, perceived, wc, sub = out.history, out.perceived, out.window_center, out.sub_target
        tracks, offset = out.tracks, out.map_offset
        c, per = out.clusters, out.perception
        for k, v in (("t", t), ("active", True), ("pose", pose), ("mask", c.mask), ("label", per.label),
                     ("truth", q.truth), ("assoc", per.assoc), ("n_points", c.n_points),
                     ("center", c.center), ("velocity", per.velocity)):
            recs[k].append(np.asarray(v))
        m = np.asarray(q.main)
        main.append([(bool(q.main_dynamic[o]), float(per.speed[max(m[o], 0)]),
                      float(per.heading[max(m[o], 0)])) for o in range(m.shape[0])])
    return {k: np.stack(v) for k, v in recs.items()}, main


def case_report(name, world, p, steps=40):
    rec, main = run_case(world, p, steps)
    w = {k: np.asarray(getattr(world, k)) for k in _WORLD_KEYS}
    rows = pc.attribute(rec, w, int(comparison_lag(p)), float(p.T))
    per_obs = []
    for o in np.flatnonzero(w["dyn_mask"]):
        v = w["dyn_vel"][o]
        sp, hd = math.hypot(*v), math.degrees(math.atan2(v[1], v[0]))
        est = [(s, h) for (d, s, h) in (m[o] for m in main) if d]
        rel = [abs(s - sp) / sp for s, _ in est]
        he = [abs(math.degrees(pc.wrap_angle_np(h - math.radians(hd)))) for _, h in est]
        per_obs.append(dict(
            obstacle=int(o), kind="box" if int(w["dyn_kind"][o]) == 1 else "disc",
            true_speed=sp, true_heading_deg=hd, frames_dynamic=len(est),
            mean_speed=float(np.mean([s for s, _ in est])) if est else None,
            mean_rel_speed_err=float(np.mean(rel)) if est else None,
            mean_heading_err_deg=float(np.mean(he)) if est else None,
            frac_within=float(np.mean([(r <= 0.15) and (h <= 10) for r, h in zip(rel, he)]))
            if est else None,
            first_dynamic_step=next((i for i, m in enumerate(main) if m[o][0]), None)))
    return dict(obstacles=per_obs, causes=pc.summarize_causes(rows))


def main(argv=None):
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--episodes", type=int, default=512)
    ap.add_argument("--steps", type=int, default=400)
    ap.add_argument("--seed", type=int, default=0)
    ap.add_argument("--set", default="{}", help="Params fields as JSON")
    ap.add_argument("--paper", action="store_true", help="start from Params.paper()")
    ap.add_argument("--world", default="{}",
                    help='random world options as JSON (e.g. \'{"clip_movers": false}\')')
    ap.add_argument("--tag", default="")
    ap.add_argument("--cases-only", action="store_true")
    a = ap.parse_args(argv)
    base = Params.paper() if a.paper else Params()
    p = Params.from_dict(json.loads(a.set), base=base)
    t0 = time.time()
    world_opts = json.loads(a.world)
    res = {"params_set": json.loads(a.set), "world": world_opts, "paper": a.paper, "seed": a.seed,
           "episodes": a.episodes, "steps": a.steps, "cases": {}}
    for name, w in named_cases().items():
        res["cases"][name] = case_report(name, w, p)
        print(pc.cause_table(res["cases"][name]["causes"], name))
        for ob in res["cases"][name]["obstacles"]:
            print("  ", json.dumps(ob))
    if not a.cases_only:
        r = random_runs(p, a.episodes, a.steps, a.seed, world_opts=world_opts)
        summ = pc.summarize_causes(r.pop("rows"))
        lat = np.asarray(r.pop("latency_s"), float)
        res["random"] = dict(r, causes=summ, latency_s=dict(
            n=int(lat.size), median=float(np.median(lat)) if lat.size else None,
            p25=float(np.percentile(lat, 25)) if lat.size else None,
            p75=float(np.percentile(lat, 75)) if lat.size else None,
            p90=float(np.percentile(lat, 90)) if lat.size else None,
            mean=float(lat.mean()) if lat.size else None,
            # the distribution: counts per half-second bin, the last one open
            hist_edges_s=LAT_EDGES[:-1],
            hist=np.histogram(np.minimum(lat, LAT_EDGES[-2]), bins=LAT_EDGES)[0].tolist()))
        print(pc.cause_table(summ, f"random worlds, seed {a.seed}, {a.episodes} episodes"))
        print(pc.confusion_table(res["random"]["label_confusion"], "labels by truth"))
        print(pc.bucket_table(res["random"]["mover_buckets"], res["random"]["label_confusion"],
                              "labels of the clusters on movers, by bucket"))
        oc = list(res["random"]["outcomes"].values())
        res["random"]["outcome_counts"] = {o: oc.count(o) for o in sorted(set(oc))}
        print(json.dumps({k: v for k, v in res["random"].items() if k not in ("causes",
                                                                              "outcomes")},
                         indent=1))
    res["wall_s"] = round(time.time() - t0, 1)
    res["machine"] = machine_info()
    name = "perception_causes" + (f"_{a.tag}" if a.tag else "") + ".json"
    write_json(Path(__file__).resolve().parent / "results" / name, res)


if __name__ == "__main__":
    main()
