"""A server's round programs over Zenoh: the I/O shell of :class:`protocol.rounds.Machine`.

The machine runs every interactive program of a server (the gain computation, Beaver
triples, zero-mask deals) and never touches a socket or a clock; :class:`RoundLink` hands it
the round messages that arrive, seals and sends what it emits (one batch per round and
program, split to stay under the codec's size limit), passes deadlines to it, and resolves
the future of each program that finishes or fails.
"""

from __future__ import annotations

import asyncio
import time
from collections.abc import Callable, Generator, Mapping
from typing import Any

import numpy as np
from numpy.typing import NDArray

from swarmshare.protocol.errors import RemoteError
from swarmshare.protocol.messages import RoundPart
from swarmshare.protocol.parties import server_name
from swarmshare.protocol.rounds import (
    Anomaly,
    Exchange,
    Failed,
    Finished,
    Machine,
    Output,
    Received,
    Request,
    RoundMessage,
)
from swarmshare.protocol.wire import Payload
from swarmshare.services.network.topics import Topics
from swarmshare.services.nodes.node import Node

FloatArray = NDArray[np.float64]

#: A round's payloads go out in messages of at most this many bytes of arrays (the codec
#: refuses messages over 4 MiB).
ROUND_MESSAGE_BYTES = 3 * 1024 * 1024
#: A round whose contributions average at least this many bytes of arrays per recipient
#: sends each on its recipient's own key; smaller ones travel together in one sample on the
#: sender's key, which every server receives whole. A sample costs ~150 us of CPU through
#: the router on its own and every byte a few ns at each hop, so one sample for n - 1
#: recipients wins below a few kB each, and above it each recipient would otherwise
#: receive and discard n - 2 others' ciphertexts (with 25 servers a gain setup moved 24
#: times the bytes it needed).
DIRECT_BYTES = 16 * 1024
#: Round deadline of setup programs (servers finish loading seconds apart).
SETUP_ROUND_TIMEOUT_S = 60.0
#: How long a round waits for a live server's message before asking it to send it again
#: (then at doubling intervals, :class:`protocol.rounds.Machine`): a few times the ~5 ms an
#: all-to-all round takes, so a lost message costs tens of milliseconds, not the deadline.
ROUND_RESEND_S = 0.05
#: How often the machine is told the time (it never reads a clock itself).
POLL_S = 0.005

#: What a server does to a round message's arrays before they go (``tag``, recipient,
#: arrays): nothing, but for a Byzantine test server (:mod:`services.nodes.byzantine`).
Sending = Callable[[str, int, dict[str, FloatArray]], dict[str, FloatArray]]


