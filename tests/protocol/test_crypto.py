"""Tests of protocol.crypto: keys, roster, pairwise AEAD, signatures and replay windows."""

from __future__ import annotations

from dataclasses import replace
from typing import Any

import msgpack
import pytest
from hypothesis import given, settings
from hypothesis import strategies as st

from swarmshare.protocol.crypto import (
    Channel,
    NodeKeys,
    PublicKeys,
    ReplayWindow,
    Roster,
    pairwise_key,
    sign,
    verify,
)
from swarmshare.protocol.errors import (
    AuthenticationError,
    ConfigError,
    LocalError,
    RemoteError,
    ReplayError,
    SchemeError,
    SequenceError,
    UnknownPeer,
)
from swarmshare.protocol.wire import BROADCAST, Envelope, envelope_header

MISSION = "paper"


@pytest.fixture(scope="module")
def alice() -> NodeKeys:
    return NodeKeys.generate("agent-1")


@pytest.fixture(scope="module")
def bob() -> NodeKeys:
    return NodeKeys.generate("server-3")


@pytest.fixture(scope="module")
def eve() -> NodeKeys:
    return NodeKeys.generate("server-9")


def make_envelope(**changes: Any) -> Envelope:
    env = Envelope(
        kind="input",
        mission=MISSION,
        step=12,
        round=0,
        sender=1,
        session=400,
        recipient=3,
        recipient_session=300,
        seq=500,
        timestamp_ns=1_700_000_000_000_000_000,
        body=b"",
    )
    return replace(env, **changes)


HEADER_CHANGES: dict[str, Any] = {
    "kind": "output",
    "mission": "other",
    "step": 13,
    "round": 1,
    "sender": 2,
    "recipient": BROADCAST,
    "seq": 501,
    "timestamp_ns": 1,
}

# --- keys and roster ----------------------------------------------------------------------------


def test_private_keys_round_trip(alice: NodeKeys) -> None:
    loaded = NodeKeys.from_private_bytes("agent-1", alice.to_private_bytes())
    assert loaded.node == "agent-1"
    assert loaded.public() == alice.public()
    assert repr(alice) == "NodeKeys(node='agent-1')"  # no key material in logs


def test_private_keys_for_another_node_are_refused(alice: NodeKeys) -> None:
    with pytest.raises(ConfigError) as caught:
        NodeKeys.from_private_bytes("agent-2", alice.to_private_bytes())
    assert caught.value.key == "node_keys.node"


@pytest.mark.parametrize(
    "mutate",
    [
        lambda m: m.update(v=2),
        lambda m: m.update(v=True),
        lambda m: m.update(x25519=m["x25519"][:31]),
        lambda m: m.update(ed25519=m["ed25519"] + b"\x00"),
        lambda m: m.update(ed25519="text"),
        lambda m: m.update(extra=1),
        lambda m: m.pop("x25519"),
    ],
)
def test_bad_private_key_files_are_refused(alice: NodeKeys, mutate: Any) -> None:
    message = msgpack.unpackb(alice.to_private_bytes())
    mutate(message)
    with pytest.raises(ConfigError):
        NodeKeys.from_private_bytes("agent-1", msgpack.packb(message))


@pytest.mark.parametrize("data", [b"", b"\xc1", b"\x93\x01\x02\x03", b"\x81\xc4\x01v\x01"])
def test_garbage_key_files_are_refused(data: bytes) -> None:
    with pytest.raises(ConfigError):
        NodeKeys.from_private_bytes("agent-1", data)
    with pytest.raises(ConfigError):
        Roster.from_bytes(data)


def test_roster_round_trip_and_lookup(alice: NodeKeys, bob: NodeKeys) -> None:
    roster = Roster([bob.public(), alice.public()])
    loaded = Roster.from_bytes(roster.to_bytes())
    assert loaded == roster
    assert sorted(loaded) == ["agent-1", "server-3"]
    assert loaded["server-3"] == bob.public()
    assert "server-4" not in loaded
    assert loaded.get("server-4") is None
    with pytest.raises(UnknownPeer) as caught:
        loaded["server-4"]
    assert caught.value.node == "server-4"
    assert isinstance(caught.value, LocalError)
    assert "server-4" in str(caught.value)


