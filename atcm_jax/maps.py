"""Built-in worlds of the paper's experiments (SPEC §9): 20 x 20 cells at r = 0.5 m.

The paper shows its maps only as figures; these are worlds of the same kind (a 10 m x 10 m
room, rectangular static obstacles between start and target), not copies of pixels.
"""
from __future__ import annotations

import numpy as np

from .params import Params
from .world import World

__all__ = ["paper_static_grid", "paper_world", "SCENARIOS"]

SCENARIOS = ("static", "dynamic", "mixed")

# (ix0, ix1, iy0, iy1) inclusive cell ranges of the static rectangles
_STATIC_RECTS = (
    (6, 8, 5, 6),      # S1: across the straight line start -> target
    (11, 12, 12, 15),  # S2: across it again, further on
    (14, 17, 5, 6),    # S3: off to the right
    (4, 6, 13, 15),    # S4: off to the left
)

START = (1.0, 1.0, np.pi / 4)
GOAL = (8.5, 8.5)


def paper_static_grid(shape=(20, 20)) -> np.ndarray:
    """Occupancy [H, W] of the static experiment (Fig. 7 style)."""
    occ = np.zeros(shape, bool)
    for ix0, ix1, iy0, iy1 in _STATIC_RECTS:
        occ[iy0:iy1 + 1, ix0:ix1 + 1] = True
    return occ


def paper_world(name: str, params: Params | None = None) -> World:
    """The world of experiment `name` in `SCENARIOS`."""
    params = params or Params()
    if name not in SCENARIOS:
        raise ValueError(f"scenario: unknown name {name!r} (choose from {', '.join(SCENARIOS)})")
    if name == "static":
        occ, start, goal, dynamic = paper_static_grid(params.grid_shape), START, GOAL, []
    elif name == "dynamic":
        occ, start, goal, dynamic = _dynamic_experiment(params.grid_shape)
    else:
        occ, start, goal, dynamic = mixed_experiment(params.grid_shape)
    return World.from_grid(occ, resolution=float(params.resolution), origin=(0.0, 0.0),
                           start=start, goal=goal, dynamic=dynamic,
                           max_dynamic=params.max_dynamic)


def disc_obstacle(pos, speed, heading_deg, t_on=0.0, t_off=float("inf"), radius=0.3):
    h = np.deg2rad(heading_deg)
    return dict(shape="disc", radius=radius, position=tuple(pos),
                velocity=(speed * float(np.cos(h)), speed * float(np.sin(h))), t_on=t_on,
                t_off=t_off)


def _dynamic_experiment(shape):
    """Fig. 8: an open room crossed on a straight line start -> target by Ob1 (clears the
    robot's path well before the robot gets there: continue), Ob2 (reaches the crossing point
    when the robot does: wait) and Ob3 (comes head-on from the target: Morphin)."""
    occ = np.zeros(shape, bool)
    start, goal = (1.0, 5.0, 0.0), (8.0, 5.0)
    dynamic = [
        disc_obstacle((5.0, 1.5), 0.8, 90.0, t_off=15.0),                # Ob1
        disc_obstacle((6.5, 8.5), 0.5, -90.0, t_on=4.0, t_off=30.0),     # Ob2
        disc_obstacle((14.1, 5.0), 0.4, 180.0, t_off=60.0),              # Ob3, from beyond the map
    ]
    return occ, start, goal, dynamic


def mixed_experiment(shape):
    """Fig. 9 / Table 1: static S1-S3 beside the straight line start -> target (the robot must
    bend around S1 at A and S3 at D) and D1-D4 with Table 1's speeds and headings: D1 and D2
    cross behind / well ahead of the robot (detected, no action), D3 reaches the crossing point
    with the robot (wait, O1), D4 comes head-on (Morphin, O2). D4 starts behind the east wall
    (hidden: the border is a wall) and walks into view, as an obstacle does; on a line 0.6 m
    to the side of the robot's: a robot that sees a 0.8 m/s obstacle only within 4 m and
    needs T = 2 s to classify it cannot avoid a dead-on one (docs/experiments.md)."""
    occ = np.zeros(shape, bool)
    occ[11:13, 6] = True            # S1: x 2.75-3.25, y 5.25-6.25, just above the line
    occ[7:10, 11] = True            # S3: x 5.25-5.75, y 3.25-4.75, just below it
    occ[15:17, 8:10] = True         # S2: off the line
    start, goal = (1.0, 5.0, 0.0), (8.0, 5.0)
    dynamic = [
        disc_obstacle((2.0, 2.0), 0.450, 80.83, t_off=20.0),              # D1
        disc_obstacle((4.5, 1.5), 0.760, 62.47, t_off=20.0),              # D2
        disc_obstacle((7.07, 1.18), 0.510, 91.05, t_on=5.0, t_off=40.0),  # D3
        disc_obstacle((10.5, 5.7), 0.805, 180.09, t_on=7.5, t_off=40.0),  # D4: behind the east wall
    ]
    return occ, start, goal, dynamic
