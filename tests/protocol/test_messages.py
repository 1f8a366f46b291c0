"""The messages on the round topics and the greetings: what one server sends is what the
other reads, and a malformed one is refused naming what is wrong."""

from __future__ import annotations

import numpy as np
import pytest

from swarmshare.protocol.errors import WireError
from swarmshare.protocol.messages import (
    HEARTBEAT,
    RECOVERY_TAGS,
    Answer,
    Greeting,
    Input,
    RecoveryAnswer,
    RecoveryRefusal,
    RecoveryRequest,
    RoundPart,
    heartbeat,
    round_tag,
)
from swarmshare.protocol.separation import Contribution, PairShares, Separation
from swarmshare.protocol.wire import Payload, decode_payload, encode_payload

WHERE = {"agent": 0, "step": 3, "mission_steps": 10}


def through_the_wire(payload: Payload) -> Payload:
    return decode_payload(encode_payload(payload))


def test_each_recovery_message_reads_back_as_sent() -> None:
    request = RecoveryRequest((1, 4, 9), ("gain", "zero.3"))
    assert RecoveryRequest.parse(through_the_wire(request.payload())) == request
    gen = np.random.default_rng(0)
    words = {
        "gain": tuple(gen.normal(size=(8, 6)) for _ in range(3)),
        "zero.3": tuple(gen.normal(size=(64, 8)) for _ in range(3)),
    }
    answer = RecoveryAnswer(words)  # type: ignore[arg-type]
    back = RecoveryAnswer.parse(
        through_the_wire(answer.payload()), {"gain": (8, 6), "zero.3": (64, 8)}
    )
    for item, sent in words.items():
        for got, want in zip(back.shares[item], sent, strict=True):
            np.testing.assert_array_equal(got, want)
    refusal = RecoveryRefusal("not serving yet")
    assert RecoveryRefusal.parse(through_the_wire(refusal.payload())) == refusal
    tags = {m.payload().meta["tag"] for m in (request, answer, refusal)}
    assert tags == RECOVERY_TAGS


def test_a_malformed_recovery_message_names_what_is_wrong() -> None:
    answer = RecoveryAnswer({"gain": (np.zeros((2, 2)), np.zeros((2, 2)), np.zeros((2, 2)))})
    with pytest.raises(WireError, match=r"gain\.hi"):
        RecoveryAnswer.parse(answer.payload(), {"gain": (3, 2)})
    with pytest.raises(WireError, match=r"zero\.1\.hi"):
        RecoveryAnswer.parse(answer.payload(), {"gain": (2, 2), "zero.1": (2, 2)})
    bad = Payload(arrays={"helpers": np.array([1.0, 2.0])}, meta={"items": "gain"})
    with pytest.raises(WireError, match="helpers"):
        RecoveryRequest.parse(bad)
    with pytest.raises(WireError, match="items"):
        RecoveryRequest.parse(Payload(arrays={"helpers": np.array([1, 2])}))
    assert RecoveryRefusal.parse(Payload(meta={"reason": 3})).reason == "?"


def test_round_parts_requests_and_heartbeats_read_back_as_sent() -> None:
    part = RoundPart("gains", {"d": np.arange(6.0).reshape(2, 3)})
    back = RoundPart.parse(through_the_wire(part.payload()))
    assert (back.tag, back.request, list(back.arrays)) == ("gains", False, ["d"])
    np.testing.assert_array_equal(back.arrays["d"], part.arrays["d"])
    request = RoundPart.parse(through_the_wire(RoundPart("gains", {}, request=True).payload()))
    assert (request.tag, request.arrays, request.request) == ("gains", {}, True)
    assert round_tag(through_the_wire(part.payload())) == "gains"
    assert round_tag(through_the_wire(heartbeat())) == HEARTBEAT
    assert round_tag(Payload(meta={"tag": 3})) is None
    assert HEARTBEAT not in RECOVERY_TAGS


def test_a_round_part_of_the_wrong_kind_is_refused() -> None:
    with pytest.raises(WireError, match="tag"):
        RoundPart.parse(Payload(arrays={"d": np.zeros(2)}))
    with pytest.raises(WireError, match=r"arrays\.d\.dtype"):
        RoundPart.parse(Payload(arrays={"d": np.zeros(2, dtype=np.int64)}, meta={"tag": "x"}))
    # a request is only ever a literal true: anything else is a round part
    odd = RoundPart.parse(Payload(meta={"tag": "x", "request": 1}))
    assert not odd.request


def test_a_greeting_asks_only_when_it_says_so() -> None:
    assert Greeting.parse(through_the_wire(Greeting(True).payload())) == Greeting(True)
    assert Greeting.parse(through_the_wire(Greeting(False).payload())) == Greeting(False)
    assert Greeting.parse(Payload(meta={"ask": "yes"})) == Greeting(False)


def test_a_contribution_names_its_partners_and_is_as_long_as_they_say() -> None:
    """An input's contribution is read with the partners it covers (``sep_to``); one that
    covers its own sender, or whose words do not match the partners' count, is refused
    naming the array."""
    sep = Separation(4, 1.5, (0.0, 1.0), noise_ratio=10.0)
    covers = np.array([False, True, False, True])
    words = np.arange(2.0 * sep.size(2)).reshape(2, -1)
    sent = Input(np.zeros((2, 4)), Contribution(words, covers))
    got = Input.parse(through_the_wire(Payload(arrays=sent.arrays())), sep, **WHERE)
    assert got.contribution is not None
    np.testing.assert_array_equal(got.contribution.covers, covers)
    np.testing.assert_array_equal(got.contribution.words, words)
    itself = Input(np.zeros((2, 4)), Contribution(words, np.array([True, True, False, False])))
    with pytest.raises(WireError, match="sep_to"):
        Input.parse(through_the_wire(Payload(arrays=itself.arrays())), sep, **WHERE)
    longer = Input(np.zeros((2, 4)), Contribution(words, np.array([False, True, True, True])))
    with pytest.raises(WireError, match="sep"):
        Input.parse(through_the_wire(Payload(arrays=longer.arrays())), sep, **WHERE)


def test_an_answer_is_about_as_many_partners_as_it_says() -> None:
    sep = Separation(4, 1.5, (0.0, 1.0), noise_ratio=10.0)
    partners = np.array([False, True, True, False])
    pairs = PairShares(
        np.ones((2, 2)), np.zeros((2, 2)), np.ones((2, 2)), np.zeros((2, 2)), partners
    )
    sent = Answer((np.ones(2), np.zeros(2)), (0, 0, 0, 0), pairs, np.zeros(4, dtype=bool))
    arrays = sent.arrays()
    got = Answer.parse(
        through_the_wire(Payload(arrays=arrays)), agents=4, plan_steps=1, separation=sep
    )
    assert got.pairs is not None and got.pairs.m.shape == (2, 2)
    arrays["sep_valid"] = np.array([False, True, True, True])
    with pytest.raises(WireError, match="sep"):
        Answer.parse(
            through_the_wire(Payload(arrays=arrays)), agents=4, plan_steps=1, separation=sep
        )
