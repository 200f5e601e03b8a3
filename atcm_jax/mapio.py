"""World files: ROS map_server maps (YAML + PGM/PNG) and `.npz` batches of one world.

ROS conventions (map_server): ``origin`` is the pose of the *lower-left corner* of the image,
image row 0 is the top of the map (largest y), ``p = (255 - v) / 255`` (or ``v / 255`` with
``negate: 1``) is the occupancy probability; the three ``mode`` values (trinary, scale, raw)
are read as map_server reads them (`read_ros_grid`). The simulated world is binary
(`read_ros_map`): occupied where map_server says occupied, free where it says free, and every
other cell (unknown: the 205 grey of map_saver's trinary images, or between the thresholds)
follows the `unknown` option: ``"occupied"`` by default (a robot must not plan or be placed
through space nobody has seen), or ``"free"``.

This module knows file formats only: it reads and writes plain arrays and dicts and never
builds a `World` (`World.load` / `World.save` hand off to it, and validate what it reads).
"""
from __future__ import annotations

import io
import math
from pathlib import Path

import numpy as np

from .atomic import write_bytes

__all__ = ["read_world_file", "write_npz", "write_ros_map", "read_ros_map", "read_ros_grid",
           "check_unknown", "NPZ_KEYS", "UNKNOWN_CHOICES"]

NPZ_KEYS = ("occupancy", "origin", "resolution", "start", "goal", "dyn_mask", "dyn_kind",
            "dyn_size", "dyn_pos", "dyn_vel", "dyn_t_on", "dyn_t_off")


def read_world_file(path, unknown: str = "occupied"):
    """Read a world file without building a `World`.

    Args:
      path: a ROS map_server ``.yaml`` (with its image) or an ``.npz`` written by `write_npz`.
      unknown: what the cells of a ROS map not known to be free are (`read_ros_map`).
    Returns:
      ``("npz", arrays)``: the `NPZ_KEYS` arrays, unvalidated; or ``("ros", (occupancy,
      resolution, origin, meta))`` as `read_ros_map` returns them.
    Raises ValueError starting with ``map file PATH`` for a missing, unreadable or foreign file.
    """
    check_unknown(unknown)
    path = Path(path)
    if not path.exists():
        raise ValueError(f"map file {path}: does not exist")
    suffix = path.suffix.lower()
    if suffix == ".npz":
        return "npz", _read_npz(path)
    if suffix in (".yaml", ".yml"):
        return "ros", read_ros_map(path, unknown=unknown)
    raise ValueError(f"map file {path}: unsupported type {suffix!r} (use .yaml or .npz)")


UNKNOWN_CHOICES = ("occupied", "free")


def check_unknown(unknown):
    """`unknown` if it is one of `UNKNOWN_CHOICES`, else a ValueError."""
    if unknown not in UNKNOWN_CHOICES:
        raise ValueError(f"unknown: must be 'occupied' or 'free' (got {unknown!r})")
    return unknown


def read_ros_grid(path):
    """Parse a map_server YAML and its image into map_server's occupancy values.

    Returns ``(values, resolution, origin, meta)``: `values` int8 ``[H, W]`` with row = y
    (image row 0 is the top of the map), ``-1`` unknown and ``0..100`` the occupancy in
    per cent, as map_server publishes them in its ``OccupancyGrid``; `origin` is the centre of
    cell (0, 0) (the YAML's origin is the corner of the image); `meta` the YAML dict.

    The grey level of a pixel is the mean of its colour channels (``[0, 255]``; 16-bit images
    are scaled to that range); ``p = (255 - grey) / 255`` (``grey / 255`` with ``negate: 1``)
    is its occupancy probability. Per ``mode`` (map_server's and nav2_map_server's rules):

    * ``trinary`` (default): ``p > occupied_thresh`` -> 100, ``p < free_thresh`` -> 0, else
      -1 (unknown; the 205 grey of map_saver's images). An alpha channel is averaged in with
      the colour channels, as map_server does in this mode.
    * ``scale``: a pixel that is not opaque -> -1; ``p > occupied_thresh`` -> 100,
      ``p < free_thresh`` -> 0; in between the probability is kept as a value,
      ``rint(100 * (p - free_thresh) / (occupied_thresh - free_thresh))``.
    * ``raw``: the grey level itself is the value: ``0..100`` the occupancy in per cent, above
      100 (255 above all, -1 as a signed byte) unknown; alpha and ``negate`` are ignored (as
      the map_server documentation and nav2_map_server have it).
    """
    values, _, _, res, origin, meta = _cells(path)
    return values, res, origin, meta


