"""The Zenoh adapter: the only module that imports zenoh, and a thin one.

Sessions use explicit endpoints with multicast scouting off by default. Zenoh runs callbacks
on its own threads; ours do no work there: they copy the payload and queue it for the asyncio
loop (zenoh-python: never block or call Zenoh in a callback). Only a sample that finds the
queue empty wakes the loop (``call_soon_threadsafe``); the loop then takes in everything
queued by the time it runs, so a burst of samples (a step's answers from every server) costs
one wake-up, not one each.

With a :class:`~protocol.faults.FaultInjector`, received samples are dropped, delayed,
reordered or duplicated on the loop (``call_later``) as it decides, and a node inside a
partition neither sends nor receives. Liveliness is never faulted.
"""

from __future__ import annotations

import asyncio
import collections
import contextlib
import json
import threading
import time
from collections.abc import Callable
from dataclasses import replace
from pathlib import Path
from typing import Any

import zenoh

from swarmshare.protocol.errors import SwarmshareError
from swarmshare.protocol.faults import FaultInjector
from swarmshare.services.config import NetworkConfig

#: Bytes of received samples one subscription may hold for the loop (a setup round's
#: messages from 13 servers are ~40 MB at most).
BACKLOG_BYTES = 256 * 1024 * 1024

#: How long a link may stay too congested to take a blocking sample before Zenoh closes it
#: (Zenoh's default is 5 s): as long as the nodes' own liveness waits for a silent server
#: (``timing.silence_s``, 20 s by default). Round messages block rather than drop, and in a
#: 25-server setup a busy receiver left the router's queue to it full for longer than 5 s:
#: the router closed the link, that node saw every other node's token vanish at once and
#: gave up on them. The price is a hung (not crashed) node: senders of blocking samples to
#: it wait up to this long before its link is closed.
BLOCKED_LINK_CLOSE_S = 20.0

Handler = Callable[[str, bytes], None]
LivenessHandler = Callable[[str, bool], None]


def zenoh_config(net: NetworkConfig, *, mode: str | None = None) -> zenoh.Config:
    """A Zenoh session config from our network section."""
    config = zenoh.Config()
    config.insert_json5("mode", json.dumps(mode or net.mode))
    config.insert_json5("scouting/multicast/enabled", json.dumps(net.multicast_scouting))
    config.insert_json5("connect/endpoints", json.dumps(list(net.connect)))
    config.insert_json5("listen/endpoints", json.dumps(list(net.listen)))
    _patient_links(config)
    if net.tls is not None:
        tls: dict[str, Any] = {"root_ca_certificate": str(net.tls.root_ca)}
        if net.tls.cert is not None and net.tls.key is not None:
            tls.update(
                {
                    "connect_certificate": str(net.tls.cert),
                    "connect_private_key": str(net.tls.key),
                    "listen_certificate": str(net.tls.cert),
                    "listen_private_key": str(net.tls.key),
                    "enable_mtls": True,
                }
            )
        config.insert_json5("transport/link/tls", json.dumps(tls))
    return config


def router_config(listen: list[str], *, config_file: Path | None = None) -> zenoh.Config:
    """Config of a router listening on ``listen`` (or loaded from a Zenoh JSON5 file)."""
    config = zenoh.Config.from_file(str(config_file)) if config_file else zenoh.Config()
    config.insert_json5("mode", json.dumps("router"))
    config.insert_json5("scouting/multicast/enabled", "false")
    if listen:
        config.insert_json5("listen/endpoints", json.dumps(listen))
    if config_file is None:
        _patient_links(config)
    return config


def _patient_links(config: zenoh.Config) -> None:
    """Close a congested link only after :data:`BLOCKED_LINK_CLOSE_S`."""
    config.insert_json5(
        "transport/link/tx/queue/congestion_control/block/wait_before_close",
        json.dumps(int(BLOCKED_LINK_CLOSE_S * 1e6)),  # microseconds
    )


class JoinError(SwarmshareError):
    """This process could not join Zenoh: no router answered at the configured endpoints, or
    the TLS handshake failed (a certificate the other side does not accept)."""


class Router:
    """A Zenoh router hosted in this process (no ``zenohd`` binary exists here)."""

    def __init__(self, config: zenoh.Config) -> None:
        self._session = zenoh.open(config)

    def close(self) -> None:
        """Stop routing."""
        self._session.close()


