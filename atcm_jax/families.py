"""World families for evaluation: random worlds of a named kind, in JAX (pure, keyed,
`vmap`-able, fixed shapes per option set), each ``family_world(name, key, params, **options)
-> (World, info)`` with the info dict of `worldgen.random_world` (``feasible``,
``shortest_m``, ``density``, ``n_dynamic``, ``mean_speed``, ``start_goal_m``, ``cross_point``,
``cross_time``) and a few facts of its own.

* ``"rectangles"``: today's generator (`worldgen.random_world`) -- with no options beyond
  `worldgen.DEFAULTS` exactly it; with ``resolution`` (m per cell, static) and/or
  ``map_size`` ((width, height) in metres, default the ``Params.grid_shape`` world at
  ``Params.resolution``) and ``rect`` ((lo, hi) rectangle side in metres, default one cell
  to ``max_rect`` cells of ``Params.resolution``) the same generator on any grid: the same
  layout in metres at another resolution.
* ``"clutter"``: cellular-automaton obstacle fields in the style of the BARN benchmark
  (Perille et al., 2020). The field is ``length`` x ``width`` metres (4.5 x 4.5) of CA cells of
  ``ca_cell`` m (0.15), between a free start zone and a free goal zone (``zone`` m long
  each, along x) and two walls (``wall`` m thick) along both long sides; the robot starts in
  the middle of the start zone facing the goal, in the middle of the goal zone. A field is
  drawn as (1) an exact random fill: ``round(f * n)`` of the field's ``n`` CA cells, ``f``
  uniform in ``fill`` (0.15, 0.35); (2) ``s`` smoothing iterations, ``s`` uniform in
  ``smooth`` (2, 4) inclusive, of the CA rule: a free cell with at least ``birth`` (5) of its
  8 neighbours occupied becomes occupied, an occupied cell with fewer than ``keep`` (2)
  occupied neighbours becomes free (cells outside the field count as free neighbours: BARN
  names a fill and a clear threshold; these two values are this project's choice, which keeps
  the field's density near the initial fill, where the cave rule 5/4 empties a 15-35 %
  field); (3)
  only feasible fields are kept: up to ``max_tries`` (16) fields are drawn in turn and the
  first in which a path exists for the inflated robot (`worldgen.inflate` +
  `worldgen.grid_distance`, the feasibility rule of `worldgen`) is the world (if none is,
  the last one, with ``feasible`` False). The map is sampled from the CA grid at
  ``resolution`` (default ``ca_cell``): any resolution, the same field in metres. Dynamic
  obstacles as in `worldgen` (``n_dynamic``, default none: BARN's worlds are static).
  Extra info: ``fill`` (the initial fill fraction), ``smooth_iters``, ``tries`` (fields drawn).

* ``"headon"``: a mover dead on the robot's line, with room to dodge (issue 15's "dead-on
  movers"). An open ``map_size`` world (``(10, 10)`` m at ``resolution``, default
  ``Params.resolution``; no walls), the robot at ``x = start_x`` (1 m) facing a goal
  ``length`` (8) m ahead on the line ``y = y0``, ``y0`` uniform in the middle ``lane`` (3) m
  of the map; one disc (radius uniform in ``size``, (0.15, 0.4) m) at ``x`` uniform in
  ``spawn_x`` (6, 9.5) m, offset from the line by at most ``offset`` (0.15) m, coming
  straight back along the line (heading pi plus at most ``heading_jitter`` rad, 0.05) at a
  speed uniform in ``speed`` (0.5, 0.9) m/s from ``t_on`` uniform in ``t_on`` (0, 2) s.
  Info: ``cross_point`` / ``cross_time`` where and when they would meet were the robot to
  drive the line at ``v_max``.

Every option is a concrete Python value (shapes and loop bounds depend on them); the key alone
decides the world.
"""
from __future__ import annotations

import math

import jax
import jax.numpy as jnp
import numpy as np

from . import worldgen
from .world import World

