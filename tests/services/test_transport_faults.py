"""Fault injection in the Zenoh adapter, with real sessions through a router on 127.0.0.1.

Each test publishes on a faulted key and on an unfaulted probe key: the probe shows that the
link is up and that samples flow, so "nothing arrived" means the fault worked rather than
that the subscription was not in place yet.
"""

from __future__ import annotations

import asyncio
import random
import time
from collections import Counter
from collections.abc import Callable
from dataclasses import dataclass, field

import numpy as np
import zenoh

from swarmshare.protocol.faults import FaultInjector, Partition, Rule, key_expr_error, key_matches
from swarmshare.services.config import NetworkConfig
from swarmshare.services.launcher import free_port
from swarmshare.services.network.transport import Router, Transport, router_config

FAULTED = "swarmshare/test/round/server-0"
PROBE = "swarmshare/test/status/server-0"
#: Generous bound for anything to happen on a loaded 2-core machine.
WAIT_S = 20.0


@dataclass
class Inbox:
    """Samples a handler received, with monotonic arrival times."""

    arrivals: list[tuple[str, bytes, float]] = field(default_factory=list)
    changed: asyncio.Event = field(default_factory=asyncio.Event)

    def __call__(self, key: str, data: bytes) -> None:
        self.arrivals.append((key, data, time.monotonic()))
        self.changed.set()

    def on(self, key: str) -> list[bytes]:
        return [data for k, data, _ in self.arrivals if k == key]

    async def until(self, condition: Callable[[], bool], what: str) -> None:
        deadline = time.monotonic() + WAIT_S
        while not condition():
            self.changed.clear()
            try:
                await asyncio.wait_for(self.changed.wait(), deadline - time.monotonic())
            except TimeoutError:
                raise AssertionError(f"timed out after {WAIT_S:.0f} s waiting for {what}") from None


def transport(
    endpoint: str,
    *rules: Rule,
    partitions: tuple[Partition, ...] = (),
    node: str = "server-1",
    epoch_unix_s: float | None = None,
) -> Transport:
    faults = FaultInjector(rules, partitions, node=node, rng=np.random.default_rng(0))
    net = NetworkConfig(mode="client", connect=(endpoint,))
    return Transport(net, asyncio.get_running_loop(), faults=faults, epoch_unix_s=epoch_unix_s)


async def link_up(sender: Transport, inbox: Inbox) -> None:
    """Publish on the probe key until the receiver hears it."""
    deadline = time.monotonic() + WAIT_S
    while not inbox.on(PROBE):
        if time.monotonic() > deadline:
            raise AssertionError("the probe never arrived: no Zenoh link")
        sender.put(PROBE, b"hello")
        await asyncio.sleep(0.05)


def test_an_injected_delay_shifts_arrival(endpoint: str) -> None:
    async def go() -> None:
        sender = transport(endpoint)
        receiver = transport(endpoint, Rule(FAULTED, delay_ms=200.0))
        inbox = Inbox()
        receiver.subscribe("swarmshare/test/**", inbox)
        try:
            await link_up(sender, inbox)
            sent = []
            for k in range(3):
                sent.append(time.monotonic())
                sender.put(FAULTED, bytes([k]))
                await asyncio.sleep(0.02)
            await inbox.until(lambda: len(inbox.on(FAULTED)) == 3, "3 delayed samples")
            arrived = [t for key, _, t in inbox.arrivals if key == FAULTED]
            assert inbox.on(FAULTED) == [b"\x00", b"\x01", b"\x02"]
            assert all(a - s >= 0.150 for s, a in zip(sent, arrived, strict=True))
            assert receiver.faults is not None and receiver.faults.counts["delayed"] == 3
        finally:
            sender.close()
            receiver.close()

    asyncio.run(go())


def test_total_loss_delivers_nothing(endpoint: str) -> None:
    async def go() -> None:
        sender = transport(endpoint)
        receiver = transport(endpoint, Rule(FAULTED, drop=1.0))
        inbox = Inbox()
        receiver.subscribe("swarmshare/test/**", inbox)
        try:
            await link_up(sender, inbox)
            for k in range(20):
                sender.put(FAULTED, bytes([k]))
            sender.put(PROBE, b"after")  # same session and router: arrives after the 20
            await inbox.until(lambda: b"after" in inbox.on(PROBE), "the probe after the losses")
            assert inbox.on(FAULTED) == []
            assert receiver.faults is not None and receiver.faults.counts["dropped"] == 20
        finally:
            sender.close()
            receiver.close()

    asyncio.run(go())


