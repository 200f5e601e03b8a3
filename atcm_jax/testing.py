"""Hypothesis strategies for property tests over random worlds (yours and ours).

Everything random is drawn by `hypothesis` as *integer seeds* and mapped through jitted JAX
functions (the world generator `atcm_jax.worldgen.random_world`, a free-pose sampler, the
scanner), so that

* the array shapes are fixed per strategy (the grid and the static fields of its `Params`, and
  the batch size ``n``): nothing recompiles from one example to the next;
* an example is reproducible from its seeds alone, and hypothesis shrinks seeds, not arrays;
* a batch of ``n`` worlds costs one call of a vmapped function, so a property can be checked
  over hundreds of worlds in a few seconds.

Strategies (``n=None``: one unbatched item; ``n=64``: a batch with a leading axis of 64):

* `worlds` / `world_batches`: random worlds (`worldgen.random_world` options as keyword
  arguments, e.g. ``density=(0.1, 0.3)``, ``n_dynamic=(0, 0)``).
* `poses`: poses in the free space of a given world; `scenes`: worlds with a free pose and a
  time each (`Scene`).
* `scans`: scans from free poses, with beams dropped (NaN) at random (``dropout``) and optional
  range noise: ``(Scene, Scan)``.
* `params_sets`: `Params` with numeric fields drawn inside valid, sensible ranges (`RANGES`);
  the static fields (shapes) are those of `base`, fixed per strategy.

JAX functions behind them (usable directly, `vmap`-able): `free_pose`, `free_poses`.

Use them with ``settings(deadline=None)`` (the first example compiles) and a moderate
``max_examples``; see docs/testing.md.
"""
from __future__ import annotations

import functools
import math
from typing import NamedTuple

import jax
import jax.numpy as jnp
import numpy as np
from hypothesis import strategies as st

from .motion import dynamic_distance, static_distance
from .params import NUMERIC_FIELDS, Params
from .scan import scan_batch, scan
from .worldgen import check_kwargs, random_world

__all__ = ["SEED_MAX", "seeds", "RANGES", "DEFAULT_VARY", "Scene", "world_generator", "worlds",
           "world_batches", "free_pose", "free_poses", "poses", "scenes", "scans",
           "params_sets"]

SEED_MAX = 2 ** 31 - 1
#: the strategy of every seed drawn here (non-negative int32, as `jax.random.PRNGKey` takes)
seeds = st.integers(0, SEED_MAX)


# ----------------------------------------------------------------------------- worlds ----
def _kw_key(kw) -> tuple:
    return tuple(sorted((k, tuple(v) if isinstance(v, list) else v) for k, v in kw.items()))


@functools.lru_cache(maxsize=None)
def _generator(kw_items: tuple, batched: bool):
    kw = dict(kw_items)

    def one(seed, params):
        return random_world(jax.random.PRNGKey(seed), params, **kw)

    return jax.jit(jax.vmap(one, in_axes=(0, None)) if batched else one)


def world_generator(params=None, batched: bool = True, **kw):
    """The jitted generator behind `worlds` / `world_batches`: ``f(seeds) -> (World, info)``
    with ``seeds`` int32 ``[n]`` (``batched``) or a scalar; world ``i`` is
    ``random_world(PRNGKey(seeds[i]), params, **kw)``. Cached per options, so every strategy
    with the same options (and the same batch size) shares one compiled function."""
    params = Params() if params is None else params
    check_kwargs(params, **kw)
    gen = _generator(_kw_key(kw), batched)
    return lambda s: gen(jnp.asarray(s, jnp.int32), params)


def worlds(params=None, with_info: bool = False, **kw):
    """Strategy: one random world (`worldgen.random_world` with options `kw`), or
    ``(World, info)`` with ``with_info=True``."""
    gen = world_generator(params, batched=False, **kw)
    out = seeds.map(gen)
    return out if with_info else out.map(lambda wi: wi[0])


def world_batches(n: int, params=None, with_info: bool = False, **kw):
    """Strategy: a batch of `n` random worlds (a `World` with a leading axis ``[n]``) from `n`
    seeds, or ``(World, info)``. ``info["feasible"]`` says which worlds have a grid path from
    start to goal (the generator makes most of them feasible)."""
    gen = world_generator(params, batched=True, **kw)
    out = st.lists(seeds, min_size=n, max_size=n).map(lambda s: gen(np.asarray(s, np.int32)))
    return out if with_info else out.map(lambda wi: wi[0])


