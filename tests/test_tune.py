"""Differentiable tuning of the Morphin weights (atcm_jax.tune, issue 6).

* the relaxed rollout's gradient (perception under stop_gradient) equals a central finite
  difference of the same objective with every perception decision replayed (held fixed);
* gradients are finite on 64 random worlds x 30 steps (benchmarks/tune_eval.py checks the
  paper-sized worlds);
* the hard mode of the relaxed step is `step.rollout` (same poses and outcomes);
* the log parameterisation keeps the weights positive; the tuned JSON round-trips through
  `Params.load`; bad CLI inputs exit 2 with one line.

Small worlds and a small scanner (compile time dominates); every test shares one compiled
`episode_grads` (8 worlds x 30 steps). Compiled code goes to a persistent XLA cache
(ATCM_JAX_CACHE, default a folder in the system's temporary directory, as test_evaluate).
"""
from __future__ import annotations

import json
import os
import subprocess
import sys
import tempfile

import jax
import jax.numpy as jnp
import numpy as np
import pytest

CACHE = os.environ.get("ATCM_JAX_CACHE") or os.path.join(
    tempfile.gettempdir(), f"atcm-jax-test-xla-{os.getuid()}")
os.makedirs(CACHE, exist_ok=True)
os.environ["ATCM_JAX_CACHE"] = CACHE
jax.config.update("jax_compilation_cache_dir", CACHE)
jax.config.update("jax_persistent_cache_min_compile_time_secs", 0.5)

from atcm_jax import Params  # noqa: E402
from atcm_jax import tune as T  # noqa: E402
from atcm_jax import relaxed as R  # noqa: E402
from atcm_jax.cli import main  # noqa: E402
from atcm_jax.step import rollout_batch  # noqa: E402

# the tuner's relaxed step has the paper's rules only (not issue 15's livelock rules), so its
# hard mode is the step of Params.paper()
P = Params.paper(n_beams=91, beam_step_deg=2.0, max_clusters=8, n_arcs_half=4, arc_samples=6,
                 boundary_samples=24, grid_shape=(12, 12), history_len=10, rw=6, max_dynamic=4,
                 max_steps=40)
S, B, SEED = 30, 8, 3
U0 = T.log_weights(T.PAPER_WEIGHTS)
UM = jnp.mean(U0)


@pytest.fixture(scope="module")
def worlds():
    return T.training_worlds(SEED, 64, P)


def _batch(worlds, i):
    w, f, k = worlds
    sl = slice(i * B, (i + 1) * B)
    return jax.tree_util.tree_map(lambda x: x[sl], w), f[sl], k[sl]


@pytest.fixture(scope="module")
def first(worlds):
    w, f, k = _batch(worlds, 0)
    hard = jnp.arange(B) >= B // 2           # rows 4..7 run the hard policy
    J, g, out = R.episode_grads(U0, UM, 1.0, w, k, P, num_steps=S, hard=hard)
    return w, k, hard, np.asarray(J), np.asarray(g), out


def test_gradient_matches_finite_differences_with_perception_held_fixed(first):
    w, k, hard, J, g, out = first
    h = 1e-2
    E = jnp.concatenate([jnp.zeros((1, 4)), h * jnp.eye(4), -h * jnp.eye(4)])

    def rep(u, world, c0, pcs, uns, hd):
        p = R.params_with(P, R.eps_of(u, UM), 1.0)
        return R.replay_objective(world, p, c0, pcs, uns, hd)["J"]
    V = jax.jit(jax.vmap(jax.vmap(rep, (0, None, None, None, None, None)),
                         (None, 0, 0, 0, 0, 0)))(U0 + E, w, out["ctrl0"], out["percepts"],
                                                 out["unsafe"], hard)
    V = np.asarray(V)
    # the replay is the rollout at the recorded weights
    np.testing.assert_allclose(V[:, 0], J, rtol=1e-5, atol=1e-6)
    fd = (V[:, 1:5] - V[:, 5:9]) / (2 * h)
    soft = ~np.asarray(hard)
    assert np.abs(g[soft]).max() > 1e-4, "no Morphin step in the soft rows: a vacuous check"
    np.testing.assert_allclose(g[soft], fd[soft], rtol=0.05, atol=2e-4)
    # the hard policy: a piecewise-constant function of the weights
    np.testing.assert_array_equal(g[~soft], 0.0)


def test_hard_mode_is_the_step(first):
    w, k, hard, J, g, out = first
    final, _ = rollout_batch(w, P, k, num_steps=S)
    rows = np.asarray(hard)
    np.testing.assert_array_equal(np.asarray(out["pose"])[rows], np.asarray(final.pose)[rows])
    want = np.where(np.asarray(final.outcome) == 0, 3, np.asarray(final.outcome))[rows]
    np.testing.assert_array_equal(np.asarray(out["outcome"])[rows], want)


