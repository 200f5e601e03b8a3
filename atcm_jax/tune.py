"""Tuning the Morphin weights eps1..eps4 by gradient descent (SPEC §7; docs/tuning.md).

Adam (optax) on the relaxed objective of `atcm_jax.relaxed` over random training worlds
(episodes ``0..n-1`` of a seed, drawn as `evaluate` draws them), the hard policy's rates on
held-out worlds before and after, and the tuned parameters file that ``--params`` accepts.
"""
from __future__ import annotations

import dataclasses
import functools
import math
import time
from pathlib import Path

import jax
import jax.numpy as jnp
import numpy as np

from .relaxed import (WEIGHT_NAMES, PAPER_WEIGHTS, Objective, eps_of, log_weights,  # noqa: F401
                      make_loss, weights_of)

__all__ = ["training_worlds", "heldout_seed", "heldout_rates", "tau_schedule", "tune",
           "plot_curve", "HELDOUT_SEED_OFFSET", "GEN_CHUNK", "WEIGHT_NAMES", "PAPER_WEIGHTS"]

#: held-out worlds are episodes of seed ``seed + HELDOUT_SEED_OFFSET`` (training: ``seed``)
HELDOUT_SEED_OFFSET = 1_000_003


#: training worlds are generated in chunks of this many (one compiled generator for any n)
GEN_CHUNK = 16


@functools.partial(jax.jit, static_argnames=("n", "params"))
def _gen_worlds(seed, start, n: int, params):
    from .worldgen import episode_keys, random_world
    idx = start + jnp.arange(n)

    def one(i):
        kw, kr = episode_keys(seed, i)
        w, info = random_world(kw, params)
        return w, info["feasible"], kr
    return jax.vmap(one)(idx)


def training_worlds(seed: int, n: int, params, start: int = 0):
    """Episodes ``start .. start+n-1`` of seed `seed` (as `evaluate` draws them): ``(World
    batch, feasible [n], rollout keys [n, 2])``."""
    parts = [_gen_worlds(jnp.asarray(seed, jnp.int32), jnp.asarray(start + c, jnp.int32),
                         GEN_CHUNK, params) for c in range(0, n, GEN_CHUNK)]
    return jax.tree_util.tree_map(lambda *xs: jnp.concatenate(xs)[:n], *parts)


def heldout_seed(seed: int) -> int:
    return int(seed) + HELDOUT_SEED_OFFSET


def tau_schedule(tau, iters: int) -> np.ndarray:
    """``tau`` a number (constant) or ``(start, end)``: geometric annealing over `iters`."""
    if isinstance(tau, (int, float, np.floating, np.integer)):
        t0 = t1 = float(tau)
    else:
        t0, t1 = (float(x) for x in tau)
    if not (t0 > 0 and t1 > 0 and math.isfinite(t0) and math.isfinite(t1)):
        raise ValueError(f"tune: tau must be positive and finite (got {tau!r})")
    if iters == 1:
        return np.array([t0])
    return t0 * (t1 / t0) ** (np.arange(iters) / (iters - 1))


# ------------------------------------------------------------------------------- tune ------
def _check_int(name, v, lo):
    if isinstance(v, bool) or not isinstance(v, (int, np.integer)) or v < lo:
        raise ValueError(f"tune: {name} must be an integer >= {lo} (got {v!r})")
    return int(v)


