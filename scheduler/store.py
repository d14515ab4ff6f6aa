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

import math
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


class TaskStore:
    """Tasks and their history in one SQLite file. Open with `TaskStore.open(path)`."""

    def __init__(self, conn: sqlite3.Connection, path: Path, clock: Callable[[], float]) -> None:
        self._conn: sqlite3.Connection | None = conn
        self.path = path
        self._clock = clock
        self._epoch: float | None = None
        self._lock = threading.RLock()

    @classmethod
    def open(cls, path: Path | str, *, clock: Callable[[], float] = time.time) -> TaskStore:
        """Open (creating if needed) the store at `path`; `clock` gives wall-clock Unix seconds."""
        p = Path(path)
        try:
            # autocommit: transactions are explicit; any thread, serialised by the store's lock
            conn = sqlite3.connect(p, isolation_level=None, check_same_thread=False)
        except sqlite3.Error as err:
            raise StoreError(f"{p}: cannot open task store: {err}") from err
        conn.row_factory = sqlite3.Row
        store = cls(conn, p, clock)
        try:
            store._setup()
        except sqlite3.Error as err:
            conn.close()
            raise StoreError(f"{p}: cannot open task store: {err}") from err
        except StoreError:
            conn.close()
            raise
        return store

    def _setup(self) -> None:
        conn = self._db
        conn.execute("PRAGMA busy_timeout = 5000")
        check = str(conn.execute("PRAGMA quick_check(1)").fetchone()[0])
        if check != "ok":
            raise StoreError(f"{self.path}: the task store is corrupt ({check}); restore it from a backup")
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
            elif row["value"] != SCHEMA_VERSION:
                raise StoreError(
                    f"{self.path}: task store schema version {row['value']!r}, "
                    f"this uavsched knows version {SCHEMA_VERSION}"
                )

    # ---- lifecycle ----

    def close(self) -> None:
        """Close the connection (checkpointing the WAL); closing twice is harmless."""
        if self._conn is not None:
            self._conn.close()
            self._conn = None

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
