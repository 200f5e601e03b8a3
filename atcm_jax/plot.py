"""Figures (matplotlib, Agg). Every figure is written atomically (temp file + rename)."""
from __future__ import annotations

import math
from pathlib import Path

import numpy as np

from .atomic import atomic_path

#: a static obstacle (component of the true grid) larger than this is labelled where the robot
#: first saw it, not at its centre
STATIC_LABEL_MAX_CELLS = 400

__all__ = ["pyplot", "save_figure", "map_figsize", "draw_world", "plot_scan", "plot_episode", "plot_trajectory",
           "animate_episode"]


def pyplot():
    """matplotlib.pyplot on the Agg backend (no display needed)."""
    import matplotlib
    matplotlib.use("Agg")
    import matplotlib.pyplot as plt
    return plt


def save_figure(fig, path) -> Path:
    """Write a matplotlib figure to `path` atomically and close it."""
    path = Path(path)
    try:
        with atomic_path(path, suffix=path.suffix) as tmp:
            fig.savefig(tmp, dpi=120, bbox_inches="tight")
    finally:
        pyplot().close(fig)
    return path


#: maps with more cells a side than this are drawn without the cell grid (a real map's 600
#: cells would be a black mesh), and their figures follow the map's aspect
GRID_LINES_MAX_CELLS = 80


def map_figsize(world, base: float = 7.2, widest: float = 14.0) -> tuple[float, float]:
    """Figure size (inches) for a map: square for square maps, up to `widest` across for
    long ones (a 600 x 300-cell map gets 14 x 7.2 in, over 2 pixels a cell at 120 dpi)."""
    h, w = np.asarray(world.occupancy).shape[-2:]
    aspect = w / h
    if aspect >= 1:
        return (min(widest, base * aspect), base)
    return (base, min(widest, base / aspect))


def draw_world(ax, world, t: float = 0.0, cmap="Greys"):
    """Occupancy grid (cells centred on origin + i*r) and the dynamic obstacles at time t."""
    import matplotlib.patches as mpatches
    occ = np.asarray(world.occupancy)
    r = float(world.resolution)
    ox, oy = (float(v) for v in np.asarray(world.origin))
    h, w = occ.shape
    ext = (ox - r / 2, ox + (w - 0.5) * r, oy - r / 2, oy + (h - 0.5) * r)
    ax.imshow(occ, origin="lower", extent=ext, cmap=cmap, vmin=0, vmax=1.4, interpolation="nearest")
    if max(h, w) <= GRID_LINES_MAX_CELLS:
        ax.set_xticks(np.arange(ext[0], ext[1] + 1e-9, r), minor=True)
        ax.set_yticks(np.arange(ext[2], ext[3] + 1e-9, r), minor=True)
        ax.grid(which="minor", color="0.85", lw=0.3)
    centers = np.asarray(world.dyn_centers(t))
    present = np.asarray(world.dyn_present(t))
    for k in np.nonzero(present)[0]:
        cx, cy = centers[k]
        sx, sy = np.asarray(world.dyn_size[k])
        if int(world.dyn_kind[k]) == 0:
            patch = mpatches.Circle((cx, cy), sx, color="tab:orange", alpha=0.7)
        else:
            patch = mpatches.Rectangle((cx - sx, cy - sy), 2 * sx, 2 * sy, color="tab:orange",
                                       alpha=0.7)
        ax.add_patch(patch)
        v = np.asarray(world.dyn_vel[k])
        ax.annotate("", (cx + v[0], cy + v[1]), (cx, cy),
                    arrowprops=dict(arrowstyle="->", color="tab:orange"))
    ax.set_xlim(ext[0], ext[1])
    ax.set_ylim(ext[2], ext[3])
    ax.set_aspect("equal")
    ax.set_xlabel("x (m)")
    ax.set_ylabel("y (m)")


