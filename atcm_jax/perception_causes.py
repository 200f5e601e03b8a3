"""Why a motion estimate is wrong: each dynamic cluster on a moving obstacle attributed to one
cause, from a recorded trajectory and the world's ground truth. Host-side NumPy.

For a cluster k labelled DYNAMIC at step i whose majority truth is moving obstacle o, the
Eq. 12 partner is slot ``assoc[i, k]`` of the scan ``lag = round(T / dt)`` steps earlier.
Causes, in this order (the first that applies):

* ``association: other obstacle`` - the partner's truth is another dynamic obstacle;
* ``association: static`` - the partner's truth is static cells (a wall);
* ``split / occlusion`` - obstacle o is in more than one cluster in either scan, or the
  cluster and its partner differ in size by more than `SIZE_RATIO` (part of the obstacle was
  hidden or out of range in one of them; size is points x range, the visible width);
* ``centre bias`` - one whole cluster each time on the right partner: what remains is the
  centre's slide over the obstacle (Eq. 6's polar mean of the visible arc of a disc moves as
  the bearing changes; a box shows other faces), split by obstacle kind.

For every estimate the velocity error ``e = v_est - v_true`` is also split into the part the
centres explain, ``((c_i - x_i) - (c_{i-lag} - x_{i-lag})) / T`` (c: the cluster centre,
x: the true centre; the bias), and lag, ``(x_i - x_{i-lag}) / T - v_true`` (what a
finite-difference estimate misses when the obstacle's velocity changes; 0 for the constant
velocities of the built-in worlds).
"""
from __future__ import annotations

import math

import numpy as np

__all__ = ["CAUSES", "SIZE_RATIO", "attribute", "summarize_causes", "cause_table",
           "first_detection_latency", "TRUTH_CLASSES", "label_confusion", "merge_confusion",
           "confusion_table", "moving_by_past", "fig4_accuracy", "BUCKETS", "FIRST_SEEN",
           "mover_buckets", "bucket_table"]

CAUSES = ("association: other obstacle", "association: static", "split / occlusion",
          "centre bias (disc)", "centre bias (box)")
#: cluster / partner point-count ratio beyond which the pair counts as occluded
SIZE_RATIO = 1.5
_DYNAMIC = 2


def wrap_angle_np(a):
    return (a + np.pi) % (2 * np.pi) - np.pi


def _moving(world: dict):
    """bool ``[D]``: the world's obstacles that are used and move."""
    vel = np.asarray(world["dyn_vel"], float)
    return np.asarray(world["dyn_mask"], bool) & (np.hypot(vel[:, 0], vel[:, 1]) > 1e-6)


def _range(pose, c):
    return math.hypot(float(c[0]) - float(pose[0]), float(c[1]) - float(pose[1]))


def attribute(rec: dict, world: dict, lag: int, T: float) -> list[dict]:
    """One episode. `rec`: NumPy arrays with a leading step axis ``[S]``: ``t [S]``,
    ``active [S]``, ``pose [S, 3]``, ``mask, label, truth, assoc, n_points [S, K]``, ``center, velocity
    [S, K, 2]``. `world`: ``dyn_mask [D]``, ``dyn_kind [D]``, ``dyn_pos, dyn_vel [D, 2]``,
    ``dyn_t_on [D]`` (one world). Returns one dict per estimate: step, slot, obstacle, kind,
    cause, speed_err, heading_err (rad), bias (m/s, |bias part|), lag_err (m/s)."""
    S, K = rec["mask"].shape
    vel = np.asarray(world["dyn_vel"], float)
    speed = np.hypot(vel[:, 0], vel[:, 1])
    moving = _moving(world)
    out = []
    for i in range(lag, S):
        if not rec["active"][i]:
            continue
        j = i - lag
        truth_i, truth_j = rec["truth"][i], rec["truth"][j]
        for k in range(K):
            if not rec["mask"][i][k] or rec["label"][i][k] != _DYNAMIC:
                continue
            o = int(truth_i[k]) - 1
            if o < 0 or not moving[o]:
                continue
            a = int(rec["assoc"][i][k])
            if a < 0:
                continue
            pt = int(truth_j[a])
            n_i = int(np.sum(rec["mask"][i] & (truth_i == o + 1)))
            n_j = int(np.sum(rec["mask"][j] & (truth_j == o + 1)))
            # visible width ~ points x range (beams are equally spaced in angle)
            w_i = rec["n_points"][i][k] * _range(rec["pose"][i], rec["center"][i][k])
            w_j = rec["n_points"][j][a] * _range(rec["pose"][j], rec["center"][j][a])
            ratio = w_i / max(w_j, 1e-9)
            kind = "box" if int(world["dyn_kind"][o]) == 1 else "disc"
            if pt >= 1 and pt != o + 1:
                cause = CAUSES[0]
            elif pt == 0 or pt < 0:
                cause = CAUSES[1]
            elif n_i > 1 or n_j > 1 or not (1 / SIZE_RATIO <= ratio <= SIZE_RATIO):
                cause = CAUSES[2]
            else:
                cause = CAUSES[3] if kind == "disc" else CAUSES[4]
            t_i, t_j = float(rec["t"][i]), float(rec["t"][j])
            x_i = world["dyn_pos"][o] + vel[o] * (t_i - world["dyn_t_on"][o])
            x_j = world["dyn_pos"][o] + vel[o] * (t_j - world["dyn_t_on"][o])
            c_i, c_j = rec["center"][i][k], rec["center"][j][a]
            bias = ((c_i - x_i) - (c_j - x_j)) / T
            lag_err = (x_i - x_j) / T - vel[o]
            v = rec["velocity"][i][k]
            out.append(dict(step=i, slot=k, obstacle=o, kind=kind, cause=cause,
                            speed_err=abs(math.hypot(v[0], v[1]) - speed[o]),
                            heading_err=abs(float(wrap_angle_np(math.atan2(v[1], v[0])
                                                        - math.atan2(vel[o, 1], vel[o, 0])))),
                            bias=float(np.hypot(*bias)), lag_err=float(np.hypot(*lag_err))))
    return out


