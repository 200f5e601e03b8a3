"""`atcm-jax bench`: throughput of the scanner and the step, compile time, memory."""
from __future__ import annotations

import json
import sys
from pathlib import Path

from .common import UsageError, add_common, load_params

__all__ = ["add_parsers", "cmd_bench"]


def cmd_bench(args) -> dict:
    from ..atomic import write_text
    from ..bench import DEFAULT_BATCHES, markdown, run_bench
    batches = tuple(args.batch) if args.batch else DEFAULT_BATCHES
    if any(b < 1 for b in batches):
        raise UsageError("--batch: batch sizes must be >= 1")
    params = load_params(args)
    res = run_bench(batches, params=params, quick=args.quick,
                    progress=(lambda m: None) if args.json else
                    (lambda m: print(m, file=sys.stderr, flush=True)))
    if args.out:
        write_text(Path(args.out) / "bench.json", json.dumps(res, indent=1) + "\n")
        if args.markdown:
            write_text(Path(args.markdown), markdown(res))
    keys = ("raycast_mbeams_per_s", "step_robot_steps_per_s", "compile_s",
            "numpy_reference_steps_per_s", "speedup_vs_reference", "speedup_batch", "peak_rss_mb")
    summary = {k: res[k] for k in keys}
    summary["stage_share"] = res["stages"]["share"]
    summary["machine"] = res["machine"]
    return summary


def add_parsers(sub) -> None:
    from ..bench import DEFAULT_BATCHES
    p = sub.add_parser("bench", help="measure throughput (raycast, step, compile, memory)")
    p.add_argument("--batch", type=int, nargs="+", help=f"batch sizes (default {DEFAULT_BATCHES})")
    p.add_argument("--quick", action="store_true", help="small sizes, for a smoke test")
    p.add_argument("--out", help="folder for bench.json")
    p.add_argument("--markdown", help="also write the RESULTS.md table here (with --out)")
    add_common(p)
    p.set_defaults(func=cmd_bench)
