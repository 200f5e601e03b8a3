"""Why episodes fail (issue 15): every episode that does not succeed, classified.

Rolls out the episodes of ``atcm-jax evaluate --seed SEED`` (the default random worlds, episode
``i`` from `worldgen.episode_keys(seed, i)`, `params.max_steps` steps) once per preset, keeping
only a slim per-step trace (pose after the step, action, commanded v and omega), and sorts
every feasible episode that does not succeed into one class:

* ``collision/<static|dynamic>/<standing|turning|moving>``: what it hit (the dynamic clearance
  reached 0, else a static cell) and what the robot did in the step of contact (translation
  > 0: moving; else a turn in place: turning; else standing);
* ``livelock/<pattern>``: a timeout whose last `--still-s` seconds stayed within `--still-m` of
  the final position; pattern: ``2-cycle`` (the action changes in at least 40 % of those
  steps), else the most frequent action of the window (``wait``, ``blocked``, ``continue``,
  ``morphin``);
* ``local_minimum``: a timeout that moved but came no closer to the goal in its last
  `--no-approach-s` seconds than before them (by `--approach-m`);
* ``slow``: a timeout still approaching the goal.

For the collisions while standing or turning with a mover it also counts those whose nearest
mover (true positions) was out of the scanner's field of view or range in most of the last
2 s before contact (`evasion.in_view`): what the robot could not have seen coming; and
those whose nearest mover lay behind the robot at contact (its rear half, bearing from the
heading beyond 90 degrees); and those in whose last 2 s the evasion rule took a step. Of the
collisions whose contact step was WAIT or BLOCKED, with a mover: those whose mover (the
nearest at contact) first formed a cluster (the majority truth of one) `LATE_S` or less
before contact, or in none of the last 3 s (first seen too late for any answer).
Every collision is also counted by the decision of its contact step (``wait``, ``blocked``,
``continue``, ``morphin``; ``/evasion`` where the evasion rule took the step), with the share
of WAIT or BLOCKED steps: issue 15's own measure, as `benchmarks/collision_causes.py` counts.

Presets: ``paper`` (`Params.paper()`: only the paper's rules) and ``default`` (`Params()`), or
any ``NAME:field=value,field=value`` variant of the defaults (``--preset`` repeated). Paired
comparisons (same worlds, same keys) of each preset against the first: success and collision
rates with Wilson 95 % intervals and the exact McNemar p of success.

``--family NAME`` runs the worlds of ``atcm-jax evaluate --family NAME`` instead (e.g.
``clutter``; the presets bound to that family's resolution); ``--worlds DIR [--pairs N]``
those of ``atcm-jax evaluate --worlds DIR --pairs N`` (ROS maps, the presets bound to each
map's resolution, the same start/goal pairs and robot keys).

    PYTHONPATH=$PWD python benchmarks/failure_modes.py [--episodes 512] [--seed 0] [--family F]
        [--worlds DIR [--pairs N]] [--preset paper --preset default]
        [--out benchmarks/results/failure_modes.json]
        [--md TABLE.md]
"""
from __future__ import annotations

import argparse
import collections
import functools
import json
import sys
import time
from pathlib import Path

import jax
import jax.numpy as jnp
import numpy as np

sys.path.insert(0, str(Path(__file__).resolve().parent.parent))
sys.path.insert(0, str(Path(__file__).resolve().parent))
from common import machine_info, write_json        # noqa: E402

from atcm_jax import Params                        # noqa: E402
from atcm_jax.evaluate import mcnemar_exact, wilson  # noqa: E402
from atcm_jax.prediction import ACTION_NAMES       # noqa: E402
from atcm_jax.evasion import in_view             # noqa: E402
from atcm_jax.step import COLLISION, SUCCESS, init_state, step  # noqa: E402
from atcm_jax.atomic import write_bytes as atomic_write_bytes  # noqa: E402
from atcm_jax import worldgen                      # noqa: E402
from atcm_jax import families                      # noqa: E402

ROOT = Path(__file__).resolve().parent.parent
#: a WAIT / BLOCKED collision's mover "seen late": first in a cluster this many seconds or
#: less before contact (1-3 control steps), or in no cluster of the last 3 s
LATE_S = 0.6
#: the contact-step decisions that issue 15 counts as "standing"
WAIT_OR_BLOCKED = ("wait", "blocked")


