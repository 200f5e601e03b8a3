"""Shared benchmark plumbing: machine/version record, timing, atomic JSON output."""
from __future__ import annotations

import json


def machine_info() -> dict:
    from atcm_jax.bench import machine_info as info
    return info()


def time_compiled(fn, *args, repeats: int = 7, min_time: float = 0.0) -> dict:
    """Median wall time of `fn(*args)` (already compiled), with block_until_ready."""
    from atcm_jax.bench import timed
    return timed(fn, *args, repeats=repeats, min_time=min_time)


def write_json(path, obj) -> None:
    """`obj` as indented JSON, written atomically (`atcm_jax.atomic`)."""
    from atcm_jax.atomic import write_text
    write_text(path, json.dumps(obj, indent=2))
