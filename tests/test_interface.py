"""INTERFACE.md's Python names work as documented."""
import jax
import numpy as np

import atcm_jax
from atcm_jax import Params, World, rollout, scan


def test_interface_snippet():
    params = Params()
    occ = np.zeros((20, 20), bool)
    occ[8:12, 10] = True
    world = World.from_grid(occ, resolution=0.5, origin=(0.0, 0.0), start=(1.0, 5.0, 0.0),
                            goal=(9.0, 5.0), dynamic=[{"shape": "disc", "radius": 0.3,
                                                       "position": (4.0, 2.0),
                                                       "velocity": (0.0, 0.5)}])
    s = scan(world, pose=(1.0, 5.0, 0.0), t=0.0, params=params)
    assert s.ranges.shape == (361,) and s.hit.shape == (361,)
    final, traj = rollout(world, params, jax.random.PRNGKey(0), num_steps=5)
    assert traj.pose.shape == (5, 3) and int(final.step) == 5
    assert callable(atcm_jax.evaluate) and callable(atcm_jax.tune)
    assert params.replace(lam=1.5).lam == 1.5
