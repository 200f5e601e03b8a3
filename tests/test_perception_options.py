"""Issue 17's perception options against the NumPy reference and on hand-made cases: the gated
and one-to-one association (`atcm_jax.association`), the circle-fit centre
(`atcm_jax.circlefit`), and `Params.paper()`."""
import jax.numpy as jnp
import numpy as np
import pytest

from atcm_jax import Params, World
from atcm_jax.association import greedy_one_to_one
from atcm_jax.circlefit import circle_centers
from atcm_jax.classification import DYNAMIC
from atcm_jax.reference import classify_ref, cluster_scan_ref

from perception_cases import B, as_ref, perceive_run, random_world, take

LAG = 10


def _runs(p, seed, n_batches=2, steps=LAG + 1):
    rng = np.random.default_rng(seed)
    out = []
    for _ in range(n_batches):
        wl = [random_world(rng) for _ in range(B)]
        pose0 = np.stack([np.asarray(w.start) for w in wl]).astype(np.float32)
        sp = rng.uniform(0.0, 0.5, B)
        vel = np.stack([sp * np.cos(pose0[:, 2]), sp * np.sin(pose0[:, 2]),
                        rng.uniform(-0.2, 0.2, B)], -1).astype(np.float32)
        out.append((wl, perceive_run(World.stack(wl), pose0, vel, steps, p)))
    return out


@pytest.mark.parametrize("mode,reject,predict,decisive,present,half", [
    ("gated", False, False, True, True, False),
    ("gated_one_to_one", False, False, False, False, True),
    ("gated_one_to_one", True, False, True, False, True),
    ("gated_one_to_one", True, True, True, True, True)])
