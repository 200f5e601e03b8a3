"""Throughput measurements (`atcm-jax bench`): raycasting, the full ATCM step at several batch
sizes, compile times (cold and through the persistent cache), peak memory, the NumPy
reference on the same worlds, and each stage's share of the step.

Rules: compile time is measured apart from throughput (``lower().compile()``); every timed
call ends in ``block_until_ready``; rates are medians over repeated runs; the machine and the
versions are recorded with the numbers. Compile-time and memory figures come from fresh
subprocesses, so that one measurement cannot warm another.
"""
from __future__ import annotations

import json
import os
import platform
import statistics
import subprocess
import sys
import tempfile
import time

import jax
import jax.numpy as jnp
import numpy as np

__all__ = ["run_bench", "machine_info", "timed", "bench_worlds"]

DEFAULT_BATCHES = (1, 64, 1024, 4096, 16384)


def machine_info() -> dict:
    import jaxlib
    cpu = platform.processor()
    try:
        with open("/proc/cpuinfo") as fh:
            for line in fh:
                if line.startswith("model name"):
                    cpu = line.split(":", 1)[1].strip()
                    break
    except OSError:
        pass
    try:
        load = os.getloadavg()[0]
    except OSError:
        load = None
    return {"cpu": cpu, "cores": os.cpu_count(), "python": platform.python_version(),
            "jax": jax.__version__, "jaxlib": jaxlib.__version__, "numpy": np.__version__,
            "backend": jax.default_backend(), "devices": [str(d) for d in jax.devices()],
            "load_avg_1min": load, "date": time.strftime("%Y-%m-%d %H:%M:%S")}


def timed(fn, *args, repeats: int = 5, min_time: float = 0.0) -> dict:
    """Median wall time of the compiled `fn(*args)`, after one warm-up call."""
    jax.block_until_ready(fn(*args))
    times = []
    while len(times) < repeats or sum(times) < min_time:
        t0 = time.perf_counter()
        jax.block_until_ready(fn(*args))
        times.append(time.perf_counter() - t0)
    return {"median_s": statistics.median(times), "min_s": min(times), "runs": len(times)}


def bench_worlds(params, batch: int, unique: int = 256, seed: int = 0):
    """`batch` default random worlds (`unique` distinct ones, tiled) and rollout keys."""
    from .worldgen import random_worlds
    u = min(unique, batch)
    worlds, _ = random_worlds(jax.random.PRNGKey(seed), u, params)
    idx = jnp.arange(batch) % u
    worlds = jax.tree_util.tree_map(lambda x: x[idx], worlds)
    keys = jax.random.split(jax.random.PRNGKey(seed + 1), batch)
    return worlds, keys


def warm_states(worlds, keys, params, steps: int = 12, step_fn=None):
    """States a few steps into their episodes (history filled, window map non-empty).
    `step_fn`: the vmapped step ``(worlds, states) -> states`` to use (default: jitted here)."""
    from .step import init_state, step
    st = jax.vmap(lambda w, k: init_state(w, params, k))(worlds, keys)
    f = step_fn or jax.jit(jax.vmap(lambda w, s: step(w, s, params)[0]))
    for _ in range(steps):
        st = f(worlds, st)
    return st


def bench_raycast(params, batch: int = 4096, repeats: int = 7) -> dict:
    from .scan import scan_batch
    worlds, _ = bench_worlds(params, batch)
    poses = worlds.start
    f = jax.jit(lambda w, p: scan_batch(w, p, 0.5, params).ranges)
    t0 = time.perf_counter()
    c = f.lower(worlds, poses).compile()
    comp = time.perf_counter() - t0
    tm = timed(c, worlds, poses, repeats=repeats, min_time=1.0)
    return {"batch": batch, "compile_s": comp, **tm,
            "beams_per_s": batch * params.n_beams / tm["median_s"]}