_FAMILY_OPTS = {}     # family name -> its checked default options (concrete; set by run_preset)


@functools.partial(jax.jit, static_argnames=("num_steps", "family", "wopts"))
def _rollout_slim(seed, idx, params, num_steps, family=None, wopts=()):
    """The episodes ``idx`` of seed `seed` (as `evaluate` builds them): final state, feasibility
    and the slim trace ``xy [B, T, 2], action [B, T], v [B, T], omega [B, T], active [B, T]``.
    `family`: None (`worldgen.random_world`) or a `families.FAMILIES` name with its default
    options (as ``atcm-jax evaluate --family NAME``); `wopts`: ``((name, value), ...)``,
    `worldgen.random_world` options of the random worlds (a preset's ``world.NAME``)."""
    kw, kr = jax.vmap(lambda i: worldgen.episode_keys(seed, i))(idx)
    if family is None:
        worlds, info = jax.vmap(lambda k: worldgen.random_world(k, params, **dict(wopts)))(kw)
    else:
        o = _FAMILY_OPTS[family]
        worlds, info = jax.vmap(lambda k: families.family_world_checked(family, k, params,
                                                                        o))(kw)
    return _slim(worlds, kr, info["feasible"], params, num_steps)


@functools.partial(jax.jit, static_argnames=("num_steps",))
def _rollout_slim_maps(worlds, seed, members, params, num_steps):
    """`_rollout_slim` on the worlds of a map set (``atcm-jax evaluate --worlds DIR``): world
    `members` ``[B]`` (their global indices) with the robot keys `evaluate` gives them."""
    _, kr = jax.vmap(lambda i: worldgen.episode_keys(seed, i))(members)
    return _slim(worlds, kr, jnp.ones(members.shape, bool), params, num_steps)


def _slim(worlds, kr, feasible, params, num_steps):
    vstep = jax.vmap(step, in_axes=(0, 0, None))
    state = jax.vmap(init_state, in_axes=(0, None, 0))(worlds, params, kr)

    def nearest_in_view(w, pose, t):
        # whether the nearest present mover (true positions) lies in the scanner's field of
        # view and range from `pose`, and whether it lies behind the robot (bearing from the
        # heading beyond 90 degrees)
        z = w.dyn_centers(t)
        on = w.dyn_present(t)
        d2 = jnp.where(on, jnp.sum((z - pose[:2]) ** 2, -1), jnp.inf)
        k = jnp.argmin(d2)
        rel = z[k] - pose[:2]
        behind = rel[0] * jnp.cos(pose[2]) + rel[1] * jnp.sin(pose[2]) < 0
        found = jnp.isfinite(d2[k])
        return (found & in_view(pose, z[k], params), found & behind,
                jnp.where(found, k, -1).astype(jnp.int8))

    def clustered(mask, truth, n_dyn):
        # bit d: some cluster of this scan has mover d as its majority truth (id d + 1)
        d = jnp.arange(n_dyn, dtype=jnp.int32)
        hit = jnp.any(mask[None, :] & (truth[None, :] == d[:, None] + 1), axis=1)
        return jnp.sum(hit.astype(jnp.int32) << d)

    def body(st, _):
        nst, rec = vstep(worlds, st, params)
        # the worlds as this step met them (appearances held back, `motion.hold_spawns`)
        seen, behind, near = jax.vmap(nearest_in_view)(worlds.delayed(nst.dyn_wait),
                                                       rec.pose, rec.t)
        evaded = jnp.zeros_like(rec.active) if rec.evade is None else rec.evade
        in_cl = jax.vmap(clustered, in_axes=(0, 0, None))(rec.mask, rec.truth,
                                                          worlds.dyn_mask.shape[-1])
        slim = (rec.new_pose[:, :2], rec.action.astype(jnp.int8), rec.v, rec.omega, rec.active,
                seen, behind, evaded, near, in_cl)
        return nst, slim

    final, tr = jax.lax.scan(body, state, None, length=num_steps)
    return final, feasible, worlds.goal, tuple(jnp.swapaxes(a, 0, 1) for a in tr)


