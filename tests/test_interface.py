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


def test_evaluate_gets_one_host_device_per_core(monkeypatch):
    """`atcm-jax evaluate` on a CPU asks XLA for one host device per core, and leaves a device
    count the user set, or a non-CPU platform, alone."""
    import os
    from atcm_jax.cli.common import host_devices_for_batch_work
    cores = len(os.sched_getaffinity(0))
    monkeypatch.delenv("JAX_PLATFORMS", raising=False)
    monkeypatch.setenv("XLA_FLAGS", "--xla_cpu_enable_fast_math=false")
    host_devices_for_batch_work()
    want = f" --xla_force_host_platform_device_count={cores}" if cores > 1 else ""
    assert os.environ["XLA_FLAGS"] == "--xla_cpu_enable_fast_math=false" + want
    for flags, platforms in (("--xla_force_host_platform_device_count=3", "cpu"), ("", "cuda")):
        monkeypatch.setenv("XLA_FLAGS", flags)
        monkeypatch.setenv("JAX_PLATFORMS", platforms)
        host_devices_for_batch_work()
        assert os.environ["XLA_FLAGS"] == flags
