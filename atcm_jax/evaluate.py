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

import functools
import hashlib
import io
import json
import math
import os
import time
from pathlib import Path
from typing import Any, NamedTuple

import jax
import jax.numpy as jnp
import numpy as np

from . import worldgen
from .runtime import release_freed_memory
from .scan import map_tables, tables_axis
from .step import check_params_at
from .store import Store
from .world import World

__all__ = ["evaluate", "summarize", "wilson", "mcnemar_exact", "write_plots", "store_path_for",
           "Z95"]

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


def mcnemar_exact(b: int, c: int) -> float:
    """Exact two-sided McNemar p of a paired comparison with `b` and `c` discordant pairs
    (pairs where only the first, only the second succeeded): ``min(1, 2 P[X <= min(b, c)])``
    for ``X ~ Binomial(b + c, 1/2)``; 1 when there is no discordant pair."""
    for name, v in (("b", b), ("c", c)):
        if isinstance(v, bool) or not isinstance(v, (int, np.integer)) or v < 0:
            raise ValueError(f"mcnemar_exact: {name} must be an integer >= 0 (got {v!r})")
    n, k = int(b) + int(c), min(int(b), int(c))
    if n == 0:
        return 1.0
    # sum_{i<=k} C(n, i) / 2^n in logs: 2^n overflows a float beyond n = 1023
    logs = [math.lgamma(n + 1) - math.lgamma(i + 1) - math.lgamma(n - i + 1) - n * math.log(2)
            for i in range(k + 1)]
    m = max(logs)
    return min(1.0, 2.0 * math.exp(m) * sum(math.exp(v - m) for v in logs))


# ============================================================================ sources =======
class _Source:
    """Where episode worlds come from: "random" (a world family's generator with `kwargs`) or
    one group of a world set (same grid shape and resolution), indexed by episode modulo the
    set's size `n`; the group's `members` are the world indices it holds; `params` are the
    run's, bound to the source's resolution (`Params.for_resolution`)."""

    def __init__(self, kind, sid, kwargs, params, n=None, data=None, members=None,
                 family=None):
        self.kind, self.id, self.kwargs, self.n, self.data = kind, sid, kwargs, n, data
        self.members, self.family, self.params = members, family, params

    def episode(self, params, seed, idx, data):
        """(world, info, rollout key) of one episode (traced)."""
        kw, kr = worldgen.episode_keys(seed, jnp.maximum(idx, 0))
        if self.kind == "random":
            if self.family is None:
                world, info = worldgen.random_world(kw, params, **self.kwargs)
            else:
                from . import families
                world, info = families.family_world_checked(self.family, kw, params,
                                                            self.kwargs)
            info = {k: info[k] for k in _INFO_KEYS}
            info["world_index"] = jnp.maximum(idx, 0).astype(jnp.int32)
        else:
            j = jnp.maximum(idx, 0) % self.n
            loc = data["lookup"][j]
            world = jax.tree_util.tree_map(lambda x: x[data["map_of"][loc]], data["maps"])
            world = world.replace(start=data["start"][loc], goal=data["goal"][loc])
            info = {k: data["info"][k][loc] for k in _INFO_KEYS}
            info["world_index"] = j.astype(jnp.int32)
        return world, info, kr


