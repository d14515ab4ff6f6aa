"""The durable task store: SQLite in WAL mode, every change committed before a method returns.

    with TaskStore.open("uavsched.db") as store:
        task, created = store.submit(NewTask(...))
        store.transition(task.id, TaskState.ASSIGNED, vehicle_id="v1", mission_s=12.5)

Crash safety: `journal_mode=WAL` with `synchronous=FULL`, and every method
commits before it returns, so whatever a method has acknowledged survives a
kill -9 (and a power cut). A change is one transaction: a task is never half
stored, and each change of state is a row in `task_events` with its wall-clock
and mission time.

The calls are synchronous stdlib `sqlite3`, serialised by one lock, so the
daemon may call them from its event loop and from a worker thread (it commits
bursts of submissions there with `submit_many`: one transaction, one fsync,
for the whole burst). Other processes may read the file meanwhile (WAL readers
never block the writer); only this store should write it.

One writer: `open` takes an exclusive lock (`flock`) on `<store>.lock` beside the
file before it touches the database, and holds it until `close()` or the end of the
process (the kernel drops it then, however the process ends). A second writer, in
another process or this one, gets `StoreLockedError` naming the holder's pid. The lock
is on a file of its own, not the database: SQLite locks the database file with POSIX
locks, which a process loses when it closes *any* descriptor of that file, and which
some network file systems map onto `flock`. The lock file stays after `close()` (removing
it would let two processes lock two different files of one name). A store opened with
`fleet_id` remembers the first fleet id (a meta row) and refuses another with
`StoreFleetMismatchError`. `open(..., read_only=True)` takes no lock and writes
nothing: a reader (`uavsched status`) beside the running daemon.

Failures: a write that cannot be made (disk full, a size cap reached with
`limit_size`, an I/O error) raises `StoreWriteError` and leaves the store as it
was, still readable; the next write is tried afresh, so the store recovers by
itself once space returns. A file that is not a task store, or a corrupt one,
is refused at `open` with one `StoreError` naming the file.

Times: `release_s`, `deadline_s` and an event's `mission_s` are mission
seconds, counted from the mission epoch (`epoch_unix()`, kept in the store so
a restarted daemon keeps its clock); `created_unix`, `updated_unix` and
`at_unix` are wall-clock Unix seconds.
"""

from __future__ import annotations

import fcntl
import io
import math
import os
import sqlite3
import threading
import time
from collections.abc import Callable, Iterator, Mapping, Sequence
from contextlib import contextmanager, suppress
from dataclasses import dataclass
from enum import StrEnum
from pathlib import Path
from types import TracebackType
from typing import Any, Self

SCHEMA_VERSION = 1
LOCK_SUFFIX = ".lock"  # the writer's lock file: `<store>.lock`, beside the store


class TaskState(StrEnum):
    ACCEPTED = "accepted"
    ASSIGNED = "assigned"
    IN_PROGRESS = "in_progress"
    COMPLETED = "completed"
    FAILED = "failed"
    EXPIRED = "expired"
    CANCELLED = "cancelled"

    @property
    def is_terminal(self) -> bool:
        return self in TERMINAL_STATES


TERMINAL_STATES: frozenset[TaskState] = frozenset(
    {TaskState.COMPLETED, TaskState.FAILED, TaskState.EXPIRED, TaskState.CANCELLED}
)

ALLOWED_TRANSITIONS: Mapping[TaskState, frozenset[TaskState]] = {
    TaskState.ACCEPTED: frozenset({TaskState.ASSIGNED, TaskState.EXPIRED, TaskState.CANCELLED}),
    TaskState.ASSIGNED: frozenset(
        {
            TaskState.IN_PROGRESS,
            TaskState.ACCEPTED,  # released back
            TaskState.FAILED,
            TaskState.EXPIRED,
            TaskState.CANCELLED,
        }
    ),
    TaskState.IN_PROGRESS: frozenset(
        {
            TaskState.COMPLETED,
            TaskState.FAILED,
            TaskState.ACCEPTED,  # released back
            TaskState.EXPIRED,
            TaskState.CANCELLED,
        }
    ),
    TaskState.COMPLETED: frozenset(),
    TaskState.FAILED: frozenset(),
    TaskState.EXPIRED: frozenset(),
    TaskState.CANCELLED: frozenset(),
}


