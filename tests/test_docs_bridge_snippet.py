"""docs/bridge.md's first snippet, run as written against mock vehicles (only the port moved):
it subscribes before `arm()`, so it sees the whole mission's events, ARMED first."""

from __future__ import annotations

import asyncio
import re
import textwrap
from pathlib import Path
from typing import Any

from mavlink_bridge.state import EventKind
from mock_vehicle.px4.fleet import MockFleet
from mock_vehicle.scenarios import generate
from uavsched_testing.brokers import free_udp_port

BRIDGE_MD = Path(__file__).resolve().parents[1] / "docs" / "bridge.md"
WRITTEN_URL = "udpin://127.0.0.1:14550"


def snippet() -> str:
    fence = re.search(r"```python\n(.*?)```", BRIDGE_MD.read_text(encoding="utf-8"), re.DOTALL)
    assert fence is not None
    return fence.group(1)


async def test_the_bridge_snippet_sees_the_whole_mission() -> None:
    code = snippet()
    assert WRITTEN_URL in code
    port = free_udp_port()
    # The snippet's top level is an `async with`: run it as the body of a coroutine, its prints
    # collected instead of shown.
    body = textwrap.indent(code.replace(WRITTEN_URL, f"udpin://127.0.0.1:{port}"), "    ")
    namespace: dict[str, object] = {}
    exec(f"async def main(print):\n{body}", namespace)  # the doc's own code
    printed: list[tuple[Any, ...]] = []
    fleet = MockFleet(generate("baseline", 1, 0), ("127.0.0.1", port), speedup=20.0)
    async with fleet:
        main = namespace["main"]
        assert callable(main)
        await asyncio.wait_for(main(lambda *args: printed.append(args)), 120.0)
    kinds = [args[0] for args in printed if args[0] is not EventKind.STATUSTEXT]
    assert kinds[:3] == [EventKind.ARMED, EventKind.MODE_CHANGED, EventKind.IN_AIR]
    assert kinds[-3:] == [EventKind.MISSION_COMPLETE, EventKind.LANDED, EventKind.DISARMED]
    reached = [args[1] for args in printed if args[0] is EventKind.MISSION_ITEM_REACHED]
    assert reached == sorted(reached)
    assert len(reached) >= 3
