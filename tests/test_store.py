"""The durable task store: states and transitions, history, ordering, the mission epoch, crash safety."""

from __future__ import annotations

import os
import signal
import sqlite3
import subprocess
import sys
import textwrap
from collections.abc import Iterator
from pathlib import Path

import pytest

from scheduler.store import (
    ALLOWED_TRANSITIONS,
    SCHEMA_VERSION,
    TERMINAL_STATES,
    InvalidTransitionError,
    NewTask,
    StoredTask,
    StoreError,
    StoreFleetMismatchError,
    StoreLockedError,
    StoreWriteError,
    TaskState,
    TaskStore,
    UnknownTaskError,
)

S = TaskState


class FakeClock:
    """Unix seconds that advance by 1.5 s at every reading."""

    def __init__(self, start: float = 1_700_000_000.0) -> None:
        self.now = start

    def __call__(self) -> float:
        self.now += 1.5
        return self.now


def new_task(task_id: str = "t1", release_s: float = 0.0, **changes: float) -> NewTask:
    fields: dict[str, float] = {
        "lat_deg": 47.398,
        "lon_deg": 8.546,
        "alt_m": 30.0,
        "east_m": 120.5,
        "north_m": 340.25,
        "deadline_s": release_s + 600.0,
        "service_s": 20.0,
        "priority": 2,
    }
    fields.update(changes)
    return NewTask(
        id=task_id,
        lat_deg=fields["lat_deg"],
        lon_deg=fields["lon_deg"],
        alt_m=fields["alt_m"],
        east_m=fields["east_m"],
        north_m=fields["north_m"],
        release_s=release_s,
        deadline_s=fields["deadline_s"],
        service_s=fields["service_s"],
        priority=int(fields["priority"]),
    )


@pytest.fixture
def clock() -> FakeClock:
    return FakeClock()


@pytest.fixture
def store(tmp_path: Path, clock: FakeClock) -> Iterator[TaskStore]:
    with TaskStore.open(tmp_path / "tasks.db", clock=clock) as s:
        yield s


# A way to reach each state from accepted, with a vehicle where one is needed.
PATHS: dict[TaskState, list[TaskState]] = {
    S.ACCEPTED: [],
    S.ASSIGNED: [S.ASSIGNED],
    S.IN_PROGRESS: [S.ASSIGNED, S.IN_PROGRESS],
    S.COMPLETED: [S.ASSIGNED, S.IN_PROGRESS, S.COMPLETED],
    S.FAILED: [S.ASSIGNED, S.FAILED],
    S.EXPIRED: [S.EXPIRED],
    S.CANCELLED: [S.CANCELLED],
}


def drive(store: TaskStore, task_id: str, state: TaskState) -> StoredTask:
    task = store.get(task_id)
    assert task is not None
    for i, step in enumerate(PATHS[state]):
        task = store.transition(task_id, step, vehicle_id="v1" if step is S.ASSIGNED else None, mission_s=i)
    return task


# ---- submit ----


def test_submit_stores_an_accepted_task(store: TaskStore) -> None:
    task, created = store.submit(new_task("t1", release_s=5.0), mission_s=5.0)
    assert created
    assert task.id == "t1"
    assert task.state is S.ACCEPTED
    assert (task.vehicle_id, task.reason) == (None, None)
    assert (task.east_m, task.north_m, task.release_s, task.deadline_s) == (120.5, 340.25, 5.0, 605.0)
    assert (task.service_s, task.priority) == (20.0, 2)
    assert task.created_unix == task.updated_unix
    assert store.get("t1") == task
    assert task.as_new_task() == new_task("t1", release_s=5.0)
    assert store.get("nope") is None
    [event] = store.history("t1")
    assert (event.task_id, event.state, event.vehicle_id, event.mission_s) == ("t1", S.ACCEPTED, None, 5.0)
    assert event.at_unix == task.created_unix