__all__ = ["FAMILIES", "CLUTTER_DEFAULTS", "HEADON_DEFAULTS", "headon_world", "check_family",
           "family_world", "family_worlds",
           "family_world_checked",
           "clutter_world", "rectangles_world", "ca_step", "office_grid", "house_grid",
           "warehouse_grid"]

FAMILIES = ("rectangles", "clutter", "headon")

#: the head-on family's options (module docstring)
HEADON_DEFAULTS = dict(resolution=None, map_size=(10.0, 10.0), start_x=1.0, length=8.0,
                       lane=3.0, size=(0.15, 0.4), spawn_x=(6.0, 9.5), offset=0.15,
                       heading_jitter=0.05, speed=(0.5, 0.9), t_on=(0.0, 2.0))

#: the clutter family's own options (besides worldgen's dynamic-obstacle, clearance and
#: heading options)
CLUTTER_DEFAULTS = dict(resolution=None, ca_cell=0.15, width=4.5, length=4.5, zone=1.5,
                        wall=0.15, fill=(0.15, 0.35), smooth=(2, 4), birth=5, keep=2,
                        max_tries=16)
_CLUTTER_WG = dict(n_dynamic=(0, 0), heading_noise=0.0)   # worldgen options, other defaults
_RECT_OWN = ("resolution", "map_size", "rect")
_RECT_ONLY = ("density", "max_rects", "max_rect", "min_sep", "goal_reachable", "start_tries")


def _max_cells(clearance: float, r: float) -> int:
    """Cells `inflate` must examine to be exact at `clearance` (one spare)."""
    return max(int(math.ceil(clearance / r - 0.5)), 0) + 1


def _clearance(params, o) -> float:
    return float(params.robot_radius) + float(params.margin) if o.get("clearance") is None \
        else float(o["clearance"])