def classify(outcome, min_clear_dynamic, goal, xy, action, v, omega, active, dt, *,
             still_s=10.0, still_m=0.1, no_approach_s=20.0, approach_m=0.1) -> str:
    """The failure class of one episode (module doc); "success" for a success."""
    if outcome == SUCCESS:
        return "success"
    n = int(active.sum())                      # steps run
    if outcome == COLLISION:
        last = n - 1
        what = "dynamic" if min_clear_dynamic <= 0 else "static"
        doing = ("moving" if abs(v[last]) > 1e-6 else
                 "turning" if abs(omega[last]) > 1e-6 else "standing")
        return f"collision/{what}/{doing}"
    xy, action = xy[:n], action[:n]
    w = max(1, int(round(still_s / dt)))
    tail = xy[-w:]
    if n >= w and np.max(np.hypot(*(tail - xy[-1]).T)) < still_m:
        acts = action[-w:]
        changes = np.mean(acts[1:] != acts[:-1]) if w > 1 else 0.0
        if changes >= 0.4:
            return "livelock/2-cycle"
        return "livelock/" + ACTION_NAMES[int(np.bincount(acts, minlength=4).argmax())]
    m = max(1, int(round(no_approach_s / dt)))
    d = np.hypot(*(xy - goal).T)
    if n > m and d[-m:].min() > d[:-m].min() - approach_m:
        return "local_minimum"
    return "slow"


def family_params(params, family):
    """`params` bound to the resolution of `family`'s worlds (as `evaluate` binds them)."""
    if family is None:
        return params
    o = families.check_family(family, params)
    return params.for_resolution(o["resolution"]) if o.get("resolution") else params


def _map_batches(worlds, pairs, seed, params, episodes, batch):
    """(params, idx, rollout) per batch of a map set's worlds, the first `episodes` of them in
    world order (`worldsets.load_map_set`, as `evaluate --worlds DIR --pairs N`)."""
    from atcm_jax.worldsets import group_worlds, load_map_set
    groups, _, _ = load_map_set(worlds, params, pairs=pairs, seed=seed)
    for g in groups:
        pg = params.for_resolution(g["key"][1])
        w_all = group_worlds(g)
        members = np.asarray(g["members"], np.int32)
        keep = members < episodes
        for b0 in range(0, int(keep.sum()), batch):
            sel = np.nonzero(keep)[0][b0:b0 + batch]
            pad = np.concatenate([sel, np.full(batch - len(sel), sel[-1])])
            wb = jax.tree_util.tree_map(lambda x: x[pad], w_all)
            yield pg, members[sel], (lambda wb=wb, m=members[pad], pg=pg: _rollout_slim_maps(
                wb, jnp.asarray(seed, jnp.uint32), jnp.asarray(m), pg, int(pg.max_steps)))


def _random_batches(seed, params, episodes, batch, family, wopts=()):
    idx_all = np.arange(episodes, dtype=np.int32)
    for b0 in range(0, episodes, batch):
        idx = idx_all[b0:b0 + batch]
        pad = batch - len(idx)
        idx_p = np.concatenate([idx, np.full(pad, idx[-1], np.int32)])
        yield params, idx, (lambda idx_p=idx_p: _rollout_slim(
            jnp.asarray(seed, jnp.uint32), jnp.asarray(idx_p), params, int(params.max_steps),
            family=family, wopts=wopts))


