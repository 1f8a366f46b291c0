"""A server's share of the plan gain, computed on shares with the others (``model`` privacy).

The computation is one round program (:func:`protocol.control.secure_plan_gains`) on the
shares of the joint model; with ``mult = "beaver"`` it takes a batch of Beaver triples made
before it (:func:`protocol.multiplication.generate_triples`, in codec-sized chunks). With
``riccati = "cached"`` it runs once, in the setup (:meth:`Gains.setup`, again without any
server caught lying or gone down); with ``"per-step"`` every step, the next step's triples
made while it runs, its masked solve cold every :data:`~protocol.control.COLD_EVERY_STEPS`
steps and refined from that solve's inverse in between (:meth:`Gains.refined_from`).
"""

from __future__ import annotations

import asyncio
import time
from collections.abc import Callable, Sequence

import numpy as np

from swarmshare.protocol.arithmetic import Context, Triple
from swarmshare.protocol.control import (
    COLD_EVERY_STEPS,
    Formation,
    GainShares,
    Scales,
    SharedModel,
    cold_step,
    secure_plan_gains,
)
from swarmshare.protocol.errors import LocalError, QuorumLost, SwarmshareError
from swarmshare.protocol.exact import DoubleDouble
from swarmshare.protocol.multiplication import generate_triples
from swarmshare.protocol.settings import Settings, gain_triple_shapes
from swarmshare.services.nodes.liveness import LiveView
from swarmshare.services.nodes.node import Node, too_few_servers
from swarmshare.services.nodes.round_link import RoundLink

#: Triples are made in batches of at most this many bytes of shares per recipient.
TRIPLE_CHUNK_BYTES = 96 * 1024  # x2 for the double-double re-sharing round
TRIPLE_CHUNK_COUNT = 30  # a few arrays each, far within the codec's Limits.max_arrays
#: How long a server lets the live view settle before it computes the gains again without
#: the servers that went down during an attempt (crashes are seen a few ms apart).
LIVE_SETTLE_S = 1.0

Shapes = Sequence[tuple[tuple[int, ...], tuple[int, ...]]]


