"""A server's zero masks: dealt with the others a block of steps at a time, in the background.

In ``model`` privacy every output share carries this server's share of a fresh sharing of
zero (degree 2t), so an agent's t + 1 answers reveal nothing beyond its control. The
servers deal :data:`MASK_BLOCK` steps of masks in one round program
(:func:`protocol.dealing.deal_zero`) and the next block while the current one is used.
A server that rejoined recovers the blocks dealt without it (:mod:`services.nodes.rejoin`) and
deals again from :attr:`Masks.first_dealt_block`. A server that a kept dealer dealt no share or
a wrong one (:attr:`protocol.dealing.ZeroDeal.lacking`) recovers that dealer's parts
(``part.<block>.<dealer>``, degree t) from the others the same way, in the background of
the block before; each server keeps every dealt block's parts for that.
"""

from __future__ import annotations

import asyncio
from collections.abc import Awaitable, Callable

from swarmshare.protocol.arithmetic import Context
from swarmshare.protocol.dealing import ZeroDeal, deal_zero_parts
from swarmshare.protocol.errors import SwarmshareError
from swarmshare.protocol.exact import DoubleDouble
from swarmshare.protocol.settings import MASK_BLOCK, Items
from swarmshare.services.nodes.liveness import LiveView
from swarmshare.services.nodes.node import Node
from swarmshare.services.nodes.round_link import RoundLink

#: How long a round of a zero-mask deal waits for every live server. A block is dealt a
#: block (6.4 s) before it is used, and its three rounds wait for every server, which on a
#: busy machine start the deal up to several steps apart (with the step deadline of 0.5 s,
#: early starters gave up on the check round before late ones reached it).
MASK_ROUND_TIMEOUT_S = 2.0
#: How long a round of a zero-mask deal waits for a server's message before asking it again:
#: the servers reach a deal steps apart, and a busy one reads its messages late, so asking
#: at a step round's pace only sends every message twice.
MASK_RESEND_S = MASK_ROUND_TIMEOUT_S / 4
#: How long a helper waits for a block still being dealt before it refuses to hand it on.
HELD_WAIT_S = 1.5
#: How often, and how far apart, a server dealt a wrong share asks the others for its
#: masks (a first block's helpers are still setting up, and serve only after it).
RECOVERY_TRIES = 10
RECOVERY_PAUSE_S = 1.0