def run_preset(params, seed, episodes, batch, family=None, worlds=None, pairs=None,
               wopts=(), **kw) -> dict:
    if wopts and (family is not None or worlds):
        raise ValueError("failure_modes: world.* preset options apply to the random worlds only")
    params = family_params(params, family)
    if family is not None:
        _FAMILY_OPTS[family] = families.check_family(family, params)
    rows = []
    t0 = time.perf_counter()
    batches = (_map_batches(worlds, pairs, seed, params, episodes, batch) if worlds else
               _random_batches(seed, params, episodes, batch, family, wopts))
    for params, idx, run in batches:
        final, feas, goal, tr = jax.device_get(run())
        xy, action, v, omega, active, seen, behind, evaded, near, in_cl = tr
        w_seen = max(1, int(round(2.0 / float(params.dt))))          # the last 2 s
        w_late = max(1, int(round(3.0 / float(params.dt))))          # the last 3 s
        n_late = int(round(LATE_S / float(params.dt)))
        for j in range(len(idx)):
            cls = classify(int(final.outcome[j]), float(final.min_clear_dynamic[j]), goal[j],
                           xy[j], action[j], v[j], omega[j], active[j], float(params.dt), **kw)
            n_run = int(active[j].sum())
            last = max(n_run - 1, 0)                                 # the last step run
            tail = seen[j, max(0, n_run - w_seen):n_run]
            # the mover nearest at contact: the first of the last 3 s of steps in which it
            # was some cluster's majority truth, in steps before contact (None: in none)
            k = int(near[j, last])
            lead = None
            if k >= 0:
                bits = (in_cl[j, max(0, n_run - w_late):n_run] >> k) & 1
                hits = np.nonzero(bits)[0]
                lead = None if len(hits) == 0 else int(len(bits) - 1 - hits[0])
            rows.append(dict(episode=int(idx[j]), feasible=bool(feas[j]),
                             outcome=int(final.outcome[j]), cls=cls,
                             seen=bool(2 * int(tail.sum()) >= len(tail)),
                             behind=bool(behind[j, last]),
                             evaded=bool(evaded[j, max(0, n_run - w_seen):n_run].any()),
                             mover=k >= 0,
                             late=k >= 0 and (lead is None or lead <= n_late),
                             lead=lead,
                             # the decision of the step of contact, as
                             # benchmarks/collision_causes.py counts it (issue 15's measure)
                             last_action=ACTION_NAMES[int(action[j, last])]
                             + ("/evasion" if bool(evaded[j, last]) else "")))
    wall = time.perf_counter() - t0
    feas = [r for r in rows if r["feasible"]]
    n = len(feas)
    counts = collections.Counter(r["cls"] for r in feas)
    out = dict(episodes=episodes, feasible=n, wall_s=round(wall, 1), classes=dict(
        sorted(counts.items())))
    k_s = counts["success"]
    k_c = sum(v for c, v in counts.items() if c.startswith("collision"))
    k_t = n - k_s - k_c
    for name, k in (("success", k_s), ("collision", k_c), ("timeout", k_t)):
        out[name] = k / n if n else None
        out[f"{name}_ci95"] = list(wilson(k, n))
    k_stand = sum(v for c, v in counts.items() if c.startswith("collision")
                  and not c.endswith("/moving"))
    out["collisions_standing_or_turning_share"] = k_stand / k_c if k_c else None
    # of the collisions with a mover while standing or turning: the nearest mover out of the
    # field of view (or range) in most of the last 2 s before contact; behind the robot at
    # contact (its rear half); the evasion rule took at least one of the last 2 s of steps
    stood = [r for r in feas if r["cls"].startswith("collision/dynamic/")
             and not r["cls"].endswith("/moving")]
    out["collisions_standing_or_turning_unseen"] = sum(not r["seen"] for r in stood)
    out["collisions_standing_or_turning_behind"] = sum(r["behind"] for r in stood)
    out["collisions_standing_or_turning_evading"] = sum(r["evaded"] for r in stood)
    # issue 15's own measure (benchmarks/collision_causes.py): the contact step's decision;
    # "standing" there is a WAIT or BLOCKED decision (a BLOCKED step turns in place)
    collided = [r for r in feas if r["cls"].startswith("collision")]
    out["collisions_by_last_action"] = dict(sorted(collections.Counter(
        r["last_action"] for r in collided).items()))
    k_wb = sum(r["last_action"] in WAIT_OR_BLOCKED for r in collided)
    out["collisions_wait_or_blocked_share"] = k_wb / k_c if k_c else None
    # of those WAIT / BLOCKED collisions with a mover: the mover (nearest at contact) first
    # formed a cluster LATE_S or less before contact, or in none of the last 3 s
    wb = [r for r in collided if r["last_action"] in WAIT_OR_BLOCKED
          and r["cls"].startswith("collision/dynamic/") and r["mover"]]
    out["collisions_wait_or_blocked_with_mover"] = len(wb)
    out["collisions_wait_or_blocked_seen_late"] = sum(r["late"] for r in wb)
    out["per_episode"] = {r["episode"]: r["cls"] for r in feas}
    # every collision's contact decision and how many steps before contact its mover first
    # formed a cluster (None: in none of the last 3 s, or no mover): what a trace starts from
    out["collisions"] = {r["episode"]: dict(last_action=r["last_action"], mover=r["mover"],
                                            lead_steps=r["lead"]) for r in collided}
    return out


