"""Bad input everywhere (issue 8): every entry point refuses it, in Python with a ValueError
naming the problem, on the command line (`python -m atcm_jax ...`, run as a subprocess) with
exit code 2 and exactly one line on stderr, and nothing half-written is left behind (each
command runs in its own empty folder, which must hold exactly what it held before)."""
from __future__ import annotations

import json
import os
import sqlite3
import subprocess
import sys
from concurrent.futures import ThreadPoolExecutor
from pathlib import Path

import numpy as np
import pytest
import yaml

from atcm_jax import Params, World
from atcm_jax.worldgen import load_worlds

OCC = np.zeros((20, 20), bool)
OCC[5, 5:8] = True                       # a wall: cells ix 5..7 at iy 5 (x 2.5..3.5, y 2.5)
START, GOAL = (1.0, 1.0, 0.0), (8.0, 8.0)
IN_WALL = (3.0, 2.5)
DISC = dict(shape="disc", radius=0.3, position=(5.0, 1.0), velocity=(0.0, 0.5))


def grid(**kw):
    return World.from_grid(kw.pop("occ", OCC), start=kw.pop("start", START),
                           goal=kw.pop("goal", GOAL), **kw)


# ============================================================== World.from_grid ============
@pytest.mark.parametrize("occ, match", [
    (np.where(OCC, np.nan, 0.0), "World.occupancy: contains NaN"),
    (np.where(OCC, np.inf, 0.0), "World.occupancy: contains NaN or infinite"),
    (OCC.astype(np.int8) * 2, "World.occupancy: numeric grids must hold only 0 and 1"),
    (OCC.astype("U1"), "World.occupancy: must be bool or 0/1 numbers"),
    (np.full((20, 20), None, object), "World.occupancy: must be bool or 0/1 numbers"),
    (np.zeros((2, 20, 20), bool), r"World.occupancy: must be a 2-D \[H, W\] array"),
    (np.zeros(20, bool), r"World.occupancy: must be a 2-D"),
    (np.zeros((0, 20), bool), "World.occupancy: empty grid"),
], ids=["nan", "inf", "two", "strings", "objects", "3d", "1d", "empty"])
def test_grid_with_nan_wrong_dtype_or_shape_is_refused(occ, match):
    with pytest.raises(ValueError, match=match):
        grid(occ=occ)


@pytest.mark.parametrize("kw, match", [
    (dict(start=(*IN_WALL, 0.0)), r"World.start: \(3, 2.5\) is inside an obstacle"),
    (dict(goal=IN_WALL), r"World.goal: \(3, 2.5\) is inside an obstacle"),
    (dict(start=(-1.0, 1.0, 0.0)), "World.start: .* is outside the map"),
    (dict(goal=(10.0, 1.0)), "World.goal: .* is outside the map"),
    (dict(start=(1.0, np.nan, 0.0)), "World.start: must be finite"),
    (dict(start=(1.0, 1.0, np.inf)), "World.start: must be finite"),
    (dict(goal=(np.inf, 1.0)), "World.goal: must be finite"),
    (dict(start=(1.0, 1.0)), "World.start: must be 3 numbers"),
    (dict(resolution=0.0), "World.resolution: must be > 0"),
    (dict(resolution=np.nan), "World.resolution: must be finite"),
    (dict(origin=(0.0, np.inf)), "World.origin: must be finite"),
], ids=["start-in-wall", "goal-in-wall", "start-outside", "goal-outside", "start-nan",
        "heading-inf", "goal-inf", "start-short", "resolution-0", "resolution-nan", "origin"])
def test_start_goal_and_geometry_are_checked(kw, match):
    with pytest.raises(ValueError, match=match):
        grid(**kw)


