"""ROS map_server semantics of `World.load` / `mapio.read_ros_grid` / `mapio.read_ros_map`:
the three modes (trinary, scale, raw), negate, both thresholds, the alpha channel, and what the
simulated world does with unknown cells (``unknown="occupied"`` default, or ``"free"``).
Images are written in the tests, as PGM (by hand, P5) and as PNG (PIL)."""
from __future__ import annotations

import numpy as np
import pytest
from PIL import Image

from atcm_jax import World
from atcm_jax.mapio import read_ros_grid, read_ros_map


def write_pgm(path, img):
    img = np.asarray(img, np.uint8)
    h, w = img.shape
    path.write_bytes(f"P5\n{w} {h}\n255\n".encode() + img.tobytes())


def write_map(tmp_path, img, fmt="pgm", name="m", **yaml_keys):
    """`img` [rows, cols] (grey) or [rows, cols, C] (PNG only); returns the YAML path."""
    img = np.asarray(img, np.uint8)
    image = f"{name}.{fmt}"
    if fmt == "pgm":
        write_pgm(tmp_path / image, img)
    else:
        Image.fromarray(img).save(tmp_path / image)
    keys = dict(image=image, resolution=0.1, origin=[0.0, 0.0, 0.0], negate=0,
                occupied_thresh=0.65, free_thresh=0.196)
    keys.update(yaml_keys)
    text = "".join(f"{k}: {v}\n" for k, v in keys.items())
    (tmp_path / f"{name}.yaml").write_text(text)
    return tmp_path / f"{name}.yaml"


# one image row (row 0 of the image = the top row of the map = the last row of the grid)
ROW = [0, 254, 205, 128, 30, 255]
# p = (255 - v) / 255 of ROW: 1.0, 0.0039, 0.196 (205: just above free_thresh 0.196),
# 0.498, 0.882, 0.0


@pytest.mark.parametrize("fmt", ["pgm", "png"])
def test_trinary_values_and_unknown_both_ways(tmp_path, fmt):
    path = write_map(tmp_path, [ROW, [254] * 6], fmt)
    values, res, origin, meta = read_ros_grid(path)
    assert values.dtype == np.int8 and values.shape == (2, 6)
    np.testing.assert_array_equal(values[1], [100, 0, -1, -1, 100, 0])   # flipped: row 1 = top
    np.testing.assert_array_equal(values[0], [0] * 6)
    assert res == pytest.approx(0.1) and origin == pytest.approx((0.05, 0.05))
    occ, *_ = read_ros_map(path)                                     # default: occupied
    np.testing.assert_array_equal(occ[1], [1, 0, 1, 1, 1, 0])
    occ_free, *_ = read_ros_map(path, unknown="free")
    np.testing.assert_array_equal(occ_free[1], [1, 0, 0, 0, 1, 0])
    assert not occ[0].any() and not occ_free[0].any()
    # World.load passes the choice on
    kw = dict(start=(0.15, 0.05, 0.0), goal=(0.45, 0.05))
    w = World.load(path, **kw)
    np.testing.assert_array_equal(np.asarray(w.occupancy), occ)
    w = World.load(path, unknown="free", **kw)
    np.testing.assert_array_equal(np.asarray(w.occupancy), occ_free)


@pytest.mark.parametrize("fmt", ["pgm", "png"])
def test_negate_swaps_black_and_white(tmp_path, fmt):
    path = write_map(tmp_path, [ROW], fmt, negate=1)
    values, *_ = read_ros_grid(path)
    # p = v / 255: 0.0, 0.996, 0.804, 0.502, 0.118, 1.0
    np.testing.assert_array_equal(values[0], [0, 100, 100, -1, 0, 100])


def test_thresholds_move_the_classes(tmp_path):
    # 128 -> p = 0.498: unknown by default, occupied above a low occupied_thresh, free below
    # a high free_thresh; comparisons are strict as in map_server (p > occ, p < free)
    img = [[128, 205, 0]]
    assert read_ros_grid(write_map(tmp_path, img))[0].tolist() == [[-1, -1, 100]]
    assert read_ros_grid(write_map(tmp_path, img, occupied_thresh=0.4))[0].tolist() \
        == [[100, -1, 100]]
    assert read_ros_grid(write_map(tmp_path, img, free_thresh=0.6, occupied_thresh=0.9))[0] \
        .tolist() == [[0, 0, 100]]
    # exactly at the threshold is neither (p = 1.0 is not > 1.0)
    assert read_ros_grid(write_map(tmp_path, img, occupied_thresh=1.0))[0].tolist() \
        == [[-1, -1, -1]]
    occ, *_ = read_ros_map(write_map(tmp_path, img, occupied_thresh=1.0), unknown="free")
    assert not occ.any()


