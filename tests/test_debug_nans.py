"""The three paper scenarios run clean under ``jax_debug_nans`` (issue 8): no NaN reaches any
output of the closed loop, with clean scans and with 20 % of the beams dropped (the scanner's
NaN returns stay inside the step: clustering, the window map and prediction must mask them).

With debug_nans on, a NaN in an output of a jitted function makes JAX re-run it op by op and
raise FloatingPointError at the operation that produced it. The call below has the same
signature as the unbatched rollouts of test_properties.py (default static Params, 150 steps,
record=True), so in one pytest session the compiled function is shared.
"""
from __future__ import annotations

import jax
import jax.numpy as jnp
import numpy as np
import pytest

from atcm_jax import Params
from atcm_jax.maps import SCENARIOS, paper_world
from atcm_jax.step import rollout

STEPS = 150


@pytest.mark.parametrize("dropout", [0.0, 0.2])
@pytest.mark.parametrize("name", SCENARIOS)
def test_paper_scenario_runs_clean_under_debug_nans(name, dropout):
    params = Params(dropout=dropout)
    world = paper_world(name, params)
    with jax.debug_nans(True):
        final, traj = rollout(world, params, jax.random.PRNGKey(0), num_steps=STEPS,
                              record=True)
        final, traj = jax.block_until_ready((final, traj))
    # belt and braces: nothing NaN in the state or the records either
    for path, x in jax.tree_util.tree_flatten_with_path((final, traj))[0]:
        x = np.asarray(x)
        if np.issubdtype(x.dtype, np.floating):
            assert not np.isnan(x).any(), jax.tree_util.keystr(path)
    assert int(traj.active.sum()) > 10                    # the episode really ran


def test_debug_nans_catches_a_nan_output():
    """The harness works: a NaN output raises under debug_nans (and not without it)."""
    f = jax.jit(lambda x: jnp.log(x))
    x = jnp.asarray(-1.0, jnp.float32)
    assert np.isnan(float(f(x)))
    with jax.debug_nans(True), pytest.raises(FloatingPointError):
        f(x)