class RoundLink:
    """Runs one server's round programs with the others (see the module docstring)."""

    def __init__(self, node: Node, index: int, n: int, *, sending: Sending) -> None:
        self.node = node
        self.j = index
        self.machine = Machine(
            index,
            n,
            round_timeout_s=node.cfg.timing.round_timeout_s,
            window_steps=64,
            resend_after_s=ROUND_RESEND_S,
        )
        self.sending = sending
        self.futures: dict[tuple[str, int], asyncio.Future[Any]] = {}
        self.rounds = 0  # rounds this server sent messages in
        self._started = asyncio.Event()  # a program started since the poller last idled

    def receive(self, sender: int, step: int, rnd: int, payload: Payload) -> None:
        """A round message or a retransmission request from server ``sender``."""
        try:
            part = RoundPart.parse(payload)
        except RemoteError:
            self.node.counters["invalid_round"] += 1
            return
        if part.request:
            resent = self.machine.resend(Request(part.tag, step, rnd, sender, self.j))
            self.node.counters["round_resent"] += len(resent.messages)
            self.emit(resent)
            return
        msg = RoundMessage(part.tag, step, rnd, sender, self.j, part.arrays)
        self.emit(self.machine.receive(msg, now=time.monotonic()))

    def set_live(self, live: set[int]) -> None:
        """The servers rounds wait for changed."""
        self.emit(self.machine.set_live(live))

    def emit(self, out: Output) -> None:
        """Send the machine's messages and retransmission requests (one batch per round
        each) and handle its events."""
        groups: dict[tuple[str, int, int], dict[str, Payload]] = {}
        for msg in out.messages:
            group = groups.setdefault((msg.tag, msg.step, msg.round), {})
            arrays = {k: np.asarray(v, dtype=np.float64) for k, v in msg.arrays.items()}
            arrays = self.sending(msg.tag, msg.recipient, arrays)
            group[server_name(msg.recipient)] = RoundPart(msg.tag, arrays).payload()
        requests: dict[tuple[str, int, int], dict[str, Payload]] = {}
        for req in out.requests:
            requests.setdefault((req.tag, req.step, req.round), {})[server_name(req.recipient)] = (
                RoundPart(req.tag, {}, request=True).payload()
            )
            self.node.counters["round_requests"] += 1
        for batches in (groups, requests):
            for (_, step, rnd), payloads in batches.items():
                for topic, part in round_samples(self.node.topics, self.node.name, payloads):
                    data = self.node.endpoint.seal("round", step=step, round=rnd, payloads=part)
                    self.node.send(topic, data)
        self.rounds += len(groups)
        for event in out.events:
            if isinstance(event, Finished | Failed):
                future = self.futures.pop((event.tag, event.step), None)
                if future is not None and not future.done():
                    if isinstance(event, Finished):
                        future.set_result(event.result)
                    else:
                        future.set_exception(event.error)
            elif isinstance(event, Anomaly):
                self.node.counters[f"round_{event.kind}"] += 1
        self.machine.settle(now=time.monotonic())

    async def run(
        self,
        tag: str,
        step: int,
        program: Generator[Exchange, Received, Any],
        *,
        setup: bool = False,
        timeout_s: float | None = None,
        resend_after_s: float | None = None,
        needs: frozenset[int] | None = None,
    ) -> Any:
        """Run one round program to completion (``setup``: peers may start seconds apart;
        else each round waits ``timeout_s``, by default ``timing.round_timeout_s``, and asks
        a silent peer again after ``resend_after_s``, by default :data:`ROUND_RESEND_S`;
        ``needs``: the servers without which it fails at once, see :meth:`Machine.start`)."""
        future: asyncio.Future[Any] = self.node.loop.create_future()
        self.futures[(tag, step)] = future
        timeout = SETUP_ROUND_TIMEOUT_S if setup else timeout_s
        self.emit(
            self.machine.start(
                tag,
                step,
                program,
                now=time.monotonic(),
                timeout_s=timeout,
                resend_after_s=resend_after_s,
                needs=needs,
            )
        )
        self._started.set()
        return await future

    async def poll_forever(self) -> None:
        """Let round deadlines pass, while a round program runs (idle, it waits for one to
        start instead of waking the process every :data:`POLL_S`)."""
        while True:
            if not self.machine.running:
                self._started.clear()
                await self._started.wait()
            await asyncio.sleep(POLL_S)
            self.emit(self.machine.poll(now=time.monotonic()))


def round_samples(
    topics: Topics, sender: str, payloads: Mapping[str, Payload]
) -> list[tuple[str, dict[str, Payload]]]:
    """The samples one round's payloads from ``sender`` travel in, each with its key: one
    per recipient on its own key when they average :data:`DIRECT_BYTES` or more, else
    together on the sender's key (split under :data:`ROUND_MESSAGE_BYTES`)."""
    size = sum(_array_bytes(p) for p in payloads.values())
    if payloads and size >= DIRECT_BYTES * len(payloads):
        return [(topics.rounds_to(sender, node), {node: p}) for node, p in payloads.items()]
    return [(topics.rounds(sender), part) for part in split_payloads(payloads, ROUND_MESSAGE_BYTES)]


def split_payloads(payloads: Mapping[str, Payload], budget: int) -> list[dict[str, Payload]]:
    """Recipients' payloads in groups of at most ``budget`` bytes of arrays each (a payload
    larger than that alone): one round's messages stay under the codec's size limit."""
    parts: list[dict[str, Payload]] = [{}]
    used = 0
    for recipient, payload in payloads.items():
        size = _array_bytes(payload)
        if parts[-1] and used + size > budget:
            parts.append({})
            used = 0
        parts[-1][recipient] = payload
        used += size
    return parts


def _array_bytes(payload: Payload) -> int:
    return sum(np.asarray(a).nbytes for a in payload.arrays.values())
