"""Frames and the two conversions every stage uses (SPEC §0, §2)."""
from __future__ import annotations

import jax
import jax.numpy as jnp

__all__ = ["beam_angles", "beam_to_world", "world_to_cell", "cell_center", "wrap_angle",
           "beam_directions", "table_dot", "materialise", "DIR_EPS"]

#: direction components smaller than this are taken as exactly 0, so that beams meant to run
#: along a grid axis do (cos(pi/2) is 6e-17, or -4e-8 in float32); the reference does the same.
DIR_EPS = 1e-6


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


def table_dot(vec, table):
    """``vec @ table`` at full float32 precision: ``[n] x [n, M] -> [M]``.

    How per-robot values meet tables that depend on the parameters only: XLA's CPU fusion
    would otherwise copy a table's sin / cos / asin into every robot's element of the
    batched consumer (several times slower); a dot operand is computed once.
    """
    return jnp.dot(vec, table, precision=jax.lax.Precision.HIGHEST)


def beam_directions(pose, params):
    """Unit directions of the beams in the world: ``(c [N], s [N])``.

    The angle sum is a rotation of the constant ``(cos alpha_i, sin alpha_i)`` by the
    heading (two trig calls per pose instead of 2N, through `table_dot`); components under
    `DIR_EPS` are snapped to 0 as the scanner does, so that axis-aligned beams stay on axis.
    """
    n = params.n_beams
    alpha = beam_angles(params)
    ca, sa = jnp.cos(alpha), jnp.sin(alpha)
    table = jnp.stack([jnp.concatenate([ca, sa]), jnp.concatenate([-sa, ca])])   # [2, 2N]
    cs = table_dot(jnp.stack([jnp.cos(pose[2]), jnp.sin(pose[2])]), table)
    c, s = cs[:n], cs[n:]
    c = jnp.where(jnp.abs(c) < DIR_EPS, 0.0, c)
    s = jnp.where(jnp.abs(s) < DIR_EPS, 0.0, s)
    return c, s


@jax.custom_batching.custom_vmap
def _materialise_one(x):
    flat = x.reshape(-1)
    return jnp.zeros_like(flat).at[jnp.arange(flat.shape[0])].set(
        flat, indices_are_sorted=True, unique_indices=True).reshape(x.shape)


@_materialise_one.def_vmap
def _materialise_batched(axis_size, in_batched, x):
    # one window per batch element (the batch axis leading): a flat scatter of the batched
    # array would be laid out batch-minor, and its producer computed so, without vector loads
    if not in_batched[0]:
        return _materialise_one(x), False
    return jnp.zeros_like(x).at[jnp.arange(x.shape[0])].set(
        x, indices_are_sorted=True, unique_indices=True), True


@jax.custom_jvp
def _materialise_diff(x):
    return _materialise_one(x)


@_materialise_diff.defjvp
def _materialise_jvp(primals, tangents):
    # the identity: its tangent passes through (custom_vmap alone is not differentiable)
    return _materialise_diff(primals[0]), tangents[0]


def materialise(*xs):
    """Each of `xs` computed once, into a buffer of its own, by writing it into one (a
    scatter, which XLA:CPU fuses into nothing that reads it). Otherwise XLA fuses an
    elementwise producer (a transpose, a reduction) into each of its consumers and recomputes
    it there for every element read; an optimization_barrier does not stop that (the
    compiled program keeps none). Returns a tuple, one array per argument."""
    return tuple(_materialise_diff(x) for x in xs)
