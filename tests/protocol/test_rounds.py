"""The round state machine: buffering, duplicates, stale and early messages, quorum."""

from __future__ import annotations

from collections.abc import Generator

import numpy as np
import pytest
from hypothesis import given, settings
from hypothesis import strategies as st

from swarmshare.protocol.errors import LocalError, QuorumLost
from swarmshare.protocol.rounds import (
    Anomaly,
    Exchange,
    Failed,
    Finished,
    Machine,
    Phase,
    Received,
    Request,
    RoundMessage,
)
from swarmshare.protocol.simulation import Bus, Faults

N = 5


def sum_rounds(party: int, rounds: int = 3) -> Generator[Exchange, Received, float]:
    """Every party broadcasts a number each round; the result is the running total."""
    total = 0.0
    for r in range(rounds):
        mine = {"v": np.array([float(party + 10 * r)])}
        got = yield Exchange({p: mine for p in range(N)}, quorum=N)
        total += sum(float(a["v"][0]) for a in got.values())
    return total


EXPECTED = sum(p + 10 * r for r in range(3) for p in range(N))


def _msg(
    sender: int, recipient: int, *, step: int = 0, rnd: int = 0, v: float = 1.0
) -> RoundMessage:
    return RoundMessage("t", step, rnd, sender, recipient, {"v": np.array([v])})


@given(seed=st.integers(0, 10_000), duplicate=st.floats(0.0, 0.5))
@settings(max_examples=50, deadline=None)
def test_any_delivery_order_and_duplication_gives_the_same_result(
    seed: int, duplicate: float
) -> None:
    bus = Bus([Machine(p, N) for p in range(N)], faults=Faults(True, 0.0, duplicate, seed))
    results = bus.run("t", 0, sum_rounds)
    assert results == dict.fromkeys(range(N), EXPECTED)


def test_duplicates_are_idempotent_and_conflicts_flagged() -> None:
    m = Machine(0, N)
    m.start("t", 0, sum_rounds(0), now=0.0)
    assert m.receive(_msg(1, 0, v=1.0), now=0.0).events == []
    dup = m.receive(_msg(1, 0, v=1.0), now=0.0).events
    conflict = m.receive(_msg(1, 0, v=2.0), now=0.0).events
    assert [e.kind for e in dup if isinstance(e, Anomaly)] == ["duplicate"]
    assert [e.kind for e in conflict if isinstance(e, Anomaly)] == ["conflict"]


def test_early_messages_wait_for_their_round() -> None:
    m = Machine(0, N)
    m.start("t", 0, sum_rounds(0), now=0.0)
    # round 1 contributions arrive before round 0 is complete
    for s in range(1, N):
        assert m.receive(_msg(s, 0, rnd=1, v=100.0), now=0.0).events == []
    out = None
    for s in range(1, N):
        out = m.receive(_msg(s, 0, rnd=0, v=1.0), now=0.0)
    assert out is not None and out.messages  # round 1 opened and completed from the buffer
    assert m.phase("t", 0) is Phase.WAITING


def test_stale_messages_are_dropped_and_counted() -> None:
    m = Machine(0, N, window_steps=2)
    abandoned = []
    for step in range(5):
        abandoned += m.start("t", step, sum_rounds(0), now=0.0).events
    assert [(e.step, type(e.error).__name__) for e in abandoned if isinstance(e, Failed)] == [
        (0, "Superseded"),
        (1, "Superseded"),
    ]
    events = m.receive(_msg(1, 0, step=1), now=0.0).events
    assert [e.kind for e in events if isinstance(e, Anomaly)] == ["stale"]
    events = m.receive(_msg(1, 0, step=40), now=0.0).events
    assert [e.kind for e in events if isinstance(e, Anomaly)] == ["too_early"]


def test_round_completes_at_deadline_with_quorum() -> None:
    def program(party: int) -> Generator[Exchange, Received, int]:
        got = yield Exchange({p: {"v": np.array([1.0])} for p in range(N)}, quorum=3)
        return len(got)

    m = Machine(0, N, round_timeout_s=0.05)
    m.start("q", 0, program(0), now=0.0)
    m.receive(RoundMessage("q", 0, 0, 1, 0, {"v": np.array([1.0])}), now=0.01)
    m.receive(RoundMessage("q", 0, 0, 2, 0, {"v": np.array([1.0])}), now=0.02)
    assert m.poll(now=0.03).events == []
    done = m.poll(now=0.06).events
    assert done == [Finished(0, "q", 0, 3, 1)]


