"""A map as users have them: an office at 0.05 m (map_server's default resolution), a few
hundred cells a side, run with the default Params (issue 14: lengths in metres, any
resolution): not refused, reaches its goal, and no contact goes unreported."""
import jax
import numpy as np
import pytest

from atcm_jax import Params, World
from atcm_jax.scenario import run_episode
from atcm_jax.step import check_inputs

R_MAP = 0.05


def office(r=R_MAP):
    """12 x 8 m at r: outer walls, a corridor between y = 3 and 5 m with walls of 0.15 m,
    rooms above and below it (partitions at x = 4 and 8 m), 1 m doors, a desk and a
    cupboard in two rooms."""
    W, H = int(round(12 / r)), int(round(8 / r))
    occ = np.zeros((H, W), bool)
    T = max(1, int(round(0.15 / r))) * r

    def box(x0, y0, x1, y1, value=True):
        occ[int(round(y0 / r)):int(round(y1 / r)), int(round(x0 / r)):int(round(x1 / r))] = value

    box(0, 0, 12, T), box(0, 8 - T, 12, 8), box(0, 0, T, 8), box(12 - T, 0, 12, 8)
    for y in (3.0, 5.0):
        box(0, y - T / 2, 12, y + T / 2)
        for xd in (1.5, 5.5, 9.5):                       # doors
            box(xd, y - T, xd + 1.0, y + T, False)
    for x in (4.0, 8.0):                                 # partitions
        box(x - T / 2, 0, x + T / 2, 3.0), box(x - T / 2, 5.0, x + T / 2, 8)
    box(1.0, 6.5, 2.2, 7.1)                              # a desk
    box(10.6, 0.6, 11.4, 1.4)                            # a cupboard
    return occ


def _static_clearance(occ, r, pts):
    """Exact distance (m) from each point to the nearest occupied closed cell or the map's
    outside: ``[n]``."""
    h, w = occ.shape
    iy, ix = np.nonzero(occ)
    lo_x, lo_y = (ix - 0.5) * r, (iy - 0.5) * r
    out = []
    for x, y in pts:
        dx = np.maximum(np.maximum(lo_x - x, x - lo_x - r), 0.0)
        dy = np.maximum(np.maximum(lo_y - y, y - lo_y - r), 0.0)
        edge = min(x + r / 2, y + r / 2, w * r - r / 2 - x, h * r - r / 2 - y)
        out.append(min(float(np.min(np.hypot(dx, dy))), edge))
    return np.array(out)


@pytest.fixture(scope="module")
def office_run():
    occ = office()
    world = World.from_grid(occ, resolution=R_MAP, origin=(0.0, 0.0), start=(0.8, 4.0, 0.0),
                            goal=(10.0, 1.8))
    final, traj, summary = run_episode(world, Params(), jax.random.PRNGKey(0))
    return occ, world, final, jax.device_get(traj), summary


def test_office_map_is_a_map_of_a_few_hundred_cells_and_not_refused(office_run):
    occ, world, _, _, _ = office_run
    assert occ.shape == (160, 240)
    p = Params().for_resolution(R_MAP)
    check_inputs(world, p)                               # the defaults are accepted
    assert (p.rw, p.scan_cells) == (80, 80) and p.window_radius == 4.0


def test_office_run_reaches_the_goal_without_unreported_contact(office_run):
    occ, world, final, traj, summary = office_run
    assert summary["outcome"] == "success", summary
    n = summary["steps"]
    assert 0 < n < int(Params().max_steps)
    pose, new_pose = np.asarray(traj.pose[:n], float), np.asarray(traj.new_pose[:n], float)
    # every step's swept segment, densely sampled, stays clear of the true walls by R
    s = np.linspace(0.0, 1.0, 11)[:, None, None]
    pts = (pose[None, :, :2] + s * (new_pose[None, :, :2] - pose[None, :, :2])).reshape(-1, 2)
    clear = _static_clearance(occ, R_MAP, pts) - Params().robot_radius
    assert clear.min() > 0.0, "a contact the contact test did not report"
    # and the reported clearance is that minimum (up to the sampling of the segments)
    assert summary["min_clearance_static_m"] == pytest.approx(clear.min(), abs=5e-3)
    assert summary["path_length_m"] > 9.0                # through a door, not a shortcut
