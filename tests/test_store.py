"""The results store (atcm_jax.store): schema, one transaction per batch, resume identity,
refusal of corrupt / foreign files, atomic merge, survival of a SIGKILL mid-write. No JAX."""
from __future__ import annotations

import json
import os
import signal
import sqlite3
import subprocess
import sys
import textwrap

import pytest

from atcm_jax.store import (APPLICATION_ID, COLUMN_NAMES, Store, merge, store_paths)

RUN = dict(params={"lam": 1.2, "max_steps": 40}, world_source="random",
           world_kwargs={"density": [0.05, 0.2]}, seed=3, num_steps=40, version="0.1.0",
           n_episodes=10, batch=4, process_index=0, process_count=1)


def rec(i, **kw):
    r = {c: None for c in COLUMN_NAMES}
    r.update(episode=i, world_index=i, feasible=1, outcome="success" if i % 3 else "timeout",
             steps=10 + i, time_s=(10 + i) * 0.2, path_length_m=1.5 * i, density=0.1,
             min_clear_static_m=0.3, scen_0=3, act_continue=5, n_dynamic=i % 3)
    r.update(kw)
    return r


def make(path, indices, run=RUN):
    st = Store.create(path, run)
    st.write([rec(i) for i in indices])
    st.close()


def test_create_write_read_roundtrip(tmp_path):
    p = tmp_path / "results.sqlite"
    st = Store.create(p, RUN)
    st.write([rec(i) for i in (3, 1, 2)])
    st.write([rec(0, min_clear_dynamic_m=float("inf"))])   # inf -> NULL
    assert st.count() == 4 and st.done_indices() == {0, 1, 2, 3}
    out = list(st.records())
    assert [r["episode"] for r in out] == [0, 1, 2, 3]
    assert out[1] == rec(1) and out[0]["min_clear_dynamic_m"] is None
    info = st.run_info()
    assert json.loads(info["params"]) == RUN["params"] and info["seed"] == 3
    assert st.conn.execute("PRAGMA journal_mode").fetchone()[0] == "wal"
    assert st.conn.execute("PRAGMA application_id").fetchone()[0] == APPLICATION_ID
    st.close()
    assert list(Store.open(p, readonly=True).records()) == out


def test_duplicates_identical_skipped_different_refused(tmp_path):
    st = Store.create(tmp_path / "r.sqlite", RUN)
    st.write([rec(0), rec(1)])
    st.write([rec(1), rec(2)])                 # identical duplicate: fine
    assert st.count() == 3
    with pytest.raises(ValueError, match="episode 1 is already stored with a different"):
        st.write([rec(3), rec(1, steps=99)])
    assert st.count() == 3                     # the refused batch left nothing behind


def test_open_run_resume_rules(tmp_path):
    p = tmp_path / "d" / "results.sqlite"
    Store.open_run(p, RUN, resume=False).close()          # creates (and the folder)
    with pytest.raises(ValueError, match="already exists.*--resume"):
        Store.open_run(p, RUN, resume=False)
    more = dict(RUN, n_episodes=20, batch=8)               # N and batch may change
    st = Store.open_run(p, more, resume=True)
    assert st.run_info()["n_episodes"] == 20
    st.close()
    for change, what in ((dict(seed=4), "seed differs"),
                         (dict(params={"lam": 1.5, "max_steps": 40}), r"params differ \(lam"),
                         (dict(world_source="/maps#sha256=00"), "world_source differs"),
                         (dict(world_kwargs={"density": [0.1, 0.2]}), "world options differ"),
                         (dict(num_steps=50), "num_steps differs"),
                         (dict(process_count=2), "process_count differs")):
        with pytest.raises(ValueError, match="cannot resume, " + what):
            Store.open_run(p, dict(RUN, **change), resume=True)


@pytest.mark.parametrize("content", [b"", b"this is not a database at all" * 40,
                                     b"SQLite format 3\x00" + b"\x07" * 2000])
def test_corrupt_files_refused(tmp_path, content):
    p = tmp_path / "results.sqlite"
    p.write_bytes(content)
    with pytest.raises(ValueError, match=r"store .*results\.sqlite: "):
        Store.open(p)
    with pytest.raises(ValueError, match="store "):
        Store.open_run(p, RUN, resume=True)