def summarize_causes(rows: list[dict]) -> dict:
    """Per cause: n, share of the estimates, mean speed error (m/s), mean heading error (deg),
    its contribution to the overall mean errors (sum over the cause / all estimates), mean
    |bias part| and |lag part| (m/s); and the totals."""
    n = len(rows)
    out = {"n_estimates": n, "causes": {}}
    tot_s = sum(r["speed_err"] for r in rows)
    tot_h = sum(r["heading_err"] for r in rows)
    out["mean_speed_error_mps"] = tot_s / n if n else None
    out["mean_heading_error_deg"] = math.degrees(tot_h / n) if n else None
    for c in CAUSES:
        rs = [r for r in rows if r["cause"] == c]
        m = len(rs)
        s = sum(r["speed_err"] for r in rs)
        h = sum(r["heading_err"] for r in rs)
        out["causes"][c] = dict(
            n=m, share=m / n if n else None,
            mean_speed_error_mps=s / m if m else None,
            mean_heading_error_deg=math.degrees(h / m) if m else None,
            speed_error_contribution_mps=s / n if n else None,
            heading_error_contribution_deg=math.degrees(h / n) if n else None,
            mean_bias_mps=sum(r["bias"] for r in rs) / m if m else None,
            mean_lag_mps=sum(r["lag_err"] for r in rs) / m if m else None)
    return out


def cause_table(summary: dict, title: str = "") -> str:
    """A markdown table of `summarize_causes`."""
    def f(v, d):
        return "-" if v is None else f"{v:.{d}f}"
    lines = [f"**{title}**" if title else "",
             "", "| cause | n | share | speed err (m/s) | heading err (deg) | "
             "contrib. speed (m/s) | contrib. heading (deg) | bias part (m/s) | lag part (m/s) |",
             "|---|---:|---:|---:|---:|---:|---:|---:|---:|"]
    for c, v in summary["causes"].items():
        lines.append(f"| {c} | {v['n']} | {f(v['share'], 3)} | {f(v['mean_speed_error_mps'], 3)}"
                     f" | {f(v['mean_heading_error_deg'], 1)} | "
                     f"{f(v['speed_error_contribution_mps'], 3)} | "
                     f"{f(v['heading_error_contribution_deg'], 1)} | {f(v['mean_bias_mps'], 3)}"
                     f" | {f(v['mean_lag_mps'], 3)} |")
    lines.append(f"| **all** | {summary['n_estimates']} | 1 | "
                 f"{f(summary['mean_speed_error_mps'], 3)} | "
                 f"{f(summary['mean_heading_error_deg'], 1)} | | | | |")
    return "\n".join(lines)


