"""Where the remaining association and label errors come from (issue 17), on random worlds in
the closed loop (the episodes of `perception_causes.py`).

Association errors (an estimate whose Eq. 12 partner has another truth, `perception_causes`)
are split by whether the mover was in any cluster T earlier (if not, no right partner exists:
it has just come into view) and by the partner's own label in its scan. Label errors are
split by truth class and label, for a moving obstacle by whether it was seen T earlier and
whether the step lies in the first T after it was first seen (NEW is then unavoidable for a
comparison over T), for static structure by the partner's truth.

    PYTHONPATH=$PWD python benchmarks/perception_errors.py [--episodes 128] [--seed 0]
        [--set '{"association": "argmax"}']

Prints the counts and writes ``benchmarks/results/perception_errors[_TAG].json``.
"""
from __future__ import annotations

import argparse
import collections
import json
import math
import sys
from pathlib import Path

import jax
import jax.numpy as jnp
import numpy as np

sys.path.insert(0, str(Path(__file__).resolve().parent.parent))
sys.path.insert(0, str(Path(__file__).resolve().parent))
from common import write_json                     # noqa: E402
from perception_causes import REC_KEYS, WORLD_KEYS    # noqa: E402

from atcm_jax import Params                        # noqa: E402
from atcm_jax import perception_causes as pc       # noqa: E402
from atcm_jax.classification import comparison_lag  # noqa: E402
from atcm_jax.step import rollout_batch            # noqa: E402
from atcm_jax.worldgen import episode_keys, random_world  # noqa: E402

_LAB = "SND"      # STATIC, NEW, DYNAMIC


def episode_errors(rec, w, lag, T, assoc, heading, labels):
    """Add one episode's association errors (count and heading error sum) and label errors."""
    vel = w["dyn_vel"]
    moving = w["dyn_mask"] & (np.hypot(vel[:, 0], vel[:, 1]) > 1e-6)
    for r in pc.attribute(rec, w, lag, T):
        if not r["cause"].startswith("association"):
            continue
        i, k = r["step"], r["slot"]
        j, a, o = i - lag, rec["assoc"][i][k], r["obstacle"]
        seen = bool(np.any(rec["mask"][j] & (rec["truth"][j] == o + 1)))
        key = (r["cause"], "mover seen T earlier" if seen else "mover not seen T earlier",
               "partner " + _LAB[rec["label"][j][a]])
        assoc[key] += 1
        heading[key] += math.degrees(r["heading_err"])
    for i in np.flatnonzero(rec["active"]):
        for k in np.flatnonzero(rec["mask"][i]):
            t, lab = int(rec["truth"][i][k]), int(rec["label"][i][k])
            cls = "static cells" if t == 0 else (
                "moving obstacle" if moving[max(t - 1, 0)] else "still obstacle")
            if (lab == 2) == (cls == "moving obstacle"):
                continue                                    # right
            j = i - lag
            if cls == "moving obstacle":
                seen = j >= 0 and bool(np.any(rec["mask"][j] & (rec["truth"][j] == t)))
                first = int(np.flatnonzero((rec["mask"] & (rec["truth"] == t)).any(1))[0])
                why = ("seen T earlier" if seen else "not seen T earlier") + (
                    ", in the first T after its first sighting" if i - first < lag else "")
            else:
                a = int(rec["assoc"][i][k])
                pt = int(rec["truth"][j][a]) if a >= 0 and j >= 0 else -1
                why = "no partner" if pt < 0 else (
                    "partner static cells" if pt == 0 else "partner an obstacle")
            labels[(cls, _LAB[lab], why)] += 1


def main(argv=None):
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--episodes", type=int, default=128)
    ap.add_argument("--steps", type=int, default=400)
    ap.add_argument("--seed", type=int, default=0)
    ap.add_argument("--set", default="{}", help="Params fields as JSON")
    ap.add_argument("--tag", default="")
    a = ap.parse_args(argv)
    p = Params.from_dict(json.loads(a.set), base=Params())
    lag, T = int(comparison_lag(p)), float(p.T)
    gen = jax.jit(jax.vmap(lambda i: random_world(episode_keys(a.seed, i)[0], p)))
    assoc, heading, labels = collections.Counter(), collections.defaultdict(float), \
        collections.Counter()
    for lo in range(0, a.episodes, 64):
        idx = jnp.arange(lo, min(lo + 64, a.episodes))
        worlds, info = gen(idx)
        keys = jax.vmap(lambda i: episode_keys(a.seed, i)[1])(idx)
        _, traj = rollout_batch(worlds, p, keys, num_steps=a.steps, record=True)
        traj, worlds, info = jax.device_get((traj, worlds, info))
        for b in np.flatnonzero(np.asarray(info["feasible"], bool)):
            rec = {k: np.asarray(getattr(traj, k)[b]) for k in REC_KEYS}
            w = {k: np.asarray(getattr(worlds, k)[b]) for k in WORLD_KEYS}
            episode_errors(rec, w, lag, T, assoc, heading, labels)
    out = {"params_set": json.loads(a.set), "seed": a.seed, "episodes": a.episodes,
           "steps": a.steps,
           "association_errors": [dict(cause=k[0], mover=k[1], partner_label=k[2][-1], n=v,
                                       mean_heading_err_deg=heading[k] / v)
                                  for k, v in assoc.most_common()],
           "label_errors": [dict(truth=k[0], label=k[1], why=k[2], n=v)
                            for k, v in labels.most_common()]}
    print(f"association errors: {sum(assoc.values())}")
    for r in out["association_errors"]:
        print(f"  {r['cause']}, {r['mover']}, partner {r['partner_label']}: n = {r['n']}, "
              f"mean heading error {r['mean_heading_err_deg']:.1f} deg")
    print(f"label errors: {sum(labels.values())}")
    for r in out["label_errors"]:
        print(f"  {r['truth']} called {r['label']} ({r['why']}): {r['n']}")
    name = "perception_errors" + (f"_{a.tag}" if a.tag else "") + ".json"
    write_json(Path(__file__).resolve().parent / "results" / name, out)


if __name__ == "__main__":
    main()
