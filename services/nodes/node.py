"""What server and agent processes share: logs (:mod:`services.log`), keys, transport,
greetings, signals; each writes its result file when it stops.
"""

from __future__ import annotations

import asyncio
import json
import os
import resource
import signal
import time
import weakref
from collections import Counter
from collections.abc import Callable
from pathlib import Path
from typing import Any

from swarmshare.protocol.errors import SwarmshareError
from swarmshare.protocol.faults import FaultInjector, node_rng
from swarmshare.protocol.messages import Greeting
from swarmshare.protocol.parties import server_name
from swarmshare.services.config import Config
from swarmshare.services.log import Log
from swarmshare.services.network.keys import (
    check_certificate,
    check_roster,
    load_node_keys,
    load_roster,
)
from swarmshare.services.network.messaging import CLOCK_SKEW_S, Endpoint, Received, Token, Tokens
from swarmshare.services.network.topics import Topics
from swarmshare.services.network.transport import Transport

#: What every file a node (or ``swarmshare run``) creates may grant beyond its owner: nothing.
#: An agent's step log holds its true trajectory; a server's recorded inputs, its shares.
PRIVATE_UMASK = 0o077


class StartupError(SwarmshareError):
    """The mission could not start: nodes did not come up or get ready in time."""


#: How long a starting node waits while fewer servers are up than the setup needs (they
#: start with it; one that crashed and is restarted at once may still come back).
SETUP_LOST_S = 20.0


#: How often a node greets the peers whose newest session it has not confirmed.
GREET_EVERY_S = 1.0

#: Each loop's nodes, which a signal to the process stops together.
_STOPPING: weakref.WeakKeyDictionary[asyncio.AbstractEventLoop, list[asyncio.Event]] = (
    weakref.WeakKeyDictionary()
)


def too_few_servers(needed: int, n: int, up: set[int], how_long: str) -> StartupError:
    """``needed of n servers are needed and 8 have been up <how_long>: server-8, ... are
    down``."""
    down = [server_name(j) for j in range(n) if j not in up]
    return StartupError(
        f"{needed} of {n} servers are needed and {len(up)} have been up {how_long}: "
        f"{', '.join(down)} are down"
    )


def private_files() -> None:
    """Make every file and folder this process (and every child it starts) creates private
    to its user."""
    os.umask(PRIVATE_UMASK)


