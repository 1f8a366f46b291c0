"""Malformed-input fuzzing of the wire decoder (protocol.wire): raw bytes, mutated valid
messages, and structured messages with one part made hostile (types swapped, huge lengths,
deep nesting, NaN and infinity, wrong dtypes, shapes and sizes).

Properties: only a :class:`~protocol.errors.WireError` naming its field escapes; whatever
decodes satisfies every invariant the receivers rely on; memory is bounded by the input, not
by what it declares (a 10 GB array claim is refused at once). Sizes: see tests/fuzzing.py.
"""

from __future__ import annotations

import math
import time
import tracemalloc
from collections.abc import Callable
from typing import Any

import msgpack
import numpy as np
import pytest
from hypothesis import event, given
from hypothesis import strategies as st

from swarmshare.protocol.errors import OversizedMessage, TruncatedMessage, WireError, WrongType
from swarmshare.protocol.wire import (
    DEFAULT_LIMITS,
    KINDS,
    WIRE_VERSION,
    Envelope,
    Payload,
    decode_envelope,
    decode_payload,
    encode_envelope,
    encode_payload,
)
from tests.fuzzing import cases, huge_headers, mutated, only_remote_errors

LIMITS = DEFAULT_LIMITS
#: What decoding any message may allocate besides a small multiple of its own size (the
#: unpacker, error objects and their tracebacks).
UNPACKER_BYTES = 256 * 1024

# --- valid messages to start from ---------------------------------------------------------------


def envelope_map(**fields: Any) -> dict[str, Any]:
    message: dict[str, Any] = {
        "v": WIRE_VERSION,
        "kind": "round",
        "mission": "paper",
        "step": 12,
        "round": 3,
        "sender": 2,
        "session": 1,
        "recipient": 5,
        "recipient_session": 1,
        "seq": 1_700_000_000_000_000,
        "timestamp_ns": 1_700_000_000_000_000_000,
        "body": b"\x00" * 40,
    }
    message.update(fields)
    return message


def array_spec(array: np.ndarray) -> dict[str, Any]:
    return {"dtype": array.dtype.str, "shape": list(array.shape), "data": array.tobytes()}


def payload_map(**fields: Any) -> dict[str, Any]:
    message: dict[str, Any] = {
        "v": WIRE_VERSION,
        "arrays": {
            "x": array_spec(np.linspace(-1.0, 1.0, 4)),
            "basis": array_spec(np.arange(6, dtype="<i8")),
            "sep_valid": array_spec(np.array([True, False, True])),
        },
        "meta": {"tag": "gains", "n": 3, "f": 0.5, "ok": True},
    }
    message.update(fields)
    return message


def pack(obj: object) -> bytes:
    data: bytes = msgpack.packb(obj, use_bin_type=True)
    return data


SAMPLES = [
    pack(envelope_map()),
    pack(envelope_map(recipient=-1, body=b"")),
    pack(payload_map()),
    pack(payload_map(arrays={}, meta={})),
    encode_envelope(Envelope("input", "m", 0, 0, 1001, 7, 3, 7, 1, 1, b"\xff" * 100)),
    encode_payload(Payload(arrays={"u": np.zeros((3, 2)), "b": np.zeros(0, dtype=np.uint8)})),
]

# --- hostile parts ------------------------------------------------------------------------------

