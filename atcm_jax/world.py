"""`World`: the true environment of one episode (SPEC §0, §1), and the validation of it.

The robot never reads a `World` to plan (SPEC §1): the simulator uses it to scan, to detect
collisions and to score. A batch of worlds is the same pytree with a leading axis on every leaf
(`World.stack`), so `jax.vmap` runs episodes in lockstep. File formats are `atcm_jax.mapio`'s;
`World.load` / `World.save` hand off to it.
"""
from __future__ import annotations

import json
import math
from pathlib import Path
from typing import Sequence

import chex
import jax
import jax.numpy as jnp
import numpy as np

from . import mapio

__all__ = ["World", "DISC", "BOX"]

DISC, BOX = 0, 1
_SHAPES = {"disc": DISC, "box": BOX}


@chex.dataclass(frozen=True)
class World:
    """One world; every leaf may carry leading batch axes ``[...]``.

    occupancy: bool ``[..., H, W]``, ``occupancy[iy, ix]``; outside the map counts as occupied.
    origin:    float ``[..., 2]``, world position of the centre of cell (0, 0).
    resolution: float ``[...]``, r (m per cell).
    start:     float ``[..., 3]``, start pose (x, y, theta).
    goal:      float ``[..., 2]``.
    dyn_mask:  bool ``[..., D]``, which of the D dynamic-obstacle slots are used.
    dyn_kind:  int32 ``[..., D]``, `DISC` (0) or `BOX` (1).
    dyn_size:  float ``[..., D, 2]``, disc: (radius, radius); box: half-extents (hx, hy).
    dyn_pos:   float ``[..., D, 2]``, centre at time ``t_on``.
    dyn_vel:   float ``[..., D, 2]``, constant velocity (m/s).
    dyn_t_on, dyn_t_off: float ``[..., D]``, the obstacle exists for ``t_on <= t < t_off``.
    """

    occupancy: chex.Array
    origin: chex.Array
    resolution: chex.Array
    start: chex.Array
    goal: chex.Array
    dyn_mask: chex.Array
    dyn_kind: chex.Array
    dyn_size: chex.Array
    dyn_pos: chex.Array
    dyn_vel: chex.Array
    dyn_t_on: chex.Array
    dyn_t_off: chex.Array

    # ------------------------------------------------------------------ dynamics ---------
    def dyn_centers(self, t):
        """Centres of the dynamic obstacles at time t: ``[..., D, 2]``."""
        t = jnp.asarray(t, jnp.float32)
        dt = t[..., None, None] - self.dyn_t_on[..., None]
        return self.dyn_pos + self.dyn_vel * dt

    def dyn_present(self, t):
        """Which obstacles exist at time t: bool ``[..., D]``."""
        t = jnp.asarray(t, jnp.float32)[..., None]
        return self.dyn_mask & (self.dyn_t_on <= t) & (t < self.dyn_t_off)

    def dyn_extent(self):
        """Each obstacle's reach from its centre: disc radius, box half-diagonal ``[..., D]``."""
        box = jnp.sqrt(jnp.sum(self.dyn_size ** 2, -1))
        return jnp.where(self.dyn_kind == BOX, box, self.dyn_size[..., 0])

    def delayed(self, wait):
        """The world with obstacle k's whole timeline (``t_on``, ``t_off``) later by
        ``wait[..., k]`` s: what the episode met where the simulator held appearances back
        (`step.State.dyn_wait`, ``Params.spawn_hold``)."""
        wait = jnp.asarray(wait, jnp.float32)
        return self.replace(dyn_t_on=self.dyn_t_on + wait, dyn_t_off=self.dyn_t_off + wait)

    @property
    def shape(self) -> tuple[int, int]:
        return tuple(self.occupancy.shape[-2:])

    @property
    def max_dynamic(self) -> int:
        return int(self.dyn_mask.shape[-1])

    # ------------------------------------------------------------------ construction -----
    @classmethod
    def from_grid(cls, occupancy, resolution: float = 0.5, origin=(0.0, 0.0), start=(0.0, 0.0, 0.0),
                  goal=(0.0, 0.0), dynamic: Sequence[dict] | None = None,
                  max_dynamic: int = 8) -> "World":
        """Build and validate a world. `occupancy` is ``[H, W]`` bool (or 0/1), row = y.

        `dynamic`: dicts ``{"shape": "disc", "radius": r, "position": (x, y),
        "velocity": (vx, vy), "t_on": 0.0, "t_off": inf}`` or ``{"shape": "box",
        "size": (w, h), ...}``; position is the centre at ``t_on``.
        Raises ValueError naming the field on bad input.
        """
        occ = np.asarray(occupancy)
        if occ.ndim != 2:
            raise ValueError(f"World.occupancy: must be a 2-D [H, W] array (got shape {occ.shape})")
        if occ.shape[0] < 1 or occ.shape[1] < 1:
            raise ValueError(f"World.occupancy: empty grid (shape {occ.shape})")
        if occ.dtype != np.bool_:
            if not (np.issubdtype(occ.dtype, np.number)):
                raise ValueError(f"World.occupancy: must be bool or 0/1 numbers (dtype {occ.dtype})")
            if not np.all(np.isfinite(occ)):
                raise ValueError("World.occupancy: contains NaN or infinite values")
            if not np.all((occ == 0) | (occ == 1)):
                raise ValueError("World.occupancy: numeric grids must hold only 0 and 1")
            occ = occ.astype(bool)
        r = _finite_scalar(resolution, "World.resolution")
        if r <= 0:
            raise ValueError(f"World.resolution: must be > 0 (got {r})")
        org = _finite_vec(origin, 2, "World.origin")
        st = _finite_vec(start, 3, "World.start")
        gl = _finite_vec(goal, 2, "World.goal")
        for name, xy in (("start", st[:2]), ("goal", gl)):
            ix, iy = np.floor((xy - org) / r + 0.5).astype(int)
            if not (0 <= ix < occ.shape[1] and 0 <= iy < occ.shape[0]):
                raise ValueError(f"World.{name}: ({xy[0]:g}, {xy[1]:g}) is outside the map")
            if occ[iy, ix]:
                raise ValueError(f"World.{name}: ({xy[0]:g}, {xy[1]:g}) is inside an obstacle "
                                 f"(cell ix={ix}, iy={iy})")
        if isinstance(max_dynamic, bool) or not isinstance(max_dynamic, (int, np.integer)) \
                or max_dynamic < 1:
            raise ValueError(f"World.max_dynamic: must be an integer >= 1 (got {max_dynamic!r})")
        dyn = _dyn_arrays(dynamic or [], max_dynamic)
        return cls(occupancy=jnp.asarray(occ), origin=jnp.asarray(org, jnp.float32),
                   resolution=jnp.asarray(r, jnp.float32), start=jnp.asarray(st, jnp.float32),
                   goal=jnp.asarray(gl, jnp.float32),
                   **{k: jnp.asarray(v) for k, v in dyn.items()})

    def dynamic_list(self) -> list[dict]:
        """The used dynamic obstacles as `from_grid` dicts (unbatched worlds)."""
        return _dynamic_list({k: np.asarray(getattr(self, k)) for k in _DYN_FIELDS},
                             range(self.max_dynamic))

    @staticmethod
    def stack(worlds: Sequence["World"]) -> "World":
        """Stack same-shaped worlds along a new leading batch axis."""
        return jax.tree_util.tree_map(lambda *xs: jnp.stack(xs), *worlds)

    @staticmethod
    def share_grid(worlds: "World", occupancy) -> "World":
        """A batch of episodes on ONE map: `worlds` (leading ``[B]``) with the single grid
        `occupancy` ``[H, W]`` in place of a per-episode copy. The rollouts take it as it is
        (`batch_axes`): every episode reads the same grid, so a batch costs one grid's
        memory, not B."""
        return worlds.replace(occupancy=jnp.asarray(occupancy, bool))

    @staticmethod
    def batch_axes(worlds: "World") -> "World":
        """``vmap`` in_axes of a world batch: 0 for every field, None for a shared grid (an
        ``occupancy`` of rank 2, `share_grid`)."""
        axes = jax.tree_util.tree_map(lambda _: 0, worlds)
        if np.ndim(worlds.occupancy) == 2:
            axes = axes.replace(occupancy=None)
        return axes

    # ------------------------------------------------------------------ files ------------
    @classmethod
    def load(cls, path, start=None, goal=None, max_dynamic: int = 8,
             unknown: str = "occupied") -> "World":
        """Read a ROS map_server map (``.yaml`` + ``.pgm``/``.png``) or an ``.npz`` from `save`.

        A map YAML may carry ``start: [x, y, theta]`` and ``goal: [x, y]`` (and, an atcm-jax
        extension, ``dynamic:`` as a list of `from_grid` dicts); `start`/`goal` override them.
        All three map_server modes (trinary, scale, raw) and ``negate`` are read as map_server
        reads them; cells not known to be free (unknown, or between the thresholds) are
        obstacles with ``unknown="occupied"`` (default) and free space with ``"free"``
        (`mapio.read_ros_map`). The file formats are `atcm_jax.mapio`'s; the validation is
        `from_grid`'s. Raises ValueError starting with ``map file PATH``.
        """
        where = f"map file {path}"
        fmt, data = mapio.read_world_file(path, unknown=unknown)
        if fmt == "npz":
            # shapes, dtypes and values first: a wrong shape used to escape as a TypeError,
            # and an obstacle kind other than disc/box was silently taken as a box
            d = check_arrays(data, where, places=tuple(
                k for k, v in (("start", start), ("goal", goal)) if v is None))
            kw = dict(occupancy=d["occupancy"], resolution=float(d["resolution"]),
                      origin=d["origin"], start=d["start"] if start is None else start,
                      goal=d["goal"] if goal is None else goal,
                      dynamic=_dynamic_list(d, range(d["dyn_mask"].shape[0])),
                      max_dynamic=int(d["dyn_mask"].shape[0]))
        else:
            occ, res, origin, meta = data
            st = start if start is not None else meta.get("start")
            gl = goal if goal is not None else meta.get("goal")
            if st is None or gl is None:
                missing = "start" if st is None else "goal"
                raise ValueError(f"{where}: no {missing} (add '{missing}:' to the YAML or "
                                 f"pass --{missing})")
            dyn = meta.get("dynamic")
            if dyn is not None and not isinstance(dyn, list):
                raise ValueError(f"{where}: 'dynamic' must be a list of obstacles")
            kw = dict(occupancy=occ, resolution=res, origin=origin, start=st, goal=gl,
                      dynamic=dyn, max_dynamic=max_dynamic)
        try:
            return cls.from_grid(**kw)
        except ValueError as e:
            raise ValueError(f"{where}: {e}") from None

    def save(self, path) -> None:
        """Write ``.npz`` (everything) or ``.yaml`` + ``.pgm`` (ROS map_server, trinary, with
        start, goal and dynamic obstacles as extra keys). Written atomically."""
        if self.occupancy.ndim != 2:
            raise ValueError("World.save: a single (unbatched) world is required")
        suffix = Path(path).suffix.lower()
        if suffix == ".npz":
            mapio.write_npz(path, {k: np.asarray(getattr(self, k)) for k in mapio.NPZ_KEYS})
        elif suffix in (".yaml", ".yml"):
            r = float(self.resolution)
            dyn = json.loads(json.dumps(self.dynamic_list()).replace("Infinity", '".inf"'))
            for d in dyn:                       # YAML has no infinity: an open end is left out
                if d.get("t_off") == ".inf":
                    del d["t_off"]
            mapio.write_ros_map(path, np.asarray(self.occupancy), r,
                                np.asarray(self.origin, float) - r / 2,   # the image's corner
                                np.asarray(self.start), np.asarray(self.goal),
                                extra={"dynamic": dyn} if dyn else None)
        else:
            raise ValueError(f"World.save: unsupported type {suffix!r} (use .yaml or .npz)")


