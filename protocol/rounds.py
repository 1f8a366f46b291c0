"""The per-server round state machine (sans-I/O).

A secure computation is a *program*: a generator that yields an :class:`Exchange` whenever it
needs to talk to the other servers and is resumed with what they sent. :class:`Machine` drives
any number of programs, one per ``(tag, step)``, and is the one place where rounds change
phase: it buffers messages by ``(tag, step, round, sender)``, accepts early ones within a
bounded window, keeps duplicates idempotent, flags conflicting duplicates, drops stale ones,
and completes a round when every expected sender has answered, or at its deadline once a
quorum has; it fails a round at once when too few of its senders are up to reach the
quorum (a crashed peer is not waited for until the deadline). Messages can be lost: while
a round waits, it asks the live senders still missing to send again (a :class:`Request`,
at doubling intervals, once it has waited longer than that program's rounds usually do; at
once, a sender whose next round's contribution came first), and every machine keeps what
it sent in the rounds of its window to answer such requests. It never reads a clock or
does I/O: callers pass ``now`` (and :meth:`Machine.settle` it after each call) and deliver
the returned messages and requests (h11's ``Connection``: bytes in, events out).

Rounds are numbered by a program counter (MPyC): every server runs the same deterministic
program, so ``(tag, step, round)`` names the same exchange everywhere without a coordinator.
"""

from __future__ import annotations

from collections.abc import Generator, Iterable, Mapping
from dataclasses import dataclass, field
from enum import Enum
from typing import Any

import numpy as np
from numpy.typing import NDArray

from swarmshare.protocol.errors import LocalError, QuorumLost

Arrays = Mapping[str, NDArray[Any]]
Received = Mapping[int, Arrays]


@dataclass(frozen=True)
class Exchange:
    """One round a program asks for.

    Attributes
    ----------
    outgoing:
        What to send, by recipient party (a program may address itself).
    quorum:
        Contributions needed for the round to complete at its deadline.
    senders:
        Parties whose contribution the round waits for; ``None`` means every live party.
    """

    outgoing: Mapping[int, Arrays]
    quorum: int
    senders: frozenset[int] | None = None


#: A secure program: yields exchanges, is sent what arrived, returns its result.
Program = Generator[Exchange, Received, Any]


@dataclass(frozen=True)
class RoundMessage:
    """One party's contribution to one round, addressed to one recipient."""

    tag: str
    step: int
    round: int
    sender: int
    recipient: int
    arrays: Arrays


@dataclass(frozen=True)
class Request:
    """``sender`` asks ``recipient`` to send its contribution to one round again."""

    tag: str
    step: int
    round: int
    sender: int
    recipient: int


class Superseded(LocalError):
    """A program fell more than the window behind the newest step of its tag."""

    def __init__(self, tag: str, step: int) -> None:
        super().__init__(f"{tag}/{step} abandoned: too far behind the newest step")
        self.tag = tag
        self.step = step


class Phase(Enum):
    """Where a running program is."""

    WAITING = "waiting"  # an exchange is open, collecting contributions
    DONE = "done"
    FAILED = "failed"


@dataclass(frozen=True)
class Finished:
    """A program returned on server ``party`` after ``rounds`` rounds."""

    party: int
    tag: str
    step: int
    result: Any
    rounds: int


@dataclass(frozen=True)
class Failed:
    """A program was aborted on server ``party`` (quorum lost or an error inside it)."""

    party: int
    tag: str
    step: int
    error: Exception


@dataclass(frozen=True)
class Anomaly:
    """A message the machine did not use, and why (counted by the services layer)."""

    kind: str  # "stale", "too_early", "duplicate", "conflict", "overflow", "unexpected"
    sender: int
    tag: str
    step: int
    round: int


Event = Finished | Failed | Anomaly

#: Default bound on the bytes of early contributions one machine buffers. Legitimate early
#: traffic is what the other servers send while this one has not reached a program yet (a few
#: rounds of triple generation, some MB); the bound is for peers that send rounds of programs
#: that never start (unknown tags, far-off rounds).
MAX_EARLY_BYTES = 256 * 1024 * 1024
#: What one buffered contribution costs besides its arrays' bytes (keys, dicts), so that empty
#: contributions cannot be buffered without bound either.
_ENTRY_BYTES = 256
#: Bound on the bytes of sent contributions kept for retransmission; beyond it the oldest
#: rounds' are forgotten (a request for them goes unanswered and the round waits or fails as
#: without retransmission).
MAX_SENT_BYTES = 64 * 1024 * 1024
#: A round's retransmission requests go out at doubling intervals, at most this many doublings.
MAX_BACKOFF = 2
#: A program's usual wait (:class:`_Waits`) sets a round's patience up to its deadline over
#: this: with the doubling intervals it then still asks five times before the deadline
#: (at a quarter, a setup round that had learnt to wait 15 s asked twice in 60 s, and at
#: 5 % loss on every key a contribution lost twice lost the setup).
PATIENCE_SHARE = 16
#: Bytes per second a round's messages are assumed to arrive at, at the least: a round that
#: moves a lot waits longer before asking (37 ms per MB was measured on a loaded 2-core host
#: with 19 processes), so its large messages, still on their way, are not sent twice.
ARRIVAL_BYTES_PER_S = 25e6


