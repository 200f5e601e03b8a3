"""The results store of `atcm-jax evaluate`: one SQLite file (stdlib `sqlite3`, WAL mode).

Tables (``PRAGMA application_id`` = 0x4154434D "ATCM", ``user_version`` = `FORMAT_VERSION`):

* ``run``: one row (id = 0), the run's identity and bookkeeping: ``params`` (JSON of
  `Params.to_dict`), ``world_source`` ("random" or the world files' path and content hash),
  ``world_kwargs`` (JSON of the generator options), ``seed``, ``num_steps``, ``version``
  (atcm-jax), ``n_episodes``, ``batch`` (of the last invocation), ``process_index`` and
  ``process_count`` (of a multi-process run; 0 and 1 otherwise), ``created``, ``updated``.
* ``episodes``: one row per episode, primary key ``episode`` (the index), columns
  `EPISODE_COLUMNS`.

Every `Store.write` is one transaction: a run killed at any moment (Ctrl-C, ``kill -9``) keeps
every batch committed before, and loses at most the one in flight. A resumed run checks the
identity fields (`IDENTITY`) and skips the episode indices already stored. `merge` combines
stores of the same run into a new file, written to a temporary file and moved into place with
`os.replace`.
"""
from __future__ import annotations

import datetime as _dt
import json
import math
import os
import sqlite3
from pathlib import Path
from typing import Iterable, Sequence

from .atomic import atomic_path

__all__ = ["Store", "merge", "EPISODE_COLUMNS", "IDENTITY", "FORMAT_VERSION", "APPLICATION_ID",
           "store_paths"]

APPLICATION_ID = 0x4154434D          # "ATCM"
FORMAT_VERSION = 1

#: (name, SQL type, meaning) of every episode column, in table order
EPISODE_COLUMNS: tuple[tuple[str, str, str], ...] = (
    ("episode", "INTEGER PRIMARY KEY", "episode index; its world and rollout keys derive from "
                                       "(seed, episode) alone"),
    ("world_index", "INTEGER", "index in the world set (files); the episode index for random"),
    ("feasible", "INTEGER", "1 if a grid path exists for the inflated robot (and start-goal "
                            "separation holds for random worlds)"),
    ("outcome", "TEXT", "success / collision / timeout (running out of --steps counts as "
                        "timeout)"),
    ("steps", "INTEGER", "control steps until the end (or all steps run)"),
    ("time_s", "REAL", "steps * dt"),
    ("time_to_goal_s", "REAL", "time_s of a success, NULL otherwise"),
    ("path_length_m", "REAL", "distance driven"),
    ("shortest_m", "REAL", "shortest grid path start cell -> goal cell (NULL if none)"),
    ("path_ratio", "REAL", "path_length_m / shortest_m of a success, NULL otherwise"),
    ("start_goal_m", "REAL", "straight-line distance start -> goal"),
    ("min_clear_static_m", "REAL", "smallest robot-disc clearance to static cells (capped)"),
    ("min_clear_dynamic_m", "REAL", "smallest clearance to dynamic obstacles (NULL: none)"),
    ("min_clear_m", "REAL", "the smaller of the two"),
    *((f"scen_{i}", "INTEGER", f"steps with scenario code {i}") for i in range(7)),
    ("act_continue", "INTEGER", "steps with action continue"),
    ("act_wait", "INTEGER", "steps with action wait"),
    ("act_morphin", "INTEGER", "steps with action morphin"),
    ("act_blocked", "INTEGER", "steps with action blocked (all arcs infinite)"),
    ("wait_s", "REAL", "time standing (steps without translation) * dt"),
    ("overflow", "INTEGER", "clusters beyond K, summed over steps"),
    ("n_clusters", "INTEGER", "clusters labelled, summed over steps"),
    ("n_correct", "INTEGER", "of them, labelled correctly against ground truth"),
    ("label_accuracy", "REAL", "n_correct / n_clusters (NULL if no cluster)"),
    ("n_dynamic", "INTEGER", "dynamic obstacles in the world"),
    ("n_detected", "INTEGER", "of them, ever classified dynamic"),
    ("detection_rate", "REAL", "n_detected / n_dynamic (NULL without dynamic obstacles)"),
    ("motion_count", "INTEGER", "dynamic-labelled clusters on moving obstacles (estimates)"),
    ("speed_err_mps", "REAL", "mean absolute speed error of those estimates (NULL if none)"),
    ("heading_err_deg", "REAL", "mean absolute heading error of those estimates (NULL if none)"),
    ("density", "REAL", "occupied fraction of the map"),
    ("mean_obstacle_speed", "REAL", "mean speed of the dynamic obstacles (NULL without any)"),
)
COLUMN_NAMES = tuple(c[0] for c in EPISODE_COLUMNS)

