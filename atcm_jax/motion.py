"""Robot motion and contact (SPEC §1): unicycle limited by v_max and omega_max, and a
collision test that cannot miss a contact between two steps.

Discrete unicycle: within one control period the robot first turns by ``omega*dt`` and then
drives straight by ``v*dt``. Its centre therefore sweeps an exact straight segment each step,
and every obstacle moves on a straight segment too, so "did the robot disc touch anything during
the step" has a closed form: the distance between the swept segment (in the obstacle's frame,
where the relative motion is linear) and the obstacle's closed shape is at most R.
"""
from __future__ import annotations

import jax.numpy as jnp

from .geometry import wrap_angle
from .world import BOX

__all__ = ["unicycle", "steer", "segment_box_distance", "segment_point_distance",
           "cell_patch", "static_distance", "dynamic_distance", "collision_patch_ok",
           "contact_reach_m", "hold_spawns"]

#: cells on each side of the robot's cell that the static contact test examines at the paper's
#: 0.5 m grid (the default of `static_distance`); a run uses ``params.patch_cells``, derived
#: from ``params.contact_reach`` and the map's resolution, so that the test is exact while
#: R + v_max*dt <= (patch - 0.5) * r at any resolution (checked by `collision_patch_ok`).
PATCH = 2


def steer(pose, heading_target, speed_target, params):
    """Commands (v, omega) that turn toward `heading_target` within omega_max and drive at
    `speed_target` (<= v_max), slowed by the cosine of the heading error so that the robot does
    not drive away from where it means to go."""
    err = wrap_angle(heading_target - pose[..., 2])
    omega = jnp.clip(err / params.dt, -params.omega_max, params.omega_max)
    after = wrap_angle(err - omega * params.dt)
    v = jnp.clip(speed_target, 0.0, params.v_max) * jnp.maximum(jnp.cos(after), 0.0)
    return v, omega


def steer_reversible(pose, heading_target, speed_target, params):
    """`steer`, or backward where `heading_target` lies behind (heading error above 90 deg):
    the rear turns toward it within omega_max and the robot backs at `speed_target` times the
    cosine of the rear's remaining error (v < 0). The evasion's controller with
    ``Params.evade_reverse``: a mover from the side or behind is left by backing off at once
    instead of turning in place first."""
    err = wrap_angle(heading_target - pose[..., 2])
    back = jnp.abs(err) > 0.5 * jnp.pi
    v_f, om_f = steer(pose, heading_target, speed_target, params)
    rear = jnp.concatenate([pose[..., :2], wrap_angle(pose[..., 2:3] + jnp.pi)], -1)
    v_b, om_b = steer(rear, heading_target, speed_target, params)
    return jnp.where(back, -v_b, v_f), jnp.where(back, om_b, om_f)


def unicycle(pose, v, omega, dt):
    """Turn by omega*dt, then drive v*dt along the new heading. pose ``[..., 3]``."""
    th = wrap_angle(pose[..., 2] + omega * dt)
    return jnp.stack([pose[..., 0] + v * dt * jnp.cos(th), pose[..., 1] + v * dt * jnp.sin(th),
                      th], -1)


def segment_point_distance(a, b, p):
    """Distance from point(s) p to the segment a-b; a, b ``[..., 2]``, p ``[..., 2]``."""
    ab = b - a
    L2 = jnp.sum(ab * ab, -1)
    s = jnp.clip(jnp.sum((p - a) * ab, -1) / jnp.where(L2 > 0, L2, 1.0), 0.0, 1.0)
    d = a + s[..., None] * ab - p
    return _norm(d)


def _norm(d):
    """|d| over the last axis, with a finite gradient (0) at d = 0 (a plain sqrt's is NaN
    there, e.g. for the robot's own free cell in `static_distance`); the value is unchanged."""
    n2 = jnp.sum(d * d, -1)
    pos = n2 > 0
    return jnp.where(pos, jnp.sqrt(jnp.where(pos, n2, 1.0)), 0.0)


def _point_box_distance(p, lo, hi):
    d = jnp.maximum(jnp.maximum(lo - p, p - hi), 0.0)
    return _norm(d)


def segment_box_distance(a, b, lo, hi):
    """Distance between the segment a-b and the closed axis-aligned box [lo, hi] (0 if they
    meet). All ``[..., 2]``. Exact: the minimum is at an endpoint of the segment, or at a box
    corner's projection onto the segment, unless the segment crosses the box."""
    # crossing test: slab clip of the segment against the box
    d = b - a
    safe = jnp.where(d == 0, 1.0, d)
    t1 = (lo - a) / safe
    t2 = (hi - a) / safe
    inside = (a >= lo) & (a <= hi)
    tlo = jnp.where(d == 0, jnp.where(inside, -jnp.inf, jnp.inf), jnp.minimum(t1, t2))
    thi = jnp.where(d == 0, jnp.where(inside, jnp.inf, -jnp.inf), jnp.maximum(t1, t2))
    enter = jnp.maximum(jnp.max(tlo, -1), 0.0)
    leave = jnp.minimum(jnp.min(thi, -1), 1.0)
    meets = enter <= leave
    corners = [jnp.stack([lo[..., 0], lo[..., 1]], -1), jnp.stack([lo[..., 0], hi[..., 1]], -1),
               jnp.stack([hi[..., 0], lo[..., 1]], -1), jnp.stack([hi[..., 0], hi[..., 1]], -1)]
    dist = jnp.minimum(_point_box_distance(a, lo, hi), _point_box_distance(b, lo, hi))
    for c in corners:
        dist = jnp.minimum(dist, segment_point_distance(a, b, c))
    return jnp.where(meets, 0.0, dist)