def read_ros_map(path, unknown: str = "occupied"):
    """Parse a map_server YAML and its image. Returns (occupancy [H, W] bool with row = y,
    resolution, origin of cell (0, 0)'s centre, the YAML dict).

    The simulated world is binary. A cell is an obstacle where map_server says occupied
    (``p > occupied_thresh``; in ``raw`` mode the value read as ``p = value / 100``) and free
    where it says free (``p < free_thresh``); every other cell (unknown, and in ``scale`` and
    ``raw`` modes a probability between the two thresholds) is not known to be free and
    follows `unknown`: ``"occupied"`` (default: the inside of walls and the outside of the
    mapped area are what is usually unknown, and a robot must not be placed or driven through
    space nobody has seen) or ``"free"``."""
    check_unknown(unknown)
    _, occupied, free, res, origin, meta = _cells(path)
    occ = occupied | (~free & (unknown == "occupied"))
    return occ, res, origin, meta


def _cells(path):
    """(values, occupied, free, resolution, origin, meta), grids with row = y."""
    meta, img_path, res, org, mode, occ_t, free_t, negate = _read_yaml(path)
    grey, alpha, n_colour = _read_image(path, img_path)
    if mode == "raw":
        v = np.rint(grey)
        known = v <= 100
        values = np.where(known, v, -1)
        occupied = known & (v / 100.0 > occ_t)
        free = known & (v / 100.0 < free_t)
    else:
        if mode == "trinary" and alpha is not None:
            grey = (grey * n_colour + alpha) / (n_colour + 1)
        p = grey / 255.0 if negate else (255.0 - grey) / 255.0
        occupied = p > occ_t
        free = p < free_t
        values = np.where(occupied, 100, np.where(free, 0, -1))
        if mode == "scale":
            mid = np.rint(100.0 * (p - free_t) / max(occ_t - free_t, 1e-12))
            values = np.where(values == -1, np.clip(mid, 0, 100), values)
            if alpha is not None:
                opaque = alpha >= 255
                values = np.where(opaque, values, -1)
                occupied, free = occupied & opaque, free & opaque
    flip = np.flipud                                 # image row 0 is the top (largest y)
    origin = (org[0] + res / 2, org[1] + res / 2)    # corner of the image -> centre of cell (0, 0)
    return flip(values.astype(np.int8)), flip(occupied), flip(free), res, origin, meta


def _thresholds(meta, path):
    try:
        occ_t = float(meta.get("occupied_thresh", 0.65))
        free_t = float(meta.get("free_thresh", 0.196))
    except (TypeError, ValueError):
        raise ValueError(f"map file {path}: thresholds and negate must be numbers") from None
    return occ_t, free_t


def _read_yaml(path):
    import yaml
    path = Path(path)
    try:
        meta = yaml.safe_load(path.read_text())
    except yaml.YAMLError as e:
        raise ValueError(f"map file {path}: not valid YAML ({e.__class__.__name__})") from None
    if not isinstance(meta, dict):
        raise ValueError(f"map file {path}: expected a YAML mapping")
    for key in ("image", "resolution", "origin"):
        if key not in meta:
            raise ValueError(f"map file {path}: missing key '{key}'")
    mode = meta.get("mode", "trinary")
    if mode not in ("trinary", "scale", "raw"):
        raise ValueError(f"map file {path}: mode {mode!r} unsupported (trinary, scale or raw)")
    try:
        res = float(meta["resolution"])
    except (TypeError, ValueError):
        raise ValueError(f"map file {path}: resolution must be a number") from None
    if not math.isfinite(res) or res <= 0:
        raise ValueError(f"map file {path}: resolution must be finite and > 0 (got {res})")
    org = meta["origin"]
    try:
        org = [float(v) for v in org]
    except (TypeError, ValueError):
        raise ValueError(f"map file {path}: origin must be [x, y, yaw]") from None
    if len(org) not in (2, 3) or not all(math.isfinite(v) for v in org):
        raise ValueError(f"map file {path}: origin must be finite [x, y, yaw]")
    if len(org) == 3 and abs(org[2]) > 1e-9:
        raise ValueError(f"map file {path}: rotated maps (origin yaw != 0) are not supported")
    occ_t, free_t = _thresholds(meta, path)
    neg = meta.get("negate", 0)
    if isinstance(neg, bool):
        neg = int(neg)
    try:
        negate = int(neg)
    except (TypeError, ValueError):
        raise ValueError(f"map file {path}: thresholds and negate must be numbers") from None
    if negate not in (0, 1):
        raise ValueError(f"map file {path}: negate must be 0 or 1 (got {neg!r})")
    if not (math.isfinite(occ_t) and math.isfinite(free_t) and 0 <= free_t <= occ_t <= 1):
        raise ValueError(f"map file {path}: need 0 <= free_thresh <= occupied_thresh <= 1")
    img_path = Path(str(meta["image"]))
    if not img_path.is_absolute():
        img_path = path.parent / img_path
    if not img_path.exists():
        raise ValueError(f"map file {path}: image {img_path.name} not found")
    return meta, img_path, res, org, mode, occ_t, free_t, negate