def check_family(name, params, **kw) -> dict:
    """Validate a family's options (concrete values) and fill in the defaults; the result is
    what `family_world` takes (it also holds derived static sizes)."""
    if name not in FAMILIES:
        raise ValueError(f"family: unknown family {name!r} (choose from {', '.join(FAMILIES)})")
    if name == "headon":
        return _check_headon(params, kw)
    if name == "rectangles":
        own = {k: kw.pop(k) for k in _RECT_OWN if k in kw}
        o = worldgen.check_kwargs(params, **kw)
        if not own:
            return dict(o, _plain=True)
        r = float(own.get("resolution", params.resolution))
        if not (math.isfinite(r) and r > 0):
            raise ValueError(f"family rectangles.resolution: must be > 0 (got {r})")
        H0, W0 = params.grid_shape
        size = own.get("map_size", (W0 * float(params.resolution),
                                    H0 * float(params.resolution)))
        w_m, h_m = worldgen.value_range(size)
        if not (w_m > 0 and h_m > 0 and math.isfinite(w_m + h_m)):
            raise ValueError(f"family rectangles.map_size: need (width, height) > 0 m (got {size!r})")
        W, H = int(round(w_m / r)), int(round(h_m / r))
        if W < 2 or H < 2:
            raise ValueError(f"family rectangles.map_size: {size!r} is under two cells at {r} m")
        lo_m, hi_m = worldgen.value_range(own.get("rect", (float(params.resolution),
                                                      o["max_rect"] * float(params.resolution))))
        if not 0 < lo_m <= hi_m:
            raise ValueError(f"family rectangles.rect: need 0 < lo <= hi m (got {own['rect']!r})")
        lo, hi = max(int(round(lo_m / r)), 1), max(int(round(hi_m / r)), 1)
        return dict(o, _plain=False, resolution=r, map_size=(w_m, h_m), rect=(lo_m, hi_m),
                    _shape=(H, W), _sides=(lo, hi), _max_cells=_max_cells(_clearance(params, o), r))
    own = {k: kw.pop(k) for k in list(CLUTTER_DEFAULTS) if k in kw}
    for k in _RECT_ONLY:
        if k in kw:
            raise ValueError(f"family clutter.{k}: a rectangles option, not a clutter one")
    o = worldgen.check_kwargs(params, **dict(_CLUTTER_WG, **kw))
    c = dict(CLUTTER_DEFAULTS, **own)
    ca = float(c["ca_cell"])
    r = ca if c["resolution"] is None else float(c["resolution"])
    for k in ("ca_cell", "width", "length", "zone"):
        v = ca if k == "ca_cell" else float(c[k])
        if not (math.isfinite(v) and v > 0):
            raise ValueError(f"family clutter.{k}: must be > 0 (got {c[k]!r})")
    if not (math.isfinite(r) and r > 0):
        raise ValueError(f"family clutter.resolution: must be > 0 (got {c['resolution']!r})")
    if not float(c["wall"]) >= 0:
        raise ValueError(f"family clutter.wall: must be >= 0 (got {c['wall']!r})")
    lo, hi = worldgen.value_range(c["fill"])
    if not 0 <= lo <= hi <= 1:
        raise ValueError(f"family clutter.fill: need 0 <= lo <= hi <= 1 (got {c['fill']!r})")
    s_lo, s_hi = worldgen.value_range(c["smooth"])
    if not (s_lo == int(s_lo) and s_hi == int(s_hi) and 0 <= s_lo <= s_hi):
        raise ValueError(f"family clutter.smooth: need integers 0 <= lo <= hi (got {c['smooth']!r})")
    for k, top in (("birth", 9), ("keep", 9)):
        if isinstance(c[k], bool) or int(c[k]) != c[k] or not 0 <= c[k] <= top:
            raise ValueError(f"family clutter.{k}: must be an integer in 0..{top}")
    if isinstance(c["max_tries"], bool) or int(c["max_tries"]) != c["max_tries"] \
            or c["max_tries"] < 1:
        raise ValueError("family clutter.max_tries: must be an integer >= 1")
    fx, fy = int(round(float(c["length"]) / ca)), int(round(float(c["width"]) / ca))
    if fx < 1 or fy < 1:
        raise ValueError("family clutter: the field is under one CA cell")
    L = float(c["length"]) + 2 * float(c["zone"])
    Wd = float(c["width"]) + 2 * float(c["wall"])
    nx, ny = int(round(L / r)), int(round(Wd / r))
    if nx < 2 or ny < 2:
        raise ValueError(f"family clutter.resolution: {r} m leaves under two cells a side")
    out = dict(o, **c)
    out.update(resolution=r, ca_cell=ca, fill=(lo, hi), smooth=(int(s_lo), int(s_hi)),
               _field=(fy, fx), _shape=(ny, nx),
               _max_cells=_max_cells(_clearance(params, o), r))
    return out


def _wg_opts(o):
    return {k: v for k, v in o.items() if k in worldgen.DEFAULTS}


def family_world(name, key, params, **kw):
    """One world of family `name` from `key`: ``(World, info)`` (module docstring)."""
    return family_world_checked(name, key, params, check_family(name, params, **kw))


def family_world_checked(name, key, params, o):
    """`family_world` with options `o` already checked (`check_family`'s result)."""
    return {"rectangles": _rectangles, "clutter": _clutter, "headon": _headon}[name](
        key, params, o)


def family_worlds(name, key, n: int, params, **kw):
    """`n` worlds of family `name` (a batch with a leading axis); world i from
    ``jax.random.fold_in(key, i)``, as `worldgen.random_worlds`."""
    keys = jax.vmap(lambda i: jax.random.fold_in(key, i))(jnp.arange(n))
    return jax.vmap(lambda k: family_world(name, k, params, **kw))(keys)


# ----------------------------------------------------------------------------- rectangles --
def rectangles_world(key, params, **kw):
    """A world of the rectangles family (module docstring)."""
    return _rectangles(key, params, check_family("rectangles", params, **kw))


