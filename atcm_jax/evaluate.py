"""Large-scale statistical evaluation: many episodes in batches, one record per episode in a
SQLite store (`atcm_jax.store`), a summary with Wilson 95 % intervals, optional figures.

Determinism: episode ``i`` of a run with seed ``s`` draws its world with the first and its
rollout (scanner noise) with the second key of ``split(fold_in(PRNGKey(s), i))``
(`worldgen.episode_keys`). Nothing else enters an episode, so its record is the same whatever
the batch size, the order, the number of devices or processes, or a resume.

Engines (both run the same `step.step`, episode by episode, in lockstep over a batch of B slots;
B is rounded up to a multiple of the device count and the batch axis is sharded over the local
devices with a `NamedSharding` on a 1-D mesh):

* ``"stream"`` (default): the slots are refilled as episodes end. Every `chunk` control steps
  the finished episodes are harvested (their records committed to the store in one
  transaction) and their slots take the next episodes, so a batch does not wait for its
  slowest episode (a timeout runs ``max_steps`` steps, a success often a quarter of that).
  A chunk also stops early once every slot has finished.
* ``"batch"``: fixed batches of B episodes through `step.rollout_batch(record=False)` for
  ``num_steps`` steps, the last batch padded (the padding discarded); one transaction per
  batch.

Memory is flat in the number of episodes: one batch of states on the device, no trajectories.
"""
from __future__ import annotations

import hashlib
import io
import json
import math
import os
import time
from pathlib import Path

import jax
import jax.numpy as jnp
import numpy as np

from . import worldgen
from .step import check_inputs, check_resolution
from .store import Store

__all__ = ["evaluate", "summarize", "wilson", "write_plots", "store_path_for", "Z95"]

#: the two-sided 95 % normal quantile
Z95 = 1.959963984540054
_INFO_KEYS = ("feasible", "shortest_m", "density", "n_dynamic", "mean_speed", "start_goal_m")


# ============================================================================ statistics ====
def wilson(k: int, n: int, z: float = Z95) -> tuple[float, float]:
    """Wilson score interval of a binomial proportion k / n (``(0, 1)`` when n = 0)."""
    if n <= 0:
        return 0.0, 1.0
    if not 0 <= k <= n:
        raise ValueError(f"wilson: need 0 <= k <= n (got k={k}, n={n})")
    p = k / n
    z2 = z * z
    den = 1.0 + z2 / n
    centre = (p + z2 / (2 * n)) / den
    half = z / den * math.sqrt(p * (1 - p) / n + z2 / (4 * n * n))
    lo = 0.0 if k == 0 else max(0.0, centre - half)
    hi = 1.0 if k == n else min(1.0, centre + half)
    return lo, hi


# ============================================================================ sources =======
class _Source:
    """Where episode worlds come from: "random" (the generator with `kwargs`) or a World batch
    (from files or given), indexed by episode modulo its size."""

    def __init__(self, worlds, params, world_kwargs):
        self.data = None
        if isinstance(worlds, str) and worlds == "random":
            self.kind = "random"
            self.kwargs = worldgen.check_kwargs(params, **world_kwargs)
            self.id = "random"
            self.n = None
            check_resolution(params, float(params.resolution))
            return
        if world_kwargs:
            raise ValueError(f"evaluate: generator options {sorted(world_kwargs)} apply only "
                             "to random worlds")
        self.kind = "worlds"
        self.kwargs = {}
        if isinstance(worlds, (str, os.PathLike)):
            batch = worldgen.load_worlds(worlds, params)
            self.id = worldgen.world_source_id(worlds)
        else:
            batch = worlds
            if np.asarray(batch.occupancy).ndim == 2:
                batch = jax.tree_util.tree_map(lambda x: jnp.asarray(x)[None], batch)
            h = hashlib.sha256()
            for k in worldgen.WORLD_FIELDS:
                a = np.ascontiguousarray(np.asarray(getattr(batch, k)))
                h.update(k.encode() + str(a.shape).encode() + str(a.dtype).encode() + a.tobytes())
            self.id = f"worlds#sha256={h.hexdigest()[:16]}"
        self.n = int(np.asarray(batch.occupancy).shape[0])
        D = int(np.asarray(batch.dyn_mask).shape[-1])
        if D != params.max_dynamic:
            raise ValueError(f"World.max_dynamic: the worlds have {D} obstacle slots but "
                             f"Params.max_dynamic is {params.max_dynamic}")
        for res in np.unique(np.asarray(batch.resolution)):
            one = jax.tree_util.tree_map(lambda x: x[0], batch).replace(
                resolution=jnp.asarray(res))
            check_inputs(one, params)
        self.data = jax.tree_util.tree_map(jnp.asarray, batch)

    def episode(self, params, seed, idx, data):
        """(world, info, rollout key) of one episode (traced)."""
        kw, kr = worldgen.episode_keys(seed, jnp.maximum(idx, 0))
        if self.kind == "random":
            world, info = worldgen.random_world(kw, params, **self.kwargs)
            info = {k: info[k] for k in _INFO_KEYS}
            info["world_index"] = jnp.maximum(idx, 0).astype(jnp.int32)
        else:
            j = jnp.maximum(idx, 0) % self.n
            world = jax.tree_util.tree_map(lambda x: x[j], data)
            info = worldgen.world_info(world, params, min_sep=0.0)
            info["world_index"] = j.astype(jnp.int32)
        return world, info, kr


