"""The JAX closed loop against the reference closed loop, over whole episodes.

Both sides run their own perception memory (ring buffer, window map, rolling window). Each
reference step starts from the pose the JAX episode had at that step ("teacher forcing"), so a
single float32/float64 near-tie cannot make the rest of two episodes drift apart; free-running
agreement is checked too, up to the first step where the decisions differ.
"""
import jax
import numpy as np
import pytest

from atcm_jax import Params
from atcm_jax.reference.step import init_state_ref, rollout_ref, step_ref
from atcm_jax.step import rollout

from worldgen import random_world, resample_world

# fewer beams, a smaller map: the same geometry at a quarter of the reference's cost
# the paper's rules (tests/test_livelock.py runs issue 15's rules against the reference)
P = Params.paper(n_beams=91, beam_step_deg=2.0, max_steps=60, grid_shape=(12, 12))
STEPS = 45
#: resolution -> (worlds, steps): the paper's grid, and the same worlds resampled at the
#: resolutions of real maps (BARN's 0.15 m, map_server's 0.05 m), fewer and shorter there
#: (the reference's cost grows with the cells)
RESOLUTIONS = {0.5: ((0, 1, 2, 3), STEPS), 0.15: ((0, 1), 30), 0.05: ((1,), 20)}


def _cases():
    rng = np.random.default_rng(42)
    out = []
    while len(out) < 4:
        w = random_world(rng, shape=(12, 12), density=0.08, n_dyn=int(rng.integers(0, 3)))
        if np.hypot(*(np.asarray(w.goal) - np.asarray(w.start[:2]))) > 2.5:
            out.append(w)
    return out


CASES = _cases()


def _worlds(r):
    which, _ = RESOLUTIONS[r]
    return [CASES[i] if r == 0.5 else resample_world(CASES[i], r) for i in which]


_RUNS = {}


def _jax_runs(r):
    if r not in _RUNS:
        steps = RESOLUTIONS[r][1]
        _RUNS[r] = [jax.device_get(rollout(w, P, jax.random.PRNGKey(0), num_steps=steps)[1])
                    for w in _worlds(r)]
    return _RUNS[r]


@pytest.mark.parametrize("r", list(RESOLUTIONS))
def test_teacher_forced_steps_agree(r):
    n_steps = n_same = 0
    Pr = P.for_resolution(r)
    for w, traj in zip(_worlds(r), _jax_runs(r)):
        st = init_state_ref(w, P)
        n = int(np.sum(traj.active))
        for i in range(n):
            st["pose"] = np.asarray(traj.pose[i], float)
            st["t"] = float(traj.t[i])
            st, rec = step_ref(w, st, Pr)
            n_steps += 1
            same = (rec["action"] == int(traj.action[i])
                    and rec["scenario"] == int(traj.scenario[i]))
            if same:
                n_same += 1
                np.testing.assert_allclose(rec["sub_target"], traj.sub_target[i], atol=1e-4)
                np.testing.assert_allclose(rec["new_pose"][:2], traj.new_pose[i][:2], atol=1e-4)
                np.testing.assert_array_equal(rec["label"], traj.label[i])
    assert n_steps >= (100 if r == 0.5 else 20)     # world 1 runs all its steps
    assert n_same == n_steps, f"{n_steps - n_same} of {n_steps} steps decided differently"


@pytest.mark.parametrize("r", list(RESOLUTIONS))
def test_free_running_episodes_agree(r):
    Pr = P.for_resolution(r)
    for w, traj in zip(_worlds(r), _jax_runs(r)):
        _, recs = rollout_ref(w, Pr, RESOLUTIONS[r][1])
        for i, rec in enumerate(recs):
            if not rec["active"]:
                assert not traj.active[i]
                continue
            assert traj.active[i]
            assert (rec["action"], rec["scenario"]) == (int(traj.action[i]), int(traj.scenario[i]))
            np.testing.assert_allclose(rec["new_pose"][:2], traj.new_pose[i][:2], atol=1e-4)


@pytest.mark.parametrize("options", [
    dict(association="gated_one_to_one", center_fit="circle", reject_static_partner=True,
         tracker="kalman"),
    dict(association="gated_one_to_one", center_fit="circle", reject_static_partner=True,
         assoc_chain=True, chain_young="chain")])
def test_teacher_forced_steps_agree_with_the_issue17_options(options):
    """The same with the perception options beyond the paper on (gated one-to-one
    association, circle-fit centres, the static-partner rule, and the Kalman tracker or the
    chains of associations with young chains moving as their own chain)."""
    p = P.replace(**options)
    n_steps = n_same = 0
    for w in CASES[:2]:
        _, traj = jax.device_get(rollout(w, p, jax.random.PRNGKey(0), num_steps=STEPS))
        st = init_state_ref(w, p)
        for i in range(int(np.sum(traj.active))):
            st["pose"] = np.asarray(traj.pose[i], float)
            st["t"] = float(traj.t[i])
            st, rec = step_ref(w, st, p)
            n_steps += 1
            if rec["action"] == int(traj.action[i]) and rec["scenario"] == int(traj.scenario[i]):
                n_same += 1
                np.testing.assert_allclose(rec["new_pose"][:2], traj.new_pose[i][:2], atol=1e-4)
                np.testing.assert_array_equal(rec["label"], traj.label[i])
    assert n_steps >= 40
    assert n_same == n_steps, f"{n_steps - n_same} of {n_steps} steps decided differently"
