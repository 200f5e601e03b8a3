"""Params validation and pytree split; World construction, validation and file round trips."""
import dataclasses
import json
import os

import jax
import jax.numpy as jnp
import numpy as np
import pytest

from atcm_jax import Params, World
from atcm_jax.params import NUMERIC_FIELDS, STATIC_FIELDS

from worldgen import random_world


def test_paper_defaults():
    p = Params()
    assert (p.n_beams, p.rw, p.lam, p.resolution) == (361, 8, 1.2, 0.5)
    # theta_delta in metres: the paper's 0.4 cells of 0.5 m
    assert (p.theta_s1, p.theta_s2, p.theta_delta, p.theta_xi) == (0.30, 0.70, 0.2, 0.5)
    assert (p.window_radius, p.range_m, p.ref_cell) == (4.0, 4.0, 0.5)
    assert (p.eps1, p.eps2, p.eps3, p.eps4) == (1.0, 1.0, 1.3, 0.6)
    assert (p.gamma_delta, p.gamma_eta, p.T) == (0.5, 0.5, 2.0)
    assert p.scan_cells == 8 and p.n_arcs == 21


def test_static_and_numeric_split():
    p = Params()
    leaves, treedef = jax.tree_util.tree_flatten(p)
    assert len(leaves) == len(NUMERIC_FIELDS)
    assert {"n_beams", "window_radius", "sensor_range", "resolution", "ref_cell",
            "max_clusters", "max_dynamic", "n_arcs_half", "arc_samples",
            "grid_shape"} <= set(STATIC_FIELDS)
    assert not set(STATIC_FIELDS) & set(NUMERIC_FIELDS)
    # a value change keeps the treedef (no recompile); a shape change does not
    assert jax.tree_util.tree_structure(p.replace(lam=2.0)) == treedef
    assert jax.tree_util.tree_structure(p.replace(n_beams=181)) != treedef
    # vmap sweeps a numeric field
    out = jax.vmap(lambda lam: p.replace(lam=lam).lam * 2)(jnp.asarray([1.0, 2.0]))
    np.testing.assert_allclose(np.asarray(out), [2.0, 4.0])


@pytest.mark.parametrize("field,value", [
    ("resolution", 0.0), ("resolution", -1.0), ("lam", 0.0), ("lam", float("nan")),
    ("n_beams", 1), ("n_beams", 2.5), ("rw", 0), ("max_clusters", 0), ("dropout", 1.0),
    ("dt", 0.0), ("v_max", float("inf")), ("theta_s1", 0.8), ("T", 0.3), ("T", 100.0),
    ("min_points", 0), ("eps3", -1.0), ("head_on_deg", 95.0), ("grid_shape", (1, 20)),
    ("clearing", 1), ("noise_std", "a"),
])
def test_invalid_values_name_the_field(field, value):
    with pytest.raises(ValueError, match=f"Params.{field}"):
        Params().replace(**{field: value})


def test_thresholds_out_of_order_and_unknown_fields():
    with pytest.raises(ValueError, match="theta_s1"):
        Params(theta_s1=0.7, theta_s2=0.3)
    with pytest.raises(ValueError, match="unknown"):
        Params().replace(bogus=1)
    with pytest.raises(ValueError, match="unknown"):
        Params.from_dict({"lam": 1.0, "nope": 2})


def test_params_json_round_trip(tmp_path):
    p = Params(lam=1.5, eps3=2.0, grid_shape=(30, 25))
    f = tmp_path / "p.json"
    f.write_text(json.dumps(p.to_dict()))
    assert Params.load(f) == p
    f.write_text("{not json")
    with pytest.raises(ValueError, match="not valid JSON"):
        Params.load(f)


def _world():
    occ = np.zeros((12, 15), bool)
    occ[3:6, 4:9] = True
    occ[0, :] = True
    dyn = [dict(shape="disc", radius=0.3, position=(6.0, 4.0), velocity=(0.2, -0.1), t_on=1.0),
           dict(shape="box", size=(0.6, 0.4), position=(2.0, 5.0), velocity=(0.0, 0.3),
                t_on=0.0, t_off=9.0)]
    return World.from_grid(occ, resolution=0.5, origin=(-1.0, 2.0), start=(0.0, 4.0, 0.5),
                           goal=(5.0, 6.5), dynamic=dyn)


def _assert_same_world(a, b):
    for f in dataclasses.fields(World):
        np.testing.assert_array_equal(np.asarray(getattr(a, f.name)),
                                      np.asarray(getattr(b, f.name)), err_msg=f.name)