packable_ints = st.integers(-(2**63), 2**64 - 1)
#: Text around Limits.max_text (256), made cheaply.
long_text = st.builds(lambda n, c: c * n, st.integers(250, 300), st.sampled_from("aé😀"))
scalars = st.one_of(
    st.none(),
    st.booleans(),
    packable_ints,
    st.sampled_from([-1, 0, 1, 2**31, 2**63 - 1, 2**63, 2**64 - 1, -(2**63)]),
    st.floats(),
    st.text(max_size=8),
    long_text,
    st.binary(max_size=24),
)
hostile = st.recursive(
    scalars,
    lambda children: (
        st.lists(children, max_size=4)
        | st.dictionaries(st.text(max_size=6) | packable_ints, children, max_size=4)
    ),
    max_leaves=5,
)
dtype_codes = st.one_of(
    st.sampled_from(["<f8", "<i8", "|u1", "|b1"]),
    st.sampled_from([">f8", "<f4", "<i4", "|O", "|V8", "<c16", "<M8[s]", "f8", "", "<U4"]),
    hostile,
)
shapes = st.one_of(
    st.lists(st.integers(0, 6), max_size=4),
    st.lists(st.integers(-(2**63), 2**63 - 1), max_size=6),
    st.lists(st.sampled_from([0, 1, -1, 10**6, 10**6 + 1, 2**31, 2**62]), max_size=5),
    hostile,
)
SPECIALS = np.array([math.nan, math.inf, -math.inf, 0.0, 1e308, -0.0, 5e-324], dtype="<f8")
WIRE_DTYPES = ("<f8", "<i8", "|u1", "|b1")


def random_payload(seed: int) -> dict[str, Any]:
    """A valid payload map of 0-4 arrays and 0-3 meta entries, built from one seed (cheap)."""
    gen = np.random.default_rng(seed)
    arrays = {}
    for k in range(int(gen.integers(0, 5))):
        dtype = WIRE_DTYPES[int(gen.integers(0, 4))]
        shape = tuple(int(d) for d in gen.integers(0, 4, int(gen.integers(0, 4))))
        values = gen.normal(0.0, 1e3, shape)
        arrays[f"a{k}"] = array_spec(np.asarray(values > 0 if dtype == "|b1" else values, dtype))
    meta = {f"m{k}": [1, -2.5, "x", True][k] for k in range(int(gen.integers(0, 4)))}
    return payload_map(arrays=arrays, meta=meta)


def mutate_data(draw: st.DrawFn, spec: dict[Any, Any]) -> None:
    """Poison an array's bytes: NaN or infinity, bool bytes above 1, wrong length, not bytes."""
    data = spec["data"]
    how = draw(st.sampled_from(["special", "bool", "resize", "replace"]))
    if (
        how == "special"
        and spec["dtype"] == "<f8"
        and isinstance(data, bytes)
        and data
        and len(data) % 8 == 0
    ):
        floats = np.frombuffer(data, dtype="<f8").copy()
        floats[draw(st.integers(0, len(floats) - 1))] = SPECIALS[draw(st.integers(0, 6))]
        spec["data"] = floats.tobytes()
    elif how == "bool" and spec["dtype"] == "|b1" and isinstance(data, bytes) and data:
        raw = bytearray(data)
        raw[draw(st.integers(0, len(raw) - 1))] = draw(st.integers(2, 255))
        spec["data"] = bytes(raw)
    elif how == "resize" and isinstance(data, bytes):
        cut = draw(st.integers(-9, 9))
        spec["data"] = data[:cut] if cut < 0 else data + b"\x00" * cut
    else:
        spec["data"] = draw(st.binary(max_size=80) | hostile)


TARGETS = ("dtype", "shape", "data", "spec", "name", "arrays", "meta_value", "meta_key", "top")


