"""Random worlds and batched perception runs shared by the perception tests.

Worlds: a 20 x 20 grid with random occupied cells and random rectangles, a robot in a free
cell, and up to four random moving discs / boxes within its window. Each case is scanned twice,
T seconds apart, the robot moving a little in between; half the cases drop 5 % of the beams.
"""
from __future__ import annotations

import functools

import jax
import jax.numpy as jnp
import numpy as np

from atcm_jax import Params, World, scan
from atcm_jax.classification import classify
from atcm_jax.clustering import cluster_scan
from atcm_jax.perception_quality import perception_quality


def random_world(rng, n_dynamic_max=4, density=None):
    H = W = 20
    occ = rng.random((H, W)) < (rng.uniform(0.0, 0.08) if density is None else density)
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
    occ[iy, ix] = False
    return World.from_grid(occ, resolution=0.5, start=(x, y, th), goal=(x, y), dynamic=dyn,
                           max_dynamic=4)


def random_cases(seed, n, params):
    """n random worlds (stacked), and for each: poses at t0 and t0 + T, dropout keys."""
    rng = np.random.default_rng(seed)
    worlds = [random_world(rng) for _ in range(n)]
    pose0 = np.stack([np.asarray(w.start) for w in worlds]).astype(np.float32)
    step = rng.uniform(0.0, 0.4, n)                      # robot displacement over T
    turn = rng.uniform(-0.4, 0.4, n)
    pose1 = pose0.copy()
    pose1[:, 0] += step * np.cos(pose0[:, 2])
    pose1[:, 1] += step * np.sin(pose0[:, 2])
    pose1[:, 2] += turn
    t0 = rng.uniform(0.0, 1.0, n).astype(np.float32)
    drop = (rng.random(n) < 0.5).astype(np.float32) * 0.05
    return World.stack(worlds), jnp.asarray(pose0), jnp.asarray(pose1), jnp.asarray(t0), \
        jnp.asarray(drop), worlds


@functools.lru_cache(maxsize=None)
def pipeline(params: Params):
    """jit(vmap) of: two scans T apart -> cluster both -> classify -> quality."""
    def one(world, pose0, pose1, t0, drop, key):
        p = params.replace(dropout=drop)
        k0, k1 = jax.random.split(key)
        s0 = scan(world, pose0, t0, p, k0)
        s1 = scan(world, pose1, t0 + params.T, p, k1)
        c0 = cluster_scan(s0.ranges, pose0, world.origin, world.resolution, params)
        c1 = cluster_scan(s1.ranges, pose1, world.origin, world.resolution, params)
        per = classify(c1, c0, True, params)
        q = perception_quality(c1, per, s1.hit, world, t0 + params.T)
        return s0, s1, c0, c1, per, q

    return jax.jit(jax.vmap(one))


def run_cases(seed, n, params):
    worlds, pose0, pose1, t0, drop, wlist = random_cases(seed, n, params)
    keys = jax.random.split(jax.random.PRNGKey(seed), n)
    out = pipeline(params)(worlds, pose0, pose1, t0, drop, keys)
    return jax.tree_util.tree_map(np.asarray, out), wlist, np.asarray(t0)


def take(tree, i):
    return jax.tree_util.tree_map(lambda x: x[i], tree)


def as_ref(clusters):
    """A JAX `Clusters` (unbatched, NumPy leaves) as the reference's dict."""
    return {k: np.asarray(v) for k, v in clusters.items()}