class StoreError(Exception):
    """The store cannot be opened or used."""


class StoreWriteError(StoreError):
    """A write the store could not make (disk full, size cap, I/O error); nothing was changed.
    `reason` is SQLite's, for the client (e.g. "database or disk is full")."""

    def __init__(self, message: str, reason: str) -> None:
        super().__init__(message)
        self.reason = reason


class StoreLockedError(StoreError):
    """Another open store holds the writer's lock (another daemon on this file, in this process or
    another); `holder_pid` is the pid the holder wrote into the lock file (None if unreadable)."""

    def __init__(self, path: Path, lock_path: Path, holder_pid: int | None) -> None:
        holder = f"process {holder_pid}" if holder_pid is not None else "another process"
        super().__init__(
            f"{path}: the task store is in use by {holder} (lock {lock_path}): one daemon per store; "
            "stop that one, or give this one a store_path of its own"
        )
        self.path = path
        self.lock_path = lock_path
        self.holder_pid = holder_pid


class StoreFleetMismatchError(StoreError):
    """The store belongs to another fleet: it was first opened with `stored_fleet_id`."""

    def __init__(self, path: Path, stored_fleet_id: str, fleet_id: str) -> None:
        super().__init__(
            f"{path}: the task store belongs to fleet {stored_fleet_id!r}, not {fleet_id!r}; "
            "give this fleet a store_path of its own"
        )
        self.path = path
        self.stored_fleet_id = stored_fleet_id
        self.fleet_id = fleet_id


class UnknownTaskError(StoreError, LookupError):
    def __init__(self, task_id: str) -> None:
        super().__init__(f"no task {task_id!r}")
        self.task_id = task_id


class InvalidTransitionError(StoreError):
    """A change of state the task's life does not allow."""

    def __init__(self, task_id: str, from_state: TaskState, to_state: TaskState, detail: str = "") -> None:
        allowed = ", ".join(sorted(ALLOWED_TRANSITIONS[from_state])) or "nothing (terminal)"
        message = f"task {task_id!r}: cannot go from {from_state} to {to_state} (allowed: {allowed})"
        super().__init__(f"{message}: {detail}" if detail else message)
        self.task_id = task_id
        self.from_state = from_state
        self.to_state = to_state


@dataclass(frozen=True)
class NewTask:
    """What a submission carries (validated at the edge, before it gets here)."""

    id: str
    lat_deg: float
    lon_deg: float
    alt_m: float
    east_m: float
    north_m: float
    release_s: float
    deadline_s: float
    service_s: float
    priority: int


@dataclass(frozen=True)
class StoredTask:
    id: str
    lat_deg: float
    lon_deg: float
    alt_m: float
    east_m: float
    north_m: float
    release_s: float
    deadline_s: float
    service_s: float
    priority: int
    state: TaskState
    vehicle_id: str | None
    reason: str | None  # the reason given with the latest change of state
    created_unix: float
    updated_unix: float

    @property
    def is_terminal(self) -> bool:
        return self.state.is_terminal

    def as_new_task(self) -> NewTask:
        """The submitted fields: compare with a resubmission to tell a true duplicate from a clash."""
        return NewTask(
            id=self.id,
            lat_deg=self.lat_deg,
            lon_deg=self.lon_deg,
            alt_m=self.alt_m,
            east_m=self.east_m,
            north_m=self.north_m,
            release_s=self.release_s,
            deadline_s=self.deadline_s,
            service_s=self.service_s,
            priority=self.priority,
        )


@dataclass(frozen=True)
class TaskEvent:
    task_id: str
    state: TaskState
    vehicle_id: str | None
    reason: str | None
    at_unix: float
    mission_s: float | None  # None for a submission made without a mission time


_STATES_SQL = ", ".join(f"'{s.value}'" for s in TaskState)
_TERMINAL_SQL = ", ".join(f"'{s.value}'" for s in sorted(TERMINAL_STATES))