class Gains:
    """One server's gain computations (see the module docstring).

    ``live`` is the view of the servers up, ``liars`` gives those caught lying in any program, and
    ``instead`` what to serve with when the setup's computation failed (a Byzantine test
    server's zeros; an honest server's None: the failure stands).
    """

    def __init__(
        self,
        node: Node,
        link: RoundLink,
        ctx: Context,
        triple_ctx: Context,
        *,
        formation: Formation,
        settings: Settings,
        scales: Scales,
        live: LiveView,
        liars: Callable[[], set[int]],
        instead: Callable[[SwarmshareError], DoubleDouble | None],
    ) -> None:
        self.node = node
        self.link = link
        self.ctx = ctx
        self.triple_ctx = triple_ctx
        self.formation = formation
        self.settings = settings
        self.scales = scales
        self.live = live
        self.liars = liars
        self.instead = instead
        protocol = node.cfg.protocol
        self.mult = protocol.mult
        self.per_step = protocol.riccati == "per-step"
        self.n = protocol.servers
        #: The fewest servers the gains can be computed by (2t + 1).
        self.t = protocol.threshold
        self.fewest = 2 * self.t + 1
        #: The servers the gains were computed by, when too few (2t + 1) for the re-sharings
        #: to be checked: such gains are never handed on to a restarted server, so outputs
        #: made from them never gain the redundancy that would let agents fly them.
        self.unchecked_by: frozenset[int] | None = None
        self.triple_batches: dict[int, asyncio.Task[list[Triple]]] = {}
        #: The per-step schedule's last cold solve: its step and this server's share of
        #: the inverse Hessian it found (the model never changes during a mission).
        self.inverse: tuple[int, DoubleDouble] | None = None

    async def setup(self, model: SharedModel) -> DoubleDouble:
        """The cached gains, computed again without any server caught re-sharing a wrong
        value or sending wrong shares in the failed attempt (every server catches the same
        lie, so they all compute again without it; servers that an equivocator made see
        different lies disagree on the next attempt's servers, which then fails: no
        mission, nobody honest named) or
        without the servers that went down during an attempt (after :data:`LIVE_SETTLE_S`,
        for every server to see the same ones gone). An attempt needs 2t + 1 servers: at
        most n - t attempts.

        An attempt is numbered by how many servers are gone or caught when it starts, so
        servers that see the same ones gone run the same attempt however many failed
        attempts each took to see them all (crashes noticed seconds apart on a loaded
        machine take one server two attempts and another one); the number only grows.

        Raises
        ------
        StartupError
            If fewer than 2t + 1 servers are up and honest before an attempt.
        SwarmshareError
            If an attempt failed without naming anybody new or losing a server, or the
            last one failed.
        """
        attempts = self.n - self.t
        attempt = -1
        for tried in range(attempts):
            caught = self.liars()
            available = self.live.servers - caught
            if len(available) < self.fewest:
                raise too_few_servers(
                    self.fewest, self.n, self.live.servers, "since the last attempt"
                )
            attempt = max(attempt + 1, self.n - len(available))
            try:
                return await self.compute(attempt, model, setup=True, whole=True)
            except SwarmshareError as error:
                instead = self.instead(error)
                if instead is not None:
                    return instead
                # The servers this one caught in the failed attempt's openings are its own
                # verdict (see Context.suspects); one that sent everyone wrong shares (a
                # re-sharing of garbage unreadable before its check could name it) is caught
                # alike by all, and every server computes again without it.
                self.ctx.flagged |= self.ctx.suspects
                named = self.liars() - caught
                down = self.ctx.available() - self.live.servers
                lost = isinstance(error, QuorumLost) and bool(down)
                if tried == attempts - 1 or not (named or lost):
                    raise
                self.node.log(
                    "gains_again", named=sorted(named), down=sorted(down), error=str(error)
                )
                if down:
                    await asyncio.sleep(LIVE_SETTLE_S)
        raise AssertionError("unreachable")

    async def compute(
        self, step: int, model: SharedModel, *, setup: bool = False, whole: bool = False
    ) -> DoubleDouble:
        """The gain and plan computation on shares of ``model``; returns this server's share
        of the plan gain (G when ``control.plan_steps`` is 1).

        The live view that picks canonical sets is frozen for the whole computation, so a
        liveliness change noticed at slightly different moments cannot split the servers.
        A ``whole`` computation (a setup attempt) fails as soon as one of those servers is
        down, in whichever round each server is: all give it up alike and meet in the next
        attempt, where a server still waiting in a round the others have left would wait
        for the round deadline.
        """
        self.ctx.live = frozenset(self.live.servers) - self.liars()
        available = self.ctx.available()
        self.unchecked_by = available if len(available) <= self.fewest else None
        if self.unchecked_by is not None:
            self.node.log("gains_unchecked", servers=sorted(available))
        if self.mult == "beaver":
            batch = self.triple_batches.pop(step, None)
            if batch is None:
                batch = self.start_triples(step, setup=setup, whole=whole)
            self.ctx.triples = await batch
            if self.per_step:
                # top up in the background for the next step while this one computes
                self.triple_batches = {step + 1: self.start_triples(step + 1, setup=True)}
        # after the triples: a server that sits this step out still makes the next step's
        # with the others (their programs wait for it)
        inverse = self.refined_from(step) if self.per_step else None
        started = time.monotonic()
        program = secure_plan_gains(
            self.ctx,
            self.mult,
            model,
            self.formation.horizon,
            self.formation.plan_steps,
            self.scales,
            inverse,
        )
        needs = available if whole else None
        shares: GainShares = await self.link.run("gains", step, program, setup=setup, needs=needs)
        if self.per_step and inverse is None:
            self.inverse = (step, shares.inverse)
        seconds = round(time.monotonic() - started, 3)
        self.node.log("gains", step=step, seconds=seconds, cold=inverse is None)
        return shares.plan

    def refined_from(self, step: int) -> DoubleDouble | None:
        """The inverse a per-step computation at ``step`` refines: None at a cold step
        (:func:`protocol.control.cold_step`), else the share of the last cold step's.

        Raises
        ------
        LocalError
            If this server's solve at that cold step failed: every other server refines it,
            so this one sits out until the next cold step.
        """
        cold = cold_step(step)
        if cold == step:
            return None
        if self.inverse is None or self.inverse[0] != cold:
            raise LocalError(
                f"step {step}: no share of the inverse from step {cold} (its cold solve "
                f"failed here); computing again at step {cold + COLD_EVERY_STEPS}"
            )
        return self.inverse[1]

    def start_triples(
        self, batch: int, *, setup: bool, whole: bool = False
    ) -> asyncio.Task[list[Triple]]:
        """Start making the triples of gain computation ``batch`` (kept for it; ``whole``:
        as :meth:`compute`)."""
        task = self.node.loop.create_task(self._make_triples(batch, setup, whole))
        self.triple_batches[batch] = task
        return task

    async def _make_triples(self, batch: int, setup: bool, whole: bool) -> list[Triple]:
        """One gain computation's worth of triples, made in codec-sized chunks."""
        started = time.monotonic()
        shapes = gain_triple_shapes(self.formation, self.settings.noise, self.scales)
        triples: list[Triple] = []
        batches = chunks(shapes, TRIPLE_CHUNK_BYTES)
        for k, chunk in enumerate(batches):
            self.triple_ctx.live = frozenset(self.live.servers) - self.liars()
            program = generate_triples(self.triple_ctx, chunk)
            needs = self.triple_ctx.available() if whole else None
            step = batch * 1000 + k
            triples.extend(await self.link.run("triples", step, program, setup=setup, needs=needs))
        seconds = round(time.monotonic() - started, 3)
        self.node.log("triples", batch=batch, seconds=seconds, chunks=len(batches))
        return triples


def chunks(shapes: Shapes, budget: int) -> list[list[tuple[tuple[int, ...], tuple[int, ...]]]]:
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
