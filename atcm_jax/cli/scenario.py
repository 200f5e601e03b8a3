"""`atcm-jax scenario` (a paper experiment or a map file) and `atcm-jax scan-demo`."""
from __future__ import annotations

import io
from pathlib import Path

from .common import UsageError, add_common, add_planner_option, load_params, parse_numbers

__all__ = ["add_parsers", "cmd_scenario", "cmd_scan_demo", "format_scenario"]


def cmd_scan_demo(args) -> dict:
    import jax
    import numpy as np

    from ..maps import paper_world
    from ..plot import plot_scan
    from ..scan import scan
    params = load_params(args)
    world = paper_world(args.map, params)
    s = scan(world, world.start, 0.0, params, key=jax.random.PRNGKey(args.seed))
    out = Path(args.out)
    fig = plot_scan(world, world.start, s, params, out / "scan_demo.png",
                    title=f"atcm-jax scan of the built-in '{args.map}' map")
    rng = np.asarray(s.ranges)
    fin = np.isfinite(rng)
    return {"command": "scan-demo", "map": args.map, "figure": str(fig),
            "n_beams": int(rng.size), "n_returns": int(fin.sum()),
            "n_dropped": int(np.isnan(rng).sum()),
            "min_range_m": float(rng[fin].min()) if fin.any() else None}


def _world(args, params):
    import numpy as np

    from ..maps import SCENARIOS, paper_world
    from ..world import World
    start = parse_numbers(args.start, "start", (3,)) if args.start else None
    goal = parse_numbers(args.goal, "goal", (2,)) if args.goal else None
    if args.name in SCENARIOS:
        world = paper_world(args.name, params)
        if start is not None or goal is not None:
            world = World.from_grid(np.asarray(world.occupancy), float(world.resolution),
                                    np.asarray(world.origin), start or np.asarray(world.start),
                                    goal or np.asarray(world.goal), world.dynamic_list(),
                                    max_dynamic=world.max_dynamic)
        return world, args.name
    path = Path(args.name)
    if not path.exists():
        raise UsageError(f"scenario: {args.name!r} is neither {', '.join(SCENARIOS)} nor a "
                         "map file")
    return World.load(path, start=start, goal=goal, max_dynamic=params.max_dynamic,
                      unknown=args.unknown), path.stem


#: trajectory fields kept in NAME_trajectory.npz
_TRAJ_KEYS = ("t", "pose", "sub_target", "window_center", "action", "scenario", "threat_truth",
              "label", "center", "mask", "velocity")


def cmd_scenario(args) -> dict:
    import json

    import jax
    import numpy as np

    from ..atomic import write_bytes, write_text
    from ..planners import get_planner
    from ..plot import animate_episode, plot_episode, plot_trajectory
    from ..scenario import run_episode, run_planner_episode
    params = load_params(args)
    planner = get_planner(args.planner)
    world, name = _world(args, params)
    if args.steps is not None and args.steps < 1:
        raise UsageError("--steps: must be >= 1")
    key = jax.random.PRNGKey(args.seed)
    out = Path(args.out)
    if planner is None:
        final, traj, summary = run_episode(world, params, key, num_steps=args.steps)
        world = world.delayed(final.dyn_wait)   # drawn as the episode met it (spawn_hold)
        summary["scenario"] = name
        fig = plot_episode(world, traj, summary, params, out / f"scenario_{name}.png",
                           title=f"ATCM, {name}: {summary['outcome']} in "
                                 f"{summary['time_s']:.1f} s")
        keep = {k: v for k, v in traj.items() if k in _TRAJ_KEYS}
    else:
        final, traj, summary = run_planner_episode(world, planner, planner.params, params,
                                                   key, num_steps=args.steps)
        world = world.delayed(final.sim.dyn_wait)
        summary["scenario"] = name
        fig = plot_trajectory(world, traj, summary, out / f"scenario_{name}_{planner.name}.png",
                              title=f"{planner.name}, {name}: {summary['outcome']} in "
                                    f"{summary['time_s']:.1f} s")
        keep = {"t": traj.t, "pose": traj.pose, "new_pose": traj.new_pose, "v": traj.v,
                "omega": traj.omega}
        name = f"{name}_{planner.name}"
    summary["planner"] = args.planner
    files = {"figure": str(fig)}
    if planner is None and (args.gif or (args.gif is None and name == "mixed")):
        files["animation"] = str(animate_episode(world, traj, params, out / f"scenario_{name}.gif"))
    buf = io.BytesIO()
    n = summary["steps"]
    np.savez_compressed(buf, **{k: np.asarray(v)[:n] for k, v in keep.items()})
    write_bytes(out / f"{name}_trajectory.npz", buf.getvalue())
    files["trajectory"] = str(out / f"{name}_trajectory.npz")
    summary["files"] = files
    write_text(out / f"{name}.json", json.dumps(summary, indent=1) + "\n")
    return summary