def test_roster_refuses_duplicates(alice: NodeKeys, bob: NodeKeys) -> None:
    with pytest.raises(ConfigError) as caught:
        Roster([alice.public(), bob.public(), alice.public()])
    assert caught.value.key == "roster.agent-1"
    # A file listing a name twice is refused too; a map would have hidden the duplicate.
    entry = {"node": "agent-1", "x25519": b"\x01" * 32, "ed25519": b"\x02" * 32}
    with pytest.raises(ConfigError):
        Roster.from_bytes(msgpack.packb({"v": 1, "nodes": [entry, entry]}))


@pytest.mark.parametrize(
    "entry",
    [
        {"node": "a", "x25519": b"\x01" * 31, "ed25519": b"\x02" * 32},
        {"node": "a", "x25519": b"\x01" * 32, "ed25519": b"\x02" * 33},
        {"node": "", "x25519": b"\x01" * 32, "ed25519": b"\x02" * 32},
        {"node": 7, "x25519": b"\x01" * 32, "ed25519": b"\x02" * 32},
        {"node": "a", "x25519": "x" * 32, "ed25519": b"\x02" * 32},
        {"node": "a", "x25519": b"\x01" * 32},
        [b"\x01" * 32],
    ],
)
def test_roster_refuses_bad_entries(entry: object) -> None:
    with pytest.raises(ConfigError):
        Roster.from_bytes(msgpack.packb({"v": 1, "nodes": [entry]}))


def test_public_keys_validate_lengths() -> None:
    with pytest.raises(ConfigError) as caught:
        PublicKeys("a", b"\x00" * 32, b"\x00" * 31)
    assert caught.value.key == "roster.a.ed25519"


# --- pairwise keys ------------------------------------------------------------------------------


def test_both_sides_derive_the_same_key(alice: NodeKeys, bob: NodeKeys) -> None:
    ab = pairwise_key(alice, bob.public(), mission=MISSION)
    ba = pairwise_key(bob, alice.public(), mission=MISSION)
    assert ab == ba
    assert len(ab) == 32


def test_keys_differ_by_mission_and_pair(alice: NodeKeys, bob: NodeKeys, eve: NodeKeys) -> None:
    paper = pairwise_key(alice, bob.public(), mission=MISSION)
    assert pairwise_key(alice, bob.public(), mission="paper-2") != paper
    assert pairwise_key(alice, eve.public(), mission=MISSION) != paper
    assert pairwise_key(bob, eve.public(), mission=MISSION) != paper


def test_no_key_with_oneself_or_a_small_order_point(alice: NodeKeys) -> None:
    with pytest.raises(SchemeError):
        pairwise_key(alice, alice.public(), mission=MISSION)
    zero = PublicKeys("server-0", bytes(32), alice.public().ed25519)
    with pytest.raises(ConfigError) as caught:
        pairwise_key(alice, zero, mission=MISSION)
    assert caught.value.key == "roster.server-0.x25519"
    with pytest.raises(ConfigError):
        pairwise_key(alice, zero, mission="")


# --- AEAD channel -------------------------------------------------------------------------------


def channels(a: NodeKeys, b: NodeKeys, mission: str = MISSION) -> tuple[Channel, Channel]:
    return Channel(a, b.public(), mission=mission), Channel(b, a.public(), mission=mission)


def test_aead_round_trip_both_directions(alice: NodeKeys, bob: NodeKeys) -> None:
    a, b = channels(alice, bob)
    header = envelope_header(make_envelope())
    blob = a.seal(header, b"share of x", seq=500)
    assert b"share of x" not in blob
    assert b.open(header, blob, seq=500) == b"share of x"
    back_header = envelope_header(make_envelope(sender=3, recipient=1, seq=7))
    assert a.open(back_header, b.seal(back_header, b"reply", seq=7), seq=7) == b"reply"


def test_directions_use_different_nonces(alice: NodeKeys, bob: NodeKeys) -> None:
    # Same key, same seq, same header and plaintext: only the direction byte differs.
    a, b = channels(alice, bob)
    header = envelope_header(make_envelope())
    from_a = a.seal(header, b"same", seq=1)
    from_b = b.seal(header, b"same", seq=1)
    assert from_a != from_b
    with pytest.raises(AuthenticationError):
        a.open(header, from_a, seq=1)  # a's own message does not open as one from b