def test_world_is_a_pytree_with_batch_axis():
    w = _world()
    ws = World.stack([w, w, w])
    assert ws.occupancy.shape == (3, 12, 15) and ws.dyn_pos.shape == (3, 8, 2)
    c = jax.vmap(lambda ww: ww.dyn_centers(2.0))(ws)
    np.testing.assert_allclose(np.asarray(c[1, 0]), [6.2, 3.9], atol=1e-6)
    assert np.asarray(w.dyn_present(0.5)).tolist()[:3] == [False, True, False]


@pytest.mark.parametrize("suffix", [".npz", ".yaml"])
def test_world_file_round_trip(tmp_path, suffix):
    w = _world()
    path = tmp_path / f"map{suffix}"
    w.save(path)
    back = World.load(path)
    _assert_same_world(w, back)
    assert not [p for p in os.listdir(tmp_path) if p.endswith(".tmp")]


def test_ros_map_written_by_hand_loads(tmp_path):
    # a map_server map with the usual grey levels: 0 occupied, 254 free, 205 unknown
    img = np.full((4, 6), 254, np.uint8)
    img[0, :] = 0          # top row of the image = largest y
    img[3, 5] = 205        # unknown -> occupied
    from PIL import Image
    Image.fromarray(img).save(tmp_path / "m.png")
    (tmp_path / "m.yaml").write_text(
        "image: m.png\nresolution: 0.25\norigin: [1.0, 2.0, 0.0]\nnegate: 0\n"
        "occupied_thresh: 0.65\nfree_thresh: 0.196\nstart: [1.5, 2.5, 0.0]\ngoal: [2.0, 2.6]\n")
    w = World.load(tmp_path / "m.yaml")
    occ = np.asarray(w.occupancy)
    assert occ.shape == (4, 6)
    assert occ[3].all() and occ[0, 5] and occ[1:3].sum() == 0 and occ[0, :5].sum() == 0
    np.testing.assert_allclose(np.asarray(w.origin), [1.125, 2.125])


@pytest.mark.parametrize("yaml_text,match", [
    ("image: missing.pgm\nresolution: 0.5\norigin: [0, 0, 0]\nstart: [1,1,0]\ngoal: [2,2]\n", "not found"),
    ("image: m.png\nresolution: 0.5\norigin: [0, 0, 0]\nmode: weird\nstart: [1,1,0]\ngoal: [2,2]\n", "mode"),
    ("image: m.png\nresolution: -1\norigin: [0, 0, 0]\nstart: [1,1,0]\ngoal: [2,2]\n", "resolution"),
    ("image: m.png\nresolution: .nan\norigin: [0, 0, 0]\nstart: [1,1,0]\ngoal: [2,2]\n", "resolution"),
    ("image: m.png\nresolution: 0.5\norigin: [0, 0, 0]\n", "no start"),
    ("image: m.png\nresolution: 0.5\norigin: [0, 0, 0]\nstart: [100, 1, 0]\ngoal: [2, 2]\n", "outside the map"),
    ("image: m.png\nresolution: 0.5\norigin: [0, 0, 0]\nstart: [0.5, 0.5, 0]\ngoal: [0, 1.5]\n", "inside an obstacle"),
    ("image: m.png\nresolution: 0.5\norigin: [0, 0, .nan]\nstart: [1,1,0]\ngoal: [2,2]\n", "origin"),
    ("image: notimage.png\nresolution: 0.5\norigin: [0, 0, 0]\nstart: [1,1,0]\ngoal: [2,2]\n", "not a readable image"),
    ("[1, 2", "YAML"),
])
def test_bad_map_files_are_refused(tmp_path, yaml_text, match):
    from PIL import Image
    img = np.full((8, 8), 254, np.uint8)
    img[4, 0] = 0      # cell (0, 3) occupied
    img[6, 1] = 0      # cell (1, 1) occupied
    Image.fromarray(img).save(tmp_path / "m.png")
    (tmp_path / "notimage.png").write_text("hello")
    (tmp_path / "bad.yaml").write_text(yaml_text)
    with pytest.raises(ValueError, match=match):
        World.load(tmp_path / "bad.yaml")


