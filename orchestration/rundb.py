"""The run database: everything a run produced, in one SQLite file.

Arrays are stored as JSON lists (Python's float repr round-trips float64 exactly), so two runs
can be compared value for value. Wall-clock quantities (solver times, the run's duration) live
in columns named ``*_time`` or keys ``wall_*``; everything else is a function of the scenario
and its seed.
"""

from __future__ import annotations

import json
import sqlite3
from pathlib import Path

import numpy as np

from common.errors import StorageError
from robot_agent.rounds import parse_tokens

SCHEMA = """
CREATE TABLE IF NOT EXISTS meta (key TEXT PRIMARY KEY, value TEXT NOT NULL);
CREATE TABLE IF NOT EXISTS truth (
    k INTEGER PRIMARY KEY, state TEXT NOT NULL, px REAL, py REAL, pz REAL);
CREATE TABLE IF NOT EXISTS measurements (
    k INTEGER, robot INTEGER, sensed INTEGER, z TEXT, R TEXT, trace_R REAL, PRIMARY KEY (k, robot));
CREATE TABLE IF NOT EXISTS estimates (
    k INTEGER, robot INTEGER, state TEXT NOT NULL, P TEXT NOT NULL, trace_P REAL, err REAL, nees REAL,
    trace_R REAL, sensed INTEGER, plan_ver INTEGER, px REAL, py REAL, pz REAL, missing INTEGER,
    PRIMARY KEY (k, robot));
CREATE TABLE IF NOT EXISTS centralized (
    k INTEGER PRIMARY KEY, state TEXT NOT NULL, P TEXT NOT NULL, trace_P REAL, err REAL, nees REAL);
CREATE TABLE IF NOT EXISTS events (
    k INTEGER, robot INTEGER, trace_R_before REAL, trace_R_after REAL, strategy TEXT, status TEXT,
    plan_ver INTEGER, objective REAL, solve_time REAL, message TEXT, PRIMARY KEY (k, robot, status));
CREATE TABLE IF NOT EXISTS plans (
    ver INTEGER PRIMARY KEY, activate_at INTEGER, epoch INTEGER, robot INTEGER, strategy TEXT,
    adjacency TEXT, weights TEXT, positions TEXT, latency_time REAL);
CREATE TABLE IF NOT EXISTS counters (name TEXT PRIMARY KEY, value INTEGER);
CREATE TABLE IF NOT EXISTS deaths (
    node TEXT, pid INTEGER, exit_code INTEGER, signal TEXT, wall_time REAL, epoch INTEGER, noticed_by TEXT,
    action TEXT, detected_time REAL, plan_ver INTEGER, repair_active_time REAL, restart_after_time REAL,
    restarted_pid INTEGER, rejoin_plan_time REAL, rejoin_active_time REAL, PRIMARY KEY (node, pid));
"""
#: realtime runs only (issue 18; a lockstep run's database has neither table): per robot and
#: epoch, the rounds combined, L_eff (rounds with every neighbour's value), the values replaced by
#: the own value and (a separate count) the values used late, ``overran``: whether the epoch ended
#: after the next one was due or was cut short by it (fewer rounds than L), and its duration from
#: the epoch's stamp; per link and epoch, the fate of the sender's value in every
#: round, comma-separated (robot_agent.rounds: the round whose value was combined, l itself when it
#: was delivered in its round, an earlier one when used late; R replaced by the own value; - not run)
REALTIME_SCHEMA = """
CREATE TABLE IF NOT EXISTS rounds (
    k INTEGER, robot INTEGER, rounds INTEGER, l_eff INTEGER, replaced INTEGER, late INTEGER, overran INTEGER,
    epoch_time REAL, PRIMARY KEY (k, robot));
CREATE TABLE IF NOT EXISTS fates (
    k INTEGER, receiver INTEGER, sender INTEGER, fates TEXT NOT NULL, PRIMARY KEY (k, receiver, sender));
"""
ROUNDS_COLUMNS = ("k", "robot", "rounds", "l_eff", "replaced", "late", "overran", "epoch_time")
DEATH_COLUMNS = ("node", "pid", "exit_code", "signal", "wall_time", "epoch", "noticed_by", "action", "detected_time",
                 "plan_ver", "repair_active_time", "restart_after_time", "restarted_pid", "rejoin_plan_time",
                 "rejoin_active_time")