class Masks:
    """This server's zero-mask blocks (see the module docstring).

    A deal is dealt by the servers in the ``live`` view but ``liars``; ``recover`` fetches
    this server's share of an item from the others (None if it could not).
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
        recover: Callable[[str], Awaitable[DoubleDouble | None]],
    ) -> None:
        self.node = node
        self.link = link
        self.ctx = ctx
        self.items = items
        self.live = live
        self.liars = liars
        self.recover = recover
        self.deals: dict[int, asyncio.Future[DoubleDouble]] = {}
        self.parts: dict[int, ZeroDeal] = {}  # each dealt block's parts, by dealer
        self.failed: set[int] = set()
        #: A rejoined server's first block dealt with it (earlier ones are recovered).
        self.first_dealt_block = 0

    async def ensure(self, block: int, *, setup: bool = False) -> None:
        """Have the masks of ``block``, and start dealing the next one in the background.

        Raises
        ------
        SwarmshareError
            If the deal failed.
        """
        self.start(block, setup=setup)
        await self.deals[block]

    async def ensure_first(self) -> None:
        """Deal the first block in the setup; if that fails its steps go without outputs
        (as during the mission) and the next block is dealt afresh."""
        try:
            await self.ensure(0, setup=True)
        except SwarmshareError as error:
            self.failed_block(0, error)

    def start(self, block: int, *, setup: bool = False) -> None:
        """Deal ``block`` and ``block + 1`` unless done or dealt before this server rejoined;
        forget blocks before ``block - 1``."""
        for b in (block, block + 1):
            if b not in self.deals and b >= self.first_dealt_block:
                task = self.node.loop.create_task(self._deal(b, setup))
                task.add_done_callback(_seen)
                self.deals[b] = task
        for old in [b for b in self.deals if b < block - 1]:
            del self.deals[old]
            self.parts.pop(old, None)

    def failed_block(self, block: int, error: SwarmshareError) -> None:
        """Note (and log, once) that ``block`` has no masks."""
        if block not in self.failed:
            self.failed.add(block)
            self.node.log("masks_failed", block=block, error=str(error))

    def recovered(self, block: int, masks: DoubleDouble) -> None:
        """Masks of ``block`` recovered from the others (a rejoin)."""
        done: asyncio.Future[DoubleDouble] = self.node.loop.create_future()
        done.set_result(masks)
        self.deals[block] = done

    async def for_step(self, step: int) -> DoubleDouble | None:
        """This server's zero-mask share for ``step``; None without one: a block dealt
        before it rejoined and not recovered, or a failed deal."""
        block = step // MASK_BLOCK
        self.start(block)
        deal = self.deals.get(block)
        if deal is None:
            return None
        try:
            hi, lo = await deal
        except SwarmshareError as error:
            self.failed_block(block, error)
            return None
        return hi[step % MASK_BLOCK], lo[step % MASK_BLOCK]

    async def held(self, block: int) -> DoubleDouble | str:
        """The whole ``block`` for a restarted server, or why this server cannot give it."""
        deal = self.deals.get(block)
        if deal is None:
            return f"holds no masks of block {block}"
        try:
            return await asyncio.wait_for(asyncio.shield(deal), HELD_WAIT_S)
        except TimeoutError:
            return f"masks of block {block} not dealt yet"
        except SwarmshareError as error:
            return f"masks of block {block} failed: {error}"

    async def held_part(self, block: int, dealer: int) -> DoubleDouble | str:
        """``dealer``'s parts of ``block`` for a server it dealt a wrong share, or why this
        one cannot give them."""
        held = await self.held(block)
        if isinstance(held, str):
            return held
        dealt = self.parts.get(block)
        if dealt is None or dealer not in dealt.parts:
            return f"holds no parts of dealer {dealer} in block {block}"
        return dealt.parts[dealer]

    async def _deal(self, block: int, setup: bool) -> DoubleDouble:
        """This server's masks of ``block``.

        Raises
        ------
        DealtWrong
            If a dealer dealt it wrong and its parts could not be recovered.
        SchemeError
            As :func:`protocol.dealing.deal_zero_parts`.
        """
        self.ctx.live = frozenset(self.live.servers) - self.liars()
        items = self.items
        shape, degree = (MASK_BLOCK, items.mask_width), 2 * items.threshold
        dealt: ZeroDeal = await self.link.run(
            "zero",
            block,
            deal_zero_parts(self.ctx, shape, degree=degree, scale=items.deal_scale),
            setup=setup,
            timeout_s=MASK_ROUND_TIMEOUT_S,
            resend_after_s=None if setup else MASK_RESEND_S,
        )
        if dealt.lacking:
            self.node.log("masks_dealt_wrong", block=block, dealers=list(dealt.lacking))
            dealt = await self._recover_parts(block, dealt)
        self.parts[block] = dealt
        return dealt.share()

    async def _recover_parts(self, block: int, dealt: ZeroDeal) -> ZeroDeal:
        """``dealt`` with the parts of the dealers that dealt this server wrong recovered
        from the others (each a degree-t sharing: t + 1 helpers a set); asked until they
        are (a first block's helpers are still setting up), or as many times as
        :data:`RECOVERY_TRIES` allows."""
        for _ in range(RECOVERY_TRIES):
            got = {}
            for d in dealt.lacking:
                part = await self.recover(f"part.{block}.{d}")
                if part is not None:
                    got[d] = part
            dealt = dealt.with_parts(got)
            if not dealt.lacking:
                break
            await asyncio.sleep(RECOVERY_PAUSE_S)
        return dealt


def _seen(task: asyncio.Future[DoubleDouble]) -> None:
    """Mark a finished deal's error as retrieved (a block nobody asks for again)."""
    if not task.cancelled():
        task.exception()