def paired(a: dict, b: dict) -> dict:
    common = sorted(set(a["per_episode"]) & set(b["per_episode"]))
    sa = np.array([a["per_episode"][e] == "success" for e in common])
    sb = np.array([b["per_episode"][e] == "success" for e in common])
    only_a, only_b = int(np.sum(sa & ~sb)), int(np.sum(~sa & sb))
    return dict(paired=len(common), success_a=int(sa.sum()), success_b=int(sb.sum()),
                only_a=only_a, only_b=only_b, mcnemar_p=mcnemar_exact(only_a, only_b))


def parse_preset(text: str):
    """``(name, Params, world options)`` of a --preset: ``paper``, ``default`` or
    ``NAME:field=value,...``, where a ``world.NAME`` field is a `worldgen.random_world` option
    (e.g. ``world.clip_movers=false``)."""
    if text == "paper":
        return "paper", Params.paper(), ()
    if text == "default":
        return "default", Params(), ()
    name, _, rest = text.partition(":")
    base = Params.paper() if name.startswith("paper") else Params()
    changes = {}
    for item in filter(None, rest.split(",")):
        k, _, val = item.partition("=")
        # JSON values; Python's True / False / None spellings too
        val = {"True": "true", "False": "false", "None": "null"}.get(val, val)
        try:
            changes[k] = json.loads(val)
        except json.JSONDecodeError:
            changes[k] = val                                   # a bare string option
    wopts = tuple(sorted((k[len("world."):], changes.pop(k)) for k in list(changes)
                         if k.startswith("world.")))
    if wopts:
        worldgen.check_kwargs(base, **dict(wopts))
    return name, base.replace(**changes), wopts


def markdown(res: dict) -> str:
    names = list(res["presets"])
    classes = sorted({c for p in res["presets"].values() for c in p["classes"]}
                     - {"success"})
    lines = [
        "# Failure modes on the " + (f"`{res['family']}` worlds" if res.get("family")
                                     else "default random worlds"),
        "",
        f"`{res['command']}`: {res['episodes']} episodes of seed {res['seed']} "
        "(the worlds of `atcm-jax evaluate --seed` with the same seed"
        + (f" and `--family {res['family']}`" if res.get("family") else "")
        + "), each preset on the "
        "same worlds and keys; rates over the feasible episodes. Classes: "
        "benchmarks/failure_modes.py.",
        "",
        "| | " + " | ".join(names) + " |",
        "|---|" + "---|" * len(names),
    ]

    def cell(p, k):
        n = p["feasible"]
        return f"{k} ({100 * k / n:.1f} %)" if n else "-"
    for rate in ("success", "collision", "timeout"):
        row = [f"{100 * p[rate]:.1f} % [{100 * p[rate + '_ci95'][0]:.1f}, "
               f"{100 * p[rate + '_ci95'][1]:.1f}]" for p in res["presets"].values()]
        lines.append(f"| **{rate}** (95 % Wilson) | " + " | ".join(row) + " |")
    for c in classes:
        lines.append(f"| {c} | " + " | ".join(cell(p, p["classes"].get(c, 0))
                                             for p in res["presets"].values()) + " |")
    lines.append("| collisions while standing or turning, share of collisions | " + " | ".join(
        "-" if p["collisions_standing_or_turning_share"] is None
        else f"{100 * p['collisions_standing_or_turning_share']:.0f} %"
        for p in res["presets"].values()) + " |")
    lines.append("| collisions in a WAIT or BLOCKED step (issue 15's measure), share | "
                 + " | ".join("-" if p.get("collisions_wait_or_blocked_share") is None
                              else f"{100 * p['collisions_wait_or_blocked_share']:.0f} %"
                              for p in res["presets"].values()) + " |")
    lines.append(f"| of those with a mover, first in a cluster <= {LATE_S:g} s before contact "
                 "(within the last 3 s) or not at all | " + " | ".join(
                     "-" if p.get("collisions_wait_or_blocked_with_mover") is None else
                     f"{p['collisions_wait_or_blocked_seen_late']} of "
                     f"{p['collisions_wait_or_blocked_with_mover']}"
                     for p in res["presets"].values()) + " |")
    lines.append("| collisions by the contact step's decision | " + " | ".join(
        ", ".join(f"{k} {v}" for k, v in p.get("collisions_by_last_action", {}).items()) or "-"
        for p in res["presets"].values()) + " |")
    for key, what in (("unseen", "the nearest mover out of view in most of the last 2 s"),
                      ("behind", "the nearest mover behind the robot at contact"),
                      ("evading", "the evasion rule took a step of the last 2 s")):
        lines.append(f"| of those with a mover, {what} | " + " | ".join(
            str(p.get(f"collisions_standing_or_turning_{key}", "-"))
            for p in res["presets"].values()) + " |")
    lines += ["", "Paired comparisons of success (same worlds and keys; exact McNemar):", ""]
    for name, c in res["paired"].items():
        b, a = name.split(" vs ")[0], c.get("against", names[0])
        lines.append(f"- `{b}` against `{a}`: {c['success_b']} vs {c['success_a']} "
                     f"successes of {c['paired']}; only `{b}` {c['only_b']}, only `{a}` "
                     f"{c['only_a']}; p = {c['mcnemar_p']:.3g}")
    lines += ["", "Presets:", ""]
    for name, d in res["preset_fields"].items():
        lines.append(f"- `{name}`: {d}")
    return "\n".join(lines) + "\n"