def _group_source(group, n, sid, params) -> _Source:
    """A world-set group (`worldsets.load_map_set` layout) as a source; the facts of every
    world (`worldgen.world_info`: feasibility, shortest path, ...) are computed once here."""
    from .placement import check_start_goal, feasibility_options
    from .worldsets import group_worlds
    maps = jax.tree_util.tree_map(jnp.asarray, group["maps"])
    D = int(np.asarray(maps.dyn_mask).shape[-1])
    if D != params.max_dynamic:
        raise ValueError(f"World.max_dynamic: the worlds have {D} obstacle slots but "
                         f"Params.max_dynamic is {params.max_dynamic}")
    worlds = group_worlds(group)
    res = np.unique(np.asarray(maps.resolution))
    if res.size != 1:
        raise ValueError("World.resolution: the worlds mix resolutions "
                         f"{sorted(float(v) for v in res)}; evaluate one resolution at a time "
                         "(or a directory of ROS maps, which runs one group per resolution)")
    params = params.for_resolution(float(res[0]))
    check_params_at(params, float(res[0]))
    check_start_goal(worlds, params)
    opts = feasibility_options(params, float(res[0]))
    info = jax.device_get(jax.jit(lambda w: jax.lax.map(
        lambda x: worldgen.world_info(x, params, min_sep=0.0, **opts), w))(worlds))
    members = np.asarray(group["members"], np.int64)
    lookup = np.zeros(n, np.int32)
    lookup[members] = np.arange(len(members), dtype=np.int32)
    grid = None
    if maps.occupancy.shape[0] == 1:
        # one map: its grid is shared by every episode of a batch (World.share_grid), and the
        # episodes' own worlds carry a 1 x 1 stand-in
        grid = maps.occupancy[0]
        maps = maps.replace(occupancy=jnp.zeros((1, 1, 1), bool))
    data = dict(maps=maps, start=jnp.asarray(group["start"], jnp.float32),
                goal=jnp.asarray(group["goal"], jnp.float32),
                map_of=jnp.asarray(group["map_of"], jnp.int32), lookup=jnp.asarray(lookup),
                info={k: jnp.asarray(info[k]) for k in _INFO_KEYS})
    if grid is not None:
        data["grid"] = grid
    return _Source("worlds", sid, {}, params, n=n, data=data, members=members)


#: a world-set group of maps this large (cells) runs one map per source, so that each map's
#: grid is shared by the episodes of a batch instead of copied into each
SHARE_GRID_CELLS = 128 * 128


def _split_large(group) -> list:
    """`group` as one group per map when its maps are large (`SHARE_GRID_CELLS`)."""
    occ = group["maps"].occupancy
    n_maps = int(np.shape(occ)[0])
    if n_maps == 1 or int(np.prod(np.shape(occ)[1:])) < SHARE_GRID_CELLS:
        return [group]
    map_of = np.asarray(group["map_of"])
    out = []
    for m in range(n_maps):
        sel = np.flatnonzero(map_of == m)
        if len(sel) == 0:
            continue
        out.append(dict(group, maps=jax.tree_util.tree_map(lambda x: x[m:m + 1], group["maps"]),
                        start=np.asarray(group["start"])[sel],
                        goal=np.asarray(group["goal"])[sel],
                        map_of=np.zeros(len(sel), np.int32),
                        members=np.asarray(group["members"])[sel]))
    return out


def _full_world(world, data):
    """The episodes' worlds with their map's grid: the shared one where the source has one."""
    if data is not None and "grid" in data:
        return World.share_grid(world, data["grid"])
    return world