def heldout_rates(params, n: int, seed: int, num_steps: int, batch: int = 64,
                  progress=None, records: bool = False) -> dict:
    """Hard-policy rates over the feasible ones of `n` held-out random worlds
    (`evaluate.evaluate`, seed `seed`) with Wilson 95 % intervals, the mean time to goal of
    the successes with a normal 95 % interval, and the fraction of steps that ran Morphin.
    ``records=True`` adds ``outcomes`` and ``times`` (per feasible episode, by index)."""
    from .evaluate import evaluate
    s = evaluate(n, params, batch=min(batch, n), seed=seed, num_steps=num_steps,
                 progress=progress)
    recs = sorted((r for r in s["records"] if r["feasible"]), key=lambda r: r["episode"])
    times = np.array([r["time_to_goal_s"] for r in recs if r["outcome"] == "success"], float)
    out = {"episodes": s["feasible"], "seed": seed, "steps": num_steps}
    for o in ("success", "collision", "timeout"):
        out[f"{o}_rate"] = s[f"{o}_rate"]
        out[f"{o}_ci95"] = s[f"{o}_ci95"]
    out["mean_time_s"] = float(times.mean()) if len(times) else None
    if len(times) > 1:
        half = 1.959963984540054 * times.std(ddof=1) / math.sqrt(len(times))
        out["mean_time_ci95"] = [float(times.mean() - half), float(times.mean() + half)]
    else:
        out["mean_time_ci95"] = None
    n_steps = sum(r["steps"] for r in recs)
    out["morphin_step_fraction"] = (sum(r["act_morphin"] for r in recs) / n_steps
                                    if n_steps else None)
    if records:
        out["outcomes"] = [r["outcome"] for r in recs]
        out["times"] = [r["time_to_goal_s"] for r in recs]
    return out