@st.composite
def hostile_payload(draw: st.DrawFn) -> dict[Any, Any]:
    """A valid payload with 1-3 of its parts made hostile (see :data:`TARGETS`)."""
    message = random_payload(draw(st.integers(0, 2**32)))
    for _ in range(draw(st.integers(1, 3))):
        target = draw(st.sampled_from(TARGETS))
        arrays, meta = message.get("arrays"), message.get("meta")
        specs = (
            [v for v in arrays.values() if isinstance(v, dict)] if isinstance(arrays, dict) else []
        )
        if target in ("dtype", "shape", "data", "spec") and specs:
            spec = draw(st.sampled_from(specs))
            if target == "dtype" and "dtype" in spec:
                spec["dtype"] = draw(dtype_codes)
            elif target == "shape" and "shape" in spec:
                spec["shape"] = draw(shapes)
            elif target == "data" and {"data", "dtype"} <= spec.keys():
                mutate_data(draw, spec)
            elif spec:
                swap_fields(draw, spec)
        elif target == "name" and isinstance(arrays, dict) and arrays:
            old = draw(st.sampled_from(sorted(arrays, key=repr)))
            arrays[draw(st.text(max_size=10) | long_text | packable_ints)] = arrays.pop(old)
        elif target == "arrays" and isinstance(arrays, dict):
            extra = {f"z{k}": arrays.get("a0", {}) for k in range(draw(st.integers(60, 70)))}
            message["arrays"] = draw(st.sampled_from([extra, arrays | {"h": draw(hostile)}]))
        elif target == "meta_value" and isinstance(meta, dict):
            meta[draw(st.text(max_size=6))] = draw(hostile)
        elif target == "meta_key" and isinstance(meta, dict):
            meta[draw(long_text | packable_ints | st.just(""))] = 1
        else:
            swap_fields(draw, message)
    return message


@st.composite
def hostile_envelope(draw: st.DrawFn) -> dict[Any, Any]:
    message = envelope_map(kind=draw(st.sampled_from(KINDS)))
    return swap_fields(draw, message)


def swap_fields(draw: st.DrawFn, message: dict[Any, Any]) -> dict[Any, Any]:
    """Swap 1-3 fields for hostile values; sometimes delete one or add an unknown one."""
    for _ in range(draw(st.integers(1, 3))):
        message[draw(st.sampled_from(sorted(message, key=repr)))] = draw(hostile)
    if message and draw(st.integers(0, 7)) == 0:
        del message[draw(st.sampled_from(sorted(message, key=repr)))]
    if draw(st.integers(0, 7)) == 0:
        message[draw(st.text(max_size=6) | packable_ints)] = draw(hostile)
    return message


def nested(depth: int, kind: str) -> bytes:
    """A msgpack value ``depth`` containers deep."""
    opener = {"list": b"\x91", "map": b"\x81\xa1k"}[kind]
    return opener * depth + b"\xc0"


# --- what a decoded message must satisfy -------------------------------------------------------


def check_envelope(env: Envelope) -> None:
    assert env.kind in KINDS
    assert 0 < len(env.mission) <= LIMITS.max_text
    for name in ("step", "round", "sender", "seq", "timestamp_ns"):
        value = getattr(env, name)
        assert type(value) is int and 0 <= value < 2**63
    assert type(env.recipient) is int and -1 <= env.recipient < 2**63
    assert type(env.body) is bytes
    assert decode_envelope(encode_envelope(env)) == env


def check_payload(payload: Payload) -> None:
    assert len(payload.arrays) <= LIMITS.max_arrays and len(payload.meta) <= LIMITS.max_meta
    for name, array in payload.arrays.items():
        assert type(name) is str and 0 < len(name) <= LIMITS.max_text
        assert array.dtype.str in ("<f8", "<i8", "|u1", "|b1")
        assert array.ndim <= LIMITS.max_dims and array.size <= LIMITS.max_array_elements
        assert not array.flags.writeable
        if array.dtype.kind == "f":
            assert np.isfinite(array).all()
        if array.dtype.kind == "b":
            assert set(array.view(np.uint8).ravel().tolist()) <= {0, 1}
    for value in payload.meta.values():
        assert type(value) in (int, float, str, bool)
        if type(value) is float:
            assert math.isfinite(value)
    again = decode_payload(encode_payload(payload))
    assert again.arrays.keys() == payload.arrays.keys() and again.meta == payload.meta


def decode_all(data: bytes) -> None:
    """Both decoders: a WireError naming its field, or a message that checks out."""
    checks: dict[str, Callable[[bytes], None]] = {
        "decode_envelope": lambda raw: check_envelope(decode_envelope(raw)),
        "decode_payload": lambda raw: check_payload(decode_payload(raw)),
    }
    for name, check in checks.items():
        with only_remote_errors() as errors:
            check(data)
        assert all(isinstance(e, WireError) for e in errors)
        outcome = type(errors[0]).__name__ if errors else "accepted"
        event(f"{name}: {outcome}")


