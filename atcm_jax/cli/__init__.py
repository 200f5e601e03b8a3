"""The `atcm-jax` command line (INTERFACE.md).

Every command takes --json (one JSON object as the last line of stdout), --seed and --params.
Bad arguments or files: exit code 2 and one line on stderr naming the problem. This package is
the only place that parses arguments, draws progress bars, formats the terminal view and picks
exit codes; the library below it raises ValueError and never imports it.
"""
from __future__ import annotations

import json
import sys
from pathlib import Path

from . import bench, compare, evaluate, scenario, tune
from .common import (UsageError, Parser, check_out_folder, enable_compilation_cache,
                     host_devices_for_batch_work)

__all__ = ["main", "build_parser", "UsageError"]


def build_parser() -> Parser:
    p = Parser(prog="atcm-jax",
               description="JAX batch simulator of the ATCM obstacle-avoidance system")
    sub = p.add_subparsers(dest="command", parser_class=Parser)
    for module in (scenario, evaluate, compare, tune, bench):
        module.add_parsers(sub)
    return p


def _default_text(result: dict) -> str:
    return "\n".join(f"{k}: {v}" for k, v in result.items())


def main(argv=None) -> int:
    """Run one command. Returns the exit code: 0, 2 (bad input: one line on stderr) or 130."""
    parser = build_parser()
    try:
        args = parser.parse_args(argv)
        if not getattr(args, "func", None):
            raise UsageError("a command is required (try --help)")
        if getattr(args, "out", None):       # a folder (merge: a folder or a .sqlite file)
            out, what = Path(args.out), "--out"
            if args.command == "merge":
                what = "merge: OUT"
                out = out.parent if out.suffix.lower() in (".sqlite", ".db") else out
            check_out_folder(out, what)
        if args.command == "evaluate":
            host_devices_for_batch_work()
        enable_compilation_cache()
        result = args.func(args)
    except (UsageError, ValueError) as e:
        print(f"atcm-jax: error: {str(e).splitlines()[0]}", file=sys.stderr)
        return 2
    except KeyboardInterrupt:
        print("atcm-jax: interrupted", file=sys.stderr)
        return 130
    if args.json:
        print(json.dumps(result))
    else:
        print(getattr(args, "text", _default_text)(result))
    return 0


if __name__ == "__main__":
    sys.exit(main())