def test_foreign_sqlite_refused_and_untouched(tmp_path):
    p = tmp_path / "other.sqlite"
    c = sqlite3.connect(p)
    c.execute("CREATE TABLE episodes (x)")
    c.commit()
    c.close()
    before = p.read_bytes()
    with pytest.raises(ValueError, match="not an atcm-jax results store"):
        Store.open(p)
    assert p.read_bytes() == before             # not switched to WAL or otherwise changed
    with pytest.raises(ValueError, match="does not exist"):
        Store.open(tmp_path / "missing.sqlite")


def test_truncated_store_refused(tmp_path):
    p = tmp_path / "results.sqlite"
    make(p, range(200))
    with sqlite3.connect(p) as c:
        c.execute("PRAGMA journal_mode = DELETE")
    data = p.read_bytes()
    p.write_bytes(data[:len(data) // 2])
    with pytest.raises(ValueError, match="store "):
        Store.open(p)


def test_merge_union_and_atomic(tmp_path):
    a, b = tmp_path / "a.sqlite", tmp_path / "b.sqlite"
    make(a, [0, 2, 4, 6, 8])
    make(b, [1, 3, 5, 7, 9, 4])                # 4 in both, identical
    out = merge(tmp_path / "m", [a, b])
    assert out == tmp_path / "m" / "results.sqlite"
    st = Store.open(out)
    assert [r["episode"] for r in st.records()] == list(range(10))
    assert list(st.records()) == [rec(i) for i in range(10)]
    assert st.run_info()["n_episodes"] == 10 and st.run_info()["process_count"] == 1
    st.close()
    assert sorted(os.listdir(tmp_path / "m")) == ["results.sqlite"]   # no temp left
    # merging into a store that is itself an input (replace in place)
    c = tmp_path / "c.sqlite"
    make(c, [10], dict(RUN, n_episodes=11))
    merge(out, [out, c])
    assert Store.open(out).count() == 11


def test_merge_directory_of_process_stores(tmp_path):
    make(tmp_path / "results.p0.sqlite", [0, 1], dict(RUN, process_count=2))
    make(tmp_path / "results.p1.sqlite", [2, 3], dict(RUN, process_index=1, process_count=2))
    assert [p.name for p in store_paths(tmp_path)] == ["results.p0.sqlite", "results.p1.sqlite"]
    out = merge(tmp_path / "merged.sqlite", [tmp_path])
    assert Store.open(out).done_indices() == {0, 1, 2, 3}


def test_merge_refuses_mismatch_and_conflict(tmp_path):
    a, b, c = (tmp_path / f"{n}.sqlite" for n in "abc")
    make(a, [0, 1])
    make(b, [2], dict(RUN, seed=9))
    with pytest.raises(ValueError, match="not the same run.*seed differs"):
        merge(tmp_path / "m", [a, b])
    st = Store.create(c, RUN)
    st.write([rec(1, outcome="collision")])
    st.close()
    with pytest.raises(ValueError, match="episode 1 is already stored with a different"):
        merge(tmp_path / "m", [a, c])
    assert not (tmp_path / "m" / "results.sqlite").exists()
    assert [f for f in os.listdir(tmp_path / "m") if f.endswith(".tmp")] == []
    with pytest.raises(ValueError, match="does not exist"):
        merge(tmp_path / "m", [tmp_path / "nope.sqlite"])


WRITER = textwrap.dedent("""
    import sys, time
    sys.path.insert(0, {tests!r})
    from test_store import RUN, rec
    from atcm_jax.store import Store
    st = Store.create({path!r}, RUN)
    i = 0
    while True:                           # batches of 50 episodes, one transaction each
        st.write([rec(j) for j in range(i, i + 50)])
        i += 50
        print(i, flush=True)
""")


def test_sigkill_mid_write_keeps_committed_batches(tmp_path):
    p = tmp_path / "results.sqlite"
    code = WRITER.format(tests=os.path.dirname(__file__), path=str(p))
    proc = subprocess.Popen([sys.executable, "-c", code], stdout=subprocess.PIPE, text=True)
    try:
        for _ in range(40):                  # let it commit a few batches
            line = proc.stdout.readline()
            if not line:
                break
        proc.send_signal(signal.SIGKILL)
        proc.wait(10)
    finally:
        if proc.poll() is None:
            proc.kill()
    assert proc.returncode == -signal.SIGKILL
    st = Store.open(p)                          # opens cleanly (WAL replayed)
    n = st.count()
    assert n >= 50 * 40 and n % 50 == 0         # whole batches only
    assert st.done_indices() == set(range(n))
    assert list(st.records()) == [rec(i) for i in range(n)]