@pytest.mark.parametrize("fmt", ["pgm", "png"])
def test_scale_keeps_the_probability_as_a_value(tmp_path, fmt):
    path = write_map(tmp_path, [ROW], fmt, mode="scale")
    values, *_ = read_ros_grid(path)
    f, o = 0.196, 0.65
    p = (255 - np.array(ROW, float)) / 255
    mid = np.rint(100 * (p - f) / (o - f))
    want = np.where(p > o, 100, np.where(p < f, 0, mid))
    np.testing.assert_array_equal(values[0], want)
    assert values[0, 3] == 67 and values[0, 2] == 0       # 0.498 -> 67 %; 0.19608 -> 0 %
    # the world: occupied above occupied_thresh, free below free_thresh, the rest follows
    # `unknown`
    occ, *_ = read_ros_map(path)
    np.testing.assert_array_equal(occ[0], [1, 0, 1, 1, 1, 0])
    occ, *_ = read_ros_map(path, unknown="free")
    np.testing.assert_array_equal(occ[0], [1, 0, 0, 0, 1, 0])


def test_scale_alpha_marks_unknown_and_trinary_averages_it_in(tmp_path):
    grey = np.array([[0, 254, 254, 128]], np.uint8)
    alpha = np.array([[255, 255, 0, 255]], np.uint8)
    img = np.stack([grey, alpha], -1)                     # LA image
    path = write_map(tmp_path, img, "png", mode="scale")
    values, *_ = read_ros_grid(path)
    assert values.tolist() == [[100, 0, -1, 67]]
    assert read_ros_map(path, unknown="free")[0].tolist() == [[True, False, False, False]]
    assert read_ros_map(path)[0].tolist() == [[True, False, True, True]]
    # trinary: the alpha channel is averaged with the grey level (map_server's rule):
    # (254 + 0) / 2 = 127 -> p = 0.502 -> unknown; (0 + 255) / 2 -> p = 0.5 -> unknown
    path = write_map(tmp_path, img, "png", name="t")
    values, *_ = read_ros_grid(path)
    assert values.tolist() == [[-1, 0, -1, -1]]


def test_colour_images_are_averaged(tmp_path):
    rgb = np.array([[[255, 0, 0], [254, 254, 254], [0, 0, 30]]], np.uint8)
    # means 85 (p = 0.667 > 0.65), 254, 10
    values, *_ = read_ros_grid(write_map(tmp_path, rgb, "png"))
    assert values.tolist() == [[100, 0, 100]]


@pytest.mark.parametrize("fmt", ["pgm", "png"])
def test_raw_values_are_the_occupancy_in_percent(tmp_path, fmt):
    img = [[0, 10, 30, 66, 100, 101, 200, 255]]
    path = write_map(tmp_path, img, fmt, mode="raw")
    values, *_ = read_ros_grid(path)
    assert values.tolist() == [[0, 10, 30, 66, 100, -1, -1, -1]]
    # negate does not change raw values
    assert read_ros_grid(write_map(tmp_path, img, fmt, name="n", mode="raw", negate=1))[0] \
        .tolist() == values.tolist()
    # the world: value / 100 against the thresholds (0.196, 0.65); between and unknown follow
    # `unknown`
    assert read_ros_map(path)[0].astype(int).tolist() == [[0, 0, 1, 1, 1, 1, 1, 1]]
    assert read_ros_map(path, unknown="free")[0].astype(int).tolist() \
        == [[0, 0, 0, 1, 1, 0, 0, 0]]


def test_bad_unknown_option_and_negate_are_refused(tmp_path):
    path = write_map(tmp_path, [ROW])
    with pytest.raises(ValueError, match="unknown"):
        read_ros_map(path, unknown="maybe")
    with pytest.raises(ValueError, match="unknown"):
        World.load(path, start=(0.15, 0.05, 0.0), goal=(0.55, 0.05), unknown=True)
    with pytest.raises(ValueError, match="negate"):
        read_ros_map(write_map(tmp_path, [ROW], negate=2))
    with pytest.raises(ValueError, match="free_thresh"):
        read_ros_map(write_map(tmp_path, [ROW], free_thresh=0.7, occupied_thresh=0.6))


def test_16_bit_pgm_is_scaled(tmp_path):
    img = np.array([[0, 65535, 65535 // 2]], ">u2")
    (tmp_path / "m.pgm").write_bytes(b"P5\n3 1\n65535\n" + img.tobytes())
    (tmp_path / "m.yaml").write_text("image: m.pgm\nresolution: 0.1\norigin: [0, 0, 0]\n")
    values, *_ = read_ros_grid(tmp_path / "m.yaml")
    assert values.tolist() == [[100, 0, -1]]