def plot_scan(world, pose, scan, params, path, t: float = 0.0, title: str | None = None):
    """Beams (grey: no return within range), hits (black: static cell, colour: dynamic)."""
    plt = pyplot()
    from .geometry import beam_angles
    fig, ax = plt.subplots(figsize=(6.4, 6.4))
    draw_world(ax, world, t)
    x, y, th = (float(v) for v in np.asarray(pose))
    ang = th + np.asarray(beam_angles(params), float)
    rng = np.asarray(scan.ranges, float)
    hit = np.asarray(scan.hit)
    rmax = params.range_m
    shown = np.where(np.isfinite(rng), rng, rmax)
    ex, ey = x + shown * np.cos(ang), y + shown * np.sin(ang)
    for i in range(0, len(ang), 4):
        ax.plot([x, ex[i]], [y, ey[i]], color="tab:blue" if np.isfinite(rng[i]) else "0.75",
                lw=0.4, alpha=0.6)
    st = hit == 0
    ax.plot(ex[st], ey[st], ".", color="k", ms=3, label="hit: static cell")
    dy = hit > 0
    if dy.any():
        ax.plot(ex[dy], ey[dy], ".", color="tab:red", ms=4, label="hit: dynamic obstacle")
    ax.add_patch(plt.Circle((x, y), rmax, fill=False, ls="--", color="tab:green", lw=0.8))
    ax.add_patch(plt.Circle((x, y), float(params.robot_radius), color="tab:green"))
    ax.plot(*np.asarray(world.goal), "*", color="gold", ms=14, mec="k", label="goal")
    ax.legend(loc="upper left", fontsize=8)
    ax.set_title(title or f"scan: {np.isfinite(rng).sum()} of {len(rng)} beams return")
    return save_figure(fig, path)


def _components(occ):
    """4-connected components of a bool grid: int [H, W], -1 free."""
    lab = np.full(occ.shape, -1, int)
    n = 0
    for iy, ix in zip(*np.nonzero(occ)):
        if lab[iy, ix] >= 0:
            continue
        stack = [(iy, ix)]
        lab[iy, ix] = n
        while stack:
            y, x = stack.pop()
            for dy, dx in ((1, 0), (-1, 0), (0, 1), (0, -1)):
                yy, xx = y + dy, x + dx
                if 0 <= yy < occ.shape[0] and 0 <= xx < occ.shape[1] and occ[yy, xx] \
                        and lab[yy, xx] < 0:
                    lab[yy, xx] = n
                    stack.append((yy, xx))
        n += 1
    return lab, n


def _draw_tracks(ax, world, ts):
    """The dynamic obstacles' true tracks at the times `ts` (dashed); returns their centres
    ``[n, D, 2]``."""
    cent = np.asarray(jax_centers(world, ts))
    pres = np.asarray(jax_present(world, ts))
    for k in range(cent.shape[1]):
        if pres[:, k].any():
            ax.plot(cent[pres[:, k], k, 0], cent[pres[:, k], k, 1], "--", color="tab:orange",
                    lw=0.8, alpha=0.8)
    return cent