def test_gradients_finite_on_64_worlds(worlds):
    n_nonzero = 0
    for i in range(64 // B):
        w, f, k = _batch(worlds, i)
        J, g, _ = R.episode_grads(U0, UM, 1.0, w, k, P, num_steps=S, hard=jnp.zeros(B, bool))
        assert np.all(np.isfinite(np.asarray(J))) and np.all(np.isfinite(np.asarray(g)))
        n_nonzero += int(np.sum(np.any(np.asarray(g) != 0, 1)))
    assert n_nonzero >= 8          # Morphin ran (the weights matter) in a fair share of them


def test_log_parameterisation_keeps_weights_positive():
    u = jnp.array([[-40.0, 3.0, 0.0, 60.0], [1e-3, -1e-3, 5.0, -5.0]])
    e = np.asarray(R.eps_of(u, UM))
    assert np.all(e > 0) and np.all(np.isfinite(e))
    # modulo a common scale: the geometric mean is the paper weights'
    np.testing.assert_allclose(np.exp(np.log(e).mean(1)), np.exp(float(UM)), rtol=1e-5)
    np.testing.assert_allclose(np.asarray(R.eps_of(U0, UM)), T.PAPER_WEIGHTS, rtol=1e-6)
    for bad in ((1, 1, 0, 1), (1, -1, 1, 1), (1, 1, 1), (1, 1, float("nan"), 1)):
        with pytest.raises(ValueError):
            T.log_weights(bad)


def test_tune_writes_json_that_params_load_accepts(tmp_path, capsys):
    pf = tmp_path / "p.json"
    pf.write_text(json.dumps(P.to_dict()))
    out = tmp_path / "tuned"
    rc = main(["tune", "--episodes", "8", "--iters", "2", "--batch", str(B), "--steps",
               str(S), "--lr", "0.5", "--heldout", "0", "--out", str(out), "--params",
               str(pf), "--json", "--seed", str(SEED)])
    assert rc == 0
    res = json.loads(capsys.readouterr().out.strip().splitlines()[-1])
    for key in ("initial_weights", "tuned_weights", "train_loss", "heldout_before",
                "heldout_after"):
        assert key in res
    assert len(res["train_loss"]) == 2 and all(np.isfinite(res["train_loss"]))
    assert res["initial_weights"] == dict(zip(T.WEIGHT_NAMES, T.PAPER_WEIGHTS))
    assert all(v > 0 for v in res["tuned_weights"].values())
    assert res["tuned_weights"] != res["initial_weights"]
    path = out / "tuned_params.json"
    loaded = Params.load(path)
    assert {n: getattr(loaded, n) for n in T.WEIGHT_NAMES} == res["tuned_weights"]
    assert loaded.replace(**res["initial_weights"]) == P
    doc = json.loads(path.read_text())
    assert isinstance(doc["train_loss"], list) and "tuned_weights" in doc
    assert (out / "tune_curve.png").stat().st_size > 0
    assert not [p for p in out.iterdir() if p.name.endswith(".tmp")]


@pytest.mark.parametrize("argv, word", [
    (["--iters", "0"], "--iters"), (["--lr", "-0.1"], "--lr"), (["--lr", "0"], "--lr"),
    (["--episodes", "0"], "--episodes"), (["--tau", "0,1"], "--tau"),
    (["--tau", "abc"], "--tau"), (["--batch", "0"], "--batch"), (["--iters", "x"], "iters")])
def test_bad_inputs_exit_2_with_one_line(argv, word, capsys):
    assert main(["tune", *argv]) == 2
    err = capsys.readouterr().err.strip()
    assert len(err.splitlines()) == 1 and word in err


def test_cli_subprocess_refuses_bad_params_file(tmp_path):
    bad = tmp_path / "bad.json"
    bad.write_text(json.dumps({"eps1": -1.0}))
    root = os.path.dirname(os.path.dirname(os.path.abspath(__file__)))
    env = dict(os.environ, JAX_PLATFORMS="cpu",
               PYTHONPATH=os.pathsep.join([root, os.environ.get("PYTHONPATH", "")]))
    r = subprocess.run([sys.executable, "-m", "atcm_jax", "tune", "--params", str(bad)],
                       capture_output=True, text=True, env=env, cwd=tmp_path)
    assert r.returncode == 2 and len(r.stderr.strip().splitlines()) == 1
    assert "eps1" in r.stderr
    assert not (tmp_path / "runs").exists()


def test_callable_module_and_tau_schedule():
    import atcm_jax
    assert callable(atcm_jax.tune) and atcm_jax.tune.tune is T.tune
    s = T.tau_schedule((1.0, 0.1), 5)
    np.testing.assert_allclose(s, [1.0, 10 ** -0.25, 10 ** -0.5, 10 ** -0.75, 0.1])
    np.testing.assert_allclose(T.tau_schedule(0.3, 3), [0.3] * 3)
    with pytest.raises(ValueError):
        T.tau_schedule((1.0, -1.0), 3)