def test_flipping_any_bit_of_the_blob_fails(alice: NodeKeys, bob: NodeKeys) -> None:
    a, b = channels(alice, bob)
    header = envelope_header(make_envelope())
    blob = a.seal(header, b"0123456789", seq=500)
    for bit in range(len(blob) * 8):
        tampered = bytearray(blob)
        tampered[bit // 8] ^= 1 << (bit % 8)
        with pytest.raises(AuthenticationError):
            b.open(header, bytes(tampered), seq=500)
    for bad in (blob[:-1], blob + b"\x00", b"", blob[:16]):
        with pytest.raises(AuthenticationError):
            b.open(header, bad, seq=500)


@pytest.mark.parametrize(("name", "value"), HEADER_CHANGES.items())
def test_a_different_header_fails(alice: NodeKeys, bob: NodeKeys, name: str, value: Any) -> None:
    a, b = channels(alice, bob)
    env = make_envelope()
    blob = a.seal(envelope_header(env), b"payload", seq=env.seq)
    with pytest.raises(AuthenticationError):
        b.open(envelope_header(replace(env, **{name: value})), blob, seq=env.seq)


def test_a_different_seq_fails(alice: NodeKeys, bob: NodeKeys) -> None:
    a, b = channels(alice, bob)
    header = envelope_header(make_envelope())
    blob = a.seal(header, b"payload", seq=500)
    with pytest.raises(AuthenticationError):
        b.open(header, blob, seq=501)


def test_wrong_key_or_mission_fails(alice: NodeKeys, bob: NodeKeys, eve: NodeKeys) -> None:
    header = envelope_header(make_envelope())
    blob = Channel(alice, bob.public(), mission=MISSION).seal(header, b"payload", seq=1)
    with pytest.raises(AuthenticationError):
        Channel(eve, alice.public(), mission=MISSION).open(header, blob, seq=1)
    with pytest.raises(AuthenticationError):
        Channel(bob, alice.public(), mission="paper-2").open(header, blob, seq=1)
    # Eve knows both public keys but not a private one: her own channel to bob is another key.
    forged = Channel(eve, bob.public(), mission=MISSION).seal(header, b"forged", seq=2)
    with pytest.raises(AuthenticationError):
        Channel(bob, alice.public(), mission=MISSION).open(header, forged, seq=2)


def test_seal_refuses_reused_or_bad_seq(alice: NodeKeys, bob: NodeKeys) -> None:
    a, _ = channels(alice, bob)
    header = envelope_header(make_envelope())
    a.seal(header, b"one", seq=10)
    for seq in (10, 9, -1, 2**63, True):
        with pytest.raises(SequenceError):
            a.seal(header, b"two", seq=seq)
    a.seal(header, b"three", seq=11)


def test_open_refuses_bad_seq_as_authentication_failure(alice: NodeKeys, bob: NodeKeys) -> None:
    _, b = channels(alice, bob)
    with pytest.raises(AuthenticationError):
        b.open(b"", b"\x00" * 32, seq=-1)


# Module-level keys: hypothesis runs the body many times and fixtures are not reset between.
ALICE = NodeKeys.generate("agent-7")
BOB = NodeKeys.generate("server-7")


@settings(deadline=None, max_examples=150)
@given(
    plaintext=st.binary(max_size=300),
    header=st.binary(max_size=80),
    seq=st.integers(0, 2**63 - 1),
)
def test_aead_round_trip_property(plaintext: bytes, header: bytes, seq: int) -> None:
    a = Channel(ALICE, BOB.public(), mission=MISSION)
    b = Channel(BOB, ALICE.public(), mission=MISSION)
    assert b.open(header, a.seal(header, plaintext, seq=seq), seq=seq) == plaintext


# --- signatures ---------------------------------------------------------------------------------


def test_signature_round_trip(bob: NodeKeys) -> None:
    header = envelope_header(make_envelope(recipient=BROADCAST, kind="model"))
    blob = sign(bob, header, b"control payload")
    assert verify(bob.public(), header, blob) == b"control payload"
    assert verify(bob.public(), header, sign(bob, header, b"")) == b""


def test_flipping_any_bit_of_a_signed_blob_fails(bob: NodeKeys) -> None:
    header = envelope_header(make_envelope(recipient=BROADCAST))
    blob = sign(bob, header, b"payload")
    for bit in range(len(blob) * 8):
        tampered = bytearray(blob)
        tampered[bit // 8] ^= 1 << (bit % 8)
        with pytest.raises(AuthenticationError):
            verify(bob.public(), header, bytes(tampered))
    for bad in (blob[:-1], blob[:63], b"", b"x" + blob):
        with pytest.raises(AuthenticationError):
            verify(bob.public(), header, bad)


@pytest.mark.parametrize(("name", "value"), {**HEADER_CHANGES, "recipient": 4}.items())
def test_signature_binds_the_header(bob: NodeKeys, name: str, value: Any) -> None:
    env = make_envelope(recipient=BROADCAST)
    blob = sign(bob, envelope_header(env), b"payload")
    with pytest.raises(AuthenticationError):
        verify(bob.public(), envelope_header(replace(env, **{name: value})), blob)


def test_signature_with_wrong_key_fails(bob: NodeKeys, eve: NodeKeys) -> None:
    header = envelope_header(make_envelope(recipient=BROADCAST))
    with pytest.raises(AuthenticationError):
        verify(eve.public(), header, sign(bob, header, b"payload"))
    with pytest.raises(AuthenticationError):
        verify(bob.public(), header, sign(eve, header, b"payload"))


def test_signature_does_not_move_bytes_between_header_and_payload(bob: NodeKeys) -> None:
    blob = sign(bob, b"head", b"er-payload")
    with pytest.raises(AuthenticationError):
        verify(bob.public(), b"header", blob[:-64][2:] + blob[-64:])


# --- replay window ------------------------------------------------------------------------------


def test_replay_is_rejected() -> None:
    window = ReplayWindow()
    window.check(5)
    window.check_and_update(5)
    assert window.highest == 5
    with pytest.raises(ReplayError):
        window.check(5)
    with pytest.raises(ReplayError):
        window.check_and_update(5)
    assert isinstance(ReplayError("x"), RemoteError)


def test_out_of_order_within_window_is_accepted_once() -> None:
    window = ReplayWindow(size=8)
    for seq in (10, 7, 3, 9):
        window.check_and_update(seq)
    for seq in (10, 7, 3, 9):
        with pytest.raises(ReplayError):
            window.check(seq)
    window.check_and_update(8)
    assert window.highest == 10


def test_too_old_is_rejected() -> None:
    window = ReplayWindow(size=8)
    window.check_and_update(100)
    window.check_and_update(93)  # 7 behind: the oldest slot still in the window
    with pytest.raises(ReplayError, match="older"):
        window.check(92)
    window.check_and_update(101)
    with pytest.raises(ReplayError, match="older"):
        window.check(93)
    with pytest.raises(ReplayError):
        window.check(-1)


def test_a_big_jump_forgets_the_window_in_bounded_memory() -> None:
    window = ReplayWindow(size=64)
    window.check_and_update(3)
    window.check_and_update(2**62)
    with pytest.raises(ReplayError):
        window.check(3)
    window.check_and_update(2**62 - 1)
    # The memory bound is the point, so look inside.
    assert window._seen.bit_length() <= 64
    assert window.highest == 2**62


def test_check_does_not_record() -> None:
    window = ReplayWindow()
    window.check(1)
    window.check(1)
    assert window.highest is None


def test_accept_records_only_after_authentication(alice: NodeKeys, bob: NodeKeys) -> None:
    a, b = channels(alice, bob)
    window = ReplayWindow()
    header = envelope_header(make_envelope())
    good = a.seal(header, b"payload", seq=500)
    forged = bytes(len(good))
    with pytest.raises(AuthenticationError):
        window.accept(500, lambda: b.open(header, forged, seq=500))
    assert window.highest is None  # a forgery burnt nothing
    assert window.accept(500, lambda: b.open(header, good, seq=500)) == b"payload"
    calls: list[int] = []
    with pytest.raises(ReplayError):
        window.accept(500, lambda: calls.append(1))
    assert calls == []  # a replay is refused before any decryption work


def test_window_size_must_be_positive() -> None:
    for size in (0, -1, True):
        with pytest.raises(ConfigError):
            ReplayWindow(size=size)


@settings(deadline=None, max_examples=200)
@given(st.lists(st.integers(0, 300), max_size=60), st.integers(1, 64))
def test_window_matches_a_model(seqs: list[int], size: int) -> None:
    """Against a set-based model: accept iff unseen and within ``size`` of the highest."""
    window = ReplayWindow(size=size)
    seen: set[int] = set()
    for seq in seqs:
        fresh = seq not in seen and (not seen or seq > max(seen) - size)
        if fresh:
            window.check_and_update(seq)
            seen.add(seq)
        else:
            with pytest.raises(ReplayError):
                window.check_and_update(seq)