def test_round_fails_with_quorum_lost_naming_the_missing() -> None:
    def program(party: int) -> Generator[Exchange, Received, int]:
        got = yield Exchange({p: {"v": np.array([1.0])} for p in range(N)}, quorum=4)
        return len(got)

    m = Machine(0, N, round_timeout_s=0.05)
    m.start("q", 7, program(0), now=0.0)
    m.receive(RoundMessage("q", 7, 0, 3, 0, {"v": np.array([1.0])}), now=0.01)
    events = m.poll(now=0.1).events
    assert len(events) == 1 and isinstance(events[0], Failed)
    error = events[0].error
    assert isinstance(error, QuorumLost)
    assert (error.step, error.round, error.missing) == (7, 0, (1, 2, 4))


def test_liveliness_lets_a_round_complete_without_the_dead() -> None:
    def program(party: int) -> Generator[Exchange, Received, tuple[int, ...]]:
        got = yield Exchange({p: {"v": np.array([1.0])} for p in range(N)}, quorum=3)
        return tuple(got)

    m = Machine(0, N)
    m.start("q", 0, program(0), now=0.0)
    for s in (1, 2):
        m.receive(RoundMessage("q", 0, 0, s, 0, {"v": np.array([1.0])}), now=0.0)
    events = m.set_live({0, 1, 2}).events
    assert events == [Finished(0, "q", 0, (0, 1, 2), 1)]


def test_a_round_too_few_are_up_for_fails_at_once_naming_the_down() -> None:
    def program(party: int) -> Generator[Exchange, Received, int]:
        got = yield Exchange({p: {"v": np.array([1.0])} for p in range(N)}, quorum=4)
        return len(got)

    m = Machine(0, N, round_timeout_s=60.0)
    m.start("q", 0, program(0), now=0.0)
    m.receive(RoundMessage("q", 0, 0, 1, 0, {"v": np.array([1.0])}), now=0.0)
    assert m.set_live({0, 1, 2, 3}).events == []  # 4 up: party 2 and 3 may yet answer
    events = m.set_live({0, 1, 2}).events  # 3 up: the quorum of 4 can never be reached
    assert len(events) == 1 and isinstance(events[0], Failed)
    error = events[0].error
    assert isinstance(error, QuorumLost)
    assert (error.missing, error.down, error.received) == ((2,), (3, 4), 2)
    assert m.phase("q", 0) is Phase.DONE


def test_a_program_that_needs_a_party_fails_as_soon_as_it_is_down() -> None:
    def program(party: int) -> Generator[Exchange, Received, int]:
        got = yield Exchange({p: {"v": np.array([1.0])} for p in range(N)}, quorum=2)
        return len(got)

    needing, plain = Machine(0, N, round_timeout_s=60.0), Machine(0, N, round_timeout_s=60.0)
    needing.start("q", 0, program(0), now=0.0, needs=frozenset(range(N)))
    plain.start("q", 0, program(0), now=0.0)
    for m in (needing, plain):
        m.receive(RoundMessage("q", 0, 0, 1, 0, {"v": np.array([1.0])}), now=0.0)
    assert plain.set_live({0, 1, 2, 3}).events == []  # 2 and 3 may yet answer
    events = needing.set_live({0, 1, 2, 3}).events
    assert len(events) == 1 and isinstance(events[0], Failed)
    error = events[0].error
    assert isinstance(error, QuorumLost)
    assert (error.missing, error.down, error.needed) == ((2, 3, 4), (4,), N)
    # the next program of the tag needs only what it is given
    needing.start("q", 1, program(0), now=1.0, needs=frozenset({0, 1}))
    out = needing.receive(RoundMessage("q", 1, 0, 1, 0, {"v": np.array([1.0])}), now=1.0)
    assert out.events == []  # waits for 2 and 3, up
    assert needing.set_live({0, 1}).events == [Finished(0, "q", 1, 2, 1)]


def test_dropped_messages_cost_nothing_while_quorum_holds() -> None:
    def program(party: int) -> Generator[Exchange, Received, int]:
        got = yield Exchange({p: {"v": np.array([1.0])} for p in range(N)}, quorum=2)
        return len(got)

    bus = Bus([Machine(p, N) for p in range(N)], faults=Faults(True, 0.2, 0.0, 3))
    results = bus.run("q", 0, program)
    assert set(results) == set(range(N))
    assert all(2 <= k <= N for k in results.values())


def test_starting_the_same_program_twice_is_refused() -> None:
    m = Machine(0, N)
    m.start("t", 0, sum_rounds(0), now=0.0)
    with pytest.raises(ValueError, match="already started"):
        m.start("t", 0, sum_rounds(0), now=0.0)