def _sources(worlds, params, world_kwargs, family, pairs, seed, unknown, min_dist=None):
    """(sources, id, kwargs) of a run: one source for random worlds, one per group (grid
    shape and resolution) for a world set."""
    if isinstance(worlds, str) and worlds == "random":
        if pairs is not None:
            raise ValueError("evaluate: pairs applies to maps (worlds=DIR), not random worlds")
        if family is None or family == "rectangles" and not (
                set(world_kwargs) & {"resolution", "map_size", "rect"}):
            kwargs = worldgen.check_kwargs(params, **world_kwargs)
            fam, sid, res = None, "random", float(params.resolution)
        else:
            from . import families
            kwargs = families.check_family(family, params, **world_kwargs)
            o = kwargs
            fam, sid = family, f"family:{family}"
            res = float(o.get("resolution", params.resolution))
        check_params_at(params, res)
        return [_Source("random", sid, kwargs, params.for_resolution(res), family=fam)], sid, \
            kwargs
    if world_kwargs:
        raise ValueError(f"evaluate: generator options {sorted(world_kwargs)} apply only "
                         "to random worlds")
    if family is not None:
        raise ValueError("evaluate: family applies to random worlds (worlds='random')")
    is_maps = isinstance(worlds, (str, os.PathLike)) and (
        Path(worlds).is_dir() or Path(worlds).suffix.lower() in (".yaml", ".yml"))
    if is_maps:
        from .worldsets import load_map_set
        groups, n, sid = load_map_set(worlds, params, pairs=pairs, seed=seed, unknown=unknown,
                                      min_dist=min_dist)
    else:
        if pairs is not None:
            raise ValueError("evaluate: pairs applies to ROS maps (a directory or a .yaml)")
        if isinstance(worlds, (str, os.PathLike)):
            batch = worldgen.load_worlds(worlds, params, unknown=unknown)
            sid = worldgen.world_source_id(worlds)
        else:
            batch = worlds
            if np.asarray(batch.occupancy).ndim == 2:
                batch = jax.tree_util.tree_map(lambda x: jnp.asarray(x)[None], batch)
            h = hashlib.sha256()
            for k in worldgen.WORLD_FIELDS:
                a = np.ascontiguousarray(np.asarray(getattr(batch, k)))
                h.update(k.encode() + str(a.shape).encode() + str(a.dtype).encode() + a.tobytes())
            sid = f"worlds#sha256={h.hexdigest()[:16]}"
        n = int(np.asarray(batch.occupancy).shape[0])
        groups = [dict(maps=batch, start=np.asarray(batch.start), goal=np.asarray(batch.goal),
                       map_of=np.arange(n, dtype=np.int32), members=np.arange(n))]
    groups = [h for g in groups for h in _split_large(g)]
    return [_group_source(g, n, sid, params) for g in groups], sid, {}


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


def _sim_rec_arrays(ep, world, info, idx, limit):
    """`_rec_arrays` of an `atcm_jax.sim.Episode` (any planner): the simulator's metrics, and
    the perception counts of a planner whose `PlannerMetrics` give them (the ATCM planner);
    zero otherwise (NULL in the store)."""
    i32 = jnp.int32
    m = ep.metrics
    zero = jnp.zeros(idx.shape, i32)
    zf = jnp.zeros(idx.shape, jnp.float32)
    q = ep.quality if isinstance(ep.quality, dict) else {}
    n_det = (jnp.sum((q["detected"] & world.dyn_mask).astype(i32), -1) if "detected" in q
             else zero)
    out = dict(info)
    out.update(
        idx=idx, finished=_finished(ep, idx, limit), outcome=ep.outcome, done=ep.done,
        step=ep.step, steps_to_end=ep.steps_to_end, path_length=m.path_length,
        min_clear_static=m.min_clear_static, min_clear_dynamic=m.min_clear_dynamic,
        scenario_counts=m.scenario_counts, action_counts=m.action_counts,
        wait_steps=m.wait_steps, overflow=q.get("overflow", zero),
        n_clusters=q.get("n_clusters", zero), n_correct=q.get("n_correct", zero),
        n_detected=n_det, speed_err_sum=q.get("speed_err_sum", zf),
        heading_err_sum=q.get("heading_err_sum", zf),
        motion_count=q.get("motion_count", zero))
    return out


class _Program(NamedTuple):
    """What an engine runs per episode: ``init(world, params, key)``, ``step(world, state,
    params, tables=None) -> state`` (`tables`: the map's `scan.map_tables`), ``records(state, world, info, idx, limit)`` (batched) and
    ``rollout(worlds, params, keys, num_steps)`` (jitted, with ``.lower``)."""
    init: Any
    step: Any
    records: Any
    rollout: Any


def _program(planner, planner_params) -> _Program:
    """ATCM's own step (``planner`` None), or a `planners.Planner` run by `atcm_jax.sim`."""
    if planner is None:
        from .step import init_state, rollout_batch_bound, step
        return _Program(init_state, lambda w, s, p, tb=None: step(w, s, p, tb)[0], _rec_arrays,
                        rollout_batch_bound)
    from . import sim
    pl, pp = planner, planner_params

    @functools.partial(jax.jit, static_argnames=("num_steps",))
    def rollout(worlds, params, keys, num_steps):
        return sim.rollout_planner_batch_bound(worlds, pl, pp, params, keys,
                                               num_steps=num_steps)

    return _Program(lambda w, p, k: sim.init_episode(w, pl, pp, p, k),
                    lambda w, e, p, tb=None: sim.episode_step(w, e, pl, pp, p, tb)[0],
                    _sim_rec_arrays,
                    rollout)