def _rectangles(key, params, o):
    if o["_plain"]:
        return worldgen.random_world(key, params, **_wg_opts(o))
    return worldgen.rect_world(key, params, _wg_opts(o), o["_shape"], o["resolution"],
                               *o["_sides"], max_cells=o["_max_cells"])


# ----------------------------------------------------------------------------- clutter -----
def ca_step(grid, birth: int, keep: int):
    """One smoothing iteration of the CA rule on a bool grid ``[h, w]`` (cells outside count
    as free): a free cell with >= `birth` occupied neighbours (of 8) becomes occupied, an
    occupied cell with < `keep` occupied neighbours becomes free."""
    g = grid.astype(jnp.int32)
    n = sum(worldgen.shift_grid(g, dy, dx, 0) for dy in (-1, 0, 1) for dx in (-1, 0, 1)
            if (dy, dx) != (0, 0))
    return jnp.where(grid, n >= keep, n >= birth)


def clutter_world(key, params, **kw):
    """A world of the clutter family (module docstring)."""
    return _clutter(key, params, check_family("clutter", params, **kw))


def _clutter(key, params, o):
    r, ca = o["resolution"], o["ca_cell"]
    fy, fx = o["_field"]
    ny, nx = o["_shape"]
    zone, wall = float(o["zone"]), float(o["wall"])
    Wd = ny * r
    sub = int(o["sub"])
    clearance = (params.robot_radius + params.margin) if o["clearance"] is None else o["clearance"]
    # static sampling of the CA grid at the map's cell centres (map corner at (0, 0))
    xc = (np.arange(nx) + 0.5) * r
    yc = (np.arange(ny) + 0.5) * r
    jx = np.floor((xc - zone) / ca + 1e-9).astype(np.int64)
    jy = np.floor((yc - wall) / ca + 1e-9).astype(np.int64)
    in_field = ((jx >= 0) & (jx < fx))[None, :] & ((jy >= 0) & (jy < fy))[:, None]
    walls = ((yc < wall) | (yc > Wd - wall))[:, None] & np.ones((1, nx), bool)
    jxc, jyc = np.clip(jx, 0, fx - 1), np.clip(jy, 0, fy - 1)
    origin = jnp.asarray([r / 2, r / 2], jnp.float32)
    sc = np.array([int(zone / 2 / r), int(Wd / 2 / r)])
    gc = np.array([min(int((nx * r - zone / 2) / r), nx - 1), sc[1]])
    n = fx * fy
    lo, hi = o["fill"]
    k_lo, k_hi = int(math.ceil(lo * n - 1e-9)), int(math.floor(hi * n + 1e-9))
    s_lo, s_hi = o["smooth"]
    birth, keep = int(o["birth"]), int(o["keep"])
    k_fields, k_head, k_ndyn, k_dyn = jax.random.split(key, 4)

    def attempt(t):
        kf, kr, ki = jax.random.split(jax.random.fold_in(k_fields, t), 3)
        f = jax.random.uniform(kf, (), jnp.float32, lo, hi)
        count = jnp.clip(jnp.round(f * n).astype(jnp.int32), k_lo, k_hi)
        rank = jnp.argsort(jnp.argsort(jax.random.uniform(kr, (n,))))
        field = (rank < count).reshape(fy, fx)
        iters = jax.random.randint(ki, (), s_lo, s_hi + 1)
        field = jax.lax.fori_loop(0, s_hi, lambda i, g: jnp.where(i < iters,
                                                                   ca_step(g, birth, keep), g),
                                  field)
        occ = jnp.asarray(walls) | (jnp.asarray(in_field) & field[jyc][:, jxc])
        fine = ~worldgen.inflate(occ, r, clearance, max_cells=o["_max_cells"], sub=sub)
        dist = worldgen.grid_distance(fine, jnp.asarray(sc * sub),
                                      target_cell=jnp.asarray(gc * sub))
        dg = worldgen.value_at(dist, jnp.asarray(gc * sub), jnp.inf) / sub * r
        return occ, count.astype(jnp.float32) / n, iters, dg

    def cond(c):
        t, dg = c[0], c[-1]
        return (t < int(o["max_tries"])) & ~jnp.isfinite(dg)

    def body(c):
        t = c[0]
        return (t + 1,) + attempt(t)

    init = (jnp.asarray(0, jnp.int32), jnp.zeros((ny, nx), bool), jnp.asarray(0.0, jnp.float32),
            jnp.asarray(0, jnp.int32), jnp.asarray(jnp.inf, jnp.float32))
    tries, occ, fill, iters, dg = jax.lax.while_loop(cond, body, init)
    start_xy = origin + jnp.asarray(sc, jnp.float32) * r
    goal = origin + jnp.asarray(gc, jnp.float32) * r
    start, dyn, P, t_cross = worldgen.start_pose_and_dynamics(k_head, k_ndyn, k_dyn, o,
                                                              start_xy, goal, params,
                                                              static=(occ, origin, r))
    world = World(occupancy=occ, origin=origin, resolution=jnp.asarray(r, jnp.float32),
                  start=start, goal=goal.astype(jnp.float32), **dyn)
    sep = jnp.sqrt(jnp.sum((goal - start_xy) ** 2))
    info = worldgen.world_facts(world, dg, sep, 0.0)
    info.update(cross_point=P.astype(jnp.float32), cross_time=t_cross.astype(jnp.float32),
                fill=fill, smooth_iters=iters, tries=tries)
    return world, info


