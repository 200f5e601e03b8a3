"""Paired comparison of two `evaluate` runs of the same worlds and seeds (`atcm-jax compare`).

Episode i of a seed has the same world in both runs, so the runs are compared outcome by
outcome, on the episodes stored in both whose worlds are feasible:

* success difference ``b - a`` with Newcombe's score interval for paired proportions (his
  method 10: Wilson intervals of the two rates combined with the phi correlation of the
  pairs), and the exact two-sided McNemar p-value on the discordant pairs;
* time to goal and path ratio on the episodes both runs solve (mean of each, mean paired
  difference with a normal 95 % interval);
* rates of both runs by world difficulty (static density, mean dynamic-obstacle speed), in
  bins of equal counts;
* one figure, side by side.

Runs of different world sources, generator options, seeds or step budgets are refused, and so
is a pair of runs whose stored world descriptors (feasibility, shortest path, start-goal
distance, density, obstacles) differ for an episode: their worlds are not the same.
"""
from __future__ import annotations

import json
import math
from pathlib import Path

import numpy as np

from .evaluate import Z95, mcnemar_exact, summarize, wilson
from .store import Store, store_paths

__all__ = ["compare", "perception_figures", "paired_difference_ci", "load_run",
           "WORLD_COLUMNS"]

#: per-episode columns that describe the world itself: equal in two runs of the same worlds
WORLD_COLUMNS = ("feasible", "shortest_m", "start_goal_m", "density", "n_dynamic",
                 "mean_obstacle_speed")
#: run fields that must agree
_SAME = ("world_source", "world_kwargs", "seed", "num_steps")


def paired_difference_ci(n11: int, n10: int, n01: int, n00: int, z: float = Z95):
    """Newcombe's (1998, method 10) interval for ``p_b - p_a`` of paired binary outcomes.

    Args:
      n11: pairs where both succeed; n10: a succeeds, b fails; n01: a fails, b succeeds;
      n00: both fail.
    Returns:
      ``(difference, lo, hi)``; NaNs without pairs.
    """
    n = n11 + n10 + n01 + n00
    if n == 0:
        return math.nan, math.nan, math.nan
    pa, pb = (n11 + n10) / n, (n11 + n01) / n
    la, ua = wilson(n11 + n10, n, z)
    lb, ub = wilson(n11 + n01, n, z)
    den = (n11 + n10) * (n01 + n00) * (n11 + n01) * (n10 + n00)
    phi = (n11 * n00 - n10 * n01) / math.sqrt(den) if den > 0 else 0.0
    d = pb - pa
    lo = d - math.sqrt(max((pb - lb) ** 2 - 2 * phi * (pb - lb) * (ua - pa) + (ua - pa) ** 2, 0))
    hi = d + math.sqrt(max((ub - pb) ** 2 - 2 * phi * (ub - pb) * (pa - la) + (pa - la) ** 2, 0))
    return d, max(-1.0, lo), min(1.0, hi)


def load_run(path) -> tuple[str, dict, dict]:
    """``(store file, run info, {episode: record})`` of one run: a ``.sqlite`` file or a folder
    with ``results.sqlite`` (merge a multi-process run first)."""
    files = store_paths(path)
    if len(files) > 1 or files[0].name.startswith("results.p"):
        raise ValueError(f"compare: {path} holds the stores of several processes; "
                         "`atcm-jax merge` them first")
    with Store.open(files[0], readonly=True) as st:
        return str(files[0]), st.run_info(), {r["episode"]: r for r in st.records()}


def _mean_ci(x):
    x = np.asarray(x, float)
    if len(x) == 0:
        return None, None
    if len(x) == 1:
        return float(x[0]), None
    half = Z95 * x.std(ddof=1) / math.sqrt(len(x))
    return float(x.mean()), [float(x.mean() - half), float(x.mean() + half)]


def _run_label(info: dict) -> dict:
    params = json.loads(info["params"]) if isinstance(info["params"], str) else info["params"]
    return {"planner": info.get("planner") or params.get("planner", "atcm"),
            "params": params}


def _check_same_run(ia: dict, ib: dict, a, b) -> None:
    for k in _SAME:
        va, vb = ia[k], ib[k]
        if k == "world_kwargs":
            va, vb = (json.loads(v) if isinstance(v, str) else v for v in (va, vb))
        if va != vb:
            raise ValueError(f"compare: {a} and {b} are not runs of the same worlds: {k} "
                             f"differs ({va!r} vs {vb!r})")


