"""The paper's Table 1: speeds and headings of four moving obstacles (SPEC §5).

Each obstacle (a disc of radius 0.3 m at the paper's speed and heading) crosses the window of a
robot that faces it, approaching from 3.5 m to 3.5 m minus its 3 s of travel (>= 1.1 m) or
receding the other way, with a 0.6 m lateral offset so that the line of sight turns by up to
~30 deg, in the middle of an empty 24 x 8 m map (walls at its border); the robot stands still
or drives at 0.1 m/s along its heading. The obstacle's estimate in a frame is that of its
largest cluster when that cluster is classified dynamic (Eqs. 13-15 over T = 2 s).

Clustering uses theta0 = 0.1 m (SPEC §3 allows the additive term; the default is 0). With
theta0 = 0 and lambda = 1.2 a disc breaks into one cluster facing the robot plus single-point
clusters along its flanks (incidence above ~34 deg), and Eq. 12 then often associates the
main cluster with a flank point of the comparison scan: speeds 10-45 % off (see the report
of issue 3 and benchmarks/classification_rate.py).
"""
import numpy as np
import pytest

from atcm_jax import Params, World
from atcm_jax.classification import DYNAMIC

from perception_cases import B, D, GRID, perceive_run

P = Params()                  # theta0 = 0.1 m is the default (see benchmarks/RESULTS.md)
TABLE1 = [(0.450, 80.83), (0.760, 62.47), (0.510, 91.05), (0.805, 180.09)]  # m/s, deg
STEPS = 16                                  # 0 .. 3 s: comparisons from t = T = 2 s on


def _worlds():
    worlds, poses, vels, truth = [], [], [], []
    for moving in (False, True):
        for approach in (True, False):
            for speed, head in TABLE1:
                h = np.radians(head)
                u = np.array([np.cos(h), np.sin(h)])
                side = np.array([-u[1], u[0]])
                travel = speed * (STEPS - 1) * P.dt
                # along the path the obstacle is 3.5 m .. 3.5 - travel (>= 1.1) m ahead
                ahead = (3.5, 3.5 - travel) if approach else (3.5 - travel, 3.5)
                rel0 = (-ahead[0] if approach else ahead[0]) * u + 0.6 * side
                mid = rel0 + 0.5 * travel * u
                robot = np.array([12.0, 3.75]) - np.array([0.0, mid[1]])  # path mid-map in y
                th = h + np.pi if approach else h          # the robot faces the obstacle
                worlds.append(World.from_grid(
                    np.zeros(GRID, bool), start=(*robot, th), goal=tuple(robot),
                    dynamic=[dict(shape="disc", radius=0.3, position=tuple(robot + rel0),
                                  velocity=tuple(speed * u))], max_dynamic=D))
                poses.append((*robot, th))
                v = 0.1 if moving else 0.0
                vels.append((v * np.cos(th), v * np.sin(th), 0.0))
                truth.append((speed, head))
    assert len(worlds) == B
    return World.stack(worlds), np.array(poses, np.float32), np.array(vels, np.float32), truth


def estimates(p=P):
    """Per world, the frames where the obstacle's largest cluster is dynamic:
    [(step, speed m/s, heading deg)], and the truth."""
    worlds, poses, vels, truth = _worlds()
    _, c, per, q = perceive_run(worlds, poses, vels, STEPS, p)
    out = []
    for b in range(B):
        rows = []
        for k in range(STEPS):
            m = q.main[k, b, 0]
            if m >= 0 and per.label[k, b, m] == DYNAMIC:
                rows.append((k, float(per.speed[k, b, m]),
                             float(np.degrees(per.heading[k, b, m]))))
        out.append(rows)
    return out, truth


OPTIONS = Params(association="gated_one_to_one", center_fit="circle", reject_static_partner=True,
                 assoc_predict=True, tracker="kalman")     # issue 17's estimator, all on


@pytest.mark.parametrize("p", [P, Params.paper(), OPTIONS], ids=["defaults", "paper", "options"])
def test_table1_speeds_and_headings(p):
    """Every estimator: the defaults', the paper's (`Params.paper()`) and issue 17's."""
    est, truth = estimates(p)
    for rows, (speed, head) in zip(est, truth):
        assert len(rows) >= 3, (speed, head, rows)      # detected as dynamic
        for k, s, h in rows:
            assert abs(s - speed) <= 0.10 * speed, (speed, head, k, s)
            assert abs((h - head + 180) % 360 - 180) <= 5.0, (speed, head, k, h)
