"""`atcm-jax compare`: the paired statistics, the refusals, and the command line, on stores
written directly (no rollout: the statistics are what is under test)."""
import json
import math
import os
import subprocess
import sys

import numpy as np
import pytest

from atcm_jax.compare import compare, paired_difference_ci
from atcm_jax.evaluate import mcnemar_exact
from atcm_jax.store import COLUMN_NAMES, Store

RUN = {"params": {"eps1": 1.0}, "world_source": "random", "world_kwargs": {"density": [0.1, 0.2]},
       "seed": 7, "num_steps": 300, "version": "0.1.0", "n_episodes": 0, "batch": 8}


def _record(i, outcome, rng, world=None):
    rec = {c: 0 for c in COLUMN_NAMES}
    w = world or {"feasible": 1, "shortest_m": 5.0 + i % 7, "start_goal_m": 4.0 + i % 5,
                  "density": 0.05 + 0.01 * (i % 20), "n_dynamic": i % 3,
                  "mean_obstacle_speed": None if i % 3 == 0 else 0.2 + 0.05 * (i % 11)}
    rec.update(w, episode=i, world_index=i, outcome=outcome, steps=100,
               time_s=20.0, time_to_goal_s=(10.0 + rng.random()) if outcome == "success" else None,
               path_length_m=6.0, path_ratio=(1.1 + 0.1 * rng.random())
               if outcome == "success" else None)
    return rec


def _store(path, outcomes, params=None, worlds=None, **run):
    rng = np.random.default_rng(0)
    info = dict(RUN, n_episodes=len(outcomes), **run)
    if params is not None:
        info["params"] = params
    with Store.create(path, info) as st:
        st.write([_record(i, o, rng, None if worlds is None else worlds[i])
                  for i, o in enumerate(outcomes)])
    return str(path)


def test_mcnemar_exact_values():
    assert mcnemar_exact(0, 0) == 1.0
    assert mcnemar_exact(5, 5) == 1.0
    # b = 10, c = 2: 2 * P(X <= 2 | n = 12, 1/2) = 2 * (1 + 12 + 66) / 4096
    assert math.isclose(mcnemar_exact(10, 2), 2 * 79 / 4096, rel_tol=1e-12)
    assert mcnemar_exact(10, 2) == mcnemar_exact(2, 10)
    assert mcnemar_exact(0, 1) == 1.0
    assert mcnemar_exact(0, 2000) < 1e-300           # no overflow for large n


def test_paired_interval_contains_the_difference_and_is_symmetric():
    d, lo, hi = paired_difference_ci(40, 10, 25, 25)
    assert math.isclose(d, 0.15) and lo < d < hi and -1 <= lo and hi <= 1
    d2, lo2, hi2 = paired_difference_ci(40, 25, 10, 25)          # a and b swapped
    assert math.isclose(d2, -d) and math.isclose(lo2, -hi) and math.isclose(hi2, -lo)
    # more pairs of the same proportions: a narrower interval
    _, lo3, hi3 = paired_difference_ci(400, 100, 250, 250)
    assert hi3 - lo3 < hi - lo


def test_paired_interval_covers_the_true_difference():
    """Monte Carlo coverage of the 95 % interval on correlated pairs (n = 150)."""
    rng = np.random.default_rng(1)
    p = np.array([0.45, 0.08, 0.17, 0.30])           # n11, n10, n01, n00: true diff 0.09
    hits = 0
    trials = 2000
    for _ in range(trials):
        c = rng.multinomial(150, p)
        _, lo, hi = paired_difference_ci(*c)
        hits += lo <= 0.09 <= hi
    assert 0.93 <= hits / trials <= 0.985


def test_compare_pairs_episodes_and_counts_discordant_pairs(tmp_path):
    a = ["success"] * 30 + ["collision"] * 10 + ["timeout"] * 20
    b = ["success"] * 25 + ["timeout"] * 5 + ["success"] * 12 + ["collision"] * 18
    ra = _store(tmp_path / "a.sqlite", a)
    rb = _store(tmp_path / "b.sqlite", b, params={"eps1": 2.0})
    r = compare(ra, rb, out=tmp_path / "cmp")
    assert r["paired"] == 60
    assert r["success_discordant"] == {"a_only": 5, "b_only": 12}
    assert math.isclose(r["success_diff"], (37 - 30) / 60)
    assert math.isclose(r["mcnemar_p"], mcnemar_exact(5, 12))
    lo, hi = r["success_diff_ci95"]
    assert lo < r["success_diff"] < hi
    assert r["both_solved"]["episodes"] == 25
    assert r["a"]["params"] == {"eps1": 1.0} and r["b"]["params"] == {"eps1": 2.0}
    assert sum(row["n"] for row in r["by_density"]) == 60
    assert os.path.getsize(r["figure"]) > 0