def _check_same_worlds(ra: dict, rb: dict, episodes) -> None:
    for i in episodes:
        for c in WORLD_COLUMNS:
            va, vb = ra[i][c], rb[i][c]
            same = (va is None and vb is None) or (
                va is not None and vb is not None and math.isclose(va, vb, rel_tol=1e-5,
                                                                   abs_tol=1e-6))
            if not same:
                raise ValueError(f"compare: episode {i} has another world in the two runs "
                                 f"({c}: {va!r} vs {vb!r}); they were generated with "
                                 "different parameters")


def _bins(x, n_bins: int):
    x = np.asarray(x, float)
    ok = np.isfinite(x)
    if ok.sum() < n_bins:
        return None
    edges = np.unique(np.quantile(x[ok], np.linspace(0, 1, n_bins + 1)))
    return edges if len(edges) > 1 else None


def _by_difficulty(ra, rb, episodes, column, n_bins: int) -> list[dict]:
    x = [np.nan if ra[i][column] is None else ra[i][column] for i in episodes]
    edges = _bins(x, n_bins)
    if edges is None:
        return []
    rows = []
    x = np.asarray(x, float)
    for j, (lo, hi) in enumerate(zip(edges[:-1], edges[1:])):
        last = j == len(edges) - 2
        sel = [i for i, v in zip(episodes, x) if lo <= v and (v < hi or (last and v <= hi))]
        row = {"lo": float(lo), "hi": float(hi), "n": len(sel)}
        for side, r in (("a", ra), ("b", rb)):
            k = sum(r[i]["outcome"] == "success" for i in sel)
            row[f"{side}_success_rate"] = k / len(sel) if sel else None
            row[f"{side}_success_ci95"] = list(wilson(k, len(sel)))
        rows.append(row)
    return rows


def compare(run_a, run_b, out=None, bins: int = 3, figure: bool = True) -> dict:
    """Compare two runs episode by episode.

    Args:
      run_a, run_b: each a results store (``.sqlite``) or an `evaluate` ``--out`` folder.
      out: a folder for the figure ``compare.png`` (None: no figure).
      bins: difficulty bins (equal counts) for the rates by density and obstacle speed.
      figure: draw the figure (with `out`).
    Returns:
      dict with ``paired`` (feasible episodes stored in both), ``a`` and ``b`` (each run's
      summary, planner and parameters), ``success_diff`` (b - a), ``success_diff_ci95``,
      ``mcnemar_p`` (exact), ``discordant`` ({a_only, b_only}), the same for collisions,
      ``both_solved`` with time to goal and path ratio, ``by_density`` and
      ``by_obstacle_speed``, and ``figure``. Raises ValueError for runs of different worlds
      or seeds, or without a common feasible episode.
    """
    if isinstance(bins, bool) or not isinstance(bins, int) or bins < 1:
        raise ValueError(f"compare: bins must be an integer >= 1 (got {bins!r})")
    fa, ia, ra = load_run(run_a)
    fb, ib, rb = load_run(run_b)
    _check_same_run(ia, ib, run_a, run_b)
    common = sorted(set(ra) & set(rb))
    _check_same_worlds(ra, rb, common)
    eps = [i for i in common if ra[i]["feasible"]]
    if not eps:
        raise ValueError(f"compare: {run_a} and {run_b} have no feasible episode in common")
    res = {"paired": len(eps), "a": {"store": fa, **_run_label(ia), "summary": summarize(fa)},
           "b": {"store": fb, **_run_label(ib), "summary": summarize(fb)}}
    for what in ("success", "collision"):
        sa = np.array([ra[i]["outcome"] == what for i in eps])
        sb = np.array([rb[i]["outcome"] == what for i in eps])
        n11, n10 = int(np.sum(sa & sb)), int(np.sum(sa & ~sb))
        n01, n00 = int(np.sum(~sa & sb)), int(np.sum(~sa & ~sb))
        d, lo, hi = paired_difference_ci(n11, n10, n01, n00)
        res[f"{what}_rate_a"], res[f"{what}_rate_b"] = float(sa.mean()), float(sb.mean())
        res[f"{what}_diff"], res[f"{what}_diff_ci95"] = d, [lo, hi]
        res[f"{what}_mcnemar_p" if what != "success" else "mcnemar_p"] = mcnemar_exact(n10, n01)
        res[f"{what}_discordant"] = {"a_only": n10, "b_only": n01}
    both = [i for i in eps if ra[i]["outcome"] == "success" and rb[i]["outcome"] == "success"]
    solved = {"episodes": len(both)}
    for col in ("time_to_goal_s", "path_ratio"):
        xa = [ra[i][col] for i in both if ra[i][col] is not None and rb[i][col] is not None]
        xb = [rb[i][col] for i in both if ra[i][col] is not None and rb[i][col] is not None]
        solved[f"{col}_a"] = _mean_ci(xa)[0]
        solved[f"{col}_b"] = _mean_ci(xb)[0]
        m, ci = _mean_ci(np.subtract(xb, xa))
        solved[f"{col}_diff"], solved[f"{col}_diff_ci95"] = m, ci
    res["both_solved"] = solved
    res["perception"] = {side: perception_figures(r, eps) for side, r in (("a", ra), ("b", rb))}
    res["by_density"] = _by_difficulty(ra, rb, eps, "density", bins)
    res["by_obstacle_speed"] = _by_difficulty(ra, rb, eps, "mean_obstacle_speed", bins)
    res["figure"] = None
    if out is not None and figure:
        res["figure"] = str(plot_compare(res, Path(out) / "compare.png"))
    return res


