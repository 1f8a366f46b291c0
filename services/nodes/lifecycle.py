"""A server's life: it starts, computes the gains with the others or rejoins a running
mission, then serves; and what it hands a restarted server of its shares.

:class:`Lifecycle` is where one server is (:class:`Phase`, with the moves :data:`NEXT`
allows) and the setup that takes it from starting to serving: in ``state`` privacy it has no
long-lived secret and serves at once; in ``model`` privacy it waits for the agents' model
shares, computes the gains on them (:mod:`services.nodes.gains`) and deals the first zero masks
(:mod:`services.nodes.masks`), unless it finds t + 1 servers already ready: then the mission is
running and it rejoins (:func:`services.nodes.rejoin.rejoin`).
"""

from __future__ import annotations

import asyncio
import enum
import time
from collections.abc import Callable

from swarmshare.protocol.control import SharedModel
from swarmshare.protocol.errors import SwarmshareError
from swarmshare.protocol.exact import DoubleDouble
from swarmshare.protocol.parties import server_name
from swarmshare.protocol.recovery import Share
from swarmshare.protocol.settings import gain_epoch, mask_block, mask_part
from swarmshare.services.network.messaging import Tokens
from swarmshare.services.nodes.conduct import Conduct
from swarmshare.services.nodes.gains import Gains
from swarmshare.services.nodes.liveness import LiveView, parties
from swarmshare.services.nodes.masks import Masks
from swarmshare.services.nodes.node import SETUP_LOST_S, Node, too_few_servers
from swarmshare.services.nodes.refresh import Refresh
from swarmshare.services.nodes.rejoin import Recovery, RejoinError, rejoin

#: How long a server waits for every other server to be up before its setup.
LIVE_VIEW_GRACE_S = 20.0
#: How long a starting server looks for ready servers (a running mission) before its setup.
REJOIN_PROBE_S = 1.5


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


