"""A restarted server rejoins a running mission: it recovers its shares from the others.

:func:`rejoin` is the orchestration (its gain share, then a step to come back at, then the
zero masks of the blocks dealt without it); :class:`Recovery` carries each recovery over
the round topics, as requester and as helper.

The math is :mod:`protocol.recovery`; this module carries it on the round topics. The
requester r picks helpers H among the servers that announced themselves ready and sends each
an authenticated, encrypted ``round`` message tagged ``recover_request`` whose step is a random
nonce, listing H and the items it wants (``gain.<epoch>``, ``zero.<block>``). Every helper
answers r alone (``recover_answer``: each item in three words, ``<item>.hi``, ``.mid`` and
``.lo``) or says why it cannot (``recover_refused``). r sums a complete set of answers; a silent or
refusing helper is avoided in the next attempt. :meth:`Recovery.recover_checked` takes shares
only once a group of helper sets with no helper in common gave the same ones
(:func:`protocol.recovery.confirmed`).

A helper answers each (requester, nonce) once, so a replayed request gets nothing new.
"""

from __future__ import annotations

import asyncio
import functools
import os
import random
import time
from collections import deque
from collections.abc import Awaitable, Callable, Sequence
from dataclasses import dataclass, field

import numpy as np
from numpy.typing import NDArray

from swarmshare.protocol import recovery
from swarmshare.protocol.crypto import mask_seed
from swarmshare.protocol.errors import RemoteError, SchemeError, SwarmshareError, WrongType
from swarmshare.protocol.exact import DoubleDouble
from swarmshare.protocol.messages import (
    RECOVERY_REFUSED,
    RECOVERY_REQUEST,
    RecoveryAnswer,
    RecoveryRefusal,
    RecoveryRequest,
)
from swarmshare.protocol.parties import server_name
from swarmshare.protocol.settings import MASK_BLOCK, Items, mask_block
from swarmshare.protocol.sharing import Scheme
from swarmshare.protocol.wire import Payload
from swarmshare.services.nodes.masks import Masks
from swarmshare.services.nodes.node import Node
from swarmshare.services.nodes.refresh import Refresh

FloatArray = NDArray[np.float64]

#: How long the requester waits for every helper of one attempt.
ANSWER_TIMEOUT_S = 5.0
#: Attempts (each with a new nonce and helper set) before giving up.
ATTEMPTS = 8
#: Pause before trying again when too few helpers are ready.
RETRY_PAUSE_S = 0.5
#: Helper sets a checked recovery asks before it gives up (one liar among 12 candidates
#: takes at most 13 sets of 9: :func:`protocol.recovery.next_helpers`).
CHECKED_ATTEMPTS = 16
#: How long a checked recovery waits for the candidates it wants to be confirmed, while
#: enough have announced themselves, before it makes do with those there: a restarted server
#: confirms the others' sessions one greeting at a time, slowly on a loaded machine.
CHECK_WAIT_S = 20.0
#: Requests remembered to refuse replays.
REMEMBERED = 4096
#: A rejoining server announces itself live only at a step at least this far into a block
#: (the block's and the next one's masks are dealt by then) and this far from its end (so
#: every server sees it live before the next deal freezes the dealer set).
REJOIN_AFTER_BLOCK_START_STEPS = 2
REJOIN_BEFORE_BLOCK_END_STEPS = 12


class RecoveryFailed(SwarmshareError):
    """No helper set answered in time: the shares could not be recovered."""


class RejoinError(SwarmshareError):
    """This server cannot rejoin the running mission; the mission needs a restart."""


@dataclass
class Pending:
    """One outstanding request of this server."""

    nonce: int
    helpers: tuple[int, ...]
    items: tuple[str, ...]
    done: asyncio.Event = field(default_factory=asyncio.Event)
    answers: dict[int, recovery.Answer] = field(default_factory=dict)
    refused: dict[int, str] = field(default_factory=dict)


#: What a helper holds of an item: its share, or a reason it cannot give it.
Holding = Callable[[str], Awaitable[recovery.Share | str]]


