"""The `atcm-jax` command line (INTERFACE.md).

Every command takes --json (one JSON object as the last line of stdout), --seed and --params.
Bad arguments or files: exit code 2 and one line on stderr naming the problem.
"""
from __future__ import annotations

import argparse
import json
import os
import sys
from pathlib import Path

__all__ = ["main"]


class UsageError(Exception):
    """A bad argument or input file: one line, exit code 2."""


class _Parser(argparse.ArgumentParser):
    def error(self, message):          # one line instead of usage + message
        raise UsageError(message)


def _enable_compilation_cache():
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


def _common(p: argparse.ArgumentParser):
    p.add_argument("--json", action="store_true", help="print one JSON object as the last line")
    p.add_argument("--seed", type=int, default=0, help="PRNG seed (default 0)")
    p.add_argument("--params", metavar="FILE", help="JSON object of Params fields")


def _load_params(args):
    from .params import Params
    if args.params is None:
        return Params()
    return Params.load(args.params)


def cmd_scan_demo(args) -> dict:
    import jax
    from .maps import paper_world
    from .plot import plot_scan
    from .scan import scan
    params = _load_params(args)
    world = paper_world(args.map, params)
    key = jax.random.PRNGKey(args.seed)
    s = scan(world, world.start, 0.0, params, key=key)
    out = Path(args.out)
    out.mkdir(parents=True, exist_ok=True)
    fig = plot_scan(world, world.start, s, params, out / "scan_demo.png",
                    title=f"atcm-jax scan of the built-in '{args.map}' map")
    import numpy as np
    rng = np.asarray(s.ranges)
    fin = np.isfinite(rng)
    return {"command": "scan-demo", "map": args.map, "figure": str(fig),
            "n_beams": int(rng.size), "n_returns": int(fin.sum()),
            "n_dropped": int(np.isnan(rng).sum()),
            "min_range_m": float(rng[fin].min()) if fin.any() else None}


def build_parser() -> argparse.ArgumentParser:
    p = _Parser(prog="atcm-jax", description="JAX batch simulator of the ATCM obstacle-avoidance system")
    sub = p.add_subparsers(dest="command", parser_class=_Parser)
    d = sub.add_parser("scan-demo", help="scan a built-in paper map and draw beams and hits")
    d.add_argument("--map", default="static", choices=["static", "dynamic", "mixed"])
    d.add_argument("--out", default="figures", help="output folder (default figures/)")
    _common(d)
    d.set_defaults(func=cmd_scan_demo)
    return p


def main(argv=None) -> int:
    parser = build_parser()
    try:
        args = parser.parse_args(argv)
        if not getattr(args, "func", None):
            raise UsageError("a command is required (try --help)")
        _enable_compilation_cache()
        result = args.func(args)
    except UsageError as e:
        print(f"atcm-jax: error: {e}", file=sys.stderr)
        return 2
    except ValueError as e:
        print(f"atcm-jax: error: {str(e).splitlines()[0]}", file=sys.stderr)
        return 2
    except KeyboardInterrupt:
        print("atcm-jax: interrupted", file=sys.stderr)
        return 130
    if args.json:
        print(json.dumps(result))
    else:
        for k, v in result.items():
            print(f"{k}: {v}")
    return 0


if __name__ == "__main__":
    sys.exit(main())
