"""Perception quality against ground truth: the JAX measures against the reference on random
worlds, and hand-built cases."""
import jax
import numpy as np
import pytest

from atcm_jax import Params, World
from atcm_jax.classification import DYNAMIC, NEW, NONE, STATIC, Perception
from atcm_jax.clustering import Clusters, raster_size
from atcm_jax.perception_quality import cluster_truth, perception_quality
from atcm_jax.reference import perception_quality_ref

from perception_cases import B, D, as_ref, random_pairs, take, to_numpy

# scan pairs one step apart (T = dt): the Eq. 12 / Eq. 6 estimator, which finds motion over
# one step; the defaults' partner rules are measured at T = 2 s (docs/perception.md)
P = Params(association="argmax", center_fit="polar", reject_static_partner=False,
           assoc_predict=False, reject_present_partner=False, track_halfway=False,
           assoc_chain=False)
K = P.max_clusters
N = P.n_beams


@pytest.fixture(scope="module")
def pairs():
    return random_pairs(2, P, n_batches=6)


def test_quality_matches_reference(pairs):
    n_moving = n_detected = n_motion = 0
    for batch in pairs:
        _, c1, per, q = (to_numpy(x) for x in batch["second"])
        s1 = batch["second"][0]
        for i in range(B):
            ref = perception_quality_ref(as_ref(take(c1, i)), dict(take(per, i).items()),
                                         s1.hit[i], batch["worlds"][i],
                                         float(batch["t0"][i] + batch["params"].T))
            qi = take(q, i)
            for k in ("truth", "moving", "correct", "n_clusters", "n_correct", "present",
                      "moving_obstacle", "detected", "motion_mask", "main", "main_dynamic"):
                np.testing.assert_array_equal(np.asarray(qi[k]), ref[k], err_msg=k)
            for k in ("accuracy", "speed_error", "heading_error", "main_speed_error",
                      "main_heading_error"):
                np.testing.assert_allclose(qi[k], ref[k], atol=1e-5, err_msg=k)
            n_moving += int(ref["moving"].sum())
            n_detected += int(ref["detected"].sum())
            n_motion += int(ref["motion_mask"].sum())
    assert n_moving > 50 and n_detected > 4 and n_motion > 10, (n_moving, n_detected, n_motion)


def _perception(label, speed=None, heading=None):
    z = np.zeros(K, np.float32)
    lab = np.full(K, NONE, np.int32)
    lab[:len(label)] = label
    sp, hd = z.copy(), z.copy()
    if speed is not None:
        sp[:len(speed)], hd[:len(heading)] = speed, heading
    return Perception(label=lab, assoc=np.full(K, -1, np.int32), sigma_max=z, delta=z, xi=z,
                      velocity_raw=np.zeros((K, 2), np.float32),
                      velocity=np.zeros((K, 2), np.float32), speed=sp, heading=hd,
                      robot_velocity=np.zeros(2, np.float32), robot_speed=np.float32(0),
                      robot_heading=np.float32(0))


def test_hand_built_truth_labels_detection_and_errors():
    # obstacle 0 moves at 0.5 m/s along +y, obstacle 1 stands still
    world = World.from_grid(np.zeros((16, 48), bool), start=(1.0, 1.0, 0.0), goal=(1.0, 1.0),
                            dynamic=[dict(radius=0.3, position=(3.0, 1.0), velocity=(0.0, 0.5)),
                                     dict(radius=0.3, position=(3.0, 3.0), velocity=(0, 0))],
                            max_dynamic=D)
    bc = np.full(N, -1, np.int32)
    hit = np.full(N, -1, np.int32)
    # slot 0: beams on obstacle 0, one stray static beam; slot 1: a 1-1 tie static/obstacle 1;
    # slot 2: static cells; slot 3: obstacle 0 again (a smaller fragment); slot 4: obstacle 1
    for k, hits in enumerate([[1, 1, 1, 0], [0, 2], [0, 0, 0], [1, 1], [2, 2, 2]]):
        for j, h in enumerate(hits):
            bc[10 * k + j], hit[10 * k + j] = k, h
    n_points = np.bincount(bc[bc >= 0], minlength=K).astype(np.int32)
    clusters = Clusters(valid=bc >= 0, beam_cluster=bc, point_cell=np.zeros((N, 2), np.int32),
                        points=np.zeros((N, 2), np.float32),
                        mask=n_points > 0, center=np.zeros((K, 2), np.float32),
                        bbox=np.zeros((K, 4), np.int32), n_points=n_points,
                        radius=np.zeros(K, np.float32), pose=np.zeros(3, np.float32),
                        resolution=np.float32(0.5), overflow=np.int32(0),
                        anchor=np.zeros(2, np.int32),
                        raster=np.zeros(raster_size(P), np.uint32))
    quality = jax.jit(perception_quality)
    truth = np.asarray(jax.jit(cluster_truth, static_argnums=(2, 3))(bc, hit, K, D))
    np.testing.assert_array_equal(truth[:6], [1, 0, 0, 1, 2, -1])

    def score(labels, speed=None, heading=None):
        return to_numpy(quality(clusters, _perception(labels, speed, heading), hit, world, 0.0))

    q = score([DYNAMIC, STATIC, NEW, STATIC, STATIC], [0.6, 0, 0, 0, 0],
              [np.pi / 2 + 0.1, 0, 0, 0, 0])
    np.testing.assert_array_equal(q.correct[:5], [True, True, True, False, True])
    assert int(q.n_clusters) == 5 and int(q.n_correct) == 4 and q.accuracy == pytest.approx(0.8)
    np.testing.assert_array_equal(q.detected[:2], [True, False])
    np.testing.assert_array_equal(q.moving_obstacle[:2], [True, False])
    assert q.speed_error[0] == pytest.approx(0.1) and q.heading_error[0] == pytest.approx(0.1)
    assert q.motion_mask[0] and not q.motion_mask[1:].any()
    np.testing.assert_array_equal(q.main[:3], [0, 4, -1])         # largest fragment stands in
    np.testing.assert_array_equal(q.main_dynamic[:2], [True, False])
    assert q.main_speed_error[0] == pytest.approx(0.1)
    # a standing obstacle labelled dynamic: wrong, "detected", but no motion error counted
    q = score([NEW, STATIC, STATIC, NEW, DYNAMIC], [0, 0, 0, 0, 0.2], [0, 0, 0, 0, 1.0])
    np.testing.assert_array_equal(q.correct[:5], [False, True, True, False, False])
    np.testing.assert_array_equal(q.detected[:2], [False, True])
    assert not q.motion_mask.any() and q.main_speed_error[1] == 0
    # heading errors wrap: estimated -179 deg for a true +179 deg is 2 deg off
    world2 = world.replace(dyn_vel=world.dyn_vel.at[0].set(
        0.5 * np.array([np.cos(np.radians(179)), np.sin(np.radians(179))])))
    q = to_numpy(quality(clusters, _perception([DYNAMIC], [0.5], [np.radians(-179)]), hit,
                         world2, 0.0))
    assert q.heading_error[0] == pytest.approx(np.radians(2), abs=1e-5)