#: run fields that must agree for a resume or a merge
IDENTITY = ("params", "world_source", "world_kwargs", "seed", "num_steps", "version")

_RUN_SCHEMA = """CREATE TABLE run (
    id INTEGER PRIMARY KEY CHECK (id = 0),
    params TEXT NOT NULL, world_source TEXT NOT NULL, world_kwargs TEXT NOT NULL,
    seed INTEGER NOT NULL, num_steps INTEGER NOT NULL, version TEXT NOT NULL,
    n_episodes INTEGER NOT NULL, batch INTEGER, process_index INTEGER NOT NULL DEFAULT 0,
    process_count INTEGER NOT NULL DEFAULT 1, created TEXT, updated TEXT)"""
_EP_SCHEMA = "CREATE TABLE episodes (" + ", ".join(f"{n} {t}" for n, t, _ in EPISODE_COLUMNS) \
    + ")"


def _now() -> str:
    return _dt.datetime.now(_dt.timezone.utc).isoformat(timespec="seconds")


def _canon(run: dict) -> dict:
    """Run identity in a comparable form (JSON texts normalised)."""
    out = {}
    for k in IDENTITY:
        v = run[k]
        if k in ("params", "world_kwargs"):
            v = json.loads(v) if isinstance(v, str) else json.loads(json.dumps(v))
        out[k] = v
    return out


def _describe_mismatch(stored: dict, given: dict) -> str | None:
    a, b = _canon(stored), _canon(given)
    for k in IDENTITY:
        if a[k] == b[k]:
            continue
        if k == "params":
            keys = sorted(set(a[k]) | set(b[k]))
            diff = [f for f in keys if a[k].get(f) != b[k].get(f)]
            shown = ", ".join(f"{f}: stored {a[k].get(f)!r}, given {b[k].get(f)!r}"
                              for f in diff[:3])
            more = f" (+{len(diff) - 3} more)" if len(diff) > 3 else ""
            return f"params differ ({shown}{more})"
        if k == "world_kwargs":
            keys = sorted(set(a[k]) | set(b[k]))
            diff = [f for f in keys if a[k].get(f) != b[k].get(f)]
            return "world options differ (" + ", ".join(
                f"{f}: stored {a[k].get(f)!r}, given {b[k].get(f)!r}" for f in diff[:3]) + ")"
        return f"{k} differs (stored {a[k]!r}, given {b[k]!r})"
    return None