# ----------------------------------------------------------------------------- head-on -----
def _check_headon(params, kw):
    bad = sorted(set(kw) - set(HEADON_DEFAULTS))
    if bad:
        raise ValueError(f"family headon.{bad[0]}: unknown option (options: "
                         f"{', '.join(HEADON_DEFAULTS)})")
    o = dict(HEADON_DEFAULTS, **kw)
    r = float(params.resolution) if o["resolution"] is None else float(o["resolution"])
    if not (math.isfinite(r) and r > 0):
        raise ValueError(f"family headon.resolution: must be > 0 (got {o['resolution']!r})")
    w_m, h_m = (float(v) for v in worldgen.value_range(o["map_size"]))
    W, H = int(round(w_m / r)), int(round(h_m / r))
    if W < 2 or H < 2 or not math.isfinite(w_m + h_m):
        raise ValueError(f"family headon.map_size: {o['map_size']!r} is under two cells")
    for k in ("start_x", "length", "lane", "offset", "heading_jitter"):
        v = float(o[k])
        if not (math.isfinite(v) and v >= 0):
            raise ValueError(f"family headon.{k}: must be a number >= 0 (got {o[k]!r})")
    if float(o["start_x"]) + float(o["length"]) > w_m or float(o["lane"]) > h_m:
        raise ValueError("family headon.length: the robot's line leaves the map")
    out = dict(o, resolution=r, map_size=(w_m, h_m), _shape=(H, W))
    for k in ("size", "spawn_x", "speed", "t_on"):
        lo, hi = (float(v) for v in worldgen.value_range(o[k]))
        if not (math.isfinite(lo) and math.isfinite(hi) and 0 <= lo <= hi):
            raise ValueError(f"family headon.{k}: need 0 <= lo <= hi (got {o[k]!r})")
        out[k] = (lo, hi)
    if out["spawn_x"][1] > w_m or out["spawn_x"][0] <= float(o["start_x"]):
        raise ValueError("family headon.spawn_x: must lie ahead of the robot, on the map")
    if out["speed"][0] <= 0:
        raise ValueError("family headon.speed: must be > 0")
    return out


def headon_world(key, params, **kw):
    """A world of the head-on family (module docstring)."""
    return _headon(key, params, check_family("headon", params, **kw))