@pytest.mark.parametrize("change, match", [
    (dict(velocity=(np.nan, 0.0)), r"World.dynamic\[0\].velocity: must be finite"),
    (dict(velocity=(0.0, np.inf)), r"World.dynamic\[0\].velocity: must be finite"),
    (dict(velocity=(-np.inf, 0.0)), r"World.dynamic\[0\].velocity: must be finite"),
    (dict(velocity="fast"), r"World.dynamic\[0\].velocity: must be 2 numbers"),
    (dict(velocity=(1e39, 0.0)), r"World.dynamic\[0\].velocity: must be finite in float32"),
    (dict(position=(0.0, -1e39)), r"World.dynamic\[0\].position: must be finite in float32"),
    (dict(position=(np.nan, 1.0)), r"World.dynamic\[0\].position: must be finite"),
    (dict(radius=0.0), r"World.dynamic\[0\].radius: must be > 0"),
    (dict(radius=np.nan), r"World.dynamic\[0\].radius: must be finite"),
    (dict(t_on=np.inf), r"World.dynamic\[0\].t_on: must be finite"),
    (dict(t_on=2.0, t_off=1.0), r"World.dynamic\[0\].t_off: must be > t_on"),
    (dict(t_off=np.nan), r"World.dynamic\[0\].t_off: must be > t_on"),
    (dict(shape="triangle"), r"World.dynamic\[0\].shape: must be 'disc' or 'box'"),
    (dict(shape="box", size=(0.5, -1.0)), r"World.dynamic\[0\].size: must be > 0"),
    (dict(speed=1.0), r"World.dynamic\[0\]: unknown key"),
], ids=["vel-nan", "vel-inf", "vel-neg-inf", "vel-str", "vel-f32", "pos-f32", "pos-nan",
        "radius-0", "radius-nan", "t_on-inf", "t_off-early", "t_off-nan", "shape", "box-size",
        "unknown-key"])
def test_dynamic_obstacles_with_bad_values_are_refused(change, match):
    with pytest.raises(ValueError, match=match):
        grid(dynamic=[dict(DISC, **change)])


def test_too_many_dynamic_obstacles_are_refused():
    with pytest.raises(ValueError, match="exceed max_dynamic=2"):
        grid(dynamic=[DISC] * 3, max_dynamic=2)
    with pytest.raises(ValueError, match="World.max_dynamic"):
        grid(max_dynamic=0)


# ============================================================== world files ================
def _npz(path, base, **change):
    np.savez(path, **dict(base, **change))
    return path