def write_md(path, res: dict) -> None:
    path = Path(path)
    path.parent.mkdir(parents=True, exist_ok=True)
    atomic_write_bytes(path, markdown(res).encode())


def main(argv=None):
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--episodes", type=int, default=512)
    ap.add_argument("--seed", type=int, default=0)
    ap.add_argument("--batch", type=int, default=256)
    ap.add_argument("--preset", action="append", default=None,
                    help="paper, default or NAME:field=value,... (repeatable)")
    ap.add_argument("--family", default=None,
                    help="world family (atcm_jax.families.FAMILIES; default the random worlds)")
    ap.add_argument("--worlds", default=None, metavar="DIR",
                    help="a directory of ROS maps (or one .yaml), as atcm-jax evaluate "
                         "--worlds: its first --episodes worlds")
    ap.add_argument("--pairs", type=int, default=None,
                    help="random start/goal pairs per map without its own (--worlds)")
    ap.add_argument("--still-s", type=float, default=10.0)
    ap.add_argument("--still-m", type=float, default=0.1)
    ap.add_argument("--no-approach-s", type=float, default=20.0)
    ap.add_argument("--approach-m", type=float, default=0.1)
    ap.add_argument("--out", default=str(ROOT / "benchmarks" / "results" / "failure_modes.json"))
    ap.add_argument("--md", default="",
                    help="also write the markdown table to this file (default: none; "
                    "docs/failure_modes.md is the study the tables are copied into)")
    ap.add_argument("--render", metavar="JSON", default=None,
                    help="only write the markdown table of an earlier run's JSON")
    a = ap.parse_args(argv)
    if a.render:
        write_md(a.md, json.loads(Path(a.render).read_text()))
        return
    presets = [parse_preset(t) for t in (a.preset or ["paper", "default"])]
    kw = dict(still_s=a.still_s, still_m=a.still_m, no_approach_s=a.no_approach_s,
              approach_m=a.approach_m)
    base = Params().to_dict()
    res = dict(command="python benchmarks/failure_modes.py " + " ".join(
        argv if argv is not None else sys.argv[1:]), episodes=a.episodes, seed=a.seed,
        family=a.family, worlds=a.worlds, pairs=a.pairs, thresholds=kw, presets={},
        preset_fields={}, paired={})
    for name, p, wopts in presets:
        r = run_preset(p, a.seed, a.episodes, a.batch, family=a.family, worlds=a.worlds,
                       pairs=a.pairs, wopts=wopts, **kw)
        res["presets"][name] = r
        res["preset_fields"][name] = dict({k: v for k, v in p.to_dict().items()
                                           if base[k] != v},
                                          **{f"world.{k}": v for k, v in wopts})
        print(name, {k: r[k] for k in ("success", "collision", "timeout", "wall_s")},
              json.dumps(r["classes"]), flush=True)
    first = presets[0][0]
    for i, (name, _, _) in enumerate(presets[1:], 1):
        res["paired"][name] = paired(res["presets"][first], res["presets"][name])
        print(name, "vs", first, res["paired"][name], flush=True)
        prev = presets[i - 1][0]
        if prev != first:
            res["paired"][f"{name} vs {prev}"] = dict(
                paired(res["presets"][prev], res["presets"][name]), against=prev)
    res["machine"] = machine_info()
    write_json(a.out, res)
    if a.md:
        write_md(a.md, res)
    print(json.dumps({k: v for k, v in res.items() if k != "presets"}, indent=1))


if __name__ == "__main__":
    main()
