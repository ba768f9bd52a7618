"""The results store of a validation campaign: one SQLite file per run directory (stdlib `sqlite3`).

Layout (``DIR/campaign.sqlite``, `STORE_FILENAME`; WAL journal, ``synchronous=NORMAL``)::

    run(key TEXT PRIMARY KEY, value TEXT)            -- JSON values, see `RUN_KEYS`
    episodes(method, idx, status, error, steps, any_violation, any_collision,
             any_control_violation, elapsed_s, mcap, rrd)          PRIMARY KEY(method, idx)
    steps(method, idx, k, t, true_state, estimate, cov, control, applied, state_margins,
          control_margins, pred_mean, pred_cov, status, solve_ms, outer_iterations,
          inner_iterations, collision, nees, fallback, blocked_by, relaxation)  PRIMARY KEY(method, idx, k)
    weights(method, idx, log_weight, component)                   PRIMARY KEY(method, idx)

* One transaction per episode (`Store.write_episode`): its episode row and all its step rows are
  committed together, so a crash never leaves half an episode.  Rows are INSERTed, never
  replaced: writing a finished episode twice is an error (`sqlite3.IntegrityError`).
* Array columns are BLOBs of little-endian float64 (``np.asarray(a, "<f8").tobytes()``):
  ``true_state``/``estimate`` (4,), ``cov`` (4, 4), ``control``/``applied`` (2,),
  ``state_margins`` (C,) and ``control_margins`` (4,) (positive = violated, the order of
  `montecarlo.records.StepRecord`), ``pred_mean`` (2,) the plan's predicted position one step
  ahead (``plan_states[1, :2]``) and ``pred_cov`` (2, 2) its covariance (``plan_cov[1, :2, :2]``),
  NaN when the step had no plan (fallback).  The plan of step ``k``'s row was made from the
  belief at step ``k - 1``, so ``pred_mean``/``pred_cov`` predict the same row's ``true_state[:2]``
  (calibration: predicted vs empirical spread).
* ``status`` of an episode is ``"ok"`` or ``"error"`` (then ``error`` holds the traceback and the
  step rows hold the steps it completed); of a step, the planner's status or ``"fallback"``, and
  ``blocked_by`` the obstacle (``obstacle<i>``) its plan does not get past, ``""`` if none
  (`cilqg.problem.Plan.blocked_by`), ``relaxation`` the largest slack a ``recovered`` plan's
  relaxed constraints were given [m] (0 otherwise; `cilqg.problem.Plan.relaxation`), and ``start``
  the start its plan comes from (`cilqg.problem.Plan.start`, ``""`` in a fallback).  A store made
  before these columns gets them (NULL, read as ``""`` and NaN) when opened for writing.
* ``mcap``/``rrd`` are NULL unless the episode was recorded; then they hold the file's path
  relative to the run directory (set only once the file exists).
* A NaN REAL (``solve_ms`` without a plan, ``nees``) is stored as NULL and read back as NaN.
* ``weights`` holds, for an importance-sampled campaign (``--estimator is``) only, each episode's
  log-likelihood ratio ``log phi(xi) - log q(xi)`` and the mixture component it was drawn from
  (0 = unshifted; `montecarlo.runs.rare`), written in the episode's transaction.  A store made
  before the table existed gets it (empty) when opened for writing; read-only, it reads as empty.

The store holds rows and hands out arrays; it computes no statistics (`montecarlo.results.stats`
does, from `Store.arrays`).  Readers work on one method at a time and never hold more.
Column ``k`` of every ``(E, K, ...)`` array is closed-loop step ``k`` (``k = 1 .. K-1``; column 0,
the initial state before any control, holds no record and is never ``valid``), row ``e`` the
episode ``index[e]`` (sorted).  This API is stable: other modules (the report) read it.
"""
import json
import os
import sqlite3
from pathlib import Path

import numpy as np

from ..errors import UsageError
from ..records import EPISODE_OK
from ..words import counted