# ----------------------------------------------------------------------------- poses -----
def free_pose(world, key, params=None, t=0.0, clearance=None, tries: int = 64):
    """A random pose whose robot disc (radius `clearance`, default ``params.robot_radius``)
    overlaps no occupied cell, no cell outside the map and no dynamic obstacle present at time
    `t`: ``(pose [3], ok bool [])``. Positions are uniform over the map, headings uniform in
    [-pi, pi); the first of `tries` candidates that is free wins. If none is (``ok`` False),
    the world's start pose is returned. Pure JAX, unbatched (`free_poses` for batches).

    The static clearance uses the contact test's patch, exact up to ``(patch - 0.5) r``
    (``patch = params.patch_cells``, params bound to the world's resolution): `clearance`
    must stay below that (``contact_reach``)."""
    params = Params() if params is None else params
    R = params.robot_radius if clearance is None else clearance
    h, w = world.occupancy.shape
    r = world.resolution
    k_xy, k_th = jax.random.split(key)
    lo = world.origin - r / 2
    size = jnp.stack([w * r, h * r])
    xy = lo + jax.random.uniform(k_xy, (tries, 2), jnp.float32) * size
    th = jax.random.uniform(k_th, (tries,), jnp.float32, -math.pi, math.pi)
    patch = params.patch_cells
    d_static = jax.vmap(lambda p: static_distance(world.occupancy, world.origin, r, p, p,
                                                  patch))(xy)
    t = jnp.asarray(t, jnp.float32)
    d_dyn = jax.vmap(lambda p: jnp.min(dynamic_distance(world, p, p, t, t)))(xy)
    free = (d_static > R) & (d_dyn > R) & (R < (patch - 0.5) * r)
    i = jnp.argmax(free)
    ok = free[i]
    pose = jnp.where(ok, jnp.concatenate([xy[i], th[i][None]]), world.start)
    return pose.astype(jnp.float32), ok


@functools.lru_cache(maxsize=None)
def _pose_fn(batched: bool, tries: int):
    def one(world, key, params, t, clearance):
        return free_pose(world, key, params, t, clearance, tries)

    return jax.jit(jax.vmap(one, in_axes=(0, 0, None, 0, None)) if batched else one)


def free_poses(worlds, keys, params=None, t=0.0, clearance=None, tries: int = 64):
    """`free_pose` over a batch: worlds ``[n]``, keys ``[n, 2]``, t scalar or ``[n]``;
    returns ``(poses [n, 3], ok [n])``. Jitted (cached)."""
    params = Params() if params is None else params
    n = keys.shape[0]
    t = jnp.broadcast_to(jnp.asarray(t, jnp.float32), (n,))
    R = params.robot_radius if clearance is None else clearance
    return _pose_fn(True, tries)(worlds, keys, params, t, jnp.asarray(R, jnp.float32))


def poses(world, params=None, t=0.0, clearance=None):
    """Strategy: free poses ``[3]`` (numpy) in one given (unbatched) `world` at time `t`
    (see `free_pose`; examples without a free candidate are filtered out)."""
    params = Params() if params is None else params
    R = params.robot_radius if clearance is None else clearance
    fn = _pose_fn(False, 64)

    def make(seed):
        p, ok = fn(world, jax.random.PRNGKey(seed), params, jnp.asarray(t, jnp.float32),
                   jnp.asarray(R, jnp.float32))
        return np.asarray(p), bool(ok)

    return seeds.map(make).filter(lambda pk: pk[1]).map(lambda pk: pk[0])


class Scene(NamedTuple):
    """Worlds with a free pose and a time each (leading axis ``[n]``, or none for n=None).

    world: `World`; pose ``[3]``; t ``[]`` (s); ok: bool, the pose is free (`free_pose`);
    info: the generator's facts (`worldgen.random_world`)."""

    world: object
    pose: object
    t: object
    ok: object
    info: dict


