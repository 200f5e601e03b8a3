"""`atcm-jax tune`: the Morphin weights by gradient descent on the relaxed rollout."""
from __future__ import annotations

import math
from pathlib import Path

from .common import UsageError, add_common, load_params, parse_numbers, progress_bar

__all__ = ["add_parsers", "cmd_tune"]


def cmd_tune(args) -> dict:
    from ..tune import tune
    for name, lo in (("episodes", 1), ("iters", 1), ("batch", 1), ("heldout", 0), ("steps", 1)):
        v = getattr(args, name)
        if v is not None and v < lo:
            raise UsageError(f"--{name}: must be >= {lo} (got {v})")
    if not (args.lr > 0 and math.isfinite(args.lr)):
        raise UsageError(f"--lr: must be positive (got {args.lr})")
    if args.seed < 0:
        raise UsageError(f"--seed: must be >= 0 (got {args.seed})")
    tau = parse_numbers(args.tau, "tau", (1, 2), positive=True, what="T or T0,T1")
    tau = tau[0] if len(tau) == 1 else tuple(tau)
    out = Path(args.out)
    if out.exists() and not out.is_dir():
        raise UsageError(f"--out: {out} exists and is not a folder")
    params = load_params(args)
    bar = progress_bar(args, args.iters, unit="iters")
    try:
        r = tune(n_episodes=args.episodes, iters=args.iters, params=params, seed=args.seed,
                 out=out, lr=args.lr, batch=args.batch, tau=tau, steps=args.steps,
                 heldout=args.heldout,
                 progress=None if bar is None else
                 (lambda i, n, loss, t: bar(i, n, loss=f"{loss:.4f}", tau=f"{t:.3g}")))
    finally:
        if bar is not None:
            bar.close()
    keys = ("initial_weights", "tuned_weights", "train_loss", "heldout_before",
            "heldout_after", "tau", "rollouts", "steps", "seed", "heldout_seed", "out",
            "figure")
    return {k: r[k] for k in keys if k in r}


def add_parsers(sub) -> None:
    t = sub.add_parser("tune", help="tune the Morphin weights eps1..eps4 by gradient descent "
                                    "on a differentiable relaxation")
    t.add_argument("--episodes", type=int, default=64, help="training worlds (default 64)")
    t.add_argument("--iters", type=int, default=20, help="Adam iterations (default 20)")
    t.add_argument("--batch", type=int, default=16, help="worlds per iteration (default 16)")
    t.add_argument("--steps", type=int, default=None,
                   help="control steps per rollout (default max_steps)")
    t.add_argument("--lr", type=float, default=0.1, help="Adam learning rate (default 0.1)")
    t.add_argument("--tau", default="0.3,0.03",
                   help="soft-min temperature T, or T0,T1 annealed geometrically over the "
                        "iterations (default 0.3,0.03)")
    t.add_argument("--heldout", type=int, default=64,
                   help="held-out episodes for before/after rates (default 64; 0 skips)")
    t.add_argument("--out", default="runs/tune",
                   help="folder for tuned_params.json and tune_curve.png (default runs/tune)")
    add_common(t)
    t.set_defaults(func=cmd_tune)