def bench_step(params, batch: int, steps: int, repeats: int = 5) -> dict:
    """Robot-steps/s of the jitted lockstep rollout (``record=False``) over `steps` steps."""
    from .step import rollout_batch
    worlds, keys = bench_worlds(params, batch)
    f = jax.jit(lambda w, k: rollout_batch(w, params, k, num_steps=steps, record=False)[0].pose)
    t0 = time.perf_counter()
    c = f.lower(worlds, keys).compile()
    comp = time.perf_counter() - t0
    tm = timed(c, worlds, keys, repeats=repeats)
    return {"batch": batch, "steps": steps, "compile_s": comp, **tm,
            "robot_steps_per_s": batch * steps / tm["median_s"],
            "ms_per_lockstep_step": tm["median_s"] / steps * 1e3}


def stage_times(params, batch: int = 4096, repeats: int = 5) -> dict:
    """Median time of each stage of the step, vmapped over `batch` robots mid-episode."""
    from . import classification as cls
    from .clustering import cluster_scan
    from .evasion import evade
    from .memory import memory_sub_target, memory_update
    from .morphin import morphin
    from .motion import dynamic_distance, static_distance, steer, unicycle
    from .perception_quality import perception_quality
    from .prediction import predict
    from .scan import scan
    from .step import step, window_map
    from .window import map_origin, neighbourhood_codes, update_perceived, update_window
    worlds, keys = bench_worlds(params, batch)
    # the full step, compiled once (on its first call): for the warm-up and its own time
    full = jax.jit(jax.vmap(lambda w, x: step(w, x, params)[0]))
    st = warm_states(worlds, keys, params, step_fn=full)
    K = params.max_clusters
    out = {}

    def run(name, fn, *args):
        c = jax.jit(jax.vmap(fn)).lower(*args).compile()
        res = c(*args)
        out[name] = timed(c, *args, repeats=repeats)["median_s"]
        return res

    s = run("scan", lambda w, x: scan(w, x.pose, x.t, params, key=x.key), worlds, st)
    cl = run("clustering", lambda w, x, rg: cluster_scan(rg, x.pose, w.origin, w.resolution,
                                                          params), worlds, st, s.ranges)

    def classify(x, c):
        return cls.classify_from_history(c, x.history, params)[0], cls.history_push(x.history, c)
    pc, _ = run("classification", classify, st, cl)

    def window(w, x, rg, c, p):
        # the window map, its codes and the sub-target (with the coarse memory's update and
        # path where Params.subtarget is 'memory', as `step.perceive_scan`)
        bl = jnp.where(c.beam_cluster >= 0, p.label[jnp.clip(c.beam_cluster, 0, K - 1)], -1)
        org = map_origin(w.origin, x.map_offset, w.resolution)     # the window map's frame
        pm = update_perceived(window_map(x, w.occupancy.shape[-2:], params), x.pose, rg, bl,
                              org, w.resolution, params)
        codes = neighbourhood_codes(pm, params.clear_cells)
        chooser = None
        if x.memory is not None:
            mem = memory_update(x.memory, x.pose, rg, bl, w.goal, w.origin, params)
            follow = memory_sub_target(x.pose, w.goal, codes, org, w.resolution, mem,
                                       w.origin, params, reach=params.clear_cells,
                                       memory_of=params)
            chooser = lambda _c: follow  # noqa: E731
        ce, tg, _ = update_window(x.window_center, x.sub_target, x.pose, w.goal, pm, org,
                                  w.resolution, params, codes=codes, reach=params.clear_cells,
                                  chooser=chooser)
        return pm, codes, tg
    pm, codes, tg = run("window", window, worlds, st, s.ranges, cl, pc)
    run("prediction", lambda x, c, p, t: predict(x.pose, t, c.center, c.radius, p.velocity,
                                                  p.label, c.mask, params), st, cl, pc, tg)
    run("morphin", lambda w, x, c, p, m, co, t: morphin(
        x.pose, c.center[0], t, m, map_origin(w.origin, x.map_offset, w.resolution),
        w.resolution, c.center, c.radius, p.velocity,
        c.mask & (p.label == cls.DYNAMIC), params, codes=co, max_dynamic=params.max_dynamic),
        worlds, st, cl, pc, pm, codes, tg)

    if params.evade:
        def evasion(w, x, c, p, co):
            moving = c.mask & (p.label == cls.DYNAMIC)
            org = map_origin(w.origin, x.map_offset, w.resolution)
            return evade(x.pose, params.v_max, 0.0, w.goal, c.center, c.radius, p.velocity,
                         moving, co, org, w.resolution, params, params)[1]
        run("evasion", evasion, worlds, st, cl, pc, codes)

    def motion(w, x):
        v, om = steer(x.pose, x.pose[2] + 0.1, params.v_max, params)
        nxt = unicycle(x.pose, v, om, params.dt)
        return (static_distance(w.occupancy, w.origin, w.resolution, x.pose[:2], nxt[:2]),
                dynamic_distance(w, x.pose[:2], nxt[:2], x.t, x.t + params.dt))
    run("motion", motion, worlds, st)
    run("metrics", lambda w, x, c, p, sc: perception_quality(c, p, sc.hit, w, x.t),
        worlds, st, cl, pc, s)
    out["full_step"] = timed(full, worlds, st, repeats=repeats)["median_s"]
    stages = {k: v for k, v in out.items() if k != "full_step"}
    total = sum(stages.values())
    return {"batch": batch, "seconds": out,
            "share": {k: v / total for k, v in stages.items()}, "sum_of_stages_s": total}


