"""Starts and goals for the inflated robot (atcm_jax.placement): a start or goal in or too close
to an obstacle or to the edge of the map is refused with a message naming it."""
from __future__ import annotations

import numpy as np
import pytest

from atcm_jax import Params, World
from atcm_jax import worldgen as wg
from atcm_jax.placement import check_start_goal, obstacle_distance

P = Params()          # clearance R + margin = 0.3 m


def _world(start, goal, r=0.5):
    occ = np.zeros((10, 10), bool)
    occ[5, 5] = True                                   # square x, y in [2.25, 2.75]
    return World.from_grid(occ, r, start=start, goal=goal)


@pytest.mark.parametrize("start,goal,match", [
    ((2.5, 2.0, 0.0), (4.0, 4.0), r"World\.start: \(2\.5, 2\) is 0\.25 m from an obstacle "
                                  r"\(cell ix=5, iy=5\), closer than robot_radius \+ margin = 0\.3 m"),
    ((1.0, 1.0, 0.0), (2.0, 2.0), r"World\.goal: \(2, 2\) is 0\.354 m|World\.goal: \(2, 2\)"),
    ((0.0, 1.0, 0.0), (4.0, 4.0), r"World\.start: \(0, 1\) is 0\.25 m from the edge of the map"),
    ((1.0, 1.0, 0.0), (4.5, 2.0), r"World\.goal: \(4\.5, 2\) is 0\.25 m from the edge"),
])
def test_too_close_is_refused(start, goal, match):
    w = _world(start, goal)
    if goal == (2.0, 2.0):          # 0.354 m from the corner of the square: allowed
        check_start_goal(w, P)
        with pytest.raises(ValueError, match=r"World\.goal: \(2, 2\) is 0\.354 m from an obstacle"):
            check_start_goal(w, P, clearance=0.4)
        return
    with pytest.raises(ValueError, match=match):
        check_start_goal(w, P)


def test_inside_an_obstacle_and_batches_name_the_world():
    occ = np.zeros((10, 10), bool)
    occ[5, 5] = True
    ok = World.from_grid(occ, 0.5, start=(1, 1, 0), goal=(4, 4))
    bad = ok.replace(goal=ok.goal.at[:].set(np.array([2.4, 2.6], np.float32)))
    with pytest.raises(ValueError, match=r"World\.goal: \(2\.4, 2\.6\) is 0 m from an obstacle "
                                         r"\(cell ix=5, iy=5\) \(inside it\)"):
        check_start_goal(bad, P)
    with pytest.raises(ValueError, match=r"world 2: World\.goal"):
        check_start_goal(World.stack([ok, ok, bad]), P)
    check_start_goal(World.stack([ok, ok]), P)


def test_the_check_agrees_with_the_generators_inflated_map():
    # every cell centre free in `inflate` at the clearance passes; every blocked one is refused
    rng = np.random.default_rng(0)
    occ = rng.random((12, 14)) < 0.15
    r, c = 0.25, 0.3
    free = ~np.asarray(wg.inflate(occ, r, c, max_cells=3))
    for iy in range(12):
        for ix in range(14):
            if occ[iy, ix]:
                continue
            d, _ = obstacle_distance(occ, (0.0, 0.0), r, (ix * r, iy * r), 1.0)
            assert (d >= c) == free[iy, ix], (ix, iy, d)


def test_scenario_and_evaluate_refuse(tmp_path):
    from atcm_jax import evaluate
    from atcm_jax.step import check_inputs
    w = _world((0.0, 1.0, 0.0), (4.0, 4.0))
    with pytest.raises(ValueError, match=r"World\.start"):
        check_inputs(w, P)
    with pytest.raises(ValueError, match=r"world 1: World\.start"):
        evaluate(2, params=P, worlds=World.stack([_world((1, 1, 0), (4, 4)), w]), num_steps=2)