#: the tables of :func:`deterministic_contents`; ``deaths`` (node processes that died during a
#: Zenoh run: pids, wall times) is left out, it is the one table no seed determines
TABLES = ("meta", "truth", "measurements", "estimates", "centralized", "events", "plans", "counters")


#: SQLite errors that say the statement is wrong (a bug, a duplicate row), not that the storage failed
_NOT_STORAGE = (sqlite3.IntegrityError, sqlite3.ProgrammingError, sqlite3.DataError, sqlite3.NotSupportedError)


def _reason(exc: BaseException) -> str:
    """SQLite's or the OS's words for a failed write, on one line."""
    text = getattr(exc, "strerror", None) or str(exc) or type(exc).__name__
    return " ".join(text.split())


def dumps(arr) -> str | None:
    return None if arr is None else json.dumps(np.asarray(arr).tolist())


def loads(text: str | None):
    return None if text is None else np.asarray(json.loads(text))


class RunDatabase:
    """The run database being written.

    Writes go through :meth:`write`, :meth:`write_many`, :meth:`set_meta`, :meth:`add_counters`
    and :meth:`commit`. When SQLite cannot write (disk full, I/O error, a read-only file, the
    process's file size limit) the open transaction is rolled back, :attr:`failure` says why in
    one line, and every later write is skipped: the file keeps what was committed (every 50
    epochs, see the recorder), consistent, and the launcher, which watches :attr:`failure`,
    stops the run (exit code 3). Reads use :attr:`conn` directly.
    """

    failure: str | None = None  # why the database can no longer be written (None: it can)

    def __init__(self, path: str | Path = ":memory:"):
        """A new, empty run database at ``path`` (``":memory:"``: none on disk). An existing file there
        is replaced, so never open a finished run with this: :func:`open_existing` reads one.
        StorageError when it cannot be created."""
        self.path = str(path)
        try:
            if self.path != ":memory:":
                Path(self.path).parent.mkdir(parents=True, exist_ok=True)
                if Path(self.path).exists():
                    Path(self.path).unlink()
            self.conn = sqlite3.connect(self.path)
            self.conn.executescript(SCHEMA)
        except (sqlite3.Error, OSError) as exc:
            raise StorageError(f"the run database {self.path} cannot be created: {_reason(exc)}") from None

    # --- writing (failures end in self.failure, never in an exception) -------------------------
    def write(self, sql: str, params: tuple = ()) -> bool:
        """Execute one writing statement; False once the database has failed."""
        return self._guarded(self.conn.execute, sql, params)

    def write_many(self, sql: str, rows) -> bool:
        """``write`` for many rows (one ``executemany``)."""
        return self._guarded(self.conn.executemany, sql, rows)

    def _guarded(self, call, sql: str, args) -> bool:
        if self.failure is not None:
            return False
        try:
            call(sql, args)
            return True
        except sqlite3.DatabaseError as exc:
            if isinstance(exc, _NOT_STORAGE):
                raise
            self._failed(exc)
            return False

    def _failed(self, exc: Exception) -> None:
        self.failure = f"{_reason(exc)} ({self.path})"
        try:  # back to the last commit: what the file holds stays consistent
            self.conn.rollback()
        except sqlite3.Error:
            pass

    def set_meta(self, key: str, value) -> None:
        self.write("INSERT OR REPLACE INTO meta VALUES (?, ?)",
                   (key, value if isinstance(value, str) else json.dumps(value)))

    def meta(self) -> dict:
        return dict(self.conn.execute("SELECT key, value FROM meta"))

    def add_counters(self, counters: dict) -> None:
        for name, value in counters.items():
            self.write("INSERT INTO counters VALUES (?, ?) ON CONFLICT(name) DO UPDATE SET value = value + ?",
                       (name, int(value), int(value)))

    def counters(self) -> dict:
        return dict(self.conn.execute("SELECT name, value FROM counters"))

    def write_deaths(self, rows: list[dict]) -> None:
        """Node processes that died during the run (``orchestration.deaths.Death.row``)."""
        self.write_many(f"INSERT OR REPLACE INTO deaths VALUES ({', '.join('?' * len(DEATH_COLUMNS))})",
                        [tuple(r[c] for c in DEATH_COLUMNS) for r in rows])

    def deaths(self) -> list[dict]:
        try:
            rows = self.conn.execute(f"SELECT {', '.join(DEATH_COLUMNS)} FROM deaths ORDER BY wall_time").fetchall()
        except sqlite3.OperationalError:  # a database written before issue 14
            return []
        return [dict(zip(DEATH_COLUMNS, r)) for r in rows]

    def add_realtime_tables(self) -> None:
        """The tables of :data:`REALTIME_SCHEMA` (the recorder of a realtime run)."""
        self._guarded(lambda sql, _: self.conn.executescript(sql), REALTIME_SCHEMA, ())

    def has_table(self, name: str) -> bool:
        return self.conn.execute("SELECT 1 FROM sqlite_master WHERE type = 'table' AND name = ?",
                                 (name,)).fetchone() is not None

    def has_estimates(self) -> bool:
        """Whether any tracker estimate is recorded (a run stopped before its first epoch has none)."""
        return self.conn.execute("SELECT 1 FROM estimates LIMIT 1").fetchone() is not None

    def has_estimate(self, k: int, robot: int) -> bool:
        """Whether the ``estimates`` table has the row of robot ``robot`` at epoch ``k``."""
        return self.conn.execute("SELECT 1 FROM estimates WHERE k = ? AND robot = ?", (k, robot)).fetchone() is not None

    def rounds(self) -> list[dict]:
        """The ``rounds`` table's rows by (k, robot) (a realtime run; [] for any other)."""
        if not self.has_table("rounds"):
            return []
        rows = self.conn.execute(f"SELECT {', '.join(ROUNDS_COLUMNS)} FROM rounds ORDER BY k, robot").fetchall()
        return [dict(zip(ROUNDS_COLUMNS, r)) for r in rows]

    def fates(self) -> dict[tuple[int, int], dict[int, list[int]]]:
        """(k, receiver) -> sender -> the fate token of each round (``robot_agent.rounds.parse_tokens``;
        a realtime run; {} for any other)."""
        out: dict[tuple[int, int], dict[int, list[int]]] = {}
        if self.has_table("fates"):
            for k, i, j, f in self.conn.execute("SELECT k, receiver, sender, fates FROM fates ORDER BY k, receiver"):
                out.setdefault((k, i), {})[j] = parse_tokens(f)
        return out

    def commit(self) -> None:
        if self.failure is not None:
            return
        try:
            self.conn.commit()
        except sqlite3.DatabaseError as exc:
            self._failed(exc)

    def close(self) -> None:
        self.commit()
        self.conn.close()

    # --- readers -----------------------------------------------------------------------
    def table(self, name: str, order: str | None = None) -> list[tuple]:
        if name not in TABLES:
            raise ValueError(f"unknown table {name!r}")
        q = f"SELECT * FROM {name}" + (f" ORDER BY {order}" if order else "")
        return self.conn.execute(q).fetchall()

    def columns(self, name: str) -> list[str]:
        return [r[1] for r in self.conn.execute(f"PRAGMA table_info({name})")]

    def per_epoch(self, column: str) -> np.ndarray:
        """(T, n) array of an ``estimates`` column, NaN where a tracker has no row."""
        if column not in self.columns("estimates"):
            raise ValueError(f"unknown estimates column {column!r}")
        rows = self.conn.execute(f"SELECT k, robot, {column} FROM estimates").fetchall()
        if not rows:
            return np.zeros((0, 0))
        T = max(r[0] for r in rows) + 1
        n = max(r[1] for r in rows) + 1
        out = np.full((T, n), np.nan)
        for k, i, v in rows:
            out[k, i] = np.nan if v is None else v
        return out

    def estimates(self) -> np.ndarray:
        """(T, n, s) state estimates, NaN where a tracker has no row (empty with none recorded)."""
        rows = self.conn.execute("SELECT k, robot, state FROM estimates ORDER BY k, robot").fetchall()
        if not rows:  # as per_epoch: a run stopped before its first epoch
            return np.zeros((0, 0, 0))
        T = max(r[0] for r in rows) + 1
        n = max(r[1] for r in rows) + 1
        s = len(json.loads(rows[0][2]))
        out = np.full((T, n, s), np.nan)
        for k, i, st in rows:
            out[k, i] = json.loads(st)
        return out

    def centralized_column(self, column: str) -> np.ndarray:
        """(T,) a ``centralized`` column by epoch."""
        if column not in self.columns("centralized"):
            raise ValueError(f"unknown centralized column {column!r}")
        return np.array([r[0] for r in self.conn.execute(f"SELECT {column} FROM centralized ORDER BY k")])

    def truth_states(self) -> np.ndarray:
        return np.array([json.loads(r[0]) for r in self.conn.execute("SELECT state FROM truth ORDER BY k")])

    def plans(self) -> list[dict]:
        cols = self.columns("plans")
        return [dict(zip(cols, r)) for r in self.table("plans", "ver")]

    def events(self) -> list[dict]:
        cols = self.columns("events")
        return [dict(zip(cols, r)) for r in self.table("events", "k, robot, status")]