def _headon(key, params, o):
    f32 = jnp.float32
    H, W = o["_shape"]
    r = o["resolution"]
    D = params.max_dynamic
    w_m, h_m = o["map_size"]
    ks = jax.random.split(key, 7)

    def u(k, lohi):
        return jax.random.uniform(k, (), f32, lohi[0], lohi[1])

    lane = float(o["lane"])
    y0 = u(ks[0], (0.5 * (h_m - lane), 0.5 * (h_m + lane)))
    sx = float(o["start_x"])
    start = jnp.stack([jnp.asarray(sx, f32), y0, jnp.asarray(0.0, f32)])
    goal = jnp.stack([jnp.asarray(sx + float(o["length"]), f32), y0])
    radius = u(ks[1], o["size"])
    x0 = u(ks[2], o["spawn_x"])
    off = float(o["offset"])
    y_m = y0 + jax.random.uniform(ks[3], (), f32, -off, off)
    jit_ = float(o["heading_jitter"])
    heading = jnp.pi + jax.random.uniform(ks[4], (), f32, -jit_, jit_)
    speed = u(ks[5], o["speed"])
    t_on = u(ks[6], o["t_on"])
    vel = speed * jnp.stack([jnp.cos(heading), jnp.sin(heading)])
    first = jnp.arange(D) == 0
    dyn = dict(dyn_mask=first, dyn_kind=jnp.zeros(D, jnp.int32),
               dyn_size=jnp.where(first[:, None], radius, 0.2) * jnp.ones((D, 2), f32),
               dyn_pos=jnp.where(first[:, None], jnp.stack([x0, y_m]), 0.0).astype(f32),
               dyn_vel=jnp.where(first[:, None], vel, 0.0).astype(f32),
               dyn_t_on=jnp.where(first, t_on, 0.0).astype(f32),
               dyn_t_off=jnp.full((D,), jnp.inf, f32))
    world = World(occupancy=jnp.zeros((H, W), bool),
                  origin=jnp.asarray([r / 2, r / 2], f32), resolution=jnp.asarray(r, f32),
                  start=start, goal=goal, **dyn)
    # where they would meet were the robot to drive the line at v_max
    v = params.v_max
    t_meet = (x0 - sx + speed * t_on) / (v + speed)
    P = jnp.stack([sx + v * t_meet, y0])
    sep = jnp.asarray(float(o["length"]), f32)
    info = worldgen.world_facts(world, sep, sep, 0.0)
    info.update(cross_point=jnp.where(first[:, None], P, 0.0).astype(f32),
                cross_time=jnp.where(first, t_meet, 0.0).astype(f32))
    return world, info


def _building(resolution, size, wall, margin):
    """A building's outline as a SLAM map shows it: ``(v, cells, m0, t)``, the values int8
    ``[H, W]`` (row = y) of outer walls `wall` m thick round `size` (width, height) m, free
    inside, with a band of `margin` m round them unknown; ``cells`` (m -> cells), ``m0`` the
    outer walls' first cell on both axes, ``t`` their thickness in cells."""
    r = float(resolution)
    cells = lambda m: int(round(m / r))  # noqa: E731
    W, H = cells(size[0] + 2 * margin), cells(size[1] + 2 * margin)
    v = np.full((H, W), -1, np.int8)
    m0, t = cells(margin), max(cells(wall), 1)
    v[m0:m0 + cells(size[1]), m0:m0 + cells(size[0])] = 100
    v[m0 + t:m0 + cells(size[1]) - t, m0 + t:m0 + cells(size[0]) - t] = 0
    return v, cells, m0, t