class Recovery:
    """One server's side of share recovery, as requester and as helper.

    Parameters
    ----------
    node:
        The server's node (keys, endpoint, transport, log, counters).
    party:
        This server's id.
    scheme:
        The sharing scheme (points, threshold).
    items:
        What can be recovered, and how each item is shared.
    holding:
        This server's share of an item, or why it has none (as helper).
    """

    def __init__(
        self,
        node: Node,
        party: int,
        scheme: Scheme,
        *,
        items: Items,
        holding: Holding,
    ) -> None:
        self.node = node
        self.party = party
        self.scheme = scheme
        self.items = items
        self.holding = holding
        self.pending: Pending | None = None
        self._seen: deque[tuple[int, int]] = deque(maxlen=REMEMBERED)
        self._tasks: set[asyncio.Task[None]] = set()

    # -- requester -----------------------------------------------------------------------

    async def recover(
        self, items: Sequence[str], *, candidates: Callable[[], list[int]]
    ) -> tuple[dict[str, DoubleDouble], tuple[int, ...]]:
        """This server's shares of ``items`` (double-doubles), and the helpers that gave them.

        ``candidates`` lists the servers that may help (ready and live), best first. Each
        attempt asks the first ``degree + 1`` that have not failed an earlier one.

        Raises
        ------
        RecoveryFailed
            After :data:`ATTEMPTS` attempts without a complete set of answers.
        """
        wanted = tuple(items)
        size = self._size(wanted)
        avoid: set[int] = set()
        reasons: set[str] = set()  # why helpers refused
        for attempt in range(ATTEMPTS):
            helpers = _pick(candidates(), size, avoid)
            if helpers is None:
                await asyncio.sleep(RETRY_PAUSE_S)
                continue
            pending = Pending(int.from_bytes(os.urandom(7), "big"), helpers, wanted)
            self.pending = pending
            self._send_request(pending)
            try:
                await asyncio.wait_for(pending.done.wait(), ANSWER_TIMEOUT_S)
            except TimeoutError:
                pass
            finally:
                self.pending = None
            if len(pending.answers) == len(helpers):
                return recovery.combine(pending.answers, wanted), helpers
            silent = sorted(set(helpers) - set(pending.answers) - set(pending.refused))
            # A refusal ends the attempt at once: only then are the silent not to blame.
            avoid |= set(pending.refused) if pending.refused else set(silent)
            reasons |= set(pending.refused.values())
            self.node.log(
                "recovery_retry",
                attempt=attempt,
                items=list(wanted),
                silent=silent,
                refused={server_name(k): why for k, why in pending.refused.items()},
            )
        refused = f" (refused: {'; '.join(sorted(reasons))})" if reasons else ""
        raise RecoveryFailed(f"no helper set gave {list(wanted)} in {ATTEMPTS} attempts{refused}")

    async def recover_checked(
        self,
        items: Sequence[str],
        *,
        candidates: Callable[[], list[int]],
        announced: Callable[[], int],
        unchecked: bool,
    ) -> tuple[dict[str, DoubleDouble], tuple[int, ...]]:
        """As :meth:`recover`, but the shares must come out the same from a group of helper
        sets with no helper in common (:func:`protocol.recovery.confirmed`): one helper that
        lies is never believed. The sets are chosen to find such a group despite one liar
        (:func:`protocol.recovery.next_helpers`); each set that confirms nothing is logged
        (``recovery_disagreed``).

        A check needs two candidates more than a set (so that honest sets can leave out the
        liar and still differ). It waits up to :data:`CHECK_WAIT_S` for every other server,
        or two sets' worth, to be a candidate, while ``announced`` (the servers that
        announced themselves; their sessions may not be confirmed yet) says they may come.
        With fewer, one set's shares are taken unchecked (logged) if ``unchecked``, else the
        recovery fails.

        Raises
        ------
        RecoveryFailed
            If no group agreed in :data:`CHECKED_ATTEMPTS` sets, if a check is not possible
            and ``unchecked`` is false, or as :meth:`recover`.
        """
        wanted = tuple(items)
        size = self._size(wanted)
        await self._await_candidates(candidates, announced, min(2 * size, self.scheme.n - 1))
        if len(candidates()) < size + 2:
            if not unchecked:
                raise RecoveryFailed(
                    f"{len(candidates())} servers can help, a checked recovery of "
                    f"{list(wanted)} needs {size + 2}"
                )
            got, helpers = await self.recover(wanted, candidates=candidates)
            self.node.log("recovery_unchecked", items=list(wanted), helpers=list(helpers))
            return got, helpers
        draw = random.Random(os.urandom(16))
        tried: list[recovery.Tried] = []
        values: list[dict[str, DoubleDouble]] = []
        for _ in range(CHECKED_ATTEMPTS):
            everyone = candidates()
            if len(everyone) < size:
                await asyncio.sleep(RETRY_PAUSE_S)
                continue
            chosen = recovery.next_helpers(everyone, size, tried, draw)
            order = [*chosen, *(c for c in everyone if c not in chosen)]  # stand-ins last
            got, helpers = await self.recover(wanted, candidates=functools.partial(list, order))
            # a class is named by the index of its first recovery, which stands for it
            same = [
                cls
                for cls in sorted({cls for _, cls in tried})
                if self._agree(values[cls], got, tried[cls][0], helpers)
            ]
            tried.append((helpers, same[0] if same else len(tried)))
            values.append(got)
            group = recovery.confirmed(tried)
            if group is not None:
                return got, tuple(sorted({h for k in group for h in tried[k][0]}))
            if len(tried) > 1 and not same:
                self.node.counters["recovery_disagreed"] += 1
                self.node.log("recovery_disagreed", items=list(wanted), helpers=list(helpers))
        raise RecoveryFailed(
            f"no group of helper sets gave the same {list(wanted)} in {CHECKED_ATTEMPTS} "
            "sets: helpers are lying"
        )

    async def _await_candidates(
        self, candidates: Callable[[], list[int]], announced: Callable[[], int], count: int
    ) -> None:
        """Until ``count`` candidates are there, :data:`CHECK_WAIT_S` have passed, or fewer
        than ``count`` servers have announced themselves."""
        deadline = time.monotonic() + CHECK_WAIT_S
        while len(candidates()) < count:
            late = time.monotonic() > deadline or self.node.stopping.is_set()
            if late or announced() < count:
                return
            await asyncio.sleep(RETRY_PAUSE_S)

    def _agree(
        self,
        a: dict[str, DoubleDouble],
        b: dict[str, DoubleDouble],
        first: tuple[int, ...],
        second: tuple[int, ...],
    ) -> bool:
        for item in a:
            sigma = max(
                recovery.mask_sigma(
                    self.scheme, helpers, self.party, coefficient_scale=self.items.scale(item)
                )
                for helpers in (first, second)
            )
            consistency = recovery.DEALT if mask_block(item) is not None else recovery.COMPUTED
            tolerance = recovery.agreement_tolerance(sigma, len(first), consistency=consistency)
            if not recovery.agree(a[item], b[item], tolerance=tolerance):
                return False
        return True

    def _size(self, items: tuple[str, ...]) -> int:
        """How many helpers a recovery of ``items`` asks."""
        degree = max(self._degree(item) for item in items)
        return max(degree, self.scheme.threshold) + 1

    def _degree(self, item: str) -> int:
        degree = self.items.degree(item)
        if degree is None:
            raise SchemeError(f"{item!r} is not a recoverable item")
        return degree

    def _send_request(self, pending: Pending) -> None:
        payload = RecoveryRequest(pending.helpers, pending.items).payload()
        payloads = {server_name(h): payload for h in pending.helpers}
        data = self.node.endpoint.seal("round", step=pending.nonce, round=0, payloads=payloads)
        self.node.send(self.node.topics.rounds(self.node.name), data)

    def _on_reply(self, sender: int, nonce: int, tag: str, payload: Payload) -> None:
        pending = self.pending
        if pending is None or nonce != pending.nonce or sender not in pending.helpers:
            self.node.counters["recovery_unexpected"] += 1
            return
        if sender in pending.answers or sender in pending.refused:
            self.node.counters["recovery_duplicate"] += 1
            return
        if tag == RECOVERY_REFUSED:
            pending.refused[sender] = RecoveryRefusal.parse(payload).reason
            pending.done.set()  # no complete set this time: try others at once
            return
        shapes = {item: self.items.shape(item) for item in pending.items}
        pending.answers[sender] = RecoveryAnswer.parse(payload, shapes).shares
        if len(pending.answers) == len(pending.helpers):
            pending.done.set()

    # -- helper ----------------------------------------------------------------------------

    def on_message(self, sender: int, nonce: int, tag: str, payload: Payload) -> None:
        """A recovery message from server ``sender`` (authenticated by the endpoint)."""
        try:
            if tag == RECOVERY_REQUEST:
                self._on_request(sender, nonce, payload)
            else:
                self._on_reply(sender, nonce, tag, payload)
        except (RemoteError, SchemeError) as error:
            self.node.counters["recovery_invalid"] += 1
            self.node.log("recovery_invalid", sender=server_name(sender), error=str(error))

    def _on_request(self, sender: int, nonce: int, payload: Payload) -> None:
        request = RecoveryRequest.parse(payload)
        helpers, items = request.helpers, request.items
        if len(set(items)) != len(items) or any(self.items.degree(i) is None for i in items):
            raise WrongType("meta.items", f"unknown or repeated items {list(items)}")
        degree = max(self._degree(item) for item in items)
        recovery.check_helpers(self.scheme, sender, helpers, degree=degree)
        if self.party not in helpers:
            raise WrongType("arrays.helpers", f"server {self.party} is not among {helpers}")
        if (sender, nonce) in self._seen:
            self.node.counters["recovery_replayed"] += 1
            return
        self._seen.append((sender, nonce))
        task = self.node.loop.create_task(self._answer(sender, nonce, helpers, items))
        self._tasks.add(task)
        task.add_done_callback(self._tasks.discard)

    async def _answer(
        self, sender: int, nonce: int, helpers: tuple[int, ...], items: tuple[str, ...]
    ) -> None:
        try:
            await self._try_answer(sender, nonce, helpers, items)
        except SwarmshareError as error:  # e.g. a roster without the peer: refuse, go on
            self.node.counters["recovery_failed_answer"] += 1
            self.node.log("recovery_refused", requester=server_name(sender), reason=str(error))

    async def _try_answer(
        self, sender: int, nonce: int, helpers: tuple[int, ...], items: tuple[str, ...]
    ) -> None:
        shares: dict[str, recovery.Share] = {}
        for item in items:
            held = await self.holding(item)
            if isinstance(held, str):
                self._reply(sender, nonce, RecoveryRefusal(held).payload())
                self.node.log("recovery_refused", requester=server_name(sender), reason=held)
                return
            shares[item] = held
        keys, roster = self.node.endpoint.keys, self.node.endpoint.roster
        bound = recovery.context(sender, nonce, helpers, items)
        mission = self.node.cfg.mission.name
        seeds = {
            k: mask_seed(keys, roster[server_name(k)], mission=mission, context=bound)
            for k in helpers
            if k != self.party
        }
        sigmas = {
            item: recovery.mask_sigma(
                self.scheme, helpers, sender, coefficient_scale=self.items.scale(item)
            )
            for item in items
        }
        answered = recovery.answer(
            shares,
            scheme=self.scheme,
            party=self.party,
            requester=sender,
            helpers=helpers,
            seeds=seeds,
            sigmas=sigmas,
        )
        self._reply(sender, nonce, RecoveryAnswer(answered).payload())
        self.node.log("recovery_helped", requester=server_name(sender), items=list(items))

    def _reply(self, requester: int, nonce: int, payload: Payload) -> None:
        payloads = {server_name(requester): payload}
        data = self.node.endpoint.seal("round", step=nonce, round=0, payloads=payloads)
        self.node.send(self.node.topics.rounds(self.node.name), data)