class _Engine:
    def __init__(self, source: _Source, params, B: int, mesh, chunk: int,
                 program: _Program):
        from jax.sharding import NamedSharding, PartitionSpec as P
        init_state, step, rec_arrays = program.init, program.step, program.records
        self.program = program
        self.source, self.B, self.chunk = source, B, chunk
        self.shard = NamedSharding(mesh, P("ep"))
        self.rep = NamedSharding(mesh, P())
        self.data = None if source.data is None else jax.device_put(source.data, self.rep)
        src = source

        def make_pool(params, seed, idx, data):
            w, info, key = jax.vmap(lambda i: src.episode(params, seed, i, data))(idx)
            return dict(world=w, info=info, key=key, idx=idx)

        def start(params, pool, data):
            world = _full_world(pool["world"], data)
            st = jax.vmap(init_state, (World.batch_axes(world), None, 0))(world, params,
                                                                          pool["key"])
            return dict(world=pool["world"], info=pool["info"], state=st, idx=pool["idx"])

        def refill(params, slots, pool, pos, take, data):
            new = jax.tree_util.tree_map(lambda x: x[pos], pool)
            fresh = start(params, new, data)
            return jax.tree_util.tree_map(
                lambda a, b: jnp.where(take.reshape(take.shape + (1,) * (a.ndim - 1)), a, b),
                fresh, slots)

        def advance(params, slots, limit, data):
            world, idx = _full_world(slots["world"], data), slots["idx"]
            # the scanner's tables once per chunk, outside its loop (one for a shared grid)
            tables = map_tables(world, params)
            vstep = jax.vmap(lambda w, s, tb: step(w, s, params, tb),
                             (World.batch_axes(world), 0, tables_axis(tables)))

            def cond(c):
                st, i = c
                return (i < chunk) & ~jnp.all(_finished(st, idx, limit))

            def body(c):
                st, i = c
                nst = vstep(world, st, tables)
                go = st.step < limit
                nst = jax.tree_util.tree_map(
                    lambda a, b: jnp.where(go.reshape(go.shape + (1,) * (a.ndim - 1)), a, b),
                    nst, st)
                return nst, i + 1

            st, _ = jax.lax.while_loop(cond, body, (slots["state"], jnp.asarray(0, jnp.int32)))
            slots = dict(slots, state=st)
            return slots, rec_arrays(st, world, slots["info"], idx, limit)

        def final_records(params, pool, final, limit):
            return rec_arrays(final, pool["world"], pool["info"], pool["idx"], limit)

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
            release_freed_memory()          # the compiler's heap, before the run allocates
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
                    slots = self.call("start", params, pool, self.data)
                    slot_idx = pool_idx.copy()
                    pool_next = B
                    break
                n_av = int(np.sum(pool_idx[pool_next:] >= 0))
                n = min(len(empty), n_av)
                pos = np.zeros(B, np.int32)
                take = np.zeros(B, bool)
                pos[empty[:n]] = pool_next + np.arange(n)
                take[empty[:n]] = True
                slots = self.call("refill", params, slots, pool, self.put(pos), self.put(take),
                                  self.data)
                slot_idx[empty[:n]] = pool_idx[pool_next:pool_next + n]
                pool_next += n
                empty = empty[n:]
            if slots is None or not np.any(slot_idx >= 0):
                return
            slots, rec = self.call("advance", params, slots, lim, self.data)
            rec = jax.device_get(rec)
            fin = np.nonzero(np.asarray(rec["finished"]) & (slot_idx >= 0))[0]
            if len(fin):
                emit(_host_records(rec, fin, params))
                slot_idx[fin] = -1

    # ------------------------------------------------------------------ batch -------------
    def run_batch(self, params, seed, indices, num_steps, emit):
        rollout_batch = self.program.rollout
        B = self.B
        indices = np.asarray(indices, np.int64)
        lim = jnp.asarray(num_steps, jnp.int32)
        for q in range(0, len(indices), B):
            block = indices[q:q + B]
            idx = np.full(B, -1, np.int64)
            idx[:len(block)] = block
            pool = self.pool(params, seed, idx)
            world = _full_world(pool["world"], self.data)
            if "rollout" not in self._compiled:
                t0 = time.perf_counter()
                self._compiled["rollout"] = rollout_batch.lower(
                    world, params, pool["key"], num_steps=num_steps).compile()
                release_freed_memory()
                self.compile_s += time.perf_counter() - t0
            final, _ = self._compiled["rollout"](world, params, pool["key"])
            rec = jax.device_get(self.call("final_records", params, pool, final, lim))
            emit(_host_records(rec, np.arange(len(block)), params))


