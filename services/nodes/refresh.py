"""A server's share of the plan gain through the refresh epochs (``model`` privacy).

With ``protocol.refresh_every_s`` the mission is cut into epochs of whole mask blocks
(:attr:`protocol.settings.Items.refresh_blocks`), and every server's gain share of epoch e
is its share of epoch e - K plus its share of a fresh sharing of zero of degree t
(:func:`protocol.dealing.deal_zero`: t + 1 canonical dealers, each deal zero at 0 by its
construction and checked for its degree, a dealer whose deal is not of it named and left
out). The
shares are new shares of the same gain, so the outputs are unchanged; the polynomial they
lie on is not, so shares of different epochs do not fit together: a server that leaves (or
is broken into) after epoch e holds shares worthless with those of every later epoch, and
a coalition has to hold t + 1 shares of one epoch to learn anything. Each server forgets a
share once it serves a step of the next epoch.

The zero of epoch e is dealt in the background from the start of the block before (as the
zero masks are, by the servers then live), and whether to add it is then agreed by all
(:func:`protocol.arithmetic.agree`, program ``commit``): a deal that failed anywhere (a
round timed out on a loaded machine) must not leave some servers on the new polynomial
and the rest on the old. Agreed yes, every server adds its zero at the epoch's first step;
agreed no, every server keeps its share for the epoch (logged ``refresh_skipped``). A
server that has no share for an epoch (it agreed yes but its deal failed, the agreement
failed here, or it was not back when the deal was made) serves nothing in that epoch until
it recovers the share from the others, checked as a restarted server's gain share is
(:class:`services.nodes.rejoin.Recovery`).
"""

from __future__ import annotations

import asyncio
import time
from collections.abc import Awaitable, Callable
from dataclasses import dataclass

from swarmshare.protocol.arithmetic import Context, agree
from swarmshare.protocol.dealing import deal_zero
from swarmshare.protocol.errors import SwarmshareError
from swarmshare.protocol.exact import DoubleDouble, sum_dd
from swarmshare.protocol.settings import MASK_BLOCK, Items
from swarmshare.services.nodes.liveness import LiveView
from swarmshare.services.nodes.masks import HELD_WAIT_S
from swarmshare.services.nodes.node import Node
from swarmshare.services.nodes.round_link import RoundLink

#: The program tags of a refresh deal and of the agreement on adding it.
REFRESH = "refresh"
COMMIT = "commit"
#: How long a round of a refresh waits for every live server. A deal moves a gain-sized
#: sharing from each of t + 1 dealers (15 MB through the router for the paper mission), so
#: on a loaded machine the servers finish a round seconds apart, and at a zero mask's 2 s
#: the early ones gave up on the agreement before the late ones voted (every refresh then
#: skipped). There is a block's time: the deal starts a block before its epoch.
REFRESH_ROUND_TIMEOUT_S = 10.0
REFRESH_RESEND_S = REFRESH_ROUND_TIMEOUT_S / 8


@dataclass(frozen=True)
class Settled:
    """What the servers agreed on the refresh of an epoch: ``add`` this server's zero to its
    share (None if it has none: it recovers the share), or keep the share."""

    add: bool
    zero: DoubleDouble | None = None