# ============================================================================ engine ========
def _finished(state, idx, limit):
    return (idx < 0) | state.done | (state.step >= limit)


def _rec_arrays(state, world, info, idx, limit):
    """The per-episode numbers the host turns into records (batched)."""
    i32 = jnp.int32
    out = dict(info)
    out.update(
        idx=idx, finished=_finished(state, idx, limit), outcome=state.outcome,
        done=state.done, step=state.step, steps_to_end=state.steps_to_end,
        path_length=state.path_length, min_clear_static=state.min_clear_static,
        min_clear_dynamic=state.min_clear_dynamic, scenario_counts=state.scenario_counts,
        action_counts=state.action_counts, wait_steps=state.wait_steps, overflow=state.overflow,
        n_clusters=state.n_clusters, n_correct=state.n_correct,
        n_detected=jnp.sum((state.detected & world.dyn_mask).astype(i32), -1),
        speed_err_sum=state.speed_err_sum, heading_err_sum=state.heading_err_sum,
        motion_count=state.motion_count)
    return out


class _Engine:
    def __init__(self, source: _Source, params, B: int, mesh, chunk: int):
        from jax.sharding import NamedSharding, PartitionSpec as P
        from .step import init_state, step
        self.source, self.B, self.chunk = source, B, chunk
        self.shard = NamedSharding(mesh, P("ep"))
        self.rep = NamedSharding(mesh, P())
        self.data = None if source.data is None else jax.device_put(source.data, self.rep)
        src = source

        def make_pool(params, seed, idx, data):
            w, info, key = jax.vmap(lambda i: src.episode(params, seed, i, data))(idx)
            return dict(world=w, info=info, key=key, idx=idx)

        def start(params, pool):
            st = jax.vmap(init_state, (0, None, 0))(pool["world"], params, pool["key"])
            return dict(world=pool["world"], info=pool["info"], state=st, idx=pool["idx"])

        def refill(params, slots, pool, pos, take):
            new = jax.tree_util.tree_map(lambda x: x[pos], pool)
            fresh = start(params, new)
            return jax.tree_util.tree_map(
                lambda a, b: jnp.where(take.reshape(take.shape + (1,) * (a.ndim - 1)), a, b),
                fresh, slots)

        def advance(params, slots, limit):
            world, idx = slots["world"], slots["idx"]
            vstep = jax.vmap(lambda w, s: step(w, s, params)[0])

            def cond(c):
                st, i = c
                return (i < chunk) & ~jnp.all(_finished(st, idx, limit))

            def body(c):
                st, i = c
                nst = vstep(world, st)
                go = st.step < limit
                nst = jax.tree_util.tree_map(
                    lambda a, b: jnp.where(go.reshape(go.shape + (1,) * (a.ndim - 1)), a, b),
                    nst, st)
                return nst, i + 1

            st, _ = jax.lax.while_loop(cond, body, (slots["state"], jnp.asarray(0, jnp.int32)))
            slots = dict(slots, state=st)
            return slots, _rec_arrays(st, world, slots["info"], idx, limit)

        def final_records(params, pool, final, limit):
            return _rec_arrays(final, pool["world"], pool["info"], pool["idx"], limit)

        sh = self.shard
        self.make_pool = jax.jit(make_pool, out_shardings=sh)
        self.start = jax.jit(start, out_shardings=sh)
        self.refill = jax.jit(refill, out_shardings=sh)
        self.advance = jax.jit(advance, out_shardings=sh)
        self.final_records = jax.jit(final_records, out_shardings=sh)
        self.compile_s = 0.0
        self._compiled = {}

    def call(self, name, *args):
        """Call jitted function `name`, compiling it ahead of time on first use (timed)."""
        c = self._compiled.get(name)
        if c is None:
            t0 = time.perf_counter()
            c = getattr(self, name).lower(*args).compile()
            self.compile_s += time.perf_counter() - t0
            self._compiled[name] = c
        return c(*args)

    def put(self, x):
        return jax.device_put(x, self.shard)

    def pool(self, params, seed, idx_block):
        return self.call("make_pool", params, jnp.asarray(seed, jnp.int32),
                         self.put(np.asarray(idx_block, np.int32)), self.data)

    # ------------------------------------------------------------------ stream ------------
    def run_stream(self, params, seed, indices, limit, emit):
        """Run `indices`; `emit(records)` after every chunk with the episodes that ended."""
        B = self.B
        indices = np.asarray(indices, np.int64)
        qpos = 0
        slots = None
        slot_idx = np.full(B, -1, np.int64)
        pool = None
        pool_idx = np.full(B, -1, np.int64)
        pool_next = B
        lim = jnp.asarray(limit, jnp.int32)
        while True:
            empty = np.nonzero(slot_idx < 0)[0]
            while len(empty):
                if pool_next >= B or pool_idx[pool_next] < 0:
                    if qpos >= len(indices):
                        break
                    block = indices[qpos:qpos + B]
                    qpos += len(block)
                    pool_idx = np.full(B, -1, np.int64)
                    pool_idx[:len(block)] = block
                    pool = self.pool(params, seed, pool_idx)
                    pool_next = 0
                if slots is None:
                    slots = self.call("start", params, pool)
                    slot_idx = pool_idx.copy()
                    pool_next = B
                    break
                n_av = int(np.sum(pool_idx[pool_next:] >= 0))
                n = min(len(empty), n_av)
                pos = np.zeros(B, np.int32)
                take = np.zeros(B, bool)
                pos[empty[:n]] = pool_next + np.arange(n)
                take[empty[:n]] = True
                slots = self.call("refill", params, slots, pool, self.put(pos), self.put(take))
                slot_idx[empty[:n]] = pool_idx[pool_next:pool_next + n]
                pool_next += n
                empty = empty[n:]
            if slots is None or not np.any(slot_idx >= 0):
                return
            slots, rec = self.call("advance", params, slots, lim)
            rec = jax.device_get(rec)
            fin = np.nonzero(np.asarray(rec["finished"]) & (slot_idx >= 0))[0]
            if len(fin):
                emit(_host_records(rec, fin, params))
                slot_idx[fin] = -1

    # ------------------------------------------------------------------ batch -------------
    def run_batch(self, params, seed, indices, num_steps, emit):
        from .step import rollout_batch
        B = self.B
        indices = np.asarray(indices, np.int64)
        lim = jnp.asarray(num_steps, jnp.int32)
        for q in range(0, len(indices), B):
            block = indices[q:q + B]
            idx = np.full(B, -1, np.int64)
            idx[:len(block)] = block
            pool = self.pool(params, seed, idx)
            if "rollout" not in self._compiled:
                t0 = time.perf_counter()
                self._compiled["rollout"] = rollout_batch.lower(
                    pool["world"], params, pool["key"], num_steps=num_steps).compile()
                self.compile_s += time.perf_counter() - t0
            final, _ = self._compiled["rollout"](pool["world"], params, pool["key"])
            rec = jax.device_get(self.call("final_records", params, pool, final, lim))
            emit(_host_records(rec, np.arange(len(block)), params))