def first_detection_latency(rec: dict, world: dict, dt: float) -> list[float]:
    """Per moving obstacle that was in some cluster and later classified dynamic (as
    `State.first_detect`: any of its clusters): seconds from the first step any cluster's truth was it
    to the first step a DYNAMIC cluster's truth was it."""
    moving = _moving(world)
    act = np.asarray(rec["active"], bool)
    out = []
    for o in np.flatnonzero(moving):
        seen = act[:, None] & rec["mask"] & (rec["truth"] == o + 1)
        steps_seen = np.flatnonzero(seen.any(1))
        det = np.flatnonzero((seen & (rec["label"] == _DYNAMIC)).any(1))
        if len(steps_seen) and len(det):
            out.append(float(det[0] - steps_seen[0]) * dt)
    return out


#: the truth classes of `label_confusion`
TRUTH_CLASSES = ("static cells", "still obstacle", "moving obstacle")
_LABELS = ("STATIC", "NEW", "DYNAMIC")


def label_confusion(rec: dict, world: dict) -> dict:
    """One episode's labels by truth class (as `perception_quality`'s accuracy counts them:
    every used slot of every active step): ``{truth class: {label: count}}``. A label is right
    for static cells and still obstacles when STATIC or NEW, for a moving obstacle when
    DYNAMIC."""
    moving = _moving(world)
    act = np.asarray(rec["active"], bool)[:, None]
    used = act & np.asarray(rec["mask"], bool)
    truth = np.asarray(rec["truth"])
    label = np.asarray(rec["label"])
    o = np.clip(truth - 1, 0, len(moving) - 1)
    cls = np.where(truth >= 1, np.where(moving[o], 2, 1), 0)
    out = {}
    for c, name in enumerate(TRUTH_CLASSES):
        m = used & (cls == c)
        out[name] = {lab: int(np.sum(m & (label == li))) for li, lab in enumerate(_LABELS)}
    return out


def moving_by_past(rec: dict, world: dict, lag: int) -> dict:
    """One episode's labels of the clusters on moving obstacles, split by whether the obstacle
    was in some cluster of the comparison scan (the record `lag` steps earlier; none before
    the first `lag` steps): ``{"seen T earlier" | "not seen T earlier": {label: count}}``.
    Where it was not, no comparison cluster is its past: Fig. 4 cannot call it DYNAMIC by
    a right pairing, and NEW is the label it can give (SPEC §4)."""
    moving = _moving(world)
    act = np.asarray(rec["active"], bool)
    mask, truth, label = (np.asarray(rec[k]) for k in ("mask", "truth", "label"))
    out = {"seen T earlier": dict.fromkeys(_LABELS, 0),
           "not seen T earlier": dict.fromkeys(_LABELS, 0)}
    for i in np.flatnonzero(act):
        for k in np.flatnonzero(mask[i]):
            t = int(truth[i][k])
            if t < 1 or not moving[t - 1]:
                continue
            seen = i >= lag and bool(np.any(mask[i - lag] & (truth[i - lag] == t)))
            li = int(label[i][k])
            if 0 <= li < len(_LABELS):
                out["seen T earlier" if seen else "not seen T earlier"][_LABELS[li]] += 1
    return out


#: `mover_buckets`' buckets, in the order they are tested (first match wins)
BUCKETS = ("fewer than 3 points", "moved < theta_delta since the sighting began",
           "sighting < chain_min_age", "centre beyond window_radius - 0.4 m",
           "split (several clusters)", "sighting chain_min_age .. T", "sighting >= T")
#: `mover_buckets`' extra row: the clusters that no labeller that must see motion can call
#: DYNAMIC (motion counted from the mover's first sighting in the episode)
FIRST_SEEN = "first seen: moved < theta_delta or < 3 points"