__all__ = ["STORE_FILENAME", "RUN_KEYS", "Store", "NotAStore", "store_path", "has_store", "error_line"]

STORE_FILENAME = "campaign.sqlite"
STORE_VERSION = 1

#: Keys `montecarlo.campaign` writes into the ``run`` table (JSON values); ``sequential``: the state
#: of an ``--until-settled`` campaign (`montecarlo.runs.sequential`), absent otherwise.
RUN_KEYS = ("scenario_name", "scenario_text", "scenario_sha256", "scenario_source", "seed", "package_version",
            "methods", "episodes", "p", "horizon", "dt", "state_names", "created", "machine", "argv",
            "log_policy", "sequential")

_WEIGHTS_SCHEMA = """
CREATE TABLE IF NOT EXISTS weights (
    method TEXT, idx INTEGER, log_weight REAL, component INTEGER, PRIMARY KEY (method, idx));
"""
_SCHEMA = """
CREATE TABLE IF NOT EXISTS run (key TEXT PRIMARY KEY, value TEXT);
CREATE TABLE IF NOT EXISTS episodes (
    method TEXT, idx INTEGER, status TEXT, error TEXT, steps INTEGER, any_violation INTEGER,
    any_collision INTEGER, any_control_violation INTEGER, elapsed_s REAL, mcap TEXT, rrd TEXT,
    PRIMARY KEY (method, idx));
CREATE TABLE IF NOT EXISTS steps (
    method TEXT, idx INTEGER, k INTEGER, t REAL, true_state BLOB, estimate BLOB, cov BLOB, control BLOB,
    applied BLOB, state_margins BLOB, control_margins BLOB, pred_mean BLOB, pred_cov BLOB, status TEXT,
    solve_ms REAL, outer_iterations INTEGER, inner_iterations INTEGER, collision INTEGER, nees REAL,
    fallback INTEGER, blocked_by TEXT, relaxation REAL, start TEXT, PRIMARY KEY (method, idx, k));
""" + _WEIGHTS_SCHEMA

_EPISODE_COLS = ("method", "idx", "status", "error", "steps", "any_violation", "any_collision",
                 "any_control_violation", "elapsed_s", "mcap", "rrd")
_STEP_COLS = ("method", "idx", "k", "t", "true_state", "estimate", "cov", "control", "applied", "state_margins",
              "control_margins", "pred_mean", "pred_cov", "status", "solve_ms", "outer_iterations",
              "inner_iterations", "collision", "nees", "fallback", "blocked_by", "relaxation", "start")
# step columns added after the first stores were written: (name, SQL type), migrated on a writable open
_ADDED_STEP_COLUMNS = (("blocked_by", "TEXT"), ("relaxation", "REAL"), ("start", "TEXT"))
# the step columns `Store.arrays` reads, in its order, before the added ones
_ARRAY_COLS = ("idx", "k", "t", "true_state", "state_margins", "control_margins", "pred_mean", "pred_cov", "status",
               "solve_ms", "outer_iterations", "inner_iterations", "collision", "nees", "control")
_NAN2 = np.full(2, np.nan)
_NAN22 = np.full((2, 2), np.nan)


def store_path(path):
    """The store file of ``path``: ``path`` itself if it names a ``.sqlite``/``.sqlite3``/``.db``
    file, else the run directory's ``path/campaign.sqlite``."""
    p = Path(path)
    return p if p.suffix in (".sqlite", ".sqlite3", ".db") and not p.is_dir() else p / STORE_FILENAME


def has_store(path):
    """True if ``path`` (a run directory or a store file) holds a campaign store."""
    return store_path(path).is_file()


def run_values(meta, key):
    """``meta[key]`` of the run, then of each of its resumes (None where one did not store it)."""
    return [meta.get(key)] + [r.get(key) for r in meta.get("resumes") or []]


def worker_counts(meta):
    """How many workers ran at once, for the run and then for each resume (the solve times depend on
    it: workers that share cores slow each other's solves); None for one made before that was stored."""
    return run_values(meta, "workers")


