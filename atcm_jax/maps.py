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
GOAL = (9.0, 9.0)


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
    occ = paper_static_grid(params.grid_shape)
    dynamic = []
    return World.from_grid(occ, resolution=float(params.resolution), origin=(0.0, 0.0),
                           start=START, goal=GOAL, dynamic=dynamic,
                           max_dynamic=params.max_dynamic)