def test_submit_is_idempotent(store: TaskStore) -> None:
    first, created = store.submit(new_task("t1"))
    assert created
    again, created = store.submit(new_task("t1", release_s=99.0, priority=5))
    assert not created
    assert again == first  # the stored task, unchanged by the new fields
    assert again.as_new_task() != new_task("t1", release_s=99.0, priority=5)  # how a caller tells a clash
    assert len(store.history("t1")) == 1
    assert len(store.tasks()) == 1
    # Even after it moved on, a resubmission neither resets nor duplicates it.
    store.transition("t1", S.ASSIGNED, vehicle_id="v1", mission_s=1.0)
    again, created = store.submit(new_task("t1"))
    assert not created
    assert again.state is S.ASSIGNED
    assert len(store.history("t1")) == 2


def test_a_refused_row_is_a_store_error_and_nothing_is_half_stored(store: TaskStore) -> None:
    with pytest.raises(StoreError, match="write failed"):
        store.submit(new_task(""))  # the schema refuses an empty id
    assert store.tasks() == []
    assert store.history("") == []
    assert store.submit(new_task("t1"))[1]  # the store still works


def test_submit_without_mission_time_records_none(store: TaskStore) -> None:
    store.submit(new_task("t1"))
    assert store.history("t1")[0].mission_s is None


# ---- transitions ----


def test_a_full_life(store: TaskStore) -> None:
    store.submit(new_task("t1"), mission_s=0.0)
    assigned = store.transition("t1", S.ASSIGNED, vehicle_id="v1", mission_s=1.0)
    assert (assigned.state, assigned.vehicle_id) == (S.ASSIGNED, "v1")
    started = store.transition("t1", S.IN_PROGRESS, mission_s=2.0)
    assert (started.state, started.vehicle_id) == (S.IN_PROGRESS, "v1")  # keeps its vehicle
    done = store.transition("t1", S.COMPLETED, vehicle_id="v1", reason="served", mission_s=3.0)
    assert (done.state, done.vehicle_id, done.reason) == (S.COMPLETED, "v1", "served")
    assert done.is_terminal
    assert done.updated_unix > done.created_unix
    assert store.get("t1") == done


def test_release_back_clears_the_vehicle(store: TaskStore) -> None:
    store.submit(new_task("t1"))
    store.transition("t1", S.ASSIGNED, vehicle_id="v1", mission_s=1.0)
    store.transition("t1", S.IN_PROGRESS, vehicle_id="v1", mission_s=2.0)
    released = store.transition("t1", S.ACCEPTED, reason="link lost", mission_s=3.0)
    assert (released.state, released.vehicle_id, released.reason) == (S.ACCEPTED, None, "link lost")
    again = store.transition("t1", S.ASSIGNED, vehicle_id="v2", mission_s=4.0)
    assert (again.vehicle_id, again.reason) == ("v2", None)  # the reason is the latest change's


ALL_PAIRS = [(a, b) for a in TaskState for b in TaskState]


@pytest.mark.parametrize(("start", "to"), ALL_PAIRS, ids=[f"{a}->{b}" for a, b in ALL_PAIRS])
def test_every_transition_allowed_or_refused(store: TaskStore, start: TaskState, to: TaskState) -> None:
    store.submit(new_task("t1"))
    before = drive(store, "t1", start)
    assert before.state is start
    n_events = len(store.history("t1"))
    vehicle = "v1" if to is S.ASSIGNED else None
    if to in ALLOWED_TRANSITIONS[start]:
        after = store.transition("t1", to, vehicle_id=vehicle, mission_s=50.0)
        assert after.state is to
        assert len(store.history("t1")) == n_events + 1
    else:
        with pytest.raises(InvalidTransitionError) as info:
            store.transition("t1", to, vehicle_id=vehicle, mission_s=50.0)
        err = info.value
        assert (err.task_id, err.from_state, err.to_state) == ("t1", start, to)
        assert f"task 't1': cannot go from {start} to {to}" in str(err)
        assert store.get("t1") == before  # nothing changed
        assert len(store.history("t1")) == n_events