class Transport:
    """Publish, subscribe and liveliness on one Zenoh session, delivering on ``loop``.

    Parameters
    ----------
    net:
        How to join Zenoh.
    loop:
        The loop that handlers run on.
    faults:
        Injected faults, or ``None`` for none; ``faults.counts`` says what was injected.
    epoch_unix_s:
        Start of the fault clock (Unix time) that partition windows count from; ``None``
        for the moment the transport opens.
    """

    def __init__(
        self,
        net: NetworkConfig,
        loop: asyncio.AbstractEventLoop,
        *,
        faults: FaultInjector | None = None,
        epoch_unix_s: float | None = None,
        backlog_bytes: int = BACKLOG_BYTES,
    ) -> None:
        self._loop = loop
        self._backlog_bytes = backlog_bytes
        try:
            self._session = zenoh.open(zenoh_config(net))
        except zenoh.ZError as error:
            where = ", ".join(net.connect) or "(no endpoint)"
            raise JoinError(f"cannot join Zenoh through {where}: {error}") from None
        self._publishers: dict[str, Any] = {}
        self._keep: list[Any] = []  # subscribers and tokens live as long as the transport
        self.faults = faults if faults is not None and faults.active else None
        self._epoch_unix_s = time.time() if epoch_unix_s is None else epoch_unix_s
        self._closed = False
        self._queue: collections.deque[tuple[Callable[..., None], tuple[object, ...]]] = (
            collections.deque()
        )
        self._queue_lock = threading.Lock()
        self.bytes_sent = 0
        self.messages_sent = 0
        self.dropped = 0  # samples refused because their subscription's backlog was full

    def fault_time_s(self) -> float:
        """Seconds on the fault clock."""
        return time.time() - self._epoch_unix_s

    def declare(self, key: str, *, block: bool = True) -> Any:
        """The publisher of ``key``, declared on first use (later calls return it as
        declared). Declaring the keys a node will publish on before its mission starts keeps
        the routes' setup out of the first steps.

        ``block``: under congestion the sample waits for room rather than being dropped
        (Zenoh's default). Round messages block: a lost one costs its round a
        retransmission request (:class:`protocol.rounds.Request`). Per-step
        samples do not: a blocked sample holds up the router's forwarding to *everyone*
        while one subscriber is slow (a stalled server stalled the whole mission), and a
        step's sample is worthless to a node that cannot take it in time anyway.
        """
        publisher = self._publishers.get(key)
        if publisher is None:
            congestion = zenoh.CongestionControl.BLOCK if block else zenoh.CongestionControl.DROP
            publisher = self._session.declare_publisher(key, congestion_control=congestion)
            self._publishers[key] = publisher
        return publisher

    def put(self, key: str, data: bytes) -> None:
        """Publish ``data`` on ``key`` (nothing once closed: a handler still queued on the
        loop when the node stopped may answer what it read)."""
        if self._closed:
            return
        if self.faults is not None and not self.faults.on_send(self.fault_time_s()):
            return
        self.declare(key).put(data)
        self.bytes_sent += len(data)
        self.messages_sent += 1

    def subscribe(self, key_expr: str, handler: Handler) -> None:
        """Call ``handler(key, payload)`` on the loop for every sample matching ``key_expr``.

        Samples waiting for the loop are bounded (``backlog_bytes`` per subscription):
        past it they are dropped and counted in :attr:`dropped`, so a flood (anyone on the
        router may publish) cannot grow this process's memory faster than it reads.
        """
        deliver = handler if self.faults is None else self._faulty(handler, self.faults)
        backlog = [0]
        lock = threading.Lock()

        def release(key: str, data: bytes) -> None:
            with lock:
                backlog[0] -= len(data)
            deliver(key, data)

        def on_sample(sample: Any) -> None:
            data = sample.payload.to_bytes()
            with lock:
                if backlog[0] + len(data) > self._backlog_bytes:
                    self.dropped += 1
                    return
                backlog[0] += len(data)
            self._hand_over(release, str(sample.key_expr), data)

        self._keep.append(self._session.declare_subscriber(key_expr, on_sample))

    def _faulty(self, handler: Handler, faults: FaultInjector) -> Handler:
        """``handler`` behind ``faults`` (runs on the loop, never on Zenoh's threads)."""

        def arrive(key: str, data: bytes) -> None:
            for delay_s in faults.on_receive(key, self.fault_time_s()):
                if delay_s > 0.0:
                    self._loop.call_later(delay_s, self._deliver, handler, key, data)
                else:  # call_soon keeps undelayed samples in arrival order
                    self._loop.call_soon(self._deliver, handler, key, data)

        return arrive

    def _deliver(self, handler: Callable[..., None], *args: object) -> None:
        if not self._closed:  # what is still queued at close() is lost with the session
            handler(*args)

    def declare_token(self, key: str) -> None:
        """Announce this node as alive under ``key`` until the transport closes."""
        self._keep.append(self._session.liveliness().declare_token(key))

    def watch_liveliness(self, key_expr: str, handler: LivenessHandler) -> None:
        """Call ``handler(key, alive)`` on the loop as tokens under ``key_expr`` come and go."""

        def on_sample(sample: Any) -> None:
            alive = sample.kind == zenoh.SampleKind.PUT
            self._hand_over(handler, str(sample.key_expr), alive)

        subscriber = self._session.liveliness().declare_subscriber(
            key_expr, on_sample, history=True
        )
        self._keep.append(subscriber)

    def _hand_over(self, handler: Callable[..., None], *args: object) -> None:
        """Queue ``handler(*args)`` for the loop (from a Zenoh thread); wake the loop only
        if nothing was queued yet."""
        with self._queue_lock:
            self._queue.append((handler, args))
            if len(self._queue) > 1:
                return
        with contextlib.suppress(RuntimeError):  # the loop is closing: shutting down
            self._loop.call_soon_threadsafe(self._drain)

    def _drain(self) -> None:
        """Run everything queued for the loop, in arrival order, as one batch."""
        with self._queue_lock:
            batch, self._queue = self._queue, collections.deque()
        for handler, args in batch:
            try:
                self._deliver(handler, *args)
            except Exception as error:  # as the loop treats a failed callback: say, go on
                self._loop.call_exception_handler(
                    {"message": f"handler {handler!r} failed", "exception": error}
                )

    def close(self) -> None:
        """Undeclare everything, drop samples still held back, and close the session."""
        self._closed = True
        for item in self._keep:
            item.undeclare()
        self._keep.clear()
        for publisher in self._publishers.values():
            publisher.undeclare()
        self._publishers.clear()
        self._session.close()