class Store:
    """An open results store. Use `Store.create`, `Store.open` or `Store.open_run`."""

    def __init__(self, path, conn: sqlite3.Connection):
        self.path = str(path)
        self.conn = conn

    # ------------------------------------------------------------------ opening ------------
    @classmethod
    def create(cls, path, run: dict) -> "Store":
        """A new store at `path` (must not exist) for `run` (the `run` table's fields)."""
        path = Path(path) if path != ":memory:" else path
        if path != ":memory:" and path.exists():
            raise ValueError(f"store {path}: already exists")
        conn = _connect(path)
        try:
            if path != ":memory:":
                _wal(conn)
            with conn:
                conn.execute(f"PRAGMA application_id = {APPLICATION_ID}")
                conn.execute(f"PRAGMA user_version = {FORMAT_VERSION}")
                conn.execute(_RUN_SCHEMA)
                conn.execute(_EP_SCHEMA)
                row = _run_row(run)
                row.setdefault("created", _now())
                row["updated"] = row["created"]
                cols = ", ".join(row)
                conn.execute(f"INSERT INTO run (id, {cols}) VALUES (0, "
                             + ", ".join("?" for _ in row) + ")", list(row.values()))
        except BaseException:
            conn.close()
            raise
        return cls(path, conn)

    @classmethod
    def open(cls, path, readonly: bool = False) -> "Store":
        """Open an existing store; a missing, corrupt or foreign file is a ValueError."""
        path = Path(path)
        if not path.is_file():
            raise ValueError(f"store {path}: does not exist")
        try:
            conn = _connect(path, readonly=readonly)
        except sqlite3.Error as e:
            raise ValueError(f"store {path}: cannot open ({e})") from None
        try:
            _check_format(conn, path)
            if not readonly:
                _wal(conn)
        except BaseException:
            conn.close()
            raise
        return cls(path, conn)

    @classmethod
    def open_run(cls, path, run: dict, resume: bool) -> "Store":
        """The store for `run`: created if absent; if present, only with ``resume=True`` and a
        matching identity (else a ValueError saying what differs). Updates n_episodes/batch."""
        path = Path(path)
        if not path.exists():
            path.parent.mkdir(parents=True, exist_ok=True)
            return cls.create(path, run)
        if not resume:
            raise ValueError(f"store {path}: already exists (use --resume to complete it, or "
                             "another --out)")
        st = cls.open(path)
        try:
            why = _describe_mismatch(st.run_info(), run)
            if why:
                raise ValueError(f"store {path}: cannot resume, {why}")
            stored = st.run_info()
            for k in ("process_index", "process_count"):
                if int(stored[k]) != int(run.get(k, stored[k])):
                    raise ValueError(f"store {path}: cannot resume, {k} differs "
                                     f"(stored {stored[k]}, given {run[k]})")
            with st.conn:
                st.conn.execute("UPDATE run SET n_episodes = ?, batch = ?, updated = ? "
                                "WHERE id = 0", (int(run["n_episodes"]), run.get("batch"),
                                                 _now()))
        except BaseException:
            st.close()
            raise
        return st

    # ------------------------------------------------------------------ reading ------------
    def run_info(self) -> dict:
        cur = self.conn.execute("SELECT * FROM run WHERE id = 0")
        row = cur.fetchone()
        if row is None:
            raise ValueError(f"store {self.path}: no run record (damaged store)")
        d = dict(zip([c[0] for c in cur.description], row))
        d.pop("id", None)
        return d

    def done_indices(self) -> set[int]:
        return {r[0] for r in self.conn.execute("SELECT episode FROM episodes")}

    def count(self, below: int | None = None) -> int:
        if below is None:
            return self.conn.execute("SELECT COUNT(*) FROM episodes").fetchone()[0]
        return self.conn.execute("SELECT COUNT(*) FROM episodes WHERE episode < ?",
                                 (int(below),)).fetchone()[0]

    def records(self, below: int | None = None) -> Iterable[dict]:
        """Episode records (dicts of `COLUMN_NAMES`) in episode order, streamed."""
        q = "SELECT " + ", ".join(COLUMN_NAMES) + " FROM episodes"
        args: tuple = ()
        if below is not None:
            q += " WHERE episode < ?"
            args = (int(below),)
        for row in self.conn.execute(q + " ORDER BY episode", args):
            yield dict(zip(COLUMN_NAMES, row))

    def column(self, name: str, where: str = "", below: int | None = None) -> list:
        if name not in COLUMN_NAMES:
            raise ValueError(f"store: unknown column {name!r}")
        q = f"SELECT {name} FROM episodes WHERE 1=1"
        if where:
            q += f" AND ({where})"
        args: tuple = ()
        if below is not None:
            q += " AND episode < ?"
            args = (int(below),)
        return [r[0] for r in self.conn.execute(q + " ORDER BY episode", args)]

    # ------------------------------------------------------------------ writing ------------
    def write(self, records: Sequence[dict]) -> None:
        """Insert a batch of episode records in one transaction. An index already stored is
        skipped if the record is identical and refused (ValueError) if it is not."""
        if not records:
            return
        rows = [tuple(_sql_value(r.get(c)) for c in COLUMN_NAMES) for r in records]
        q = "INSERT OR IGNORE INTO episodes (" + ", ".join(COLUMN_NAMES) + ") VALUES (" \
            + ", ".join("?" for _ in COLUMN_NAMES) + ")"
        with self.conn:
            before = self.conn.total_changes
            self.conn.executemany(q, rows)
            if self.conn.total_changes - before != len(rows):
                _check_duplicates(self.conn, rows, self.path)

    def close(self) -> None:
        try:
            self.conn.close()
        except sqlite3.Error:
            pass

    def __enter__(self):
        return self

    def __exit__(self, *exc):
        self.close()