def test_compare_uses_only_feasible_episodes_in_both(tmp_path):
    worlds = [None] * 10
    rng_world = {"feasible": 0, "shortest_m": None, "start_goal_m": 3.0, "density": 0.1,
                 "n_dynamic": 0, "mean_obstacle_speed": None}
    worlds[3] = rng_world
    ra = _store(tmp_path / "a.sqlite", ["success"] * 10, worlds=worlds)
    rb = _store(tmp_path / "b.sqlite", ["timeout"] * 8, worlds=worlds[:8])
    r = compare(ra, rb)
    assert r["paired"] == 7                          # episodes 0..7 less the infeasible 3
    assert r["figure"] is None


@pytest.mark.parametrize("change, match", [
    (dict(seed=8), "seed differs"),
    (dict(world_source="worlds /x sha256:1"), "world_source differs"),
    (dict(num_steps=200), "num_steps differs"),
    (dict(world_kwargs={"density": [0.2, 0.3]}), "world_kwargs differs"),
])
def test_compare_refuses_runs_of_other_worlds_or_seeds(tmp_path, change, match):
    ra = _store(tmp_path / "a.sqlite", ["success"] * 4)
    rb = _store(tmp_path / "b.sqlite", ["success"] * 4, **change)
    with pytest.raises(ValueError, match=match):
        compare(ra, rb)


def test_compare_refuses_different_worlds_under_the_same_seed(tmp_path):
    """Worlds generated with other parameters (another robot radius, say) differ although the
    seed is the same: the stored world descriptors tell."""
    ra = _store(tmp_path / "a.sqlite", ["success"] * 4)
    w = [None, None, {"feasible": 1, "shortest_m": 9.5, "start_goal_m": 6.0, "density": 0.07,
                      "n_dynamic": 2, "mean_obstacle_speed": 0.3}, None]
    rb = _store(tmp_path / "b.sqlite", ["success"] * 4, worlds=w)
    with pytest.raises(ValueError, match="episode 2 has another world"):
        compare(ra, rb)


def test_compare_cli_json_text_and_refusal(tmp_path):
    ra = _store(tmp_path / "a.sqlite", ["success", "timeout"] * 10)
    rb = _store(tmp_path / "b.sqlite", ["success"] * 20)
    rc = _store(tmp_path / "c.sqlite", ["success"] * 20, seed=99)
    env = dict(os.environ, MPLBACKEND="Agg", JAX_PLATFORMS="cpu", ATCM_JAX_CACHE="")
    run = lambda *a: subprocess.run([sys.executable, "-m", "atcm_jax", "compare", *a],  # noqa
                                    capture_output=True, text=True, env=env, cwd=tmp_path)
    p = run(ra, rb, "--json", "--out", str(tmp_path / "fig"))
    assert p.returncode == 0, p.stderr
    out = json.loads(p.stdout.strip().splitlines()[-1])
    for k in ("paired", "a", "b", "success_diff", "success_diff_ci95", "mcnemar_p", "figure"):
        assert k in out
    assert out["paired"] == 20 and math.isclose(out["success_diff"], 0.5)
    assert os.path.exists(out["figure"])
    p = run(ra, rb)
    assert p.returncode == 0 and "McNemar p" in p.stdout and "success" in p.stdout
    p = run(ra, rc)
    assert p.returncode == 2 and len(p.stderr.strip().splitlines()) == 1
    assert "seed differs" in p.stderr


def test_compare_and_summary_pool_the_perception_figures(tmp_path):
    """Mean speed / heading errors are pooled over the estimates (episode means weighted by
    motion_count), label accuracy over the clusters; compare shows both runs, summarize too."""
    from atcm_jax.evaluate import summarize
    rng = np.random.default_rng(1)
    recs = []
    for i, (mc, se, he, nc, ok) in enumerate([(10, 0.1, 20.0, 100, 90), (30, 0.02, 4.0, 50, 50),
                                              (0, None, None, 10, 5)]):
        r = _record(i, "success", rng)
        r.update(motion_count=mc, speed_err_mps=se, heading_err_deg=he, n_clusters=nc,
                 n_correct=ok, n_dynamic=2, n_detected=1)
        recs.append(r)
    paths = []
    for name in ("a", "b"):
        path = tmp_path / f"{name}.sqlite"
        with Store.create(path, dict(RUN, n_episodes=3)) as st:
            st.write(recs)
        paths.append(str(path))
    r = compare(*paths, figure=False)
    want = {"label_accuracy": 145 / 160, "detection_rate": 0.5, "motion_estimates": 40,
            "mean_speed_error_mps": (10 * 0.1 + 30 * 0.02) / 40,
            "mean_heading_error_deg": (10 * 20.0 + 30 * 4.0) / 40}
    for side in ("a", "b"):
        for k, v in want.items():
            assert r["perception"][side][k] == pytest.approx(v), k
    s = summarize(paths[0])
    assert s["motion_estimates"] == 40
    assert s["mean_speed_error_mps"] == pytest.approx(want["mean_speed_error_mps"])
    assert s["mean_heading_error_deg"] == pytest.approx(want["mean_heading_error_deg"])
    from atcm_jax.cli.compare import format_compare
    assert "mean heading error (deg)" in format_compare(r)