def bench_reference(params, n_worlds: int = 3, steps: int = 15) -> dict:
    """Steps/s of the NumPy reference closed loop on the same kind of worlds."""
    from .reference.step import init_state_ref, step_ref
    worlds, _ = bench_worlds(params, n_worlds)
    times = []
    for i in range(n_worlds):
        w = jax.tree_util.tree_map(lambda x: np.asarray(x[i]), worlds)
        st = init_state_ref(w, params)
        for _ in range(steps):
            t0 = time.perf_counter()
            st, _rec = step_ref(w, st, params)
            times.append(time.perf_counter() - t0)
            if st["done"]:
                break
    return {"steps": len(times), "median_step_s": statistics.median(times),
            "steps_per_s": 1.0 / statistics.median(times)}


_CHILD = r"""
import json, os, resource, sys, time
os.environ.setdefault("JAX_PLATFORMS", "cpu")
import jax
cache, mode = sys.argv[1], sys.argv[2]
if cache:
    jax.config.update("jax_compilation_cache_dir", cache)
    jax.config.update("jax_persistent_cache_min_compile_time_secs", 0.0)
from atcm_jax import Params
from atcm_jax.bench import bench_worlds
from atcm_jax.step import rollout_batch, step, init_state
p = Params()
B, N = int(sys.argv[3]), int(sys.argv[4])
w, k = bench_worlds(p, B)
out = {}
if mode == "compile":
    # the rollout first: whatever is compiled first pays for the warm-up of JAX's own caches
    f = jax.jit(lambda ww, kk: rollout_batch(ww, p, kk, num_steps=N, record=False)[0].outcome)
    t0 = time.perf_counter()
    f.lower(w, k).compile()
    out["rollout_compile_s"] = time.perf_counter() - t0
    st = jax.vmap(lambda ww, kk: init_state(ww, p, kk))(w, k)
    t0 = time.perf_counter()
    jax.jit(jax.vmap(lambda ww, s: step(ww, s, p)[0])).lower(w, st).compile()
    out["step_compile_s"] = time.perf_counter() - t0
else:
    # one user's process: compile and run one B-robot rollout without recording
    f = jax.jit(lambda ww, kk: rollout_batch(ww, p, kk, num_steps=N, record=False)[0].outcome)
    t0 = time.perf_counter()
    jax.block_until_ready(f(w, k))
    out["run_s"] = time.perf_counter() - t0
# VmHWM, not getrusage: ru_maxrss survives fork + exec, so a child would report the peak
# of the (large) parent that started it
with open("/proc/self/status") as fh:
    hwm = [l for l in fh if l.startswith("VmHWM:")]
out["peak_rss_mb"] = (float(hwm[0].split()[1]) / 1024.0 if hwm else
                      resource.getrusage(resource.RUSAGE_SELF).ru_maxrss / 1024.0)
print(json.dumps(out))
"""