# ---------------------------------------------------------------------- helpers ----------
def _connect(path, readonly: bool = False) -> sqlite3.Connection:
    if path == ":memory:":
        conn = sqlite3.connect(":memory:")
    elif readonly:
        conn = sqlite3.connect(f"file:{Path(path).resolve()}?mode=ro", uri=True, timeout=30)
    else:
        conn = sqlite3.connect(str(path), timeout=30)
    return conn


def _wal(conn) -> None:
    """WAL journal (a kill loses nothing committed); synchronous=NORMAL keeps every commit
    across a process kill (only a power loss may drop the last ones)."""
    conn.execute("PRAGMA journal_mode = WAL")
    conn.execute("PRAGMA synchronous = NORMAL")


def _check_format(conn, path) -> None:
    try:
        app = conn.execute("PRAGMA application_id").fetchone()[0]
        ver = conn.execute("PRAGMA user_version").fetchone()[0]
        tables = {r[0] for r in conn.execute("SELECT name FROM sqlite_master WHERE type='table'")}
        if app != APPLICATION_ID or not {"run", "episodes"} <= tables:
            raise ValueError(f"store {path}: not an atcm-jax results store")
        if ver != FORMAT_VERSION:
            raise ValueError(f"store {path}: format version {ver} is not supported "
                             f"(this atcm-jax writes {FORMAT_VERSION})")
        cols = [r[1] for r in conn.execute("PRAGMA table_info(episodes)")]
        if tuple(cols) != COLUMN_NAMES:
            raise ValueError(f"store {path}: episode table has unexpected columns")
        if conn.execute("SELECT COUNT(*) FROM run WHERE id = 0").fetchone()[0] != 1:
            raise ValueError(f"store {path}: no run record (damaged store)")
        res = conn.execute("PRAGMA quick_check").fetchone()[0]
        if res != "ok":
            raise ValueError(f"store {path}: damaged ({res})")
    except sqlite3.DatabaseError as e:
        raise ValueError(f"store {path}: not a readable SQLite results store ({e})") from None


def _run_row(run: dict) -> dict:
    missing = [k for k in IDENTITY + ("n_episodes",) if k not in run]
    if missing:
        raise ValueError(f"store: run description lacks {missing}")
    row = {}
    for k in IDENTITY + ("n_episodes", "batch", "process_index", "process_count", "created"):
        if k not in run:
            continue
        v = run[k]
        if k in ("params", "world_kwargs") and not isinstance(v, str):
            v = json.dumps(v, sort_keys=True)
        row[k] = v
    return row


