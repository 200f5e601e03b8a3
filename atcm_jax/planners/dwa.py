"""DWA: the dynamic window approach as ROS's dwa_local_planner runs it, batched in JAX.

Per control step, for one robot, on what it perceived (never the true world):

1. **costmap** (costmap_2d): an obstacle layer marks the cell of every scan return and clears
   the cells beams pass through (`window.update_perceived`, every return marked); the
   inflation layer gives each cell the cost of its distance ``d`` to the nearest marked cell
   (centre to centre): 254 on it, 253 within the inscribed radius R, ``252 exp(-k (d - R))``
   up to `inflation_radius`, else 0. Outside the map is lethal.
2. **global plan** (navfn-like, every `replan_steps` steps or when the plan runs into an
   inscribed cell): a wavefront (Dijkstra's potential, 8-connected, no corner cutting) from
   the goal over the cells below the inscribed cost, unknown space counted free; the path
   descends it from the robot's cell (its local part, `local_path` metres of cells). The
   potential is amortised: the next plan's is relaxed `wave_cycles` cycles a step
   (`wave_cycle`, converging to Dijkstra's) and becomes the plan once due and reaching the
   robot.
3. **local plan**: velocity samples ``vx_samples x vth_samples`` in the dynamic window
   ``[v - a dt, v + a dt]`` (acceleration limits, the robot's speed limits), each simulated
   at constant velocity over `sim_time` (`sim_points` Euler steps, as ROS's trajectory
   generator), scored as dwa_local_planner does::

       cost = 0.5 r pdist * path_dist(end) + 0.5 r gdist * goal_dist(end)
            + 0.5 r pdist * path_dist(front)           # alignment (off near the goal)
            + 0.5 r gdist * goal_dist(front, goal')    # goal front
            + occdist * max_k costmap(p_k)

   ``path_dist``: cells from the point to the global path (the polyline through its cells);
   ``goal_dist``: the wavefront's value (navfn's potential, read continuously); ``front``: the point
   `forward_point_distance` ahead of the trajectory's end along its heading, ``goal'`` the
   goal moved as far on along the robot-to-goal direction (dwa_planner.cpp's front global
   plan); the alignment term is dropped within `forward_point_distance` of the goal.
   ``costmap(p_k)`` is the inflation layer at the cell of the trajectory's point k. A
   trajectory on which the robot disc, grown by half the margin, touches a marked cell
   (exact distance to the cells' squares, `footprint_clear`) is illegal. The cheapest legal trajectory's velocity is the
   command.
4. **oscillation suppression** (OscillationCostFunction): a slow turn (``|v| <=
   min_vel_trans``) against the direction of the last slow turn makes the other direction
   illegal until the robot has moved `oscillation_reset_dist` or turned
   `oscillation_reset_angle` from where that happened. As ROS's trajectory generator, no
   sample is slower than both `min_vel_trans` and `min_vel_theta` (never standing still).
5. **recovery** (move_base's rotate recovery): no legal trajectory: turn in place toward the
   global path.

Deviations from ROS, for a fixed-shape batch: the path and goal distances of step 3 are
Euclidean to the path's cells and the wavefront's values (ROS runs two more grid searches per
step); by default the costmap is the map's grid, for both plans (ROS's local costmap is a
rolling window of its own); the plan is amortised (step 2: at most 2 `replan_steps` old).

Fine maps (`DWAParams.plan_resolution`): the global plan (its costmap, potential and path)
runs on cells of ``f x f`` map cells (`coarse_grid`: marked where any map cell is), and the
local plan's costmap and clearance codes on a rolling window of `local_path` metres about the
robot (`local_window`; exact there; the whole map where that is smaller), so that a step's
time and the planner's potentials do not grow with the map's area at its resolution (the
obstacle layer stays the map's grid, a byte a cell).
"""
from __future__ import annotations

import dataclasses
import math

import chex
import jax
import jax.numpy as jnp
import numpy as np

from ..geometry import materialise
from ..motion import segment_point_distance
from ..prediction import STATIC
from ..window import (near_occupied, near_occupied_xy, neighbourhood_codes,
                      update_perceived)
from .base import Planner

__all__ = ["DWAParams", "DWAState", "init", "plan", "point_costs", "inflation_costs",
           "footprint_clear", "oscillation_update",
           "wavefront", "global_plan", "samples", "trajectories", "score", "PLANNER", "LETHAL",
           "INSCRIBED", "coarse_grid", "local_window", "window_half"]

LETHAL, INSCRIBED = 254.0, 253.0


def _static(default, doc):
    return dataclasses.field(default=default, metadata={"static": True, "doc": doc})


def _num(default, doc):
    return dataclasses.field(default=default, metadata={"static": False, "doc": doc})