_ENGINES: dict = {}


def _engine_for(source: _Source, params, B, devs, chunk, planner=None,
                planner_params=None) -> _Engine:
    """Engines are cached (their compiled functions with them) per source kind and options,
    static Params fields, batch, devices, chunk and planner (with its parameters, closed
    over): numeric Params fields and the seed are arguments, so a new value reuses the
    compiled code."""
    from jax.sharding import Mesh
    data_sig = None if source.data is None else str(jax.tree_util.tree_map(
        lambda x: tuple(np.shape(x)), source.data))
    key = (source.kind, source.family, json.dumps(source.kwargs, sort_keys=True), source.n,
           data_sig,
           jax.tree_util.tree_structure(params), B, tuple(d.id for d in devs), chunk,
           planner, planner_params)
    eng = _ENGINES.get(key)
    if eng is None:
        eng = _Engine(source, params, B, Mesh(np.array(devs), ("ep",)), chunk,
                      _program(planner, planner_params))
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


def _resolve_planner(planner, planner_params):
    """``(Planner or None for ATCM, its parameters, {"name", "params"})`` of `evaluate`'s
    planner argument; the identity goes into the store's run record."""
    from .planners import Planner, get_planner
    if isinstance(planner, Planner):
        pl, name = planner, planner.name
    elif isinstance(planner, str):
        pl, name = get_planner(planner), planner
    else:
        raise ValueError(f"evaluate: planner must be a name or a Planner (got {planner!r})")
    if pl is None:
        if planner_params is not None:
            raise ValueError("evaluate: planner_params apply to other planners than atcm "
                             "(ATCM's are the Params)")
        return None, None, {"name": "atcm", "params": None}
    pp = pl.params if planner_params is None else planner_params
    to_dict = getattr(pp, "to_dict", None)
    ident = to_dict() if callable(to_dict) else (None if pp is None else repr(pp))
    return pl, pp, {"name": name, "params": json.loads(json.dumps(ident, default=str))}