# ------------------------------------------------------------------ terminal output --------
def table(header: list[str], rows: list[list], indent: str = "  ") -> list[str]:
    """Rows as an aligned plain-text table (numbers right-aligned)."""
    cells = [[("" if v is None else str(v)) for v in r] for r in rows]
    width = [max([len(h)] + [len(r[i]) for r in cells]) for i, h in enumerate(header)]
    right = [bool(cells) and all(_numeric(r[i]) for r in cells if r[i])
             for i in range(len(header))]

    def line(vals):
        return indent + "  ".join(v.rjust(w) if r else v.ljust(w)
                                  for v, w, r in zip(vals, width, right)).rstrip()

    return [line(header), indent + "  ".join("-" * w for w in width)] + [line(r) for r in cells]


def _numeric(text: str) -> bool:
    try:
        float(text.rstrip("%°"))
        return True
    except ValueError:
        return False


def format_scenario(s: dict) -> str:
    """The terminal view of a `scenario` summary: outcome line, events and detections as small
    tables, and where the files went. The full record is the --json output."""
    lines = [f"{s.get('scenario', 'scenario')}: {s['outcome']} in {s['time_s']:.1f} s "
             f"({s['steps']} steps), path {s['path_length_m']:.2f} m, "
             f"minimum clearance {s['min_clearance_m']:.2f} m"]
    counts = s.get("action_counts") or {}
    if counts:
        lines.append(f"windows {s.get('windows')}, actions: "
                     + ", ".join(f"{k} {v}" for k, v in counts.items()))
    events = s.get("events") or []
    if events:
        lines += ["", "events (one per change of action):"]
        lines += table(["t (s)", "scenario", "action", "obstacle"],
                       [[f"{e['t']:.1f}", e["scenario"], e["action"], e.get("obstacle") or "-"]
                        for e in events])
    det = s.get("detections") or []
    lines += [""]
    if det:
        lines += ["detections (median over the frames tracked as dynamic; truth beside):"]
        rows = []
        for d in det:
            true_v = d.get("true_speed_mps")
            err = (f"{100 * (d['speed_mps'] - true_v) / true_v:+.0f}%"
                   if true_v else None)
            rows.append([d["obstacle"], f"{d['speed_mps']:.3f}",
                         None if true_v is None else f"{true_v:.3f}", err,
                         f"{d['heading_deg']:.1f}",
                         None if d.get("true_heading_deg") is None
                         else f"{d['true_heading_deg']:.1f}", d["first_step"]])
        lines += table(["obstacle", "speed m/s", "true", "error", "heading °", "true",
                        "first step"], rows)
    else:
        lines += ["detections: none"]
    files = s.get("files") or {}
    if files:
        lines += ["", "files:"] + [f"  {k:<10} {v}" for k, v in files.items()]
    return "\n".join(lines)


def add_parsers(sub) -> None:
    d = sub.add_parser("scan-demo", help="scan a built-in paper map and draw beams and hits")
    d.add_argument("--map", default="static", choices=["static", "dynamic", "mixed"])
    d.add_argument("--out", default="figures", help="output folder (default figures/)")
    add_common(d)
    d.set_defaults(func=cmd_scan_demo)
    sc = sub.add_parser("scenario", help="run a paper experiment (static, dynamic, mixed) or "
                                         "a map file")
    sc.add_argument("name", help="static, dynamic, mixed, or a .yaml / .npz map file")
    sc.add_argument("--out", default="figures", help="output folder (default figures/)")
    sc.add_argument("--start", help="X,Y,THETA: override the start pose")
    sc.add_argument("--goal", help="X,Y: override the goal")
    sc.add_argument("--steps", type=int, help="number of control steps (default max_steps)")
    sc.add_argument("--gif", dest="gif", action="store_true", default=None,
                    help="also write an animation (default: only for mixed)")
    sc.add_argument("--no-gif", dest="gif", action="store_false")
    add_planner_option(sc)
    sc.add_argument("--unknown", choices=["occupied", "free"], default="occupied",
                    help="what the unknown cells of a ROS map are (default occupied)")
    add_common(sc)
    sc.set_defaults(func=cmd_scenario, text=format_scenario)