def contact_reach_m(params, resolution) -> float:
    """How far (m) from the robot's start the contact test sees at `resolution`:
    ``(patch_cells - 1/2) r``, at least ``params.contact_reach``."""
    p = params.for_resolution(resolution)
    return (p.patch_cells - 0.5) * float(resolution)


def collision_patch_ok(params, resolution) -> bool:
    """Whether the static contact test's patch covers a whole step (concrete values only):
    ``R + v_max dt <= (patch_cells - 1/2) r`` at `resolution`."""
    return float(params.robot_radius) + float(params.v_max) * float(params.dt) \
        <= contact_reach_m(params, resolution) + 1e-9


def cell_patch(occupancy, origin, r, p, patch: int):
    """The (2 patch + 1)^2 cells round the cell of point `p` (``[2]``; cell centres at
    ``origin + i r``): ``(occupied bool [P, P], centres [P, P, 2])``, the outside of the map
    occupied."""
    h, w = occupancy.shape
    ia = jnp.floor((p - origin) / r + 0.5).astype(jnp.int32)
    offs = jnp.arange(-patch, patch + 1)
    ix = ia[0] + offs[None, :]                          # [1, P]
    iy = ia[1] + offs[:, None]                          # [P, 1]
    inside = (ix >= 0) & (ix < w) & (iy >= 0) & (iy < h)
    occ = jnp.where(inside, occupancy[jnp.clip(iy, 0, h - 1), jnp.clip(ix, 0, w - 1)], True)
    centre = origin + jnp.stack(jnp.broadcast_arrays(ix, iy), -1).astype(jnp.float32) * r
    return occ, centre


def static_distance(occupancy, origin, resolution, a, b, patch: int = PATCH):
    """Smallest distance from the segment a-b (world, ``[2]``) to an occupied cell or to the
    outside of the map, over the (2 patch + 1)^2 cells around a's cell (exact for segments
    within ``(patch - 0.5) r`` of a with R, see `collision_patch_ok`); capped at
    (patch - 0.5) * r. `patch` is static: ``params.patch_cells`` for a run."""
    r = resolution
    occ, centre = cell_patch(occupancy, origin, r, a, patch)
    lo, hi = centre - r / 2, centre + r / 2
    d = segment_box_distance(a, b, lo, hi)              # [P, P]
    cap = (patch - 0.5) * r
    return jnp.minimum(jnp.min(jnp.where(occ, d, jnp.inf)), cap)


def dynamic_distance(world, a, b, t0, t1):
    """Smallest distance between the robot centre moving a->b during [t0, t1] and each dynamic
    obstacle's boundary (negative inside a disc; 0 inside a box), over the obstacles present
    at t0 or t1: ``[D]`` (+inf for absent ones). Relative motion is linear, so this is exact."""
    c0 = world.dyn_centers(t0)
    c1 = world.dyn_centers(t1)
    ra = a[None, :] - c0                                # robot relative to the obstacle
    rb = b[None, :] - c1
    zero = jnp.zeros_like(ra)
    d_disc = segment_point_distance(ra, rb, zero) - world.dyn_size[:, 0]
    d_box = segment_box_distance(ra, rb, -world.dyn_size, world.dyn_size)
    d = jnp.where(world.dyn_kind == BOX, d_box, d_disc)
    present = world.dyn_present(t0) | world.dyn_present(t1)
    return jnp.where(present, d, jnp.inf)


def hold_spawns(world, wait, pose, t, params):
    """The appearance waits after this step's check (``Params.spawn_hold``; world dynamics,
    not perception): a dynamic obstacle that would appear during the step from `t` (its
    delayed ``t_on`` in ``(t, t + dt]``) while the robot at `pose` is within ``R + extent +
    spawn_hold`` of its spawn point ``dyn_pos`` waits one more step. Nothing that already
    exists moves, and nothing appears inside or beside the robot: the random worlds check
    their spawns against the robot's nominal schedule only, which a delayed robot does not
    keep. Returns `wait` ``[D]`` (s) after the check."""
    f32 = jnp.float32
    t_on = world.dyn_t_on + wait
    dt = jnp.asarray(params.dt, f32)
    due = world.dyn_mask & (t_on > t) & (t_on <= t + dt)
    d = jnp.sqrt(jnp.sum((world.dyn_pos - pose[None, :2]) ** 2, -1))
    gap = jnp.asarray(params.spawn_hold, f32)
    near = d < params.robot_radius + world.dyn_extent() + gap
    return jnp.where(due & near & (gap >= 0), wait + dt, wait).astype(f32)