@dataclass
class _Waits:
    """How long one tag's rounds wait for their last contribution, smoothed as TCP smooths
    its round-trip time (Jacobson–Karels: gains 1/8 and 1/4) and sampled, as Karn samples
    it, only from rounds that completed without asking anybody again. A round asks once it
    has waited :meth:`usual` (the mean plus four deviations): on a crowded host the peers
    of a computation run seconds apart, and a fixed patience asked them for every large
    message that was merely late, which then came twice."""

    mean: float | None = None
    deviation: float = 0.0

    def add(self, waited: float) -> None:
        if self.mean is None:
            self.mean, self.deviation = waited, waited / 2
            return
        error = waited - self.mean
        self.mean += error / 8
        self.deviation += (abs(error) - self.deviation) / 4

    def usual(self) -> float:
        return 0.0 if self.mean is None else self.mean + 4 * self.deviation


@dataclass
class Output:
    """What a call into the machine produced: messages and retransmission requests to
    deliver, events to handle."""

    messages: list[RoundMessage] = field(default_factory=list)
    events: list[Event] = field(default_factory=list)
    requests: list[Request] = field(default_factory=list)

    def extend(self, other: Output) -> None:
        """Append ``other``'s messages, events and requests."""
        self.messages.extend(other.messages)
        self.events.extend(other.events)
        self.requests.extend(other.requests)


@dataclass
class _Running:
    program: Program
    round: int
    exchange: Exchange
    deadline: float
    opened: float  # when it began to wait (see Machine.settle)
    asked: float  # when the missing senders were last asked again, or it last heard (or opened)
    patience: float  # silence before asking: resend_after_s plus the round's transfer time
    asks: int = 0  # how often they were asked (each wait doubles, up to MAX_BACKOFF times)
    settled: bool = False  # its silence counts from the end of the call that opened it
    received: dict[int, Arrays] = field(default_factory=dict)
    lost: set[int] = field(default_factory=set)  # asked at once: seen in a later round
    phase: Phase = Phase.WAITING