def worker_text(counts):
    """`worker_counts` as ``2 / 1``, one number if they are all the same, ``?`` where not stored."""
    shown = ["?" if c is None else str(c) for c in counts]
    return shown[0] if len(set(shown)) == 1 else " / ".join(shown)


def episodes_text(counts, requested=None):
    """How many episodes each method has (``counts``: ``{method: episodes, failed ones included}``):
    ``30 episodes per method`` when all have the run's ``requested`` count (its metadata's
    ``episodes``, the largest ``--episodes`` asked for), else each method's, ``episodes per method:
    cilqg 27, cilqg-cl 26 stored (at most 30 requested)``; ``requested`` None: nothing was fixed in
    advance (until settled)."""
    if requested is not None and counts and all(n == int(requested) for n in counts.values()):
        return f"{counted(int(requested), 'episode')} per method"
    each = ", ".join(f"{m} {n}" for m, n in counts.items())
    return f"episodes per method: {each}" + ("" if requested is None else f" stored (at most {requested} requested)")


def error_line(error, fallback="error"):
    """The line of a stored traceback that says what went wrong: its last non-blank line
    (``numpy.linalg.LinAlgError: Singular matrix``); ``fallback`` if there is none."""
    lines = [ln.strip() for ln in str(error or "").splitlines() if ln.strip()]
    return lines[-1] if lines else fallback


def _blob(a):
    return np.asarray(a, "<f8").tobytes()


def _real(x):
    x = float(x)
    return x if np.isfinite(x) else None


def _prediction(rec):
    """``(pred_mean (2,), pred_cov (2, 2))`` one step ahead of the step's plan; NaN without a plan."""
    ps, pc = getattr(rec, "plan_states", None), getattr(rec, "plan_cov", None)
    if ps is None or pc is None or len(ps) < 2 or len(pc) < 2:
        return _NAN2, _NAN22
    return np.asarray(ps, float)[1, :2], np.asarray(pc, float)[1, :2, :2]


def step_row(method, index, rec):
    """The ``steps`` row (a tuple in `_STEP_COLS` order) of `StepRecord` ``rec``."""
    pm, pc = _prediction(rec)
    return (method, int(index), int(rec.k), float(rec.t), _blob(rec.true_state), _blob(rec.estimate), _blob(rec.cov),
            _blob(rec.control), _blob(rec.applied), _blob(rec.state_margins), _blob(rec.control_margins),
            _blob(pm), _blob(pc), str(rec.status), _real(rec.solve_ms), int(rec.outer_iterations),
            int(rec.inner_iterations), int(bool(rec.collision)), _real(rec.nees), int(bool(rec.fallback)),
            str(rec.blocked_by), _real(rec.relaxation), str(rec.start))


def _stack(blobs, width):
    """``(n, width)`` float64 array from ``n`` BLOBs of ``width`` doubles each."""
    if not blobs:
        return np.zeros((0, width))
    return np.frombuffer(b"".join(blobs), dtype="<f8").reshape(len(blobs), width).astype(float)


class NotAStore(UsageError, sqlite3.DatabaseError):
    """The file a command was given as a campaign store is not one (not SQLite, or without its tables,
    as while a campaign creates it): the user's mistake, and a database error to code that reads stores."""


_STORE_TABLES = {"run", "episodes", "steps"}


