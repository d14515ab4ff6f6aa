"""The demo's mock vehicles: a `MockFleet` on an asyncio loop of its own, in one thread.

Why a thread and not the demo's own loop: the vehicles stand for separate machines, so their
physics and their telemetry must keep time whatever the ground side does. On the demo's loop
they would stall whenever the daemon commits to SQLite (`synchronous=FULL`, an fsync per task
change) or the live view renders, and at 100× a 20 ms stall is two mission seconds of frozen
world. In a thread they only share the GIL, which the daemon's I/O waits release. Why not a
child process: the demo reads the vehicles' ground truth (energy drawn from the batteries,
crashes, the flight records) for its metrics, as `tests/test_daemon.py` does, and a thread keeps
that a plain attribute read; the MAVLink traffic between vehicles and daemon is real UDP either way.
"""

from __future__ import annotations

import asyncio
import contextlib
import logging
import threading
from collections.abc import Callable
from typing import Final

from mavlink_bridge.transport import Address
from mock_vehicle.px4.fleet import MockFleet
from mock_vehicle.px4.flight_record import FlightRecord
from mock_vehicle.scenarios.model import Scenario

log = logging.getLogger(__name__)

ReportSink = Callable[[str, str], None]
"""`sink(vehicle_name, text)`: one line a vehicle reports ("charging on depot", "landed")."""

_JOIN_TIMEOUT_S: Final = 5.0


class FleetThread:
    """`count` = the scenario's vehicles, placed as it says, flying on a loop in a thread.

    `await start()` returns once every vehicle's socket is open; `await stop()` stops them and
    joins the thread (idempotent). `on_report` is called on the *caller's* loop for each line a
    vehicle reports.
    """

    def __init__(
        self,
        scenario: Scenario,
        gcs: Address,
        *,
        speedup: float,
        seed: int,
        on_report: ReportSink | None = None,
    ) -> None:
        self._on_report = on_report
        self._caller_loop: asyncio.AbstractEventLoop | None = None
        self._loop: asyncio.AbstractEventLoop | None = None
        self._thread: threading.Thread | None = None
        self.fleet = MockFleet(scenario, gcs, speedup=speedup, seed=seed, on_event=self._report)

    # ---- ground truth, read from the caller's thread (attribute reads of floats and bools) ----

    def energy_wh(self) -> float:
        """Energy drawn from every battery so far (Wh), losses included."""
        return float(sum(v.energy_wh for v in self.fleet.vehicles))

    def crashed(self) -> list[str]:
        """Names of the vehicles that crashed."""
        return [v.setup.name for v in self.fleet.vehicles if v.crashed]

    def stranded(self) -> list[str]:
        """Names of the vehicles stranded: down away from every station, below their arming floor
        (`mock_vehicle.px4.flight_record`)."""
        return [v.setup.name for v in self.fleet.vehicles if v.record.stranded]

    def records(self) -> dict[str, FlightRecord]:
        """What each vehicle actually flew (name → its append-only flight record)."""
        return {v.setup.name: v.record for v in self.fleet.vehicles}

    def addresses(self) -> dict[str, Address]:
        """Each vehicle's own UDP address (name → (host, port))."""
        return {v.setup.name: v.local_address for v in self.fleet.vehicles}

    # ---- lifecycle ---------------------------------------------------------------------------

    async def start(self, timeout_s: float = 10.0) -> None:
        if self._thread is not None:
            raise RuntimeError("the fleet thread is already started")
        self._caller_loop = asyncio.get_running_loop()
        loop = asyncio.new_event_loop()
        self._loop = loop
        self._thread = threading.Thread(
            target=self._serve, args=(loop,), name="uavsched-demo-vehicles", daemon=True
        )
        self._thread.start()
        future = asyncio.run_coroutine_threadsafe(self.fleet.start(), loop)
        try:
            await asyncio.wait_for(asyncio.wrap_future(future), timeout_s)
        except BaseException:
            await self.stop()
            raise

    async def stop(self) -> None:
        loop, thread = self._loop, self._thread
        if loop is None or thread is None:
            return
        self._loop = None
        if loop.is_running():
            future = asyncio.run_coroutine_threadsafe(self.fleet.stop(), loop)
            try:
                await asyncio.wait_for(asyncio.shield(asyncio.wrap_future(future)), _JOIN_TIMEOUT_S)
            except Exception:  # stopping must go on: the loop and the thread still have to go
                log.exception("the mock vehicles did not stop cleanly")
            with contextlib.suppress(RuntimeError):  # the loop may have closed meanwhile
                loop.call_soon_threadsafe(loop.stop)
        # Poll rather than join in an executor: no helper thread left behind either.
        deadline = asyncio.get_running_loop().time() + _JOIN_TIMEOUT_S
        while thread.is_alive() and asyncio.get_running_loop().time() < deadline:
            await asyncio.sleep(0.01)
        if thread.is_alive():
            log.error("the mock vehicles' thread did not end within %g s", _JOIN_TIMEOUT_S)
        self._thread = None

    def _serve(self, loop: asyncio.AbstractEventLoop) -> None:
        asyncio.set_event_loop(loop)
        try:
            loop.run_forever()
        finally:
            # Whatever is left (a vehicle task that ignored its cancellation) is cancelled and
            # awaited, so closing the loop leaves no pending task or open generator behind.
            pending = asyncio.all_tasks(loop)
            for task in pending:
                task.cancel()
            if pending:
                loop.run_until_complete(asyncio.gather(*pending, return_exceptions=True))
            loop.run_until_complete(loop.shutdown_asyncgens())
            loop.close()

    def _report(self, name: str, text: str) -> None:
        # Called on the vehicles' loop: hand the line over to the caller's loop.
        caller, sink = self._caller_loop, self._on_report
        if caller is None or sink is None:
            return
        with contextlib.suppress(RuntimeError):  # the caller's loop is closing: drop the line
            caller.call_soon_threadsafe(sink, name, text)
