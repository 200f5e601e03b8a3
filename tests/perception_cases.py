"""Worlds and one compiled perception step shared by the perception tests.

`step_fn` is jitted once per batch size: scan -> cluster -> classify against the ring buffer ->
quality -> push, vmapped over worlds, with `Params` passed as an argument (numeric fields are
traced, so T, lam, dropout ... do not recompile). Every test that needs a scan uses it with
batches of `B` worlds, so the whole perception suite compiles it once.
"""
from __future__ import annotations

import functools

import jax
import jax.numpy as jnp
import numpy as np

from atcm_jax import Params, World, scan
from atcm_jax.classification import classify_from_history, history_init, history_push
from atcm_jax.clustering import cluster_scan
from atcm_jax.perception_quality import perception_quality
from atcm_jax.tracker import track_step, tracks_init

B = 16          # worlds per batch, everywhere
D = 4           # dynamic-obstacle slots of every test world
GRID = (16, 48)  # (H, W) of every test world (one shape: one compilation)


def random_world(rng, shape=GRID, n_dynamic_max=4):
    """Random occupied cells and rectangles, a robot in a free cell, up to four moving discs /
    boxes within its window."""
    H, W = shape
    occ = rng.random((H, W)) < rng.uniform(0.0, 0.08)
    for _ in range(rng.integers(0, 5)):
        x0, y0 = rng.integers(0, W), rng.integers(0, H)
        occ[y0:y0 + rng.integers(1, 5), x0:x0 + rng.integers(1, 5)] = True
    free = np.argwhere(~occ)
    iy, ix = free[rng.integers(len(free))]
    x, y = ix * 0.5 + rng.uniform(-0.2, 0.2), iy * 0.5 + rng.uniform(-0.2, 0.2)
    th = rng.uniform(-np.pi, np.pi)
    dyn = []
    for _ in range(rng.integers(0, n_dynamic_max + 1)):
        d, b = rng.uniform(0.8, 3.5), th + rng.uniform(-1.6, 1.6)
        pos = (x + d * np.cos(b), y + d * np.sin(b))
        sp, hd = rng.uniform(0.0, 1.2), rng.uniform(-np.pi, np.pi)
        vel = (sp * np.cos(hd), sp * np.sin(hd))
        if rng.random() < 0.6:
            dyn.append(dict(shape="disc", radius=rng.uniform(0.15, 0.45), position=pos,
                            velocity=vel))
        else:
            dyn.append(dict(shape="box", size=(rng.uniform(0.2, 0.9), rng.uniform(0.2, 0.9)),
                            position=pos, velocity=vel))
    return World.from_grid(occ, resolution=0.5, start=(x, y, th), goal=(x, y), dynamic=dyn,
                           max_dynamic=D)


def _one(world, pose, t, hist, key, params):
    # `hist`: the ring buffer, or (ring buffer, tracks) with Params.tracker on
    tracks = None
    if isinstance(hist, tuple):
        hist, tracks = hist
    s = scan(world, pose, t, params, key)
    c = cluster_scan(s.ranges, pose, world.origin, world.resolution, params)
    per, _ = classify_from_history(c, hist, params)
    if tracks is not None:
        tracks, per, _ = track_step(tracks, c, per, params)
    q = perception_quality(c, per, s.hit, world, t)
    hist = history_push(hist, c, per, ranges=s.ranges)
    return (hist if tracks is None else (hist, tracks)), (s, c, per, q)


@functools.lru_cache(maxsize=None)
def _compiled(static_key):
    del static_key  # one jitted function per set of static fields (shapes)
    return jax.jit(jax.vmap(_one, in_axes=(0, 0, 0, 0, 0, None)))


def step_fn(params: Params):
    from atcm_jax.params import STATIC_FIELDS
    return _compiled(tuple(getattr(params, n) for n in STATIC_FIELDS))


def empty_history(params, n=B):
    h = history_init(params)
    if params.tracker != "none":
        h = (h, tracks_init(params))
    return jax.tree_util.tree_map(lambda x: jnp.broadcast_to(x, (n,) + x.shape), h)


def to_numpy(tree):
    return jax.tree_util.tree_map(np.asarray, tree)


def take(tree, i):
    return jax.tree_util.tree_map(lambda x: x[i], tree)


def as_ref(clusters):
    """A JAX `Clusters` (unbatched, NumPy leaves) as the reference's dict."""
    return {k: np.asarray(v) for k, v in clusters.items()}


def random_pairs(seed, params, n_batches=3, dropout=0.05):
    """Random worlds, each scanned twice T apart (the robot moving up to 0.4 m and turning up
    to 0.4 rad in between); every other batch drops `dropout` of its beams.

    Returns one dict per batch of B worlds: worlds, poses, t0, and the step outputs
    ``first`` / ``second`` = (Scan, Clusters, Perception, Quality), NumPy.
    """
    p = params.replace(T=params.dt)                 # lag 1: the second step compares to the first
    f = step_fn(p)
    rng = np.random.default_rng(seed)
    out = []
    for bi in range(n_batches):
        wl = [random_world(rng) for _ in range(B)]
        worlds = World.stack(wl)
        pose0 = np.stack([np.asarray(w.start) for w in wl]).astype(np.float32)
        step, turn = rng.uniform(0.0, 0.4, B), rng.uniform(-0.4, 0.4, B)
        pose1 = pose0.copy()
        pose1[:, 0] += step * np.cos(pose0[:, 2])
        pose1[:, 1] += step * np.sin(pose0[:, 2])
        pose1[:, 2] += turn
        t0 = rng.uniform(0.0, 1.0, B).astype(np.float32)
        drop = dropout if bi % 2 == 1 else 0.0       # every other batch drops beams (NaN)
        keys = jax.random.split(jax.random.PRNGKey(1000 * seed + bi), 2 * B)
        hist = empty_history(p)
        res = []
        for k, (pose, t) in enumerate(((pose0, t0), (pose1, t0 + p.T))):
            hist, o = f(worlds, jnp.asarray(pose), jnp.asarray(t), hist, keys[k * B:(k + 1) * B],
                        p.replace(dropout=drop))
            res.append(to_numpy(o))
        out.append(dict(worlds=wl, pose0=pose0, pose1=pose1, t0=t0, first=res[0], second=res[1],
                        params=p))
    return out


def perceive_run(worlds, pose0, vel, n_steps, params):
    """Robots moving at constant velocity ``vel [B, 3]`` from ``pose0 [B, 3]``, one scan per
    control step; returns the per-step (Scan, Clusters, Perception, Quality) stacked on a
    leading step axis (NumPy)."""
    f = step_fn(params)
    hist = empty_history(params, pose0.shape[0])
    keys = jax.random.split(jax.random.PRNGKey(0), pose0.shape[0])
    outs = []
    for k in range(n_steps):
        t = k * params.dt
        pose = jnp.asarray(pose0 + vel * t, jnp.float32)
        hist, o = f(worlds, pose, jnp.full((pose0.shape[0],), t, jnp.float32), hist, keys,
                    params)
        outs.append(o)
    return jax.tree_util.tree_map(lambda *xs: np.stack([np.asarray(x) for x in xs]), *outs)