def _connect_readonly(path):
    """A connection that only reads (``PRAGMA query_only``): an ordinary one where the file and its
    folder are writable, so that the last connection to close removes the ``-wal`` and ``-shm`` files
    as a finished campaign does (a ``mode=ro`` one leaves them behind: it may not delete them);
    ``mode=ro`` where only the folder is writable (a live campaign's WAL is read) or where a ``-wal``
    file holds committed episodes not yet copied into the main file (a killed campaign's: SQLite reads
    it through the ``-shm`` file, which must then exist); ``immutable=1`` on read-only media otherwise,
    where SQLite could not create its ``-shm`` file."""
    uri = path.resolve().as_uri()
    wal = path.with_name(path.name + "-wal")
    writable = os.access(path.parent, os.W_OK)
    if writable and os.access(path, os.W_OK):
        db = sqlite3.connect(str(path), isolation_level=None, timeout=30.0)
        try:
            db.execute("PRAGMA query_only=1")
            db.execute("SELECT count(*) FROM sqlite_master").fetchone()  # fail here, not at the first read
            return db
        except sqlite3.OperationalError:  # "unable to open database file": read-only media after all
            db.close()
        except sqlite3.DatabaseError:
            db.close()
            raise
    if writable or (wal.is_file() and wal.stat().st_size > 0):
        db = sqlite3.connect(f"{uri}?mode=ro", uri=True, isolation_level=None, timeout=30.0)
        try:
            db.execute("SELECT count(*) FROM sqlite_master").fetchone()  # fail here, not at the first read
            return db
        except sqlite3.OperationalError as exc:
            db.close()
            if writable:
                raise
            raise sqlite3.OperationalError(
                f"cannot read the store {str(path)!r} on read-only media: committed episodes wait in {str(wal)!r} "
                f"(its campaign was killed) and SQLite needs {path.name + '-shm'!r} beside it to read them "
                f"({exc}); copy the run directory somewhere writable") from None
    db = sqlite3.connect(f"{uri}?immutable=1", uri=True, isolation_level=None)
    db.execute("SELECT count(*) FROM sqlite_master").fetchone()
    return db


