"""`atcm-jax evaluate` (many episodes into a results store) and `atcm-jax merge`."""
from __future__ import annotations

import os
from pathlib import Path

from .common import (UsageError, add_common, add_planner_option, load_params, parse_numbers,
                     progress_bar)

__all__ = ["add_parsers", "cmd_evaluate", "cmd_merge"]


def _range(text, name, integer=False) -> tuple:
    """V or LO,HI -> (lo, hi)."""
    vals = parse_numbers(text, name, (1, 2), integer=integer, what="a number or LO,HI")
    return tuple(vals * 2 if len(vals) == 1 else vals)


def _init_distributed(args):
    import jax
    coord = args.coordinator or os.environ.get("ATCM_COORDINATOR")
    if not coord and not args.distributed:
        return
    kw = {}
    if coord:
        nproc = args.num_processes or os.environ.get("ATCM_NUM_PROCESSES")
        pid = args.process_id if args.process_id is not None else os.environ.get("ATCM_PROCESS_ID")
        if nproc is None or pid is None:
            raise UsageError("--coordinator needs --num-processes and --process-id (or "
                             "ATCM_NUM_PROCESSES and ATCM_PROCESS_ID)")
        kw = dict(coordinator_address=coord, num_processes=int(nproc), process_id=int(pid))
    try:
        jax.distributed.initialize(**kw)
    except Exception as e:
        raise UsageError(f"jax.distributed: cannot initialise ({str(e).splitlines()[0]})") \
            from None


def cmd_evaluate(args) -> dict:
    from ..evaluate import evaluate, write_plots
    for name, lo in (("episodes", 1), ("batch", 1), ("steps", 1)):
        v = getattr(args, name)
        if v is not None and v < lo:
            raise UsageError(f"--{name}: must be >= {lo} (got {v})")
    if args.resume and not args.out:
        raise UsageError("--resume: needs --out DIR (the store to complete)")
    if args.plots and not args.out:
        raise UsageError("--plots: needs --out DIR")
    if args.worlds != "random" and not Path(args.worlds).exists():
        raise UsageError(f"--worlds: {args.worlds} does not exist")
    params = load_params(args)
    kw = {}
    if args.density is not None:
        kw["density"] = _range(args.density, "density")
    if args.speed is not None:
        kw["speed"] = _range(args.speed, "speed")
    if args.dynamic is not None:
        kw["n_dynamic"] = _range(args.dynamic, "dynamic", integer=True)
    if kw and args.worlds != "random":
        raise UsageError("--density/--speed/--dynamic apply only to --worlds random")
    if args.family is not None and args.worlds != "random":
        raise UsageError("--family: applies to random worlds (not with --worlds PATH)")
    if args.pairs is not None and (args.worlds == "random" or args.pairs < 1):
        raise UsageError("--pairs: needs --worlds DIR of ROS maps and a count >= 1")
    _init_distributed(args)
    bar = progress_bar(args, 0)          # its total: this process's share of the episodes
    try:
        res = evaluate(args.episodes, params=params, batch=args.batch, worlds=args.worlds,
                       seed=args.seed, out=args.out, resume=args.resume, progress=bar,
                       num_steps=args.steps, engine=args.engine, devices=args.devices,
                       planner=args.planner, family=args.family, pairs=args.pairs,
                       unknown=args.unknown, min_dist=args.min_dist, **kw)
    finally:
        if bar is not None:
            bar.close()
    if args.plots:
        res["figures"] = write_plots(res["store"], args.out)
    res.pop("records", None)
    return res


def cmd_merge(args) -> dict:
    from ..evaluate import summarize
    from ..store import merge, store_paths
    out = merge(args.out, args.inputs)
    res = summarize(out)
    res.update(out=str(out), inputs=[str(p) for i in args.inputs for p in store_paths(i)],
               episodes_per_s=None)
    return res


def add_parsers(sub) -> None:
    e = sub.add_parser("evaluate", help="run many episodes, store every record, summarise")
    e.add_argument("--episodes", type=int, required=True, help="number of episodes N")
    e.add_argument("--batch", type=int, default=256, help="episodes in flight (default 256)")
    e.add_argument("--worlds", default="random",
                   help="random (default), a directory of ROS .yaml maps, or an .npz world set")
    e.add_argument("--out", help="folder of results.sqlite (and --plots figures)")
    e.add_argument("--resume", action="store_true", help="complete the run stored in --out")
    e.add_argument("--plots", action="store_true", help="write figures into --out")
    e.add_argument("--steps", type=int, help="control steps per episode (default max_steps)")
    e.add_argument("--density", help="random worlds: static density, D or LO,HI (0.05,0.2)")
    e.add_argument("--speed", help="random worlds: obstacle speed m/s, V or LO,HI (0.2,0.8)")
    e.add_argument("--dynamic", help="random worlds: dynamic obstacles, N or LO,HI (0,4)")
    e.add_argument("--family", help="random-world family: rectangles (the default generator), "
                                    "clutter (BARN-style cellular-automaton fields), headon "
                                    "(a mover dead on the robot's line)")
    e.add_argument("--pairs", type=int,
                   help="maps without start/goal: N random feasible start/goal pairs each")
    e.add_argument("--min-dist", type=float, dest="min_dist",
                   help="with --pairs: least start-goal distance in m (default a quarter of "
                        "the map's diagonal)")
    e.add_argument("--unknown", choices=["occupied", "free"], default="occupied",
                   help="what the unknown cells of ROS maps are (default occupied)")
    add_planner_option(e)
    e.add_argument("--engine", choices=["stream", "batch"], default="stream",
                   help="stream (refill slots as episodes end; default) or batch")
    e.add_argument("--devices", type=int, help="use the first N local devices (default all)")
    e.add_argument("--distributed", action="store_true",
                   help="jax.distributed.initialize() with auto-detection (SLURM, ...)")
    e.add_argument("--coordinator", help="HOST:PORT of process 0 (env ATCM_COORDINATOR)")
    e.add_argument("--num-processes", type=int, help="processes in the run")
    e.add_argument("--process-id", type=int, help="this process's index")
    add_common(e)
    e.set_defaults(func=cmd_evaluate)
    m = sub.add_parser("merge", help="combine the stores of one run into OUT")
    m.add_argument("out", help="output folder (OUT/results.sqlite) or .sqlite file")
    m.add_argument("inputs", nargs="+", help="stores: .sqlite files or folders")
    add_common(m)
    m.set_defaults(func=cmd_merge)