class Machine:
    """Drives one server's programs.

    Parameters
    ----------
    party:
        This server's id.
    n:
        Number of servers.
    round_timeout_s:
        How long a round waits for missing contributions once opened.
    window_steps:
        How many steps ahead early messages are buffered, and how many finished steps are
        remembered to recognise stale ones.
    max_early_bytes:
        Bound on the buffered early contributions (array bytes plus a small overhead each);
        beyond it an early message is dropped and reported as an ``"overflow"`` anomaly.
    resend_after_s:
        How long a round waits for a live sender before asking it to send again; each
        further wait is twice the last (default: a quarter of the round timeout).

    Attributes
    ----------
    early_bytes:
        What the early contributions buffered now count against ``max_early_bytes``.
    """

    def __init__(
        self,
        party: int,
        n: int,
        *,
        round_timeout_s: float = 0.05,
        window_steps: int = 8,
        max_early_bytes: int = MAX_EARLY_BYTES,
        resend_after_s: float | None = None,
    ) -> None:
        self.party = party
        self.n = n
        self.round_timeout_s = round_timeout_s
        self.window_steps = window_steps
        self.max_early_bytes = max_early_bytes
        self.resend_after_s = round_timeout_s / 4 if resend_after_s is None else resend_after_s
        self.early_bytes = 0
        self.sent_bytes = 0
        # what this machine sent, by (tag, step, round) and recipient, oldest first
        self._sent: dict[tuple[str, int, int], dict[int, Arrays]] = {}
        self.live: frozenset[int] = frozenset(range(n))
        self._running: dict[tuple[str, int], _Running] = {}
        self._early: dict[tuple[str, int, int], dict[int, Arrays]] = {}
        self._latest: dict[str, int] = {}
        self._finished: set[tuple[str, int]] = set()
        self._timeouts: dict[tuple[str, int], float] = {}
        self._resend_after: dict[tuple[str, int], float] = {}
        self._needs: dict[tuple[str, int], frozenset[int]] = {}
        self._waits: dict[str, _Waits] = {}

    # -- inputs -------------------------------------------------------------------------

    @property
    def running(self) -> bool:
        """Whether any program is running (has a round with a deadline)."""
        return bool(self._running)

    def set_live(self, parties: Iterable[int]) -> Output:
        """Update which parties are up (from liveliness); may complete waiting rounds."""
        self.live = frozenset(parties) | {self.party}
        out = Output()
        for key in list(self._running):
            out.extend(self._try_complete(key, now=None))
        return out

    def start(
        self,
        tag: str,
        step: int,
        program: Program,
        *,
        now: float,
        timeout_s: float | None = None,
        resend_after_s: float | None = None,
        needs: frozenset[int] | None = None,
    ) -> Output:
        """Start ``program`` as ``(tag, step)`` and run it to its first exchange.

        ``timeout_s`` overrides the machine's round timeout for this program's rounds (setup
        work, where peers may start seconds apart, waits longer than a control step), and
        ``resend_after_s`` its silence before asking again (work in the background, whose
        peers reach it steps apart, asks later than a step's round). With ``needs``, the
        program fails (:class:`QuorumLost`) as soon as one of those parties is down, in
        whatever round it is: every party that runs it with the same ``needs`` gives it up
        alike, also one whose round could carry on without the lost party (a computation
        that is started again without it, rather than finished by some and not others).

        Programs of the same tag more than ``window_steps`` behind are abandoned (reported as
        :class:`Failed` with :class:`Superseded`), which bounds memory.
        """
        key = (tag, step)
        if key in self._running or key in self._finished:
            raise ValueError(f"program {key} already started")
        self._latest[tag] = max(step, self._latest.get(tag, step))
        self._timeouts[key] = self.round_timeout_s if timeout_s is None else timeout_s
        self._resend_after[key] = self.resend_after_s if resend_after_s is None else resend_after_s
        if needs is not None:
            self._needs[key] = needs
        out = self._forget_old(tag)
        out.extend(self._advance(key, program, None, round_no=0, now=now))
        return out

    def settle(self, *, now: float) -> None:
        """The last calls into the machine (and sending what they produced) ran until
        ``now``: the rounds they opened count their silence from here, not from when the
        call began. A program's arithmetic between two rounds can take seconds on a
        crowded host, and a round that counted it as its senders' silence would ask them
        at once for messages that are only just on their way (each asked-for contribution
        is sent again in full)."""
        for run in self._running.values():
            if not run.settled:
                run.opened = run.asked = max(run.asked, now)
                run.settled = True

    def receive(self, msg: RoundMessage, *, now: float) -> Output:
        """Buffer one contribution; completes its round when that was the last one needed."""
        key = (msg.tag, msg.step)
        run = self._running.get(key)
        if run is not None and msg.round == run.round and run.phase is Phase.WAITING:
            run.asked = max(run.asked, now)  # data is flowing: asking again would only repeat it
            return self._store(run.received, msg) or self._try_complete(key, now=now)
        if key in self._finished or (run is not None and msg.round < run.round):
            return Output(events=[self._anomaly("stale", msg)])
        latest = self._latest.get(msg.tag)
        if latest is not None and msg.step < latest - self.window_steps:
            return Output(events=[self._anomaly("stale", msg)])
        if latest is not None and msg.step > latest + self.window_steps:
            return Output(events=[self._anomaly("too_early", msg)])
        size = _size(msg.arrays)
        if self.early_bytes + size > self.max_early_bytes:
            return Output(events=[self._anomaly("overflow", msg)])
        slot = self._early.setdefault((msg.tag, msg.step, msg.round), {})
        rejected = self._store(slot, msg)
        if rejected is not None:
            return rejected
        self.early_bytes += size
        return self._lost_before(key, run, msg)

    def _lost_before(self, key: tuple[str, int], run: _Running | None, msg: RoundMessage) -> Output:
        """A sender already in a later round of the program this machine waits in sent its
        contribution to this round before it moved on, and that never came: it was lost, so
        ask for it now (once) rather than after the round's patience, which at 5 % loss on
        every key made nearly every setup round wait seconds for its last contribution."""
        if run is None or run.phase is not Phase.WAITING or msg.round <= run.round:
            return Output()
        wanted = run.exchange.senders if run.exchange.senders is not None else self.live
        sender = msg.sender
        if sender not in wanted or sender in run.received or sender in run.lost:
            return Output()
        run.lost.add(sender)
        return Output(requests=[Request(key[0], key[1], run.round, self.party, sender)])

    def poll(self, *, now: float) -> Output:
        """Complete or fail rounds whose deadline has passed; ask the live senders a waiting
        round still misses to send again once it has heard nothing for ``resend_after_s``
        plus the time the round's messages take at :data:`ARRIVAL_BYTES_PER_S` (n times
        what this machine sends in it: every sender sends alike, through the same links),
        or for as long as its program's rounds usually wait (:class:`_Waits`, at most
        1/:data:`PATIENCE_SHARE` of the round timeout), whichever is longer, since it
        opened or its last message; then at doubling intervals up to ``2**MAX_BACKOFF``
        times that (a peer that has not started yet is not asked at the full rate for long,
        and a round whose large messages are still arriving is not asked to send them
        twice)."""
        out = Output()
        for key, run in list(self._running.items()):
            if run.phase is not Phase.WAITING:
                continue
            usual = self._waits.get(key[0], _Waits()).usual()
            patience = max(run.patience, min(usual, self._timeouts[key] / PATIENCE_SHARE))
            if now >= run.deadline:
                out.extend(self._try_complete(key, now=now))
            elif now - run.asked >= patience * 2 ** min(run.asks, MAX_BACKOFF):
                run.asked, run.asks = now, run.asks + 1
                wanted = run.exchange.senders if run.exchange.senders is not None else self.live
                missing = (wanted & self.live) - run.received.keys() - {self.party}
                out.requests.extend(
                    Request(key[0], key[1], run.round, self.party, sender)
                    for sender in sorted(missing)
                )
        return out

    def resend(self, request: Request) -> Output:
        """This machine's contribution to ``request``'s round for its sender, sent again;
        nothing if this machine has not reached that round (it will send it when it does) or
        has forgotten it."""
        arrays = self._sent.get((request.tag, request.step, request.round), {}).get(request.sender)
        if arrays is None or request.recipient != self.party:
            return Output()
        return Output(
            messages=[
                RoundMessage(
                    request.tag, request.step, request.round, self.party, request.sender, arrays
                )
            ]
        )

    def phase(self, tag: str, step: int) -> Phase | None:
        """Phase of program ``(tag, step)``, or ``None`` if unknown here."""
        run = self._running.get((tag, step))
        if run is not None:
            return run.phase
        return Phase.DONE if (tag, step) in self._finished else None

    # -- the one place where rounds change phase ---------------------------------------

    def _advance(
        self,
        key: tuple[str, int],
        program: Program,
        inbox: Received | None,
        *,
        round_no: int,
        now: float,
    ) -> Output:
        """Resume ``program`` with ``inbox`` and keep going while rounds complete at once."""
        tag, step = key
        out = Output()
        while True:
            try:
                exchange = next(program) if inbox is None else program.send(inbox)
            except StopIteration as stop:
                self._close(key)
                out.events.append(Finished(self.party, tag, step, stop.value, round_no))
                return out
            except Exception as error:  # a program's own error aborts only that program
                self._close(key, failed=True)
                out.events.append(Failed(self.party, tag, step, error))
                return out
            # every sender sends about what this one does, through the same links
            moved = sum(_size(a) for r, a in exchange.outgoing.items() if r != self.party)
            patience = self._resend_after[key] + moved * self.n / ARRIVAL_BYTES_PER_S
            deadline = now + self._timeouts[key]
            run = _Running(program, round_no, exchange, deadline, now, now, patience)
            self._running[key] = run
            sent: dict[int, Arrays] = {}
            for recipient, arrays in exchange.outgoing.items():
                if recipient == self.party:
                    run.received[self.party] = arrays
                else:
                    sent[recipient] = arrays
                    out.messages.append(
                        RoundMessage(tag, step, round_no, self.party, recipient, arrays)
                    )
            self._keep_sent((tag, step, round_no), sent)
            for sender, arrays in self._early.pop((tag, step, round_no), {}).items():
                self.early_bytes -= _size(arrays)
                run.received.setdefault(sender, arrays)
            verdict = self._verdict(key, run, now=now, deadline_passed=False)
            if not isinstance(verdict, dict):
                out.events.extend(verdict)
                return out
            inbox, round_no = verdict, round_no + 1

    def _try_complete(self, key: tuple[str, int], *, now: float | None) -> Output:
        run = self._running.get(key)
        if run is None or run.phase is not Phase.WAITING:
            return Output()
        at = run.deadline - self._timeouts[key] if now is None else now
        verdict = self._verdict(
            key, run, now=at, deadline_passed=now is not None and now >= run.deadline
        )
        if not isinstance(verdict, dict):
            return Output(events=verdict)
        if now is not None and run.settled and run.asks == 0:
            self._waits.setdefault(key[0], _Waits()).add(now - run.opened)
        return self._advance(key, run.program, verdict, round_no=run.round + 1, now=at)

    def _verdict(
        self, key: tuple[str, int], run: _Running, *, now: float, deadline_passed: bool
    ) -> dict[int, Arrays] | list[Event]:
        """The inbox if the round is complete; else no events (wait) or a failure."""
        wanted = run.exchange.senders if run.exchange.senders is not None else self.live
        have = wanted & run.received.keys()
        up = wanted & (self.live | {self.party})
        needs = self._needs.get(key, frozenset())
        lost = needs - self.live - {self.party}
        if not lost:
            if (have == up or deadline_passed) and len(have) >= run.exchange.quorum:
                return {s: run.received[s] for s in sorted(have)}
            if not deadline_passed and len(up) >= run.exchange.quorum:
                return []  # wait: the live senders still missing may yet answer
        # the deadline passed, too few senders are up for the round ever to complete, or
        # a party it needs is down
        tag, step = key
        error = QuorumLost(
            step=step,
            round=run.round,
            missing=tuple(sorted((wanted - have) | lost)),
            needed=len(needs) if lost else run.exchange.quorum,
            received=len(have),
            down=tuple(sorted(set(range(self.n)) - self.live)),
        )
        run.program.close()
        self._close(key, failed=True)
        return [Failed(self.party, tag, step, error)]

    def _close(self, key: tuple[str, int], *, failed: bool = False) -> None:
        run = self._running.pop(key, None)
        self._timeouts.pop(key, None)
        self._resend_after.pop(key, None)
        self._needs.pop(key, None)
        if run is not None:
            run.phase = Phase.FAILED if failed else Phase.DONE
        self._finished.add(key)

    def _store(self, slot: dict[int, Arrays], msg: RoundMessage) -> Output | None:
        """Keep the first copy of a contribution; report duplicates. None when stored."""
        previous = slot.get(msg.sender)
        if previous is None:
            slot[msg.sender] = msg.arrays
            return None
        kind = "duplicate" if _same(previous, msg.arrays) else "conflict"
        return Output(events=[self._anomaly(kind, msg)])

    def _forget_old(self, tag: str) -> Output:
        horizon = self._latest[tag] - self.window_steps
        out = Output()
        for key in [k for k in self._running if k[0] == tag and k[1] < horizon]:
            self._running[key].program.close()
            self._close(key, failed=True)
            out.events.append(Failed(self.party, tag, key[1], Superseded(tag, key[1])))
        self._finished = {k for k in self._finished if k[0] != tag or k[1] >= horizon}
        self._early = {k: v for k, v in self._early.items() if k[0] != tag or k[1] >= horizon}
        self.early_bytes = sum(_size(a) for slot in self._early.values() for a in slot.values())
        for old in [k for k in self._sent if k[0] == tag and k[1] < horizon]:
            self.sent_bytes -= sum(_size(a) for a in self._sent.pop(old).values())
        return out

    def _keep_sent(self, key: tuple[str, int, int], sent: dict[int, Arrays]) -> None:
        """Remember one round's sent contributions, forgetting the oldest beyond the bound."""
        if not sent:
            return
        self._sent[key] = sent
        self.sent_bytes += sum(_size(a) for a in sent.values())
        while self.sent_bytes > MAX_SENT_BYTES and len(self._sent) > 1:
            oldest = next(iter(self._sent))
            self.sent_bytes -= sum(_size(a) for a in self._sent.pop(oldest).values())

    @staticmethod
    def _anomaly(kind: str, msg: RoundMessage) -> Anomaly:
        return Anomaly(kind, msg.sender, msg.tag, msg.step, msg.round)


def _size(arrays: Arrays) -> int:
    """What buffering one contribution costs, in bytes (see :data:`MAX_EARLY_BYTES`)."""
    return _ENTRY_BYTES + sum(int(np.asarray(a).nbytes) for a in arrays.values())


def _same(a: Arrays, b: Arrays) -> bool:
    return a.keys() == b.keys() and all(
        np.asarray(a[k]).shape == np.asarray(b[k]).shape and np.array_equal(a[k], b[k]) for k in a
    )
