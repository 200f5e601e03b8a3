"""Markdown tables of `perception_causes.py` results (for docs/perception.md).

    PYTHONPATH=$PWD python benchmarks/perception_report.py TAG [TAG ...]

TAG names ``benchmarks/results/perception_causes_TAG.json``.
"""
from __future__ import annotations

import json
import sys
from pathlib import Path

sys.path.insert(0, str(Path(__file__).resolve().parent.parent))
from atcm_jax.perception_causes import cause_table, confusion_table  # noqa: E402

RES = Path(__file__).resolve().parent / "results"


def report(tag: str) -> str:
    d = json.loads((RES / f"perception_causes_{tag}.json").read_text())
    head = (f"### `{tag}`: Params{' .paper()' if d.get('paper') else '()'} + "
            f"`{json.dumps(d['params_set'])}`")
    out = [head, ""]
    if "random" in d:
        r = d["random"]
        lat = r["latency_s"]
        out.append(cause_table(r["causes"], f"random worlds, seed {d['seed']}, "
                                            f"{d['episodes']} episodes x {d['steps']} steps"))
        out += ["", f"label accuracy {r['label_accuracy']:.4f}; motion estimates "
                f"{r['motion_count']}; mean speed error {r['mean_speed_error_mps']:.4f} m/s; "
                f"mean heading error {r['mean_heading_error_deg']:.2f} deg; first-detection "
                f"latency (s) median {lat['median']}, quartiles {lat['p25']:.2f} / "
                f"{lat['p75']:.2f}, p90 {lat['p90']:.2f} (n = {lat['n']}); outcomes "
                f"{r.get('outcome_counts', '-')}", ""]
        if "hist" in lat:
            edges = lat["hist_edges_s"]
            bins = [f"{a:g}-{b:g}" for a, b in zip(edges, edges[1:])] + [f">= {edges[-1]:g}"]
            out += ["first-detection latency (s): " + ", ".join(
                f"{b}: {n}" for b, n in zip(bins, lat["hist"])), ""]
        if "label_confusion" in r:
            out += [confusion_table(r["label_confusion"], "labels by truth"), ""]
        if r.get("moving_by_past"):
            mp = r["moving_by_past"]
            out += ["moving obstacles by whether seen T earlier: " + "; ".join(
                f"{k}: " + ", ".join(f"{lab} {n}" for lab, n in v.items())
                for k, v in mp.items())
                + f"; label accuracy against the labels Fig. 4 can give "
                f"{r['label_accuracy_fig4']:.4f}", ""]
    out += ["| named case | obstacle | true speed (m/s) / heading (deg) | frames dynamic | "
            "mean speed (m/s) | mean rel. speed err | mean heading err (deg) | "
            "frames within 15 % / 10 deg |", "|---|---|---|---:|---:|---:|---:|---:|"]
    f = lambda v, n: "-" if v is None else f"{v:.{n}f}"  # noqa: E731
    for name, c in d["cases"].items():
        for o in c["obstacles"]:
            out.append(f"| {name} | {o['kind']} {o['obstacle']} | {o['true_speed']:.2f} / "
                       f"{o['true_heading_deg']:.0f} | {o['frames_dynamic']} | "
                       f"{f(o['mean_speed'], 3)} | {f(o['mean_rel_speed_err'], 3)} | "
                       f"{f(o['mean_heading_err_deg'], 1)} | {f(o['frac_within'], 2)} |")
    return "\n".join(out)


if __name__ == "__main__":
    print("\n\n".join(report(t) for t in sys.argv[1:]))
