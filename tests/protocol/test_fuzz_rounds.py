"""Malformed-input fuzzing of the round state machine (protocol.rounds.Machine.receive).

Hostile round messages (wrong shapes and dtypes, NaN, missing arrays, unknown tags, huge
steps and rounds, unknown senders) mixed into a legitimate computation. Properties: the
machine never raises; it reports only known events; its early buffer stays within its bound
(and its accounting exact); a program that a hostile contribution breaks fails alone, and
the machine computes correctly afterwards.
"""

from __future__ import annotations

from collections.abc import Generator
from typing import Any

import numpy as np
from hypothesis import given
from hypothesis import strategies as st

from swarmshare.protocol.errors import QuorumLost
from swarmshare.protocol.rounds import (
    Anomaly,
    Exchange,
    Failed,
    Finished,
    Machine,
    Output,
    Received,
    RoundMessage,
    Superseded,
)
from tests.fuzzing import cases

N = 5
ANOMALIES = {"stale", "too_early", "duplicate", "conflict", "overflow", "unexpected"}
SPECIALS = np.array([np.nan, np.inf, -np.inf, 1e308, 0.0])
#: Small, so that the fuzz reaches the bound.
EARLY_BYTES = 16 * 1024


def sum_rounds(party: int, rounds: int = 2) -> Generator[Exchange, Received, float]:
    """Each party sends (1,) per round; the result is the total."""
    total = 0.0
    for r in range(rounds):
        got = yield Exchange({p: {"v": np.array([float(party + r)])} for p in range(N)}, quorum=3)
        total += sum(float(a["v"].reshape(1)[0]) for a in got.values())
    return total


def legit(step: int, rnd: int, sender: int) -> RoundMessage:
    return RoundMessage("sum", step, rnd, sender, 0, {"v": np.array([float(sender + rnd)])})


def hostile_arrays(gen: np.random.Generator) -> dict[str, Any]:
    kind = int(gen.integers(0, 6))
    shape = tuple(int(d) for d in gen.integers(0, 5, int(gen.integers(0, 4))))
    values = gen.normal(0.0, 1.0, shape)
    if kind == 0:
        return {}
    if kind == 1:
        return {"w": values}
    if kind == 2 and values.size:
        values.flat[0] = SPECIALS[int(gen.integers(0, len(SPECIALS)))]
    if kind == 3:
        return {"v": values.astype(np.int64)}
    if kind == 4:
        return {"v": gen.normal(0.0, 1.0, int(gen.integers(0, 2000)))}
    return {"v": values, "extra": values}


def hostile_message(gen: np.random.Generator) -> RoundMessage:
    tag = ("sum", "sum", "zero", "", "é" * 40, f"t{int(gen.integers(0, 10**6))}")[
        int(gen.integers(0, 6))
    ]
    big = [0, 1, 2, 9, 10**6, 2**31, 2**63 - 1]
    step = int(gen.integers(0, 12)) if gen.integers(0, 2) else big[int(gen.integers(0, 7))]
    rnd = int(gen.integers(0, 4)) if gen.integers(0, 2) else big[int(gen.integers(0, 7))]
    sender = int(gen.integers(-2, N + 3)) if gen.integers(0, 4) else 2**40
    return RoundMessage(tag, step, rnd, sender, 0, hostile_arrays(gen))


def check_output(out: Output, machine: Machine) -> None:
    for event in out.events:
        assert isinstance(event, Finished | Failed | Anomaly)
        if isinstance(event, Anomaly):
            assert event.kind in ANOMALIES
    assert 0 <= machine.early_bytes <= machine.max_early_bytes
    buffered = machine._early.values()
    assert machine.early_bytes == sum(
        256 + sum(np.asarray(a).nbytes for a in arrays.values())
        for slot in buffered
        for arrays in slot.values()
    )


@cases(200)
@given(st.integers(0, 2**32), st.integers(1, 80))
def test_fuzz_hostile_round_messages(seed: int, count: int) -> None:
    gen = np.random.default_rng(seed)
    machine = Machine(0, N, round_timeout_s=1.0, window_steps=4, max_early_bytes=EARLY_BYTES)
    events = []
    now = 0.0
    for step in (3, 4):
        out = machine.start("sum", step, sum_rounds(0), now=now)
        check_output(out, machine)
        events += out.events
    for k in range(count):
        now += 0.01
        if gen.integers(0, 3) == 0:
            msg = legit(int(gen.integers(3, 5)), int(gen.integers(0, 2)), int(gen.integers(1, N)))
        else:
            msg = hostile_message(gen)
        out = machine.receive(msg, now=now)
        check_output(out, machine)
        events += out.events
        if k % 10 == 0:
            out = machine.poll(now=now)
            check_output(out, machine)
            events += out.events
    out = machine.poll(now=now + 10.0)
    check_output(out, machine)
    events += out.events
    for event in events:
        if isinstance(event, Failed):
            # quorum, supersession, or the program's own error on a hostile contribution
            # (a missing or misshapen "v"), which aborts that program only
            assert isinstance(event.error, QuorumLost | Superseded | KeyError | ValueError)
            assert str(event.error)
    # Whatever happened, a fresh computation with honest peers still comes out right.
    step = 10**6 + 5
    out = machine.start("sum", step, sum_rounds(0), now=now)
    for rnd in range(2):
        for sender in range(1, N):
            out.extend(machine.receive(legit(step, rnd, sender), now=now))
    done = [e for e in out.events if isinstance(e, Finished) and e.step == step]
    total = float(sum(p + r for r in range(2) for p in range(N)))
    assert done == [Finished(0, "sum", step, total, 2)]


def test_early_messages_beyond_the_bound_are_dropped_and_reported() -> None:
    machine = Machine(0, N, max_early_bytes=EARLY_BYTES)
    kinds = []
    for k in range(100):
        msg = RoundMessage(f"unknown-{k}", 2**62, 10**9, 1, 0, {"x": np.zeros(100)})
        kinds += [e.kind for e in machine.receive(msg, now=0.0).events if isinstance(e, Anomaly)]
    assert machine.early_bytes <= EARLY_BYTES
    per_message = 256 + 800
    assert kinds == ["overflow"] * (100 - EARLY_BYTES // per_message)