def mover_buckets(rec: dict, world: dict, centres, params, gap: int = 2) -> dict:
    """One episode's labels of the clusters on moving obstacles, by why a labeller that must
    see motion could or could not call them DYNAMIC (issue 17's ceiling): ``{bucket: {label:
    count}}`` over `BUCKETS`, plus `FIRST_SEEN` (the clusters that no such labeller can call
    DYNAMIC, counting motion from the mover's first sighting in the episode). `centres`: the true centres ``[S, D, 2]`` at each step's time. A
    sighting of a mover begins at a step with a cluster on it after more than `gap` steps with
    none (`Params.chain_gap`)."""
    moving = _moving(world)
    act = np.asarray(rec["active"], bool)
    mask, truth, label = (np.asarray(rec[k]) for k in ("mask", "truth", "label"))
    npts, cen, pose = (np.asarray(rec[k]) for k in ("n_points", "center", "pose"))
    centres = np.asarray(centres, float)
    dt, td = float(params.dt), float(params.theta_delta)
    far = float(params.window_radius) - 0.4
    out = {b: dict.fromkeys(_LABELS, 0) for b in BUCKETS + (FIRST_SEEN,)}
    begun, ever, last = {}, {}, {}
    for i in np.flatnonzero(act):
        on = {int(t) for t in truth[i][mask[i]] if t >= 1 and moving[t - 1]}
        for o in list(begun):
            if o not in on and i - last[o] > gap:
                del begun[o]
        for o in on:
            begun.setdefault(o, i)
            ever.setdefault(o, i)
            last[o] = i
        for k in np.flatnonzero(mask[i]):
            o = int(truth[i][k])
            if o < 1 or not moving[o - 1] or not 0 <= int(label[i][k]) < len(_LABELS):
                continue
            lab = _LABELS[int(label[i][k])]
            z = centres[i, o - 1]
            moved = float(np.hypot(*(z - centres[begun[o], o - 1])))
            moved_ever = float(np.hypot(*(z - centres[ever[o], o - 1])))
            age = (i - begun[o]) * dt
            if npts[i][k] < 3 or moved_ever < td:
                out[FIRST_SEEN][lab] += 1
            if npts[i][k] < 3:
                b = BUCKETS[0]
            elif moved < td:
                b = BUCKETS[1]
            elif age < float(params.chain_min_age):
                b = BUCKETS[2]
            elif float(np.hypot(*(cen[i][k] - pose[i][:2]))) > far:
                b = BUCKETS[3]
            elif int(np.sum(mask[i] & (truth[i] == o))) > 1:
                b = BUCKETS[4]
            elif age < float(params.T):
                b = BUCKETS[5]
            else:
                b = BUCKETS[6]
            out[b][lab] += 1
    return out


def bucket_table(buckets: dict, conf: dict, title: str) -> str:
    """Markdown table of `mover_buckets` (summed), with the static cells of `conf` and the
    ceiling of a labeller that must see motion."""
    lines = [f"### {title}", "", "| bucket | STATIC | NEW | DYNAMIC | clusters |",
             "|---|---:|---:|---:|---:|"]
    for b, c in buckets.items():
        lines.append(f"| {b} | {c['STATIC']} | {c['NEW']} | {c['DYNAMIC']} | "
                     f"{sum(c.values())} |")
    st = conf.get("static cells", dict.fromkeys(_LABELS, 0))
    total = sum(sum(v.values()) for v in conf.values())
    if total and FIRST_SEEN in buckets:
        never = sum(v for k, v in buckets[FIRST_SEEN].items() if k != "DYNAMIC")
        ceiling = 1.0 - (never + st["DYNAMIC"]) / total
        lines += ["", f"{total} clusters; static cells called DYNAMIC {st['DYNAMIC']}; a "
                  f"labeller that must see motion, right everywhere else: at most "
                  f"{ceiling:.4f}"]
    return "\n".join(lines)


def fig4_accuracy(conf: dict, past: dict) -> float | None:
    """Label accuracy against the labels Fig. 4 can give: as `label_confusion`'s, except that
    a cluster on a moving obstacle not seen T earlier (`moving_by_past`) is right when NEW
    (not when DYNAMIC: its partner was another object)."""
    total = sum(sum(v.values()) for v in conf.values())
    if not total:
        return None
    ok = conf["static cells"]["STATIC"] + conf["static cells"]["NEW"] \
        + conf["still obstacle"]["STATIC"] + conf["still obstacle"]["NEW"] \
        + past["seen T earlier"]["DYNAMIC"] + past["not seen T earlier"]["NEW"]
    return ok / total


def merge_confusion(a: dict, b: dict) -> dict:
    """Sum of two `label_confusion` results."""
    if not a:
        return {c: dict(v) for c, v in b.items()}
    return {c: {lab: a[c][lab] + b[c][lab] for lab in a[c]} for c in a}


def confusion_table(conf: dict, title: str = "") -> str:
    """A markdown table of a `label_confusion` sum: counts, and each wrong cell's share of
    all clusters (1 - accuracy is the sum of those shares)."""
    total = sum(sum(v.values()) for v in conf.values())
    lines = [f"**{title}**" if title else "", "",
             "| truth | STATIC | NEW | DYNAMIC | wrong (share of all clusters) |",
             "|---|---:|---:|---:|---:|"]
    for c, v in conf.items():
        wrong = v["DYNAMIC"] if c != "moving obstacle" else v["STATIC"] + v["NEW"]
        lines.append(f"| {c} | {v['STATIC']} | {v['NEW']} | {v['DYNAMIC']} | "
                     f"{wrong / max(total, 1):.4f} |")
    return "\n".join(lines)
