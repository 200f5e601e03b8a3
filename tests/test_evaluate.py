"""Large-scale evaluation (atcm_jax.evaluate): records identical whatever the batch size, engine
or resume, and (decisions and counts exactly, float metrics to 1e-5) whatever the device count
(4 forced host devices) or process count (two jax.distributed processes on 127.0.0.1, then
merge); a run killed with SIGKILL and resumed equals an uninterrupted one;
mismatched resumes and corrupt stores are refused; Wilson intervals; figures; CLI.

Small on purpose: `P` (40 steps, a cheap program: the evaluation machinery, not the planner's
rules, is under test). Compiled code is shared between this process
and its subprocesses through a persistent XLA cache (ATCM_JAX_CACHE, default a folder in the
system's temporary directory), so shapes compiled once are not compiled again."""
from __future__ import annotations

import io
import json
import os
import shutil
import signal
import socket
import sqlite3
import subprocess
import sys
import tempfile
import textwrap
import time

import jax
import numpy as np
import pytest

from atcm_jax import Params
from atcm_jax import worldgen as wg
from atcm_jax.cli.common import ProgressBar
from atcm_jax.evaluate import evaluate, mcnemar_exact, summarize, wilson, write_plots
from atcm_jax.store import Store, merge

CACHE = os.environ.get("ATCM_JAX_CACHE") or os.path.join(
    tempfile.gettempdir(), f"atcm-jax-test-xla-{os.getuid()}")
os.makedirs(CACHE, exist_ok=True)
os.environ["ATCM_JAX_CACHE"] = CACHE          # for cli.main() in this process
jax.config.update("jax_compilation_cache_dir", CACHE)
jax.config.update("jax_persistent_cache_min_compile_time_secs", 0.5)

#: the run's Params fields (also written as the CLI runs' --params file)
P_FIELDS = dict(max_steps=40, evade=False, blocked_escape=False, n_beams=91, beam_step_deg=2.0)
P = Params(**P_FIELDS)
STEPS, SEED = 40, 5
N_REF = 96           # the reference run (and the killed one)
N_SMALL = 48         # the multi-device / multi-process runs
# subprocesses compile as this process does (conftest's flags), with their own device count
ENV = dict(os.environ, ATCM_JAX_CACHE=CACHE, MPLBACKEND="Agg",
           XLA_FLAGS=" ".join(f for f in os.environ.get("XLA_FLAGS", "").split()
                              if "device_count" not in f))
ENV.pop("JAX_PLATFORMS", None)
ENV["JAX_PLATFORMS"] = "cpu"


def records(path):
    with Store.open(path, readonly=True) as st:
        return list(st.records())


def assert_same_records(got, want, rel=1e-5):
    """Records of runs on other device / process counts: every decision, outcome and count
    identical, float metrics to `rel` (XLA partitions such a program differently, and the
    clearances and errors can differ in their last digits: docs/evaluation.md)."""
    assert len(got) == len(want)
    for g, w in zip(got, want):
        assert g.keys() == w.keys()
        exact = {k: v for k, v in w.items() if not isinstance(v, float)}
        assert {k: g[k] for k in exact} == exact, g["episode"]
        for k, v in w.items():
            if isinstance(v, float):
                near = pytest.approx(v, rel=rel, abs=1e-9, nan_ok=True)
                assert isinstance(g[k], float) and g[k] == near, (g["episode"], k)


def params_file(tmp):
    p = os.path.join(tmp, "params.json")
    with open(p, "w") as fh:
        json.dump(P_FIELDS, fh)
    return p


def cli(*args):
    return [sys.executable, "-m", "atcm_jax", *args]


