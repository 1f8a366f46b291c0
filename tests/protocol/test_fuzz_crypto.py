"""Malformed-input fuzzing of protocol.crypto: Channel.open, verify and ReplayWindow.

Properties: a forged, tampered or malformed ciphertext, signature or sequence number raises
only :class:`~protocol.errors.AuthenticationError` / :class:`~protocol.errors.ReplayError`
with a message; only the untouched message opens; and the replay window behaves exactly like
a plain set-based reference whatever sequence numbers arrive, in bounded memory.
"""

from __future__ import annotations

from typing import Any

import numpy as np
import pytest
from hypothesis import given
from hypothesis import strategies as st

from swarmshare.protocol.crypto import Channel, NodeKeys, ReplayWindow, sign, verify
from swarmshare.protocol.errors import AuthenticationError, ReplayError
from tests.fuzzing import cases, check_message, mutated, only_remote_errors

KEYS = {name: NodeKeys.generate(name) for name in ("server-0", "server-1", "agent-0")}
SENDER = Channel(KEYS["server-0"], KEYS["server-1"].public(), mission="paper")
RECEIVER = Channel(KEYS["server-1"], KEYS["server-0"].public(), mission="paper")
HEADER = b"\x89\xa1v\x01\xa4kind\xa5round" + bytes(range(40))
PLAINTEXT = b"\x83\xa1v\x01\xa6arrays\x80\xa4meta\x80" + b"p" * 50
SEQ = 1_700_000_000_000_000
BLOB = SENDER.seal(HEADER, PLAINTEXT, seq=SEQ)
SIGNED = sign(KEYS["agent-0"], HEADER, PLAINTEXT)

hostile_seqs = st.one_of(
    st.integers(-(2**64), 2**64),
    st.sampled_from([SEQ, SEQ + 1, SEQ - 1, 0, 2**63 - 1, 2**63, -1]),
    st.booleans(),
    st.floats(),
    st.none(),
    st.text(max_size=4),
    st.binary(max_size=8),
)


@cases(300)
@given(st.binary(max_size=120), st.binary(max_size=200), hostile_seqs)
def test_fuzz_open_arbitrary(header: bytes, blob: bytes, seq: Any) -> None:
    with only_remote_errors() as errors:
        RECEIVER.open(header, blob, seq=seq)
        raise AssertionError("a random ciphertext opened")
    assert all(isinstance(e, AuthenticationError) for e in errors)


@cases(400)
@given(
    st.sampled_from(["header", "blob", "seq"]),
    mutated(st.just(HEADER)),
    mutated(st.just(BLOB)),
    hostile_seqs,
)
def test_fuzz_open_tampered(part: str, header: bytes, blob: bytes, seq: Any) -> None:
    """Exactly one part of a sealed message replaced: it opens only if nothing changed."""
    args: dict[str, Any] = {"header": HEADER, "blob": BLOB, "seq": SEQ}
    args[part] = {"header": header, "blob": blob, "seq": seq}[part]
    unchanged = args[part] == {"header": HEADER, "blob": BLOB, "seq": SEQ}[part]
    unchanged = unchanged and type(args["seq"]) is int
    with only_remote_errors() as errors:
        assert RECEIVER.open(args["header"], args["blob"], seq=args["seq"]) == PLAINTEXT
        assert unchanged, f"a tampered {part} opened"
    assert all(isinstance(e, AuthenticationError) for e in errors)
    assert bool(errors) != unchanged


@cases(200)
@given(st.booleans(), mutated(st.just(HEADER)), mutated(st.just(SIGNED)))
def test_fuzz_verify_tampered(on_header: bool, header: bytes, blob: bytes) -> None:
    header, blob = (header, SIGNED) if on_header else (HEADER, blob)
    unchanged = (header, blob) == (HEADER, SIGNED)
    with only_remote_errors() as errors:
        assert verify(KEYS["agent-0"].public(), header, blob) == PLAINTEXT
        assert unchanged, "a tampered broadcast verified"
    assert all(isinstance(e, AuthenticationError) for e in errors)
    assert bool(errors) != unchanged


def test_a_signature_of_another_node_does_not_verify() -> None:
    with pytest.raises(AuthenticationError, match="bad signature") as caught:
        verify(KEYS["server-0"].public(), HEADER, SIGNED)
    check_message(caught.value)


# --- the replay window against a reference ------------------------------------------------------


class Reference:
    """The replay rule in its plainest form: a set of accepted numbers and the highest."""

    def __init__(self, size: int) -> None:
        self.size = size
        self.accepted: set[int] = set()
        self.highest = -1

    def fresh(self, seq: object) -> bool:
        if type(seq) is not int or seq < 0:
            return False
        if seq > self.highest:
            return True
        return self.highest - seq < self.size and seq not in self.accepted

    def record(self, seq: int) -> None:
        self.accepted.add(seq)
        self.highest = max(self.highest, seq)


ODD_SEQS: list[object] = [-1, -(2**63), 2**63, 2**64, True, False, 1.0, None, "7", b"\x01"]


def operations(size: int, seed: int) -> list[tuple[str, object, bool]]:
    """60 operations from one seed (cheap to draw): sequence numbers near the window's edges
    (as offsets from the highest, marked ``"near"``), far ahead, or not integers at all."""
    gen = np.random.default_rng(seed)
    ops: list[tuple[str, object, bool]] = []
    for _ in range(60):
        op = ("check", "update", "accept")[int(gen.integers(0, 3))]
        kind = int(gen.integers(0, 10))
        if kind < 6:
            seq: object = ("near", int(gen.integers(-2 * size - 2, 2 * size + 3)))
        elif kind < 8:
            seq = int(gen.integers(0, 2**62)) if kind == 6 else int(gen.integers(0, 3 * size + 1))
        else:
            seq = ODD_SEQS[int(gen.integers(0, len(ODD_SEQS)))]
        ops.append((op, seq, bool(gen.integers(0, 2))))
    return ops


def _forged() -> bytes:
    raise AuthenticationError("forged in the test")


@cases(300)
@given(st.sampled_from([1, 2, 3, 8, 63, 64, 65, 1024]), st.integers(0, 2**32))
def test_fuzz_replay_window_matches_the_reference(size: int, seed: int) -> None:
    window, ref = ReplayWindow(size), Reference(size)
    for op, given_seq, authentic in operations(size, seed):
        near = isinstance(given_seq, tuple)
        seq = ref.highest + given_seq[1] if isinstance(given_seq, tuple) else given_seq
        fresh = ref.fresh(seq)
        with only_remote_errors() as errors:
            if op == "check":
                window.check(seq)  # type: ignore[arg-type]
            elif op == "update":
                window.check_and_update(seq)  # type: ignore[arg-type]
                ref.record(seq)  # type: ignore[arg-type]
            elif authentic:
                assert window.accept(seq, lambda: b"ok") == b"ok"  # type: ignore[arg-type]
                ref.record(seq)  # type: ignore[arg-type]
            else:
                window.accept(seq, _forged)  # type: ignore[arg-type]
        forged = op == "accept" and not authentic and fresh
        assert all(isinstance(e, AuthenticationError if forged else ReplayError) for e in errors)
        assert bool(errors) == (not fresh or forged), (op, seq, near, fresh)
        assert window.highest == (ref.highest if ref.highest >= 0 else None)
        # Memory is the bitmap of the window, whatever numbers arrived.
        assert window._seen.bit_length() <= size