# --- the fuzz tests -----------------------------------------------------------------------------


@cases(400)
@given(st.binary(max_size=600))
def test_fuzz_raw_bytes(data: bytes) -> None:
    decode_all(data)


@cases(600)
@given(mutated(st.sampled_from(SAMPLES)))
def test_fuzz_mutated_valid_messages(data: bytes) -> None:
    decode_all(data)


@cases(300)
@given(hostile_payload())
def test_fuzz_structured_payloads(message: dict[Any, Any]) -> None:
    decode_all(pack(message))


@cases(200)
@given(hostile_envelope())
def test_fuzz_structured_envelopes(message: dict[Any, Any]) -> None:
    decode_all(pack(message))


@cases(50)
@given(st.integers(1, 200_000), st.sampled_from(["list", "map"]))
def test_fuzz_deep_nesting(depth: int, kind: str) -> None:
    decode_all(nested(depth, kind))
    decode_all(
        pack(payload_map(meta={"deep": 0})).replace(
            b"\xa4deep\x00", b"\xa4deep" + nested(depth, kind)
        )
    )


@cases(100)
@given(hostile_payload() | st.builds(pack, hostile_envelope()).map(lambda b: {"raw": b}))
def test_fuzz_memory_is_bounded_by_the_input(message: dict[Any, Any]) -> None:
    """Peak allocation while decoding stays within a small multiple of the input size: a
    declared length or shape never sizes an allocation by itself."""
    data = message["raw"] if set(message) == {"raw"} else pack(message)
    tracemalloc.start()
    try:
        tracemalloc.reset_peak()
        before, _ = tracemalloc.get_traced_memory()
        for decoder in (decode_envelope, decode_payload):
            with only_remote_errors():
                decoder(data)
        _, peak = tracemalloc.get_traced_memory()
    finally:
        tracemalloc.stop()
    assert peak - before <= 8 * len(data) + UNPACKER_BYTES


@cases(100)
@given(huge_headers, st.binary(max_size=32))
def test_fuzz_declared_huge_lengths(header: bytes, tail: bytes) -> None:
    decode_all(header + tail)
    decode_all(pack(payload_map())[:-6] + header + tail)


# --- a 10 GB claim ------------------------------------------------------------------------------

TEN_GB = 10 * 1024**3


@pytest.mark.parametrize(
    "shape",
    [[TEN_GB // 8], [100_000, 13_422], [1250, 1000, 1000], [2**40, 0], [1_000_001]],
    ids=["flat", "2d", "3d", "zero-times-huge", "one-over-the-limit"],
)
def test_a_message_claiming_a_10_gb_array_is_refused_fast(shape: list[int]) -> None:
    spec = {"dtype": "<f8", "shape": shape, "data": b"\x00" * 64}
    data = pack(payload_map(arrays={"x": spec}))
    tracemalloc.start()
    started = time.perf_counter()
    try:
        with pytest.raises(OversizedMessage) as caught:
            decode_payload(data)
        _, peak = tracemalloc.get_traced_memory()
    finally:
        tracemalloc.stop()
    assert time.perf_counter() - started < 0.5
    assert peak < UNPACKER_BYTES
    assert caught.value.field == "arrays.x.shape"
    assert "limit" in caught.value.reason


def test_a_bin_header_claiming_4_gib_is_refused_before_reading() -> None:
    data = pack(payload_map(arrays={"x": {"dtype": "<f8", "shape": [1], "data": b""}}))
    forged = data.replace(b"\xc4\x00", b"\xc6\xff\xff\xff\xff", 1)
    started = time.perf_counter()
    with pytest.raises((WrongType, TruncatedMessage)) as caught:
        decode_payload(forged + b"\x00" * 1024)
    assert caught.value.field == "<message>"
    assert time.perf_counter() - started < 0.5