@pytest.mark.parametrize("drop", [0.05, 0.2])
def test_lost_messages_are_sent_again_on_request(drop: float) -> None:
    """Rounds that wait for every sender complete although messages (and requests) are
    lost: a round asks the live senders it misses to send again until they have."""
    for seed in range(10):
        machines = [Machine(p, N, round_timeout_s=1.0, resend_after_s=0.02) for p in range(N)]
        bus = Bus(machines, faults=Faults(True, drop, 0.0, seed))
        assert bus.run("t", 0, sum_rounds) == dict.fromkeys(range(N), EXPECTED)
    assert bus.stats.requests > 0


def test_without_requests_a_lost_message_loses_the_round() -> None:
    """The control: the same losses with requests never sent (resend after the deadline)."""
    failures = 0
    for seed in range(10):
        machines = [Machine(p, N, round_timeout_s=1.0, resend_after_s=10.0) for p in range(N)]
        bus = Bus(machines, faults=Faults(True, 0.3, 0.0, seed))
        try:
            bus.run("t", 0, sum_rounds)
        except LocalError as error:
            assert isinstance(error.__cause__, QuorumLost)
            failures += 1
    assert failures == 10


def test_a_large_round_waits_for_its_messages_before_asking_for_them_again() -> None:
    """Five parties each sending 0.2 MB to each peer move 4 MB, 0.16 s at the assumed
    arrival rate: asking sooner would only have the peers send theirs twice. Every message
    that arrives restarts the wait."""
    big = np.zeros(25_000)  # 0.2 MB

    def program(party: int) -> Generator[Exchange, Received, int]:
        got = yield Exchange({p: {"v": big} for p in range(N)}, quorum=N)
        return len(got)

    m = Machine(0, N, round_timeout_s=10.0, resend_after_s=0.1)
    m.start("big", 0, program(0), now=0.0)
    assert m.poll(now=0.2).requests == []
    m.receive(RoundMessage("big", 0, 0, 1, 0, {"v": big}), now=0.25)
    assert m.poll(now=0.45).requests == []  # 0.2 s since the last message
    assert sorted(r.recipient for r in m.poll(now=0.52).requests) == [2, 3, 4]


def test_a_sender_seen_in_the_next_round_is_asked_at_once_for_the_one_lost_before() -> None:
    """A sender's next round comes only once it sent this one: the missing contribution was
    lost, and waiting out the round's patience (seconds in a setup that had learnt to wait)
    would only delay every server behind this one. Asked once; a sender this round does not
    wait for, or one already heard, is not asked."""
    one = {"v": np.array([1.0])}
    m = Machine(0, N, round_timeout_s=10.0, resend_after_s=5.0)
    m.start("t", 0, sum_rounds(0), now=0.0)
    m.settle(now=0.0)
    m.receive(RoundMessage("t", 0, 0, 1, 0, one), now=0.01)
    assert m.receive(RoundMessage("t", 0, 1, 1, 0, one), now=0.02).requests == []  # heard
    ahead = m.receive(RoundMessage("t", 0, 1, 2, 0, one), now=0.03).requests
    assert ahead == [Request("t", 0, 0, sender=0, recipient=2)]
    assert m.receive(RoundMessage("t", 0, 2, 2, 0, one), now=0.04).requests == []  # once
    assert m.poll(now=1.0).requests == []  # the others are only late: the patience holds


def test_a_request_is_answered_with_the_same_contribution_only_for_its_recipient() -> None:
    m = Machine(1, N, round_timeout_s=10.0, resend_after_s=0.1)
    first = m.start("t", 0, sum_rounds(1), now=0.0).messages
    to_zero = next(msg for msg in first if msg.recipient == 0)
    again = m.resend(Request("t", 0, 0, sender=0, recipient=1)).messages
    assert again == [to_zero]
    assert m.resend(Request("t", 0, 5, sender=0, recipient=1)).messages == []  # not reached
    assert m.resend(Request("t", 0, 0, sender=0, recipient=2)).messages == []  # not for m
    # a waiting round asks the senders it misses, at doubling intervals (its few bytes add
    # microseconds to the wait)
    wait = m.resend_after_s + 0.001
    asked = m.poll(now=wait).requests
    assert sorted(r.recipient for r in asked) == [0, 2, 3, 4]
    assert m.poll(now=wait * 2.5).requests == []
    assert len(m.poll(now=wait * 3).requests) == 4
    assert len(m.poll(now=wait * 7).requests) == 4
    assert len(m.poll(now=wait * 11).requests) == 4  # the wait stops growing