class Node:
    """A connected mission participant: keys, endpoint, transport, topics and counters."""

    def __init__(self, cfg: Config, name: str, *, sharing: int = 1) -> None:
        self.cfg = cfg
        #: Nodes in this process (each is charged its share of the process's CPU).
        self.sharing = sharing
        self.name = name
        self.log = Log(name)
        check_certificate(cfg.network.tls, name)
        self.topics = Topics(cfg.mission.name)
        keys = load_node_keys(cfg.files.keys_dir, name)
        roster = load_roster(cfg.files.keys_dir)
        check_roster(roster, cfg.protocol.servers, cfg.mission.agents)
        seq_file = cfg.files.out_dir / "state" / f"{name}.seq"
        self.endpoint = Endpoint(keys, roster, cfg.mission.name, seq_file=seq_file)
        self.counters: Counter[str] = Counter()
        self._greeter: asyncio.Task[None] | None = None
        #: Called with the party id of each peer whose greeting arrived.
        self.greeted: Callable[[int], None] = lambda party: None
        self.stopping = asyncio.Event()
        self.loop = asyncio.get_running_loop()
        faults = FaultInjector(
            cfg.faults.rules,
            cfg.faults.partitions,
            node=name,
            rng=node_rng(cfg.faults.seed, name),
        )
        self.transport = Transport(
            cfg.network, self.loop, faults=faults, epoch_unix_s=cfg.faults.epoch_unix_s
        )
        self.setup_bytes = 0
        self.setup_cpu_s = 0.0

    def mark_setup_done(self) -> None:
        """Remember what setup cost (bytes sent, CPU), so the mission's per-step figures
        exclude it."""
        self.setup_bytes = self.transport.bytes_sent
        self.setup_cpu_s = time.process_time() / self.sharing

    def install_signal_handlers(self) -> None:
        """SIGINT and SIGTERM ask the node to finish cleanly: every node of this process
        (a simulation may run several agents in one)."""
        stopping = _STOPPING.setdefault(self.loop, [])
        stopping.append(self.stopping)

        def stop_all() -> None:
            for event in stopping:
                event.set()

        for sig in (signal.SIGINT, signal.SIGTERM):
            self.loop.add_signal_handler(sig, stop_all)

    def open(self, data: bytes) -> Received | None:
        """Decode and authenticate a sample; bad ones are counted (never raised), and the
        first refused for each reason is logged with why."""
        reasons = len(self.endpoint.first_rejected)
        got = self.endpoint.open(data)
        if got is None and len(self.endpoint.first_rejected) > reasons:
            reason, why = next(reversed(self.endpoint.first_rejected.items()))
            self.log("rejected", reason=reason, error=why)
        return got

    def token(self, kind: str, ms: int | None = None) -> str:
        """This node's signed token of ``kind`` (``live``, ``ready``, ``start``) at ``ms``
        (Unix milliseconds, default now), to declare."""
        when = int(time.time() * 1e3) if ms is None else ms
        return self.endpoint.token(self.topics.prefix, kind, when)

    def read_token(self, kind: str, key: str) -> Token | None:
        """A genuine token of ``kind``, or ``None``: unsigned, signed by nobody in the
        roster, or dated more than :data:`~services.network.messaging.CLOCK_SKEW_S` ahead of this
        node's clock (counted: ``rejected_fake_token``, ``rejected_future_token``). A token
        from a session not known before makes this node greet its node at once. Act on it
        only while :meth:`current`."""
        got = self.endpoint.read_token(self.topics.prefix, kind, key)
        if got is not None and got.ms > (time.time() + CLOCK_SKEW_S) * 1e3:
            self.endpoint.rejected["future_token"] += 1
            return None
        if got is not None and got.node != self.name and not self.current(got):
            self.greet([got.node])
        return got

    def watch_tokens(self, tokens: Tokens, then: Callable[[], None] | None = None) -> None:
        """Keep ``tokens`` up to date with the genuine tokens of their kind (:meth:`read_token`);
        call ``then`` after each change."""

        def on_token(key: str, alive: bool) -> None:
            tokens.update(self.read_token(tokens.kind, key), alive)
            if then is not None:
                then()

        self.transport.watch_liveliness(f"{self.topics.prefix}/{tokens.kind}/**", on_token)

    def current(self, token: Token) -> bool:
        """Whether ``token``'s node is up in the session that declared it (see
        :meth:`Endpoint.current <services.network.messaging.Endpoint.current>`)."""
        return self.endpoint.current(token)

    # -- greetings: how nodes confirm each other's sessions ---------------------------------

    def start_greeting(self) -> None:
        """Answer greetings, and greet unconfirmed peers every :data:`GREET_EVERY_S`.

        A greeting is a sealed ``hello`` for the peer's newest known session; opening it
        confirms the greeter's session, and a greeting that asks is answered, which confirms
        the other way. Before any token is declared, so no peer greets this node unheard.
        """
        self.transport.subscribe(self.topics.all("hello"), self.on_hello)
        self._greeter = self.loop.create_task(self._greet_forever())

    async def _greet_forever(self) -> None:
        while True:
            await asyncio.sleep(GREET_EVERY_S)
            self.greet(self.endpoint.unconfirmed())

    def greet(self, peers: list[str], *, ask: bool = True) -> None:
        """Send ``peers`` a greeting (asking for one back if ``ask``)."""
        if not peers:
            return
        payloads = dict.fromkeys(peers, Greeting(ask).payload())
        data = self.endpoint.seal("hello", step=0, round=0, payloads=payloads)
        self.send(self.topics.hello(self.name), data)

    def on_hello(self, key: str, data: bytes) -> None:
        """A greeting: opening it confirmed its sender; answer one that asks."""
        got = self.open(data)
        if got is None:
            return
        self.greeted(got.envelope.sender)
        if got.envelope.kind != "hello":
            self.counters["unexpected"] += 1
        elif Greeting.parse(got.payload).ask:
            self.greet([got.sender], ask=False)

    def send(self, key: str, data: bytes) -> None:
        """Publish a sealed batch."""
        self.transport.put(key, data)

    def fault_counters(self) -> dict[str, int]:
        """Rejected samples by reason, own anomaly counters, injected faults (``injected_*``)."""
        injected = self.transport.faults.counts if self.transport.faults is not None else {}
        return {
            **{f"rejected_{k}": v for k, v in self.endpoint.rejected.items()},
            **dict(self.counters),
            **({"dropped_backlog": self.transport.dropped} if self.transport.dropped else {}),
            **{f"injected_{k}": v for k, v in injected.items()},
        }

    def write_result(self, result: dict[str, Any]) -> Path:
        """Write ``DIR/nodes/<name>.json`` (the launcher collects it)."""
        folder = self.cfg.files.out_dir / "nodes"
        folder.mkdir(parents=True, exist_ok=True)
        path = folder / f"{self.name}.json"
        payload = {
            "node": self.name,
            "bytes_sent": self.transport.bytes_sent,
            "messages_sent": self.transport.messages_sent,
            "setup_bytes": self.setup_bytes,
            "cpu_s": round(time.process_time() / self.sharing, 3),
            "nodes_in_process": self.sharing,
            "setup_cpu_s": round(self.setup_cpu_s, 3),
            "max_rss_mb": round(resource.getrusage(resource.RUSAGE_SELF).ru_maxrss / 1024, 1),
            "faults": self.fault_counters(),
            **result,
        }
        tmp = path.with_suffix(".tmp")
        tmp.write_text(json.dumps(payload, indent=1, default=float))
        tmp.replace(path)
        return path

    def close(self) -> None:
        """Stop greeting; close the Zenoh session."""
        if self._greeter is not None:
            self._greeter.cancel()
        self.transport.close()
