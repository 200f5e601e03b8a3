"""World sets of real maps for `evaluate`: ROS maps of different sizes and resolutions in one
run, grouped so that each group (same grid shape and resolution) compiles once, with each
map's own ``start``/``goal`` keys or random feasible start/goal pairs (`placement.random_pairs`).

World numbering (``world_index`` of the records): the maps in name order, each contributing its
worlds in turn: one world for a map with ``start`` and ``goal`` keys, `pairs` worlds (pair 0,
1, ...) for a map without them. Episode i of a run uses world ``i % N``.

A group holds one copy of each of its maps (``maps``: a `World` batch ``[M]``) and, per world,
its start, goal and map (``start [Nw, 3]``, ``goal [Nw, 2]``, ``map_of [Nw]``): the pairs of a
map share its grid.
"""
from __future__ import annotations

from pathlib import Path

import jax
import jax.numpy as jnp
import numpy as np

from . import mapio
from .world import World

__all__ = ["load_map_set", "pairs_key", "map_files"]

#: fold_in tag of the pairs' key (apart from the episode indices of `worldgen.episode_keys`)
_PAIRS_TAG = 2 ** 32 - 1


def pairs_key(seed: int, map_index: int):
    """The key of the random pairs of map `map_index` in a run with `seed`."""
    k = jax.random.fold_in(jax.random.PRNGKey(seed), _PAIRS_TAG)
    return jax.random.fold_in(k, map_index)


def map_files(path) -> list[Path]:
    path = Path(path)
    if path.is_dir():
        files = sorted([*path.glob("*.yaml"), *path.glob("*.yml")])
        if not files:
            raise ValueError(f"worlds {path}: no .yaml maps in this directory")
        return files
    return [path]


def load_map_set(path, params, pairs: int | None = None, seed: int = 0,
                 unknown: str = "occupied", min_dist=None) -> tuple[list[dict], int, str]:
    """Read a directory of ROS maps (or one ``.yaml``) into groups. Returns ``(groups, N,
    id)``: each group a dict with ``maps`` (World batch), ``start``, ``goal``, ``map_of``,
    ``members`` (the global world indices of its worlds, int64 ``[Nw]``), ``files`` and
    ``key`` ((H, W), resolution); N the number of worlds; id the set's identity (files'
    hash, pairs, unknown). A map without ``start``/``goal`` needs `pairs`; pairs that cannot
    be drawn (no two free cells far enough apart in one component) are refused naming the
    map."""
    from .placement import feasibility_options, random_pairs
    from .worldgen import world_source_id
    if pairs is not None and (isinstance(pairs, bool) or int(pairs) != pairs or pairs < 1):
        raise ValueError(f"evaluate: pairs must be an integer >= 1 (got {pairs!r})")
    D = params.max_dynamic
    groups: dict = {}
    n = 0
    for m, f in enumerate(map_files(path)):
        occ, res, origin, meta = mapio.read_ros_map(f, unknown=unknown)
        dyn = meta.get("dynamic")
        if dyn is not None and not isinstance(dyn, list):
            raise ValueError(f"map file {f}: 'dynamic' must be a list of obstacles")
        own = meta.get("start") is not None and meta.get("goal") is not None
        if own:
            w = World.load(f, max_dynamic=D, unknown=unknown)
            starts, goals = np.asarray(w.start)[None], np.asarray(w.goal)[None]
        else:
            if pairs is None:
                missing = "start" if meta.get("start") is None else "goal"
                raise ValueError(f"map file {f}: no {missing} (add '{missing}:' to the YAML, "
                                 "or draw random start/goal pairs: pairs=N, --pairs N)")
            sub = feasibility_options(params, res)["sub"]    # the grid of the world facts
            s, g, ok = jax.device_get(jax.jit(
                lambda k, o: random_pairs(k, o, origin, res, int(pairs), params,
                                          min_dist=min_dist, sub=sub))(pairs_key(seed, m), occ))
            if not np.all(ok):
                raise ValueError(f"map file {f}: no feasible start/goal pair for the robot "
                                 f"(pair {int(np.argmin(ok))}: no two free cells at least the "
                                 "minimum distance apart in one connected region)")
            starts, goals = np.asarray(s), np.asarray(g)
            try:
                w = World.from_grid(occ, resolution=res, origin=origin, start=starts[0],
                                    goal=goals[0], dynamic=dyn, max_dynamic=D)
            except ValueError as e:
                raise ValueError(f"map file {f}: {e}") from None
        key = (tuple(occ.shape), float(res))
        g = groups.setdefault(key, dict(maps=[], start=[], goal=[], map_of=[], members=[],
                                        files=[], key=key))
        g["maps"].append(w)
        g["files"].append(str(f))
        k = len(starts)
        g["start"].append(starts.astype(np.float32))
        g["goal"].append(goals.astype(np.float32))
        g["map_of"].append(np.full(k, len(g["maps"]) - 1, np.int32))
        g["members"].append(np.arange(n, n + k, dtype=np.int64))
        n += k
    out = []
    for g in groups.values():
        out.append(dict(maps=World.stack(g["maps"]), start=np.concatenate(g["start"]),
                        goal=np.concatenate(g["goal"]), map_of=np.concatenate(g["map_of"]),
                        members=np.concatenate(g["members"]), files=g["files"], key=g["key"]))
    sid = world_source_id(path)
    if pairs is not None:
        sid += f"#pairs={int(pairs)}" + ("" if min_dist is None else f",min_dist={min_dist:g}")
    if unknown != "occupied":
        sid += f"#unknown={unknown}"
    return out, n, sid


def group_worlds(group) -> World:
    """The worlds of a group as one World batch (for checks and small sets)."""
    maps = group["maps"]
    m = jnp.asarray(group["map_of"])
    w = jax.tree_util.tree_map(lambda x: jnp.asarray(x)[m], maps)
    return w.replace(start=jnp.asarray(group["start"]), goal=jnp.asarray(group["goal"]))