class Refresh:
    """This server's gain shares by epoch (see the module docstring).

    ``recover`` fetches the share of an epoch from the others (None if it could not).
    """

    def __init__(
        self,
        node: Node,
        link: RoundLink,
        ctx: Context,
        items: Items,
        *,
        live: LiveView,
        liars: Callable[[], set[int]],
        recover: Callable[[int], Awaitable[DoubleDouble | None]],
    ) -> None:
        self.node = node
        self.link = link
        self.ctx = ctx
        self.items = items
        self.live = live
        self.liars = liars
        self.recover = recover
        self.shares: dict[int, DoubleDouble] = {}
        self.zeros: dict[int, asyncio.Future[Settled | None]] = {}
        self.dealt: set[int] = set()  # epochs whose deal was started (each once)
        self.recovering: dict[int, asyncio.Task[None]] = {}
        #: A rejoined server's first block whose refresh is dealt with it.
        self.first_dealt_block = 0

    def hold(self, epoch: int, share: DoubleDouble) -> None:
        """This server's gain share of ``epoch`` (the setup's, or one recovered)."""
        self.shares[epoch] = share

    def start(self, block: int) -> None:
        """Deal the zeros of the epochs that start at ``block`` or ``block + 1`` (unless
        dealt, dealt before this server rejoined, or past the mission's end: a deal is a
        burst of traffic at a block's start that costs late answers on a loaded machine)."""
        every = self.items.refresh_blocks
        for b in (block, block + 1):
            due = every and b > 0 and b % every == 0 and b >= self.first_dealt_block
            due = due and b * MASK_BLOCK < self.node.cfg.mission.steps
            if due and b not in self.dealt:
                self.dealt.add(b)
                task = self.node.loop.create_task(self._settle(b))
                task.add_done_callback(_seen)
                self.zeros[b] = task

    async def for_block(self, block: int) -> DoubleDouble | None:
        """This server's gain share for a step of ``block``; None (and its recovery
        started) if it has none. Shares and zeros of earlier epochs are forgotten."""
        self.start(block)
        epoch = self.items.epoch(block)
        share = await self._share(epoch)
        if share is None:
            self.prefetch(epoch)
            return None
        # an old share, or a zero once added (the new share less it is the old one)
        for old in [e for e in self.shares if e < epoch]:
            del self.shares[old]
        for old in [e for e in self.zeros if e <= epoch]:
            del self.zeros[old]
        self.dealt -= {e for e in self.dealt if e < epoch}
        for old in [e for e in self.recovering if e < epoch]:
            del self.recovering[old]
        return share

    async def held(self, epoch: int) -> DoubleDouble | str:
        """The share of ``epoch`` for a server recovering it, or why this one cannot give it."""
        if epoch in self.shares:
            return self.shares[epoch]
        if epoch not in self.zeros:
            return f"holds no gain share of epoch {epoch}"
        try:
            share = await asyncio.wait_for(asyncio.shield(self._share(epoch)), HELD_WAIT_S)
        except TimeoutError:
            return f"the refresh of epoch {epoch} is not dealt yet"
        return f"holds no gain share of epoch {epoch}" if share is None else share

    async def _share(self, epoch: int) -> DoubleDouble | None:
        """The share of ``epoch``: held, or the last epoch's as the refresh was settled."""
        if epoch in self.shares:
            return self.shares[epoch]
        before = epoch - self.items.refresh_blocks
        pending = self.zeros.get(epoch)
        if pending is None or before not in self.shares:
            return None
        settled = await pending
        if epoch in self.shares or before not in self.shares:
            return self.shares.get(epoch)
        if settled is not None and not settled.add:
            self.shares[epoch] = self.shares[before]
            self.node.log("refresh_skipped", epoch=epoch)
        elif settled is not None and settled.zero is not None:
            self.shares[epoch] = sum_dd(self.shares[before], settled.zero)
            self.node.log("refreshed", epoch=epoch)
        return self.shares.get(epoch)

    def prefetch(self, epoch: int) -> None:
        """Recover the share of ``epoch`` now, before it starts (a rejoined server's epoch
        refreshed without it), so that its first step is served."""
        if epoch not in self.shares and epoch not in self.recovering:
            self.recovering[epoch] = self.node.loop.create_task(self._recover(epoch))

    async def _recover(self, epoch: int) -> None:
        share = await self.recover(epoch)
        if share is None:  # asked again at the epoch's next step
            self.recovering.pop(epoch, None)
        elif epoch not in self.shares:
            self.shares[epoch] = share
            self.node.log("refresh_recovered", epoch=epoch)

    async def _settle(self, epoch: int) -> Settled | None:
        """Deal the zero of ``epoch`` and agree with the others whether to add it (None: the
        agreement failed here)."""
        started = time.monotonic()
        live = frozenset(self.live.servers) - self.liars()
        items, ctx = self.items, self.ctx
        ctx.live = live
        zero: DoubleDouble | None = None
        try:
            zero = await self.link.run(
                REFRESH,
                epoch,
                deal_zero(ctx, items.gain_shape, degree=items.threshold, scale=items.gain_scale),
                timeout_s=REFRESH_ROUND_TIMEOUT_S,
                resend_after_s=REFRESH_RESEND_S,
            )
        except SwarmshareError as error:
            self.node.log("refresh_failed", epoch=epoch, error=str(error))
        ctx.live = live  # the same servers agree (another epoch's deal may have started)
        try:
            agreed = await self.link.run(
                COMMIT,
                epoch,
                agree(ctx, {"dealt": zero is not None}),
                timeout_s=REFRESH_ROUND_TIMEOUT_S,
                resend_after_s=REFRESH_RESEND_S,
            )
        except SwarmshareError as error:
            self.node.log("refresh_unsettled", epoch=epoch, error=str(error))
            return None
        seconds = round(time.monotonic() - started, 3)
        self.node.log("refresh_settled", epoch=epoch, add=agreed["dealt"], seconds=seconds)
        return Settled(agreed["dealt"], zero if agreed["dealt"] else None)


def _seen(task: asyncio.Future[Settled | None]) -> None:
    """Mark a finished deal's error as retrieved (an epoch nobody asks for again)."""
    if not task.cancelled():
        task.exception()