def test_association_matches_reference(mode, reject, predict, decisive, present, half):
    """Labels, partners and velocities of the gated (one-to-one) association, with the
    static-partner and present-partner rules and with only decisive pairs claiming
    (``assoc_decisive``), equal the reference's on random worlds with moving robots, at the
    default lag."""
    from atcm_jax.classification import STATIC
    p = Params(association=mode, reject_static_partner=reject, assoc_predict=predict,
               assoc_decisive=decisive, reject_present_partner=present, track_halfway=half,
               assoc_chain=False)
    rejected = undecided = still = 0
    checked = dyn = ties = 0
    # the scan at 2 LAG against the one at LAG, which was itself classified (its STATIC labels)
    for _, run in _runs(p, 3, n_batches=3, steps=2 * LAG + 1):
        cl, per = run[1], run[2]
        for i in range(B):
            at = lambda s: as_ref(take(take(cl, s), i))                     # noqa: E731
            lab = np.asarray(per.label[LAG, i])
            prev = dict(at(LAG), static=lab == STATIC, dynamic=lab == DYNAMIC,
                        velocity=np.asarray(per.velocity[LAG, i]))
            mid = at(LAG + LAG // 2)
            ref = classify_ref(at(2 * LAG), prev, True, p, mid=mid)
            if reject:
                bare = classify_ref(at(2 * LAG), at(LAG), True,
                                    p.replace(reject_static_partner=False), mid=mid)
                rejected += int(np.sum((bare["label"] == DYNAMIC) & (ref["label"] != DYNAMIC)))
            if present:
                bare = classify_ref(at(2 * LAG), prev, True,
                                    p.replace(reject_present_partner=False), mid=mid)
                still += int(np.sum((bare["label"] == DYNAMIC) & (ref["label"] != DYNAMIC)))
            if decisive and mode == "gated_one_to_one" and not predict:
                # the rule changes partners here: pairs that decide nothing claim nothing
                claim_all = classify_ref(at(2 * LAG), prev, True, p.replace(assoc_decisive=False),
                                         mid=mid)
                undecided += int(np.sum(claim_all["assoc"] != ref["assoc"]))
            pi = take(take(per, 2 * LAG), i)
            m = np.asarray(take(take(cl, 2 * LAG), i).mask)
            ok = ~ref["tie"] & m
            ties += int(np.sum(ref["tie"] & m))
            np.testing.assert_array_equal(pi.label[ok], ref["label"][ok])
            np.testing.assert_array_equal(pi.assoc[ok], ref["assoc"][ok])
            np.testing.assert_allclose(pi.velocity[ok], ref["velocity"][ok], atol=1e-4)
            np.testing.assert_allclose(pi.sigma_max[ok], ref["sigma_max"][ok], atol=1e-5)
            checked += int(ok.sum())
            dyn += int(np.sum(ok & (ref["label"] == DYNAMIC)))
            if mode == "gated_one_to_one":
                a = pi.assoc[m & (pi.assoc >= 0)]
                assert len(a) == len(set(a.tolist()))            # one-to-one
    assert checked > 180 and dyn > 3 and ties <= 0.02 * checked, (checked, dyn, ties)
    assert rejected > 0 or not reject
    assert undecided > 0 or not (decisive and mode == "gated_one_to_one" and not predict)
    assert still > 0 or not present or reject      # (here the static rule takes them first)


def test_gate_rejects_infeasible_partners():
    """No association of the gated modes is farther than obstacle_v_max * T + assoc_slack,
    and the default Eq. 12 does pair clusters farther apart than that on these worlds."""
    far = 0
    for mode in ("argmax", "gated"):
        p = Params(association=mode, obstacle_v_max=0.5, assoc_slack=0.1)
        reach = p.obstacle_v_max * p.T + p.assoc_slack
        for _, run in _runs(p, 4, n_batches=1):
            cl, per = run[1], run[2]
            c_now, c_then, a = cl.center[LAG], cl.center[0], per.assoc[LAG]
            m = cl.mask[LAG] & (a >= 0)
            d = np.linalg.norm(c_now - np.take_along_axis(c_then, np.clip(a, 0, None)[..., None],
                                                          axis=1), axis=-1)
            n_far = int(np.sum(m & (d > reach + 1e-4)))
            if mode == "gated":
                assert n_far == 0
            else:
                far = n_far
    assert far > 0


def test_greedy_one_to_one_hand_made():
    s = np.array([[0.9, 0.8, -np.inf],
                  [0.85, 0.1, 0.2],
                  [-np.inf, -np.inf, -np.inf]], np.float32)        # [K2 = 3, K = 3]
    got = np.asarray(greedy_one_to_one(jnp.asarray(s)))
    # (0, 0) first; row 0 and column 0 gone: (1, 2) = 0.2 beats (1, 1) = 0.1; column 1 left
    np.testing.assert_array_equal(got, [0, -1, 1])
    tie = np.full((2, 2), 0.5, np.float32)                       # ties: row-major order
    np.testing.assert_array_equal(np.asarray(greedy_one_to_one(jnp.asarray(tie))), [0, 1])


def _arc(cx, cy, rad, a0, a1, n):
    a = np.linspace(a0, a1, n)
    return np.stack([cx + rad * np.cos(a), cy + rad * np.sin(a)], -1).astype(np.float32)


def test_circle_fit_hand_made():
    """An arc of a disc fits its centre; a flat run and too few points keep Eq. 6's."""
    p = Params(center_fit="circle")
    pose = jnp.asarray([0.0, 0.0, 0.0])
    arc = _arc(3.0, 0.5, 0.3, np.pi - 1.0, np.pi + 1.0, 20)      # the side facing the robot
    line = np.stack([np.full(20, 2.0), np.linspace(-0.5, 0.5, 20)], -1).astype(np.float32)
    few = arc[:3]
    pts = np.concatenate([arc, line, few])
    bc = np.concatenate([np.zeros(20), np.ones(20), np.full(3, 2)]).astype(np.int32)
    K = 4
    center = np.zeros((K, 2), np.float32)
    center[:3] = [arc.mean(0), line.mean(0), few.mean(0)]
    mask = np.array([True, True, True, False])
    fit, used = circle_centers(jnp.asarray(pts), jnp.asarray(bc), jnp.asarray(center),
                               jnp.asarray(mask), pose, p)
    fit, used = np.asarray(fit), np.asarray(used)
    np.testing.assert_array_equal(used, [True, False, False, False])
    np.testing.assert_allclose(fit[0], [3.0, 0.5], atol=1e-3)
    np.testing.assert_allclose(fit[1:3], center[1:3])
    # the polar mean lies on the robot's side, off the centre by a large part of the radius
    assert np.linalg.norm(center[0] - [3.0, 0.5]) > 0.1


def test_circle_fit_matches_reference():
    """The JAX fit equals the reference's on random worlds' scans (where the reference sees
    no decision near its boundaries)."""
    p = Params(center_fit="circle")
    used_any = 0
    for wl, run in _runs(p, 5, n_batches=1):
        s, cl = run[0], run[1]
        for i in range(B):
            for step in (0, LAG):
                c = take(take(cl, step), i)
                ref = cluster_scan_ref(np.asarray(take(take(s, step), i).ranges),
                                       np.asarray(c.pose), np.asarray(wl[i].origin),
                                       float(wl[i].resolution), p)
                same = (np.asarray(c.beam_cluster) == ref["beam_cluster"]).all()
                if not same:
                    continue                                     # a clustering tie
                ok = ref["mask"] & ~ref["fit_tie"]
                np.testing.assert_allclose(np.asarray(c.fit_center)[ok], ref["fit_center"][ok],
                                           atol=2e-3)
                used_any += int(np.sum(ok & np.any(np.abs(ref["fit_center"] - ref["center"])
                                                   > 1e-6, -1)))
    assert used_any > 10


def test_paper_params():
    p = Params.paper()
    assert p.association == "argmax" and p.center_fit == "polar" and p.motion_gate == 0
    assert not (p.reject_static_partner or p.assoc_predict or p.reject_present_partner
                or p.wait_safe or p.track_halfway or p.assoc_chain)
    with pytest.raises(ValueError, match="present_radius"):
        Params(present_radius=0.0)
    with pytest.raises(ValueError, match="chain_gate"):
        Params(chain_gate=-0.5)
    with pytest.raises(ValueError, match="assoc_chain"):
        Params(assoc_chain="yes")
    with pytest.raises(ValueError, match="wait_safe"):
        Params(wait_safe=1)
    assert Params.paper(T=1.0).T == 1.0
    with pytest.raises(ValueError, match="association"):
        Params(association="nearest")
    with pytest.raises(ValueError, match="center_fit"):
        Params(center_fit="box")
    with pytest.raises(ValueError, match="fit_min_points"):
        Params(fit_min_points=2)


# ------------------------------------------------------------------ Kalman tracker --------
def test_tracker_matches_reference_over_a_run():
    """The JAX tracker, fed each step's clusters and labels of random worlds with moving
    robots, keeps the same tracks and gives the same velocities as the reference."""
    import jax
    from atcm_jax.reference import track_step_ref, tracks_init_ref
    from atcm_jax.tracker import track_step, tracks_init
    p = Params(tracker="kalman", center_fit="circle", association="gated_one_to_one")
    f = jax.jit(jax.vmap(lambda tr, c, per: track_step(tr, c, per, p)))
    rng = np.random.default_rng(11)
    wl = [random_world(rng) for _ in range(B)]
    pose0 = np.stack([np.asarray(w.start) for w in wl]).astype(np.float32)
    vel = np.stack([0.2 * np.cos(pose0[:, 2]), 0.2 * np.sin(pose0[:, 2]),
                    np.zeros(B)], -1).astype(np.float32)
    steps = 3 * LAG
    # the inputs: each step's clusters and Eq. 13 perception (the helper's own tracker off)
    run = perceive_run(World.stack(wl), pose0, vel, steps, p.replace(tracker="none"))
    cl, per = run[1], run[2]
    tj = jax.tree_util.tree_map(lambda x: jnp.broadcast_to(x, (B,) + x.shape), tracks_init(p))
    tr = [tracks_init_ref(p) for _ in range(B)]
    live = np.ones(B, bool)
    compared = mature = 0
    for s in range(steps):
        c, pe = take(cl, s), take(per, s)
        tj, pj, _ = f(tj, c, pe)
        tjn = jax.tree_util.tree_map(np.asarray, tj)
        for i in range(B):
            if not live[i]:
                continue
            ci, pi = as_ref(take(c, i)), {k: np.asarray(v) for k, v in take(pe, i).items()}
            tr[i], v, _, _, _, tie = track_step_ref(tr[i], ci, pi, p)
            if tie:
                live[i] = False                       # a rounding-level decision: stop here
                continue
            np.testing.assert_array_equal(tjn.alive[i], [t["alive"] for t in tr[i]])
            for m, t in enumerate(tr[i]):
                if t["alive"]:
                    np.testing.assert_allclose(tjn.x[i, m], t["x"], atol=2e-4)
                    mature += int(t["updates"] >= p.track_min_updates)
            np.testing.assert_allclose(np.asarray(pj.velocity[i]), v, atol=2e-4)
            compared += 1
    assert compared > 0.8 * B * steps and mature > 20, (compared, mature)


def test_tracker_follows_a_constant_velocity_disc():
    """A disc crossing ahead of a robot that drives: once its track is mature the estimate is
    within 5 % and 3 deg (the perception helper runs the tracker after the classification, as
    `step.perceive` does), and it scatters no more than the Eq. 13 estimates."""
    import math
    worlds = World.stack([World.from_grid(
        np.zeros((16, 48), bool), start=(4.0, 4.0, 0.0), goal=(4.0, 4.0), max_dynamic=4,
        dynamic=[dict(shape="disc", radius=0.3, position=(7.5, 2.0), velocity=(0.1, 0.5))])
        for _ in range(B)])
    pose0 = np.tile(np.array([[4.0, 4.0, 0.0]], np.float32), (B, 1))
    vel = np.tile(np.array([[0.2, 0.0, 0.0]], np.float32), (B, 1))
    true_s, true_h = math.hypot(0.1, 0.5), math.atan2(0.5, 0.1)
    spreads = {}
    for mode in ("none", "kalman"):
        p = Params(tracker=mode, center_fit="circle", association="gated_one_to_one")
        _, _, per, q = perceive_run(worlds, pose0, vel, 3 * LAG, p)
        est = []
        for s in range(2 * LAG, 3 * LAG):
            m = int(q.main[s, 0, 0])
            if m >= 0 and int(per.label[s, 0, m]) == DYNAMIC:
                est.append((float(per.speed[s, 0, m]), float(per.heading[s, 0, m])))
        assert len(est) >= LAG // 2, mode
        for sp, hd in est:
            assert abs(sp - true_s) <= 0.05 * true_s and abs(hd - true_h) <= math.radians(3)
        spreads[mode] = np.std([sp for sp, _ in est])
    assert spreads["kalman"] <= spreads["none"] + 1e-3


def test_cause_attribution_hand_made():
    """Each estimate goes to the first cause that applies; a clean pair's error is its
    centres' bias, and lag is 0 for a constant velocity."""
    from atcm_jax import perception_causes as pc
    K = 4
    world = dict(dyn_mask=np.array([True, True, True]), dyn_kind=np.array([0, 0, 1]),
                 dyn_pos=np.array([[0.0, 0.0], [5.0, 0.0], [0.0, 5.0]]),
                 dyn_vel=np.array([[1.0, 0.0], [0.0, 1.0], [0.5, 0.0]]),
                 dyn_t_on=np.zeros(3))
    mask = np.array([[True, True, True, False], [True, True, True, True]])
    rec = dict(t=np.array([0.0, 1.0]), active=np.array([True, True]),
               pose=np.array([[-5.0, 0.0, 0.0]] * 2), mask=mask,
               label=np.array([[1, 1, 1, -1], [2, 2, 2, 0]]),
               # step 0: obstacle 0, obstacle 1, static; step 1: three clusters on obstacle 0,
               # then obstacle 2's box (static-labelled: not an estimate)
               truth=np.array([[1, 2, 0, -1], [1, 1, 1, 3]]),
               assoc=np.array([[-1] * K, [0, 1, 2, 0]]),
               n_points=np.full((2, K), 10),
               center=np.array([[[0.0, 0.0], [5.0, 0.0], [0.0, 3.0], [0, 0]],
                                [[1.1, 0.0], [1.0, 0.5], [1.0, -0.5], [0.5, 5.0]]]),
               velocity=np.array([[[0, 0]] * K,
                                  [[1.1, 0.0], [-4.0, 0.5], [1.0, -3.5], [0, 0]]], float))
    rows = pc.attribute(rec, world, lag=1, T=1.0)
    assert [r["cause"] for r in rows] == ["split / occlusion", "association: other obstacle",
                                          "association: static"]
    assert rows[0]["speed_err"] == pytest.approx(0.1) and rows[0]["bias"] == pytest.approx(0.1)
    assert all(r["lag_err"] == pytest.approx(0.0) for r in rows)
    # one cluster only: centre bias of a disc
    rec1 = {k: (v.copy() if isinstance(v, np.ndarray) else v) for k, v in rec.items()}
    rec1["mask"] = np.array([[True, False, False, False], [True, False, False, False]])
    rows = pc.attribute(rec1, world, lag=1, T=1.0)
    assert [r["cause"] for r in rows] == ["centre bias (disc)"]
    s = pc.summarize_causes(rows)
    assert s["n_estimates"] == 1 and s["causes"]["centre bias (disc)"]["share"] == 1.0
    assert "centre bias (disc)" in pc.cause_table(s)


def test_fig4_accuracy_hand_made():
    """`moving_by_past` splits the clusters on moving obstacles by whether the obstacle was in
    a cluster of the comparison scan; `fig4_accuracy` counts NEW right for those that were
    not, DYNAMIC right only for those that were."""
    from atcm_jax import perception_causes as pc
    K = 3
    world = dict(dyn_mask=np.array([True, True]), dyn_kind=np.zeros(2, int),
                 dyn_pos=np.zeros((2, 2)), dyn_vel=np.array([[0.5, 0.0], [0.0, 0.0]]),
                 dyn_t_on=np.zeros(2))
    # lag 2. Step 0: the mover (truth 1) NEW and a wall; step 1: the mover twice (DYNAMIC,
    # NEW; no comparison scan yet), the still obstacle (truth 2) NEW; step 2: the mover
    # DYNAMIC (seen at step 0), the wall STATIC
    rec = dict(active=np.array([True, True, True]),
               mask=np.array([[True, True, False], [True, True, True], [True, True, False]]),
               truth=np.array([[1, 0, -1], [1, 1, 2], [1, 0, -1]]),
               label=np.array([[1, 1, -1], [2, 1, 1], [2, 0, -1]]))
    past = pc.moving_by_past(rec, world, lag=2)
    assert past["seen T earlier"] == {"STATIC": 0, "NEW": 0, "DYNAMIC": 1}
    assert past["not seen T earlier"] == {"STATIC": 0, "NEW": 2, "DYNAMIC": 1}
    conf = pc.label_confusion(rec, world)
    assert conf["moving obstacle"] == {"STATIC": 0, "NEW": 2, "DYNAMIC": 2}
    # 7 clusters: the issue's accuracy counts the 2 NEW movers wrong (5 / 7), Fig. 4's the
    # DYNAMIC one that no comparison cluster could pair rightly (6 / 7)
    assert sum(sum(v.values()) for v in conf.values()) == 7
    assert pc.fig4_accuracy(conf, past) == pytest.approx(6 / 7)


def test_mover_buckets_hand_made():
    """`mover_buckets` sorts each cluster on a mover into the first bucket that holds, motion
    counted from the start of the current sighting (a gap of more than `gap` steps starts a
    new one) and, for the ceiling, from the first sighting in the episode."""
    from atcm_jax import perception_causes as pc
    p = Params()                                   # dt 0.2, theta_delta 0.2, T 2 s
    S, K = 16, 2
    world = dict(dyn_mask=np.array([True]), dyn_kind=np.zeros(1, int), dyn_pos=np.zeros((1, 2)),
                 dyn_vel=np.array([[0.5, 0.0]]), dyn_t_on=np.zeros(1))
    t = np.arange(S) * 0.2
    centres = np.stack([0.5 * t, np.zeros(S)], -1)[:, None, :] + np.array([2.0, 0.0])
    seen = np.ones(S, bool)
    seen[5:9] = False                              # unseen 4 steps: a new sighting at step 9
    mask = np.zeros((S, K), bool)
    mask[:, 0] = seen
    mask[12, 1] = True                             # step 12: split in two
    truth = np.where(mask, 1, -1)
    label = np.where(mask, 1, -1)                  # all NEW ...
    label[4, 0] = 2                                # ... but step 4 DYNAMIC
    npts = np.full((S, K), 10)
    npts[0, 0] = 2                                 # step 0: two points
    rec = dict(active=np.ones(S, bool), mask=mask, truth=truth, label=label, n_points=npts,
               pose=np.zeros((S, 3)), center=centres.repeat(K, 1))
    b = pc.mover_buckets(rec, world, centres, p)
    # steps 0: < 3 points; 1: moved 0.1 m; 2-4: >= 0.2 m from step 0, sighting 0.4-0.8 s;
    # 9: new sighting, 10: 0.1 m; 11: 0.2 m but 0.4 s old; 12: split (x2); 13-15: 0.8-1.2 s
    assert b[pc.BUCKETS[0]]["NEW"] == 1
    assert b[pc.BUCKETS[1]]["NEW"] == 3           # steps 1, 9, 10
    assert b[pc.BUCKETS[2]]["NEW"] == 2           # steps 2, 11 (0.4 s < chain_min_age)
    assert b[pc.BUCKETS[4]]["NEW"] == 2
    assert b[pc.BUCKETS[5]] == {"STATIC": 0, "NEW": 4, "DYNAMIC": 1}   # 3, 4; 13-15
    assert sum(sum(v.values()) for k, v in b.items() if k in pc.BUCKETS) == int(mask.sum())
    # from the first sighting: only steps 0 (2 points) and 1 (0.1 m) could not be DYNAMIC
    assert b[pc.FIRST_SEEN]["NEW"] == 2
    conf = pc.label_confusion(rec, world)
    assert "at most 0.8462" in pc.bucket_table(b, conf, "t")     # 1 - 2 / 13 clusters


@pytest.mark.parametrize("young,override", [("new", False), ("paper", False),
                                            ("chain", False), ("own", False), ("own", True),
                                            ("own", "intrusion")])
def test_chain_matches_reference(young, override):
    """``assoc_chain``: the chain ids (step to step) and the labels, partners and velocities
    with the chain rule equal the reference's on random worlds with moving robots; the rule
    does reject pairs there (a DYNAMIC outcome without it is NEW with it), and every slot
    that keeps its chain is paired with a slot of the step before, or (``chain_gap`` 2)
    continues a chain across a one-step gap, which happens there too. (The partner rules that
    already refuse most wrong pairs are off, so that the chain rule has pairs to refuse.)
    ``chain_young``: a cluster whose chain has no cluster T back is DYNAMIC only with
    'paper', 'chain' or 'own' (and is, on these worlds), with 'chain' and 'own' at its
    chain's velocity. ``chain_override``: clusters whose chain reaches back T that Fig. 4
    does not call DYNAMIC are DYNAMIC by their own chain (on these worlds too), shown to have
    moved by their place ('place') or by the intrusion test ('intrusion')."""
    from atcm_jax.classification import STATIC, early_lag
    from atcm_jax.reference import chain_ids_ref, chain_past_ref
    from atcm_jax.reference.evasion import intrusion_ref
    by = override if isinstance(override, str) else "place"
    override = bool(override)
    # (the chains broken at merges and splits, the default, with 'own'; without, so that
    # 'paper' too finds pairs to reject on these few worlds)
    p = Params(assoc_chain=True, reject_present_partner=False, reject_static_partner=False,
               motion_gate=0.0, chain_young=young, chain_override=override,
               chain_override_by=by, chain_break="merge_split" if young == "own" else "none")
    el = int(early_lag(p))
    checked = dyn = ties = rejected = ids = kept = bridged = young_dyn = early = over = 0
    n_intr = 0
    for _, run in _runs(p, 5, n_batches=2, steps=2 * LAG + 1):
        cl, per = run[1], run[2]
        for i in range(B):
            at = lambda s: as_ref(take(take(cl, s), i))                     # noqa: E731
            ch = lambda s: np.asarray(per.chain[s, i])                      # noqa: E731
            for s in range(1, 2 * LAG + 1):
                older = [(dict(at(s - g), chain=ch(s - g)), True)
                         for g in range(2, p.chain_gap + 1) if s - g >= 0]
                ref_ids, tie = chain_ids_ref(at(s), dict(at(s - 1), chain=ch(s - 1)), True, s, p,
                                             older=older)
                if tie:
                    continue
                m = at(s)["mask"]
                np.testing.assert_array_equal(ch(s)[m], ref_ids[m])
                ids += int(m.sum())
                last = np.isin(ch(s), ch(s - 1)[at(s - 1)["mask"]])
                kept += int(np.sum(m & last))
                if s >= 2:               # continued across a one-step gap (chain_gap)
                    bridged += int(np.sum(m & ~last & np.isin(ch(s), ch(s - 2)[at(s - 2)["mask"]])))
            for s in (2 * LAG - 4, 2 * LAG - 2, 2 * LAG):
                lab = np.asarray(per.label[s - LAG, i])
                prev = dict(at(s - LAG), static=lab == STATIC, dynamic=lab == DYNAMIC,
                            velocity=np.asarray(per.velocity[s - LAG, i]), chain=ch(s - LAG))
                cur = dict(at(s), chain=ch(s))
                mid = at(s - LAG // 2)
                past = chain_past_ref(cur, [dict(at(s - g), chain=ch(s - g))
                                            for g in range(LAG - 1, 0, -1)], p) \
                    if young in ("chain", "own") else None
                intr = None
                if by == "intrusion":
                    _, intr = intrusion_ref(
                        cur["points"], cur["valid"], cur["beam_cluster"], cur["n_points"],
                        cur["mask"], at(s - el)["pose"],
                        np.asarray(run[0].ranges[s - el, i], np.float16).astype(float), True, p)
                ref = classify_ref(cur, prev, True, p, mid=mid, chain_past=past, intruding=intr)
                n_intr += 0 if intr is None else int(np.sum(intr & cur["mask"]))
                bare = classify_ref(cur, prev, True, p.replace(assoc_chain=False), mid=mid)
                rejected += int(np.sum((bare["label"] == DYNAMIC) & (ref["label"] != DYNAMIC)))
                pi = take(take(per, s), i)
                m = cur["mask"]
                ok = ~ref["tie"] & m
                ties += int(np.sum(ref["tie"] & m))
                np.testing.assert_array_equal(pi.label[ok], ref["label"][ok])
                np.testing.assert_array_equal(pi.assoc[ok], ref["assoc"][ok])
                np.testing.assert_allclose(pi.velocity[ok], ref["velocity"][ok], atol=1e-4)
                checked += int(ok.sum())
                dyn += int(np.sum(ok & (ref["label"] == DYNAMIC)))
                fresh = ~np.isin(cur["chain"], prev["chain"][prev["mask"]])
                young_dyn += int(np.sum(ok & fresh & (pi.label == DYNAMIC)))
                if override:
                    plain = classify_ref(cur, prev, True, p.replace(chain_override=False),
                                         mid=mid, chain_past=past)
                    over += int(np.sum(ok & ~fresh & (ref["label"] == DYNAMIC)
                                       & (plain["label"] != DYNAMIC)))
            for s in (LAG // 2, LAG - 1):     # no comparison scan yet: Fig. 4's NEW, no chain rule
                cur = dict(at(s), chain=ch(s))
                past = chain_past_ref(cur, [dict(at(s - g), chain=ch(s - g))
                                            for g in range(s, 0, -1)], p) \
                    if young in ("chain", "own") else None
                ref = classify_ref(cur, None, False, p, chain_past=past)
                m = cur["mask"]
                np.testing.assert_array_equal(np.asarray(per.label[s, i])[m], ref["label"][m])
                early += int(m.sum())
                assert not np.any(ref["label"][m] == DYNAMIC)
    assert early > 100, early
    assert (young_dyn > 0) == (young != "new"), young_dyn
    if by == "intrusion":
        # on these few worlds intruding clusters occur (compared above) but none whose chain
        # also moved theta_delta: the override by intrusion is measured in docs/perception.md
        assert n_intr > 0, n_intr
    else:
        assert (over > 0) == override, over
    assert checked > 360 and dyn > 5 and ties <= 0.02 * checked, (checked, dyn, ties)
    assert ids > 2000 and 0.5 * ids < kept < ids, (ids, kept)
    assert p.chain_gap == 2 and bridged > 0, bridged
    assert rejected > 0, rejected


def test_chain_break_hand_made():
    """``chain_break``: two clusters that become one start a fresh chain ('merge'); with
    'merge_split' the two halves of a cluster that parts do too; 'none' keeps the greedy
    partner's chain in both; a cluster that merely moves keeps its chain in every mode, and so
    does one that a point or two joins or leaves."""
    from types import SimpleNamespace as NS
    from atcm_jax.classification import chain_ids

    def snap(centres, chain=None, n=None):
        c = np.zeros((4, 2), np.float32)
        c[:len(centres)] = centres
        m = np.arange(4) < len(centres)
        ch = np.zeros(4, np.int32)
        if chain is not None:
            ch[:len(chain)] = chain
        n = np.pad(np.asarray(n if n is not None else [10] * len(centres), np.int32),
                   (0, 4 - len(centres)))
        return NS(mask=jnp.asarray(m), center=jnp.asarray(c), chain=jnp.asarray(ch),
                  n_points=jnp.asarray(n))

    def ids(mode, last, cur):
        p = Params(chain_break=mode)
        return np.asarray(chain_ids(cur, last, True, 7, p))[:int(np.sum(cur.mask))]

    fresh = lambda k: 7 * 4 + k + 1                                          # noqa: E731
    # a mover (chain 5) and a box (chain 9) 0.4 m apart meet in one cluster between them;
    # a wall fragment (chain 3) 3 m away only moves a little
    last = snap([[0.0, 0.0], [0.4, 0.0], [3.0, 0.0]], chain=[5, 9, 3])
    cur = snap([[0.18, 0.05], [3.05, 0.0]])
    assert list(ids("none", last, cur)) == [5, 3]
    assert list(ids("merge", last, cur)) == [fresh(0), 3]
    assert list(ids("merge_split", last, cur)) == [fresh(0), 3]
    # one cluster (chain 5) parts into two
    last = snap([[0.2, 0.0], [3.0, 0.0]], chain=[5, 3])
    cur = snap([[0.0, 0.0], [0.45, 0.0], [3.0, 0.0]])
    assert list(ids("none", last, cur)) == [5, fresh(1), 3]
    assert list(ids("merge", last, cur)) == [5, fresh(1), 3]
    assert list(ids("merge_split", last, cur)) == [fresh(0), fresh(1), 3]
    # a single point (fewer than chain_min_points) that joins or leaves a cluster is no
    # other object: the chain is kept
    last = snap([[0.0, 0.0], [0.4, 0.0]], chain=[5, 9], n=[10, 1])
    assert list(ids("merge_split", last, snap([[0.18, 0.05]]))) == [5]
    last = snap([[0.2, 0.0]], chain=[5])
    cur = snap([[0.0, 0.0], [0.45, 0.0]], n=[10, 2])
    assert list(ids("merge_split", last, cur)) == [5, fresh(1)]


@pytest.mark.parametrize("mode", ["merge", "merge_split"])
def test_chain_break_matches_reference(mode):
    """``chain_break``: the chain ids equal the reference's on random worlds with moving
    robots, and merges (and splits) do break chains there: the reference without the rule
    keeps a partner's chain where the rule starts a fresh one."""
    from atcm_jax.reference import chain_ids_ref
    p = Params(chain_break=mode)
    ids = broken = 0
    for _, run in _runs(p, 7, n_batches=1, steps=LAG + 1):
        cl, per = run[1], run[2]
        for i in range(B):
            at = lambda s: as_ref(take(take(cl, s), i))                     # noqa: E731
            ch = lambda s: np.asarray(per.chain[s, i])                      # noqa: E731
            for s in range(1, LAG + 1):
                older = [(dict(at(s - g), chain=ch(s - g)), True)
                         for g in range(2, p.chain_gap + 1) if s - g >= 0]
                args = (at(s), dict(at(s - 1), chain=ch(s - 1)), True, s)
                ref_ids, tie = chain_ids_ref(*args, p, older=older)
                plain, tie0 = chain_ids_ref(*args, p.replace(chain_break="none"), older=older)
                if tie or tie0:
                    continue
                m = at(s)["mask"]
                np.testing.assert_array_equal(ch(s)[m], ref_ids[m])
                ids += int(m.sum())
                broken += int(np.sum(m & (ref_ids != plain)))
    assert ids > 600 and 0 < broken < 0.2 * ids, (ids, broken)