def deterministic_contents(path: str | Path) -> dict:
    """Every table's rows with wall-clock columns left out: equal for equal scenario and seed.
    ``path``: a run folder or its run database (:func:`open_existing`); table name -> rows."""
    db = open_existing(path)
    out = {}
    try:
        for name in TABLES:
            cols = [c for c in db.columns(name) if not c.endswith("_time")]
            # every column in the order: two events of one robot at one epoch (a rejoin and a
            # deterioration seen with its first heartbeat) come in one order whatever the insertion's
            order = ", ".join(str(i + 1) for i in range(len(cols)))
            rows = db.conn.execute(f"SELECT {', '.join(cols)} FROM {name} ORDER BY {order}").fetchall()
            if name == "meta":
                rows = [r for r in rows if not str(r[0]).startswith("wall_")]
            out[name] = rows
    finally:
        db.conn.close()
    return out


def meta_json(meta: dict, key: str, default):
    """The meta table's JSON value of ``key``; ``default`` when it is missing, not JSON or not of
    the default's type (another program's ``meta`` table)."""
    try:
        value = json.loads(meta[key]) if key in meta else default
    except (TypeError, ValueError):
        return default
    return value if isinstance(value, type(default)) else default


def unreadable(path: Path, exc: BaseException) -> str:
    """The tools' words (summary, viewer view, fates) for a file that is not a run database they
    can read: not SQLite, no run tables, no scenario recorded, another version's layout; or one
    that cannot be read where it is (a run cut short left its journal, on a read-only file system)."""
    if str(getattr(exc, "sqlite_errorname", "")).startswith("SQLITE_BUSY"):  # a run database, not readable now
        return ("a run database that another process holds locked (one writing it, a sqlite3 shell with a "
                "transaction open) longer than SQLite waits (5 s); try again once it lets go")
    if getattr(exc, "sqlite_errorname", None) == "SQLITE_READONLY_ROLLBACK":
        return (f"a run database whose run was cut short as it wrote: its journal {path.name}-journal must be "
                "rolled back before it can be read, and this file system cannot be written; copy the run folder "
                "somewhere it can (journal included) and read it there")
    if path.stat().st_size == 0:
        why = "an empty file"
    elif isinstance(exc, KeyError) and exc.args:  # a key the run database's meta or scenario lacks
        why = f"no {exc.args[0]!r} recorded"
    else:
        why = " ".join(str(exc).split()) or type(exc).__name__
    return f"not a run database this version can read ({why})"


def run_database(path: Path) -> Path:
    """The run database a command line is given: a run folder's ``run.sqlite``, or the file itself."""
    return path / "run.sqlite" if path.is_dir() else path


def open_existing(path: str | Path) -> RunDatabase:
    """Open a finished run database for reading (without wiping it): ``path`` is a run folder (its
    ``run.sqlite``, as the command-line tools take it) or the database file itself. Raises
    FileNotFoundError when there is none; read with the :class:`RunDatabase` readers or ``.conn``."""
    path = run_database(Path(path))
    if not path.exists():
        raise FileNotFoundError(path)
    db = RunDatabase.__new__(RunDatabase)
    db.path = str(path)
    db.conn = sqlite3.connect(db.path)
    return db