def test_transition_table_matches_the_spec() -> None:
    assert {s for s in TaskState if s.is_terminal} == TERMINAL_STATES
    assert {S.COMPLETED, S.FAILED, S.EXPIRED, S.CANCELLED} == TERMINAL_STATES
    assert ALLOWED_TRANSITIONS[S.ACCEPTED] == {S.ASSIGNED, S.EXPIRED, S.CANCELLED}
    assert ALLOWED_TRANSITIONS[S.ASSIGNED] == {S.IN_PROGRESS, S.ACCEPTED, S.FAILED, S.EXPIRED, S.CANCELLED}
    assert ALLOWED_TRANSITIONS[S.IN_PROGRESS] == {S.COMPLETED, S.FAILED, S.ACCEPTED, S.EXPIRED, S.CANCELLED}
    assert all(not ALLOWED_TRANSITIONS[s] for s in TERMINAL_STATES)


def test_assigning_needs_a_vehicle(store: TaskStore) -> None:
    store.submit(new_task("t1"))
    with pytest.raises(InvalidTransitionError, match="assigning needs a vehicle_id"):
        store.transition("t1", S.ASSIGNED, mission_s=1.0)
    assert store.get("t1").state is S.ACCEPTED  # type: ignore[union-attr]


def test_a_stale_vehicle_cannot_move_a_reassigned_task(store: TaskStore) -> None:
    store.submit(new_task("t1"))
    store.transition("t1", S.ASSIGNED, vehicle_id="v2", mission_s=1.0)
    with pytest.raises(InvalidTransitionError, match="held by 'v2', not 'v1'"):
        store.transition("t1", S.FAILED, vehicle_id="v1", mission_s=2.0)
    with pytest.raises(InvalidTransitionError, match="held by 'v2', not 'v1'"):
        store.transition("t1", S.IN_PROGRESS, vehicle_id="v1", mission_s=2.0)
    assert store.transition("t1", S.IN_PROGRESS, vehicle_id="v2", mission_s=2.0).state is S.IN_PROGRESS


def test_unknown_task(store: TaskStore) -> None:
    with pytest.raises(UnknownTaskError, match="no task 'ghost'") as info:
        store.transition("ghost", S.CANCELLED, mission_s=0.0)
    assert isinstance(info.value, LookupError)
    assert store.history("ghost") == []


def test_state_accepts_plain_strings(store: TaskStore) -> None:
    store.submit(new_task("t1"))
    task = store.transition("t1", "cancelled", mission_s=1.0)  # type: ignore[arg-type]
    assert task.state is S.CANCELLED


# ---- history, listings, counts ----


def test_history_rows_in_order_with_timestamps(store: TaskStore, clock: FakeClock) -> None:
    store.submit(new_task("t1"), mission_s=0.0)
    store.submit(new_task("other"), mission_s=0.5)  # interleaved: not in t1's history
    store.transition("t1", S.ASSIGNED, vehicle_id="v1", mission_s=10.0)
    store.transition("t1", S.ACCEPTED, reason="link lost", mission_s=20.0)
    store.transition("t1", S.ASSIGNED, vehicle_id="v2", mission_s=30.0)
    store.transition("t1", S.IN_PROGRESS, mission_s=40.0)
    store.transition("t1", S.FAILED, reason="battery critical", mission_s=50.0)
    history = store.history("t1")
    assert [(e.state, e.vehicle_id, e.reason, e.mission_s) for e in history] == [
        (S.ACCEPTED, None, None, 0.0),
        (S.ASSIGNED, "v1", None, 10.0),
        (S.ACCEPTED, None, "link lost", 20.0),
        (S.ASSIGNED, "v2", None, 30.0),
        (S.IN_PROGRESS, "v2", None, 40.0),
        (S.FAILED, "v2", "battery critical", 50.0),
    ]
    times = [e.at_unix for e in history]
    assert times == sorted(times)
    assert len(set(times)) == len(times)  # the fake clock moves at every change
    assert all(e.task_id == "t1" for e in history)
    final = store.get("t1")
    assert final is not None
    assert final.updated_unix == history[-1].at_unix
    assert final.created_unix == history[0].at_unix