@pytest.fixture(scope="module")
def files(tmp_path_factory):
    """Bad world files (single worlds, ROS maps, world sets) and params files."""
    d = tmp_path_factory.mktemp("inputs")
    good = grid(dynamic=[DISC])
    good.save(d / "good.npz")
    good.save(d / "good.yaml")
    g = dict(np.load(d / "good.npz"))
    f = {}
    f["npz_nan"] = _npz(d / "nan.npz", g, occupancy=np.where(OCC, np.nan, 0.0))
    f["npz_strings"] = _npz(d / "strings.npz", g, occupancy=OCC.astype("U1"))
    f["npz_3d"] = _npz(d / "3d.npz", g, occupancy=OCC[None])
    f["npz_res_shape"] = _npz(d / "res_shape.npz", g, resolution=np.array([0.5, 0.5]))
    f["npz_start_in_wall"] = _npz(d / "start_wall.npz", g, start=np.array([*IN_WALL, 0.0]))
    f["npz_goal_outside"] = _npz(d / "goal_out.npz", g, goal=np.array([50.0, 1.0]))
    vel = g["dyn_vel"].copy()
    vel[0] = (np.inf, 0.0)
    f["npz_vel_inf"] = _npz(d / "vel_inf.npz", g, dyn_vel=vel)
    f["npz_kind"] = _npz(d / "kind.npz", g, dyn_kind=np.full_like(g["dyn_kind"], 7))
    f["npz_missing"] = d / "missing.npz"
    np.savez(f["npz_missing"], occupancy=OCC)
    f["npz_not_zip"] = d / "not_zip.npz"
    f["npz_not_zip"].write_bytes(b"\x93NUMPY this is not an archive")

    meta = yaml.safe_load((d / "good.yaml").read_text())
    meta["image"] = str(d / meta["image"])
    for name, ch in (("yaml_start_in_wall", dict(start=[*IN_WALL, 0.0])),
                     ("yaml_no_goal", dict(goal=None)),
                     ("yaml_vel_nan", dict(dynamic=[dict(DISC, position=[5.0, 1.0],
                                                         velocity=[float("nan"), 0.0])])),
                     ("yaml_resolution", dict(resolution=-0.5)),
                     ("yaml_no_image", dict(image=str(d / "nowhere.pgm")))):
        m = {k: v for k, v in dict(meta, **ch).items() if v is not None}
        if "dynamic" in ch:
            m["dynamic"] = [dict(x, velocity=list(x["velocity"]), position=list(x["position"]))
                            for x in m["dynamic"]]
        f[name] = d / f"{name}.yaml"
        f[name].write_text(yaml.safe_dump(m))

    from atcm_jax.worldgen import save_worlds
    ws = World.stack([good, grid(start=(1.0, 2.0, 0.5), dynamic=[DISC])])
    save_worlds(d / "set.npz", ws)
    s = dict(np.load(d / "set.npz"))

    def world_set(name, **change):
        f[name] = d / f"{name}.npz"
        np.savez(f[name], **dict(s, **change))

    world_set("set_nan", occupancy=np.where(s["occupancy"], np.nan, 0.0))
    world_set("set_two", occupancy=s["occupancy"].astype(np.int8) * 2)
    st_ = s["start"].copy()
    st_[1, :2] = IN_WALL
    world_set("set_start_in_wall", start=st_)
    gl = s["goal"].copy()
    gl[0] = (-5.0, 1.0)
    world_set("set_goal_outside", goal=gl)
    v = s["dyn_vel"].copy()
    v[1, 0] = (0.0, np.nan)
    world_set("set_vel_nan", dyn_vel=v)
    v = s["dyn_vel"].astype(np.float64)
    v[0, 0] = (1e39, 0.0)                        # finite, but inf once stored as float32
    world_set("set_vel_f32", dyn_vel=v)
    t_off = s["dyn_t_off"].copy()
    t_off[1, 0] = np.nan
    world_set("set_t_off_nan", dyn_t_off=t_off)
    size = s["dyn_size"].copy()
    size[0, 0] = (-0.3, -0.3)
    world_set("set_size", dyn_size=size)
    world_set("set_shape", start=s["start"][:, :2])

    def params_file(name, obj, raw=None):
        f[name] = d / f"{name}.json"
        f[name].write_text(raw if raw is not None else json.dumps(obj))

    params_file("p_negative", {"lam": -1.0})
    params_file("p_nan", None, raw='{"lam": NaN}')
    params_file("p_inf", None, raw='{"v_max": Infinity}')
    params_file("p_null", {"dt": None})
    params_file("p_string", {"margin": "wide"})
    params_file("p_unknown", {"lambda": 1.2})
    params_file("p_list", [1, 2])
    params_file("p_bad_json", None, raw='{"lam": ')
    params_file("p_static", {"n_beams": "361"})
    params_file("p_grid", {"grid_shape": 5})
    params_file("p_T", {"T": 0.3})
    params_file("p_int32", {"max_steps": 10 ** 12})      # jit used to raise OverflowError
    f["p_binary"] = d / "p_binary.json"
    f["p_binary"].write_bytes(b"\xff\xfe\x00binary")
    tuned = dict(Params().to_dict())
    w = {"eps1": 1.0, "eps2": 1.0, "eps3": 1.3, "eps4": 0.6}
    head = {"initial_weights": w, "train_loss": [1.0, 0.5]}
    params_file("tuned_ok", dict(head, params=tuned, tuned_weights=w))
    params_file("tuned_missing", dict(head, params=tuned, tuned_weights={"eps1": 1.0,
                                                                         "eps3": 1.3}))
    params_file("tuned_negative", dict(head, params=dict(tuned, eps2=-0.5),
                                       tuned_weights=dict(w, eps2=-0.5)))
    params_file("tuned_zero", dict(head, params=tuned, tuned_weights=dict(w, eps4=0.0)))
    params_file("tuned_nan", None, raw=json.dumps(dict(head, params=tuned,
                                                       tuned_weights=dict(w, eps1=float("nan")))))
    params_file("tuned_string", dict(head, params=tuned, tuned_weights=dict(w, eps3="1.3")))
    params_file("tuned_not_object", dict(head, params=tuned, tuned_weights=[1, 1, 1.3, 0.6]))
    params_file("tuned_disagree", dict(head, params=tuned, tuned_weights=dict(w, eps1=2.0)))
    f["dir"] = d
    return f