class Lifecycle:
    """One server's phase, setup and rejoin (see the module docstring).

    ``model`` gives this server's shares of the joint model once :attr:`model_ready` is set;
    ``latest_step`` the newest step an agent's input arrived for.
    """

    def __init__(
        self,
        node: Node,
        index: int,
        *,
        live: LiveView,
        gains: Gains,
        masks: Masks,
        refresh: Refresh,
        conduct: Conduct,
        model: Callable[[], SharedModel],
        latest_step: Callable[[], int],
    ) -> None:
        self.node = node
        self.cfg = node.cfg
        self.n = self.cfg.protocol.servers
        self.live = live
        self.gains = gains
        self.masks = masks
        self.refresh = refresh
        self.conduct = conduct
        self.model = model
        self.model_ready = asyncio.Event()  # every agent's model shares are in
        self.latest_step = latest_step
        others = {server_name(k) for k in range(self.n) if k != index}
        self.ready_tokens = Tokens(node.endpoint, "ready", others.__contains__)
        self.recovery = Recovery(
            node, index, gains.ctx.scheme, items=masks.items, holding=self.holding
        )
        self.phase = Phase.STARTING
        self.live_declared = False
        self.rejoined = False  # it went through Phase.REJOINING (reported in its result)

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

    @property
    def ready(self) -> set[int]:
        """Other servers that finished their setup and are up in that session."""
        return parties(self.ready_tokens, self.n)

    def others_ready(self) -> bool:
        """Whether t + 1 other servers finished their setup (a mission is running)."""
        return len(self.ready) >= self.cfg.protocol.threshold + 1

    async def setup(self) -> None:
        """From starting to serving (see the module docstring); a failed first mask block
        costs its steps only, as during the mission.

        Raises
        ------
        StartupError
            If fewer than 2t + 1 servers (the fewest the gains can be computed by) are up
            for :data:`SETUP_LOST_S` while it waits for the model.
        SwarmshareError
            If the gains could not be computed (:meth:`services.nodes.gains.Gains.setup`).
        """
        protocol = self.cfg.protocol
        if protocol.privacy == "state":
            self.declare_live()  # no long-lived secret: a restarted server just serves
            return
        deadline = time.monotonic() + REJOIN_PROBE_S
        while time.monotonic() < deadline and not self.node.stopping.is_set():
            if self.others_ready():
                return await self.rejoin()
            await asyncio.sleep(0.05)
        self.declare_live()
        lost_since: float | None = None
        fewest = self.gains.fewest
        while not self.model_ready.is_set():
            if self.others_ready():
                self.node.log("late_start", ready=len(self.ready))
                return await self.rejoin()
            now = time.monotonic()
            if len(self.live.servers) >= fewest:
                lost_since = None
            elif lost_since is None:
                lost_since = now
            elif now - lost_since >= SETUP_LOST_S:
                how_long = f"for {SETUP_LOST_S:.0f} s"
                raise too_few_servers(fewest, self.n, self.live.servers, how_long)
            await asyncio.sleep(0.05)
        self.node.log("model_received")
        self.enter(Phase.SETTING_UP)
        # Canonical dealer and combiner sets come from the live view; start from a full
        # one so every server picks the same sets (a server that never came up is left out
        # by all of them once the grace time has passed).
        deadline = time.monotonic() + LIVE_VIEW_GRACE_S
        while len(self.live.servers) < self.n and time.monotonic() < deadline:
            await asyncio.sleep(0.05)
        if protocol.riccati == "cached":
            self.refresh.hold(0, await self.gains.setup(self.model()))
        elif protocol.mult == "beaver":
            self.gains.start_triples(0, setup=True)
        await self.masks.ensure_first()

    async def rejoin(self) -> None:
        """Recover this server's shares from the others and serve again.

        Raises
        ------
        RejoinError
            With ``riccati = "per-step"``, whose gain computations need the model shares and
            triples made with the others every step.
        RecoveryFailed
            If the gain shares could not be recovered.
        """
        if self.cfg.protocol.riccati == "per-step":
            raise RejoinError(
                "riccati = 'per-step' recomputes the gains with the others every step, which "
                "a restarted server cannot join; restart the mission"
            )
        self.enter(Phase.REJOINING)
        self.rejoined = True
        self.node.log("rejoining", ready=sorted(self.ready))

        def serving(epoch: int, gain: DoubleDouble) -> None:
            self.refresh.hold(epoch, gain)
            self.declare_live()
            self.enter(Phase.SERVING)  # it serves and helps others

        await rejoin(
            self.recovery,
            self.masks,
            self.refresh,
            helpers=self.helpers,
            announced=lambda: len(self.ready_tokens.held),
            latest_step=self.latest_step,
            serving=serving,
        )

    def helpers(self) -> list[int]:
        """The servers a recovery may ask: ready, and up."""
        return sorted(self.ready & self.live.servers)

    async def recover(self, item: str) -> DoubleDouble | None:
        """This server's share of ``item`` (a refresh epoch's gain share, a block's zero
        masks), recovered from the others while it serves (checked: helper sets with no
        helper in common must agree); None if it could not. Logged as a rejoin's are."""
        kind, which = _described(item)
        try:
            got, chosen = await self.recovery.recover_checked(
                [item],
                candidates=self.helpers,
                announced=lambda: len(self.ready_tokens.held),
                unchecked=False,
            )
        except SwarmshareError as error:
            self.node.log(f"{kind}_not_recovered", **which, error=str(error))
            return None
        self.node.log(f"{kind}_recovered", **which, helpers=list(chosen))
        return got[item]

    async def holding(self, item: str) -> Share | str:
        """This server's share of a recoverable item, or why it cannot give it."""
        if self.phase is not Phase.SERVING:
            return "not serving yet"
        epoch = gain_epoch(item)
        if epoch is not None:
            unchecked = self.gains.unchecked_by
            if self.cfg.protocol.riccati != "cached":
                return "no long-lived gain share (riccati is not 'cached')"
            if unchecked is not None:
                return (
                    f"the gains were computed by only {len(unchecked)} servers "
                    f"{sorted(unchecked)}, without redundancy to check them"
                )
            held = await self.refresh.held(epoch)
        elif (part := mask_part(item)) is not None:
            held = await self.masks.held_part(*part)
        else:
            block = mask_block(item)
            held = "no such item" if block is None else await self.masks.held(block)
        return held if isinstance(held, str) else self.conduct.helping(held)


def _described(item: str) -> tuple[str, dict[str, int | None]]:
    """What a recovered item is, for the log (as a rejoin logs it)."""
    epoch, part = gain_epoch(item), mask_part(item)
    if epoch is not None:
        return "gain", {"epoch": epoch}
    if part is not None:
        return "mask_part", {"block": part[0], "dealer": part[1]}
    return "masks", {"block": mask_block(item)}