def test_history_timestamps_with_the_real_clock(tmp_path: Path) -> None:
    with TaskStore.open(tmp_path / "real.db") as store:
        store.submit(new_task("t1"))
        for step in (S.ASSIGNED, S.IN_PROGRESS, S.COMPLETED):
            store.transition("t1", step, vehicle_id="v1", mission_s=1.0)
        times = [e.at_unix for e in store.history("t1")]
    assert times == sorted(times)
    assert times[0] > 1_600_000_000


def test_open_tasks_by_release_then_id(store: TaskStore) -> None:
    for task_id, release in [("c", 10.0), ("b", 5.0), ("a", 10.0), ("z", 0.0), ("done", 1.0), ("gone", 2.0)]:
        store.submit(new_task(task_id, release_s=release))
    drive(store, "done", S.COMPLETED)
    drive(store, "gone", S.EXPIRED)
    drive(store, "a", S.IN_PROGRESS)
    drive(store, "b", S.ASSIGNED)
    assert [t.id for t in store.open_tasks()] == ["z", "b", "a", "c"]
    assert [t.id for t in store.tasks()] == ["z", "done", "gone", "b", "a", "c"]
    assert [t.id for t in store.tasks(S.ACCEPTED)] == ["z", "c"]
    assert [t.id for t in store.tasks(S.COMPLETED)] == ["done"]
    assert store.tasks(S.FAILED) == []


def test_counts_cover_every_state(store: TaskStore) -> None:
    assert store.counts() == dict.fromkeys(TaskState, 0)
    for i in range(6):
        store.submit(new_task(f"t{i}"))
    drive(store, "t0", S.COMPLETED)
    drive(store, "t1", S.COMPLETED)
    drive(store, "t2", S.FAILED)
    drive(store, "t3", S.ASSIGNED)
    counts = store.counts()
    assert counts == {
        S.ACCEPTED: 2,
        S.ASSIGNED: 1,
        S.IN_PROGRESS: 0,
        S.COMPLETED: 2,
        S.FAILED: 1,
        S.EXPIRED: 0,
        S.CANCELLED: 0,
    }
    assert sum(counts.values()) == 6


# ---- the file: epoch, schema, WAL, lifecycle ----


def test_epoch_persists_across_reopen(tmp_path: Path) -> None:
    path = tmp_path / "tasks.db"
    with TaskStore.open(path, clock=FakeClock(1000.0)) as store:
        epoch = store.epoch_unix()
        assert epoch == 1001.5  # created on first use, from the clock
        assert store.epoch_unix() == epoch
    with TaskStore.open(path, clock=FakeClock(5000.0)) as store:
        assert store.epoch_unix() == epoch  # a restarted daemon keeps its mission clock


def test_wal_mode_and_full_sync(store: TaskStore) -> None:
    raw = sqlite3.connect(store.path)
    try:
        assert raw.execute("PRAGMA journal_mode").fetchone()[0] == "wal"  # persistent in the file
        version = raw.execute("SELECT value FROM meta WHERE key = 'schema_version'").fetchone()[0]
        assert version == SCHEMA_VERSION
    finally:
        raw.close()
    assert store._db.execute("PRAGMA synchronous").fetchone()[0] == 2  # FULL, on the store's connection


def test_an_unknown_schema_version_is_refused(tmp_path: Path) -> None:
    path = tmp_path / "tasks.db"
    TaskStore.open(path).close()
    raw = sqlite3.connect(path)
    with raw:
        raw.execute("UPDATE meta SET value = ? WHERE key = 'schema_version'", (SCHEMA_VERSION + 1,))
    raw.close()
    with pytest.raises(StoreError, match=f"schema version {SCHEMA_VERSION + 1}"):
        TaskStore.open(path)


def test_unopenable_path_is_named(tmp_path: Path) -> None:
    path = tmp_path / "no" / "such" / "dir" / "tasks.db"
    with pytest.raises(StoreError, match=r"tasks\.db: cannot open task store"):
        TaskStore.open(path)