@pytest.mark.parametrize("name, match", [
    ("npz_nan", "World.occupancy: contains NaN"),
    ("npz_strings", "World.occupancy: must be numbers"),
    ("npz_3d", r"occupancy must be \[H, W\]"),
    ("npz_res_shape", r"resolution has shape \(2,\), expected \(\)"),
    ("npz_start_in_wall", "World.start: .* is inside an obstacle"),
    ("npz_goal_outside", "World.goal: .* is outside the map"),
    ("npz_vel_inf", "World.dyn_vel: must be finite"),
    ("npz_kind", r"World.dyn_kind: must be 0 \(disc\) or 1 \(box\)"),
    ("npz_missing", r"not an atcm-jax world \(missing origin\)"),
    ("npz_not_zip", r"unreadable .npz"),
    ("yaml_start_in_wall", "World.start: .* is inside an obstacle"),
    ("yaml_no_goal", "no goal"),
    ("yaml_vel_nan", r"World.dynamic\[0\].velocity: must be finite"),
    ("yaml_resolution", "resolution must be finite and > 0"),
    ("yaml_no_image", "image nowhere.pgm not found"),
])
def test_bad_world_files_are_refused(files, name, match):
    with pytest.raises(ValueError, match=match) as e:
        World.load(files[name])
    assert str(files[name].name) in str(e.value)        # names the file


@pytest.mark.parametrize("name, match", [
    ("set_nan", "world 0: World.occupancy: contains NaN"),
    ("set_two", "world 0: World.occupancy: numeric grids must hold only 0 and 1"),
    ("set_start_in_wall", r"world 1: World.start: \(3, 2.5\) is inside an obstacle"),
    ("set_goal_outside", "world 0: World.goal: .* is outside the map"),
    ("set_vel_nan", "world 1: World.dyn_vel: must be finite"),
    ("set_t_off_nan", "world 1: World.dyn_t_off: must not be NaN"),
    ("set_vel_f32", "world 0: World.dyn_vel: must be finite"),
    ("set_size", "world 0: World.dyn_size: must be > 0"),
    ("set_shape", r"start has shape \(2, 2\), expected \(2, 3\)"),
])
def test_bad_world_sets_are_refused(files, name, match):
    with pytest.raises(ValueError, match=match):
        load_worlds(files[name])


def test_good_files_still_load(files):
    assert World.load(files["dir"] / "good.npz").max_dynamic == 8
    assert World.load(files["dir"] / "good.yaml").shape == (20, 20)
    ws = load_worlds(files["dir"] / "set.npz")
    assert ws.occupancy.shape == (2, 20, 20) and ws.occupancy.dtype == bool
    assert Params.load(files["tuned_ok"]) == Params()