def _sql_value(v):
    if v is None:
        return None
    if isinstance(v, bool):
        return int(v)
    if isinstance(v, float) and not math.isfinite(v):
        return None
    if hasattr(v, "item"):           # numpy scalars
        return _sql_value(v.item())
    return v


def _check_duplicates(conn, rows, path):
    q = "SELECT " + ", ".join(COLUMN_NAMES) + " FROM episodes WHERE episode = ?"
    for row in rows:
        have = conn.execute(q, (row[0],)).fetchone()
        if have is not None and tuple(have) != tuple(row):
            raise ValueError(f"store {path}: episode {row[0]} is already stored with a "
                             "different record")


def store_paths(path) -> list[Path]:
    """The store files a path names: a ``.sqlite`` file, or in a directory ``results.sqlite``
    and the per-process ``results.p*.sqlite``."""
    p = Path(path)
    if p.is_dir():
        files = sorted(p.glob("results.sqlite")) + sorted(p.glob("results.p*.sqlite"))
        if not files:
            raise ValueError(f"store {p}: no results*.sqlite in this directory")
        return files
    if not p.exists():
        raise ValueError(f"store {p}: does not exist")
    return [p]


def _merge_write(dst, chunk, src) -> None:
    try:
        dst.write(chunk)
    except ValueError as e:
        msg = str(e).split(": ", 1)[-1]
        raise ValueError(f"merge: {src}: {msg} in an earlier input") from None


def merge(out, inputs: Sequence) -> Path:
    """Combine the stores `inputs` (files or directories, see `store_paths`) of one run into a
    new store `out` (a file, or a directory: ``out/results.sqlite``), atomically. Refuses
    stores of different runs and an episode stored twice with different records."""
    files: list[Path] = []
    for i in inputs:
        files += store_paths(i)
    if not files:
        raise ValueError("merge: no input stores")
    out = Path(out)
    if out.suffix.lower() not in (".sqlite", ".db"):
        out = out / "results.sqlite"
    seen = set()
    uniq = []
    for f in files:
        r = f.resolve()
        if r not in seen:
            seen.add(r)
            uniq.append(f)
    stores = [Store.open(f) for f in uniq]
    try:
        runs = [s.run_info() for s in stores]
        base = runs[0]
        for f, r in zip(uniq[1:], runs[1:]):
            why = _describe_mismatch(base, r)
            if why:
                raise ValueError(f"merge: {f} is not the same run as {uniq[0]} ({why})")
        n_eps = max(int(r["n_episodes"]) for r in runs)
        run = {k: base[k] for k in IDENTITY}
        run.update(n_episodes=n_eps, batch=base.get("batch"), process_index=0,
                   process_count=1, created=min(r.get("created") or "" for r in runs))
        # the temporary name must not exist yet (SQLite creates it); its journal files are
        # removed with it whatever happens
        with atomic_path(out, create=False) as tmp:
            try:
                dst = Store.create(tmp, run)
                try:
                    for f, s in zip(uniq, stores):
                        chunk = []
                        for rec in s.records():
                            chunk.append(rec)
                            if len(chunk) >= 4096:
                                _merge_write(dst, chunk, f)
                                chunk = []
                        _merge_write(dst, chunk, f)
                    dst.conn.execute("PRAGMA wal_checkpoint(TRUNCATE)")
                    dst.conn.execute("PRAGMA journal_mode = DELETE")
                finally:
                    dst.close()
                for s in stores:                 # an input may be the output: close first
                    s.close()
                for side in ("-wal", "-shm"):    # a stale WAL must not replay into the new file
                    if os.path.exists(str(out) + side):
                        os.unlink(str(out) + side)
            finally:
                for side in ("-wal", "-shm", "-journal"):
                    if os.path.exists(tmp + side):
                        os.unlink(tmp + side)
    finally:
        for s in stores:
            s.close()
    return out