def test_duplication_delivers_every_sample_twice(endpoint: str) -> None:
    async def go() -> None:
        sender = transport(endpoint)
        receiver = transport(endpoint, Rule(FAULTED, duplicate=1.0))
        inbox = Inbox()
        receiver.subscribe("swarmshare/test/**", inbox)
        try:
            await link_up(sender, inbox)
            for k in range(5):
                sender.put(FAULTED, bytes([k]))
            sender.put(PROBE, b"after")
            # undelayed copies are handed over in arrival order, so all come before the probe
            await inbox.until(lambda: b"after" in inbox.on(PROBE), "the probe after the samples")
            assert Counter(inbox.on(FAULTED)) == {bytes([k]): 2 for k in range(5)}
            assert receiver.faults is not None and receiver.faults.counts["duplicated"] == 5
        finally:
            sender.close()
            receiver.close()

    asyncio.run(go())


def test_a_partition_blocks_both_directions_then_releases(endpoint: str) -> None:
    window_s = (0.0, 2.0)

    async def go() -> None:
        epoch, released = time.time(), time.monotonic() + window_s[1]
        cut = Partition(("server-1",), window_s)
        inside = transport(endpoint, partitions=(cut,), node="server-1", epoch_unix_s=epoch)
        outside = transport(endpoint, partitions=(cut,), node="server-2", epoch_unix_s=epoch)
        to_inside, to_outside = Inbox(), Inbox()
        inside.subscribe("swarmshare/test/round/**", to_inside)
        outside.subscribe("swarmshare/test/status/**", to_outside)
        try:
            while not (to_inside.on(FAULTED) and to_outside.on(PROBE)):
                if time.monotonic() > released + WAIT_S:
                    raise AssertionError("no traffic after the partition ended")
                outside.put(FAULTED, b"to the partitioned node")
                inside.put(PROBE, b"from the partitioned node")
                await asyncio.sleep(0.05)
            first_in = next(t for k, _, t in to_inside.arrivals if k == FAULTED)
            first_out = next(t for k, _, t in to_outside.arrivals if k == PROBE)
            assert min(first_in, first_out) >= released - 0.01
            assert inside.faults is not None
            # samples reached the partitioned node's session during the window, and its own
            # puts were held back: the link was up and the cut did the blocking
            assert inside.faults.counts["cut_in"] > 0
            assert inside.faults.counts["cut_out"] > 0
            assert outside.faults is None  # the partition does not concern it
        finally:
            inside.close()
            outside.close()

    asyncio.run(go())


def test_the_matcher_agrees_with_zenoh() -> None:
    """Our key-expression syntax and matching are Zenoh's (oracle: zenoh.KeyExpr)."""
    gen = random.Random(5)
    chunks = ["a", "b", "ab", "*", "**", "$*", "a$*", "$*b", "a$*b", "$*a$*", "$*$*", "$", "a*"]
    key_chunks = ["a", "b", "ab", "ba", "aab", "x"]
    checked = 0
    for _ in range(5000):
        pattern = "/".join(gen.choice(chunks) for _ in range(gen.randint(1, 4)))
        try:
            expr = zenoh.KeyExpr(pattern)
        except zenoh.ZError:
            assert key_expr_error(pattern) is not None, pattern
            continue
        assert key_expr_error(pattern) is None, pattern
        key = "/".join(gen.choice(key_chunks) for _ in range(gen.randint(1, 4)))
        assert key_matches(pattern, key) is expr.includes(zenoh.KeyExpr(key)), (pattern, key)
        checked += 1
    assert checked > 1000


def test_a_flood_while_the_loop_is_busy_is_bounded_and_counted() -> None:
    """Anyone on the router may publish: 40 samples of 1 MiB arrive while the receiver's
    loop is blocked. What waits for the loop stays within the subscription's 8 MiB backlog;
    the rest is dropped and counted, and the loop gets the samples that fit once it runs."""
    endpoint = f"tcp/127.0.0.1:{free_port()}"
    router = Router(router_config([endpoint]))

    async def go() -> None:
        sender = transport(endpoint)
        net = NetworkConfig(mode="client", connect=(endpoint,))
        receiver = Transport(net, asyncio.get_running_loop(), backlog_bytes=8 * 2**20)
        inbox = Inbox()
        receiver.subscribe("swarmshare/test/**", inbox)
        try:
            await link_up(sender, inbox)
            blob = bytes(2**20)
            for _ in range(40):  # round keys block rather than drop under congestion
                sender.put(FAULTED, blob)
            time.sleep(3.0)  # the loop is busy: nothing is handed over meanwhile
            sender.put(PROBE, b"after")
            await inbox.until(
                lambda: b"after" in inbox.on(PROBE) or receiver.dropped > 0, "the flood"
            )
            await asyncio.sleep(0.5)
            delivered = len(inbox.on(FAULTED))
            assert receiver.dropped > 0
            assert delivered <= 8 and delivered + receiver.dropped >= 40 - 1
        finally:
            sender.close()
            receiver.close()

    try:
        asyncio.run(go())
    finally:
        router.close()