# ============================================================== parameters =================
@pytest.mark.parametrize("name, match", [
    ("p_negative", "Params.lam: must be positive and finite"),
    ("p_nan", "Params.lam: must not be NaN"),
    ("p_inf", "Params.v_max: must be positive and finite"),
    ("p_null", "Params.dt: must be a number"),
    ("p_string", "Params.margin: must be a number"),
    ("p_unknown", r"Params: unknown field\(s\) \['lambda'\]"),
    ("p_list", "expected a JSON object"),
    ("p_bad_json", "not valid JSON"),
    ("p_binary", "not valid JSON"),
    ("p_static", "Params.n_beams: must be an integer"),
    ("p_grid", "Params.grid_shape: must be a pair of integers"),
    ("p_T", "Params.T: must be a whole multiple of dt"),
    ("p_int32", r"Params.max_steps: must be <= 2147483647 \(int32\)"),
    ("tuned_missing", "tuned_weights: missing eps2, eps4"),
    ("tuned_negative", r"tuned_weights.eps2: must be finite and > 0 \(got -0.5\)"),
    ("tuned_zero", r"tuned_weights.eps4: must be finite and > 0 \(got 0.0\)"),
    ("tuned_nan", "tuned_weights.eps1: must be finite and > 0"),
    ("tuned_string", "tuned_weights.eps3: must be a number"),
    ("tuned_not_object", "tuned_weights: must be an object of eps1, eps2, eps3, eps4"),
    ("tuned_disagree", "tuned_weights.eps1: 2.0 disagrees with params.eps1 = 1.0"),
])
def test_bad_params_files_are_refused(files, name, match):
    with pytest.raises(ValueError, match=match):
        Params.load(files[name])


def test_missing_params_file_is_refused(tmp_path):
    with pytest.raises(ValueError, match="params file .*nope.json: No such file"):
        Params.load(tmp_path / "nope.json")
    with pytest.raises(ValueError, match="params file .*: Is a directory"):
        Params.load(tmp_path)


@pytest.mark.parametrize("field, value", [
    ("robot_radius", -0.2), ("v_max", 0.0), ("omega_max", float("inf")), ("dropout", -0.1),
    ("dropout", 1.0), ("noise_std", float("nan")), ("horizon", 0.0), ("margin", -0.1),
    ("gamma_eta", float("-inf")), ("arc_check_frac", 0.0), ("tau", 0.0), ("max_steps", 0),
    ("max_steps", 2.5), ("fov_start_deg", float("inf")), ("beam_step_deg", 2.0),
    ("theta_xi", 1.5), ("eps1", float("nan")), ("inf_penalty", float("inf")),
    ("history_len", 0), ("max_dynamic", True), ("range_cells", 0), ("smooth_motion", "yes"),
    ("max_steps", 10 ** 12), ("min_points", 2 ** 31), ("inf_penalty", 1e39), ("horizon", 1e300),
])
def test_params_out_of_range_are_refused(field, value):
    with pytest.raises(ValueError, match=f"Params.{field}"):
        Params().replace(**{field: value})