# ---------------------------------------------------------------------- helpers ----------
def _finite_scalar(v, name) -> float:
    try:
        f = float(np.asarray(v, dtype=float))
    except (TypeError, ValueError):
        raise ValueError(f"{name}: must be a number (got {v!r})") from None
    if not math.isfinite(f):
        raise ValueError(f"{name}: must be finite (got {f})")
    if abs(f) > _F32_MAX:       # finite here, inf in the float32 World (e.g. a position 1e39)
        raise ValueError(f"{name}: must be finite in float32 (got {f})")
    return f


def _finite_vec(v, n, name) -> np.ndarray:
    try:
        a = np.asarray(v, dtype=float).reshape(-1)
    except (TypeError, ValueError):
        raise ValueError(f"{name}: must be {n} numbers (got {v!r})") from None
    if a.shape != (n,):
        raise ValueError(f"{name}: must be {n} numbers (got {a.size})")
    if not np.all(np.isfinite(a)):
        raise ValueError(f"{name}: must be finite (got {a.tolist()})")
    if np.any(np.abs(a) > _F32_MAX):
        raise ValueError(f"{name}: must be finite in float32 (got {a.tolist()})")
    return a


_F32_MAX = float(np.finfo(np.float32).max)


def _dyn_arrays(dynamic, D) -> dict:
    if len(dynamic) > D:
        raise ValueError(f"World.dynamic: {len(dynamic)} obstacles exceed max_dynamic={D}")
    mask = np.zeros(D, bool)
    kind = np.zeros(D, np.int32)
    size = np.zeros((D, 2), np.float32)
    pos = np.zeros((D, 2), np.float32)
    vel = np.zeros((D, 2), np.float32)
    t_on = np.zeros(D, np.float32)
    t_off = np.full(D, np.inf, np.float32)
    for k, d in enumerate(dynamic):
        where = f"World.dynamic[{k}]"
        if not isinstance(d, dict):
            raise ValueError(f"{where}: must be a dict")
        allowed = {"shape", "radius", "size", "position", "velocity", "t_on", "t_off"}
        extra = set(d) - allowed
        if extra:
            raise ValueError(f"{where}: unknown key(s) {sorted(extra)}")
        shape = d.get("shape", "disc")
        if shape not in _SHAPES:
            raise ValueError(f"{where}.shape: must be 'disc' or 'box' (got {shape!r})")
        kind[k] = _SHAPES[shape]
        if shape == "disc":
            rad = _finite_scalar(d.get("radius", 0.3), f"{where}.radius")
            if rad <= 0:
                raise ValueError(f"{where}.radius: must be > 0 (got {rad})")
            size[k] = rad
        else:
            if "size" not in d:
                raise ValueError(f"{where}.size: a box needs size (w, h)")
            wh = _finite_vec(d["size"], 2, f"{where}.size")
            if np.any(wh <= 0):
                raise ValueError(f"{where}.size: must be > 0 (got {wh.tolist()})")
            size[k] = wh / 2
        if "position" not in d:
            raise ValueError(f"{where}.position: required")
        pos[k] = _finite_vec(d["position"], 2, f"{where}.position")
        vel[k] = _finite_vec(d.get("velocity", (0.0, 0.0)), 2, f"{where}.velocity")
        t_on[k] = _finite_scalar(d.get("t_on", 0.0), f"{where}.t_on")
        toff = float(np.asarray(d.get("t_off", np.inf), dtype=float))
        if math.isnan(toff) or toff <= t_on[k]:
            raise ValueError(f"{where}.t_off: must be > t_on (got {toff})")
        t_off[k] = toff
        mask[k] = True
    return dict(dyn_mask=mask, dyn_kind=kind, dyn_size=size, dyn_pos=pos, dyn_vel=vel,
                dyn_t_on=t_on, dyn_t_off=t_off)


