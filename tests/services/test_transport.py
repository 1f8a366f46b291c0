"""The Zenoh adapter's close: what is still queued for the loop when a node stops is dropped,
with real sessions through a router on 127.0.0.1.

A node's handlers run on its loop, handed over from Zenoh's threads; some answer what they
read (a token from an unknown session is greeted at once). A hand-over queued just before
the node closed its session used to run after it, and its answer raised on the closed
session: a traceback in the log of a node that stopped cleanly (seen under load with an
outsider re-declaring tokens every 2 s).
"""

from __future__ import annotations

import asyncio
import threading
import time
from typing import Any

import zenoh

from swarmshare.services.config import NetworkConfig
from swarmshare.services.network.transport import Transport, zenoh_config

TOKENS = "swarmshare/test/live/**"
#: Generous bound for anything to happen on a loaded 2-core machine.
WAIT_S = 20.0


def _token_queued_then(endpoint: str, *, close: bool) -> list[str]:
    """Keys the node's token handler ran for, when a token appears while its loop is busy
    and the node closes (or not) before the loop runs again. The handler answers each token
    on the node's session, as a node greets."""
    net = NetworkConfig(mode="client", connect=(endpoint,))
    outsider: Any = zenoh.open(zenoh_config(net))
    seen_elsewhere = threading.Event()  # a probe: Zenoh has handed the token on
    probe: Any = outsider.liveliness().declare_subscriber(
        TOKENS, lambda sample: seen_elsewhere.set(), history=True
    )
    handled: list[str] = []

    async def go() -> None:
        node = Transport(net, asyncio.get_running_loop())

        def answer(key: str, alive: bool) -> None:
            handled.append(key)
            node.put("swarmshare/test/hello/node", b"hello")

        node.watch_liveliness(TOKENS, answer)
        await asyncio.sleep(0.5)  # the subscription reaches the router
        token: Any = outsider.liveliness().declare_token("swarmshare/test/live/server-0")
        # The loop is busy (this coroutine does not yield) while Zenoh hands the token on.
        assert seen_elsewhere.wait(WAIT_S), "the token never arrived: no Zenoh link"
        time.sleep(1.0)  # the node's own subscriber, on Zenoh's thread, queues it too
        if close:
            node.close()
        await asyncio.sleep(0.5)  # the loop runs what was queued
        token.undeclare()
        if not close:
            node.close()

    try:
        asyncio.run(go())
    finally:
        probe.undeclare()
        outsider.close()
    return handled


def test_a_handler_queued_when_the_node_closes_does_not_run(endpoint: str) -> None:
    assert _token_queued_then(endpoint, close=False) == ["swarmshare/test/live/server-0"]
    assert _token_queued_then(endpoint, close=True) == []


def test_publishing_after_close_is_a_no_op(endpoint: str) -> None:
    async def go() -> None:
        net = NetworkConfig(mode="client", connect=(endpoint,))
        node = Transport(net, asyncio.get_running_loop())
        node.put("swarmshare/test/hello/node", b"before")
        node.close()
        node.put("swarmshare/test/hello/node", b"after")
        assert node.messages_sent == 1

    asyncio.run(go())


def test_a_burst_is_handed_over_whole_and_in_order(endpoint: str) -> None:
    """Samples that arrive while the loop is busy wait for it together and run in arrival
    order when it is free; a handler that raises is reported and the rest still run."""
    net = NetworkConfig(mode="client", connect=(endpoint,))
    count = 200
    got: list[int] = []
    failures: list[BaseException] = []

    async def go() -> None:
        loop = asyncio.get_running_loop()
        loop.set_exception_handler(lambda _, context: failures.append(context["exception"]))
        node = Transport(net, loop)
        sender = Transport(net, loop)

        def handle(key: str, data: bytes) -> None:
            number = int(data)
            got.append(number)
            if number == 7:
                raise RuntimeError("a handler's own bug")

        node.subscribe("swarmshare/test/burst", handle)
        await asyncio.sleep(0.5)  # the subscription reaches the router
        for k in range(count):
            sender.put("swarmshare/test/burst", str(k).encode())
        time.sleep(2.0)  # the loop is busy while the burst arrives
        deadline = time.monotonic() + WAIT_S
        while len(got) < count and time.monotonic() < deadline:
            await asyncio.sleep(0.05)
        node.close()
        sender.close()

    asyncio.run(go())
    assert got == list(range(count))
    assert [str(f) for f in failures] == ["a handler's own bug"]