# ============================================================== results store ==============
@pytest.fixture(scope="module")
def stores(tmp_path_factory):
    from atcm_jax.store import Store
    d = tmp_path_factory.mktemp("stores")
    run = dict(params=Params().to_dict(), world_source="random", world_kwargs={}, seed=0,
               num_steps=10, version="0.1.0", n_episodes=2)
    out = {}
    (d / "corrupt").mkdir()
    out["corrupt"] = d / "corrupt" / "results.sqlite"
    out["corrupt"].write_bytes(b"SQLite format 3\x00" + b"\x13garbage" * 512)
    (d / "foreign").mkdir()
    out["foreign"] = d / "foreign" / "results.sqlite"
    con = sqlite3.connect(out["foreign"])
    con.execute("CREATE TABLE episodes (a, b)")
    con.commit()
    con.close()
    (d / "empty").mkdir()
    out["empty"] = d / "empty" / "results.sqlite"
    out["empty"].write_bytes(b"")
    (d / "version").mkdir()
    out["version"] = d / "version" / "results.sqlite"
    Store.create(out["version"], run).close()
    con = sqlite3.connect(out["version"])
    con.execute("PRAGMA user_version = 99")
    con.commit()
    con.close()
    (d / "truncated").mkdir()
    good = d / "good.sqlite"
    st = Store.create(good, run)
    st.conn.execute("PRAGMA wal_checkpoint(TRUNCATE)")
    st.close()
    data = good.read_bytes()
    out["truncated"] = d / "truncated" / "results.sqlite"
    out["truncated"].write_bytes(data[:len(data) // 2])
    return out


@pytest.mark.parametrize("name, match", [
    ("corrupt", "not a readable SQLite results store"),
    ("foreign", "not an atcm-jax results store"),
    ("empty", "not an atcm-jax results store"),
    ("version", "format version 99 is not supported"),
    ("truncated", "store .*: (not a readable SQLite|damaged|not an atcm-jax)"),
])
def test_corrupt_or_foreign_store_is_refused(stores, name, match):
    from atcm_jax.store import Store
    before = stores[name].read_bytes()
    with pytest.raises(ValueError, match=match):
        Store.open(stores[name])
    assert stores[name].read_bytes() == before              # not "repaired" or touched
    assert sorted(p.name for p in stores[name].parent.iterdir()) == ["results.sqlite"]


# ============================================================== command line ===============
#: name -> (argv, expected text on the one stderr line, files set up in the empty run folder)
def _cli_cases(f, stores):
    sc, ev = ["scenario"], ["evaluate", "--episodes", "2", "--batch", "2", "--steps", "3"]
    cases = {
        "scenario-npz-nan": (sc + [f["npz_nan"], "--out", "out"], "World.occupancy"),
        "scenario-npz-shape": (sc + [f["npz_3d"]], "occupancy must be [H, W]"),
        "scenario-npz-res-shape": (sc + [f["npz_res_shape"]], "resolution has shape"),
        "scenario-npz-vel-inf": (sc + [f["npz_vel_inf"], "--out", "out"], "World.dyn_vel"),
        "scenario-yaml-start": (sc + [f["yaml_start_in_wall"]], "inside an obstacle"),
        "scenario-yaml-vel-nan": (sc + [f["yaml_vel_nan"]], "velocity: must be finite"),
        "scenario-start-in-wall": (sc + ["static", "--start", "3.5,2.5,0", "--out", "out"],
                                   "World.start: (3.5, 2.5) is inside an obstacle"),
        "scenario-goal-outside": (sc + ["static", "--goal", "100,1"], "outside the map"),
        "scenario-params-range": (sc + ["static", "--params", f["p_negative"]], "Params.lam"),
        "scenario-params-int32": (sc + ["static", "--params", f["p_int32"], "--out", "out"],
                                  "Params.max_steps: must be <= 2147483647"),
        "scenario-tuned-missing": (sc + ["static", "--params", f["tuned_missing"],
                                         "--out", "out"], "tuned_weights: missing eps2, eps4"),
        "scenario-tuned-negative": (sc + ["static", "--params", f["tuned_negative"]],
                                    "tuned_weights.eps2: must be finite and > 0"),
        "scenario-seed": (sc + ["static", "--seed", "abc"], "--seed"),
        "evaluate-set-nan": (ev + ["--worlds", f["set_nan"], "--out", "out"],
                             "world 0: World.occupancy"),
        "evaluate-set-start": (ev + ["--worlds", f["set_start_in_wall"], "--out", "out"],
                               "world 1: World.start"),
        "evaluate-tuned-negative": (ev + ["--params", f["tuned_negative"], "--out", "out"],
                                    "tuned_weights.eps2"),
        "evaluate-corrupt-store": (ev + ["--out", "corrupt", "--resume"],
                                   "not a readable SQLite results store", stores["corrupt"]),
        "evaluate-foreign-store": (ev + ["--out", "foreign", "--resume"],
                                   "not an atcm-jax results store", stores["foreign"]),
        "merge-corrupt": (["merge", "merged", "corrupt"], "not a readable SQLite",
                          stores["corrupt"]),
        "merge-foreign": (["merge", "merged.sqlite", "foreign"], "not an atcm-jax results",
                          stores["foreign"]),
        "tune-tuned-missing": (["tune", "--params", f["tuned_missing"], "--out", "out"],
                               "tuned_weights: missing"),
        # an output folder that is a file used to end in a FileExistsError traceback
        "scenario-out-is-file": (sc + ["static", "--steps", "2", "--out", "out"],
                                 "--out: out exists and is not a folder", "touch:out"),
        "evaluate-out-under-file": (ev + ["--out", "out/sub"], "--out: out exists and is not",
                                    "touch:out"),
        "merge-out-under-file": (["merge", "out/merged.sqlite", "foreign"],
                                 "merge: OUT: out exists and is not a folder", "touch:out",
                                 stores["foreign"]),
    }
    return cases


def _snapshot(folder: Path) -> dict:
    return {str(p.relative_to(folder)): (p.read_bytes() if p.is_file() else None)
            for p in sorted(folder.rglob("*"))}


def _run(argv, cwd):
    env = dict(os.environ, ATCM_JAX_CACHE="", MPLBACKEND="Agg", JAX_PLATFORMS="cpu")
    return subprocess.run([sys.executable, "-m", "atcm_jax", *map(str, argv)], cwd=cwd,
                          env=env, capture_output=True, text=True, timeout=300)


@pytest.fixture(scope="module")
def cli(files, stores, tmp_path_factory):
    """Run every CLI case once, concurrently (each imports JAX: ~1.5 s of CPU), each in its
    own folder; returns name -> (CompletedProcess, expected, snapshot before, snapshot after)."""
    import shutil
    root = tmp_path_factory.mktemp("cli")
    cases = _cli_cases(files, stores)
    jobs = {}
    for name, (argv, expected, *setup) in cases.items():
        cwd = root / name
        cwd.mkdir()
        for src in setup:      # "touch:NAME": a plain file; a path: the store folder it is in
            if isinstance(src, str):
                (cwd / src.split(":", 1)[1]).write_text("a file, not a folder\n")
            else:
                shutil.copytree(src.parent, cwd / src.parent.name)
        jobs[name] = (argv, expected, cwd, _snapshot(cwd))
    with ThreadPoolExecutor(max_workers=4) as ex:
        futures = {n: ex.submit(_run, argv, cwd) for n, (argv, _, cwd, _) in jobs.items()}
        return {n: (futures[n].result(), exp, before, _snapshot(cwd))
                for n, (argv, exp, cwd, before) in jobs.items()}


CLI_NAMES = [
    "scenario-npz-nan", "scenario-npz-shape", "scenario-npz-res-shape", "scenario-npz-vel-inf",
    "scenario-yaml-start", "scenario-yaml-vel-nan", "scenario-start-in-wall",
    "scenario-goal-outside", "scenario-params-range", "scenario-params-int32",
    "scenario-tuned-missing", "scenario-tuned-negative", "scenario-seed", "evaluate-set-nan",
    "evaluate-set-start", "evaluate-tuned-negative", "evaluate-corrupt-store",
    "evaluate-foreign-store", "merge-corrupt", "merge-foreign", "tune-tuned-missing",
    "scenario-out-is-file", "evaluate-out-under-file", "merge-out-under-file",
]


@pytest.mark.parametrize("name", CLI_NAMES)
def test_cli_refuses_with_exit_2_one_line_and_leaves_nothing(cli, name):
    proc, expected, before, after = cli[name]
    lines = proc.stderr.strip().splitlines()
    assert proc.returncode == 2, (proc.returncode, proc.stderr[-2000:])
    assert len(lines) == 1, proc.stderr
    assert lines[0].startswith("atcm-jax: error: ") and expected in lines[0], lines[0]
    assert after == before, f"the run left or changed files: {sorted(set(after) ^ set(before))}"


def test_every_cli_case_is_tested(files, stores):
    assert sorted(CLI_NAMES) == sorted(_cli_cases(files, stores))