@dataclasses.dataclass(frozen=True)
class DWAParams:
    """dwa_local_planner's parameters with ROS's defaults, for this robot (its radius, speed
    and yaw-rate limits and control period come from `Params`). Static fields change shapes."""

    vx_samples: int = _static(8, "forward-velocity samples: ROS's 3 span a window of "
                              "+-acc_lim_x/20 Hz (0.06 m/s apart); at dt = 0.2 s the window "
                              "is the whole 0..v_max, which 8 cover as finely")
    vth_samples: int = _static(20, "yaw-rate samples (ROS vth_samples 20)")
    sim_points: int = _static(17, "points per simulated trajectory (0.05 m apart at 0.5 m/s "
                              "over 1.7 s; ROS's sim_granularity 0.025 m suits its 0.05 m "
                              "costmaps)")
    path_cells: int | None = _static(None, "global path kept (cells from the robot's); None: "
                                     "the local part that the scoring reads, "
                                     "`local_cells`")
    inflation_cells: int | None = _static(None, "cells around a point searched for obstacles "
                                          "(None: enough for inflation_radius at the map's "
                                          "resolution, `search_cells`)")
    inflation_radius: float = _static(0.55, "m (costmap_2d 0.55); static: it sets the search")
    replan_steps: int = _static(5, "global replanning period (steps; 1 s at dt 0.2)")
    wave_cycles: int = _static(1, "relaxation cycles of the next plan's wavefront per step "
                               "(`wave_cycle`; replan_steps x this per plan)")
    plan_resolution: float | None = _static(None, "m, cells of the global plan (the "
                                            "wavefront, its path): None the map's own grid "
                                            "(navfn on the global costmap); coarser (e.g. "
                                            "0.2 on a 0.05 m map: cells of 4 x 4 map cells, "
                                            "marked where any is) keeps the plan's memory "
                                            "and time 1/16 of the map's, and the local "
                                            "costmap becomes a rolling window "
                                            "(`local_path` metres about the robot)")
    local_path: float = _static(3.0, "m of the global path that the path distance is taken to "
                                "(ROS cuts the plan to the local costmap, "
                                "transformGlobalPlan; 3 m: half a 6 m rolling window); "
                                "static: it sets a shape")
    acc_lim_x: float = _num(2.5, "m/s^2 (ROS 2.5)")
    acc_lim_theta: float = _num(3.2, "rad/s^2 (ROS 3.2)")
    sim_time: float = _num(1.7, "s simulated per trajectory (ROS 1.7)")
    path_distance_bias: float = _num(32.0, "weight of the distance to the global path (ROS 32)")
    goal_distance_bias: float = _num(24.0, "weight of the distance to the goal (ROS 24)")
    occdist_scale: float = _num(0.01, "weight of the costmap cost (ROS 0.01)")
    forward_point_distance: float = _num(0.325, "m ahead of the trajectory end (ROS 0.325)")
    oscillation_reset_dist: float = _num(0.05, "m to move before turning back (ROS 0.05)")
    oscillation_reset_angle: float = _num(0.2, "rad to turn before turning back (ROS 0.2)")
    min_vel_trans: float = _num(0.1, "m/s: a sample slower than this and than min_vel_theta "
                                "is not generated (ROS min_vel_trans 0.1)")
    min_vel_theta: float = _num(0.4, "rad/s (ROS min_vel_theta 0.4)")
    cost_scaling_factor: float = _num(10.0, "1/m, decay of the inflated cost (costmap_2d 10)")

    def __post_init__(self):
        ic = self.inflation_cells
        if ic is not None and (isinstance(ic, bool) or not isinstance(ic, (int, np.integer))
                               or ic < 1):
            raise ValueError(f"DWAParams.inflation_cells: must be None or an integer >= 1 "
                             f"(got {ic!r})")
        for n in ("inflation_radius", "local_path"):
            v = getattr(self, n)
            if isinstance(v, bool) or not isinstance(v, (int, float)) or not (
                    math.isfinite(v) and v >= 0):
                raise ValueError(f"DWAParams.{n}: must be finite and >= 0 (got {v!r})")
        pr = self.plan_resolution
        if pr is not None and (isinstance(pr, bool) or not isinstance(pr, (int, float))
                               or not (math.isfinite(pr) and pr > 0)):
            raise ValueError(f"DWAParams.plan_resolution: must be None or a number > 0 "
                             f"(got {pr!r})")
        if self.path_cells is not None and (isinstance(self.path_cells, bool) or not isinstance(
                self.path_cells, (int, np.integer)) or self.path_cells < 2):
            raise ValueError(f"DWAParams.path_cells: must be None or an integer >= 2 "
                             f"(got {self.path_cells!r})")
        for n in ("vx_samples", "vth_samples", "sim_points", "replan_steps", "wave_cycles"):
            v = getattr(self, n)
            if isinstance(v, bool) or not isinstance(v, (int, np.integer)) or v < 1:
                raise ValueError(f"DWAParams.{n}: must be an integer >= 1 (got {v!r})")
        for n in _NUMERIC:
            v = getattr(self, n)
            if isinstance(v, (int, float, np.number)) and not isinstance(v, bool):
                if not (math.isfinite(v) and v >= 0):
                    raise ValueError(f"DWAParams.{n}: must be finite and >= 0 (got {v!r})")
            elif not isinstance(v, jax.Array):
                raise ValueError(f"DWAParams.{n}: must be a number (got {v!r})")
        if isinstance(self.sim_time, (int, float)) and self.sim_time <= 0:
            raise ValueError(f"DWAParams.sim_time: must be > 0 (got {self.sim_time!r})")

    def search_cells(self, resolution: float) -> int:
        """Cells around a point that the obstacle search covers at `resolution` (static):
        exact while ``inflation_radius <= (cells - 1/2) r``."""
        if self.inflation_cells is not None:
            return int(self.inflation_cells)
        return max(1, math.ceil(float(self.inflation_radius) / float(resolution) + 0.5 - 1e-9))

    def plan_factor(self, resolution: float) -> int:
        """Map cells per global-plan cell along each axis (static): 1 without
        `plan_resolution`, else the nearest integer to ``plan_resolution / resolution``."""
        if self.plan_resolution is None:
            return 1
        return max(1, int(round(float(self.plan_resolution) / float(resolution))))

    def local_cells(self, resolution) -> int:
        """Path cells (from the robot's) that the path distance uses: enough for
        `local_path` metres at `resolution` (consecutive cells are at least one cell apart)."""
        return max(2, math.ceil(float(self.local_path) / float(resolution) - 1e-9) + 1)

    def replace(self, **changes) -> "DWAParams":
        unknown = set(changes) - {f.name for f in dataclasses.fields(self)}
        if unknown:
            raise ValueError(f"DWAParams: unknown field(s) {sorted(unknown)}")
        return dataclasses.replace(self, **changes)

    def to_dict(self) -> dict:
        return {f.name: getattr(self, f.name) for f in dataclasses.fields(self)}

    @classmethod
    def from_dict(cls, d: dict) -> "DWAParams":
        if not isinstance(d, dict):
            raise ValueError("DWAParams: expected an object of DWAParams fields")
        return cls().replace(**d)