_SCHEMA = (
    "CREATE TABLE IF NOT EXISTS meta (key TEXT PRIMARY KEY, value NOT NULL)",
    f"""CREATE TABLE IF NOT EXISTS tasks (
        id TEXT PRIMARY KEY CHECK (length(id) > 0),
        lat_deg REAL NOT NULL,
        lon_deg REAL NOT NULL,
        alt_m REAL NOT NULL,
        east_m REAL NOT NULL,
        north_m REAL NOT NULL,
        release_s REAL NOT NULL,
        deadline_s REAL NOT NULL,
        service_s REAL NOT NULL,
        priority INTEGER NOT NULL,
        state TEXT NOT NULL CHECK (state IN ({_STATES_SQL})),
        vehicle_id TEXT,
        reason TEXT,
        created_unix REAL NOT NULL,
        updated_unix REAL NOT NULL
    )""",
    "CREATE INDEX IF NOT EXISTS tasks_by_state ON tasks (state, release_s, id)",
    f"""CREATE TABLE IF NOT EXISTS task_events (
        seq INTEGER PRIMARY KEY AUTOINCREMENT,
        task_id TEXT NOT NULL REFERENCES tasks (id),
        state TEXT NOT NULL CHECK (state IN ({_STATES_SQL})),
        vehicle_id TEXT,
        reason TEXT,
        at_unix REAL NOT NULL,
        mission_s REAL
    )""",
    "CREATE INDEX IF NOT EXISTS task_events_by_task ON task_events (task_id, seq)",
)

_TASK_COLUMNS = (
    "id, lat_deg, lon_deg, alt_m, east_m, north_m, release_s, deadline_s, service_s, priority, "
    "state, vehicle_id, reason, created_unix, updated_unix"
)
_ORDER = "ORDER BY release_s, id"


def _opt_str(value: Any) -> str | None:
    return None if value is None else str(value)


def _task_from_row(row: sqlite3.Row) -> StoredTask:
    return StoredTask(
        id=str(row["id"]),
        lat_deg=float(row["lat_deg"]),
        lon_deg=float(row["lon_deg"]),
        alt_m=float(row["alt_m"]),
        east_m=float(row["east_m"]),
        north_m=float(row["north_m"]),
        release_s=float(row["release_s"]),
        deadline_s=float(row["deadline_s"]),
        service_s=float(row["service_s"]),
        priority=int(row["priority"]),
        state=TaskState(row["state"]),
        vehicle_id=_opt_str(row["vehicle_id"]),
        reason=_opt_str(row["reason"]),
        created_unix=float(row["created_unix"]),
        updated_unix=float(row["updated_unix"]),
    )


def _accepted(task: NewTask, now_unix: float) -> StoredTask:
    """The row `submit_many` just inserted, without reading it back."""
    return StoredTask(
        id=task.id,
        lat_deg=float(task.lat_deg),
        lon_deg=float(task.lon_deg),
        alt_m=float(task.alt_m),
        east_m=float(task.east_m),
        north_m=float(task.north_m),
        release_s=float(task.release_s),
        deadline_s=float(task.deadline_s),
        service_s=float(task.service_s),
        priority=int(task.priority),
        state=TaskState.ACCEPTED,
        vehicle_id=None,
        reason=None,
        created_unix=now_unix,
        updated_unix=now_unix,
    )


def _event_from_row(row: sqlite3.Row) -> TaskEvent:
    mission_s = row["mission_s"]
    return TaskEvent(
        task_id=str(row["task_id"]),
        state=TaskState(row["state"]),
        vehicle_id=_opt_str(row["vehicle_id"]),
        reason=_opt_str(row["reason"]),
        at_unix=float(row["at_unix"]),
        mission_s=None if mission_s is None else float(mission_s),
    )


def lock_path_for(path: Path | str) -> Path:
    """The writer's lock file of the store at `path`: `<path>.lock`, in the same directory."""
    p = Path(path)
    return p.with_name(p.name + LOCK_SUFFIX)


def _holder_pid(fd: int) -> int | None:
    try:
        text = os.pread(fd, 32, 0).decode("ascii", errors="replace").strip()
    except OSError:
        return None
    return int(text) if text.isdigit() else None