# ------------------------------------------------------------------------ background -------
FOUR_DEVICES = textwrap.dedent("""
    import json, sys
    import jax
    jax.config.update("jax_compilation_cache_dir", {cache!r})
    jax.config.update("jax_persistent_cache_min_compile_time_secs", 0.5)
    from atcm_jax import Params
    from atcm_jax.evaluate import evaluate
    assert len(jax.local_devices()) == 4, jax.local_devices()
    s = evaluate({n}, params=Params(**{fields!r}), batch=4, seed={seed}, num_steps=40,
                 out={out!r})
    print(json.dumps({{"devices": s["devices"], "batch": s["batch"]}}))
""")


@pytest.fixture(scope="module")
def work():
    d = tempfile.mkdtemp(prefix="atcm-eval-test-")
    yield d
    shutil.rmtree(d, ignore_errors=True)


@pytest.fixture(scope="module")
def four_devices(work):
    """A 4-device run in a subprocess, started early so that it compiles alongside the rest."""
    out = os.path.join(work, "dev4")
    env = dict(ENV, XLA_FLAGS=f"{ENV['XLA_FLAGS']} --xla_force_host_platform_device_count=4")
    code = FOUR_DEVICES.format(cache=CACHE, n=N_SMALL, seed=SEED, out=out, fields=P_FIELDS)
    proc = subprocess.Popen([sys.executable, "-c", code], env=env, stdout=subprocess.PIPE,
                            stderr=subprocess.PIPE, text=True)
    yield proc, out
    if proc.poll() is None:
        proc.kill()


@pytest.fixture(scope="module")
def two_processes(work, ref):
    """Two jax.distributed processes on 127.0.0.1 (1 device each), started early."""
    out = os.path.join(work, "two")
    with socket.socket() as sk:
        sk.bind(("127.0.0.1", 0))
        port = sk.getsockname()[1]
    pf = params_file(work)
    procs = [subprocess.Popen(cli("evaluate", "--episodes", str(N_SMALL), "--batch", "4",
                                  "--steps", str(STEPS), "--seed", str(SEED), "--params", pf,
                                  "--out", out, "--json", "--coordinator", f"127.0.0.1:{port}",
                                  "--num-processes", "2", "--process-id", str(i)),
                              env=ENV, stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True)
             for i in range(2)]
    yield procs, out
    for p in procs:
        if p.poll() is None:
            p.kill()


def _kill_and_resume(work, result):
    """Start a CLI run, SIGKILL it once >= 12 episodes are stored, then --resume."""
    out = os.path.join(work, "killed")
    db = os.path.join(out, "results.sqlite")
    args = ["evaluate", "--episodes", str(N_REF), "--batch", "4", "--steps", str(STEPS),
            "--seed", str(SEED), "--params", params_file(work), "--out", out, "--json"]
    result.update(out=out, db=db)
    proc = subprocess.Popen(cli(*args), env=ENV, stdout=subprocess.PIPE,
                            stderr=subprocess.PIPE)
    try:
        deadline = time.time() + 400
        while time.time() < deadline and proc.poll() is None:
            n = 0
            if os.path.exists(db):
                try:
                    with sqlite3.connect(f"file:{db}?mode=ro", uri=True, timeout=1) as c:
                        n = c.execute("SELECT COUNT(*) FROM episodes").fetchone()[0]
                except sqlite3.Error:
                    n = 0
            if n >= 12:
                break
            time.sleep(0.02)
        os.kill(proc.pid, signal.SIGKILL)
        proc.wait(30)
    finally:
        if proc.poll() is None:
            proc.kill()
    result["kill_rc"] = proc.returncode
    result["killed_stderr"] = proc.stderr.read().decode(errors="replace")[-2000:]
    with Store.open(db, readonly=True) as st:
        result["stored_at_kill"] = st.count()
    r = subprocess.run(cli(*args, "--resume"), env=ENV, capture_output=True, text=True,
                       timeout=400)
    result["resume"] = r


@pytest.fixture(scope="module")
def killed(work, ref):
    import threading
    result: dict = {}
    th = threading.Thread(target=_kill_and_resume, args=(work, result), daemon=True)
    th.start()
    yield th, result