class Store:
    """A campaign's results store.  ``Store(path)`` opens an existing one (``path``: the run
    directory or the ``.sqlite`` file; `FileNotFoundError` if there is none); ``create=True``
    creates it (and its directory) if needed; ``readonly=True`` only reads, and works on read-only
    media too.  Use as a context manager or call `close`."""

    def __init__(self, path, create=False, readonly=False):
        self.path = store_path(path)
        self.readonly = bool(readonly) and not create
        if not create and not self.path.is_file():
            raise FileNotFoundError(f"no campaign store at {str(self.path)!r}")
        if create:
            self.path.parent.mkdir(parents=True, exist_ok=True)
        elif not self.readonly:  # nothing is written into a file that is not a store
            with Store(self.path, readonly=True):
                pass
        if self.readonly:
            try:
                self._db = _connect_readonly(self.path)
            except sqlite3.OperationalError:  # a store that cannot be read here (read-only media, a lock)
                raise
            except sqlite3.DatabaseError as exc:  # "file is not a database"
                raise NotAStore(f"{str(self.path)!r} is not a readable campaign store ({exc})") from None
            self._check_tables()
            return
        self._db = sqlite3.connect(str(self.path), isolation_level=None, timeout=30.0)
        self._db.execute("PRAGMA journal_mode=WAL")
        self._db.execute("PRAGMA synchronous=NORMAL")
        self._db.executescript(_SCHEMA if create else _WEIGHTS_SCHEMA)
        columns = self._step_columns()
        for name, sql_type in _ADDED_STEP_COLUMNS:
            if columns and name not in columns:  # a store made before the column
                self._db.execute(f"ALTER TABLE steps ADD COLUMN {name} {sql_type}")

    def _check_tables(self):
        """`NotAStore` unless the file is an SQLite database with a campaign store's tables."""
        try:
            tables = {r[0] for r in self._db.execute("SELECT name FROM sqlite_master WHERE type = 'table'")}
        except sqlite3.DatabaseError as exc:
            self.close()
            raise NotAStore(f"{str(self.path)!r} is not a readable campaign store ({exc})") from None
        missing = sorted(_STORE_TABLES - tables)
        if missing:
            self.close()
            raise NotAStore(f"{str(self.path)!r} is not a campaign store (no table{'s' if len(missing) > 1 else ''} "
                            f"{', '.join(missing)})")

    def _step_columns(self):
        return {r[1] for r in self._db.execute("PRAGMA table_info(steps)")}

    # ------------------------------------------------------------------ lifecycle
    def close(self):
        if self._db is not None:
            self._db.close()
            self._db = None

    def __enter__(self):
        return self

    def __exit__(self, *exc):
        self.close()

    def _transaction(self, statements):
        """Run ``[(sql, rows_or_params, many)]`` in one IMMEDIATE transaction; all or nothing."""
        db = self._db
        db.execute("BEGIN IMMEDIATE")
        try:
            for sql, params, many in statements:
                (db.executemany if many else db.execute)(sql, params)
        except BaseException:
            db.execute("ROLLBACK")
            raise
        db.execute("COMMIT")

    # ------------------------------------------------------------------ run metadata
    def write_run(self, meta):
        """Set the run's metadata: every ``key: value`` of ``meta`` (JSON-serialisable) replaces
        the stored value of that key; other keys are kept."""
        rows = [(str(k), json.dumps(v, sort_keys=True)) for k, v in meta.items()]
        self._transaction([("INSERT OR REPLACE INTO run (key, value) VALUES (?, ?)", rows, True)])

    def run_meta(self):
        """The run's metadata as a dict (JSON-decoded values)."""
        return {k: json.loads(v) for k, v in self._db.execute("SELECT key, value FROM run ORDER BY key")}

    # ------------------------------------------------------------------ episodes
    def write_episode(self, result, mcap=None, rrd=None, weight=None):
        """Commit `EpisodeResult` ``result`` (its episode row and all its step rows) in one
        transaction.  ``mcap``/``rrd``: paths (relative to the run directory) of its recordings,
        which must already exist.  A step's ``pred_mean``/``pred_cov`` come from its
        ``plan_states``/``plan_cov`` (only rows 0 and 1 are read), NaN when they are None.
        ``weight``: ``(log_weight, component)`` of an importance-sampled episode, or None."""
        m, i = str(result.method), int(result.index)
        ep = (m, i, str(result.status), str(result.error or ""), len(result.steps), int(result.any_violation),
              int(result.any_collision), int(result.any_control_violation), _real(result.elapsed_s),
              None if mcap is None else str(mcap), None if rrd is None else str(rrd))
        steps = [step_row(m, i, rec) for rec in result.steps]
        extra = [] if weight is None else [
            ("INSERT INTO weights (method, idx, log_weight, component) VALUES (?, ?, ?, ?)",
             (m, i, float(weight[0]), int(weight[1])), False)]
        self._transaction(extra + [
            (f"INSERT INTO episodes ({', '.join(_EPISODE_COLS)}) VALUES ({', '.join('?' * len(_EPISODE_COLS))})",
             ep, False),
            (f"INSERT INTO steps ({', '.join(_STEP_COLS)}) VALUES ({', '.join('?' * len(_STEP_COLS))})",
             steps, True),
        ])

    def set_episode_files(self, method, idx, mcap, rrd):
        """Point episode ``(method, idx)`` at its recordings (paths relative to the run directory)."""
        self._transaction([("UPDATE episodes SET mcap = ?, rrd = ? WHERE method = ? AND idx = ?",
                            (None if mcap is None else str(mcap), None if rrd is None else str(rrd),
                             str(method), int(idx)), False)])

    def delete_episode(self, method, idx):
        """Remove episode ``(method, idx)`` and its steps (one transaction); it then runs again on resume."""
        key = (str(method), int(idx))
        self._transaction([("DELETE FROM steps WHERE method = ? AND idx = ?", key, False),
                           ("DELETE FROM weights WHERE method = ? AND idx = ?", key, False),
                           ("DELETE FROM episodes WHERE method = ? AND idx = ?", key, False)])

    def finished(self, method):
        """Indices of the finished episodes of ``method`` (status ok or error)."""
        return {int(r[0]) for r in self._db.execute("SELECT idx FROM episodes WHERE method = ?", (str(method),))}

    def count(self, methods=None, failed=False):
        """Number of stored episodes: of ``methods`` only (a list) if given, failed ones only if
        ``failed``."""
        sql, params = "SELECT count(*) FROM episodes WHERE 1", []
        if failed:
            sql += " AND status != ?"
            params.append(EPISODE_OK)
        if methods is None:
            return int(self._db.execute(sql, params).fetchone()[0])
        return sum(int(self._db.execute(sql + " AND method = ?", params + [str(m)]).fetchone()[0]) for m in methods)

    def failures(self, method=None, limit=None):
        """Failed episodes (status not ok) as ``(method, idx, error line)``, ordered by method and
        index; ``limit`` keeps the first ones.  Reads only the failed rows."""
        sql = "SELECT method, idx, status, error FROM episodes WHERE status != ?"
        params = [EPISODE_OK]
        if method is not None:
            sql += " AND method = ?"
            params.append(str(method))
        sql += " ORDER BY method, idx"
        if limit is not None:
            sql += " LIMIT ?"
            params.append(int(limit))
        return [(m, int(i), error_line(err, st)) for m, i, st, err in self._db.execute(sql, params)]

    def weights(self, method):
        """``(index, log_weight, component)`` arrays of ``method``'s weighted episodes, by index
        (empty for a crude campaign, and for a store older than the ``weights`` table)."""
        has = self._db.execute("SELECT count(*) FROM sqlite_master WHERE type = 'table' AND name = 'weights'")
        rows = (self._db.execute("SELECT idx, log_weight, component FROM weights WHERE method = ? ORDER BY idx",
                                 (str(method),)).fetchall() if has.fetchone()[0] else [])
        return (np.array([r[0] for r in rows], dtype=int), np.array([r[1] for r in rows], dtype=float),
                np.array([r[2] for r in rows], dtype=int))

    def methods(self):
        """Methods that have at least one stored episode (sorted)."""
        return [r[0] for r in self._db.execute("SELECT DISTINCT method FROM episodes ORDER BY method")]

    def episode_rows(self, method=None):
        """Episode rows as dicts (keys: the ``episodes`` columns), ordered by method and index."""
        sql = f"SELECT {', '.join(_EPISODE_COLS)} FROM episodes"
        cur = (self._db.execute(sql + " WHERE method = ? ORDER BY idx", (str(method),)) if method is not None
               else self._db.execute(sql + " ORDER BY method, idx"))
        return [dict(zip(_EPISODE_COLS, r)) for r in cur]

    def step_rows(self, method=None):
        """Raw step rows as dicts (BLOBs as bytes), ordered by method, index and step."""
        present = self._step_columns()
        missing = {name: "NULL" if sql_type == "REAL" else "''" for name, sql_type in _ADDED_STEP_COLUMNS}
        cols = [c if c in present else f"{missing[c]} AS {c}" for c in _STEP_COLS]
        sql = f"SELECT {', '.join(cols)} FROM steps"
        cur = (self._db.execute(sql + " WHERE method = ? ORDER BY idx, k", (str(method),)) if method is not None
               else self._db.execute(sql + " ORDER BY method, idx, k"))
        return [dict(zip(_STEP_COLS, r)) for r in cur]

    # ------------------------------------------------------------------ arrays
    def arrays(self, method):
        """All stored episodes of ``method`` as arrays (``E`` episodes, ``K`` = largest step + 1,
        ``C`` state constraints; column ``k`` = step ``k``, see the module docstring):

        * the arguments of `montecarlo.results.stats.summarize` (its `SUMMARIZE_KEYS`): ``episodes_ok (E,)``,
          ``state_viol (E, K, C)`` = state_margins > 0, ``valid (E, K)`` (step recorded),
          ``control_viol (E, K, 4)`` = control_margins > 0, ``collision (E, K)``,
          ``nees (E, K)``, ``solve_ms (E, K)``;
        * for other readers: ``state_margins (E, K, C)`` (the true margins, > 0 violated),
          ``t (E, K)``, ``true_state (E, K, 4)``, ``control (E, K, 2)`` (commanded), ``pred_mean (E, K, 2)``,
          ``pred_cov (E, K, 2, 2)``, ``inner_iterations``/``outer_iterations (E, K)`` int,
          ``status (E, K)`` str (``""`` where not valid), ``blocked_by (E, K)`` str (``""`` where the
          plan passes, or not valid), ``relaxation (E, K)`` (NaN where not valid or not stored),
          ``start (E, K)`` str (``""`` where not valid, a fallback, or not stored),
          ``index (E,)`` int.

        Entries where ``valid`` is False are False/0/NaN/"".  ``C`` comes from the stored
        margins, else from the run's ``state_names``.
        """
        m = str(method)
        present = self._step_columns()
        eps = self._db.execute("SELECT idx, status FROM episodes WHERE method = ? ORDER BY idx", (m,)).fetchall()
        index = np.array([r[0] for r in eps], dtype=int)
        ok = np.array([r[1] == EPISODE_OK for r in eps], dtype=bool)
        selected = list(_ARRAY_COLS) + [name if name in present else "NULL" for name, _ in _ADDED_STEP_COLUMNS]
        rows = self._db.execute(f"SELECT {', '.join(selected)} FROM steps WHERE method = ? ORDER BY idx, k",
                                (m,)).fetchall()
        if rows:
            C = len(rows[0][4]) // 8
        else:
            meta = self.run_meta()
            C = len(meta.get("state_names") or [])
        E = len(index)
        K = (max(r[1] for r in rows) + 1) if rows else 1
        col = list(zip(*rows)) if rows else [()] * len(selected)
        e = np.searchsorted(index, np.array(col[0], dtype=int))
        k = np.array(col[1], dtype=int)

        def grid(values, shape_tail, fill, dtype):
            out = np.full((E, K) + shape_tail, fill, dtype=dtype)
            if len(k):
                out[e, k] = values
            return out

        def reals(c):
            return np.array(col[c], dtype=float) if rows else np.zeros(0)

        def ints(c):
            return np.array(col[c], dtype=np.int64) if rows else np.zeros(0, np.int64)

        valid = grid(True, (), False, bool)
        return {
            "episodes_ok": ok,
            "state_viol": grid(_stack(col[4], C) > 0.0, (C,), False, bool),
            "state_margins": grid(_stack(col[4], C), (C,), np.nan, float),
            "valid": valid,
            "control_viol": grid(_stack(col[5], 4) > 0.0, (4,), False, bool),
            "collision": grid(ints(12) != 0, (), False, bool),
            "nees": grid(reals(13), (), np.nan, float),
            "solve_ms": grid(reals(9), (), np.nan, float),
            "t": grid(reals(2), (), np.nan, float),
            "true_state": grid(_stack(col[3], 4), (4,), np.nan, float),
            "pred_mean": grid(_stack(col[6], 2), (2,), np.nan, float),
            "pred_cov": grid(_stack(col[7], 4).reshape(-1, 2, 2), (2, 2), np.nan, float),
            "outer_iterations": grid(ints(10), (), 0, np.int64),
            "inner_iterations": grid(ints(11), (), 0, np.int64),
            "status": grid(np.array(col[8], dtype=object) if rows else np.zeros(0, object), (), "", object),
            "control": grid(_stack(col[14], 2), (2,), np.nan, float),
            "blocked_by": grid(np.array([b or "" for b in col[15]], dtype=object) if rows else np.zeros(0, object),
                               (), "", object),
            "relaxation": grid(np.array([np.nan if r is None else r for r in col[16]], dtype=float) if rows
                               else np.zeros(0), (), np.nan, float),
            "start": grid(np.array([b or "" for b in col[17]], dtype=object) if rows else np.zeros(0, object),
                          (), "", object),
            "index": index,
        }
