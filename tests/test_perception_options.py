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


def _runs(p, seed, n_batches=2):
    rng = np.random.default_rng(seed)
    out = []
    for _ in range(n_batches):
        wl = [random_world(rng) for _ in range(B)]
        pose0 = np.stack([np.asarray(w.start) for w in wl]).astype(np.float32)
        sp = rng.uniform(0.0, 0.5, B)
        vel = np.stack([sp * np.cos(pose0[:, 2]), sp * np.sin(pose0[:, 2]),
                        rng.uniform(-0.2, 0.2, B)], -1).astype(np.float32)
        out.append((wl, perceive_run(World.stack(wl), pose0, vel, LAG + 1, p)))
    return out


@pytest.mark.parametrize("mode", ["gated", "gated_one_to_one"])
def test_association_matches_reference(mode):
    """Labels, partners and velocities of the gated (one-to-one) association equal the
    reference's on random worlds with moving robots, at the default lag."""
    p = Params(association=mode)
    checked = dyn = ties = 0
    for _, run in _runs(p, 3, n_batches=3):
        cl, per = run[1], run[2]
        for i in range(B):
            at = lambda s: as_ref(take(take(cl, s), i))                     # noqa: E731
            ref = classify_ref(at(LAG), at(0), True, p, mid=at(LAG // 2))
            pi = take(take(per, LAG), i)
            m = np.asarray(take(take(cl, LAG), i).mask)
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
    assert checked > 200 and dyn > 5 and ties <= 0.02 * checked, (checked, dyn, ties)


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
    assert Params.paper(T=1.0).T == 1.0
    with pytest.raises(ValueError, match="association"):
        Params(association="nearest")
    with pytest.raises(ValueError, match="center_fit"):
        Params(center_fit="box")
    with pytest.raises(ValueError, match="fit_min_points"):
        Params(fit_min_points=2)