def evaluate(n_episodes: int, params=None, batch: int = 256, worlds="random", seed: int = 0,
             out=None, resume: bool = False, progress=None, devices=None,
             num_steps: int | None = None, engine: str = "stream", chunk: int = 20,
             process_index: int | None = None, process_count: int | None = None,
             family: str | None = None, pairs: int | None = None, unknown: str = "occupied",
             min_dist: float | None = None, planner="atcm", planner_params=None,
             **world_kwargs) -> dict:
    """Run episodes ``0 .. n_episodes-1`` (this process's share of them) into a results store.

    Args:
      n_episodes: N; episode i takes its world and rollout keys from (seed, i) alone.
      params: `Params` (default: the defaults); bound to each world group's resolution.
      batch: episodes in flight (rounded up to a multiple of the device count).
      worlds: ``"random"`` (a world family's generator, its options as keyword arguments:
        `worldgen.DEFAULTS`, `families.FAMILIES`), a path (a directory of ROS ``.yaml`` maps,
        one ``.yaml``, or an ``.npz`` world set), or a `World` batch ``[N_w, ...]``; episode
        i uses world ``i % N_w``. A set of ROS maps may mix grid sizes and resolutions: it
        runs as groups of one shape and resolution, each compiled once
        (`worldsets.load_map_set`).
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
      family: the random-world family (`families.FAMILIES`; None: `worldgen.random_world`).
      pairs: random feasible start/goal pairs per ROS map without ``start``/``goal`` keys
        (`placement.random_pairs`, at least `min_dist` m apart, default a quarter of the
        map's diagonal; drawn from the seed).
      unknown: what the unknown cells of ROS maps are, ``"occupied"`` (default) or ``"free"``.
      planner: ``"atcm"`` (the paper's system, `atcm_jax.step`), ``"dwa"``,
        ``"MODULE:ATTR"`` or a `planners.Planner` (run by `atcm_jax.sim`).
      planner_params: the planner's parameters (default its own, ``Planner.params``).
    Returns:
      the summary dict (`summarize`: rates over feasible episodes with Wilson 95 %
      intervals, means) plus ``episodes_run``, ``wall_s``, ``compile_s``, ``setup_s``,
      ``groups``, ``episodes_per_s``, ``out``, ``store``, ``devices``, ``batch``, ``steps``,
      ``seed``, ``engine``, ``worlds``. Raises ValueError naming a bad argument.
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

    from .mapio import check_unknown
    check_unknown(unknown)
    t_setup = time.perf_counter()
    sources, sid, skw = _sources(worlds, params, world_kwargs, family, pairs, seed, unknown,
                                 min_dist)
    setup_s = time.perf_counter() - t_setup
    devs = _devices(devices)
    B = -(-batch // len(devs)) * len(devs)
    pl, pp, plan_id = _resolve_planner(planner, planner_params)
    run_params = params.to_dict()
    if pl is not None:          # ATCM runs keep the identity their stores always had
        run_params.update(planner=plan_id["name"], planner_params=plan_id["params"])
    run = dict(params=run_params, world_source=sid,
               world_kwargs=json.loads(json.dumps(skw)), seed=seed,
               num_steps=num_steps, version=__version__, n_episodes=n_episodes, batch=B,
               process_index=pi, process_count=pc)
    if family is not None:
        run["family"] = family
    path = None if out is None else store_path_for(out, pi, pc)
    store = Store.create(":memory:", run) if path is None else Store.open_run(path, run, resume)
    try:
        done = store.done_indices()
        share = [i for b in range(pi, -(-n_episodes // batch), pc)
                 for i in range(b * batch, min((b + 1) * batch, n_episodes)) if i not in done]
        cb = progress
        n_done = 0
        compile_s = 0.0
        t0 = time.perf_counter()

        def emit(records):
            nonlocal n_done
            store.write(records)
            n_done += len(records)
            if cb:
                cb(n_done, len(share), time.perf_counter() - t0)

        share_arr = np.asarray(share, np.int64)
        for source in sources:
            mine = share_arr if source.members is None else share_arr[
                np.isin(share_arr % source.n, source.members)]
            if not len(mine):
                continue
            eng = _engine_for(source, source.params, B, devs, chunk, pl, pp)
            compile_before = eng.compile_s
            if engine == "stream":
                eng.run_stream(source.params, seed, mine.tolist(), num_steps, emit)
            else:
                eng.run_batch(source.params, seed, mine.tolist(), num_steps, emit)
            compile_s += eng.compile_s - compile_before
        wall = time.perf_counter() - t0
        summary = summarize(store, n_episodes)
        summary.update(
            episodes_run=n_done, wall_s=round(wall, 3), compile_s=round(compile_s, 3),
            setup_s=round(setup_s, 3), groups=len(sources),
            episodes_per_s=(round(n_done / wall, 3) if n_done and wall > 0 else None),
            out=None if out is None else str(out), store=None if path is None else str(path),
            devices=len(devs), batch=B, steps=num_steps, seed=seed, engine=engine,
            process_index=pi, process_count=pc, worlds=sid, planner=plan_id["name"])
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
