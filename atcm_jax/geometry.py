"""Frames and the two conversions every stage uses (SPEC §0, §2)."""
from __future__ import annotations

import jax.numpy as jnp

__all__ = ["beam_angles", "beam_to_world", "world_to_cell", "cell_center", "wrap_angle"]


def beam_angles(params) -> jnp.ndarray:
    """alpha_i = fov_start + i * step, relative to the heading (rad): ``[n_beams]``."""
    i = jnp.arange(params.n_beams, dtype=jnp.float32)
    return jnp.deg2rad(params.fov_start_deg + params.beam_step_deg * i).astype(jnp.float32)


def beam_to_world(pose, rho, alpha):
    """Eq. 1: ``x_o = x_R + rho cos(theta_R + alpha)``, ``y_o = y_R + rho sin(theta_R + alpha)``.

    pose: ``[..., 3]``; rho, alpha broadcast against ``pose[..., 0]``. Returns ``[..., 2]``.
    """
    pose = jnp.asarray(pose)
    ang = pose[..., 2] + alpha
    return jnp.stack([pose[..., 0] + rho * jnp.cos(ang), pose[..., 1] + rho * jnp.sin(ang)], -1)


def world_to_cell(xy, origin, resolution):
    """Eq. 2: ``ix = floor(x / r + 1/2)``, ``iy = floor(y / r + 1/2)`` (x, y relative to the
    centre of cell (0, 0), i.e. the map origin). ``xy: [..., 2]`` -> int32 ``[..., 2]`` as
    ``(ix, iy)``; indices may fall outside the map (outside counts as occupied)."""
    rel = (jnp.asarray(xy) - jnp.asarray(origin)) / resolution
    return jnp.floor(rel + 0.5).astype(jnp.int32)


def cell_center(ixy, origin, resolution):
    """Inverse of Eq. 2 for cell centres: ``[..., 2]`` int -> world ``[..., 2]``."""
    return jnp.asarray(origin) + jnp.asarray(ixy, jnp.float32) * resolution


def wrap_angle(a):
    """Angle wrapped to (-pi, pi]."""
    return jnp.pi - jnp.mod(jnp.pi - a, 2 * jnp.pi)