_STATIC = tuple(f.name for f in dataclasses.fields(DWAParams) if f.metadata["static"])
_NUMERIC = tuple(f.name for f in dataclasses.fields(DWAParams) if not f.metadata["static"])


def _unflatten(aux, leaves):
    obj = object.__new__(DWAParams)
    for n, v in zip(_STATIC, aux):
        object.__setattr__(obj, n, v)
    for n, v in zip(_NUMERIC, leaves):
        object.__setattr__(obj, n, v)
    return obj


jax.tree_util.register_pytree_node(
    DWAParams, lambda p: ([getattr(p, n) for n in _NUMERIC],
                          tuple(getattr(p, n) for n in _STATIC)), _unflatten)


@chex.dataclass(frozen=True)
class DWAState:
    """What DWA keeps between steps.

    Attributes:
      perceived: bool ``[H, W]``, the obstacle layer (marked returns, cleared beams).
      nav:       float32 ``[H, W]``, the plan's wavefront: cells to the goal (+inf unreachable).
      work:      float32 ``[H, W]``, the next plan's wavefront, being relaxed.
      path:      float32 ``[P, 2]``, the global path's cell centres (world), from the robot.
      path_n:    int32 ``[]``, cells of it that are used.
      since:     int32 ``[]``, steps since the last global plan.
      osc_sign:  float32 ``[]``, the only turning direction allowed (OscillationCostFunction's
                 rot_pos_only +1 / rot_neg_only -1; 0: both).
      rot_prev:  float32 ``[]``, the sign of the last slow turn (rotating_pos / rotating_neg).
      osc_xy:    float32 ``[3]``, the pose where a flag was last set (prev_stationary_pos).
    """

    perceived: chex.Array
    nav: chex.Array
    work: chex.Array
    path: chex.Array
    path_n: chex.Array
    since: chex.Array
    osc_sign: chex.Array
    rot_prev: chex.Array
    osc_xy: chex.Array


# ------------------------------------------------------------------------------ costmap ----
def _cost_of_distance(d, pp: DWAParams, params):
    """costmap_2d's cost of a distance d (m) to the nearest obstacle (0 inside one)."""
    R = params.robot_radius
    return jnp.where(d <= 0, LETHAL, jnp.where(
        d <= R, INSCRIBED, jnp.where(d <= pp.inflation_radius,
                                     252.0 * jnp.exp(-pp.cost_scaling_factor * (d - R)), 0.0)))


def point_costs(pts, perceived, origin, r, pp: DWAParams, params):
    """Inflated cost (0..254) of points ``[..., 2]`` from their exact distance to the nearest
    marked cell (a closed square; outside the map counts as marked) within
    `DWAParams.search_cells`: costmap_2d's inflation as if its cells were infinitely fine, so that a coarse map
    does not hide contacts (a cell-centre distance can be off by half a cell)."""
    k = pp.search_cells(params.resolution)
    g = jnp.arange(-k, k + 1)
    offs = jnp.stack(jnp.meshgrid(g, g, indexing="xy"), -1).reshape(-1, 2)      # [M, 2]
    cell = _cell(pts, origin, r)
    nb = cell[..., None, :] + offs                                            # [..., M, 2]
    occ = _lookup(perceived, nb, True)
    centre = origin + nb.astype(jnp.float32) * r
    gap = jnp.maximum(jnp.abs(pts[..., None, :] - centre) - 0.5 * r, 0.0)
    d = jnp.sqrt(jnp.sum(gap * gap, -1))
    d = jnp.min(jnp.where(occ, d, jnp.inf), -1)
    return _cost_of_distance(d, pp, params)


def inflation_costs(perceived, origin, r, pp: DWAParams, params, cells: int | None = None):
    """The inflation layer at the cell centres: float32 ``[H, W]``, the `point_costs` of the
    centres. A centre's distance to the square of the cell at offset (dx, dy) is
    ``r * hypot(e(dx), e(dy))``, ``e(t) = max(|t| - 1/2, 0)``, so the nearest marked cell of
    the ``(2k+1)^2`` window is found in two separable passes: along each row the least
    ``e(dx)^2`` to a marked cell, then down the columns the least ``that + e(dy)^2`` (2 (2k+1)
    shifted copies of the grid instead of (2k+1)^2). `cells`: k (default `search_cells` at
    the map's resolution; the coarse plan grid passes its own)."""
    occ = jnp.asarray(perceived, bool)
    h, w = occ.shape
    k = pp.search_cells(params.resolution) if cells is None else int(cells)
    e2 = [max(abs(t) - 0.5, 0.0) ** 2 for t in range(-k, k + 1)]   # exact in float32
    p = jnp.pad(occ, k, constant_values=True)                       # outside: marked
    rows = jnp.full((h + 2 * k, w), jnp.inf, jnp.float32)
    for j, dx in enumerate(range(-k, k + 1)):
        rows = jnp.minimum(rows, jnp.where(p[:, k + dx:k + dx + w], e2[j], jnp.inf))
    d2 = jnp.full((h, w), jnp.inf, jnp.float32)
    for j, dy in enumerate(range(-k, k + 1)):
        d2 = jnp.minimum(d2, rows[k + dy:k + dy + h] + e2[j])
    return _cost_of_distance(r * jnp.sqrt(d2), pp, params)