def _take_lock(path: Path) -> io.FileIO:
    """The writer's lock on `path`, held by the returned file (closing it releases it, and so
    does its garbage collection: a store dropped unclosed does not keep the lock).

    `flock` belongs to the open file description, so a second `open` in this very process
    conflicts too, and the kernel drops it when the process dies; the descriptor is not
    inherited by child processes (Python's default), so none of them keeps it alive."""
    lock_path = lock_path_for(path)
    try:
        fd = os.open(lock_path, os.O_RDWR | os.O_CREAT, 0o644)
    except OSError as err:
        raise StoreError(
            f"{path}: cannot open task store: cannot open its lock file {lock_path}: {err.strerror or err}"
        ) from err
    try:
        fcntl.flock(fd, fcntl.LOCK_EX | fcntl.LOCK_NB)
    except BlockingIOError:
        holder = _holder_pid(fd)
        os.close(fd)
        raise StoreLockedError(path, lock_path, holder) from None
    except OSError as err:  # ENOLCK: a file system without locks (some network mounts)
        os.close(fd)
        raise StoreError(f"{path}: cannot lock {lock_path}: {err.strerror or err}") from err
    try:  # who holds it, for the next one's message; the lock does not depend on it
        os.ftruncate(fd, 0)
        os.pwrite(fd, f"{os.getpid()}\n".encode("ascii"), 0)
    except OSError:
        pass
    return io.FileIO(fd, "r+", closefd=True)


def _connect(path: Path, read_only: bool) -> sqlite3.Connection:
    # autocommit: transactions are explicit; any thread, serialised by the store's lock
    if not read_only:
        return sqlite3.connect(path, isolation_level=None, check_same_thread=False)
    if not path.is_file():
        raise StoreError(f"{path}: no task store there")
    uri = f"{path.absolute().as_uri()}?mode=ro"
    return sqlite3.connect(uri, uri=True, isolation_level=None, check_same_thread=False)


