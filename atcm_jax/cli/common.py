"""What every command shares: the usage error, the parser, the common options, number lists,
the progress bar, and the process setup (compilation cache, host devices)."""
from __future__ import annotations

import argparse
import math
import os
import sys
import time
from pathlib import Path

__all__ = ["UsageError", "Parser", "add_common", "add_planner_option", "load_params", "parse_numbers", "ProgressBar",
           "progress_bar", "enable_compilation_cache", "host_devices_for_batch_work",
           "check_out_folder"]


class UsageError(Exception):
    """A bad argument or input file: one line on stderr, exit code 2."""


class Parser(argparse.ArgumentParser):
    def error(self, message):          # one line instead of usage + message
        raise UsageError(message)


def add_common(p: argparse.ArgumentParser) -> None:
    """The options of every command (INTERFACE.md): --json, --seed, --params."""
    p.add_argument("--json", action="store_true", help="print one JSON object as the last line")
    p.add_argument("--seed", type=int, default=0, help="PRNG seed (default 0)")
    p.add_argument("--params", metavar="FILE", help="JSON object of Params fields")


def add_planner_option(p: argparse.ArgumentParser) -> None:
    """--planner atcm|atcm-sim|dwa|MODULE:ATTR (INTERFACE.md)."""
    p.add_argument("--planner", default="atcm",
                   help="atcm (default), atcm-sim (ATCM as a planner run by the simulator: "
                        "the same episodes), dwa, or MODULE:ATTR naming an "
                        "atcm_jax.planners.Planner (docs/planners.md)")


def load_params(args):
    """`Params` of ``--params FILE`` (every field checked), else the defaults."""
    from ..params import Params
    return Params() if args.params is None else Params.load(args.params)


def parse_numbers(text, name: str, counts=(2,), integer: bool = False,
                  positive: bool = False, what: str | None = None) -> list:
    """Parse a comma-separated number list given to ``--name``.

    Args:
      text: e.g. ``"1,2.5,0"``.
      counts: the accepted numbers of values (``(3,)`` for X,Y,THETA; ``(1, 2)`` for V or
        LO,HI).
      integer / positive: the values must be integers / finite and > 0.
      what: how the message names the expected form (default "N comma-separated numbers").
    Returns:
      the list of values. Raises UsageError naming the option.
    """
    form = what or " or ".join(f"{n} comma-separated number{'s' * (n > 1)}" for n in counts)
    try:
        vals = [int(v) if integer else float(v) for v in str(text).split(",")]
    except ValueError:
        raise UsageError(f"--{name}: expected {form} (got {text!r})") from None
    if len(vals) not in counts:
        raise UsageError(f"--{name}: expected {form} (got {text!r})")
    if positive and not all(v > 0 and math.isfinite(v) for v in vals):
        raise UsageError(f"--{name}: expected positive numbers (got {text!r})")
    return vals


class ProgressBar:
    """A one-line progress bar on a terminal stream (stderr by default).

    ``bar(done, total, elapsed_s=None, **info)`` redraws it (at most every 0.2 s, and always
    at the end): ``[####....] 5/10 episodes  2.50 ep/s  ETA 0m02s  key value ...``; the rate
    and ETA need `elapsed_s`. `close` ends the line. It is the callable that `evaluate` and
    `tune` take as ``progress``.
    """

    def __init__(self, total: int, unit: str = "episodes", rate_unit: str = "ep",
                 stream=None, width: int = 28):
        self.total, self.unit, self.rate_unit, self.width = total, unit, rate_unit, width
        self.stream = stream or sys.stderr
        self.last = -math.inf
        self.drawn = False

    def __call__(self, done: int, total: int | None = None, elapsed_s: float | None = None,
                 **info):
        total = self.total if total is None else total
        now = time.perf_counter()
        if done < total and now - self.last < 0.2:
            return
        self.last = now
        frac = done / total if total else 1.0
        fill = int(round(frac * self.width))
        text = f"\r[{'#' * fill}{'.' * (self.width - fill)}] {done}/{total} {self.unit}"
        if elapsed_s is not None:
            rate = done / elapsed_s if elapsed_s > 0 else 0.0
            eta = (total - done) / rate if rate > 0 else math.nan
            eta_s = f"{int(eta // 60)}m{int(eta % 60):02d}s" if math.isfinite(eta) else "--"
            text += f"  {rate:6.2f} {self.rate_unit}/s  ETA {eta_s}"
        for k, v in info.items():
            text += f"  {k} {v}"
        self.stream.write(text + " ")
        self.stream.flush()
        self.drawn = True

    def close(self):
        if self.drawn:
            self.stream.write("\n")
            self.stream.flush()


def progress_bar(args, total: int, **kw) -> ProgressBar | None:
    """A bar for a command's long work: only on a terminal, never with --json."""
    return ProgressBar(total, **kw) if (not args.json and sys.stderr.isatty()) else None


def enable_compilation_cache():
    """Persistent XLA cache in the user's cache folder (ATCM_JAX_CACHE overrides; '' disables)."""
    import jax
    cache = os.environ.get("ATCM_JAX_CACHE")
    if cache is None:
        base = os.environ.get("XDG_CACHE_HOME") or os.path.join(os.path.expanduser("~"), ".cache")
        cache = os.path.join(base, "atcm-jax", "xla")
    if cache:
        try:
            os.makedirs(cache, exist_ok=True)
            jax.config.update("jax_compilation_cache_dir", cache)
            jax.config.update("jax_persistent_cache_min_compile_time_secs", 0.5)
        except OSError:
            pass


def host_devices_for_batch_work():
    """On a CPU, give XLA one host device per core (unless XLA_FLAGS already sets a count), so
    that `evaluate` shards its batch over all cores (docs/evaluation.md). Must run before JAX
    starts its backend."""
    flags = os.environ.get("XLA_FLAGS", "")
    platforms = os.environ.get("JAX_PLATFORMS", "")
    if "xla_force_host_platform_device_count" in flags or (platforms and "cpu" not in platforms):
        return
    n = len(os.sched_getaffinity(0)) if hasattr(os, "sched_getaffinity") else os.cpu_count()
    if n and n > 1:
        os.environ["XLA_FLAGS"] = f"{flags} --xla_force_host_platform_device_count={n}".strip()


def check_out_folder(out: Path, what: str) -> None:
    """An output folder must be a folder or creatable as one (a file in its place would
    surface only after the run, as a traceback)."""
    for q in (out, *out.parents):
        if q.exists():
            if not q.is_dir():
                raise UsageError(f"{what}: {q} exists and is not a folder")
            return