def _read_image(path, img_path):
    """Grey level (mean of the colour channels, ``[0, 255]``) ``[H, W]`` of the image, its
    alpha channel (``[0, 255]``; None without one), image row 0 first, and its number of
    colour channels."""
    from PIL import Image, UnidentifiedImageError
    try:
        with Image.open(img_path) as im:
            im.load()
            alpha = None
            n_colour = 1
            if im.mode == "P":
                im = im.convert("RGBA" if "transparency" in im.info else "RGB")
            if im.mode in ("RGB", "RGBA", "LA"):
                a = np.asarray(im, dtype=float)
                if im.mode in ("RGBA", "LA"):
                    alpha = a[..., -1]
                    a = a[..., :-1]
                n_colour = a.shape[-1]
                arr = a.mean(axis=-1)
            elif im.mode in ("L", "1"):
                arr = np.asarray(im.convert("L"), dtype=float)
            elif im.mode in ("I", "I;16", "I;16B", "I;16L"):
                arr = np.asarray(im, dtype=float) * (255.0 / 65535.0)   # 16-bit grey
            elif im.mode == "F":
                arr = np.asarray(im, dtype=float)
            else:
                raise ValueError(f"map file {path}: image mode {im.mode} unsupported")
    except (UnidentifiedImageError, OSError):
        raise ValueError(f"map file {path}: image {img_path.name} is not a readable image") from None
    if arr.ndim != 2 or arr.size == 0:
        raise ValueError(f"map file {path}: image must be a 2-D grey image")
    if not np.all(np.isfinite(arr)):
        raise ValueError(f"map file {path}: image has non-finite values")
    return arr, alpha, n_colour


def write_npz(path, arrays: dict) -> None:
    """Write the `NPZ_KEYS` arrays of one world to an ``.npz`` (atomically)."""
    buf = io.BytesIO()
    np.savez_compressed(buf, **{k: np.asarray(arrays[k]) for k in NPZ_KEYS},
                        format=np.asarray("atcm-jax-world-1"))
    write_bytes(path, buf.getvalue())


def write_ros_map(path, values, resolution: float, origin=(0.0, 0.0), start=None, goal=None,
                  extra: dict | None = None) -> None:
    """Write map_server values (``[H, W]``, row = y: 100 occupied, 0 free, -1 unknown; a bool
    grid is taken as occupied / free) as a trinary ROS map: ``path`` (``.yaml``) and its
    ``.pgm`` (0 occupied, 254 free, 205 unknown, as map_saver writes them). `origin`: the
    lower-left corner of the map (the YAML's origin). Optional ``start``/``goal`` keys and
    `extra` YAML keys. Written atomically."""
    import yaml
    path = Path(path)
    v = np.asarray(values)
    if v.dtype == np.bool_:
        v = np.where(v, 100, 0)
    if v.ndim != 2 or v.size == 0:
        raise ValueError("write_ros_map: values must be a 2-D grid")
    img = np.where(v >= 100, 0, np.where(v == 0, 254, 205)).astype(np.uint8)[::-1]
    h, w = v.shape
    meta = {"image": path.with_suffix(".pgm").name, "resolution": float(resolution),
            "origin": [float(origin[0]), float(origin[1]), 0.0], "negate": 0,
            "occupied_thresh": 0.65, "free_thresh": 0.196, "mode": "trinary"}
    if start is not None:
        meta["start"] = [float(x) for x in start]
    if goal is not None:
        meta["goal"] = [float(x) for x in goal]
    meta.update(extra or {})
    write_bytes(path.with_suffix(".pgm"), f"P5\n{w} {h}\n255\n".encode()
                + np.ascontiguousarray(img).tobytes())
    write_bytes(path, yaml.safe_dump(meta, sort_keys=False).encode())


def _read_npz(path) -> dict:
    try:
        with np.load(path, allow_pickle=False) as z:
            missing = [k for k in NPZ_KEYS if k not in z]
            d = {k: z[k] for k in NPZ_KEYS if k in z}
    except Exception as e:  # not a zip, pickled objects (numpy raises a ValueError), ...
        raise ValueError(f"map file {path}: unreadable .npz ({e.__class__.__name__})") from None
    if missing:
        raise ValueError(f"map file {path}: not an atcm-jax world (missing {missing[0]})")
    return d
