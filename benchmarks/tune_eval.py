"""Does gradient tuning of the Morphin weights help? (issue 6)

Everything on random worlds (`atcm_jax.worldgen`), max_steps = --steps:

1. **tau study** on the first --tau-worlds training worlds: for --tau-weights weight vectors
   (the paper's and log-uniform draws in [0.1, 10]^4), the relaxed episode objective at each
   tau against the hard one (same objective, hard arg-min policy): Pearson and Spearman
   correlation of the per-weight mean objectives, mean absolute per-episode difference, and
   how often the episode outcome agrees; and the signal-to-noise ratio of the relaxed
   gradient at the paper's weights (|mean| / standard error over the worlds, per weight).
2. **gradient tuning** (`atcm_jax.tune.tune`) from the paper's weights, Adam, --iters
   iterations of --batch relaxed rollouts over --train training worlds: with the annealed
   tau schedule --tau and with a constant --tau-fixed.
3. **random search** with the same number of rollouts: candidates log-uniform in
   [0.1, 10]^4, each rolled out (hard policy) on the same --batch training worlds, best mean
   hard objective wins.
4. **held-out**: the hard policy's success / collision / timeout rates (Wilson 95 %) and
   mean time to goal (normal 95 %) on --heldout worlds of a disjoint seed, for the paper's
   weights, the random-search winner and both tuned weight sets; paired differences of the
   success rate against the paper's weights (same worlds; bootstrap 95 % interval and the
   exact McNemar p-value).

Writes benchmarks/results/tune_eval.json and .md and figures/tune_curve.png.

    python benchmarks/tune_eval.py            # about 10 minutes on 2 CPU cores
"""
from __future__ import annotations

import argparse
import json
import math
import sys
import time
from pathlib import Path

import jax
import jax.numpy as jnp
import numpy as np

ROOT = Path(__file__).resolve().parent.parent
sys.path.insert(0, str(Path(__file__).resolve().parent))
from common import machine_info, write_json  # noqa: E402

from atcm_jax import Params  # noqa: E402
from atcm_jax import tune as T  # noqa: E402
from atcm_jax import relaxed as R  # noqa: E402


def log_uniform(rng, n, lo=0.1, hi=10.0):
    return np.exp(rng.uniform(math.log(lo), math.log(hi), (n, 4)))


def spearman(a, b):
    ra = np.argsort(np.argsort(a))
    rb = np.argsort(np.argsort(b))
    return float(np.corrcoef(ra, rb)[0, 1])


def mcnemar_p(b, c):
    """Exact two-sided McNemar p-value from the discordant counts b, c."""
    n = b + c
    if n == 0:
        return 1.0
    k = min(b, c)
    p = sum(math.comb(n, i) for i in range(k + 1)) / 2 ** n
    return min(1.0, 2 * p)


class Evaluator:
    """Hard / relaxed objectives of many (weights, world) pairs in fixed batches of `size`
    (one compiled function)."""

    def __init__(self, worlds, keys, params, steps, size):
        self.worlds, self.keys, self.params, self.steps, self.size = \
            worlds, keys, params, steps, size
        self.W = int(keys.shape[0])
        self.u_mean = jnp.mean(T.log_weights(T.PAPER_WEIGHTS))
        self.episodes = 0

    def __call__(self, weights, tau=0.1, hard=True):
        """Objective dicts ``[n_weights, W]`` for weight vectors ``[n, 4]`` on all W worlds."""
        weights = np.asarray(weights, np.float64)
        n, W, size = len(weights), self.W, self.size
        per = size // W
        outs = []
        for c in range(0, n, per):
            chunk = weights[c:c + per]
            pad = np.concatenate([chunk, np.repeat(chunk[-1:], per - len(chunk), 0)])
            U = jnp.asarray(np.repeat(np.log(pad), W, 0), jnp.float32)
            ww = jax.tree_util.tree_map(lambda x: jnp.tile(x, (per,) + (1,) * (x.ndim - 1)),
                                        self.worlds)
            kk = jnp.tile(self.keys, (per, 1))
            r = R.batch_objectives(ww, kk, U, self.u_mean, jnp.float32(tau),
                                   jnp.full(per * W, hard), self.params, num_steps=self.steps)
            r = {k: np.asarray(v).reshape((per, W) + np.shape(v)[1:])[:len(chunk)]
                 for k, v in r.items()}
            outs.append(r)
            self.episodes += len(chunk) * W
        return {k: np.concatenate([o[k] for o in outs]) for k in outs[0]}


