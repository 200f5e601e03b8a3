"""Atomic file writes: the one place that writes a result file.

A result is written to a temporary file in the destination's folder and moved into place with
`os.replace`, so a reader (or a crash, Ctrl-C, ``kill -9``) sees the old file or the new one,
never half of one. Every writer in the package (figures, trajectories, world files, tuned
parameters, merged stores, benchmark results) goes through here.
"""
from __future__ import annotations

import contextlib
import json
import os
import tempfile
from pathlib import Path

__all__ = ["atomic_path", "write_bytes", "write_text", "write_json"]


def _umask() -> int:
    mask = os.umask(0)
    os.umask(mask)
    return mask


@contextlib.contextmanager
def atomic_path(path, suffix: str | None = None, create: bool = True):
    """Yield a temporary path beside `path`; on a clean exit move it onto `path`.

    Args:
      path: the destination file; its folder is created if missing.
      suffix: the temporary file's suffix (default: `path`'s own, so that writers that pick
        a format by extension, such as matplotlib, see the right one).
      create: create the temporary file (mode of a normal file); False leaves the name free
        for writers that refuse an existing file (SQLite).
    Yields:
      the temporary path (str). On an exception it is removed and `path` is untouched.
    """
    path = Path(path)
    path.parent.mkdir(parents=True, exist_ok=True)
    fd, tmp = tempfile.mkstemp(dir=path.parent, prefix="." + path.name + ".",
                               suffix=path.suffix + ".tmp" if suffix is None else suffix)
    os.close(fd)
    if not create:
        os.unlink(tmp)
    try:
        yield tmp
        if os.path.exists(tmp):
            os.chmod(tmp, 0o666 & ~_umask())   # mkstemp makes 0600: give a normal file's mode
        os.replace(tmp, path)
    finally:
        if os.path.exists(tmp):
            os.unlink(tmp)


def write_bytes(path, data: bytes) -> None:
    """Write `data` to `path` atomically."""
    with atomic_path(path) as tmp:
        with open(tmp, "wb") as fh:
            fh.write(data)


def write_text(path, text: str) -> None:
    """Write `text` (UTF-8) to `path` atomically."""
    write_bytes(path, text.encode())


def write_json(path, obj, indent: int | None = 1) -> None:
    """Write `obj` as JSON (one trailing newline) to `path` atomically."""
    write_text(path, json.dumps(obj, indent=indent) + "\n")