def _cell(xy, origin, r):
    return jnp.floor((xy - origin) / r + 0.5).astype(jnp.int32)


def _lookup(grid, cells, fill):
    h, w = grid.shape
    ix, iy = cells[..., 0], cells[..., 1]
    inside = (ix >= 0) & (ix < w) & (iy >= 0) & (iy < h)
    return jnp.where(inside, grid[jnp.clip(iy, 0, h - 1), jnp.clip(ix, 0, w - 1)], fill)


def coarse_grid(perceived, origin, r, f: int):
    """The obstacle layer on cells of ``f x f`` map cells (the coarse global plan's grid):
    ``(occ [ceil(H/f), ceil(W/f)], origin, resolution)``, a coarse cell marked where any of
    its map cells is (cells beyond the map's edge count as marked, as outside the map does);
    its origin is the centre of the block of map cells (0..f-1, 0..f-1)."""
    occ = jnp.asarray(perceived, bool)
    if f == 1:
        return occ, origin, r
    h, w = occ.shape
    hc, wc = -(-h // f), -(-w // f)
    p = jnp.pad(occ, ((0, hc * f - h), (0, wc * f - w)), constant_values=True)
    occ_c = jnp.any(p.reshape(hc, f, wc, f), axis=(1, 3))
    return occ_c, origin + 0.5 * (f - 1) * r, r * f


def local_window(perceived, xy, origin, r, half: int):
    """The rolling local costmap's obstacle layer: the ``(2 half + 1)^2`` map cells about
    the cell of `xy` (clipped into the map; beyond the map marked), and its origin (the
    centre of its cell (0, 0)). The costs and clearance codes of a cell are exact on it
    wherever the cell's own search stays inside the window."""
    occ = jnp.asarray(perceived, bool)
    h, w = occ.shape
    c = jnp.clip(_cell(xy, origin, r), 0, jnp.asarray([w - 1, h - 1]))
    p = jnp.pad(occ, half, constant_values=True)
    # padded index of map cell i is i + half: the window starting at c - half starts at c
    win = jax.lax.dynamic_slice(p, (c[1], c[0]), (2 * half + 1, 2 * half + 1))
    return win, origin + (c - half).astype(jnp.float32) * r


def window_half(pp: DWAParams, params) -> int:
    """Half-width (cells) of the rolling local window: `local_path` metres, plus the cost
    search and the clearance reach (+2) so that costs and codes are exact within
    `local_path` of the robot's cell (static)."""
    r = params.resolution
    return (math.ceil(float(pp.local_path) / float(r) - 1e-9) + pp.search_cells(r)
            + int(params.clear_cells) + 2)


# ------------------------------------------------------------------------- global plan ----
_NEIGHBOURS = ((1, 0), (-1, 0), (0, 1), (0, -1), (1, 1), (1, -1), (-1, 1), (-1, -1))
#: navfn's traversal cost of a cell, per cell of length: COST_NEUTRAL 50 + COST_FACTOR 0.8 *
#: the costmap's cost, over COST_NEUTRAL (so a free cell costs 1)
NAV_COST_FACTOR = 0.8 / 50.0


def _wave_setup(cost, goal_cell):
    """The wavefront's fixed inputs: free cells, step weights, diagonal masks, the seed."""
    free = cost < INSCRIBED
    h, w = cost.shape
    ix, iy = goal_cell[0], goal_cell[1]
    inside = (ix >= 0) & (ix < w) & (iy >= 0) & (iy < h)
    yy = jnp.arange(h)[:, None]
    xx = jnp.arange(w)[None, :]
    d0 = jnp.where((yy == iy) & (xx == ix) & free & inside, 0.0, jnp.inf).astype(jnp.float32)
    weight = jnp.where(free, 1.0 + NAV_COST_FACTOR * cost, jnp.inf).astype(jnp.float32)
    return free, weight, d0


def _line_relax(d, weight, axis: int, reverse: bool):
    """``d'[i] = min(d[i], d'[i-1] + weight[i])`` along `axis` (backwards with `reverse`):
    every straight run of free cells relaxed in one pass, cell by cell as the reference's
    loop (a `lax.scan` along the axis, all lines at once; an associative scan's log-depth
    slicing cost more than it saved on these grids); a blocked cell has ``weight = d = inf``
    and stops the run."""
    a, b = jnp.moveaxis(weight, axis, 0), jnp.moveaxis(d, axis, 0)

    def run(prev, ab):
        cur = jnp.minimum(ab[1], prev + ab[0])
        return cur, cur

    _, out = jax.lax.scan(run, jnp.full(a.shape[1:], jnp.inf, a.dtype), (a, b),
                          reverse=reverse)
    return jnp.moveaxis(out, 0, axis)


def wave_cycle(d, free, weight):
    """One relaxation cycle of the wavefront: a Bellman-Ford sweep over the 8 neighbours (the
    diagonal steps, no corner cutting), then the four straight line passes (`_line_relax`,
    +x, -x, +y, -y). Every value stays the cost of a real path (an upper bound of the
    potential) and the cycles converge to it (a fast-sweeping scheme)."""
    h, w = d.shape
    pf = jnp.pad(free, 1, constant_values=False)
    sh = lambda a, dy, dx: a[1 + dy:1 + dy + h, 1 + dx:1 + dx + w]  # noqa: E731
    p = jnp.pad(d, 1, constant_values=jnp.inf)
    best = d
    for dy, dx in _NEIGHBOURS:
        cand = sh(p, dy, dx) + weight * (math.sqrt(2.0) if dy and dx else 1.0)
        if dy and dx:
            # a diagonal step from the neighbour at (dy, dx) needs both cells beside it free
            cand = jnp.where(sh(pf, dy, 0) & sh(pf, 0, dx), cand, jnp.inf)
        best = jnp.minimum(best, cand)
    best = jnp.where(free, best, jnp.inf)
    for axis, rev in ((1, False), (1, True), (0, False), (0, True)):
        best = _line_relax(best, weight, axis, rev)
    return best


def wavefront(cost, goal_cell, max_iters: int | None = None):
    """navfn's potential: the cost of the cheapest 8-connected path (no corner cutting) from
    every cell to `goal_cell` (ix, iy) through the cells below the inscribed cost, a step into
    a cell costing its length times ``1 + NAV_COST_FACTOR * cost``; +inf where cut off.
    `wave_cycle` in a `lax.while_loop` until nothing changes (`max_iters` cycles at most)."""
    free, weight, d0 = _wave_setup(cost, goal_cell)
    h, w = cost.shape
    max_iters = h * w if max_iters is None else max_iters

    def cond(c):
        return c[1] & (c[2] < max_iters)

    def body(c):
        d = wave_cycle(c[0], free, weight)
        return d, jnp.any(d != c[0]), c[2] + 1

    return jax.lax.while_loop(cond, body, (d0, jnp.asarray(True), jnp.asarray(0)))[0]


def global_plan(cost, xy, goal, origin, r, pp: DWAParams, nav=None, n_cells=None):
    """The wavefront from the goal (`wavefront`; or the given potential `nav`) and the path
    that descends it from `xy` (module docstring, step 2), `n_cells` cells (default
    `path_cells`, else H + W). Returns ``(nav [H, W], path [P, 2], path_n)``; without a path
    (goal or robot cut off) the path is the goal alone."""
    if nav is None:
        nav = wavefront(cost, _cell(goal, origin, r))
    P = (_path_len(pp, nav.shape, None) if n_cells is None else int(n_cells))
    pad = jnp.pad(nav, 1, constant_values=jnp.inf)
    offs = jnp.asarray(_NEIGHBOURS, jnp.int32)
    free = jnp.pad(cost < INSCRIBED, 1, constant_values=False)

    def descend(cur, _):
        here = pad[cur[1] + 1, cur[0] + 1]
        nb = cur[None, :] + offs                                      # [8, 2]
        val = pad[nb[:, 1] + 1, nb[:, 0] + 1]
        side = free[cur[1] + 1, nb[:, 0] + 1] & free[nb[:, 1] + 1, cur[0] + 1]
        val = jnp.where((offs[:, 0] != 0) & (offs[:, 1] != 0) & ~side, jnp.inf, val)
        j = jnp.argmin(val)                  # the potential already holds the step costs
        better = val[j] < here
        nxt = jnp.where(better, nb[j], cur)
        return nxt, (nxt, better)

    start = _cell(xy, origin, r)
    ok = jnp.isfinite(_lookup(nav, start, jnp.inf))
    _, (cells, moved) = jax.lax.scan(descend, start, None, length=P - 1)
    cells = jnp.concatenate([start[None], cells])                     # [P, 2]
    n = 1 + jnp.sum(moved.astype(jnp.int32))
    path = origin + cells.astype(jnp.float32) * r
    path = jnp.where(ok, path, jnp.broadcast_to(goal, path.shape))
    n = jnp.where(ok, n, 1).astype(jnp.int32)
    return nav, path, n


# ------------------------------------------------------------------------- local plan -----
def samples(velocity, pp: DWAParams, params):
    """The velocity samples of the dynamic window: ``(vx [S], vth [S])``, S = vx_samples *
    vth_samples; the yaw-rate samples include 0 where the window spans it."""
    v, w = velocity[0], velocity[1]
    dt = params.dt
    vlo = jnp.maximum(0.0, v - pp.acc_lim_x * dt)
    vhi = jnp.minimum(params.v_max, v + pp.acc_lim_x * dt)
    wlo = jnp.maximum(-params.omega_max, w - pp.acc_lim_theta * dt)
    whi = jnp.minimum(params.omega_max, w + pp.acc_lim_theta * dt)
    fx = jnp.linspace(0.0, 1.0, pp.vx_samples) if pp.vx_samples > 1 else jnp.ones(1)
    fw = jnp.linspace(0.0, 1.0, pp.vth_samples) if pp.vth_samples > 1 else jnp.full(1, 0.5)
    vx = vlo + (vhi - vlo) * fx
    vth = wlo + (whi - wlo) * fw
    spans = (wlo < 0) & (whi > 0)
    j = jnp.argmin(jnp.abs(vth))
    vth = jnp.where(spans & (jnp.arange(vth.shape[0]) == j), 0.0, vth)
    vx, vth = jnp.meshgrid(vx, vth, indexing="ij")
    return vx.reshape(-1), vth.reshape(-1)


def trajectories(pose, vx, vth, pp: DWAParams):
    """Constant-velocity Euler rollouts (ROS's trajectory generator): points ``[S, K, 2]``
    after each of the K = sim_points steps, and the final headings ``[S]``."""
    xs, ys, th = _trajectories_ks(pose, vx, vth, pp)
    return jnp.stack([xs.T, ys.T], -1), th


def _trajectories_ks(pose, vx, vth, pp: DWAParams):
    """`trajectories` as separate coordinates ``xs, ys [K, S]``, point-major (no trailing
    axis of 2, which vectorises poorly, and each step's points one contiguous row), and the
    final headings ``[S]``."""
    K = pp.sim_points
    h = pp.sim_time / K
    # the heading before step k is th0 + k vth h: its cosine and sine by rotating step by
    # step (one sin/cos per sample rather than per point); a lax.scan, not an unrolled loop:
    # XLA fuses the unrolled chain into its consumers and recomputes it for every point
    cphi, sphi = jnp.cos(vth * h), jnp.sin(vth * h)
    c = jnp.broadcast_to(jnp.cos(pose[2]), vth.shape)
    s = jnp.broadcast_to(jnp.sin(pose[2]), vth.shape)
    x = jnp.broadcast_to(pose[0], vth.shape)
    y = jnp.broadcast_to(pose[1], vth.shape)
    vh = vx * h

    def body(carry, _):
        x, y, c, s = carry
        x = x + vh * c
        y = y + vh * s
        return (x, y, c * cphi - s * sphi, s * cphi + c * sphi), (x, y)

    _, (xs, ys) = jax.lax.scan(body, (x, y, c, s), None, length=K)
    return xs, ys, pose[2] + vth * h * K


def footprint_clear(pts, codes, origin, r, params):
    """Whether the robot disc at each point ``[..., 2]`` is clear of every marked cell (exact
    distance to the cells' squares; outside the map is marked): the legality test of a
    trajectory, on the obstacle layer's `window.neighbourhood_codes` (reach
    ``params.clear_cells``: exact while R <= ``params.clearance_reach``)."""
    # the robot's radius plus half the margin, as ATCM's safety layer keeps: the simulated
    # unicycle turns before it drives, the trajectories are Euler steps that turn after, and
    # a trajectory planned to touch nothing must not graze a wall in the real move
    clearance = params.robot_radius + 0.5 * params.margin
    return ~near_occupied(pts, codes, origin, r, clearance, params.clear_cells)


def score(pose, vx, vth, codes, cost, nav, path, path_n, goal, osc_sign, origin, r,
          pp: DWAParams, params, nav_origin=None, nav_r=None):
    """Costs of the trajectories ``[S]`` (+inf: illegal) by the module docstring's step 3
    and the oscillation rule (step 4): `cost` is the inflation layer at the cell centres of
    the grid (`origin`, `r`) that `codes` are of; `nav` the potential on its own grid
    (`nav_origin`, `nav_r`, default the same), in its own cells (distances are counted in
    cells of `r`)."""
    nav_origin = origin if nav_origin is None else nav_origin
    nav_r = r if nav_r is None else nav_r
    xs, ys, th_end = _trajectories_ks(pose, vx, vth, pp)                  # [K, S]
    clearance = params.robot_radius + 0.5 * params.margin       # as `footprint_clear`
    reach = params.clear_cells
    h, w = cost.shape
    ix = jnp.floor((xs - origin[0]) / r + 0.5).astype(jnp.int32)             # as `_cell`
    iy = jnp.floor((ys - origin[1]) / r + 0.5).astype(jnp.int32)
    inside = (ix >= 0) & (ix < w) & (iy >= 0) & (iy < h)
    flat = jnp.clip(iy, 0, h - 1) * w + jnp.clip(ix, 0, w - 1)
    occ = jnp.max(jnp.where(inside, cost.reshape(-1)[flat], LETHAL), 0)        # [S]
    legal = ~jnp.any(near_occupied_xy(xs, ys, codes, origin, r, clearance, reach), 0)
    # (coordinates kept as separate x, y arrays throughout: a trailing axis of 2 vectorises
    # poorly on CPU)
    fpd = pp.forward_point_distance
    ex, ey = xs[-1], ys[-1]
    fx, fy = ex + fpd * jnp.cos(th_end), ey + fpd * jnp.sin(th_end)

    # the path as a polyline through its cells' centres (a lone cell: that point), its first
    # `local_cells` cells (the part in the local costmap)
    Q = min(path.shape[0], pp.local_cells(params.resolution))
    ax, ay, bx, by = path[:Q - 1, 0], path[:Q - 1, 1], path[1:Q, 0], path[1:Q, 1]
    abx, aby = bx - ax, by - ay
    L2 = abx * abx + aby * aby
    inv = jnp.where(L2 > 0, 1.0 / jnp.where(L2 > 0, L2, 1.0), 0.0)
    seg_used = (jnp.arange(1, Q) < path_n) | (jnp.arange(1, Q) == 1)

    def path_dist(px, py):                                          # cells to the path
        qx, qy = px[:, None] - ax, py[:, None] - ay
        t = jnp.clip((qx * abx + qy * aby) * inv, 0.0, 1.0)
        dx, dy = t * abx - qx, t * aby - qy
        d = jnp.sqrt(dx * dx + dy * dy) / r
        return jnp.min(jnp.where(seg_used[None, :], d, jnp.inf), -1)

    h_, w_ = nav.shape
    nav_flat = nav.reshape(-1) * (nav_r / r)          # in cells of r
    gcx = jnp.floor((goal[0] - nav_origin[0]) / nav_r + 0.5).astype(jnp.int32)
    gcy = jnp.floor((goal[1] - nav_origin[1]) / nav_r + 0.5).astype(jnp.int32)

    def cells(px, py):                                 # on the potential's grid
        return (jnp.floor((px - nav_origin[0]) / nav_r + 0.5).astype(jnp.int32),
                jnp.floor((py - nav_origin[1]) / nav_r + 0.5).astype(jnp.int32))

    def goal_dist(px, py):
        # the wavefront read continuously: through the cheapest of the 9 cells around p
        # (its potential plus the straight distance to its centre), and straight to the goal
        # from next to the goal's cell (a cell-wise constant would not tell the points of one
        # cell apart, and a robot inside the goal's cell would see no gain in moving)
        cx, cy = cells(px, py)
        g = jnp.full(px.shape, jnp.inf, jnp.float32)
        for oy in (-1, 0, 1):
            for ox in (-1, 0, 1):
                jx, jy = cx + ox, cy + oy
                inside = (jx >= 0) & (jx < w_) & (jy >= 0) & (jy < h_)
                val = jnp.where(inside, nav_flat[jnp.clip(jy, 0, h_ - 1) * w_
                                                 + jnp.clip(jx, 0, w_ - 1)], jnp.inf)
                dx = px - (nav_origin[0] + jx.astype(jnp.float32) * nav_r)
                dy = py - (nav_origin[1] + jy.astype(jnp.float32) * nav_r)
                g = jnp.minimum(g, val + jnp.sqrt(dx * dx + dy * dy) / r)
        straight = jnp.sqrt((px - goal[0]) ** 2 + (py - goal[1]) ** 2) / r
        beside = jnp.maximum(jnp.abs(cx - gcx), jnp.abs(cy - gcy)) <= 1
        g = jnp.where(beside, jnp.minimum(g, straight), g)
        # off the wavefront (unreachable or outside the map): the straight distance
        return jnp.where(jnp.isfinite(g), g, straight)

    near_goal = jnp.sum((pose[:2] - goal) ** 2) <= fpd ** 2
    # the nose is drawn to the goal moved forward_point_distance on along the robot -> goal
    # direction (so that it is drawn to where it will be, not held short of the goal)
    to_goal = goal - pose[:2]
    ang = jnp.arctan2(to_goal[1], to_goal[0])
    gfx, gfy = goal[0] + fpd * jnp.cos(ang), goal[1] + fpd * jnp.sin(ang)

    def front_dist(px, py):
        # beside the goal straight to the moved goal; farther off, the wavefront (the moved
        # goal lies forward_point_distance beyond the goal on the way in)
        cx, cy = cells(px, py)
        beside = jnp.maximum(jnp.abs(cx - gcx), jnp.abs(cy - gcy)) <= 1
        return jnp.where(beside, jnp.sqrt((px - gfx) ** 2 + (py - gfy) ** 2) / r,
                         goal_dist(px, py) + fpd / r)

    half = 0.5 * r
    total = (half * pp.path_distance_bias * path_dist(ex, ey)
             + half * pp.goal_distance_bias * goal_dist(ex, ey)
             + jnp.where(near_goal, 0.0, half * pp.path_distance_bias * path_dist(fx, fy))
             + half * pp.goal_distance_bias * front_dist(fx, fy)
             + pp.occdist_scale * occ)
    # oscillation: turning against the flagged direction is illegal
    legal = legal & ~((osc_sign != 0) & (jnp.sign(vth) == -osc_sign))
    # ROS's trajectory generator makes no sample slower than both minimum speeds (standing
    # still is never a candidate)
    eps = 1e-4
    legal = legal & ~((jnp.abs(vx) + eps < pp.min_vel_trans)
                      & (jnp.abs(vth) + eps < pp.min_vel_theta))
    return jnp.where(legal, total, jnp.inf)


# ------------------------------------------------------------------------------ planner ----
def _path_len(pp: DWAParams, grid_shape, resolution) -> int:
    """Cells of the kept path: `path_cells`, else the local part that the scoring reads
    (`DWAParams.local_cells`; H + W without a resolution)."""
    if pp.path_cells is not None:
        return int(pp.path_cells)
    if resolution is None:
        return int(grid_shape[0] + grid_shape[1])
    return pp.local_cells(resolution)


def init(obs, pp: DWAParams, params, grid_shape) -> DWAState:
    """Nothing perceived, no plan yet (the first step plans). The potentials are on the
    plan's grid (`DWAParams.plan_resolution`)."""
    f = pp.plan_factor(params.resolution)
    P = _path_len(pp, grid_shape, params.resolution * f)
    plan_shape = (-(-grid_shape[0] // f), -(-grid_shape[1] // f))
    return DWAState(perceived=jnp.zeros(grid_shape, bool),
                    nav=jnp.full(plan_shape, jnp.inf, jnp.float32),
                    work=jnp.full(plan_shape, jnp.inf, jnp.float32),
                    path=jnp.broadcast_to(jnp.asarray(obs.goal, jnp.float32), (P, 2)),
                    path_n=jnp.ones((), jnp.int32),
                    since=jnp.asarray(pp.replan_steps, jnp.int32),
                    osc_sign=jnp.zeros((), jnp.float32), rot_prev=jnp.zeros((), jnp.float32),
                    osc_xy=jnp.zeros(3, jnp.float32))


def oscillation_update(osc_sign, rot_prev, osc_pose, pose, v, w, valid, pp: DWAParams):
    """OscillationCostFunction::updateOscillationFlags after the command (v, w) is chosen at
    `pose` (module docstring, step 4): a slow turn (``|v| <= min_vel_trans``) against the
    last slow turn's direction allows only its own direction from now on and notes the pose;
    any flag is lifted once the robot is `oscillation_reset_dist` or `oscillation_reset_angle`
    away from that pose. Nothing changes without a valid trajectory."""
    slow = jnp.abs(v) <= pp.min_vel_trans
    turn = jnp.where(slow, jnp.sign(w), 0.0)
    flip = (turn != 0) & (rot_prev == -turn)
    sign = jnp.where(flip, turn, osc_sign)
    prev = jnp.where(turn != 0, turn, rot_prev)
    opose = jnp.where(flip, pose, osc_pose)
    dth = pose[2] - opose[2]
    dth = jnp.arctan2(jnp.sin(dth), jnp.cos(dth))
    far = (jnp.sum((pose[:2] - opose[:2]) ** 2) > pp.oscillation_reset_dist ** 2) | (
        jnp.abs(dth) > pp.oscillation_reset_angle)
    reset = (sign != 0) & far
    sign = jnp.where(reset, 0.0, sign)
    prev = jnp.where(reset, 0.0, prev)
    f32 = jnp.float32
    return (jnp.where(valid, sign, osc_sign).astype(f32),
            jnp.where(valid, prev, rot_prev).astype(f32),
            jnp.where(valid, opose, osc_pose).astype(f32))


def plan(obs, st: DWAState, pp: DWAParams, params):
    """One DWA step (module docstring): ``(v, omega, state, record)``."""
    origin, r, pose, goal = obs.origin, obs.resolution, obs.pose, obs.goal
    # the scan materialised once: XLA otherwise fuses the ray cast's last (elementwise)
    # stage into each consumer of the ranges in the map update and recomputes it there
    ranges, = materialise(obs.ranges)
    labels = jnp.where(jnp.isfinite(ranges), STATIC, -1)
    perceived = update_perceived(st.perceived, pose, ranges, labels, origin, r, params)
    # the maps are materialised once each (XLA would otherwise fuse them into every consumer)
    perceived = jax.lax.optimization_barrier(perceived)
    f = pp.plan_factor(params.resolution)
    if f == 1:
        # one costmap, the map's grid, for the global and the local plan
        cost = jax.lax.optimization_barrier(inflation_costs(perceived, origin, r, pp, params))
        plan_cost, po, pr = cost, origin, r
        local_occ, lo = perceived, origin
    else:
        # the global plan on the coarse grid, the local plan on a rolling window of the map
        occ_c, po, pr = coarse_grid(perceived, origin, r, f)
        pr_static = params.resolution * f
        plan_cost, = materialise(inflation_costs(occ_c, po, pr, pp, params,
                                                  cells=pp.search_cells(pr_static)))
        half = window_half(pp, params)
        if (2 * half + 1) ** 2 < perceived.shape[0] * perceived.shape[1]:
            local_occ, lo = local_window(perceived, pose[:2], origin, r, half)
        else:                                   # a map smaller than the window: all of it
            local_occ, lo = perceived, origin
        cost, = materialise(inflation_costs(local_occ, lo, r, pp, params))

    # global plan (amortised): the potential `work` is relaxed `wave_cycles` cycles a step on
    # the current costmap from the goal's seed; once it reaches the robot's cell, at the
    # plan's period or when the kept path now runs through an inscribed cell, it becomes the
    # plan and a fresh relaxation starts. Under vmap a full plan (a lax.cond is a select
    # there) would cost every robot every step.
    free, weight, d0 = _wave_setup(plan_cost, _cell(goal, po, pr))
    work = jnp.minimum(jnp.where(free, st.work, jnp.inf), d0)
    for _ in range(pp.wave_cycles):
        work = jax.lax.optimization_barrier(wave_cycle(work, free, weight))
    used = jnp.arange(st.path.shape[0]) < st.path_n
    blocked_path = jnp.any(used & (_lookup(plan_cost, _cell(st.path, po, pr), LETHAL)
                                   >= INSCRIBED))
    reaches = jnp.isfinite(_lookup(work, _cell(pose[:2], po, pr), jnp.inf))
    # due and reaching the robot (or twice overdue: the robot may be cut off from the goal)
    replan = (((st.since + 1 >= pp.replan_steps) | blocked_path) & reaches) | (
        st.since + 1 >= 2 * pp.replan_steps)
    new_nav, new_path, new_n = global_plan(plan_cost, pose[:2], goal, po, pr, pp, nav=work,
                                           n_cells=st.path.shape[0])
    nav = jnp.where(replan, new_nav, st.nav)
    nav, = materialise(nav)
    path = jnp.where(replan, new_path, st.path)
    path_n = jnp.where(replan, new_n, st.path_n)
    work = jnp.where(replan, d0, work)

    vx, vth = samples(obs.velocity, pp, params)
    codes = neighbourhood_codes(local_occ, params.clear_cells)
    codes, = materialise(codes)
    total = score(pose, vx, vth, codes, cost, nav, path, path_n, goal, st.osc_sign, lo, r,
                  pp, params, nav_origin=po, nav_r=pr)
    best = jnp.argmin(total)
    any_legal = jnp.isfinite(total[best])
    # recovery: turn in place toward the path's next cell (or the goal)
    nxt = path[jnp.minimum(1, path_n - 1)]
    aim = jnp.where(jnp.sum((nxt - pose[:2]) ** 2) > 1e-12, nxt, goal) - pose[:2]
    err = jnp.arctan2(aim[1], aim[0]) - pose[2]
    err = jnp.arctan2(jnp.sin(err), jnp.cos(err))
    rec_w = jnp.where(err >= 0, params.omega_max, -params.omega_max)
    v = jnp.where(any_legal, vx[best], 0.0)
    w = jnp.where(any_legal, vth[best], rec_w)
    osc_sign, rot_prev, osc_xy = oscillation_update(st.osc_sign, st.rot_prev, st.osc_xy, pose,
                                                    v, w, any_legal, pp)
    nst = DWAState(perceived=perceived, nav=nav, work=work, path=path, path_n=path_n,
                   since=jnp.where(replan, 0, st.since + 1).astype(jnp.int32),
                   osc_sign=osc_sign, rot_prev=rot_prev, osc_xy=osc_xy)
    action = jnp.where(~any_legal, 3, jnp.where(v > 0, 0, 1)).astype(jnp.int32)
    record = {"action": action, "n_legal": jnp.sum(jnp.isfinite(total)).astype(jnp.int32),
              "replanned": replan}
    return v, w, nst, record


def _init(obs, pp, params, grid_shape):
    return init(obs, DWAParams() if pp is None else pp, params, grid_shape)


#: the DWA `Planner` (``--planner dwa``)
PLANNER = Planner(name="dwa", init=_init, plan=plan, params=DWAParams())
