"""`atcm-jax compare RUN_A RUN_B`: two evaluate runs of the same worlds, episode by episode."""
from __future__ import annotations

from .common import add_common
from .scenario import table

__all__ = ["add_parsers", "cmd_compare", "format_compare"]


def cmd_compare(args) -> dict:
    from ..compare import compare
    return compare(args.run_a, args.run_b, out=args.out, bins=args.bins)


def _pct(p):
    return "-" if p is None else f"{100 * p:.1f}%"


def _num(x, fmt="{:.2f}"):
    return "-" if x is None else fmt.format(x)


def format_compare(r: dict) -> str:
    a, b = r["a"], r["b"]
    lines = [f"A: {a['planner']}  ({a['store']})", f"B: {b['planner']}  ({b['store']})",
             f"{r['paired']} paired feasible episodes", ""]
    rows = []
    for what, p_key in (("success", "mcnemar_p"), ("collision", "collision_mcnemar_p")):
        lo, hi = r[f"{what}_diff_ci95"]
        d = r[f"{what}_discordant"]
        rows.append([what, _pct(r[f"{what}_rate_a"]), _pct(r[f"{what}_rate_b"]),
                     f"{100 * r[f'{what}_diff']:+.1f} pp",
                     f"[{100 * lo:+.1f}, {100 * hi:+.1f}]", f"{d['a_only']}/{d['b_only']}",
                     f"{r[p_key]:.3g}"])
    lines += table(["outcome", "A", "B", "B - A", "95 % CI", "only A/only B", "McNemar p"], rows)
    s = r["both_solved"]
    lines += ["", f"on the {s['episodes']} episodes both solve:"]
    rows = []
    for col, name in (("time_to_goal_s", "time to goal (s)"), ("path_ratio", "path ratio")):
        ci = s[f"{col}_diff_ci95"]
        rows.append([name, _num(s[f"{col}_a"]), _num(s[f"{col}_b"]),
                     _num(s[f"{col}_diff"], "{:+.2f}"),
                     "-" if ci is None else f"[{ci[0]:+.2f}, {ci[1]:+.2f}]"])
    lines += table(["", "A", "B", "B - A", "95 % CI"], rows)
    pa, pb = r["perception"]["a"], r["perception"]["b"]
    lines += ["", "perception (paired episodes):"]
    lines += table(["", "A", "B"], [
        ["label accuracy", _num(pa["label_accuracy"], "{:.4f}"),
         _num(pb["label_accuracy"], "{:.4f}")],
        ["detection rate", _num(pa["detection_rate"], "{:.3f}"),
         _num(pb["detection_rate"], "{:.3f}")],
        ["motion estimates", pa["motion_estimates"], pb["motion_estimates"]],
        ["mean speed error (m/s)", _num(pa["mean_speed_error_mps"], "{:.3f}"),
         _num(pb["mean_speed_error_mps"], "{:.3f}")],
        ["mean heading error (deg)", _num(pa["mean_heading_error_deg"], "{:.1f}"),
         _num(pb["mean_heading_error_deg"], "{:.1f}")]])
    for key, name in (("by_density", "static density"),
                      ("by_obstacle_speed", "obstacle speed (m/s)")):
        if r[key]:
            lines += ["", f"success by {name}:"]
            lines += table([name, "episodes", "A", "B"],
                           [[f"{x['lo']:.2f}-{x['hi']:.2f}", x["n"], _pct(x["a_success_rate"]),
                             _pct(x["b_success_rate"])] for x in r[key]])
    if r.get("figure"):
        lines += ["", f"figure: {r['figure']}"]
    return "\n".join(lines)


def add_parsers(sub) -> None:
    c = sub.add_parser("compare", help="compare two evaluate runs of the same worlds and seeds "
                                       "episode by episode")
    c.add_argument("run_a", help="run A: an evaluate --out folder or a results .sqlite")
    c.add_argument("run_b", help="run B: likewise")
    c.add_argument("--out", help="folder for compare.png")
    c.add_argument("--bins", type=int, default=3,
                   help="difficulty bins (equal counts) for density and obstacle speed "
                        "(default 3)")
    add_common(c)
    c.set_defaults(func=cmd_compare, text=format_compare)
