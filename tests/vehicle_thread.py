"""A MockVehicle on an asyncio loop of its own thread, for tests that drive it with blocking clients."""

from __future__ import annotations

import asyncio
import threading
from collections.abc import Callable, Coroutine
from typing import Any, TypeVar

from mock_vehicle.px4.vehicle import MockVehicle, VehicleSetup

T = TypeVar("T")


class VehicleThread:
    """A MockVehicle on an asyncio loop in a daemon thread; `call` runs code on that loop."""

    def __init__(self, setup: VehicleSetup) -> None:
        self.loop = asyncio.new_event_loop()
        self.loop_errors: list[dict[str, Any]] = []
        self.loop.set_exception_handler(lambda _loop, ctx: self.loop_errors.append(ctx))
        self.thread = threading.Thread(target=self.loop.run_forever, name="mock-vehicle", daemon=True)
        self.vehicle = MockVehicle(setup)

    def __enter__(self) -> VehicleThread:
        self.thread.start()
        self.run(self.vehicle.start())
        return self

    def __exit__(self, *exc: object) -> None:
        try:
            self.run(self.vehicle.stop())
            self.run(asyncio.sleep(0.01))  # let the socket close
        finally:
            self.loop.call_soon_threadsafe(self.loop.stop)
            self.thread.join(5.0)
            self.loop.close()

    def run(self, coro: Coroutine[Any, Any, T], timeout_s: float = 5.0) -> T:
        return asyncio.run_coroutine_threadsafe(coro, self.loop).result(timeout_s)

    def call(self, fn: Callable[[], T]) -> T:
        async def on_loop() -> T:
            return fn()

        return self.run(on_loop())

    def assert_healthy(self) -> None:
        """Nothing escaped into the loop, no handler raised, and the vehicle's tasks still run."""
        v = self.vehicle
        assert self.loop_errors == []
        assert v._transport is not None
        assert self.call(lambda: v._transport.handler_errors if v._transport else -1) == 0
        assert all(not t.done() for t in v._tasks), [t for t in v._tasks if t.done()]