_ENGINES: dict = {}


def _engine_for(source: _Source, params, B, devs, chunk) -> _Engine:
    """Engines are cached (their compiled functions with them) per source kind and options,
    static Params fields, batch, devices and chunk: numeric Params fields and the seed are
    arguments, so a new value reuses the compiled code."""
    from jax.sharding import Mesh
    data_sig = None if source.data is None else tuple(
        (k, tuple(np.shape(getattr(source.data, k)))) for k in worldgen.WORLD_FIELDS)
    key = (source.kind, json.dumps(source.kwargs, sort_keys=True), source.n, data_sig,
           jax.tree_util.tree_structure(params), B, tuple(d.id for d in devs), chunk)
    eng = _ENGINES.get(key)
    if eng is None:
        eng = _Engine(source, params, B, Mesh(np.array(devs), ("ep",)), chunk)
        if len(_ENGINES) >= 8:
            _ENGINES.pop(next(iter(_ENGINES)))
        _ENGINES[key] = eng
    else:
        eng.source = source
        eng.data = None if source.data is None else jax.device_put(source.data, eng.rep)
    return eng


def _opt(v):
    v = float(v)
    return v if math.isfinite(v) else None


def _host_records(rec, rows, params) -> list[dict]:
    from .prediction import ACTION_NAMES
    from .step import OUTCOME_NAMES, SUCCESS
    dt = float(params.dt)
    out = []
    for j in rows:
        g = lambda k: rec[k][j]  # noqa: E731
        code = int(g("outcome"))
        name = OUTCOME_NAMES[code]
        if name == "running":
            name = "timeout"
        steps = int(g("steps_to_end")) if bool(g("done")) else int(g("step"))
        path = float(g("path_length"))
        shortest = _opt(g("shortest_m"))
        cs, cd = float(g("min_clear_static")), float(g("min_clear_dynamic"))
        ncl, mc, ndyn = int(g("n_clusters")), int(g("motion_count")), int(g("n_dynamic"))
        ok = code == SUCCESS
        r = dict(
            episode=int(g("idx")), world_index=int(g("world_index")),
            feasible=int(bool(g("feasible"))), outcome=name, steps=steps, time_s=steps * dt,
            time_to_goal_s=steps * dt if ok else None, path_length_m=path,
            shortest_m=shortest,
            path_ratio=(path / shortest if ok and shortest else None),
            start_goal_m=float(g("start_goal_m")), min_clear_static_m=_opt(cs),
            min_clear_dynamic_m=_opt(cd), min_clear_m=_opt(min(cs, cd)),
            wait_s=int(g("wait_steps")) * dt, overflow=int(g("overflow")), n_clusters=ncl,
            n_correct=int(g("n_correct")),
            label_accuracy=(int(g("n_correct")) / ncl if ncl else None),
            n_dynamic=ndyn, n_detected=int(g("n_detected")),
            detection_rate=(int(g("n_detected")) / ndyn if ndyn else None),
            motion_count=mc,
            speed_err_mps=(float(g("speed_err_sum")) / mc if mc else None),
            heading_err_deg=(math.degrees(float(g("heading_err_sum")) / mc) if mc else None),
            density=float(g("density")), mean_obstacle_speed=_opt(g("mean_speed")))
        sc, ac = rec["scenario_counts"][j], rec["action_counts"][j]
        for i in range(7):
            r[f"scen_{i}"] = int(sc[i])
        for i, a in enumerate(ACTION_NAMES):
            r[f"act_{a}"] = int(ac[i])
        out.append(r)
    return out