@pytest.fixture(scope="module")
def ref(work, four_devices):
    """The reference: one process, one device, batch 4, streaming engine. The 4-device
    subprocess compiles alongside it; the runs that can reuse its compiled code (the killed
    and the two-process runs) start after it."""
    out = os.path.join(work, "ref")
    s = evaluate(N_REF, params=P, batch=4, seed=SEED, num_steps=STEPS, out=out)
    return s, records(os.path.join(out, "results.sqlite"))


# ------------------------------------------------------------------------ statistics -------
def test_wilson_against_hand_values():
    # Wilson score interval: (p + z^2/2n +- z sqrt(p(1-p)/n + z^2/4n^2)) / (1 + z^2/n)
    z = 1.959963984540054
    p, n = 0.8, 10
    den = 1 + z * z / n
    c = (p + z * z / (2 * n)) / den
    h = z / den * np.sqrt(p * (1 - p) / n + z * z / (4 * n * n))
    np.testing.assert_allclose(wilson(8, 10), (c - h, c + h), rtol=1e-12)
    np.testing.assert_allclose(wilson(8, 10), (0.4902, 0.9433), atol=1e-4)   # Newcombe 1998
    np.testing.assert_allclose(wilson(0, 10), (0.0, 0.2775), atol=1e-4)
    np.testing.assert_allclose(wilson(10, 10), (0.7225, 1.0), atol=1e-4)
    np.testing.assert_allclose(wilson(50, 100), (0.4038, 0.5962), atol=1e-4)
    assert wilson(0, 10)[0] == 0.0 and wilson(10, 10)[1] == 1.0
    assert wilson(0, 0) == (0.0, 1.0)
    with pytest.raises(ValueError):
        wilson(3, 2)


def test_mcnemar_exact_against_hand_values():
    # two-sided exact: 2 P[Binomial(b + c, 1/2) <= min(b, c)], capped at 1
    assert mcnemar_exact(0, 0) == 1.0
    assert mcnemar_exact(3, 3) == 1.0
    assert mcnemar_exact(0, 5) == pytest.approx(2 / 32)
    assert mcnemar_exact(1, 9) == pytest.approx(2 * 11 / 1024)
    assert mcnemar_exact(9, 1) == mcnemar_exact(1, 9)
    assert mcnemar_exact(4, 59) < 1e-12
    for bad in (-1, 1.5, True):
        with pytest.raises(ValueError, match="b"):
            mcnemar_exact(bad, 3)


def test_summary_counts_feasible_only(ref):
    s, recs = ref
    assert s["episodes"] == N_REF == len(recs) and s["complete"]
    assert [r["episode"] for r in recs] == list(range(N_REF))
    feas = [r for r in recs if r["feasible"]]
    assert s["feasible"] == len(feas) and s["infeasible"] == N_REF - len(feas)
    for o in ("success", "collision", "timeout"):
        k = sum(r["outcome"] == o for r in feas)
        assert s[f"n_{o}"] == k
        assert s[f"{o}_rate"] == pytest.approx(k / len(feas))
        assert s[f"{o}_ci95"] == list(wilson(k, len(feas)))
    assert sum(s[f"n_{o}"] for o in ("success", "collision", "timeout")) == len(feas)
    for r in recs:
        assert r["steps"] <= STEPS and r["time_s"] == pytest.approx(r["steps"] * P.dt)
        assert sum(r[f"scen_{i}"] for i in range(7)) == r["steps"]
        assert r["act_continue"] + r["act_wait"] + r["act_morphin"] + r["act_blocked"] \
            == r["steps"]
        assert (r["time_to_goal_s"] is not None) == (r["outcome"] == "success")
        assert 0 <= r["n_detected"] <= r["n_dynamic"] <= 4
        assert (r["mean_obstacle_speed"] is None) == (r["n_dynamic"] == 0)
    assert s["episodes_run"] == N_REF and s["episodes_per_s"] > 0
    assert summarize(os.path.join(s["out"], "results.sqlite"))["n_success"] == s["n_success"]


