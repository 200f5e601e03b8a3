"""Paired closed-loop comparison of two `perception_causes.py` results of the same seed and
episodes: success and collision rates, exact McNemar p-values, and the perception figures.

    PYTHONPATH=$PWD python benchmarks/perception_paired.py A.json B.json
"""
from __future__ import annotations

import json
import sys
from pathlib import Path

sys.path.insert(0, str(Path(__file__).resolve().parent.parent))
from atcm_jax.compare import mcnemar_exact  # noqa: E402


def paired(a: dict, b: dict) -> dict:
    if (a["seed"], a["episodes"], a["steps"]) != (b["seed"], b["episodes"], b["steps"]):
        raise ValueError("perception_paired: runs of other seeds, episodes or steps")
    oa, ob = a["random"]["outcomes"], b["random"]["outcomes"]
    eps = sorted(set(oa) & set(ob), key=int)
    out = {"paired": len(eps)}
    for what in ("success", "collision"):
        n10 = sum(oa[e] == what and ob[e] != what for e in eps)
        n01 = sum(oa[e] != what and ob[e] == what for e in eps)
        out[what] = {"a": sum(oa[e] == what for e in eps) / len(eps),
                     "b": sum(ob[e] == what for e in eps) / len(eps),
                     "a_only": n10, "b_only": n01, "mcnemar_p": mcnemar_exact(n10, n01)}
    for side, r in (("a", a), ("b", b)):
        rr = r["random"]
        out[f"perception_{side}"] = {k: rr[k] for k in (
            "label_accuracy", "motion_count", "mean_speed_error_mps", "mean_heading_error_deg")}
        out[f"perception_{side}"]["latency_median_s"] = rr["latency_s"]["median"]
    return out


if __name__ == "__main__":
    a, b = (json.load(open(f)) for f in sys.argv[1:3])
    print(json.dumps(paired(a, b), indent=1))