def test_a_program_asks_again_after_its_own_patience() -> None:
    """Work in the background (zero-mask deals) waits longer before asking than a step's
    rounds: its peers reach it steps apart, and asking sooner only has them send twice."""
    m = Machine(0, N, round_timeout_s=10.0, resend_after_s=0.05)
    m.start("step", 0, sum_rounds(0), now=0.0)
    m.start("deal", 0, sum_rounds(0), now=0.0, resend_after_s=0.5)
    asked = {r.tag for r in m.poll(now=0.1).requests}
    assert asked == {"step"}
    assert {r.tag for r in m.poll(now=0.6).requests} == {"step", "deal"}


def test_a_round_counts_its_senders_silence_from_when_its_program_stopped_computing() -> None:
    """The shell settles the machine after each call: a second of arithmetic before a round
    opened is not a second of silence from its senders (the round would ask them at once
    for messages that are only just on their way)."""
    m = Machine(0, N, round_timeout_s=10.0, resend_after_s=0.1)
    m.start("t", 0, sum_rounds(0), now=0.0)
    m.settle(now=1.0)  # the program computed until 1.0 before its first round went out
    assert m.poll(now=1.05).requests == []
    assert sorted(r.recipient for r in m.poll(now=1.11).requests) == [1, 2, 3, 4]


def test_a_program_whose_rounds_usually_wait_long_asks_only_after_that_long() -> None:
    """On a crowded host a computation's peers answer half a second apart: once its rounds
    have waited so, a round of it asks only past the usual wait (the mean plus four
    deviations), while another program's rounds still ask after ``resend_after_s``."""
    m = Machine(0, N, round_timeout_s=20.0, resend_after_s=0.05)
    m.start("slow", 0, sum_rounds(0, rounds=6), now=0.0)
    now = 0.0
    for rnd in range(4):
        m.settle(now=now)
        now += 0.5
        for sender in range(1, N):
            m.receive(RoundMessage("slow", 0, rnd, sender, 0, {"v": np.array([1.0])}), now=now)
    m.settle(now=now)
    m.start("fast", 0, sum_rounds(0), now=now)
    m.settle(now=now)
    # waits of 0.5 s: mean 0.5, deviation 0.25 then 3/4 of it each time: 0.105
    assert {r.tag for r in m.poll(now=now + 0.8).requests} == {"fast"}
    assert "slow" in {r.tag for r in m.poll(now=now + 1.0).requests}


def test_a_round_asks_five_times_before_its_deadline_however_long_its_program_waited() -> None:
    """A setup's first rounds wait seconds for peers still loading; a later round that lost
    a contribution must still ask for it often enough before its deadline (a message and
    its answer can each be lost)."""
    m = Machine(0, N, round_timeout_s=60.0, resend_after_s=0.05)
    m.start("setup", 0, sum_rounds(0, rounds=3), now=0.0)
    now = 0.0
    for rnd in range(2):  # two rounds that waited 30 s, without asking
        m.settle(now=now)
        now += 30.0
        for sender in range(1, N):
            m.receive(RoundMessage("setup", 0, rnd, sender, 0, {"v": np.array([1.0])}), now=now)
    m.settle(now=now)
    for sender in range(2, N):  # party 1's contribution to the last round was lost
        m.receive(RoundMessage("setup", 0, 2, sender, 0, {"v": np.array([1.0])}), now=now)
    asks = 0
    for tick in range(1, 600):
        asks += len(m.poll(now=now + 0.1 * tick).requests)
    assert asks >= 5


def test_a_round_that_had_to_ask_does_not_teach_its_program_to_wait() -> None:
    """Karn's rule: a round completed after a request measured the request, not the wait."""
    m = Machine(0, N, round_timeout_s=10.0, resend_after_s=0.05)
    m.start("t", 0, sum_rounds(0), now=0.0)
    m.settle(now=0.0)
    assert len(m.poll(now=0.06).requests) == N - 1
    for sender in range(1, N):
        m.receive(RoundMessage("t", 0, 0, sender, 0, {"v": np.array([1.0])}), now=3.0)
    m.settle(now=3.0)
    assert len(m.poll(now=3.06).requests) == N - 1


def test_a_machine_says_whether_a_program_runs() -> None:
    """What lets a node's poller sleep while nothing waits on a deadline."""
    machines = [Machine(p, N, round_timeout_s=1.0) for p in range(N)]
    assert not any(m.running for m in machines)
    out = [m.start("t", 0, sum_rounds(p, rounds=1), now=0.0) for p, m in enumerate(machines)]
    assert all(m.running for m in machines)
    for sent in out:
        for msg in sent.messages:
            machines[msg.recipient].receive(msg, now=0.0)
    assert not any(m.running for m in machines)