def perception_figures(records: dict, episodes) -> dict:
    """Label accuracy, detection rate and the pooled mean speed / heading errors of the
    motion estimates over `episodes` of one run (as `evaluate.summarize`, on these episodes)."""
    rs = [records[i] for i in episodes]
    n_cl = sum(r["n_clusters"] or 0 for r in rs)
    n_dyn = sum(r["n_dynamic"] or 0 for r in rs)
    n_mo = sum(r["motion_count"] or 0 for r in rs)
    se = sum((r["speed_err_mps"] or 0.0) * (r["motion_count"] or 0) for r in rs)
    he = sum((r["heading_err_deg"] or 0.0) * (r["motion_count"] or 0) for r in rs)
    return {"label_accuracy": sum(r["n_correct"] or 0 for r in rs) / n_cl if n_cl else None,
            "detection_rate": sum(r["n_detected"] or 0 for r in rs) / n_dyn if n_dyn else None,
            "motion_estimates": n_mo,
            "mean_speed_error_mps": se / n_mo if n_mo else None,
            "mean_heading_error_deg": he / n_mo if n_mo else None}


def plot_compare(res: dict, path) -> Path:
    """Outcome rates of both runs on the paired episodes (left) and success against density
    and obstacle speed (middle, right), Wilson 95 % error bars."""
    from .plot import pyplot, save_figure
    plt = pyplot()
    fig, axes = plt.subplots(1, 3, figsize=(13, 3.8))
    names = {s: f"{s.upper()}: {res[s]['planner']}" for s in ("a", "b")}
    n = res["paired"]
    ax = axes[0]
    for j, side in enumerate(("a", "b")):
        rates, errs = [], [[], []]
        for o in ("success", "collision"):
            p = res[f"{o}_rate_{side}"]
            lo, hi = wilson(int(round(p * n)), n)
            rates.append(p)
            errs[0].append(p - lo)
            errs[1].append(hi - p)
        ax.bar(np.arange(2) + (j - 0.5) * 0.38, rates, 0.38, yerr=errs, capsize=3,
               label=names[side])
    ax.set_xticks([0, 1], ["success", "collision"])
    ax.set_ylim(0, 1)
    ax.set_title(f"{n} paired episodes; success b - a = {res['success_diff']:+.3f}\n"
                 f"95 % [{res['success_diff_ci95'][0]:+.3f}, {res['success_diff_ci95'][1]:+.3f}]"
                 f", McNemar p = {res['mcnemar_p']:.3g}", fontsize=9)
    ax.legend(fontsize=8)
    for ax, key, label in ((axes[1], "by_density", "static density"),
                           (axes[2], "by_obstacle_speed", "mean obstacle speed (m/s)")):
        rows = res[key]
        for side, mk in (("a", "o-"), ("b", "s--")):
            if not rows:
                continue
            x = [(r["lo"] + r["hi"]) / 2 for r in rows]
            y = [r[f"{side}_success_rate"] for r in rows]
            lo = [yy - r[f"{side}_success_ci95"][0] for yy, r in zip(y, rows)]
            hi = [r[f"{side}_success_ci95"][1] - yy for yy, r in zip(y, rows)]
            ax.errorbar(x, y, yerr=[lo, hi], fmt=mk, capsize=3, label=names[side])
        ax.set_xlabel(label)
        ax.set_ylabel("success rate")
        ax.set_ylim(0, 1)
        ax.grid(alpha=0.3)
        if not rows:
            ax.text(0.5, 0.5, "no data", ha="center", transform=ax.transAxes)
    fig.tight_layout()
    return save_figure(fig, path)