def test_submit_many_is_one_transaction_in_order(store: TaskStore) -> None:
    store.submit(new_task("old"))
    results = store.submit_many([new_task("a"), new_task("old"), new_task("b"), new_task("a")], mission_s=4.0)
    assert [(t.id, created) for t, created in results] == [
        ("a", True),
        ("old", False),
        ("b", True),
        ("a", False),
    ]
    assert [t.id for t in store.tasks()] == ["a", "b", "old"]
    assert [e.mission_s for e in store.history("b")] == [4.0]


def test_a_full_store_refuses_writes_keeps_reading_and_recovers(store: TaskStore) -> None:
    store.submit(new_task("held"))
    store.limit_size(0)  # no room to grow: SQLITE_FULL, as on a full disk
    refusal = None
    for k in range(500):  # the last page's spare room goes first
        try:
            store.submit_many([new_task(f"t{k}.{j}") for j in range(10)])
        except StoreWriteError as err:
            refusal = err
            break
    assert refusal is not None, "5000 tasks stored under a size cap"
    assert "full" in refusal.reason
    before = len(store.tasks())
    assert store.get("held") is not None  # still readable
    assert len(store.tasks()) == before  # the refused burst left nothing behind
    store.limit_size(None)
    assert store.submit(new_task("after"))[1]
    assert store.transition("held", S.ASSIGNED, vehicle_id="v1", mission_s=1.0).state is S.ASSIGNED


@pytest.mark.parametrize("content", [b"not a database at all" * 100, b"SQLite format 3\x00" + b"\xff" * 4000])
def test_a_corrupt_file_is_refused_at_open_naming_it(tmp_path: Path, content: bytes) -> None:
    path = tmp_path / "tasks.db"
    path.write_bytes(content)
    with pytest.raises(StoreError, match=r"tasks\.db: "):
        TaskStore.open(path)


def test_close_and_context_manager(tmp_path: Path) -> None:
    with TaskStore.open(tmp_path / "tasks.db") as store:
        store.submit(new_task("t1"))
    with pytest.raises(StoreError, match="closed"):
        store.get("t1")
    store.close()  # twice is harmless


# ---- crash safety and concurrency ----

_CHILD = textwrap.dedent(
    """
    import os, signal, sys
    from scheduler.store import NewTask, TaskState, TaskStore

    path, mode = sys.argv[1], sys.argv[2]
    store = TaskStore.open(path)
    store.epoch_unix()
    i = 0
    while True:
        tid = f"k{i:05d}"
        store.submit(NewTask(tid, 47.4, 8.5, 30.0, float(i), 2.0 * i, float(i), i + 600.0, 10.0, 1))
        if i % 3 == 0:
            store.transition(tid, TaskState.ASSIGNED, vehicle_id=f"v{i % 4}", mission_s=float(i))
        sys.stdout.write(f"ok {tid}\\n")
        sys.stdout.flush()
        i += 1
        if mode == "self" and i == 40:
            os.kill(os.getpid(), signal.SIGKILL)
    """
)


def _child(path: Path, mode: str) -> subprocess.Popen[str]:
    return subprocess.Popen(
        [sys.executable, "-c", _CHILD, str(path), mode],
        stdout=subprocess.PIPE,
        stderr=subprocess.PIPE,
        text=True,
        cwd=Path(__file__).resolve().parents[1],
    )


