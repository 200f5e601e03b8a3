"""Reference motion and contact (SPEC §1): loops over every cell and dense sampling of the step.

The JAX side computes the exact segment-to-box distance in closed form on a patch of cells;
here the swept segment is sampled densely and each sample is tested against every occupied cell
of the whole map, so the two agree up to the sampling step.
"""
from __future__ import annotations

import math

import numpy as np


def wrap(a):
    return math.pi - (math.pi - a) % (2 * math.pi)


def steer_ref(pose, heading_target, speed_target, params):
    err = wrap(heading_target - pose[2])
    dt, wmax, vmax = float(params.dt), float(params.omega_max), float(params.v_max)
    omega = min(max(err / dt, -wmax), wmax)
    after = wrap(err - omega * dt)
    v = min(max(speed_target, 0.0), vmax) * max(math.cos(after), 0.0)
    return v, omega


def steer_reversible_ref(pose, heading_target, speed_target, params):
    """steer_ref, or backward (v < 0, the rear steered) where the heading error exceeds 90 deg."""
    if abs(wrap(heading_target - pose[2])) > 0.5 * math.pi:
        v, omega = steer_ref(np.array([pose[0], pose[1], wrap(pose[2] + math.pi)]),
                             heading_target, speed_target, params)
        return -v, omega
    return steer_ref(pose, heading_target, speed_target, params)


def unicycle_ref(pose, v, omega, dt):
    th = wrap(pose[2] + omega * dt)
    return np.array([pose[0] + v * dt * math.cos(th), pose[1] + v * dt * math.sin(th), th])


def point_box_distance_ref(p, lo, hi):
    dx = max(lo[0] - p[0], 0.0, p[0] - hi[0])
    dy = max(lo[1] - p[1], 0.0, p[1] - hi[1])
    return math.hypot(dx, dy)


def static_distance_ref(occupancy, origin, resolution, a, b, samples=2001):
    """Min over dense samples of the segment of the distance to any occupied cell of the map or
    to the outside of the map (the one-cell border ring)."""
    occ = np.pad(np.asarray(occupancy, bool), 1, constant_values=True)
    r = float(resolution)
    ox, oy = float(origin[0]), float(origin[1])
    best = math.inf
    s = np.linspace(0.0, 1.0, samples)
    px, py = a[0] + (b[0] - a[0]) * s, a[1] + (b[1] - a[1]) * s     # the samples, as arrays
    for iy in range(occ.shape[0]):
        for ix in range(occ.shape[1]):
            if not occ[iy, ix]:
                continue
            cx, cy = ox + (ix - 1) * r, oy + (iy - 1) * r
            dx = np.maximum(np.maximum(cx - r / 2 - px, px - cx - r / 2), 0.0)
            dy = np.maximum(np.maximum(cy - r / 2 - py, py - cy - r / 2), 0.0)
            best = min(best, float(np.min(np.hypot(dx, dy))))
    return best


def dynamic_distance_ref(world, a, b, t0, t1, samples=2001):
    """Per obstacle: min over dense time samples of the distance from the robot centre to the
    obstacle's boundary (negative inside a disc, 0 inside a box); +inf when absent."""
    D = int(np.asarray(world.dyn_mask).shape[0])
    out = np.full(D, np.inf)
    for k in range(D):
        if not bool(world.dyn_mask[k]):
            continue
        on, off = float(world.dyn_t_on[k]), float(world.dyn_t_off[k])
        if not ((on <= t0 < off) or (on <= t1 < off)):
            continue
        pos, vel = np.asarray(world.dyn_pos[k], float), np.asarray(world.dyn_vel[k], float)
        size = np.asarray(world.dyn_size[k], float)
        disc = int(world.dyn_kind[k]) == 0      # read once (a device array's element is slow)
        best = math.inf
        for s in np.linspace(0.0, 1.0, samples):
            t = t0 + (t1 - t0) * s
            p = (a[0] + (b[0] - a[0]) * s, a[1] + (b[1] - a[1]) * s)
            c = pos + vel * (t - on)
            if disc:
                d = math.hypot(p[0] - c[0], p[1] - c[1]) - size[0]
            else:
                d = point_box_distance_ref(p, c - size, c + size)
            best = min(best, d)
        out[k] = best
    return out