# ------------------------------------------------------------------------ determinism ------
def test_batch_engine_and_size_give_identical_records(ref, killed, two_processes):
    # (requesting the background runs starts them now, while this compiles)
    _, recs = ref
    s = evaluate(N_SMALL, params=P, batch=3, seed=SEED, num_steps=STEPS, engine="batch")
    assert s["records"] == recs[:N_SMALL] and s["batch"] == 3


def test_resume_completes_without_duplicates(ref, work):
    s0, recs = ref
    d = os.path.join(work, "resumed")
    shutil.copytree(s0["out"], d)
    gone = [0, 3, 4, 5, 50, 77, N_REF - 1]
    with sqlite3.connect(os.path.join(d, "results.sqlite")) as c:
        c.execute(f"DELETE FROM episodes WHERE episode IN ({','.join(map(str, gone))})")
    calls = []
    s = evaluate(N_REF, params=P, batch=4, seed=SEED, num_steps=STEPS, out=d, resume=True,
                 progress=lambda done, total, t: calls.append((done, total)))
    assert s["episodes_run"] == len(gone) and s["episodes"] == N_REF
    assert calls and calls[-1] == (len(gone), len(gone))
    assert records(os.path.join(d, "results.sqlite")) == recs
    again = evaluate(N_REF, params=P, batch=8, seed=SEED, num_steps=STEPS, out=d, resume=True)
    assert again["episodes_run"] == 0 and again["episodes_per_s"] is None


def test_mismatched_resume_refused(ref, work):
    out = ref[0]["out"]
    before = records(os.path.join(out, "results.sqlite"))
    cases = [(dict(seed=SEED + 1), "seed differs"),
             (dict(params=P.replace(max_steps=41)), "params differ"),
             (dict(num_steps=STEPS - 1), "num_steps differs"),
             (dict(density=(0.1, 0.3)), "world options differ")]
    for change, msg in cases:
        kw = dict(params=P, batch=4, seed=SEED, num_steps=STEPS, out=out, resume=True)
        kw.update(change)
        with pytest.raises(ValueError, match=msg):
            evaluate(N_REF, **kw)
    with pytest.raises(ValueError, match="already exists"):
        evaluate(N_REF, params=P, batch=4, seed=SEED, num_steps=STEPS, out=out)
    assert records(os.path.join(out, "results.sqlite")) == before


def test_world_set_from_file(ref, work):
    from atcm_jax import World
    from worldgen import random_world
    from atcm_jax.placement import check_start_goal
    rng = np.random.default_rng(3)
    keep = []
    while len(keep) < 3:            # evaluate refuses a start or goal touching a wall
        w = random_world(rng, density=0.1, n_dyn=2)
        try:
            check_start_goal(w, P)
        except ValueError:
            continue
        keep.append(w)
    worlds = World.stack(keep)
    path = os.path.join(work, "set.npz")
    wg.save_worlds(path, worlds)
    s = evaluate(6, params=P, batch=4, seed=SEED, num_steps=STEPS, worlds=path)
    recs = s["records"]
    assert [r["world_index"] for r in recs] == [0, 1, 2, 0, 1, 2]
    strip = lambda r: {k: v for k, v in r.items() if k != "episode"}  # noqa: E731
    # without scanner noise the rollout key does not matter: same world, same record
    assert strip(recs[0]) == strip(recs[3]) and strip(recs[1]) == strip(recs[4])
    assert s["worlds"].startswith(os.path.abspath(path))
    with pytest.raises(ValueError, match="does not exist"):
        evaluate(2, params=P, worlds=os.path.join(work, "missing.npz"))


def test_four_devices_identical(ref, four_devices):
    proc, out = four_devices
    stdout, stderr = proc.communicate(timeout=300)
    assert proc.returncode == 0, stderr[-2000:]
    assert json.loads(stdout.strip().splitlines()[-1]) == {"devices": 4, "batch": 4}
    assert_same_records(records(os.path.join(out, "results.sqlite")), ref[1][:N_SMALL])


