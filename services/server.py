"""``swarmshare server --id J``: one computing server.

It never sees a plaintext state. Each step it collects the agents' encrypted state shares,
predicts silent agents in the share domain (the agents' fallback closed loop is public and
affine, so it runs on a share), computes every agent's output share locally from its share
of the gain matrix, and sends each agent its share encrypted for that agent alone.
Interactive work (the gain computation on shares, Beaver triples, zero masks) runs as round
programs of :mod:`protocol.rounds` over Zenoh.

A server that restarts into a running mission rejoins without a restart of the others: it
gets its shares of the gains and of the current zero masks back from them
(:mod:`services.rejoin`), then serves again (:meth:`Server.rejoin`).
"""

from __future__ import annotations

import asyncio
import enum
import math
import os
import time
from collections.abc import Generator, Mapping, Sequence
from pathlib import Path
from typing import Any

import numpy as np
from numpy.typing import NDArray

from protocol.arithmetic import Context, Triple, deal_zero, generate_triples
from protocol.control import (
    INPUT,
    STATE,
    Model,
    Scales,
    secure_plan_gains,
)
from protocol.errors import QuorumLost, RemoteError, SwarmshareError, WrongType
from protocol.exact import DoubleDouble
from protocol.messages import Input
from protocol.recovery import Share
from protocol.rng import ChaChaGaussian
from protocol.rounds import (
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
from protocol.separation import Separation
from protocol.settings import gain_triple_shapes, zero_mask_scale
from protocol.wire import Payload, expect_array, expect_meta
from services.config import Config
from services.messaging import Tokens
from services.mission import public_gain
from services.node import SETUP_LOST_S, Node, StartupError, private_files, too_few_servers
from services.rejoin import TAGS as RECOVERY_TAGS
from services.rejoin import Recovery, RecoveryFailed, RejoinError, mask_block
from services.steps import Arrival, Steps
from services.topics import AGENT_BASE, agent_name, node_of, server_name, server_party

FloatArray = NDArray[np.float64]

#: Steps of zero masks dealt per round program.
MASK_BLOCK = 64
#: A round's payloads go out in messages of at most this many bytes of arrays (the codec
#: refuses messages over 4 MiB).
ROUND_MESSAGE_BYTES = 3 * 1024 * 1024
#: Triples are made in batches of at most this many bytes of shares per recipient.
TRIPLE_CHUNK_BYTES = 96 * 1024  # x2 for the double-double re-sharing round
TRIPLE_CHUNK_COUNT = 30  # two arrays each, within the codec's 64 arrays a message
#: How long a server waits for every other server to be up before its setup.
LIVE_VIEW_GRACE_S = 20.0
#: Round deadline of setup programs (servers finish loading seconds apart).
SETUP_ROUND_TIMEOUT_S = 60.0
#: How many times within ``timing.silence_s`` a server tells the others it is up (each a
#: message to every other server: at 1 per second they cost a 13-server real-time mission
#: a third of its secure steps in two runs here, at 1 per 5 s nothing measurable).
HEARTBEATS_PER_SILENCE = 4
#: The tag of that message.
HEARTBEAT = "heartbeat"
#: How long a server lets the live view settle before it computes the gains again without
#: the servers that went down during an attempt (crashes are seen a few ms apart).
LIVE_SETTLE_S = 1.0
#: How long a round of a zero-mask deal waits for every live server. A block is dealt a
#: block (6.4 s) before it is used, and its three rounds wait for every server, which on a
#: busy machine start the deal up to several steps apart (with the step deadline of 0.5 s,
#: early starters gave up on the check round before late ones reached it).
MASK_ROUND_TIMEOUT_S = 2.0
#: How long a round waits for a live server's message before asking it to send it again
#: (then at doubling intervals, :class:`protocol.rounds.Machine`): a few times the ~5 ms an
#: all-to-all round takes, so a lost message costs tens of milliseconds, not the deadline.
ROUND_RESEND_S = 0.05
#: How long a starting server looks for ready servers (a running mission) before its setup.
REJOIN_PROBE_S = 1.5
#: A rejoining server announces itself live only at a step at least this far into a block
#: (the block's and the next one's masks are dealt by then) and this far from its end (so
#: every server sees it live before the next deal freezes the dealer set).
REJOIN_AFTER_BLOCK_START_STEPS = 2
REJOIN_BEFORE_BLOCK_END_STEPS = 12


class Phase(enum.Enum):
    """Where a server is in its life; :data:`NEXT` says where it may go from each."""

    STARTING = "starting"  #: looking for a running mission, waiting for the model
    SETTING_UP = "setting_up"  #: computing the gains and the first masks with the others
    REJOINING = "rejoining"  #: recovering its shares from the others (a restart)
    SERVING = "serving"  #: answering every step


NEXT: dict[Phase, frozenset[Phase]] = {
    Phase.STARTING: frozenset({Phase.SETTING_UP, Phase.REJOINING, Phase.SERVING}),
    Phase.SETTING_UP: frozenset({Phase.SERVING}),
    Phase.REJOINING: frozenset({Phase.SERVING}),
    Phase.SERVING: frozenset(),
}


class Server:
    """One server process's state and event handlers."""

    def __init__(self, cfg: Config, index: int) -> None:
        self.cfg = cfg
        self.j = index
        self.n = cfg.protocol.servers
        self.agents = cfg.mission.agents
        self.node = Node(cfg, server_name(index))
        self.steps = Steps(cfg, self.node.counters)
        self.formation = self.steps.formation
        self.scales = Scales.nominal(self.formation)
        self.settings = cfg.protocol.settings(self.scales)
        # One context per kind of program: gains, triples and zero-mask deals run
        # concurrently, and each kind's record of liars (which leaves them out of its
        # canonical sets) must change only between its own rounds, alike on every server.
        self.ctx, self.triple_ctx, self.mask_ctx = (
            Context(
                index, cfg.protocol.scheme(), ChaChaGaussian(os.urandom(32)), cfg.protocol.noise()
            )
            for _ in range(3)
        )
        self.machine = Machine(
            index,
            self.n,
            round_timeout_s=cfg.timing.round_timeout_s,
            window_steps=64,
            resend_after_s=ROUND_RESEND_S,
        )
        self.queue: asyncio.Queue[int] = asyncio.Queue()
        self.futures: dict[tuple[str, int], asyncio.Future[Any]] = {}
        self.model_parts: dict[int, dict[str, FloatArray]] = {}
        self.model_ready = asyncio.Event()
        self.public_gain = public_gain(cfg) if cfg.protocol.privacy == "state" else None
        self.gain_share: DoubleDouble | None = None
        #: The servers the gains were computed by, when too few (2t + 1) for the re-sharings
        #: to be checked: such gains are never handed on to a restarted server, so outputs
        #: made from them never gain the redundancy that would let agents fly them.
        self.unchecked_by: frozenset[int] | None = None
        self.mask_deals: dict[int, asyncio.Future[DoubleDouble]] = {}
        self.failed_mask_blocks: set[int] = set()
        # Rejoining (services.rejoin): blocks before this one were dealt without this server.
        self.first_dealt_block = 0
        others = {server_name(k) for k in range(self.n) if k != index}
        self.ready_tokens = Tokens(self.node.endpoint, "ready", others.__contains__)
        self.live_declared = False
        self.phase = Phase.STARTING
        self.rejoined = False  # it went through Phase.REJOINING (reported in its result)
        self.recovery = Recovery(
            self.node,
            index,
            self.ctx.scheme,
            shapes=self.item_shape,
            degrees=self.item_degree,
            scales=self.item_scale,
            holding=self.holding,
        )
        self.triple_batches: dict[int, asyncio.Task[list[Triple]]] = {}
        self.live_servers: set[int] = {index}  # token declared and heard from lately
        self.live_tokens = Tokens(self.node.endpoint, "live", others.__contains__)
        self.heard: dict[int, float] = {}  # when each server last sent something genuine
        self.rounds = 0
        self.setup_rounds = 0
        # At speed "max" nothing is due at a wall-clock time: agents are paced by their
        # controls, so wait long enough to absorb scheduling jitter on a loaded machine.
        timing = cfg.timing
        self.input_wait_s = (
            timing.input_wait_s if timing.speed is not None else timing.max_wait_s / 2
        )
        self.steps_served = 0
        # Analysis only (files.record_inputs): every input share received, by (agent, step).
        self.recorded: dict[tuple[int, int], dict[str, FloatArray]] | None = (
            {} if index in cfg.files.record_inputs else None
        )

    # -- wiring --------------------------------------------------------------------------

    async def run(self) -> None:
        """Set up, serve steps until asked to stop, write the result file."""
        node, topics = self.node, self.node.topics
        node.install_signal_handlers()
        node.transport.subscribe(topics.all("in"), self.on_agent_sample)
        node.transport.subscribe(topics.all("round"), self.on_round_sample)
        node.greeted = self.on_heard
        node.start_greeting()
        node.watch_tokens(self.live_tokens, then=self.refresh_live)
        node.watch_tokens(self.ready_tokens)
        node.transport.declare(topics.outputs(node.name), block=False)
        node.transport.declare(topics.rounds(node.name), block=True)
        poller = asyncio.create_task(self.poll_forever())
        beat = asyncio.create_task(self.heartbeat_forever())
        worker = asyncio.create_task(self.serve_steps())
        setup = asyncio.create_task(self.setup())
        stopped = asyncio.create_task(node.stopping.wait())
        try:
            await asyncio.wait({setup, stopped}, return_when=asyncio.FIRST_COMPLETED)
            if setup.done():
                setup.result()  # raises what the setup raised
                if self.phase is not Phase.SERVING:
                    self.enter(Phase.SERVING)
                node.mark_setup_done()
                self.setup_rounds = self.rounds
                node.transport.declare_token(node.token("ready"))
                node.log("ready", privacy=self.cfg.protocol.privacy)
                await stopped
        finally:
            for task in (poller, beat, worker, setup, stopped):
                task.cancel()
            if self.recorded is not None:
                write_inputs(self.cfg.files.out_dir / "nodes", node.name, self.recorded)
            node.write_result(
                {
                    "steps_served": self.steps_served,
                    "rounds": self.rounds,
                    "setup_rounds": self.setup_rounds,
                    "wrong_servers": sorted(self.liars()),
                    "rejoined": self.rejoined,
                    "gains_unchecked_by": None
                    if self.unchecked_by is None
                    else sorted(self.unchecked_by),
                }
            )
            node.log("stopped", steps=self.steps_served)
            node.close()

    async def setup(self) -> None:
        """Compute the gains (``model`` privacy: on shares, once the model has arrived), or
        rejoin a running mission.

        A server that finds t + 1 other servers already ready when it starts, or while it
        waits for the model, is rejoining: the agents sent the model long ago.

        Raises
        ------
        StartupError
            If fewer than 2t + 1 servers (the fewest the gains can be computed by) are up
            for :data:`SETUP_LOST_S` while it waits for the model.
        """
        if self.cfg.protocol.privacy == "state":
            self.declare_live()  # no long-lived secret: a restarted server just serves
            return
        if await self.probe_rejoin():
            await self.rejoin()
            return
        self.declare_live()
        lost_since: float | None = None
        while not self.model_ready.is_set():
            if self.others_ready():
                self.node.log("late_start", ready=len(self.ready_servers))
                await self.rejoin()
                return
            now = time.monotonic()
            if len(self.live_servers) >= self.fewest:
                lost_since = None
            elif lost_since is None:
                lost_since = now
            elif now - lost_since >= SETUP_LOST_S:
                raise self.too_few_up(f"for {SETUP_LOST_S:.0f} s")
            await asyncio.sleep(0.05)
        self.node.log("model_received")
        self.enter(Phase.SETTING_UP)
        # Canonical dealer and combiner sets come from the live view; start from a full
        # one so every server picks the same sets (a server that never came up is left out
        # by all of them once the grace time has passed).
        deadline = time.monotonic() + LIVE_VIEW_GRACE_S
        while len(self.live_servers) < self.n and time.monotonic() < deadline:
            await asyncio.sleep(0.05)
        if self.cfg.protocol.riccati == "cached":
            self.gain_share = await self.setup_gains()
        elif self.cfg.protocol.mult == "beaver":
            self.triple_batches[0] = self.node.loop.create_task(self._make_triples(0, True))
        try:
            await self.ensure_masks(0, setup=True)
        except SwarmshareError as error:
            # as during the mission: the block's steps go without outputs, the next block is
            # dealt afresh (a Byzantine test server serves anyway)
            self.node.log("masks_failed", block=0, error=str(error))
            self.failed_mask_blocks.add(0)

    @property
    def fewest(self) -> int:
        """The fewest servers the gains can be computed by and answers decoded from."""
        return 2 * self.cfg.protocol.threshold + 1

    def too_few_up(self, how_long: str) -> StartupError:
        """The error of a setup that fewer than :attr:`fewest` servers are up for."""
        return too_few_servers(self.fewest, self.n, self.live_servers, how_long)

    # -- rejoining -----------------------------------------------------------------------

    def enter(self, phase: Phase) -> None:
        """Move to ``phase`` (logged); a move :data:`NEXT` does not allow is a bug."""
        if phase not in NEXT[self.phase]:
            raise RuntimeError(f"server phase {self.phase.value} cannot go to {phase.value}")
        self.node.log("phase", was=self.phase.value, now=phase.value)
        self.phase = phase

    def declare_live(self) -> None:
        """Announce this server as up (once)."""
        if not self.live_declared:
            self.node.transport.declare_token(self.node.token("live"))
            self.live_declared = True

    def others_ready(self) -> bool:
        """Whether t + 1 other servers finished their setup (a mission is running)."""
        return len(self.ready_servers) >= self.cfg.protocol.threshold + 1

    async def probe_rejoin(self) -> bool:
        """Look :data:`REJOIN_PROBE_S` for a running mission (ready tokens have history)."""
        deadline = time.monotonic() + REJOIN_PROBE_S
        while time.monotonic() < deadline and not self.node.stopping.is_set():
            if self.others_ready():
                return True
            await asyncio.sleep(0.05)
        return False

    async def rejoin(self) -> None:
        """Recover this server's shares from the others and serve again.

        1. Its share of G from ready servers: helper sets of t + 1 with no helper in common
           must agree (no live token yet: nobody waits for it).
        2. At a step early in a mask block, it announces itself live, so the next deal (at
           the next block's start, for the block after it) includes it.
        3. Its shares of this block's and the next block's zero masks, dealt before it was
           back, checked as the gain share is (a group of helper sets with no helper in
           common must agree). Without them it stays silent until the first block dealt
           with it (an output without its mask would reveal G_j x_j to the agent).

        Raises
        ------
        RejoinError
            With ``riccati = "per-step"``, whose gain computations need the model shares and
            triples made with the others every step.
        RecoveryFailed
            If the gain shares could not be recovered.
        """
        protocol = self.cfg.protocol
        if protocol.riccati == "per-step":
            raise RejoinError(
                "riccati = 'per-step' recomputes the gains with the others every step, which "
                "a restarted server cannot join; restart the mission"
            )
        started = time.monotonic()
        self.enter(Phase.REJOINING)
        self.rejoined = True
        self.node.log("rejoining", ready=sorted(self.ready_servers))
        announced = self.announced_servers
        shares, helpers = await self.recovery.recover_checked(
            ["gain"], candidates=self.helpers, announced=announced, unchecked=True
        )
        self.gain_share = shares["gain"]
        self.node.log("gain_recovered", helpers=list(helpers))
        step = await self.rejoin_step()
        if step is None:
            return  # asked to stop
        block = step // MASK_BLOCK
        self.first_dealt_block = block + 2
        self.declare_live()
        self.enter(Phase.SERVING)  # its gain share is back: it serves and helps others
        recovered = []
        for b in (block, block + 1):  # one request a block: a failed deal costs only its own
            if len(self.helpers()) < 2 * protocol.threshold + 1:
                break
            try:
                masks, helpers = await self.recovery.recover_checked(
                    [f"zero.{b}"], candidates=self.helpers, announced=announced, unchecked=False
                )
            except RecoveryFailed as error:
                self.node.log("masks_not_recovered", block=b, error=str(error))
                continue
            done: asyncio.Future[DoubleDouble] = self.node.loop.create_future()
            done.set_result(masks[f"zero.{b}"])
            self.mask_deals[b] = done
            recovered.append(b)
            self.node.log("masks_recovered", block=b, helpers=list(helpers))
        self.node.log(
            "recovered",
            seconds=round(time.monotonic() - started, 3),
            at_step=step,
            mask_blocks=recovered,
            first_dealt_block=self.first_dealt_block,
        )

    async def rejoin_step(self) -> int | None:
        """The newest input step once it is early enough in its mask block (see
        :data:`REJOIN_AFTER_BLOCK_START_STEPS`); None if asked to stop meanwhile."""
        low, high = REJOIN_AFTER_BLOCK_START_STEPS, MASK_BLOCK - REJOIN_BEFORE_BLOCK_END_STEPS
        while not self.node.stopping.is_set():
            step = self.steps.latest_step
            if step >= 0 and low <= step % MASK_BLOCK <= high:
                return step
            await asyncio.sleep(0.01)
        return None

    def announced_servers(self) -> int:
        """How many other servers announced themselves ready (their sessions may not be
        confirmed yet: they may soon be helpers)."""
        return len(self.ready_tokens.held)

    def helpers(self) -> list[int]:
        """Servers that may help recover: ready and live, not this one."""
        return sorted((self.ready_servers & self.live_servers) - {self.j})

    def _parties(self, tokens: Tokens) -> set[int]:
        parties = (server_party(name, self.n) for name in tokens.current())
        return {p for p in parties if p is not None}

    @property
    def ready_servers(self) -> set[int]:
        """Other servers that finished their setup and are up in that session."""
        return self._parties(self.ready_tokens)

    @property
    def tokens(self) -> set[int]:
        """This server and the others declaring a live token in their current session (one
        can still be a copy: :meth:`refresh_live`)."""
        return self._parties(self.live_tokens) | {self.j}

    def item_shape(self, item: str) -> tuple[int, ...]:
        """Public shape of a recoverable share: the plan gain (2N D, 4N (Np + D)) or a mask
        block."""
        n, plan = self.agents, self.formation.plan_steps
        if item == "gain":
            return (INPUT * n * plan, STATE * n * (self.formation.horizon + plan))
        return (MASK_BLOCK, INPUT * n * plan)

    def item_degree(self, item: str) -> int | None:
        """Sharing degree of a recoverable item (None: not one)."""
        t = self.cfg.protocol.threshold
        if item == "gain":
            return t
        return 2 * t if mask_block(item) is not None else None

    def item_scale(self, item: str) -> float:
        """Public coefficient scale of an item's sharing (sets the recovery masks)."""
        if item == "gain":
            return self.settings.noise.share_ratio * self.scales["g"]
        dealers = self.cfg.protocol.threshold + 1  # a mask is the sum of their sharings
        return zero_mask_scale(self.settings, self.scales) * float(np.sqrt(dealers))

    async def holding(self, item: str) -> Share | str:
        """This server's share of a recoverable item, or why it cannot give it."""
        if self.phase is not Phase.SERVING:
            return "not serving yet"
        if item == "gain":
            if self.cfg.protocol.riccati != "cached" or self.gain_share is None:
                return "no long-lived gain share (riccati is not 'cached')"
            if self.unchecked_by is not None:
                return (
                    f"the gains were computed by only {len(self.unchecked_by)} servers "
                    f"{sorted(self.unchecked_by)}, without redundancy to check them"
                )
            return self.helping(self.gain_share)
        block = mask_block(item)
        deal = None if block is None else self.mask_deals.get(block)
        if deal is None:
            return f"holds no masks of block {block}"
        try:
            masks = await asyncio.wait_for(asyncio.shield(deal), REJOIN_PROBE_S)
        except TimeoutError:
            return f"masks of block {block} not dealt yet"
        except SwarmshareError as error:
            return f"masks of block {block} failed: {error}"
        return self.helping(masks)

    # -- what a Byzantine test server changes (services.byzantine): honest here -------------

    def helping(self, share: DoubleDouble) -> DoubleDouble:
        """The share this server answers a recovery with: its own."""
        return share

    def sending(
        self, tag: str, recipient: int, arrays: dict[str, FloatArray]
    ) -> dict[str, FloatArray]:
        """A round message's arrays as sent: as the program made them."""
        return arrays

    def answering(self, arrays: list[dict[str, NDArray[Any]]]) -> list[dict[str, NDArray[Any]]]:
        """The agents' answers as sent: as computed."""
        return arrays

    def without_gains(self, error: SwarmshareError) -> DoubleDouble | None:
        """The gain share to serve with when the gain computation failed: none (it fails)."""
        return None

    def without_mask(self) -> DoubleDouble | None:
        """The mask to serve with when a step has none: none (no output goes without one)."""
        return None

    def on_heard(self, party: int) -> None:
        """A genuine message from ``party`` (a round message or a greeting): it is up."""
        if party >= AGENT_BASE:
            return
        self.heard[party] = time.monotonic()
        if party not in self.live_servers and party in self.tokens:
            self.refresh_live()

    def refresh_live(self, *, prune: bool = False) -> None:
        """The live view: servers with a live token heard from within ``timing.silence_s``.
        A token alone counts for nothing: a copy of a genuine one (anyone on a plain-TCP
        router can declare it) outlives its crashed server. Only with ``prune`` does
        silence remove a server (the caller's loop is running on time, so what arrived has
        been read); rounds stop waiting for the dead."""
        now = time.monotonic()
        silence = self.cfg.timing.silence_s
        tokens = self.tokens
        heard = {j for j in tokens if now - self.heard.get(j, -math.inf) <= silence}
        live = heard | {self.j} if prune else heard | (self.live_servers & tokens)
        if live == self.live_servers:
            return
        for j in sorted(self.live_servers - live):
            if j in tokens:
                self.node.counters["silent_with_token"] += 1
                self.node.log("silent", server=server_name(j), seconds=silence)
        changed = sorted(live ^ self.live_servers)
        self.live_servers = live
        self.emit(self.machine.set_live(live))
        self.node.log("liveliness", changed=[server_name(j) for j in changed], live=len(live))

    async def heartbeat_forever(self) -> None:
        """Tell the other servers this one is up (a sealed, empty round message,
        :data:`HEARTBEATS_PER_SILENCE` times per ``timing.silence_s``), and drop those not
        heard from for that long, during the setup too (a copy of a crashed server's token
        would hold its rounds until their deadline, attempt after attempt). Not in a pass
        that comes late: this loop was busy, what arrived meanwhile may not be read yet."""
        others = [server_name(k) for k in range(self.n) if k != self.j]
        payloads = dict.fromkeys(others, Payload(meta={"tag": HEARTBEAT}))
        topic = self.node.topics.rounds(self.node.name)
        every = self.cfg.timing.silence_s / HEARTBEATS_PER_SILENCE
        due = time.monotonic()
        while True:
            data = self.node.endpoint.seal("round", step=0, round=0, payloads=payloads)
            self.node.send(topic, data)
            due += every
            await asyncio.sleep(max(0.0, due - time.monotonic()))
            late = time.monotonic() - due > every / 2
            self.refresh_live(prune=not late)
            due = max(due, time.monotonic())

    # -- round programs over Zenoh -----------------------------------------------------------

    def on_round_sample(self, key: str, data: bytes) -> None:
        got = self.node.open(data)
        if got is None:
            return
        env, payload = got.envelope, got.payload
        if env.kind != "round" or env.sender >= AGENT_BASE:
            self.node.counters["unexpected"] += 1
            return
        self.on_heard(env.sender)
        if payload.meta.get("tag") == HEARTBEAT:
            return
        recovering = payload.meta.get("tag")
        if isinstance(recovering, str) and recovering in RECOVERY_TAGS:
            self.recovery.on_message(env.sender, env.step, recovering, payload)
            return
        try:
            tag, arrays = parse_round(payload)
        except RemoteError:
            self.node.counters["invalid_round"] += 1
            return
        if payload.meta.get("request") is True:  # a retransmission request: no arrays
            resent = self.machine.resend(Request(tag, env.step, env.round, env.sender, self.j))
            self.node.counters["round_resent"] += len(resent.messages)
            self.emit(resent)
            return
        msg = RoundMessage(tag, env.step, env.round, env.sender, self.j, arrays)
        self.emit(self.machine.receive(msg, now=time.monotonic()))

    def emit(self, out: Output) -> None:
        """Send the machine's messages and retransmission requests (one batch per round
        each) and handle its events."""
        groups: dict[tuple[str, int, int], dict[str, Payload]] = {}
        for msg in out.messages:
            group = groups.setdefault((msg.tag, msg.step, msg.round), {})
            arrays = {k: np.asarray(v, dtype=np.float64) for k, v in msg.arrays.items()}
            arrays = self.sending(msg.tag, msg.recipient, arrays)
            group[server_name(msg.recipient)] = Payload(arrays=arrays, meta={"tag": msg.tag})
        requests: dict[tuple[str, int, int], dict[str, Payload]] = {}
        for req in out.requests:
            requests.setdefault((req.tag, req.step, req.round), {})[server_name(req.recipient)] = (
                Payload(arrays={}, meta={"tag": req.tag, "request": True})
            )
            self.node.counters["round_requests"] += 1
        for batches in (groups, requests):
            for (_, step, rnd), payloads in batches.items():
                for part in _split_payloads(payloads, ROUND_MESSAGE_BYTES):
                    data = self.node.endpoint.seal("round", step=step, round=rnd, payloads=part)
                    self.node.send(self.node.topics.rounds(self.node.name), data)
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

    async def run_program(
        self,
        tag: str,
        step: int,
        program: Generator[Exchange, Received, Any],
        *,
        setup: bool = False,
        timeout_s: float | None = None,
    ) -> Any:
        """Run one round program to completion (``setup``: peers may start seconds apart;
        else each round waits ``timeout_s``, by default ``timing.round_timeout_s``)."""
        future: asyncio.Future[Any] = self.node.loop.create_future()
        self.futures[(tag, step)] = future
        timeout = SETUP_ROUND_TIMEOUT_S if setup else timeout_s
        self.emit(self.machine.start(tag, step, program, now=time.monotonic(), timeout_s=timeout))
        return await future

    async def poll_forever(self) -> None:
        """Let round deadlines pass (the machine never reads a clock itself)."""
        while True:
            await asyncio.sleep(0.005)
            self.emit(self.machine.poll(now=time.monotonic()))

    async def compute_gains(self, step: int, *, setup: bool = False) -> DoubleDouble:
        """The gain and plan computation on shares; returns this server's share of the
        plan gain (G when ``control.plan_steps`` is 1).

        The live view that picks canonical sets is frozen for the whole computation, so a
        liveliness change noticed at slightly different moments cannot split the servers.
        """
        self.ctx.live = frozenset(self.live_servers) - self.liars()
        available = self.ctx.available()
        self.unchecked_by = available if len(available) <= self.fewest else None
        if self.unchecked_by is not None:
            self.node.log("gains_unchecked", servers=sorted(available))
        model = self.joint_model()
        if self.cfg.protocol.mult == "beaver":
            batch = self.triple_batches.pop(step, None)
            if batch is None:
                batch = self.node.loop.create_task(self._make_triples(step, setup))
            self.ctx.triples = await batch
            if self.cfg.protocol.riccati == "per-step":
                # top up in the background for the next step while this one computes
                self.triple_batches = {
                    step + 1: self.node.loop.create_task(self._make_triples(step + 1, True))
                }
        started = time.monotonic()
        share: DoubleDouble = await self.run_program(
            "gains",
            step,
            setup=setup,
            program=secure_plan_gains(
                self.ctx,
                self.cfg.protocol.mult,
                model,
                self.formation.horizon,
                self.formation.plan_steps,
                self.scales,
            ),
        )
        self.node.log("gains", step=step, seconds=round(time.monotonic() - started, 3))
        return share

    async def setup_gains(self) -> DoubleDouble:
        """The cached gains, computed again without any server caught re-sharing a wrong
        value (every server catches the same lie, so they all compute again without it) or
        without the servers that went down during an attempt (after :data:`LIVE_SETTLE_S`,
        for every server to see the same ones gone). An attempt needs 2t + 1 servers: at
        most n - t attempts.

        Raises
        ------
        SwarmshareError
            If an attempt failed without naming anybody new or losing a server, or the
            last one failed.
        """
        t = self.cfg.protocol.threshold
        attempts = self.n - t
        for attempt in range(attempts):
            caught = self.liars()
            if len(self.live_servers - caught) < self.fewest:
                raise self.too_few_up("since the last attempt")
            try:
                return await self.compute_gains(attempt, setup=True)
            except SwarmshareError as error:
                instead = self.without_gains(error)
                if instead is not None:
                    return instead
                named = self.liars() - caught
                down = self.ctx.available() - self.live_servers
                lost = isinstance(error, QuorumLost) and bool(down)
                if attempt == attempts - 1 or not (named or lost):
                    raise
                self.node.log(
                    "gains_again", named=sorted(named), down=sorted(down), error=str(error)
                )
                if down:
                    await asyncio.sleep(LIVE_SETTLE_S)
        raise AssertionError("unreachable")

    def liars(self) -> set[int]:
        """Servers this one caught sending a wrong value, in any program."""
        return self.ctx.flagged | self.triple_ctx.flagged | self.mask_ctx.flagged

    async def _make_triples(self, batch: int, setup: bool) -> list[Triple]:
        """One gain computation's worth of triples, made in codec-sized chunks."""
        shapes = gain_triple_shapes(self.formation, self.settings.noise, self.scales)
        triples: list[Triple] = []
        for k, chunk in enumerate(_chunks(shapes, TRIPLE_CHUNK_BYTES)):
            self.triple_ctx.live = frozenset(self.live_servers) - self.liars()
            program = generate_triples(self.triple_ctx, chunk)
            triples.extend(
                await self.run_program("triples", batch * 1000 + k, program, setup=setup)
            )
        return triples

    async def ensure_masks(self, block: int, *, setup: bool = False) -> None:
        """Have zero masks for ``block``, and start dealing the next one in the background."""
        self.start_mask_deals(block, setup=setup)
        await self.mask_deals[block]

    def start_mask_deals(self, block: int, *, setup: bool = False) -> None:
        """Deal ``block`` and ``block + 1`` unless done or dealt before this server rejoined
        (see :attr:`first_dealt_block`); forget blocks before ``block - 1``."""
        for b in (block, block + 1):
            if b not in self.mask_deals and b >= self.first_dealt_block:
                task = self.node.loop.create_task(self._deal_masks(b, setup))
                task.add_done_callback(_seen)
                self.mask_deals[b] = task
        for old in [b for b in self.mask_deals if b < block - 1]:
            del self.mask_deals[old]

    async def step_mask(self, step: int) -> DoubleDouble | None:
        """This server's zero-mask share for ``step``; None without one: a block dealt
        before it rejoined and not recovered, or a failed deal (logged once a block)."""
        block = step // MASK_BLOCK
        self.start_mask_deals(block)
        deal = self.mask_deals.get(block)
        if deal is None:
            return None
        try:
            masks = await deal
        except SwarmshareError as error:
            if block not in self.failed_mask_blocks:
                self.failed_mask_blocks.add(block)
                self.node.log("masks_failed", block=block, error=str(error))
            return None
        hi, lo = masks
        return hi[step % MASK_BLOCK], lo[step % MASK_BLOCK]

    async def _deal_masks(self, block: int, setup: bool) -> DoubleDouble:
        self.mask_ctx.live = frozenset(self.live_servers) - self.liars()
        degree = 2 * self.cfg.protocol.threshold
        scale = zero_mask_scale(self.settings, self.scales)
        _, width = self.item_shape(f"zero.{block}")
        program = deal_zero(self.mask_ctx, (MASK_BLOCK, width), degree=degree, scale=scale)
        masks: DoubleDouble = await self.run_program(
            "zero", block, program, setup=setup, timeout_s=MASK_ROUND_TIMEOUT_S
        )
        return masks

    # -- agents' inputs ------------------------------------------------------------------

    def on_agent_sample(self, key: str, data: bytes) -> None:
        got = self.node.open(data)
        if got is None:
            return
        agent = got.envelope.sender - AGENT_BASE
        if not 0 <= agent < self.agents:
            self.node.counters["unexpected"] += 1
            return
        try:
            if got.envelope.kind == "input":
                self.on_input(agent, got.envelope.step, got.payload)
            elif got.envelope.kind == "model":
                self.on_model(agent, got.payload)
            else:
                self.node.counters["unexpected"] += 1
        except RemoteError as error:
            self.node.counters["invalid_input"] += 1
            self.node.log("invalid_input", sender=node_of(got.envelope.sender), error=str(error))

    def on_input(self, agent: int, step: int, payload: Payload) -> None:
        """Hold one agent's input for ``step`` (:meth:`services.steps.Steps.receive`); serve
        the step once every input is in, or ``input_wait_s`` after the first."""
        received = parse_input(self.cfg, self.steps.separation, step, payload)
        arrival = self.steps.receive(agent, step, received)
        if self.recorded is not None and arrival is not Arrival.FAR:
            self.recorded.setdefault((agent, step), received.arrays())
        if arrival is Arrival.STARTED:
            self.node.loop.call_later(self.input_wait_s, self.step_due, step)
        elif arrival is Arrival.COMPLETE:
            self.step_due(step)

    def step_due(self, step: int) -> None:
        """All inputs are in, or the input deadline passed: queue the step once."""
        if self.steps.close(step):
            self.queue.put_nowait(step)

    def on_model(self, agent: int, payload: Payload) -> None:
        """Model shares of one agent (its A_i, B_i; the owner also Q, R, P_f)."""
        parts = parse_model(self.cfg, agent, payload)
        if agent in self.model_parts:
            return  # agents resend until every server is ready; a repeat is expected
        self.model_parts[agent] = parts
        if len(self.model_parts) == self.agents:
            self.model_ready.set()

    def joint_model(self) -> Model:
        """Shares of the joint model, assembled from the agents' blocks (structure public)."""
        n = self.agents
        a = np.zeros((STATE * n, STATE * n))
        b = np.zeros((STATE * n, INPUT * n))
        for i, parts in self.model_parts.items():
            a[STATE * i : STATE * (i + 1), STATE * i : STATE * (i + 1)] = parts["a"]
            b[STATE * i : STATE * (i + 1), INPUT * i : INPUT * (i + 1)] = parts["b"]
        owner = self.model_parts[self.cfg.mission.owner]
        return Model(a, b, owner["q"], owner["r"], owner["pf"])

    # -- serving steps -------------------------------------------------------------------------

    async def serve_steps(self) -> None:
        """Process queued steps in order."""
        while True:
            step = await self.queue.get()
            if step <= self.steps.done_step:
                continue
            try:
                if await self.serve(step):
                    self.steps.served(step)
            except Exception as error:  # one bad step must not stop the server
                self.node.counters["step_failed"] += 1
                self.node.log("step_failed", step=step, error=repr(error))

    async def serve(self, step: int) -> bool:
        """Compute and send every agent's output share for ``step``.

        Returns False, leaving the step open for late inputs, while some agent has never
        reported (there is nothing to predict it from).
        """
        if self.phase is not Phase.SERVING:
            self.node.counters["steps_before_ready"] += 1
            return True
        basis = self.steps.basis(step)
        if basis is None:
            self.node.counters["step_without_inputs"] += 1
            return False
        mask = None
        if self.cfg.protocol.privacy == "model":
            if self.cfg.protocol.riccati == "per-step":
                # servers reach a step up to an input deadline apart, and the gains
                # take seconds anyway: its rounds wait like setup rounds
                self.gain_share = await self.compute_gains(step, setup=True)
            mask = await self.step_mask(step)
            if mask is None:
                mask = self.without_mask()
            if mask is None:  # never an output without its mask
                self.node.counters["steps_without_mask"] += 1
                return True
        gain = self.public_gain if self.gain_share is None else self.gain_share
        if gain is None:
            raise RuntimeError("no gains: setup did not finish")
        answers = self.steps.answers(step, basis, gain, mask)
        arrays = self.answering([answer.arrays() for answer in answers])
        payloads = {agent_name(i): Payload(arrays=arrays[i]) for i in range(self.agents)}
        data = self.node.endpoint.seal("output", step=step, round=0, payloads=payloads)
        self.node.send(self.node.topics.outputs(self.node.name), data)
        self.steps_served += 1
        if self.rejoined and self.steps_served == 1:
            self.node.log("serving_again", step=step)
        return True


def parse_round(payload: Payload) -> tuple[str, dict[str, FloatArray]]:
    """The tag and arrays of a server's round message (every array float64).

    Raises
    ------
    WireError
        If the tag is missing or not text, or an array is not float64.
    """
    tag = expect_meta(payload, "tag", str)
    for name, array in payload.arrays.items():
        if array.dtype != np.float64:
            raise WrongType(f"arrays.{name}.dtype", f"round arrays are <f8, got {array.dtype.str}")
    return tag, dict(payload.arrays)


def parse_input(cfg: Config, separation: Separation | None, step: int, payload: Payload) -> Input:
    """An agent's input for ``step`` (:class:`protocol.messages.Input`).

    Raises
    ------
    WireError
        If ``step`` is outside the mission, or an array is missing or misshapen.
    """
    if step >= cfg.mission.steps:
        raise WrongType("step", f"{step} is past the mission's last step {cfg.mission.steps - 1}")
    return Input.parse(payload, separation)


def parse_model(cfg: Config, agent: int, payload: Payload) -> dict[str, FloatArray]:
    """An agent's model shares: A_i (4, 4) and B_i (4, 2); the owner's also Q, R and P_f.

    Raises
    ------
    WireError
        If an array is missing or misshapen.
    """
    names = ("a", "b", "q", "r", "pf") if agent == cfg.mission.owner else ("a", "b")
    n4, n2 = STATE * cfg.mission.agents, INPUT * cfg.mission.agents
    shapes = {
        "a": (STATE, STATE),
        "b": (STATE, INPUT),
        "q": (n4, n4),
        "r": (n2, n2),
        "pf": (n4, n4),
    }
    return {k: np.array(expect_array(payload, k, shape=shapes[k])) for k in names}


def write_inputs(
    folder: Path, node: str, recorded: Mapping[tuple[int, int], Mapping[str, FloatArray]]
) -> Path:
    """Save recorded input shares as ``folder/<node>.inputs.npz``: ``agent`` and ``step``
    (K,) int64, and each input array stacked over the K records (``x`` (K, 4), ...)."""
    folder.mkdir(parents=True, exist_ok=True)
    keys = sorted(recorded)
    arrays: dict[str, Any] = {
        "agent": np.array([a for a, _ in keys], dtype=np.int64),
        "step": np.array([k for _, k in keys], dtype=np.int64),
    }
    for name in recorded[keys[0]] if keys else ():
        arrays[name] = np.stack([recorded[key][name] for key in keys])
    path = folder / f"{node}.inputs.npz"
    np.savez(path, **arrays)
    return path


def _split_payloads(payloads: Mapping[str, Payload], budget: int) -> list[dict[str, Payload]]:
    """Recipients' payloads in groups of at most ``budget`` bytes of arrays each (a payload
    larger than that alone): one round's messages stay under the codec's size limit."""
    parts: list[dict[str, Payload]] = [{}]
    used = 0
    for recipient, payload in payloads.items():
        size = sum(np.asarray(a).nbytes for a in payload.arrays.values())
        if parts[-1] and used + size > budget:
            parts.append({})
            used = 0
        parts[-1][recipient] = payload
        used += size
    return parts


def _seen(task: asyncio.Future[DoubleDouble]) -> None:
    """Mark a finished deal's error as retrieved (a block nobody asks for again)."""
    if not task.cancelled():
        task.exception()


def _chunks(
    shapes: Sequence[tuple[tuple[int, ...], tuple[int, ...]]], budget: int
) -> list[list[tuple[tuple[int, ...], tuple[int, ...]]]]:
    """Split triple shapes into batches that fit ``budget`` bytes per recipient and the
    codec's array count."""
    batches: list[list[tuple[tuple[int, ...], tuple[int, ...]]]] = [[]]
    used = 0
    for sa, sb in shapes:
        size = 8 * (int(np.prod(sa)) + int(np.prod(sb)))
        if batches[-1] and (used + size > budget or len(batches[-1]) >= TRIPLE_CHUNK_COUNT):
            batches.append([])
            used = 0
        batches[-1].append((sa, sb))
        used += size
    return batches


def main(cfg: Config, index: int, kind: type[Server] = Server) -> int:
    """Entry point of ``swarmshare server`` (``kind``: a Byzantine test server's class)."""

    private_files()

    async def go() -> None:
        await kind(cfg, index).run()

    asyncio.run(go())
    return 0
