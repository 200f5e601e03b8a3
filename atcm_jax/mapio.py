"""World files: ROS map_server maps (YAML + PGM/PNG) and `.npz` batches of one world.

ROS conventions (map_server): ``origin`` is the pose of the *lower-left corner* of the image,
image row 0 is the top of the map (largest y), ``p = (255 - v) / 255`` (or ``v / 255`` with
``negate: 1``) is the occupancy probability; ``p > occupied_thresh`` is occupied,
``p < free_thresh`` free, anything between unknown. Unknown cells are taken as occupied: a
robot must not plan or be placed through space nobody has seen.

This module knows file formats only: it reads and writes plain arrays and dicts and never
builds a `World` (`World.load` / `World.save` hand off to it, and validate what it reads).
"""
from __future__ import annotations

import io
import json
import math
from pathlib import Path

import numpy as np

from .atomic import write_bytes

__all__ = ["read_world_file", "write_npz", "write_ros_map", "read_ros_map", "NPZ_KEYS"]

NPZ_KEYS = ("occupancy", "origin", "resolution", "start", "goal", "dyn_mask", "dyn_kind",
            "dyn_size", "dyn_pos", "dyn_vel", "dyn_t_on", "dyn_t_off")


def read_world_file(path):
    """Read a world file without building a `World`.

    Args:
      path: a ROS map_server ``.yaml`` (with its image) or an ``.npz`` written by `write_npz`.
    Returns:
      ``("npz", arrays)``: the `NPZ_KEYS` arrays, unvalidated; or ``("ros", (occupancy,
      resolution, origin, meta))`` as `read_ros_map` returns them.
    Raises ValueError starting with ``map file PATH`` for a missing, unreadable or foreign file.
    """
    path = Path(path)
    if not path.exists():
        raise ValueError(f"map file {path}: does not exist")
    suffix = path.suffix.lower()
    if suffix == ".npz":
        return "npz", _read_npz(path)
    if suffix in (".yaml", ".yml"):
        return "ros", read_ros_map(path)
    raise ValueError(f"map file {path}: unsupported type {suffix!r} (use .yaml or .npz)")


def read_ros_map(path):
    """Parse a map_server YAML and its image. Returns (occupancy [H, W] bool with row = y,
    resolution, origin of cell (0, 0)'s centre, the YAML dict)."""
    import yaml
    from PIL import Image, UnidentifiedImageError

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
    try:
        occ_t = float(meta.get("occupied_thresh", 0.65))
        free_t = float(meta.get("free_thresh", 0.196))
        negate = int(meta.get("negate", 0))
    except (TypeError, ValueError):
        raise ValueError(f"map file {path}: thresholds and negate must be numbers") from None
    if not (0 <= free_t <= occ_t <= 1):
        raise ValueError(f"map file {path}: need 0 <= free_thresh <= occupied_thresh <= 1")
    img_path = Path(str(meta["image"]))
    if not img_path.is_absolute():
        img_path = path.parent / img_path
    if not img_path.exists():
        raise ValueError(f"map file {path}: image {img_path.name} not found")
    try:
        with Image.open(img_path) as im:
            im.load()
            if im.mode in ("RGB", "RGBA", "LA", "P"):
                arr = np.asarray(im.convert("RGB"), dtype=float).mean(axis=-1)
            elif im.mode in ("L", "I", "I;16", "F", "1"):
                arr = np.asarray(im, dtype=float)
                if im.mode == "1":
                    arr = arr * 255.0
            else:
                raise ValueError(f"map file {path}: image mode {im.mode} unsupported")
    except (UnidentifiedImageError, OSError):
        raise ValueError(f"map file {path}: image {img_path.name} is not a readable image") from None
    if arr.ndim != 2 or arr.size == 0:
        raise ValueError(f"map file {path}: image must be a 2-D grey image")
    if not np.all(np.isfinite(arr)):
        raise ValueError(f"map file {path}: image has non-finite values")
    if mode == "raw":
        occ = arr > occ_t * 100.0
        unknown = np.zeros_like(occ)
    else:
        p = arr / 255.0 if negate else (255.0 - arr) / 255.0
        occ = p > occ_t
        unknown = ~occ & ~(p < free_t)
    occ = np.flipud(occ | unknown)          # image row 0 is the top (largest y)
    origin = (org[0] + res / 2, org[1] + res / 2)  # corner of the image -> centre of cell (0, 0)
    return occ, res, origin, meta


def write_npz(path, arrays: dict) -> None:
    """Write the `NPZ_KEYS` arrays of one world to an ``.npz`` (atomically)."""
    buf = io.BytesIO()
    np.savez_compressed(buf, **{k: np.asarray(arrays[k]) for k in NPZ_KEYS},
                        format=np.asarray("atcm-jax-world-1"))
    write_bytes(path, buf.getvalue())


def write_ros_map(path, occupancy, resolution: float, origin, start, goal,
                  dynamic: list) -> None:
    """Write a ROS map_server map: ``path`` (YAML) and its ``.pgm`` beside it, trinary, with the
    atcm-jax extra keys ``start``, ``goal`` and ``dynamic`` (a list of `World.from_grid`
    dicts). `origin` is the centre of cell (0, 0), as in `World`. Both files atomically."""
    import yaml
    path = Path(path)
    occ = np.asarray(occupancy)
    h, w = occ.shape
    img = np.where(np.flipud(occ), 0, 254).astype(np.uint8)
    pgm = f"P5\n{w} {h}\n255\n".encode() + img.tobytes()
    r = float(resolution)
    org = np.asarray(origin, float)
    meta = {
        "image": path.with_suffix(".pgm").name,
        "resolution": r,
        "origin": [float(org[0] - r / 2), float(org[1] - r / 2), 0.0],
        "negate": 0, "occupied_thresh": 0.65, "free_thresh": 0.196, "mode": "trinary",
        "start": [float(v) for v in np.asarray(start)],
        "goal": [float(v) for v in np.asarray(goal)],
    }
    if dynamic:
        meta["dynamic"] = json.loads(json.dumps(dynamic).replace("Infinity", '".inf"'))
        for d in meta["dynamic"]:
            if d.get("t_off") == ".inf":
                del d["t_off"]
    write_bytes(path.with_suffix(".pgm"), pgm)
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