def main(argv=None):
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--seed", type=int, default=0)
    ap.add_argument("--steps", type=int, default=300)
    ap.add_argument("--train", type=int, default=64)
    ap.add_argument("--batch", type=int, default=16)
    ap.add_argument("--iters", type=int, default=20)
    ap.add_argument("--lr", type=float, default=0.1)
    ap.add_argument("--tau", default="0.3,0.03")
    ap.add_argument("--tau-fixed", type=float, default=0.1)
    ap.add_argument("--taus", default="0.03,0.1,0.3,1,3")
    ap.add_argument("--tau-weights", type=int, default=16)
    ap.add_argument("--heldout", type=int, default=512)
    ap.add_argument("--eval-size", type=int, default=128, help="episodes per objective call")
    ap.add_argument("--out", default=str(ROOT / "benchmarks/results/tune_eval.json"))
    ap.add_argument("--figure", default=str(ROOT / "figures/tune_curve.png"))
    args = ap.parse_args(argv)
    t_start = time.perf_counter()
    from atcm_jax.cli.common import enable_compilation_cache
    enable_compilation_cache()            # the CLI's persistent XLA cache (ATCM_JAX_CACHE)

    params = Params(max_steps=args.steps)
    S, B = args.steps, args.batch
    res = {"machine": machine_info(), "command": "python benchmarks/tune_eval.py "
           + " ".join(argv if argv is not None else sys.argv[1:]), "args": vars(args)}
    log = lambda *a: print(f"[{time.perf_counter() - t_start:6.1f}s]", *a, flush=True)  # noqa

    # the tuning's own worlds; the study, the monitor and random search use its first B
    worlds, feas, keys = T.training_worlds(args.seed, args.train, params)
    sub = jax.tree_util.tree_map(lambda x: x[:B], worlds)
    ev = Evaluator(sub, keys[:B], params, S, args.eval_size)
    feas_b = np.asarray(feas[:B])
    log(f"{args.train} training worlds, {int(np.sum(np.asarray(feas)))} feasible")

    # ------------------------------------------------------------------ 1. tau study ----
    rng = np.random.default_rng(args.seed + 17)
    Wts = np.concatenate([[T.PAPER_WEIGHTS], log_uniform(rng, args.tau_weights - 1)])
    hard = ev(Wts, hard=True)
    mask = feas_b[None, :]

    def mean_j(J):
        return (J * mask).sum(1) / mask.sum()
    study = {"weights": Wts.tolist(), "hard_mean_J": mean_j(hard["J"]).tolist(),
             "hard_success": ((hard["outcome"] == 1) * mask).sum(1).tolist(), "taus": {}}
    taus = [float(t) for t in args.taus.split(",")]
    u0 = T.log_weights(T.PAPER_WEIGHTS)
    um = jnp.mean(u0)
    for tau in taus:
        r = ev(Wts, tau=tau, hard=False)
        mj, mh = mean_j(r["J"]), mean_j(hard["J"])
        J, g, _ = R.episode_grads(u0, um, jnp.float32(tau), sub, keys[:B], params, num_steps=S)
        g = np.asarray(g)[feas_b]
        se = g.std(0, ddof=1) / math.sqrt(len(g))
        study["taus"][str(tau)] = dict(
            pearson=float(np.corrcoef(mj, mh)[0, 1]), spearman=spearman(mj, mh),
            mad_episode=float(np.abs(r["J"] - hard["J"])[np.broadcast_to(mask, r["J"].shape)]
                              .mean()),
            outcome_agreement=float((r["outcome"] == hard["outcome"])[
                np.broadcast_to(mask, r["J"].shape)].mean()),
            relaxed_mean_J=mj.tolist(), grad_mean=g.mean(0).tolist(), grad_se=se.tolist(),
            grad_snr=(np.abs(g.mean(0)) / np.maximum(se, 1e-12)).tolist(),
            grad_finite=bool(np.all(np.isfinite(g))))
        log(f"tau {tau}: pearson {study['taus'][str(tau)]['pearson']:.2f} "
            f"spearman {study['taus'][str(tau)]['spearman']:.2f} "
            f"MAD {study['taus'][str(tau)]['mad_episode']:.3f} "
            f"agree {study['taus'][str(tau)]['outcome_agreement']:.2f} "
            f"snr {np.round(study['taus'][str(tau)]['grad_snr'], 2)}")
    res["tau_study"] = study

    # -------------------------------------------------------------- 2. gradient tuning ----
    runs = {}
    tau_sched = tuple(float(x) for x in args.tau.split(","))
    for name, tau in (("annealed", tau_sched if len(tau_sched) == 2 else tau_sched[0]),
                      ("fixed", args.tau_fixed)):
        t0 = time.perf_counter()
        r = T.tune(n_episodes=args.train, iters=args.iters, params=params, seed=args.seed,
                   lr=args.lr, batch=B, tau=tau, steps=S, heldout=0)
        r["wall_s"] = time.perf_counter() - t0
        runs[name] = r
        log(f"gradient tuning ({name}, tau {tau}): {r['tuned_weights']} "
            f"in {r['wall_s']:.0f} s, {r['rollouts']} rollouts")
    # hard objective of the iterates on the monitor worlds (the first B training worlds)
    per = args.eval_size // B
    ticks = np.unique(np.round(np.linspace(0, args.iters, per)).astype(int))
    for name, r in runs.items():
        hist = [T.PAPER_WEIGHTS] + [tuple(w) for w in r["weights_history"]]
        m = ev(np.array([hist[i] for i in ticks]), hard=True)
        r["monitor"] = {"iteration": ticks.tolist(), "rollouts": (ticks * B).tolist(),
                        "hard_mean_J": mean_j(m["J"]).tolist(),
                        "hard_success": ((m["outcome"] == 1) * mask).sum(1).tolist()}

    # ------------------------------------------------------------- 3. random search -------
    budget = runs["annealed"]["rollouts"]
    n_cand = budget // B
    cand = log_uniform(np.random.default_rng(args.seed + 29), n_cand)
    rs = ev(cand, hard=True)
    rs_j = mean_j(rs["J"])
    best = int(np.argmin(rs_j))
    rsres = {"candidates": cand.tolist(), "mean_J": rs_j.tolist(),
             "success": ((rs["outcome"] == 1) * mask).sum(1).tolist(), "best": best,
             "best_weights": cand[best].tolist(), "rollouts": n_cand * B,
             "best_so_far_J": np.minimum.accumulate(rs_j).tolist()}
    res["random_search"] = rsres
    log(f"random search: {n_cand} candidates x {B} worlds, best {np.round(cand[best], 3)} "
        f"J {rs_j[best]:.3f} (paper {study['hard_mean_J'][0]:.3f})")

    # ------------------------------------------------------------------ 4. held-out --------
    hs = T.heldout_seed(args.seed)
    settings = {"paper": T.PAPER_WEIGHTS, "random search": tuple(cand[best]),
                "gradient (annealed tau)": tuple(runs["annealed"]["tuned_weights"].values()),
                "gradient (fixed tau)": tuple(runs["fixed"]["tuned_weights"].values())}
    held = {}
    for name, w in settings.items():
        p = params.replace(**dict(zip(T.WEIGHT_NAMES, (float(x) for x in w))))
        held[name] = T.heldout_rates(p, args.heldout, hs, S, batch=64, records=True)
        held[name]["weights"] = [float(x) for x in w]
        log(f"held-out {name}: success {held[name]['success_rate']:.3f} "
            f"{np.round(held[name]['success_ci95'], 3)} time {held[name]['mean_time_s']}")
    base = np.array([o == "success" for o in held["paper"]["outcomes"]])
    boot = np.random.default_rng(args.seed + 5).integers(0, len(base), (4000, len(base)))
    for name, h in held.items():
        x = np.array([o == "success" for o in h["outcomes"]])
        d = x.astype(float) - base
        h["paired_vs_paper"] = dict(
            diff=float(d.mean()), ci95=[float(np.quantile(d[boot].mean(1), 0.025)),
                                        float(np.quantile(d[boot].mean(1), 0.975))],
            wins=int(np.sum(x & ~base)), losses=int(np.sum(~x & base)),
            mcnemar_p=mcnemar_p(int(np.sum(x & ~base)), int(np.sum(~x & base))))
    res["heldout"] = {k: {kk: vv for kk, vv in v.items() if kk not in ("outcomes", "times")}
                      for k, v in held.items()}
    res["gradient"] = {k: {kk: r[kk] for kk in ("initial_weights", "tuned_weights",
                                                 "train_loss", "tau", "weights_history",
                                                 "grad_history", "rollouts", "wall_s",
                                                 "monitor")} for k, r in runs.items()}
    res["wall_s"] = time.perf_counter() - t_start
    write_json(args.out, res)
    from atcm_jax.atomic import write_text
    write_text(Path(args.out).with_suffix(".md"), report(res))
    figure(res, args.figure)
    log(f"wrote {args.out}, {Path(args.out).with_suffix('.md')}, {args.figure}")