@pytest.mark.skipif(not hasattr(signal, "SIGKILL"), reason="needs POSIX signals")
@pytest.mark.parametrize("mode", ["self", "mid_stream"])
def test_kill_9_loses_nothing_acknowledged(tmp_path: Path, mode: str) -> None:
    path = tmp_path / "tasks.db"
    child = _child(path, mode)
    assert child.stdout is not None
    acked: list[str] = []
    try:
        for line in child.stdout:
            acked.append(line.split()[1])
            if mode == "mid_stream" and len(acked) == 60:
                child.send_signal(signal.SIGKILL)  # at whatever point the child has reached
                # What it acknowledged before it died, still in the pipe, counts too.
                acked += [line.split()[1] for line in child.stdout.read().splitlines()]
                break
        child.wait(timeout=30)
    finally:
        if child.poll() is None:
            child.kill()
            child.wait()
    assert child.returncode == -signal.SIGKILL, child.stderr.read() if child.stderr else ""
    assert len(acked) == 40 if mode == "self" else len(acked) >= 60
    # Nothing was checkpointed on the way down: recovery goes through the WAL file.
    assert os.path.getsize(f"{path}-wal") > 0
    with TaskStore.open(path) as store:
        stored = {t.id: t for t in store.tasks()}
        for tid in acked:
            i = int(tid[1:])
            task = stored[tid]
            expected = S.ASSIGNED if i % 3 == 0 else S.ACCEPTED
            assert task.state is expected
            assert task.east_m == float(i)
            assert [e.state for e in store.history(tid)] == [S.ACCEPTED, S.ASSIGNED][: 1 + (i % 3 == 0)]
        # At most one task beyond the acknowledged ones (committed, killed before its "ok").
        assert len(stored) - len(acked) in (0, 1)
        assert store.epoch_unix() > 0


def test_a_second_connection_reads_committed_tasks(tmp_path: Path) -> None:
    path = tmp_path / "tasks.db"
    with TaskStore.open(path) as writer:
        writer.submit(new_task("t1"))
        writer.transition("t1", S.ASSIGNED, vehicle_id="v1", mission_s=1.0)
        # Another store on the same file, read-only (as `uavsched status` does beside the daemon).
        with TaskStore.open(path, read_only=True) as reader:
            task = reader.get("t1")
            assert task is not None
            assert (task.state, task.vehicle_id) == (S.ASSIGNED, "v1")
            writer.submit(new_task("t2"))
            assert [t.id for t in reader.open_tasks()] == ["t1", "t2"]
        # A plain read-only connection holding a read transaction does not block the writer (WAL).
        raw = sqlite3.connect(f"file:{path}?mode=ro", uri=True, isolation_level=None)
        try:
            raw.execute("BEGIN")
            assert raw.execute("SELECT COUNT(*) FROM tasks").fetchone()[0] == 2
            writer.submit(new_task("t3"))  # commits while the reader's snapshot is open
            writer.transition("t3", S.CANCELLED, reason="operator", mission_s=2.0)
            assert raw.execute("SELECT COUNT(*) FROM tasks").fetchone()[0] == 2  # its snapshot
            raw.execute("COMMIT")
            row = raw.execute("SELECT state, reason FROM tasks WHERE id = 't3'").fetchone()
            assert row == ("cancelled", "operator")
        finally:
            raw.close()
        assert writer.counts()[S.CANCELLED] == 1


# ---- one writer per store, one fleet per store ----

_HOLDER = textwrap.dedent(
    """
    import sys, time
    from scheduler.store import TaskStore

    store = TaskStore.open(sys.argv[1], fleet_id="a")
    print("holding", flush=True)
    time.sleep(60)
    """
)


def test_a_second_writer_in_this_process_is_refused_until_the_first_closes(tmp_path: Path) -> None:
    path = tmp_path / "tasks.db"
    first = TaskStore.open(path, fleet_id="a")
    first.submit(new_task("t1"))
    with pytest.raises(StoreLockedError) as refused:
        TaskStore.open(path, fleet_id="a")  # flock is per open file description: this conflicts
    assert refused.value.holder_pid == os.getpid()
    assert refused.value.lock_path == tmp_path / "tasks.db.lock"
    assert str(path) in str(refused.value)
    assert f"process {os.getpid()}" in str(refused.value)
    assert isinstance(refused.value, StoreError)
    first.close()  # releases the lock
    with TaskStore.open(path, fleet_id="a") as second:
        assert [t.id for t in second.tasks()] == ["t1"]
    assert (tmp_path / "tasks.db.lock").exists()  # left in place: harmless, and race-free