_FLOAT_FIELDS = ("origin", "resolution", "start", "goal", "dyn_size", "dyn_pos", "dyn_vel",
                 "dyn_t_on", "dyn_t_off")


def check_arrays(d: dict, where: str, batched: bool = False,
                 places: tuple = ("start", "goal")) -> dict:
    """Validate the raw arrays of a world read from a file (``batched``: a world set with a
    leading axis ``[N]``) by the rules of `from_grid`, and return them as NumPy arrays of the
    `World` dtypes. Raises ValueError starting with `where` (and ``world i`` in a set) and
    naming the field: bad shapes or dtypes, NaN / non-0/1 occupancy, non-finite numbers, a
    resolution <= 0, used obstacle slots with a kind other than disc/box, a size <= 0 or
    ``t_off <= t_on``, a start or goal (those in `places`) outside the map or in an occupied
    cell."""
    lead = 1 if batched else 0
    a = {k: np.asarray(v) for k, v in d.items()}
    occ = a["occupancy"]
    if occ.ndim != 2 + lead or 0 in occ.shape:
        raise ValueError(f"{where}: occupancy must be {'[N, H, W]' if batched else '[H, W]'} "
                         f"(got shape {occ.shape})")
    n = occ.shape[:lead]
    mask = a["dyn_mask"]
    if mask.ndim != 1 + lead or mask.shape[:lead] != n:
        raise ValueError(f"{where}: dyn_mask has shape {mask.shape}, expected "
                         f"{n + ('D',)}")
    D = mask.shape[-1]
    want = {"origin": n + (2,), "resolution": n, "start": n + (3,), "goal": n + (2,),
            "dyn_kind": n + (D,), "dyn_size": n + (D, 2), "dyn_pos": n + (D, 2),
            "dyn_vel": n + (D, 2), "dyn_t_on": n + (D,), "dyn_t_off": n + (D,)}
    for k, shp in want.items():
        if a[k].shape != shp:
            raise ValueError(f"{where}: {k} has shape {a[k].shape}, expected {shp}")

    def first(bad, field, why):              # bad: bool [*n, ...] -> error for world i
        bad = np.asarray(bad).reshape(n + (-1,)).any(-1)
        if bad.any():
            i = int(np.argmax(bad.reshape(-1)))
            at = f"{where}: world {i}" if batched else where
            raise ValueError(f"{at}: {field}: {why(i) if callable(why) else why}")

    def number(k, integer=False):
        x = a[k]
        ok = np.issubdtype(x.dtype, np.bool_) or np.issubdtype(x.dtype, np.integer) \
            or (not integer and np.issubdtype(x.dtype, np.floating))
        if not ok:
            raise ValueError(f"{where}: World.{k}: must be {'integers' if integer else 'numbers'} "
                             f"(dtype {x.dtype})")
        return x.astype(np.int64 if integer else np.float64)

    if occ.dtype != np.bool_:
        o = number("occupancy")
        first(~np.isfinite(o), "World.occupancy", "contains NaN or infinite values")
        first((o != 0) & (o != 1), "World.occupancy", "numeric grids must hold only 0 and 1")
        occ = o.astype(bool)
    if mask.dtype != np.bool_:
        m = number("dyn_mask")
        first((m != 0) & (m != 1), "World.dyn_mask", "must hold only 0 and 1 (or bool)")
        mask = m.astype(bool)
    f = {k: number(k) for k in _FLOAT_FIELDS}
    kind = number("dyn_kind")
    for k in _FLOAT_FIELDS[:-1]:             # finite, also once stored as float32
        first(~(np.abs(f[k]) <= _F32_MAX), f"World.{k}", "must be finite")
    first(np.isnan(f["dyn_t_off"]), "World.dyn_t_off", "must not be NaN")
    first(f["resolution"] <= 0, "World.resolution", "must be > 0")
    used = mask
    first(used & (kind != DISC) & (kind != BOX), "World.dyn_kind", "must be 0 (disc) or 1 (box)")
    first(used[..., None] & (f["dyn_size"] <= 0), "World.dyn_size", "must be > 0")
    first(used & (f["dyn_t_off"] <= f["dyn_t_on"]), "World.dyn_t_off", "must be > t_on")
    h, w = occ.shape[-2:]
    r = f["resolution"][..., None]
    for name in places:
        xy = f[name][..., :2]
        ix, iy = np.floor((xy - f["origin"]) / r + 0.5).astype(np.int64).T.reshape(2, *n)
        out = (ix < 0) | (ix >= w) | (iy < 0) | (iy >= h)
        first(out, f"World.{name}", lambda i: f"{_xy(xy, i)} is outside the map")
        cell = occ[(*np.indices(n), np.clip(iy, 0, h - 1), np.clip(ix, 0, w - 1))] \
            if batched else occ[np.clip(iy, 0, h - 1), np.clip(ix, 0, w - 1)]
        first(cell, f"World.{name}", lambda i: f"{_xy(xy, i)} is inside an obstacle")
    out = {k: v.astype(np.float32) for k, v in f.items()}
    out.update(occupancy=occ, dyn_mask=mask, dyn_kind=kind.astype(np.int32))
    return out


def _xy(xy, i):
    p = xy.reshape(-1, 2)[i]
    return f"({p[0]:g}, {p[1]:g})"


_DYN_FIELDS = ("dyn_mask", "dyn_kind", "dyn_size", "dyn_pos", "dyn_vel", "dyn_t_on", "dyn_t_off")


def _dynamic_list(d: dict, slots) -> list[dict]:
    """The used obstacle slots of the `dyn_*` arrays `d` as `from_grid` dicts."""
    out = []
    for k in slots:
        if not bool(d["dyn_mask"][k]):
            continue
        item = {"position": [float(v) for v in d["dyn_pos"][k]],
                "velocity": [float(v) for v in d["dyn_vel"][k]],
                "t_on": float(d["dyn_t_on"][k]), "t_off": float(d["dyn_t_off"][k])}
        if int(d["dyn_kind"][k]) == DISC:
            item.update(shape="disc", radius=float(d["dyn_size"][k][0]))
        else:
            item.update(shape="box", size=[2 * float(v) for v in d["dyn_size"][k]])
        out.append(item)
    return out