_SHARDED = r"""
import json, os, sys
n = int(sys.argv[1])
os.environ["JAX_PLATFORMS"] = "cpu"
os.environ["XLA_FLAGS"] = (os.environ.get("XLA_FLAGS", "")
                           + f" --xla_force_host_platform_device_count={n}")
import jax, numpy as np
from jax.sharding import Mesh, NamedSharding, PartitionSpec
from atcm_jax import Params
from atcm_jax.bench import bench_worlds, timed
from atcm_jax.step import rollout_batch
p = Params()
B, S = int(sys.argv[2]), int(sys.argv[3])
w, k = bench_worlds(p, B)
sh = NamedSharding(Mesh(np.array(jax.devices()), ("batch",)), PartitionSpec("batch"))
w, k = jax.device_put(w, sh), jax.device_put(k, sh)
f = jax.jit(lambda w, k: rollout_batch(w, p, k, num_steps=S, record=False)[0].pose)
c = f.lower(w, k).compile()
tm = timed(c, w, k, repeats=3)
print(json.dumps({"devices": len(jax.devices()), "batch": B, "steps": S, **tm,
                  "robot_steps_per_s": B * S / tm["median_s"],
                  "ms_per_lockstep_step": tm["median_s"] / S * 1e3}))
"""


def bench_step_host_devices(batch: int = 4096, steps: int = 10, devices: int | None = None):
    """Robot-steps/s with the batch sharded over `devices` host (CPU) devices (default: one
    per core), in a fresh process (the device count is fixed when JAX starts). XLA runs one
    program per device concurrently, where one device's kernels mostly run one at a time."""
    n = devices or os.cpu_count() or 1
    out = subprocess.run([sys.executable, "-c", _SHARDED, str(n), str(batch), str(steps)],
                         capture_output=True, text=True, check=True)
    return json.loads(out.stdout.strip().splitlines()[-1])


def _child(cache: str, mode: str, batch: int, steps: int) -> dict:
    args = [sys.executable, "-c", _CHILD, cache, mode, str(batch), str(steps)]
    out = subprocess.run(args, capture_output=True, text=True, check=True)
    return json.loads(out.stdout.strip().splitlines()[-1])


def bench_compile_and_memory(batch: int = 4096, steps: int = 400, run_steps: int = 40) -> dict:
    """Cold compile (empty persistent cache) and warm compile (same cache, new process) of
    the step and of a `steps`-step rollout; and the peak resident memory of a fresh process
    that compiles (cold) and runs a `batch`-robot rollout of `run_steps` steps without
    recording (nothing grows with the steps then: the state is carried, nothing stacked)."""
    with tempfile.TemporaryDirectory() as cache:
        cold = _child(cache, "compile", batch, steps)
        warm = _child(cache, "compile", batch, steps)
    mem = _child("", "memory", batch, run_steps)
    return {"batch": batch, "steps": steps, "run_steps": run_steps,
            "step_cold_s": cold["step_compile_s"], "rollout_cold_s": cold["rollout_compile_s"],
            "step_warm_s": warm["step_compile_s"], "rollout_warm_s": warm["rollout_compile_s"],
            "rollout_run_s": mem["run_s"], "peak_rss_mb": mem["peak_rss_mb"],
            "peak_rss_compile_process_mb": max(cold["peak_rss_mb"], warm["peak_rss_mb"])}


