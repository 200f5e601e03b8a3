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


def _host_devices_for_batch_work():
    """On a CPU, give XLA one host device per core (unless XLA_FLAGS already sets a count), so
    that `evaluate` shards its batch over all cores: 56 -> 70 episodes/s at the default batch
    on 2 cores (README, "Statistical evaluation"). Must run before JAX starts its backend."""
    flags = os.environ.get("XLA_FLAGS", "")
    platforms = os.environ.get("JAX_PLATFORMS", "")
    if "xla_force_host_platform_device_count" in flags or (platforms and "cpu" not in platforms):
        return
    n = len(os.sched_getaffinity(0)) if hasattr(os, "sched_getaffinity") else os.cpu_count()
    if n and n > 1:
        os.environ["XLA_FLAGS"] = f"{flags} --xla_force_host_platform_device_count={n}".strip()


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


def _parse_floats(text, n, name):
    try:
        vals = [float(v) for v in text.split(",")]
    except ValueError:
        raise UsageError(f"--{name}: expected {n} comma-separated numbers (got {text!r})") from None
    if len(vals) != n:
        raise UsageError(f"--{name}: expected {n} comma-separated numbers (got {text!r})")
    return vals


def cmd_scenario(args) -> dict:
    import io

    import jax
    import numpy as np

    from .maps import SCENARIOS, paper_world
    from .plot import animate_episode, plot_episode
    from .scenario import run_episode
    from .world import World, atomic_write_bytes
    params = _load_params(args)
    start = _parse_floats(args.start, 3, "start") if args.start else None
    goal = _parse_floats(args.goal, 2, "goal") if args.goal else None
    if args.name in SCENARIOS:
        world = paper_world(args.name, params)
        if start is not None or goal is not None:
            world = World.from_grid(np.asarray(world.occupancy), float(world.resolution),
                                    np.asarray(world.origin), start or np.asarray(world.start),
                                    goal or np.asarray(world.goal), world.dynamic_list(),
                                    max_dynamic=world.max_dynamic)
        name = args.name
    else:
        path = Path(args.name)
        if not path.exists():
            raise UsageError(f"scenario: {args.name!r} is neither {', '.join(SCENARIOS)} nor a "
                             "map file")
        world = World.load(path, start=start, goal=goal, max_dynamic=params.max_dynamic)
        name = path.stem
    if args.steps is not None and args.steps < 1:
        raise UsageError("--steps: must be >= 1")
    final, traj, summary = run_episode(world, params, jax.random.PRNGKey(args.seed),
                                       num_steps=args.steps)
    summary["scenario"] = name
    out = Path(args.out)
    out.mkdir(parents=True, exist_ok=True)
    fig = plot_episode(world, traj, summary, params, out / f"scenario_{name}.png",
                       title=f"ATCM, {name}: {summary['outcome']} in {summary['time_s']:.1f} s")
    files = {"figure": str(fig)}
    if args.gif or (args.gif is None and name == "mixed"):
        files["animation"] = str(animate_episode(world, traj, params, out / f"scenario_{name}.gif"))
    buf = io.BytesIO()
    n = summary["steps"]
    np.savez_compressed(buf, **{k: np.asarray(v)[:n] for k, v in traj.items()
                                if k in ("t", "pose", "sub_target", "window_center", "action",
                                         "scenario", "threat_truth", "label", "center", "mask",
                                         "velocity")})
    atomic_write_bytes(out / f"{name}_trajectory.npz", buf.getvalue())
    files["trajectory"] = str(out / f"{name}_trajectory.npz")
    summary["files"] = files
    atomic_write_bytes(out / f"{name}.json", (json.dumps(summary, indent=1) + "\n").encode())
    return summary


def build_parser() -> argparse.ArgumentParser:
    p = _Parser(prog="atcm-jax", description="JAX batch simulator of the ATCM obstacle-avoidance system")
    sub = p.add_subparsers(dest="command", parser_class=_Parser)
    d = sub.add_parser("scan-demo", help="scan a built-in paper map and draw beams and hits")
    d.add_argument("--map", default="static", choices=["static", "dynamic", "mixed"])
    d.add_argument("--out", default="figures", help="output folder (default figures/)")
    _common(d)
    d.set_defaults(func=cmd_scan_demo)
    sc = sub.add_parser("scenario", help="run a paper experiment (static, dynamic, mixed) or a map file")
    sc.add_argument("name", help="static, dynamic, mixed, or a .yaml / .npz map file")
    sc.add_argument("--out", default="figures", help="output folder (default figures/)")
    sc.add_argument("--start", help="X,Y,THETA: override the start pose")
    sc.add_argument("--goal", help="X,Y: override the goal")
    sc.add_argument("--steps", type=int, help="number of control steps (default max_steps)")
    sc.add_argument("--gif", dest="gif", action="store_true", default=None,
                    help="also write an animation (default: only for mixed)")
    sc.add_argument("--no-gif", dest="gif", action="store_false")
    _common(sc)
    sc.set_defaults(func=cmd_scenario)
    from .evaluate import add_parsers as _add_evaluate   # evaluate, merge (issue 5)
    _add_evaluate(sub, _common)
    from .tune import add_parser as _add_tune            # tune (issue 6)
    _add_tune(sub, _common)
    from .bench import add_parser as _add_bench          # bench (issue 7)
    _add_bench(sub, _common)
    return p


def _check_out_folder(out: Path, what: str) -> None:
    """An output folder must be a folder or creatable as one: a file in its place used to
    surface, after the run, as a FileExistsError traceback (exit 1)."""
    for q in (out, *out.parents):
        if q.exists():
            if not q.is_dir():
                raise UsageError(f"{what}: {q} exists and is not a folder")
            return


def main(argv=None) -> int:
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
            _check_out_folder(out, what)
        if args.command == "evaluate":
            _host_devices_for_batch_work()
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