@pytest.mark.parametrize("kwargs,match", [
    (dict(occupancy=np.zeros((4,)), start=(0, 0, 0), goal=(1, 0)), "2-D"),
    (dict(occupancy=np.full((4, 4), np.nan), start=(0, 0, 0), goal=(1, 0)), "NaN"),
    (dict(occupancy=np.full((4, 4), 2.0), start=(0, 0, 0), goal=(1, 0)), "0 and 1"),
    (dict(occupancy=np.array([["a"] * 4] * 4), start=(0, 0, 0), goal=(1, 0)), "bool"),
    (dict(occupancy=np.zeros((4, 4)), resolution=0.0, start=(0, 0, 0), goal=(1, 0)), "resolution"),
    (dict(occupancy=np.zeros((4, 4)), start=(0, 0, np.nan), goal=(1, 0)), "start"),
    (dict(occupancy=np.zeros((4, 4)), start=(0, 0, 0), goal=(10, 0)), "goal.*outside"),
    (dict(occupancy=np.eye(4, dtype=bool), start=(0, 0, 0), goal=(1, 0)), "start.*inside"),
    (dict(occupancy=np.zeros((4, 4)), start=(0, 0, 0), goal=(1, 0),
          dynamic=[dict(shape="disc", radius=0.2, position=(1, 1), velocity=(np.inf, 0))]), "velocity"),
    (dict(occupancy=np.zeros((4, 4)), start=(0, 0, 0), goal=(1, 0),
          dynamic=[dict(shape="star", position=(1, 1))]), "shape"),
    (dict(occupancy=np.zeros((4, 4)), start=(0, 0, 0), goal=(1, 0),
          dynamic=[dict(shape="disc", radius=-1, position=(1, 1))]), "radius"),
    (dict(occupancy=np.zeros((4, 4)), start=(0, 0, 0), goal=(1, 0),
          dynamic=[dict(shape="disc", position=(1, 1), t_on=2.0, t_off=1.0)]), "t_off"),
    (dict(occupancy=np.zeros((4, 4)), start=(0, 0, 0), goal=(1, 0),
          dynamic=[dict(shape="disc", position=(1, 1))] * 9), "max_dynamic"),
])
def test_bad_worlds_are_refused(kwargs, match):
    with pytest.raises(ValueError, match=match):
        World.from_grid(**kwargs)


def test_random_worlds_round_trip_npz(tmp_path):
    rng = np.random.default_rng(0)
    for i in range(5):
        w = random_world(rng)
        w.save(tmp_path / f"w{i}.npz")
        _assert_same_world(w, World.load(tmp_path / f"w{i}.npz"))


@pytest.mark.parametrize("r,rw,scan,clear,patch", [
    (0.5, 8, 8, 1, 2), (0.15, 27, 27, 4, 4), (0.05, 80, 80, 10, 11), (0.02, 200, 200, 25, 26),
    (1.0, 4, 4, 1, 1)])
def test_cell_counts_follow_the_resolution(r, rw, scan, clear, patch):
    """Lengths stay in metres; the static cell counts are derived per resolution (float32
    rounding of a map's r does not add a cell); the reference grid does not move."""
    for res in (r, float(np.float32(r))):
        p = Params().for_resolution(res)
        assert (p.rw, p.scan_cells, p.clear_cells, p.patch_cells) == (rw, scan, clear, patch)
        assert p.ref_rw == 8 and p.window_radius == 4.0 and p.theta_delta == 0.2
        assert (p.patch_cells - 0.5) * res >= p.contact_reach * (1 - 1e-6)
        assert p.clear_cells * res >= p.clearance_reach * (1 - 1e-6)
    p = Params()
    assert p.for_resolution(np.float32(0.5)) is p          # already bound: no new treedef


def test_old_cell_fields_are_converted():
    """`rw` / `range_cells` (cells of the map at `resolution`) are still accepted by the
    constructor, `replace` and old parameter files, whose theta_delta was in cells too."""
    assert Params(rw=6).window_radius == 3.0 and Params(rw=6).rw == 6
    assert Params(rw=8, resolution=0.25).window_radius == 2.0
    assert Params().replace(range_cells=10).sensor_range == 5.0
    assert Params().replace(range_cells=None).sensor_range is None
    old = Params().to_dict()
    for k in ("window_radius", "sensor_range", "ref_cell", "clearance_reach", "contact_reach"):
        old.pop(k)
    old.update(rw=8, range_cells=None, theta_delta=0.4)
    assert Params.from_dict(old) == Params()
    old.update(rw=16, resolution=0.25, theta_delta=0.8)      # an old 0.25 m setting
    p = Params.from_dict(old)
    assert (p.window_radius, p.theta_delta, p.rw) == (4.0, 0.2, 16)
    with pytest.raises(ValueError, match="Params.rw"):
        Params(rw=2.5)
    with pytest.raises(ValueError, match="Params.window_radius"):
        Params(window_radius=-1.0)
    with pytest.raises(ValueError, match="Params.sensor_range"):
        Params(sensor_range=0.0)
    with pytest.raises(ValueError, match="Params.resolution"):
        Params(resolution="a")
