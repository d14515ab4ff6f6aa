"""Helpers for tests that talk to a broker with plain aiomqtt clients."""

from __future__ import annotations

import asyncio
import contextlib
from collections.abc import AsyncIterator

import aiomqtt


@contextlib.asynccontextmanager
async def collecting(client: aiomqtt.Client, *filters: str) -> AsyncIterator[list[aiomqtt.Message]]:
    """Subscribe `client` to `filters` (QoS 1; none: as it is) and collect every message it
    receives, in a list, while the block runs."""
    for topic_filter in filters:
        await client.subscribe(topic_filter, qos=1)
    got: list[aiomqtt.Message] = []

    async def read() -> None:
        async for message in client.messages:
            got.append(message)

    task = asyncio.create_task(read())
    try:
        yield got
    finally:
        task.cancel()
        with contextlib.suppress(asyncio.CancelledError):
            await task