def plot_episode(world, traj, summary, params, path, title: str | None = None):
    """Paper-style figure (Figs. 7-9): map, dynamic obstacles' tracks, the windows V1..., the
    trajectory, detected static (S1...) and dynamic (D1...) obstacles with their estimated
    velocities, and predicted collision points O1... (waits and head-on Morphin calls)."""
    plt = pyplot()
    n = int(np.sum(np.asarray(traj.active)))
    fig, ax = plt.subplots(figsize=map_figsize(world))
    draw_world(ax, world, t=-1.0)           # static map only
    r = float(world.resolution)
    org = np.asarray(world.origin, float)
    rw = float(params.window_radius)
    pose = np.asarray(traj.pose[:n])
    # windows
    nw = np.nonzero(np.asarray(traj.new_window[:n]))[0]
    for j, i in enumerate(nw):
        c = np.asarray(traj.window_center[i])
        ax.add_patch(plt.Circle(c, rw, fill=False, ls=":", color="tab:green", lw=0.9))
        ax.text(c[0], c[1] + 0.15, f"V{j + 1}", color="tab:green", fontsize=9, ha="center")
    cent = _draw_tracks(ax, world, np.asarray(traj.t[:n]))    # [n, D, 2]
    # detections
    det = np.asarray(traj.det[:n])
    for d in summary["detections"]:
        k = int(d["obstacle"][1:]) - 1
        i = int(d["first_step"])
        c = cent[i, k]
        ax.plot(*c, "o", color="tab:red", ms=6)
        hd = math.radians(d["heading_deg"])
        ax.annotate("", (c[0] + 0.8 * math.cos(hd), c[1] + 0.8 * math.sin(hd)), c,
                    arrowprops=dict(arrowstyle="->", color="tab:red", lw=1.4))
        ax.text(c[0] + 0.12, c[1] - 0.3,
                f"{d['obstacle']}\n{d['speed_mps'] * 1000:.0f} mm/s\n{d['heading_deg']:.1f}°",
                color="tab:red", fontsize=7)
    del det
    # static obstacles the robot perceived: components of the true grid, numbered in the order
    # the robot first saw a static cluster on them
    occ = np.asarray(world.occupancy)
    lab, ncomp = _components(occ)
    first = {}
    labels, truth, mask = (np.asarray(traj.label[:n]), np.asarray(traj.truth[:n]),
                           np.asarray(traj.mask[:n]))
    centers = np.asarray(traj.center[:n])
    for i in range(n):
        sel = mask[i] & (truth[i] == 0) & (labels[i] != 2)
        for c in centers[i][sel]:
            ix, iy = np.floor((c - org) / r + 0.5).astype(int)
            for dy in (-1, 0, 1):
                for dx in (-1, 0, 1):
                    yy, xx = iy + dy, ix + dx
                    if 0 <= yy < occ.shape[0] and 0 <= xx < occ.shape[1] and lab[yy, xx] >= 0:
                        first.setdefault(lab[yy, xx], i)
    for j, comp in enumerate(sorted(first, key=first.get)):
        iy, ix = np.nonzero(lab == comp)
        at = (org[0] + ix.mean() * r, org[1] + iy.mean() * r)
        if len(ix) > STATIC_LABEL_MAX_CELLS:
            # a real map's walls are one component: label it where the robot first saw it
            i = first[comp]
            sel = mask[i] & (truth[i] == 0) & (labels[i] != 2)
            at = tuple(centers[i][sel][0])
        ax.text(*at, f"S{j + 1}", color="white", fontsize=9, ha="center", va="center",
                weight="bold", bbox=dict(boxstyle="round,pad=0.15", fc="0.3", ec="none"))
    # trajectory, coloured by action
    act = np.asarray(traj.action[:n])
    colours = {0: "tab:blue", 1: "tab:purple", 2: "tab:red", 3: "k"}
    ax.plot(pose[:, 0], pose[:, 1], "-", color="tab:blue", lw=1.2)
    for a, colr in colours.items():
        sel = act == a
        if sel.any() and a != 0:
            ax.plot(pose[sel, 0], pose[sel, 1], ".", color=colr, ms=3,
                    label={1: "wait", 2: "Morphin", 3: "blocked"}[a])
    # predicted collision points: where a wait or a head-on Morphin starts
    k = 0
    for e in summary["events"]:
        if (e["action"] == "wait") or (e["action"] == "morphin" and e["scenario"] in (5, 6)):
            cp = np.asarray(traj.cross_point[e["step"]])
            if e["action"] == "morphin":       # head-on: the predicted meeting point
                cp = predicted_meeting_point(traj, e["step"], params)
            k += 1
            ax.plot(*cp, "x", color="k", ms=9, mew=2)
            ax.text(cp[0] + 0.1, cp[1] + 0.1, f"O{k}", fontsize=9)
    ax.plot(*np.asarray(world.start)[:2], "s", color="tab:green", ms=8, label="start")
    ax.plot(*np.asarray(world.goal), "*", color="gold", ms=15, mec="k", label="target")
    ax.legend(loc="upper left", fontsize=7)
    ax.set_title(title or f"{summary.get('scenario', '')}: {summary['outcome']} in "
                 f"{summary['time_s']:.1f} s")
    return save_figure(fig, path)