def tune(n_episodes: int = 64, iters: int = 20, params=None, seed: int = 0, out=None,
         lr: float = 0.1, batch: int = 16, tau=(0.3, 0.03), steps: int | None = None,
         heldout: int = 64, heldout_batch: int = 64, progress=None,
         objective: Objective = Objective(), clip: float = 1.0, init_weights=None,
         figure: bool = True) -> dict:
    """Tune eps1..eps4 by Adam on the relaxed objective over random training worlds.

    n_episodes: training worlds (episodes ``0..n-1`` of `seed`); each of the `iters`
    iterations takes `batch` of them (a reshuffled cycle) and one relaxed rollout of `steps`
    control steps each (default ``params.max_steps``), so the tuning uses ``iters * batch``
    rollouts. lr: Adam's step (optax, after clipping the gradient's norm to `clip`). tau: a
    number or ``(start, end)`` (geometric annealing). heldout: held-out episodes (seed
    ``seed + HELDOUT_SEED_OFFSET``) for the hard policy before and after (0: skip).
    progress: None or ``f(i, iters, loss, tau)``, called after every iteration. out: a folder for
    ``tuned_params.json`` (and ``tune_curve.png``), written atomically.

    Returns ``initial_weights, tuned_weights, train_loss (list), heldout_before,
    heldout_after, tau, rollouts, params`` (the full tuned Params as a dict), ...
    """
    import optax

    from .atomic import write_json
    from .params import PAPER_RULES, Params
    params = Params() if params is None else params
    if not isinstance(params, Params):
        raise ValueError("tune: params must be a Params")
    # the relaxed step (`relaxed.act`) has the paper's control rules only: tune, evaluate the
    # held-out worlds and write the result with the livelock rules off, so that the policy
    # tuned is the policy measured and the one the written parameters run
    params = params.replace(**PAPER_RULES)
    n_episodes = _check_int("episodes", n_episodes, 1)
    iters = _check_int("iters", iters, 1)
    batch = _check_int("batch", batch, 1)
    heldout = _check_int("heldout", heldout, 0)
    seed = _check_int("seed", seed, 0)
    if seed + HELDOUT_SEED_OFFSET > 2 ** 31 - 1:
        raise ValueError(f"tune: seed must be < {2 ** 31 - 1 - HELDOUT_SEED_OFFSET}")
    steps = int(params.max_steps) if steps is None else _check_int("steps", steps, 1)
    if isinstance(lr, bool) or not isinstance(lr, (int, float)) \
            or not (lr > 0 and math.isfinite(lr)):
        raise ValueError(f"tune: lr must be positive and finite (got {lr!r})")
    if not (clip > 0):
        raise ValueError(f"tune: clip must be positive (got {clip!r})")
    taus = tau_schedule(tau, iters)
    batch = min(batch, n_episodes)
    w0 = weights_of(params) if init_weights is None else tuple(float(x) for x in init_weights)
    u = log_weights(w0)
    u_mean = jnp.mean(u)
    outdir = None if out is None else Path(out)
    if outdir is not None:
        if outdir.exists() and not outdir.is_dir():
            raise ValueError(f"tune: --out {outdir} is not a folder")

    worlds, feasible, keys = training_worlds(seed, n_episodes, params)
    vg = make_loss(params, steps, objective)
    opt = optax.chain(optax.clip_by_global_norm(clip), optax.adam(lr))
    state = opt.init(u)
    rng = np.random.default_rng(seed)
    order = np.array([], np.int64)
    losses, hist_w, grads = [], [], []
    t0 = time.perf_counter()
    for i in range(iters):
        if len(order) < batch:
            order = np.concatenate([order, rng.permutation(n_episodes)])
        sel, order = order[:batch], order[batch:]
        wb = jax.tree_util.tree_map(lambda x: x[sel], worlds)
        loss, g, _, _ = vg(u, u_mean, jnp.asarray(taus[i], jnp.float32), wb, keys[sel],
                           feasible[sel])
        g = jnp.asarray(np.where(np.isfinite(g), g, 0.0), jnp.float32)
        upd, state = opt.update(g, state, u)
        u = optax.apply_updates(u, upd)
        losses.append(float(loss))
        grads.append([float(x) for x in np.asarray(g)])
        hist_w.append([float(x) for x in np.asarray(eps_of(u, u_mean))])
        if progress is not None:
            progress(i + 1, iters, float(loss), float(taus[i]))
    train_s = time.perf_counter() - t0
    tuned = tuple(float(x) for x in np.asarray(eps_of(u, u_mean)))
    p0 = params.replace(**dict(zip(WEIGHT_NAMES, w0)))
    p1 = params.replace(**dict(zip(WEIGHT_NAMES, tuned)))
    hs = heldout_seed(seed)
    before = heldout_rates(p0, heldout, hs, steps, heldout_batch) if heldout else {}
    after = heldout_rates(p1, heldout, hs, steps, heldout_batch) if heldout else {}
    result = {
        "initial_weights": dict(zip(WEIGHT_NAMES, w0)),
        "tuned_weights": dict(zip(WEIGHT_NAMES, tuned)),
        "train_loss": losses,
        "heldout_before": before, "heldout_after": after,
        "tau": [float(x) for x in taus], "weights_history": hist_w, "grad_history": grads,
        "rollouts": iters * batch, "episodes": n_episodes, "n_feasible":
            int(np.sum(np.asarray(feasible))), "iters": iters, "batch": batch, "lr": lr,
        "steps": steps, "seed": seed, "heldout_seed": hs, "train_s": round(train_s, 2),
        "objective": dataclasses.asdict(objective),
        "params": p1.to_dict(),
    }
    if outdir is not None:
        outdir.mkdir(parents=True, exist_ok=True)
        path = outdir / "tuned_params.json"
        write_json(path, result)
        result["out"] = str(path)
        if figure:
            result["figure"] = str(plot_curve(result, outdir / "tune_curve.png"))
    return result


def plot_curve(result: dict, path, extra=None):
    """Learning curve: relaxed training loss per iteration (and tau), optionally `extra`
    ``{label: (iterations, values)}`` series (e.g. the hard objective)."""
    from .plot import pyplot, save_figure
    fig, ax = pyplot().subplots(figsize=(6.4, 4))
    it = np.arange(1, len(result["train_loss"]) + 1)
    ax.plot(it, result["train_loss"], "o-", ms=3, label="relaxed objective (training batch)")
    for label, (x, y) in (extra or {}).items():
        ax.plot(x, y, "s--", ms=4, label=label)
    ax.set_xlabel("iteration")
    ax.set_ylabel("episode objective J (lower is better)")
    ax2 = ax.twinx()
    ax2.plot(it, result["tau"], ":", color="grey")
    ax2.set_ylabel("tau (dotted)")
    ax2.set_yscale("log")
    ax.legend(loc="upper right", fontsize=8)
    ax.set_title("Tuning the Morphin weights (Adam on the relaxed rollout)")
    return save_figure(fig, path)


# ``atcm_jax.tune(...)`` calls `tune` (the package attribute is this module)
from ._callable import make_callable  # noqa: E402

make_callable(__name__, "tune")