def _draw_times(key, n, t):
    lo, hi = (float(t), float(t)) if not isinstance(t, (tuple, list)) else map(float, t)
    if not (math.isfinite(lo) and math.isfinite(hi) and 0 <= lo <= hi):
        raise ValueError(f"testing: t must be a time >= 0 or a (lo, hi) pair (got {t!r})")
    return jax.random.uniform(key, (n,), jnp.float32, lo, hi)


def scenes(n: int | None = 64, params=None, t=(0.0, 10.0), clearance=None, **kw):
    """Strategy: a `Scene`: `n` random worlds (options `kw` as `world_batches`), each with a
    time uniform in `t` = (lo, hi) seconds (or a fixed time) and a free pose at that time.
    ``n=None``: one unbatched scene."""
    params = Params() if params is None else params
    gen = world_generator(params, batched=True, **kw)
    m = 1 if n is None else n
    _draw_times(jax.random.PRNGKey(0), 1, t)           # validate t now, not per example

    def make(args):
        world_seeds, pose_seed = args
        w, info = gen(np.asarray(world_seeds, np.int32))
        k_t, k_p = jax.random.split(jax.random.PRNGKey(pose_seed))
        times = _draw_times(k_t, m, t)
        pose, ok = free_poses(w, jax.random.split(k_p, m), params, times, clearance)
        sc = Scene(world=w, pose=pose, t=times, ok=ok, info=info)
        if n is None:
            sc = jax.tree_util.tree_map(lambda x: x[0], sc)
        return sc

    return st.tuples(st.lists(seeds, min_size=m, max_size=m), seeds).map(make)


def _value(v, name):
    """A fixed number, a (lo, hi) range (drawn uniformly by hypothesis) or a strategy."""
    if isinstance(v, st.SearchStrategy):
        return v
    if isinstance(v, (tuple, list)):
        lo, hi = float(v[0]), float(v[1])
        return _floats(lo, hi)
    if not isinstance(v, (int, float)) or isinstance(v, bool) or not math.isfinite(v):
        raise ValueError(f"testing: {name} must be a number, a (lo, hi) pair or a strategy")
    return st.just(float(v))


def scans(n: int | None = 64, params=None, dropout=0.2, noise_std=0.0, t=(0.0, 10.0), **kw):
    """Strategy: ``(Scene, Scan)``: `scenes` scanned from their free poses at their times, with
    each beam dropped (NaN) with probability `dropout` and Gaussian range noise `noise_std`
    (each a number, a (lo, hi) range drawn per example, or a strategy; numeric fields, so a new
    value does not recompile). ``Scan.hit`` stays the ground truth of the clean beam."""
    params = Params() if params is None else params
    sc = scenes(n, params, t, **kw)
    d_st, n_st = _value(dropout, "dropout"), _value(noise_std, "noise_std")

    def make(args):
        scene, scan_seed, d, s = args
        p = params.replace(dropout=float(d), noise_std=float(s))
        if n is None:
            out = scan(scene.world, scene.pose, scene.t, p, key=jax.random.PRNGKey(scan_seed))
        else:
            keys = jax.random.split(jax.random.PRNGKey(scan_seed), n)
            out = scan_batch(scene.world, scene.pose, scene.t, p, keys)
        return scene, out

    return st.tuples(sc, seeds, d_st, n_st).map(make)