# ============================================================================ evaluate ======
def store_path_for(out, process_index: int = 0, process_count: int = 1) -> Path:
    """``DIR/results.sqlite``, or ``DIR/results.p{i}.sqlite`` for process i of several."""
    out = Path(out)
    return out / ("results.sqlite" if process_count <= 1 else f"results.p{process_index}.sqlite")


def _devices(devices):
    local = jax.local_devices()
    if devices is None:
        return local
    if isinstance(devices, int) and not isinstance(devices, bool):
        if not 1 <= devices <= len(local):
            raise ValueError(f"evaluate: devices must be in 1..{len(local)} (got {devices})")
        return local[:devices]
    devs = list(devices)
    if not devs:
        raise ValueError("evaluate: empty device list")
    return devs


def _check_pos_int(name, v, lo=1):
    if isinstance(v, bool) or not isinstance(v, (int, np.integer)) or v < lo:
        raise ValueError(f"evaluate: {name} must be an integer >= {lo} (got {v!r})")
    return int(v)


def evaluate(n_episodes: int, params=None, batch: int = 256, worlds="random", seed: int = 0,
             out=None, resume: bool = False, progress=None, devices=None,
             num_steps: int | None = None, engine: str = "stream", chunk: int = 20,
             process_index: int | None = None, process_count: int | None = None,
             **world_kwargs) -> dict:
    """Run episodes ``0 .. n_episodes-1`` (this process's share of them) into a results store.

    Args:
      n_episodes: N; episode i takes its world and rollout keys from (seed, i) alone.
      params: `Params` (default: the defaults).
      batch: episodes in flight (rounded up to a multiple of the device count).
      worlds: ``"random"`` (generator options as keyword arguments, `worldgen.DEFAULTS`), a
        path (a directory of ROS ``.yaml`` maps or an ``.npz`` world set), or a `World` batch
        ``[N_w, ...]``; episode i uses world ``i % N_w``.
      seed: 0 .. 2**31 - 1.
      out: a folder for ``results.sqlite`` (None: an in-memory store, whose records the
        summary returns under ``"records"``).
      resume: complete an existing store of the same run (params, seed, worlds, steps).
      progress: None or a callable ``f(done, total, elapsed_s)`` called after every harvest
        (`atcm_jax.cli.common.ProgressBar` draws a bar).
      devices: None (all local devices), a count, or a device list.
      num_steps: steps per episode (default ``params.max_steps``).
      engine: ``"stream"`` (refill a slot as its episode ends) or ``"batch"``.
      chunk: steps between harvests of the stream engine.
      process_index / process_count: this process's share (default `jax.process_index` /
        `jax.process_count`): blocks of `batch` consecutive episodes go round-robin to the
        processes, each writing ``results.p{index}.sqlite``.
    Returns:
      the summary dict (`summarize`: rates over feasible episodes with Wilson 95 %
      intervals, means) plus ``episodes_run``, ``wall_s``, ``compile_s``,
      ``episodes_per_s``, ``out``, ``store``, ``devices``, ``batch``, ``steps``, ``seed``,
      ``engine``, ``worlds``. Raises ValueError naming a bad argument.
    """
    from . import __version__
    from .params import Params
    params = Params() if params is None else params
    if not isinstance(params, Params):
        raise ValueError("evaluate: params must be a Params")
    n_episodes = _check_pos_int("n_episodes", n_episodes)
    batch = _check_pos_int("batch", batch)
    chunk = _check_pos_int("chunk", chunk)
    seed = _check_pos_int("seed", seed, lo=0)
    if seed > 2 ** 31 - 1:
        raise ValueError(f"evaluate: seed must be < 2**31 (got {seed})")
    num_steps = int(params.max_steps) if num_steps is None else _check_pos_int("num_steps",
                                                                              num_steps)
    if engine not in ("stream", "batch"):
        raise ValueError(f"evaluate: engine must be 'stream' or 'batch' (got {engine!r})")
    pc = jax.process_count() if process_count is None else _check_pos_int("process_count",
                                                                          process_count)
    pi = jax.process_index() if process_index is None else int(process_index)
    if not 0 <= pi < pc:
        raise ValueError(f"evaluate: process_index must be in 0..{pc - 1} (got {pi})")
    if not (isinstance(worlds, (str, os.PathLike)) or hasattr(worlds, "occupancy")):
        raise ValueError("evaluate: worlds must be 'random', a path or a World batch")
    if isinstance(worlds, (str, os.PathLike)) and str(worlds) != "random" \
            and not Path(worlds).exists():
        raise ValueError(f"worlds {worlds}: does not exist")

    source = _Source(worlds, params, world_kwargs)
    devs = _devices(devices)
    B = -(-batch // len(devs)) * len(devs)
    run = dict(params=params.to_dict(), world_source=source.id,
               world_kwargs=json.loads(json.dumps(source.kwargs)), seed=seed,
               num_steps=num_steps, version=__version__, n_episodes=n_episodes, batch=B,
               process_index=pi, process_count=pc)
    path = None if out is None else store_path_for(out, pi, pc)
    store = Store.create(":memory:", run) if path is None else Store.open_run(path, run, resume)
    try:
        done = store.done_indices()
        share = [i for b in range(pi, -(-n_episodes // batch), pc)
                 for i in range(b * batch, min((b + 1) * batch, n_episodes)) if i not in done]
        eng = _engine_for(source, params, B, devs, chunk)
        compile_before = eng.compile_s
        cb = progress
        n_done = 0
        t0 = time.perf_counter()

        def emit(records):
            nonlocal n_done
            store.write(records)
            n_done += len(records)
            if cb:
                cb(n_done, len(share), time.perf_counter() - t0)

        if share:
            if engine == "stream":
                eng.run_stream(params, seed, share, num_steps, emit)
            else:
                eng.run_batch(params, seed, share, num_steps, emit)
        wall = time.perf_counter() - t0
        summary = summarize(store, n_episodes)
        summary.update(
            episodes_run=n_done, wall_s=round(wall, 3), compile_s=round(eng.compile_s - compile_before, 3),
            episodes_per_s=(round(n_done / wall, 3) if n_done and wall > 0 else None),
            out=None if out is None else str(out), store=None if path is None else str(path),
            devices=len(devs), batch=B, steps=num_steps, seed=seed, engine=engine,
            process_index=pi, process_count=pc, worlds=source.id)
        if path is None:
            summary["records"] = list(store.records())
        return summary
    finally:
        store.close()


def summarize(store, n_episodes: int | None = None) -> dict:
    """Rates over feasible episodes with Wilson 95 % intervals, and means, from a `Store` (or a
    path) over episodes ``< n_episodes`` (default: the run's)."""
    own = not isinstance(store, Store)
    if own:
        store = Store.open(store)
    try:
        n = int(store.run_info()["n_episodes"]) if n_episodes is None else int(n_episodes)
        c = store.conn
        q = lambda sql: c.execute(sql + " AND episode < ?", (n,)).fetchone()  # noqa: E731
        stored = q("SELECT COUNT(*) FROM episodes WHERE 1=1")[0]
        feas = q("SELECT COUNT(*) FROM episodes WHERE feasible = 1")[0]
        counts = {o: q(f"SELECT COUNT(*) FROM episodes WHERE feasible = 1 "
                       f"AND outcome = '{o}'")[0] for o in ("success", "collision", "timeout")}
        mean_t, med_ratio = q("SELECT AVG(time_to_goal_s), AVG(path_ratio) FROM episodes "
                              "WHERE feasible = 1 AND outcome = 'success'")
        mc, det, acc, ovf, wait = q("SELECT AVG(min_clear_m), SUM(n_detected) * 1.0 / "
                                    "NULLIF(SUM(n_dynamic), 0), SUM(n_correct) * 1.0 / "
                                    "NULLIF(SUM(n_clusters), 0), AVG(overflow > 0), AVG(wait_s) "
                                    "FROM episodes WHERE feasible = 1")
        out = {"episodes": stored, "requested": n, "complete": stored == n, "feasible": feas,
               "infeasible": stored - feas}
        for o, k in counts.items():
            out[f"{o}_rate"] = (k / feas) if feas else None
            out[f"{o}_ci95"] = list(wilson(k, feas))
            out[f"n_{o}"] = k
        out.update(mean_time_s=mean_t, mean_path_ratio=med_ratio, mean_min_clearance_m=mc,
                   detection_rate=det, label_accuracy=acc, overflow_fraction=ovf,
                   mean_wait_s=wait)
        # perception figures (issue 17): the motion errors of every dynamic-labelled cluster on
        # a moving obstacle, pooled over episodes (episode means weighted by their count)
        n_mo, s_err, h_err = q("SELECT SUM(motion_count), SUM(speed_err_mps * motion_count), "
                               "SUM(heading_err_deg * motion_count) FROM episodes "
                               "WHERE feasible = 1 AND motion_count > 0")
        out.update(motion_estimates=int(n_mo or 0),
                   mean_speed_error_mps=(s_err / n_mo) if n_mo else None,
                   mean_heading_error_deg=(h_err / n_mo) if n_mo else None)
        return out
    finally:
        if own:
            store.close()


# ============================================================================ plots =========
def _binned_rates(x, outcome, edges):
    rows = []
    for lo, hi in zip(edges[:-1], edges[1:]):
        m = (x >= lo) & ((x < hi) | (hi == edges[-1]) & (x <= hi))
        n = int(m.sum())
        row = {"lo": lo, "hi": hi, "n": n}
        for o in ("success", "collision", "timeout"):
            k = int(np.sum(outcome[m] == o))
            row[o] = (k / n if n else np.nan, *wilson(k, n))
        rows.append(row)
    return rows


def write_plots(store, out_dir, bins: int = 6) -> list[str]:
    """Figures of a store into `out_dir` (each written atomically): outcome rates against
    obstacle density and against mean obstacle speed (feasible episodes, binned, Wilson 95 %
    error bars), histograms of time to goal and of minimum clearance. Returns the paths."""
    import matplotlib
    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    from .atomic import write_bytes
    own = not isinstance(store, Store)
    if own:
        store = Store.open(store)
    try:
        n = int(store.run_info()["n_episodes"])
        f = "feasible = 1"
        dens = np.asarray(store.column("density", f, n), float)
        spd = np.asarray([np.nan if v is None else v
                          for v in store.column("mean_obstacle_speed", f, n)], float)
        outc = np.asarray(store.column("outcome", f, n), object)
        ttg = np.asarray([v for v in store.column("time_to_goal_s", f, n) if v is not None], float)
        clr_all = store.column("min_clear_m", f, n)
        clr = {o: np.asarray([v for v, oc in zip(clr_all, outc) if v is not None and oc == o],
                             float) for o in ("success", "collision", "timeout")}
    finally:
        if own:
            store.close()
    out_dir = Path(out_dir)
    out_dir.mkdir(parents=True, exist_ok=True)
    colours = {"success": "tab:green", "collision": "tab:red", "timeout": "tab:orange"}
    paths = []

    def save(fig, name):
        buf = io.BytesIO()
        fig.savefig(buf, format="png", dpi=110, bbox_inches="tight")
        plt.close(fig)
        write_bytes(out_dir / name, buf.getvalue())
        paths.append(str(out_dir / name))

    for x, label, name in ((dens, "static obstacle density (occupied fraction)",
                            "rates_vs_density.png"),
                           (spd, "mean dynamic-obstacle speed (m/s)", "rates_vs_speed.png")):
        fig, ax = plt.subplots(figsize=(6, 4))
        ok = np.isfinite(x)
        if ok.sum() >= 1:
            lo, hi = float(np.min(x[ok])), float(np.max(x[ok]))
            edges = np.linspace(lo, hi if hi > lo else lo + 1e-6, bins + 1)
            rows = _binned_rates(x[ok], outc[ok], edges)
            mid = np.array([(r["lo"] + r["hi"]) / 2 for r in rows])
            for j, o in enumerate(("success", "collision", "timeout")):
                p = np.array([r[o][0] for r in rows])
                err = np.array([[r[o][0] - r[o][1], r[o][2] - r[o][0]] if r["n"] else [0, 0]
                                for r in rows]).T
                shift = (j - 1) * (edges[1] - edges[0]) * 0.08
                ax.errorbar(mid + shift, p, yerr=err, fmt="o-", capsize=3, color=colours[o],
                            label=o)
            for m, r in zip(mid, rows):
                ax.annotate(f"n={r['n']}", (m, 1.02), ha="center", fontsize=7,
                            xycoords=("data", "axes fraction"))
        ax.set_ylim(-0.02, 1.02)
        ax.set_xlabel(label)
        ax.set_ylabel("rate (feasible episodes), 95 % Wilson")
        ax.legend(loc="best", fontsize=8)
        ax.grid(alpha=0.3)
        save(fig, name)
    fig, ax = plt.subplots(figsize=(6, 4))
    if len(ttg):
        ax.hist(ttg, bins=30, color="tab:green", alpha=0.8)
    ax.set_xlabel("time to goal (s), successful feasible episodes")
    ax.set_ylabel("episodes")
    ax.set_title(f"n = {len(ttg)}")
    ax.grid(alpha=0.3)
    save(fig, "time_to_goal_hist.png")
    fig, ax = plt.subplots(figsize=(6, 4))
    data = [clr[o] for o in colours]
    if sum(len(d) for d in data):
        ax.hist(data, bins=30, stacked=True, color=list(colours.values()), alpha=0.85,
                label=list(colours))
        ax.legend(fontsize=8)
    ax.set_xlabel("minimum clearance robot disc - obstacles (m; < 0: penetration at contact)")
    ax.set_ylabel("episodes")
    ax.set_title(f"n = {sum(len(d) for d in data)} feasible episodes (static part capped "
                 "at the contact test's reach)")
    ax.grid(alpha=0.3)
    save(fig, "clearance_hist.png")
    return paths


# ``atcm_jax.evaluate(...)`` calls `evaluate` (the package attribute is this module)
from ._callable import make_callable  # noqa: E402

make_callable(__name__, "evaluate")