def _ci(c):
    return f"[{100 * c[0]:.1f}, {100 * c[1]:.1f}]"


def report(res) -> str:
    a = res["args"]
    L = [f"# Tuning the Morphin weights: held-out evaluation\n",
         f"`{res['command']}` — {res['machine']['cpu']}, {res['machine']['cores']} cores, "
         f"jax {res['machine']['jax']}, {res['wall_s'] / 60:.1f} min. Random worlds, "
         f"max_steps {a['steps']}; training seed {a['seed']}, held-out seed "
         f"{a['seed'] + T.HELDOUT_SEED_OFFSET}.\n",
         "| weights (eps1, eps2, eps3, eps4) | success % (Wilson 95 %) | collision % | "
         "timeout % | mean time to goal s (95 %) | paired success diff vs paper, pp "
         "(95 %), McNemar p |", "|---|---|---|---|---|---|"]
    for name, h in res["heldout"].items():
        w = ", ".join(f"{x:.3g}" for x in h["weights"])
        pv = h["paired_vs_paper"]
        mt = h["mean_time_ci95"]
        L.append(f"| {name}: ({w}) | {100 * h['success_rate']:.1f} {_ci(h['success_ci95'])} | "
                 f"{100 * h['collision_rate']:.1f} {_ci(h['collision_ci95'])} | "
                 f"{100 * h['timeout_rate']:.1f} {_ci(h['timeout_ci95'])} | "
                 f"{h['mean_time_s']:.1f} [{mt[0]:.1f}, {mt[1]:.1f}] | "
                 + ("—" if name == "paper" else
                    f"{100 * pv['diff']:+.1f} [{100 * pv['ci95'][0]:+.1f}, "
                    f"{100 * pv['ci95'][1]:+.1f}], +{pv['wins']}/-{pv['losses']}, "
                    f"p = {pv['mcnemar_p']:.2f}") + " |")
    h0 = next(iter(res["heldout"].values()))
    L.append(f"\n{h0['episodes']} feasible held-out episodes (the same for every row). "
             f"Morphin ran on {100 * h0['morphin_step_fraction']:.1f} % of the steps "
             "with the paper's weights (the weights matter only there).\n")
    g = res["gradient"]["annealed"]
    L.append(f"Budget: gradient tuning {g['rollouts']} relaxed rollouts (+ backward pass) "
             f"per run; random search {res['random_search']['rollouts']} hard rollouts "
             f"({len(res['random_search']['candidates'])} candidates x {a['batch']} worlds).\n")
    rs = res["random_search"]
    L.append(f"On the {a['batch']} training worlds every candidate was rolled out on, the "
             f"random-search candidates' hard objective ranged over "
             f"{min(rs['mean_J']):.3f} .. {max(rs['mean_J']):.3f} (paper weights "
             f"{res['tau_study']['hard_mean_J'][0]:.3f}) and their successes over "
             f"{min(rs['success'])} .. {max(rs['success'])} of {a['batch']} (paper "
             f"{res['tau_study']['hard_success'][0]}).\n")
    L.append("## tau study (relaxed vs hard objective)\n")
    st = res["tau_study"]
    L.append(f"{len(st['weights'])} weight vectors (paper + log-uniform in [0.1, 10]^4) x "
             f"{a['batch']} training worlds. Hard objective per weight vector: "
             + ", ".join(f"{x:.3f}" for x in st["hard_mean_J"]) + ".\n")
    L.append("| tau | Pearson r | Spearman rho | mean abs diff per episode | outcome agreement | "
             "gradient SNR at paper weights (eps1..eps4) |")
    L.append("|---|---|---|---|---|---|")
    for tau, t in st["taus"].items():
        L.append(f"| {tau} | {t['pearson']:.2f} | {t['spearman']:.2f} | {t['mad_episode']:.3f} | "
                 f"{100 * t['outcome_agreement']:.0f} % | "
                 + ", ".join(f"{x:.2f}" for x in t["grad_snr"]) + " |")
    return "\n".join(L) + "\n"