async def rejoin(
    recovery: Recovery,
    masks: Masks,
    refresh: Refresh,
    *,
    helpers: Callable[[], list[int]],
    announced: Callable[[], int],
    latest_step: Callable[[], int],
    serving: Callable[[int, DoubleDouble], None],
) -> None:
    """Recover a restarted server's shares from the others; it serves again meanwhile.

    1. Its share of G of the current refresh epoch (that of ``latest_step``, the newest
       input step) from ready servers (``helpers``): helper sets of t + 1 with no helper in
       common must agree (no live token yet: nobody waits for it).
    2. At a step early in a mask block, it calls ``serving`` with the epoch and its gain
       share: it announces itself live, so the next deals (at the next block's start, for
       the block after it: zero masks and refresh) include it, and serves. The epochs
       refreshed without it (starting at this block or the next) it recovers at once
       (:meth:`services.nodes.refresh.Refresh.prefetch`).
    3. Its shares of this block's and the next block's zero masks, dealt before it was
       back, checked as the gain share is. Without them it stays silent until the first
       block dealt with it (an output without its mask would reveal G_j x_j to the agent).

    ``announced`` gives how many other servers announced themselves ready (their sessions may
    not be confirmed yet: they may soon be helpers).

    Raises
    ------
    RecoveryFailed
        If the gain shares could not be recovered.
    """
    node = recovery.node
    started = time.monotonic()

    def current_epoch() -> int:
        return recovery.items.epoch(max(latest_step(), 0) // MASK_BLOCK)

    while True:
        epoch = current_epoch()
        item = f"gain.{epoch}"
        try:
            shares, chosen = await recovery.recover_checked(
                [item], candidates=helpers, announced=announced, unchecked=True
            )
            break
        except RecoveryFailed:
            # the helpers moved to the next epoch (and forgot this one) meanwhile
            if current_epoch() == epoch:
                raise
    node.log("gain_recovered", epoch=epoch, helpers=list(chosen))
    step = await _rejoin_step(node, latest_step)
    if step is None:
        return  # asked to stop
    block = step // MASK_BLOCK
    masks.first_dealt_block = refresh.first_dealt_block = block + 2
    serving(epoch, shares[item])
    for later in (block, block + 1):  # refreshed without it: recovered before they start
        if later > epoch and refresh.items.epoch(later) == later:
            refresh.prefetch(later)
    recovered = []
    for b in (block, block + 1):  # one request a block: a failed deal costs only its own
        if len(helpers()) < 2 * recovery.items.threshold + 1:
            break
        try:
            got, chosen = await recovery.recover_checked(
                [f"zero.{b}"], candidates=helpers, announced=announced, unchecked=False
            )
        except RecoveryFailed as error:
            node.log("masks_not_recovered", block=b, error=str(error))
            continue
        masks.recovered(b, got[f"zero.{b}"])
        recovered.append(b)
        node.log("masks_recovered", block=b, helpers=list(chosen))
    node.log(
        "recovered",
        seconds=round(time.monotonic() - started, 3),
        at_step=step,
        mask_blocks=recovered,
        first_dealt_block=masks.first_dealt_block,
    )


async def _rejoin_step(node: Node, latest_step: Callable[[], int]) -> int | None:
    """The newest input step once it is early enough in its mask block (see
    :data:`REJOIN_AFTER_BLOCK_START_STEPS`); None if asked to stop meanwhile."""
    low, high = REJOIN_AFTER_BLOCK_START_STEPS, MASK_BLOCK - REJOIN_BEFORE_BLOCK_END_STEPS
    while not node.stopping.is_set():
        step = latest_step()
        if step >= 0 and low <= step % MASK_BLOCK <= high:
            return step
        await asyncio.sleep(0.01)
    return None


def _pick(candidates: list[int], size: int, avoid: set[int]) -> tuple[int, ...] | None:
    """``size`` helpers, those not to avoid first; None if there are too few."""
    if len(candidates) < size:
        return None
    order = [c for c in candidates if c not in avoid] + [c for c in candidates if c in avoid]
    return tuple(sorted(order[:size]))