def sample_cost(
    net: NetworkConfig, port: int, *, messages: int = 2000, size: int = 2048
) -> dict[str, Any]:
    """What one Zenoh sample costs, with a router and two client sessions in this process:
    a burst of ``messages`` samples of ``size`` bytes (throughput: the cost amortised over
    full batches), and ping-pong (one sample in flight, each received by a callback that
    wakes another thread, as a node's callbacks hand samples to its loop). CPU time is the
    whole process's (every Zenoh thread). The router listens on ``tcp/127.0.0.1:port``;
    ``net`` says how the two sessions join it (its endpoints are replaced by that one)."""
    endpoint = f"tcp/127.0.0.1:{port}"
    router = Router(router_config([endpoint]))
    one, two = (
        zenoh.open(zenoh_config(replace(net, connect=(endpoint,), listen=()))) for _ in range(2)
    )
    got = [0]
    burst_done, ping_seen, pong_seen = threading.Event(), threading.Event(), threading.Event()
    stop = threading.Event()

    def on_burst(_: Any) -> None:
        got[0] += 1
        if got[0] == messages:
            burst_done.set()

    def responder(back: Any) -> None:  # answers each ping off the callback thread
        while ping_seen.wait() and not stop.is_set():
            ping_seen.clear()
            back.put(b"pong")

    keep = [
        two.declare_subscriber("bench/burst", on_burst),
        two.declare_subscriber("bench/ping", lambda _: ping_seen.set()),
        one.declare_subscriber("bench/pong", lambda _: pong_seen.set()),
    ]
    thread = threading.Thread(target=responder, args=(two.declare_publisher("bench/pong"),))
    thread.start()
    try:
        burst, ping = one.declare_publisher("bench/burst"), one.declare_publisher("bench/ping")
        time.sleep(0.5)  # let the routes settle
        data = bytes(size)
        wall, cpu = time.perf_counter(), time.process_time()
        for _ in range(messages):
            burst.put(data)
        received = burst_done.wait(30.0)
        burst_cost = (time.perf_counter() - wall, time.process_time() - cpu)
        trips = messages // 10
        wall, cpu = time.perf_counter(), time.process_time()
        for _ in range(trips):
            pong_seen.clear()
            ping.put(data)
            received = pong_seen.wait(5.0) and received
        trip_cost = (time.perf_counter() - wall, time.process_time() - cpu)
    finally:
        stop.set()
        ping_seen.set()
        thread.join()
        del keep
        one.close()
        two.close()
        router.close()
    return {
        "bytes": size,
        "all_received": received,
        "burst_cpu_us_per_sample": burst_cost[1] / messages * 1e6,
        "burst_wall_us_per_sample": burst_cost[0] / messages * 1e6,
        "ping_pong_cpu_us_per_sample": trip_cost[1] / (2 * trips) * 1e6,
        "ping_pong_wall_us_per_sample": trip_cost[0] / (2 * trips) * 1e6,
    }