# ----------------------------------------------------------------------------- office ------
def office_grid(seed=0, resolution: float = 0.05, size=(15.0, 10.0), corridor=(1.6, 2.2),
                room=(3.0, 5.0), door=(0.9, 1.1), wall=0.15, margin=0.5, desks=(0, 3)):
    """An office-like floor plan as a SLAM map shows it (NumPy, for tests and examples):
    map_server values int8 ``[H, W]`` (row = y): 100 walls and furniture, 0 free, -1 unknown.

    A building of `size` (width, height) m with outer walls `wall` m thick, a corridor of width
    uniform in `corridor` along its middle (x), rooms of width uniform in `room` on both sides
    of the corridor, each with a door of width uniform in `door` onto the corridor and a few
    desks (0.6 x 1.2 m boxes, their number uniform in `desks`) kept clear of the door; around
    the building a band of `margin` m that nobody has mapped (unknown). Random by `seed`."""
    rng = np.random.default_rng(seed)
    bw, bh = float(size[0]), float(size[1])
    v, cells, m0, t = _building(resolution, size, wall, margin)
    x0, x1, y0, y1 = m0, m0 + cells(bw), m0, m0 + cells(bh)
    cw = rng.uniform(*corridor)
    cy0 = y0 + cells((bh - cw) / 2)
    cy1 = cy0 + cells(cw)
    v[cy0 - t:cy0, x0:x1] = 100                      # corridor walls
    v[cy1:cy1 + t, x0:x1] = 100
    for lo, hi, side in ((y0 + t, cy0 - t, -1), (cy1 + t, y1 - t, 1)):
        x = x0 + t
        while x < x1 - t:
            rw = cells(rng.uniform(*room))
            xe = min(x + rw, x1 - t)
            if x1 - t - xe < cells(room[0]) / 2:     # no sliver of a room at the end
                xe = x1 - t
            if xe < x1 - t:
                v[lo:hi, xe:xe + t] = 100            # wall between rooms
            dw = cells(rng.uniform(*door))
            dx = int(rng.integers(x + t, max(xe - dw - t, x + t + 1)))
            wy = slice(cy0 - t, cy0) if side < 0 else slice(cy1, cy1 + t)
            v[wy, dx:dx + dw] = 0                    # the door
            for _ in range(int(rng.integers(desks[0], desks[1] + 1))):
                dwx, dwy = (cells(1.2), cells(0.6)) if rng.random() < 0.5 else (cells(0.6),
                                                                                 cells(1.2))
                if xe - x - dwx - 2 * t <= 0 or hi - lo - dwy - 2 * t <= 0:
                    continue
                px = int(rng.integers(x + t, xe - dwx - t + 1))
                py = int(rng.integers(lo + t, hi - dwy - t + 1))
                near_door = (px < dx + dw + cells(0.8)) and (px + dwx > dx - cells(0.8)) and \
                    (abs((py if side < 0 else py + dwy) - (lo if side > 0 else hi)) < cells(1.5)
                     or (side < 0 and hi - (py + dwy) < cells(1.5))
                     or (side > 0 and py - lo < cells(1.5)))
                if not near_door:
                    v[py:py + dwy, px:px + dwx] = 100
            x = xe + t
    return v


