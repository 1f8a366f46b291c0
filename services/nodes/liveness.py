"""Which servers a server counts as up: the live view its rounds wait for.

A server is live when it declares a live token in its current session *and* was heard from
(a genuine round message, heartbeat or greeting) within ``timing.silence_s``. A token alone
counts for nothing: a copy of a genuine one (anyone on a plain-TCP router can declare it)
outlives its crashed server. Servers tell each other they are up with a sealed, empty round
message (:func:`protocol.messages.heartbeat`) a few times per silence interval.
"""

from __future__ import annotations

import asyncio
import math
import time
from collections.abc import Callable

from swarmshare.protocol.messages import heartbeat
from swarmshare.protocol.parties import AGENT_BASE, server_name, server_party
from swarmshare.services.network.messaging import Tokens
from swarmshare.services.nodes.node import Node

#: How many times within ``timing.silence_s`` a server tells the others it is up (each a
#: message to every other server: at 1 per second they cost a 13-server real-time mission
#: a third of its secure steps in two runs here, at 1 per 5 s nothing measurable).
HEARTBEATS_PER_SILENCE = 4


def parties(tokens: Tokens, n: int) -> set[int]:
    """The servers (party ids) whose token of this kind counts now."""
    found = (server_party(name, n) for name in tokens.current())
    return {p for p in found if p is not None}


class LiveView:
    """One server's view of which servers are up (see the module docstring).

    ``changed`` is called with the new set whenever it changes (the rounds then stop
    waiting for the servers that left it).
    """

    def __init__(self, node: Node, index: int, n: int, changed: Callable[[set[int]], None]):
        self.node = node
        self.j = index
        self.n = n
        self.changed = changed
        others = {server_name(k) for k in range(n) if k != index}
        self.tokens = Tokens(node.endpoint, "live", others.__contains__)
        self.heard: dict[int, float] = {}  # when each server last sent something genuine
        self.servers: set[int] = {index}

    @property
    def declared(self) -> set[int]:
        """This server and the others declaring a live token in their current session (one
        can still be a copy: :meth:`refresh`)."""
        return parties(self.tokens, self.n) | {self.j}

    def on_heard(self, party: int) -> None:
        """A genuine message from ``party`` (a round message or a greeting): it is up."""
        if party >= AGENT_BASE:
            return
        self.heard[party] = time.monotonic()
        if party not in self.servers and party in self.declared:
            self.refresh()

    def refresh(self, *, prune: bool = False) -> None:
        """Servers with a live token heard from within ``timing.silence_s``. Only with
        ``prune`` does silence remove a server (the caller's loop is running on time, so
        what arrived has been read)."""
        now = time.monotonic()
        silence = self.node.cfg.timing.silence_s
        declared = self.declared
        heard = {j for j in declared if now - self.heard.get(j, -math.inf) <= silence}
        live = heard | {self.j} if prune else heard | (self.servers & declared)
        if live == self.servers:
            return
        for j in sorted(self.servers - live):
            if j in declared:
                self.node.counters["silent_with_token"] += 1
                self.node.log("silent", server=server_name(j), seconds=silence)
        moved = sorted(live ^ self.servers)
        self.servers = live
        self.changed(live)
        self.node.log("liveliness", changed=[server_name(j) for j in moved], live=len(live))

    async def heartbeat_forever(self) -> None:
        """Tell the other servers this one is up (:data:`HEARTBEATS_PER_SILENCE` times per
        ``timing.silence_s``), and drop those not heard from for that long, during the setup
        too (a copy of a crashed server's token would hold its rounds until their deadline,
        attempt after attempt). Not in a pass that comes late: this loop was busy, what
        arrived meanwhile may not be read yet."""
        others = [server_name(k) for k in range(self.n) if k != self.j]
        payloads = dict.fromkeys(others, heartbeat())
        topic = self.node.topics.rounds(self.node.name)
        every = self.node.cfg.timing.silence_s / HEARTBEATS_PER_SILENCE
        due = time.monotonic()
        while True:
            data = self.node.endpoint.seal("round", step=0, round=0, payloads=payloads)
            self.node.send(topic, data)
            due += every
            await asyncio.sleep(max(0.0, due - time.monotonic()))
            late = time.monotonic() - due > every / 2
            self.refresh(prune=not late)
            due = max(due, time.monotonic())
