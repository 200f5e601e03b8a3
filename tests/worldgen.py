"""Random worlds and poses for tests (NumPy, seeded). Kept deliberately simple."""
from __future__ import annotations

import numpy as np

from atcm_jax import World


def random_occupancy(rng, shape=(20, 20), density=0.15):
    occ = rng.random(shape) < density
    # a few rectangles for long straight walls
    for _ in range(rng.integers(0, 4)):
        h, w = shape
        x0, y0 = rng.integers(0, w - 1), rng.integers(0, h - 1)
        occ[y0:y0 + rng.integers(1, 5), x0:x0 + rng.integers(1, 5)] = True
    return occ


def free_cells(occ):
    iy, ix = np.nonzero(~occ)
    return np.stack([ix, iy], 1)


def random_dynamic(rng, occ, r, n, overlap_static=False):
    h, w = occ.shape
    out = []
    for _ in range(n):
        if overlap_static and occ.any():
            iy, ix = np.argwhere(occ)[rng.integers(occ.sum())]
            pos = (ix * r + rng.uniform(-r, r), iy * r + rng.uniform(-r, r))
        else:
            pos = (rng.uniform(0, (w - 1) * r), rng.uniform(0, (h - 1) * r))
        vel = tuple(rng.uniform(-1, 1, 2))
        t_on = float(rng.uniform(0, 1))
        t_off = float(t_on + rng.uniform(0.5, 5)) if rng.random() < 0.3 else float("inf")
        if rng.random() < 0.5:
            out.append(dict(shape="disc", radius=float(rng.uniform(0.1, 0.5)), position=pos,
                            velocity=vel, t_on=t_on, t_off=t_off))
        else:
            out.append(dict(shape="box", size=tuple(rng.uniform(0.2, 1.0, 2)), position=pos,
                            velocity=vel, t_on=t_on, t_off=t_off))
    return out


def random_world(rng, shape=(20, 20), r=0.5, density=0.15, n_dyn=None, max_dynamic=8,
                 overlap_static=False, origin=None):
    occ = random_occupancy(rng, shape, density)
    free = free_cells(occ)
    if len(free) < 2:
        occ[:] = False
        free = free_cells(occ)
    org = (0.0, 0.0) if origin is None else origin
    a, b = free[rng.choice(len(free), 2, replace=False)]
    start = (org[0] + a[0] * r, org[1] + a[1] * r, float(rng.uniform(-np.pi, np.pi)))
    goal = (org[0] + b[0] * r, org[1] + b[1] * r)
    n_dyn = rng.integers(0, max_dynamic + 1) if n_dyn is None else n_dyn
    dyn = random_dynamic(rng, occ, r, n_dyn, overlap_static)
    dyn = [dict(d, position=(d["position"][0] + org[0], d["position"][1] + org[1])) for d in dyn]
    return World.from_grid(occ, resolution=r, origin=org, start=start, goal=goal, dynamic=dyn,
                           max_dynamic=max_dynamic)


def closed_cells_free(occ, u, v):
    """True if every closed cell containing the cell-unit point (u, v) is free and in the map."""
    h, w = occ.shape
    for ix in {int(np.floor(u)), int(np.ceil(u)) - 1}:
        for iy in {int(np.floor(v)), int(np.ceil(v)) - 1}:
            if not (0 <= ix < w and 0 <= iy < h) or occ[iy, ix]:
                return False
    return True


def resample_world(world, r):
    """The same world on a grid of resolution `r` (nearest coarse cell of each fine cell
    centre; same area, start, goal and dynamic obstacles): the paper-scale random worlds at
    the resolutions of real maps (a random world drawn cell by cell at 0.05 m would be dust)."""
    occ = np.asarray(world.occupancy, bool)
    rc = float(world.resolution)
    oc = np.asarray(world.origin, float)
    h, w = occ.shape
    hf, wf = int(round(h * rc / r)), int(round(w * rc / r))
    of = oc - rc / 2 + r / 2
    ix = np.floor((of[0] + np.arange(wf) * r - oc[0]) / rc + 0.5).astype(int).clip(0, w - 1)
    iy = np.floor((of[1] + np.arange(hf) * r - oc[1]) / rc + 0.5).astype(int).clip(0, h - 1)
    fine = occ[iy[:, None], ix[None, :]]
    return World.from_grid(fine, resolution=r, origin=tuple(of),
                           start=tuple(np.asarray(world.start, float)),
                           goal=tuple(np.asarray(world.goal, float)),
                           dynamic=world.dynamic_list(), max_dynamic=world.max_dynamic)