def house_grid(seed=0, resolution: float = 0.05, size=(14.0, 10.0), rooms=(3, 2),
               door=(0.8, 1.0), wall=0.15, margin=0.4, furniture=12, speckle=60, holes=5):
    """A house as a SLAM run leaves its map (NumPy, for tests and examples; held out from
    `office_grid`'s corridor plan): map_server values int8 ``[H, W]`` (row = y), 100 occupied,
    0 free, -1 unknown.

    A `rooms` (columns, rows) grid of rooms inside outer walls of `size` m, each inner wall
    between two rooms with one door of width uniform in `door` (narrower than an office's:
    0.8 m leaves 0.2 m each side of a robot of R + margin = 0.3 m); `furniture` boxes of
    0.3-1.0 m; `speckle` single occupied cells in free space (the scan noise a SLAM map
    keeps); `holes` unknown 0.6 m patches inside (never seen, e.g. under a bed); an unknown
    band of `margin` m round the building. Random by `seed`."""
    rng = np.random.default_rng(seed)
    v, cells, m0, t = _building(resolution, size, wall, margin)
    bw, bh = cells(size[0]), cells(size[1])
    xs = [m0 + cells(size[0] * k / rooms[0]) for k in range(rooms[0] + 1)]
    ys = [m0 + cells(size[1] * k / rooms[1]) for k in range(rooms[1] + 1)]

    def door_in(lo, hi):
        w = cells(rng.uniform(*door))
        first = lo + t + cells(0.3)                 # 0.3 m clear of the room's corners
        d = int(rng.integers(first, max(hi - w - cells(0.3), first + 1)))
        return d, w

    doors = np.zeros(v.shape, bool)       # the doors' approaches, kept free of furniture
    a = cells(0.8)
    for x in xs[1:-1]:
        v[m0:m0 + bh, x:x + t] = 100
        for y0, y1 in zip(ys[:-1], ys[1:]):
            d, w = door_in(y0, y1)
            v[d:d + w, x:x + t] = 0
            doors[d:d + w, max(x - a, 0):x + t + a] = True
    for y in ys[1:-1]:
        v[y:y + t, m0:m0 + bw] = 100
        for x0, x1 in zip(xs[:-1], xs[1:]):
            d, w = door_in(x0, x1)
            v[y:y + t, d:d + w] = 0
            doors[max(y - a, 0):y + t + a, d:d + w] = True
    for _ in range(furniture):
        w, h = cells(rng.uniform(0.3, 1.0)), cells(rng.uniform(0.3, 1.0))
        ix = int(rng.integers(m0 + t, m0 + bw - t - w))
        iy = int(rng.integers(m0 + t, m0 + bh - t - h))
        if not doors[iy:iy + h, ix:ix + w].any():
            v[iy:iy + h, ix:ix + w] = 100
    free = np.argwhere((v == 0) & ~doors)
    sp = free[rng.choice(len(free), min(int(speckle), len(free)), replace=False)]
    v[sp[:, 0], sp[:, 1]] = 100
    for _ in range(holes):
        n = cells(0.6)
        ix = int(rng.integers(m0 + t, m0 + bw - t - n))
        iy = int(rng.integers(m0 + t, m0 + bh - t - n))
        if not doors[iy:iy + n, ix:ix + n].any():
            v[iy:iy + n, ix:ix + n] = -1
    return v


def warehouse_grid(seed=0, resolution: float = 0.05, size=(22.0, 14.0), depth=0.9,
                   aisle=(1.2, 1.8), shelf=(3.0, 6.0), cross=(1.2, 2.0), border=1.5, wall=0.15,
                   margin=0.4, pallets=6):
    """A warehouse floor (NumPy, for tests and examples): map_server values int8 ``[H, W]``
    (row = y). Rows of shelves `depth` m deep along x, aisles of width uniform in `aisle`
    between the rows, each row cut into shelves of length uniform in `shelf` by cross aisles
    uniform in `cross`; a free band of `border` m along the walls; up to `pallets` 0.8 x 1.2 m
    pallets placed where they fit; an unknown band of `margin` m round it. Random by `seed`."""
    rng = np.random.default_rng(seed)
    v, cells, m0, t = _building(resolution, size, wall, margin)
    bw, bh = cells(size[0]), cells(size[1])
    xe_max = m0 + bw - t - cells(border)
    y = m0 + t + cells(border)
    while y + cells(depth) < m0 + bh - t - cells(border):
        x = m0 + t + cells(border)
        while x < xe_max:
            xe = min(x + cells(rng.uniform(*shelf)), xe_max)
            v[y:y + cells(depth), x:xe] = 100
            x = xe + cells(rng.uniform(*cross))
        y += cells(depth) + cells(rng.uniform(*aisle))
    pw, ph = cells(1.2), cells(0.8)
    for _ in range(pallets):
        px = int(rng.integers(m0 + t, m0 + bw - t - pw))
        py = int(rng.integers(m0 + t, m0 + bh - t - ph))
        pad = cells(1.0)          # a pallet leaves a robot's way round it
        if (v[max(py - pad, 0):py + ph + pad, max(px - pad, 0):px + pw + pad] == 0).all():
            v[py:py + ph, px:px + pw] = 100
    return v