def plot_trajectory(world, traj, summary, path, title: str | None = None):
    """A planner's episode (`atcm_jax.sim.SimRecord` trajectory): the map, the dynamic
    obstacles' tracks, the robot's path (dots where it did not translate), start and goal."""
    plt = pyplot()
    n = int(np.sum(np.asarray(traj.active)))
    fig, ax = plt.subplots(figsize=map_figsize(world))
    draw_world(ax, world, t=-1.0)
    _draw_tracks(ax, world, np.asarray(traj.t[:n]))
    pose = np.asarray(traj.new_pose[:n])
    pose = np.concatenate([np.asarray(traj.pose[:1]), pose]) if n else pose
    ax.plot(pose[:, 0], pose[:, 1], "-", color="tab:blue", lw=1.2, label="path")
    still = np.asarray(traj.v[:n]) <= 0
    if still.any():
        ax.plot(pose[1:][still, 0], pose[1:][still, 1], ".", color="k", ms=3,
                label="not translating")
    ax.plot(*np.asarray(world.start)[:2], "s", color="tab:green", ms=8, label="start")
    ax.plot(*np.asarray(world.goal), "*", color="gold", ms=15, mec="k", label="target")
    ax.legend(loc="upper left", fontsize=7)
    ax.set_title(title or f"{summary.get('scenario', '')}: {summary['outcome']} in "
                 f"{summary['time_s']:.1f} s")
    return save_figure(fig, path)


def predicted_meeting_point(traj, i, params):
    """Where robot and threatening obstacle would meet on a head-on course at step i:
    the point between them where the closing distance is consumed in proportion to speeds."""
    k = int(traj.threat[i])
    p = np.asarray(traj.pose[i][:2], float)
    z = np.asarray(traj.center[i][k], float)
    vo = np.linalg.norm(np.asarray(traj.velocity[i][k], float))
    vr = float(params.v_max)
    return p + (z - p) * vr / max(vr + vo, 1e-9)


def jax_centers(world, ts):
    return np.stack([np.asarray(world.dyn_centers(float(t))) for t in ts]) if len(ts) else \
        np.zeros((0, world.max_dynamic, 2))


def jax_present(world, ts):
    return np.stack([np.asarray(world.dyn_present(float(t))) for t in ts]) if len(ts) else \
        np.zeros((0, world.max_dynamic), bool)


def animate_episode(world, traj, params, path, every: int = 2, fps: int = 12):
    """GIF of the run: robot, its window, scan-free view of the true obstacles, the perceived
    clusters coloured by label, and the action."""
    plt = pyplot()
    from matplotlib.animation import FuncAnimation, PillowWriter
    import matplotlib.patches as mpatches
    n = int(np.sum(np.asarray(traj.active)))
    frames = list(range(0, n, every))
    fig, ax = plt.subplots(figsize=(5.5, 5.5))
    r = float(world.resolution)
    rw = float(params.window_radius)
    pose = np.asarray(traj.pose[:n])
    names = ("continue", "wait", "Morphin", "blocked")
    label_col = {0: "k", 1: "tab:cyan", 2: "tab:red"}

    def draw(i):
        ax.clear()
        draw_world(ax, world, t=float(traj.t[i]))
        ax.plot(pose[:i + 1, 0], pose[:i + 1, 1], "-", color="tab:blue", lw=1)
        x, y, th = pose[i]
        ax.add_patch(mpatches.Circle((x, y), float(params.robot_radius), color="tab:green"))
        ax.plot([x, x + 0.4 * math.cos(th)], [y, y + 0.4 * math.sin(th)], "g-")
        c = np.asarray(traj.window_center[i])
        ax.add_patch(mpatches.Circle(c, rw, fill=False, ls=":", color="tab:green"))
        m = np.asarray(traj.mask[i])
        lab = np.asarray(traj.label[i])
        cen = np.asarray(traj.center[i])
        for kk in np.nonzero(m)[0]:
            ax.plot(*cen[kk], "o", ms=3, color=label_col.get(int(lab[kk]), "k"))
        st = np.asarray(traj.sub_target[i])
        ax.plot(*st, "+", color="tab:green", ms=10)
        ax.plot(*np.asarray(world.goal), "*", color="gold", ms=12, mec="k")
        ax.set_title(f"t = {float(traj.t[i]):.1f} s   {names[int(traj.action[i])]}  "
                     f"(scenario {int(traj.scenario[i])})", fontsize=9)

    anim = FuncAnimation(fig, draw, frames=frames)
    path = Path(path)
    try:
        with atomic_path(path, suffix=".gif") as tmp:
            anim.save(tmp, writer=PillowWriter(fps=fps), dpi=70)
    finally:
        plt.close(fig)
    return path