@pytest.mark.skipif(not hasattr(signal, "SIGKILL"), reason="needs POSIX signals")
def test_the_lock_is_held_by_another_process_and_released_when_it_dies(tmp_path: Path) -> None:
    path = tmp_path / "tasks.db"
    holder = subprocess.Popen(
        [sys.executable, "-c", _HOLDER, str(path)],
        stdout=subprocess.PIPE,
        text=True,
        cwd=Path(__file__).resolve().parents[1],
    )
    try:
        assert holder.stdout is not None
        assert holder.stdout.readline().strip() == "holding"
        with pytest.raises(StoreLockedError) as refused:
            TaskStore.open(path, fleet_id="a")
        assert refused.value.holder_pid == holder.pid
        holder.send_signal(signal.SIGKILL)  # no close(): the kernel drops the lock
        holder.wait(timeout=10)
    finally:
        if holder.poll() is None:
            holder.kill()
            holder.wait()
    with TaskStore.open(path, fleet_id="a") as store:
        assert store.fleet_id == "a"


def test_the_store_remembers_its_fleet_and_refuses_another(tmp_path: Path) -> None:
    path = tmp_path / "tasks.db"
    with TaskStore.open(path, fleet_id="north") as store:
        assert store.fleet_id == "north"
        store.submit(new_task("t1"))
    with pytest.raises(StoreFleetMismatchError) as refused:
        TaskStore.open(path, fleet_id="south")
    assert (refused.value.stored_fleet_id, refused.value.fleet_id) == ("north", "south")
    assert "'north'" in str(refused.value)
    assert "'south'" in str(refused.value)
    assert isinstance(refused.value, StoreError)
    # The refused open let go of the lock, and the fleet's own daemon opens it as before.
    with TaskStore.open(path, fleet_id="north") as store:
        assert [t.id for t in store.tasks()] == ["t1"]
    with TaskStore.open(path) as store:  # a tool that names no fleet reads which one it is
        assert store.fleet_id == "north"


def test_a_store_from_before_fleet_ids_takes_the_first_one_given(tmp_path: Path) -> None:
    path = tmp_path / "tasks.db"
    with TaskStore.open(path) as store:
        store.submit(new_task("t1"))
        assert store.fleet_id is None
    with TaskStore.open(path, fleet_id="north") as store:
        assert store.fleet_id == "north"
    with pytest.raises(StoreFleetMismatchError):
        TaskStore.open(path, fleet_id="south")


def test_a_read_only_store_takes_no_lock_writes_nothing_and_checks_the_fleet(tmp_path: Path) -> None:
    path = tmp_path / "tasks.db"
    with TaskStore.open(path, fleet_id="north") as writer:
        writer.submit(new_task("t1"))
        with TaskStore.open(path, read_only=True, fleet_id="north") as reader:
            assert reader.fleet_id == "north"
            assert [t.id for t in reader.tasks()] == ["t1"]
            with pytest.raises(StoreError, match="read-only"):
                reader.submit(new_task("t2"))
            writer.submit(new_task("t3"))  # the writer is not blocked by the reader
            assert [t.id for t in reader.tasks()] == ["t1", "t3"]
        with pytest.raises(StoreFleetMismatchError):
            TaskStore.open(path, read_only=True, fleet_id="south")
    with TaskStore.open(path, read_only=True) as reader:  # the writer gone: the file alone
        assert [t.id for t in reader.tasks()] == ["t1", "t3"]
    missing = tmp_path / "none.db"
    with pytest.raises(StoreError, match="no task store"):
        TaskStore.open(missing, read_only=True)
    assert not missing.exists()


def test_a_read_only_open_of_a_file_that_is_no_store_is_refused(tmp_path: Path) -> None:
    path = tmp_path / "other.db"
    raw = sqlite3.connect(path)
    with raw:
        raw.execute("CREATE TABLE t (x)")
    raw.close()
    with pytest.raises(StoreError, match="not a task store"):
        TaskStore.open(path, read_only=True)