def figure(res, path):
    from atcm_jax.plot import pyplot, save_figure
    plt = pyplot()
    fig, (ax, bx) = plt.subplots(1, 2, figsize=(11, 4))
    B = res["args"]["batch"]
    for name, r in res["gradient"].items():
        it = np.arange(1, len(r["train_loss"]) + 1)
        ax.plot(it * B, r["train_loss"], "o-", ms=3, alpha=0.7,
                label=f"relaxed J, training batch ({name} tau)")
        m = r["monitor"]
        bx.plot(m["rollouts"], m["hard_mean_J"], "s-", label=f"gradient ({name} tau)")
    rs = res["random_search"]
    bx.step((np.arange(len(rs["mean_J"])) + 1) * B, rs["best_so_far_J"], where="post",
            label="random search, best so far")
    bx.axhline(res["tau_study"]["hard_mean_J"][0], color="grey", ls=":", label="paper weights")
    ax.set_xlabel("rollouts used")
    ax.set_ylabel("relaxed objective J")
    ax.set_title("learning curve (each point: a fresh training batch)")
    ax.legend(fontsize=8)
    bx.set_xlabel("rollouts used")
    bx.set_ylabel(f"hard objective J on {B} fixed training worlds")
    bx.set_title("hard policy")
    bx.legend(fontsize=8)
    save_figure(fig, path)


if __name__ == "__main__":
    main()