# ----------------------------------------------------------------------------- params ----
#: valid and sensible ranges (inclusive) of the numeric `Params` fields for `params_sets`.
#: Every value inside passes `Params` validation; ``T`` is drawn as a whole number of control
#: periods inside its range (and at most ``history_len``), ``v_max`` is capped so that the
#: contact test covers a step (``R + v_max dt <= (patch_cells - 1/2) r``), ``beam_step_deg``
#: so that the beams span at most 360 degrees. (The map resolution is a static field: a
#: `base` fixes it.)
RANGES = {
    "fov_start_deg": (-95.0, -85.0),
    "beam_step_deg": (0.45, 0.55),
    "noise_std": (0.0, 0.02),
    "dropout": (0.0, 0.3),
    "lam": (0.8, 3.0),
    "theta0": (0.0, 0.1),
    "min_points": (1, 3),
    "gamma_delta": (0.3, 0.7),
    "gamma_eta": (0.3, 0.7),
    "theta_s1": (0.15, 0.45),
    "theta_s2": (0.55, 0.85),
    "theta_delta": (0.1, 0.5),
    "theta_xi": (0.3, 0.7),
    "T": (0.4, 3.0),
    "robot_radius": (0.1, 0.3),
    "v_max": (0.2, 0.8),
    "omega_max": (0.8, 3.0),
    "dt": (0.1, 0.25),
    "goal_tol": (0.15, 0.4),
    "max_steps": (50, 600),
    "margin": (0.0, 0.2),
    "horizon": (2.0, 8.0),
    "head_on_deg": (10.0, 45.0),
    "kappa_max_factor": (1.0, 3.0),
    "eps1": (0.1, 3.0),
    "eps2": (0.1, 3.0),
    "eps3": (0.1, 3.0),
    "eps4": (0.1, 3.0),
    "arc_check_frac": (0.3, 1.0),
    "tau": (0.02, 1.0),
    "inf_penalty": (100.0, 1.0e4),
}

#: fields `params_sets` draws by default: every numeric field with a range except the episode
#: budget `max_steps`
DEFAULT_VARY = tuple(n for n in NUMERIC_FIELDS
                     if n in RANGES and n not in ("max_steps",))
_INT_FIELDS = ("min_points", "max_steps")


def _floats(lo, hi):
    if not (math.isfinite(lo) and math.isfinite(hi) and lo <= hi):
        raise ValueError(f"testing: bad range ({lo}, {hi})")
    if lo == hi:
        return st.just(float(lo))
    return st.floats(lo, hi, allow_nan=False, allow_infinity=False, allow_subnormal=False)


def params_sets(base=None, vary=None, ranges=None):
    """Strategy: `Params` equal to `base` (default `Params()`) except the numeric fields in
    `vary` (default `DEFAULT_VARY`), each drawn uniformly inside `RANGES` (override some with
    ``ranges={"lam": (1.0, 2.0)}``). Static fields are `base`'s, so every example shares one
    compiled function. Floats stay Python floats and integers Python ints (no dtype change,
    no retrace)."""
    base = Params() if base is None else base
    rng = dict(RANGES)
    rng.update(ranges or {})
    names = DEFAULT_VARY if vary is None else tuple(vary)
    bad = [v for v in names if v not in NUMERIC_FIELDS]
    if bad:
        raise ValueError(f"params_sets: {bad} are not numeric Params fields (static fields "
                         "are fixed by base)")
    unranged = [v for v in names if v not in rng]
    if unranged:
        raise ValueError(f"params_sets: no range for {unranged} (pass ranges={{...}})")
    names = set(names)
    reach = (base.patch_cells - 0.5) * float(base.resolution)

    @st.composite
    def draw(d):
        ch = {}

        def f(name):
            lo, hi = rng[name]
            if name in _INT_FIELDS:
                return d(st.integers(int(lo), int(hi)))
            return d(_floats(float(lo), float(hi)))

        for name in sorted(names - {"T", "v_max", "beam_step_deg"}):
            ch[name] = f(name)
        cur = lambda k: ch.get(k, getattr(base, k))  # noqa: E731
        if "beam_step_deg" in names:
            lo, hi = rng["beam_step_deg"]
            ch["beam_step_deg"] = d(_floats(float(lo),
                                            min(float(hi), 360.0 / (base.n_beams - 1))))
        if "v_max" in names:
            lo, hi = rng["v_max"]
            room = (reach - float(cur("robot_radius"))) / float(cur("dt"))
            ch["v_max"] = d(_floats(min(float(lo), room), min(float(hi), room)))
        if "T" in names or "dt" in names:
            dt = float(cur("dt"))
            if "T" in names:
                lo, hi = rng["T"]
                lags = (max(1, math.ceil(lo / dt - 1e-9)),
                        min(base.history_len, math.floor(hi / dt + 1e-9)))
                lag = d(st.integers(*lags)) if lags[0] <= lags[1] else lags[1]
            else:
                lag = round(float(base.T) / float(base.dt))
            lag = min(max(int(lag), 1), base.history_len)
            ch["T"] = lag * dt
        return base.replace(**ch)

    return draw()