class TaskStore:
    """Tasks and their history in one SQLite file. Open with `TaskStore.open(path)`."""

    def __init__(
        self,
        conn: sqlite3.Connection,
        path: Path,
        clock: Callable[[], float],
        *,
        lock_file: io.FileIO | None = None,
        read_only: bool = False,
    ) -> None:
        self._conn: sqlite3.Connection | None = conn
        self.path = path
        self.read_only = read_only
        self.fleet_id: str | None = None  # the fleet the store belongs to (None: not recorded yet)
        self._clock = clock
        self._epoch: float | None = None
        self._lock = threading.RLock()
        self._lock_file = lock_file

    @classmethod
    def open(
        cls,
        path: Path | str,
        *,
        fleet_id: str | None = None,
        read_only: bool = False,
        clock: Callable[[], float] = time.time,
    ) -> TaskStore:
        """Open (creating if needed) the store at `path`; `clock` gives wall-clock Unix seconds.

        Takes the writer's lock first (`StoreLockedError` while another open store holds it),
        before the database is touched. With `fleet_id`: a new store (or one that has none yet)
        records it, a store of another fleet raises `StoreFleetMismatchError`. `read_only`: an
        existing store, no lock, nothing written (writes raise `StoreError`); `fleet_id` is then
        only checked against the recorded one."""
        p = Path(path)
        lock_file = None if read_only else _take_lock(p)
        try:
            try:
                conn = _connect(p, read_only)
            except sqlite3.Error as err:
                raise StoreError(f"{p}: cannot open task store: {err}") from err
            conn.row_factory = sqlite3.Row
            store = cls(conn, p, clock, lock_file=lock_file, read_only=read_only)
            try:
                store._setup(fleet_id)
            except sqlite3.Error as err:
                conn.close()
                raise StoreError(f"{p}: cannot open task store: {err}") from err
            except StoreError:
                conn.close()
                raise
        except BaseException:
            if lock_file is not None:
                lock_file.close()
            raise
        return store

    def _setup(self, fleet_id: str | None) -> None:
        conn = self._db
        conn.execute("PRAGMA busy_timeout = 5000")
        check = str(conn.execute("PRAGMA quick_check(1)").fetchone()[0])
        if check != "ok":
            raise StoreError(f"{self.path}: the task store is corrupt ({check}); restore it from a backup")
        if self.read_only:
            self._check_read_only(conn, fleet_id)
            return
        mode = str(conn.execute("PRAGMA journal_mode = WAL").fetchone()[0]).lower()
        if mode != "wal":
            raise StoreError(f"{self.path}: the task store needs WAL mode, SQLite gave {mode!r}")
        conn.execute("PRAGMA synchronous = FULL")
        conn.execute("PRAGMA foreign_keys = ON")
        with self._transaction() as db:
            for statement in _SCHEMA:
                db.execute(statement)
            row = db.execute("SELECT value FROM meta WHERE key = 'schema_version'").fetchone()
            if row is None:
                db.execute("INSERT INTO meta (key, value) VALUES ('schema_version', ?)", (SCHEMA_VERSION,))
            else:
                self._check_version(row["value"])
            row = db.execute("SELECT value FROM meta WHERE key = 'fleet_id'").fetchone()
            if row is None and fleet_id is not None:
                db.execute("INSERT INTO meta (key, value) VALUES ('fleet_id', ?)", (fleet_id,))
            self.fleet_id = self._check_fleet(row, fleet_id)

    def _check_read_only(self, conn: sqlite3.Connection, fleet_id: str | None) -> None:
        tables = {str(r[0]) for r in conn.execute("SELECT name FROM sqlite_master WHERE type = 'table'")}
        if not {"meta", "tasks", "task_events"} <= tables:
            raise StoreError(f"{self.path}: not a task store (no meta, tasks and task_events tables)")
        rows = {
            str(r["key"]): r["value"]
            for r in conn.execute("SELECT key, value FROM meta WHERE key IN ('schema_version', 'fleet_id')")
        }
        self._check_version(rows.get("schema_version"))
        self.fleet_id = self._check_fleet(
            {"value": rows["fleet_id"]} if "fleet_id" in rows else None, fleet_id
        )

    def _check_version(self, version: object) -> None:
        if version != SCHEMA_VERSION:
            raise StoreError(
                f"{self.path}: task store schema version {version!r}, "
                f"this uavsched knows version {SCHEMA_VERSION}"
            )

    def _check_fleet(self, row: Mapping[str, Any] | sqlite3.Row | None, fleet_id: str | None) -> str | None:
        """The store's fleet id (the given one when it was just recorded); refuses another fleet's."""
        if row is None:
            return None if self.read_only else fleet_id
        stored = str(row["value"])
        if fleet_id is not None and stored != fleet_id:
            raise StoreFleetMismatchError(self.path, stored, fleet_id)
        return stored

    # ---- lifecycle ----

    def close(self) -> None:
        """Close the connection (checkpointing the WAL), then release the writer's lock;
        closing twice is harmless."""
        if self._conn is not None:
            self._conn.close()
            self._conn = None
        if self._lock_file is not None:
            self._lock_file.close()  # releases the flock
            self._lock_file = None

    def __enter__(self) -> Self:
        return self

    def __exit__(
        self,
        exc_type: type[BaseException] | None,
        exc: BaseException | None,
        tb: TracebackType | None,
    ) -> None:
        self.close()

    @property
    def _db(self) -> sqlite3.Connection:
        if self._conn is None:
            raise StoreError(f"{self.path}: task store is closed")
        return self._conn

    @contextmanager
    def _transaction(self) -> Iterator[sqlite3.Connection]:
        """One write transaction: the write lock up front (IMMEDIATE), committed on exit."""
        with self._lock:
            db = self._db
            if self.read_only:
                raise StoreError(f"{self.path}: the task store was opened read-only")
            try:
                db.execute("BEGIN IMMEDIATE")
            except sqlite3.Error as err:
                raise StoreWriteError(f"{self.path}: cannot write the task store: {err}", str(err)) from err
            try:
                yield db
            except BaseException as err:
                self._rollback(db)
                if isinstance(err, sqlite3.IntegrityError):
                    raise StoreError(f"{self.path}: task store write failed: {err}") from err
                if isinstance(err, sqlite3.Error):
                    raise StoreWriteError(f"{self.path}: task store write failed: {err}", str(err)) from err
                raise
            try:
                db.execute("COMMIT")
            except sqlite3.Error as err:
                self._rollback(db)
                raise StoreWriteError(f"{self.path}: task store commit failed: {err}", str(err)) from err

    @staticmethod
    def _rollback(db: sqlite3.Connection) -> None:
        # SQLite may have rolled back already (e.g. on SQLITE_FULL); a failing ROLLBACK changes nothing.
        if db.in_transaction:
            with suppress(sqlite3.Error):
                db.execute("ROLLBACK")

    def _rows(self, sql: str, params: tuple[Any, ...] = ()) -> list[sqlite3.Row]:
        try:
            with self._lock:
                return self._db.execute(sql, params).fetchall()
        except sqlite3.Error as err:
            raise StoreError(f"{self.path}: cannot read the task store: {err}") from err

    # ---- mission clock ----

    def epoch_unix(self) -> float:
        """The mission epoch (Unix seconds): stored on first use (now), the same after a restart."""
        if self._epoch is not None:
            return self._epoch
        with self._transaction() as db:
            db.execute(
                "INSERT OR IGNORE INTO meta (key, value) VALUES ('epoch_unix', ?)", (float(self._clock()),)
            )
            row = db.execute("SELECT value FROM meta WHERE key = 'epoch_unix'").fetchone()
        self._epoch = float(row["value"])
        return self._epoch

    # ---- writes ----

    def submit(self, task: NewTask, *, mission_s: float | None = None) -> tuple[StoredTask, bool]:
        """Store a new task as accepted; (task, True) once committed.

        Idempotent: an id already stored returns (the stored task, False) and changes
        nothing, whatever the new fields say (compare with `as_new_task()` to tell).
        `mission_s` is the mission time recorded on the `accepted` event.
        """
        return self.submit_many([task], mission_s=mission_s)[0]

    def submit_many(
        self, tasks: Sequence[NewTask], *, mission_s: float | None = None
    ) -> list[tuple[StoredTask, bool]]:
        """`submit` for a burst: all in one transaction (one fsync), all or none.

        One (task, created) per input, in order; an id given twice is created once.
        Raises `StoreWriteError` when the burst cannot be written (nothing is stored then).
        """
        now = float(self._clock())
        out: list[tuple[StoredTask, bool]] = []
        with self._transaction() as db:
            for task in tasks:
                cursor = db.execute(
                    f"INSERT OR IGNORE INTO tasks ({_TASK_COLUMNS}) "
                    "VALUES (?, ?, ?, ?, ?, ?, ?, ?, ?, ?, ?, NULL, NULL, ?, ?)",
                    (
                        task.id,
                        task.lat_deg,
                        task.lon_deg,
                        task.alt_m,
                        task.east_m,
                        task.north_m,
                        task.release_s,
                        task.deadline_s,
                        task.service_s,
                        task.priority,
                        TaskState.ACCEPTED.value,
                        now,
                        now,
                    ),
                )
                if cursor.rowcount == 0:  # stored before (or twice in this burst), or refused
                    row = db.execute(f"SELECT {_TASK_COLUMNS} FROM tasks WHERE id = ?", (task.id,)).fetchone()
                    if row is None:  # OR IGNORE also skips a row the schema's checks refuse
                        raise StoreError(f"{self.path}: task store write failed: task {task.id!r} refused")
                    out.append((_task_from_row(row), False))
                    continue
                self._record(db, task.id, TaskState.ACCEPTED, None, None, now, mission_s)
                out.append((_accepted(task, now), True))
        return out

    def limit_size(self, max_bytes: int | None) -> None:
        """Cap the database file at about `max_bytes` (None: SQLite's own limit), a quota:
        writes that would grow it further raise `StoreWriteError`, as on a full disk.
        A cap below the current size holds the store at its current size."""
        with self._lock:
            db = self._db
            page_size = int(db.execute("PRAGMA page_size").fetchone()[0])
            pages = 0xFFFFFFFE if max_bytes is None else max(1, math.ceil(max_bytes / page_size))
            db.execute(f"PRAGMA max_page_count = {int(pages)}")

    def transition(
        self,
        task_id: str,
        to: TaskState,
        *,
        vehicle_id: str | None = None,
        reason: str | None = None,
        mission_s: float,
    ) -> StoredTask:
        """Move a task to `to`, recording the change; the updated task once committed.

        `assigned` needs a `vehicle_id`; a release back to `accepted` clears it; other
        states keep the task's vehicle. A `vehicle_id` other than the one holding the
        task is refused (a stale report must not move a reassigned task). The task's `reason` becomes
        the one given here (None clears it). Raises `UnknownTaskError` or
        `InvalidTransitionError`.
        """
        to = TaskState(to)
        now = float(self._clock())
        with self._transaction() as db:
            current = self._get(db, task_id)
            if to not in ALLOWED_TRANSITIONS[current.state]:
                raise InvalidTransitionError(task_id, current.state, to)
            if to is TaskState.ASSIGNED and vehicle_id is None:
                raise InvalidTransitionError(task_id, current.state, to, "assigning needs a vehicle_id")
            if current.vehicle_id is not None and vehicle_id not in (None, current.vehicle_id):
                # A late report from a vehicle that no longer holds the task must not move it.
                raise InvalidTransitionError(
                    task_id, current.state, to, f"it is held by {current.vehicle_id!r}, not {vehicle_id!r}"
                )
            if to is TaskState.ACCEPTED:
                vehicle: str | None = None
            else:
                vehicle = vehicle_id if vehicle_id is not None else current.vehicle_id
            db.execute(
                "UPDATE tasks SET state = ?, vehicle_id = ?, reason = ?, updated_unix = ? WHERE id = ?",
                (to.value, vehicle, reason, now, task_id),
            )
            self._record(db, task_id, to, vehicle, reason, now, mission_s)
            stored = self._get(db, task_id)
        return stored

    @staticmethod
    def _record(
        db: sqlite3.Connection,
        task_id: str,
        state: TaskState,
        vehicle_id: str | None,
        reason: str | None,
        at_unix: float,
        mission_s: float | None,
    ) -> None:
        db.execute(
            "INSERT INTO task_events (task_id, state, vehicle_id, reason, at_unix, mission_s) "
            "VALUES (?, ?, ?, ?, ?, ?)",
            (task_id, state.value, vehicle_id, reason, at_unix, mission_s),
        )

    @staticmethod
    def _get(db: sqlite3.Connection, task_id: str) -> StoredTask:
        row = db.execute(f"SELECT {_TASK_COLUMNS} FROM tasks WHERE id = ?", (task_id,)).fetchone()
        if row is None:
            raise UnknownTaskError(task_id)
        return _task_from_row(row)

    # ---- reads ----

    def get(self, task_id: str) -> StoredTask | None:
        rows = self._rows(f"SELECT {_TASK_COLUMNS} FROM tasks WHERE id = ?", (task_id,))
        return _task_from_row(rows[0]) if rows else None

    def open_tasks(self, *, due_by_s: float | None = None) -> list[StoredTask]:
        """The tasks not yet in a terminal state, by release time then id; with `due_by_s`,
        only those whose deadline is at or before it."""
        where = f"state NOT IN ({_TERMINAL_SQL})"
        if due_by_s is None:
            rows = self._rows(f"SELECT {_TASK_COLUMNS} FROM tasks WHERE {where} {_ORDER}")
        else:
            rows = self._rows(
                f"SELECT {_TASK_COLUMNS} FROM tasks WHERE {where} AND deadline_s <= ? {_ORDER}", (due_by_s,)
            )
        return [_task_from_row(r) for r in rows]

    def open_count(self) -> int:
        """How many tasks are not yet in a terminal state."""
        return int(self._rows(f"SELECT COUNT(*) FROM tasks WHERE state NOT IN ({_TERMINAL_SQL})")[0][0])

    def tasks(self, state: TaskState | None = None) -> list[StoredTask]:
        """All tasks, or those in `state`, by release time then id."""
        if state is None:
            rows = self._rows(f"SELECT {_TASK_COLUMNS} FROM tasks {_ORDER}")
        else:
            rows = self._rows(
                f"SELECT {_TASK_COLUMNS} FROM tasks WHERE state = ? {_ORDER}", (TaskState(state).value,)
            )
        return [_task_from_row(r) for r in rows]

    def history(self, task_id: str) -> list[TaskEvent]:
        """The task's changes of state, oldest first (empty for an unknown id)."""
        rows = self._rows(
            "SELECT task_id, state, vehicle_id, reason, at_unix, mission_s FROM task_events "
            "WHERE task_id = ? ORDER BY seq",
            (task_id,),
        )
        return [_event_from_row(r) for r in rows]

    def counts(self) -> dict[TaskState, int]:
        """How many tasks are in each state (every state present, zeros included)."""
        counts: dict[TaskState, int] = dict.fromkeys(TaskState, 0)
        for row in self._rows("SELECT state, COUNT(*) AS n FROM tasks GROUP BY state"):
            counts[TaskState(row["state"])] = int(row["n"])
        return counts
