"""Figures (matplotlib, Agg). Every figure is written atomically (temp file + rename)."""
from __future__ import annotations

import os
import tempfile
from pathlib import Path

import numpy as np

__all__ = ["save_figure", "draw_world", "plot_scan"]


def _plt():
    import matplotlib
    matplotlib.use("Agg")
    import matplotlib.pyplot as plt
    return plt


def save_figure(fig, path) -> Path:
    path = Path(path)
    path.parent.mkdir(parents=True, exist_ok=True)
    fd, tmp = tempfile.mkstemp(dir=path.parent, prefix="." + path.stem + ".", suffix=path.suffix)
    os.close(fd)
    try:
        fig.savefig(tmp, dpi=120, bbox_inches="tight")
        os.replace(tmp, path)
    finally:
        if os.path.exists(tmp):
            os.unlink(tmp)
        _plt().close(fig)
    return path


def draw_world(ax, world, t: float = 0.0, cmap="Greys"):
    """Occupancy grid (cells centred on origin + i*r) and the dynamic obstacles at time t."""
    import matplotlib.patches as mpatches
    occ = np.asarray(world.occupancy)
    r = float(world.resolution)
    ox, oy = (float(v) for v in np.asarray(world.origin))
    h, w = occ.shape
    ext = (ox - r / 2, ox + (w - 0.5) * r, oy - r / 2, oy + (h - 0.5) * r)
    ax.imshow(occ, origin="lower", extent=ext, cmap=cmap, vmin=0, vmax=1.4, interpolation="nearest")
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
    plt = _plt()
    from .geometry import beam_angles
    fig, ax = plt.subplots(figsize=(6.4, 6.4))
    draw_world(ax, world, t)
    x, y, th = (float(v) for v in np.asarray(pose))
    ang = th + np.asarray(beam_angles(params), float)
    rng = np.asarray(scan.ranges, float)
    hit = np.asarray(scan.hit)
    rmax = params.scan_cells * float(world.resolution)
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