def run_bench(batches=DEFAULT_BATCHES, params=None, quick: bool = False, progress=print) -> dict:
    from .params import Params
    params = params or Params()
    res = {"benchmark": "atcm-jax bench", "machine": machine_info(), "params": params.to_dict()}
    progress("raycast ...")
    ray = bench_raycast(params, batch=4096 if not quick else 256)
    res["raycast"] = ray
    res["raycast_mbeams_per_s"] = ray["beams_per_s"] / 1e6
    rows = {}
    for b in batches:
        steps = max(4, min(40, int(200_000 // max(b, 1) // 50))) if not quick else 4
        progress(f"step, batch {b} ({steps} steps a run) ...")
        rows[str(b)] = bench_step(params, b, steps, repeats=3 if b >= 4096 else 5)
    res["step"] = rows
    res["step_robot_steps_per_s"] = {k: v["robot_steps_per_s"] for k, v in rows.items()}
    hb = 256 if quick else 4096
    progress(f"step, batch {hb} sharded over one host device per core ...")
    res["step_host_devices"] = bench_step_host_devices(hb, 4 if quick else 10)
    progress("reference ...")
    ref = bench_reference(params, n_worlds=2 if quick else 3, steps=5 if quick else 15)
    res["reference"] = ref
    res["numpy_reference_steps_per_s"] = ref["steps_per_s"]
    big = str(max(batches))
    at = "4096" if "4096" in rows else big
    res["speedup_vs_reference"] = rows[at]["robot_steps_per_s"] / ref["steps_per_s"]
    res["speedup_batch"] = int(at)
    progress("stages ...")
    res["stages"] = stage_times(params, batch=256 if quick else 4096)
    progress("compile and memory (fresh processes) ...")
    cm = bench_compile_and_memory(batch=64 if quick else 4096, steps=40 if quick else 400)
    res["compile"] = cm
    res["compile_s"] = {"step_cold": cm["step_cold_s"], "rollout_400_cold": cm["rollout_cold_s"],
                        "step_warm": cm["step_warm_s"], "rollout_400_warm": cm["rollout_warm_s"]}
    res["peak_rss_mb"] = cm["peak_rss_mb"]
    return res


def markdown(res: dict) -> str:
    """The RESULTS.md table of a `run_bench` result."""
    m = res["machine"]
    lines = ["# atcm-jax benchmark results", "",
             f"Machine: {m['cpu']}, {m['cores']} cores, {m['backend']}; JAX {m['jax']}, "
             f"jaxlib {m['jaxlib']}, NumPy {m['numpy']}, Python {m['python']}; "
             f"{m['date']}; 1-min load average at start {m['load_avg_1min']}.", "",
             "Regenerate with `python benchmarks/run_all.py` (writes this file and "
             "`benchmarks/results/bench.json`).", "",
             "| measure | value |", "|---|---:|",
             f"| raycast, batch {res['raycast']['batch']} | "
             f"{res['raycast_mbeams_per_s']:.1f} M beams/s |"]
    for b, row in res["step"].items():
        lines.append(f"| full step, batch {b} | {row['robot_steps_per_s']:,.0f} robot-steps/s "
                     f"({row['ms_per_lockstep_step']:.2f} ms per lockstep step) |")
    hd = res.get("step_host_devices")
    if hd:
        lines.append(f"| full step, batch {hd['batch']}, sharded over {hd['devices']} host "
                     f"devices | {hd['robot_steps_per_s']:,.0f} robot-steps/s "
                     f"({hd['ms_per_lockstep_step']:.2f} ms per lockstep step) |")
    lines += [f"| NumPy reference | {res['numpy_reference_steps_per_s']:.2f} steps/s |",
              f"| speed-up at batch {res['speedup_batch']} | "
              f"{res['speedup_vs_reference']:,.0f}x |"]
    c = res["compile_s"]
    lines += [f"| compile, step (cold / warm cache) | {c['step_cold']:.1f} s / "
              f"{c['step_warm']:.2f} s |",
              f"| compile, {res['compile']['steps']}-step rollout at batch "
              f"{res['compile']['batch']} (cold / warm cache) | {c['rollout_400_cold']:.1f} s / "
              f"{c['rollout_400_warm']:.2f} s |",
              f"| peak resident memory of a process that compiles and runs a "
              f"{res['compile']['batch']}-robot rollout without recording | "
              f"{res['peak_rss_mb']:.0f} MB |",
              f"| peak resident memory of the process that compiles the step and the "
              f"{res['compile']['steps']}-step rollout | "
              f"{res['compile'].get('peak_rss_compile_process_mb', float('nan')):.0f} MB |", "",
              f"Stage shares of the step (each stage timed alone, vmapped over "
              f"{res['stages']['batch']} robots):", "", "| stage | ms | share |", "|---|---:|---:|"]
    for k, v in res["stages"]["seconds"].items():
        share = res["stages"]["share"].get(k)
        lines.append(f"| {k} | {v * 1e3:.1f} | {'' if share is None else f'{share:.0%}'} |")
    lines += ["", "A stage timed alone is compiled apart from the rest of the step, and XLA fuses "
              "it differently; `python benchmarks/profile_step.py` (`benchmarks/results/"
              "profile.md`) attributes the kernels of the benchmarked rollout itself."]
    return "\n".join(lines) + "\n"