def test_two_processes_then_merge_identical(ref, work, two_processes):
    procs, out = two_processes
    res = [p.communicate(timeout=400) for p in procs]
    for p, (o, e) in zip(procs, res):
        assert p.returncode == 0, e[-2000:]
    outs = [json.loads(o.strip().splitlines()[-1]) for o, _ in res]
    assert [o["process_index"] for o in outs] == [0, 1]
    assert sum(o["episodes_run"] for o in outs) == N_SMALL
    assert min(o["episodes_run"] for o in outs) > 0          # both did a share
    merged = merge(os.path.join(work, "two-merged"), [out])
    assert_same_records(records(merged), ref[1][:N_SMALL])
    with Store.open(merged) as st:
        assert st.run_info()["n_episodes"] == N_SMALL


# ------------------------------------------------------------------------ interruption -----
def test_sigkill_then_resume_equals_uninterrupted(ref, killed):
    th, res = killed
    th.join(600)
    assert not th.is_alive()
    assert res["kill_rc"] == -signal.SIGKILL, res["killed_stderr"]
    stored = res["stored_at_kill"]
    assert 12 <= stored < N_REF, stored          # killed mid-run, committed batches kept
    r = res["resume"]
    assert r.returncode == 0, r.stderr[-2000:]
    js = json.loads(r.stdout.strip().splitlines()[-1])
    for k in ("episodes", "success_rate", "collision_rate", "timeout_rate", "success_ci95",
              "mean_time_s", "episodes_per_s", "out"):
        assert k in js
    assert js["episodes"] == N_REF and js["episodes_run"] == N_REF - stored
    assert js["out"] == res["out"] and len(js["success_ci95"]) == 2
    assert_same_records(records(res["db"]), ref[1])   # kill + resume == one straight run


# ------------------------------------------------------------------------ CLI, plots -------
def test_cli_errors_exit_2_with_one_line(ref, work, capsys):
    from atcm_jax.cli import main
    bad = os.path.join(work, "corrupt")
    os.makedirs(bad, exist_ok=True)
    with open(os.path.join(bad, "results.sqlite"), "wb") as fh:
        fh.write(b"garbage" * 100)
    pf = params_file(work)
    cases = [(["evaluate", "--episodes", "0"], "--episodes"),
             (["evaluate", "--episodes", "3", "--worlds", os.path.join(work, "nope")], "nope"),
             (["evaluate", "--episodes", "3", "--out", bad, "--resume"], "results.sqlite"),
             (["evaluate", "--episodes", str(N_REF), "--steps", str(STEPS), "--params", pf,
               "--batch", "4", "--out", ref[0]["out"], "--resume", "--seed", "99"],
              "seed differs"),
             (["evaluate", "--episodes", "3", "--density", "a,b"], "--density"),
             (["merge", os.path.join(work, "m"), bad], "results.sqlite")]
    for argv, what in cases:
        assert main(argv) == 2, argv
        err = capsys.readouterr().err
        assert err.count("\n") == 1 and what in err and err.startswith("atcm-jax: error:"), err


def test_plots_written(ref, work):
    d = os.path.join(work, "figs")
    paths = write_plots(os.path.join(ref[0]["out"], "results.sqlite"), d)
    names = sorted(os.path.basename(p) for p in paths)
    assert names == ["clearance_hist.png", "rates_vs_density.png", "rates_vs_speed.png",
                     "time_to_goal_hist.png"]
    assert sorted(os.listdir(d)) == names          # nothing half-written left behind
    for p in paths:
        with open(p, "rb") as fh:
            assert fh.read(8) == b"\x89PNG\r\n\x1a\n"


def test_progress_bar():
    buf = io.StringIO()
    bar = ProgressBar(10, stream=buf)
    bar(5, 10, 2.0)
    bar(10, 10, 4.0)
    bar.close()
    text = buf.getvalue()
    assert "10/10 episodes" in text and "2.50 ep/s" in text and text.endswith("\n")
