"""Tests of protocol.wire: round trips, strict rejection of bad input, and fuzzing."""

from __future__ import annotations

import contextlib
import math
import struct
from collections.abc import Callable
from dataclasses import replace
from typing import Any

import msgpack
import numpy as np
import numpy.typing as npt
import pytest
from hypothesis import HealthCheck, given, settings
from hypothesis import strategies as st
from hypothesis.extra import numpy as hnp

from swarmshare.protocol.errors import (
    ConfigError,
    EncodeError,
    LocalError,
    NonFinite,
    OversizedMessage,
    TruncatedMessage,
    UnsupportedVersion,
    WireError,
    WrongShape,
    WrongType,
)
from swarmshare.protocol.wire import (
    BROADCAST,
    KINDS,
    WIRE_VERSION,
    Envelope,
    Limits,
    Payload,
    decode_envelope,
    decode_payload,
    encode_envelope,
    encode_payload,
    envelope_header,
    expect_array,
    expect_meta,
)
from tests.fuzzing import mutated

INT64_MIN = -(2**63)
INT64_MAX = 2**63 - 1
# Loaded CI boxes make per-example timing meaningless; the suites are sized by example counts.
FAST = settings(deadline=None, suppress_health_check=[HealthCheck.too_slow])

# --- strategies ---------------------------------------------------------------------------------

names = st.text(min_size=1, max_size=12)
DTYPES: list[np.dtype[Any]] = [np.dtype("<f8"), np.dtype("<i8"), np.dtype("|u1"), np.dtype("|b1")]
dtypes = st.sampled_from(DTYPES)


@st.composite
def arrays(draw: st.DrawFn) -> npt.NDArray[Any]:
    dtype = draw(dtypes)
    shape = draw(hnp.array_shapes(min_dims=0, max_dims=4, min_side=0, max_side=4))
    elements = st.floats(allow_nan=False, allow_infinity=False) if dtype.kind == "f" else None
    array: npt.NDArray[Any] = draw(hnp.arrays(dtype, shape, elements=elements))
    if draw(st.booleans()) and dtype.itemsize > 1:
        # Big-endian input must come back little-endian with the same values.
        array = array.astype(dtype.newbyteorder(">"))
    return array


meta_values = st.one_of(
    st.booleans(),
    st.integers(INT64_MIN, INT64_MAX),
    st.floats(allow_nan=False, allow_infinity=False),
    st.text(max_size=20),
)
payloads = st.builds(
    Payload,
    arrays=st.dictionaries(names, arrays(), max_size=4),
    meta=st.dictionaries(names, meta_values, max_size=6),
)
envelopes = st.builds(
    Envelope,
    kind=st.sampled_from(KINDS),
    mission=st.text(min_size=1, max_size=20),
    step=st.integers(0, INT64_MAX),
    round=st.integers(0, INT64_MAX),
    sender=st.integers(0, INT64_MAX),
    session=st.integers(0, INT64_MAX),
    recipient=st.integers(BROADCAST, INT64_MAX),
    recipient_session=st.integers(0, INT64_MAX),
    seq=st.integers(0, INT64_MAX),
    timestamp_ns=st.integers(0, INT64_MAX),
    body=st.binary(max_size=64),
)


def make_envelope(**changes: Any) -> Envelope:
    env = Envelope(
        kind="round",
        mission="paper",
        step=7,
        round=2,
        sender=3,
        session=900,
        recipient=5,
        recipient_session=800,
        seq=1001,
        timestamp_ns=1_700_000_000_000_000_000,
        body=b"\x00ciphertext\xff",
    )
    return replace(env, **changes)


def make_payload() -> Payload:
    return Payload(
        arrays={
            "x": np.arange(12.0).reshape(3, 4),
            "ids": np.array([1, -2, 3], dtype=np.int64),
            "mask": np.array([True, False]),
            "raw": np.frombuffer(b"\x00\x01\xfe", dtype=np.uint8),
            "scalar": np.array(2.5),
            "empty": np.zeros((0, 3)),
        },
        meta={"agents": 6, "gain": 0.5, "mode": "state", "cached": True},
    )


def same_meta_value(a: object, b: object) -> bool:
    if type(a) is not type(b):
        return False
    if isinstance(a, float) and isinstance(b, float):
        return struct.pack("<d", a) == struct.pack("<d", b)
    return a == b


def assert_same_payload(got: Payload, want: Payload) -> None:
    assert set(got.arrays) == set(want.arrays)
    for name, array in want.arrays.items():
        decoded = got.arrays[name]
        assert decoded.dtype == array.dtype.newbyteorder("<")
        assert decoded.dtype.byteorder in ("=", "|", "<")
        assert decoded.shape == array.shape
        # Bytes, not values: -0.0 and 0.0 must survive as themselves.
        assert decoded.tobytes() == array.astype(decoded.dtype).tobytes()
        assert not decoded.flags.writeable
    assert set(got.meta) == set(want.meta)
    for name, value in want.meta.items():
        assert same_meta_value(got.meta[name], value), name


def raw_payload(**arrays_or_meta: Any) -> dict[str, Any]:
    """A payload as the plain map that goes on the wire, to tamper with before packing."""
    message: dict[str, Any] = {"v": WIRE_VERSION, "arrays": {}, "meta": {}}
    message.update(arrays_or_meta)
    return message


def raw_array(values: npt.NDArray[Any]) -> dict[str, Any]:
    return {"dtype": values.dtype.str, "shape": list(values.shape), "data": values.tobytes()}


def raw_envelope(**changes: Any) -> dict[str, Any]:
    message: dict[str, Any] = msgpack.unpackb(encode_envelope(make_envelope()))
    message.update(changes)
    return message


def pack(obj: object) -> bytes:
    data: bytes = msgpack.packb(obj, use_bin_type=True)
    return data


def rejects(
    decoder: Callable[[bytes], object], data: bytes, error: type[WireError], field: str
) -> None:
    with pytest.raises(error) as caught:
        decoder(data)
    assert caught.value.field == field, caught.value


# --- round trips --------------------------------------------------------------------------------


@FAST
@given(payloads)
def test_payload_round_trip(payload: Payload) -> None:
    assert_same_payload(decode_payload(encode_payload(payload)), payload)


@FAST
@given(envelopes)
def test_envelope_round_trip(env: Envelope) -> None:
    assert decode_envelope(encode_envelope(env)) == env


def test_fixed_payload_round_trip_and_read_only() -> None:
    payload = make_payload()
    decoded = decode_payload(encode_payload(payload))
    assert_same_payload(decoded, payload)
    with pytest.raises(ValueError):
        decoded.arrays["x"][0, 0] = 1.0
    with pytest.raises(TypeError):
        decoded.meta["agents"] = 7  # type: ignore[index]


def test_header_covers_every_field_but_body() -> None:
    env = make_envelope()
    assert envelope_header(env) == envelope_header(replace(env, body=b"other"))
    changes: dict[str, Any] = {
        "kind": "output",
        "mission": "other",
        "step": 8,
        "round": 3,
        "sender": 4,
        "session": 901,
        "recipient": BROADCAST,
        "recipient_session": 801,
        "seq": 1002,
        "timestamp_ns": 1,
    }
    headers = {envelope_header(replace(env, **{k: v})) for k, v in changes.items()}
    assert envelope_header(env) not in headers
    assert len(headers) == len(changes)


def test_header_is_canonical_msgpack_of_the_fields() -> None:
    env = make_envelope()
    header = msgpack.unpackb(envelope_header(env))
    assert list(header) == [
        "v",
        "kind",
        "mission",
        "step",
        "round",
        "sender",
        "session",
        "recipient",
        "recipient_session",
        "seq",
        "timestamp_ns",
    ]
    assert header["v"] == WIRE_VERSION and header["seq"] == env.seq


# --- truncation and size ------------------------------------------------------------------------


def test_every_prefix_of_an_envelope_is_truncated() -> None:
    data = encode_envelope(make_envelope())
    for end in range(len(data)):
        with pytest.raises(TruncatedMessage):
            decode_envelope(data[:end])


def test_every_prefix_of_a_payload_is_truncated() -> None:
    data = encode_payload(make_payload())
    for end in range(len(data)):
        with pytest.raises(TruncatedMessage):
            decode_payload(data[:end])


@settings(FAST, max_examples=60)
@given(payloads, st.data())
def test_random_prefixes_are_truncated(payload: Payload, data: st.DataObject) -> None:
    encoded = encode_payload(payload)
    end = data.draw(st.integers(0, len(encoded) - 1))
    with pytest.raises(TruncatedMessage):
        decode_payload(encoded[:end])


def test_trailing_bytes_are_rejected() -> None:
    rejects(decode_envelope, encode_envelope(make_envelope()) + b"\x00", WrongType, "<message>")
    rejects(decode_payload, encode_payload(make_payload()) + b"\xc0", WrongType, "<message>")


def test_oversized_input_is_refused_before_unpacking() -> None:
    limits = Limits(max_message_bytes=64)
    # 0xc1 is never valid msgpack: only a size check made before unpacking can win here.
    rejects(lambda d: decode_envelope(d, limits), b"\xc1" * 65, OversizedMessage, "<message>")
    rejects(lambda d: decode_payload(d, limits), b"\xc1" * 65, OversizedMessage, "<message>")
    big = encode_payload(Payload(arrays={"x": np.zeros(10)}))
    rejects(lambda d: decode_payload(d, limits), big, OversizedMessage, "<message>")


@pytest.mark.parametrize(
    "header",
    [
        b"\xdd\xff\xff\xff\xff",  # array32 of 4 G items
        b"\xdf\xff\xff\xff\xff",  # map32 of 4 G pairs
        b"\x81\xa4meta\xdf\x7f\xff\xff\xff",  # a nested huge map
        b"\xdb\x7f\xff\xff\xff",  # str32 of 2 GiB
        b"\xc6\xff\xff\xff\xff",  # bin32 of 4 GiB
    ],
)
def test_tiny_message_cannot_declare_a_huge_container(header: bytes) -> None:
    for decoder in (decode_envelope, decode_payload):
        with pytest.raises((WrongType, TruncatedMessage)):
            decoder(header)


def test_limits_on_counts_text_and_elements() -> None:
    limits = Limits(max_arrays=2, max_array_elements=10, max_text=8, max_meta=2)

    def decode(d: bytes) -> Payload:
        return decode_payload(d, limits)

    many = {f"a{i}": raw_array(np.zeros(1)) for i in range(3)}
    rejects(decode, pack(raw_payload(arrays=many)), OversizedMessage, "arrays")
    rejects(decode, pack(raw_payload(meta={"a": 1, "b": 2, "c": 3})), OversizedMessage, "meta")
    rejects(decode, pack(raw_payload(meta={"a": "x" * 9})), OversizedMessage, "meta.a")
    rejects(decode, pack(raw_payload(meta={"y" * 9: 1})), OversizedMessage, "meta")
    big = {"x": raw_array(np.zeros((4, 3)))}
    rejects(decode, pack(raw_payload(arrays=big)), OversizedMessage, "arrays.x.shape")
    # A zero dimension must not let an absurd one through to numpy.
    absurd = {"x": {"dtype": "<f8", "shape": [0, 2**62], "data": b""}}
    rejects(decode, pack(raw_payload(arrays=absurd)), OversizedMessage, "arrays.x.shape")


def test_limits_must_be_positive_integers() -> None:
    with pytest.raises(ConfigError) as caught:
        Limits(max_dims=0)
    assert caught.value.key == "limits.max_dims"
    with pytest.raises(ConfigError):
        Limits(max_text=True)


# --- version and key set ------------------------------------------------------------------------


@pytest.mark.parametrize("decoder", [decode_envelope, decode_payload])
def test_other_versions_are_unsupported(decoder: Callable[[bytes], object]) -> None:
    rejects(decoder, pack({"v": WIRE_VERSION + 1}), UnsupportedVersion, "v")
    rejects(decoder, pack({"v": 0, "anything": 1}), UnsupportedVersion, "v")
    rejects(decoder, pack({"v": "1"}), WrongType, "v")
    rejects(decoder, pack({"v": True}), WrongType, "v")
    rejects(decoder, pack({"kind": "round"}), WrongType, "v")
    rejects(decoder, pack([1, 2]), WrongType, "<message>")
    rejects(decoder, pack(1), WrongType, "<message>")


def test_unknown_and_missing_envelope_fields() -> None:
    rejects(decode_envelope, pack(raw_envelope(extra=1)), WrongType, "extra")
    names = ("kind", "mission", "step", "round", "sender", "session", "recipient", "seq", "body")
    for name in names:
        message = raw_envelope()
        del message[name]
        rejects(decode_envelope, pack(message), WrongType, name)
    with_bytes_key: dict[Any, Any] = raw_envelope()
    with_bytes_key[b"seq"] = 1  # a bytes key is not the text key "seq"
    rejects(decode_envelope, pack(with_bytes_key), WrongType, "b'seq'")


def test_unknown_and_missing_payload_fields() -> None:
    rejects(decode_payload, pack(raw_payload(extra={})), WrongType, "extra")
    rejects(decode_payload, pack({"v": WIRE_VERSION, "arrays": {}}), WrongType, "meta")
    spec = raw_array(np.zeros(2))
    rejects(
        decode_payload,
        pack(raw_payload(arrays={"x": {**spec, "order": "C"}})),
        WrongType,
        "arrays.x.order",
    )
    del spec["data"]
    rejects(decode_payload, pack(raw_payload(arrays={"x": spec})), WrongType, "arrays.x.data")


# --- wrong types --------------------------------------------------------------------------------


@pytest.mark.parametrize(
    ("name", "value"),
    [
        ("kind", "gossip"),
        ("kind", 1),
        ("mission", ""),
        ("mission", 5),
        ("mission", b"paper"),
        ("step", -1),
        ("step", True),
        ("step", 1.0),
        ("step", "1"),
        ("step", 2**63),
        ("step", 2**64 - 1),
        ("round", None),
        ("sender", -1),
        ("recipient", -2),
        ("recipient", False),
        ("session", -1),
        ("recipient_session", True),
        ("seq", -5),
        ("timestamp_ns", -1),
        ("body", "text"),
        ("body", None),
    ],
)
def test_envelope_field_types(name: str, value: object) -> None:
    rejects(decode_envelope, pack(raw_envelope(**{name: value})), WrongType, name)
    with pytest.raises(EncodeError) as caught:
        encode_envelope(make_envelope(**{name: value}))
    assert caught.value.field == name


def test_recipient_may_be_broadcast() -> None:
    env = make_envelope(recipient=BROADCAST)
    assert decode_envelope(encode_envelope(env)).recipient == BROADCAST


@pytest.mark.parametrize(
    ("meta", "error", "field"),
    [
        ({"a": None}, WrongType, "meta.a"),
        ({"a": [1]}, WrongType, "meta.a"),
        ({"a": {"b": 1}}, WrongType, "meta.a"),
        ({"a": b"x"}, WrongType, "meta.a"),
        ({"a": 2**63}, WrongType, "meta.a"),
        ({"a": float("nan")}, NonFinite, "meta.a"),
        ({"a": float("-inf")}, NonFinite, "meta.a"),
        ({"": 1}, WrongType, "meta"),
    ],
)
def test_meta_values(meta: dict[str, object], error: type[WireError], field: str) -> None:
    rejects(decode_payload, pack(raw_payload(meta=meta)), error, field)
    with pytest.raises(EncodeError) as caught:
        encode_payload(Payload(meta=meta))  # type: ignore[arg-type]
    assert caught.value.field == field


def test_meta_keeps_bool_int_and_float_apart() -> None:
    payload = decode_payload(encode_payload(Payload(meta={"b": True, "i": 1, "f": 1.0})))
    assert expect_meta(payload, "b", bool) is True
    assert expect_meta(payload, "i", int) == 1
    assert expect_meta(payload, "f", float) == 1.0
    with pytest.raises(WrongType) as caught:
        expect_meta(payload, "b", int)
    assert caught.value.field == "meta.b"
    with pytest.raises(WrongType):
        expect_meta(payload, "i", float)
    with pytest.raises(WrongType):
        expect_meta(payload, "missing", str)


@pytest.mark.parametrize(
    ("spec", "error", "field"),
    [
        ({"dtype": "<f4", "shape": [1], "data": b"\x00" * 4}, WrongType, "arrays.x.dtype"),
        ({"dtype": ">f8", "shape": [1], "data": b"\x00" * 8}, WrongType, "arrays.x.dtype"),
        ({"dtype": "|O", "shape": [1], "data": b"\x00" * 8}, WrongType, "arrays.x.dtype"),
        ({"dtype": 8, "shape": [1], "data": b"\x00" * 8}, WrongType, "arrays.x.dtype"),
        ({"dtype": "<f8", "shape": 1, "data": b"\x00" * 8}, WrongType, "arrays.x.shape"),
        ({"dtype": "<f8", "shape": [1.0], "data": b"\x00" * 8}, WrongType, "arrays.x.shape"),
        ({"dtype": "<f8", "shape": [True], "data": b"\x00" * 8}, WrongType, "arrays.x.shape"),
        ({"dtype": "<f8", "shape": [-1], "data": b""}, WrongShape, "arrays.x.shape"),
        ({"dtype": "<f8", "shape": [1] * 5, "data": b"\x00" * 8}, WrongShape, "arrays.x.shape"),
        ({"dtype": "<f8", "shape": [1] * 100, "data": b"\x00" * 8}, WrongType, "<message>"),
        ({"dtype": "<f8", "shape": [2], "data": b"\x00" * 8}, WrongShape, "arrays.x.data"),
        ({"dtype": "<f8", "shape": [1], "data": b"\x00" * 9}, WrongShape, "arrays.x.data"),
        ({"dtype": "<f8", "shape": [], "data": b""}, WrongShape, "arrays.x.data"),
        ({"dtype": "<f8", "shape": [1], "data": "\x00" * 8}, WrongType, "arrays.x.data"),
        ({"dtype": "|b1", "shape": [2], "data": b"\x01\x02"}, WrongType, "arrays.x.data"),
        (
            {"dtype": "<f8", "shape": [1], "data": struct.pack("<d", math.nan)},
            NonFinite,
            "arrays.x.data",
        ),
        (
            {"dtype": "<f8", "shape": [2], "data": struct.pack("<2d", 1.0, -math.inf)},
            NonFinite,
            "arrays.x.data",
        ),
    ],
)
def test_array_specs(spec: dict[str, object], error: type[WireError], field: str) -> None:
    rejects(decode_payload, pack(raw_payload(arrays={"x": spec})), error, field)


def test_too_many_dimensions_is_wrong_shape() -> None:
    limits = Limits(max_dims=2)
    spec = {"dtype": "<f8", "shape": [1, 1, 1], "data": b"\x00" * 8}
    rejects(
        lambda d: decode_payload(d, limits),
        pack(raw_payload(arrays={"x": spec})),
        WrongShape,
        "arrays.x.shape",
    )
    with pytest.raises(EncodeError) as caught:
        encode_payload(Payload(arrays={"x": np.zeros((1, 1, 1))}), limits=limits)
    assert caught.value.field == "arrays.x.shape"


def test_array_names_must_be_text() -> None:
    spec = raw_array(np.zeros(1))
    rejects(decode_payload, pack(raw_payload(arrays={b"x": spec})), WrongType, "arrays")
    rejects(decode_payload, pack(raw_payload(arrays={"": spec})), WrongType, "arrays")
    rejects(decode_payload, pack(raw_payload(arrays=[spec])), WrongType, "arrays")
    rejects(decode_payload, pack(raw_payload(arrays={"x": [spec]})), WrongType, "arrays.x")


# --- encoding refuses what decoding would refuse ------------------------------------------------


@pytest.mark.parametrize(
    ("value", "field"),
    [
        (np.array([1.0, np.nan]), "arrays.x.data"),
        (np.array([np.inf]), "arrays.x.data"),
        (np.zeros(2, dtype=np.float32), "arrays.x.dtype"),
        (np.zeros(2, dtype=np.int32), "arrays.x.dtype"),
        (np.zeros(2, dtype=complex), "arrays.x.dtype"),
        (np.array(["a"]), "arrays.x.dtype"),
        ([1.0, 2.0], "arrays.x"),
        (np.zeros((1, 1, 1, 1, 1)), "arrays.x.shape"),
    ],
)
def test_encode_payload_refuses(value: object, field: str) -> None:
    with pytest.raises(EncodeError) as caught:
        encode_payload(Payload(arrays={"x": value}))  # type: ignore[dict-item]
    assert caught.value.field == field
    assert isinstance(caught.value, LocalError)
    assert not isinstance(caught.value, WireError)


def test_encode_refuses_oversized_messages() -> None:
    limits = Limits(max_message_bytes=1024)
    with pytest.raises(EncodeError) as caught:
        encode_payload(Payload(arrays={"x": np.zeros(200)}), limits=limits)
    assert caught.value.field == "<message>"
    with pytest.raises(EncodeError):
        encode_envelope(make_envelope(body=b"\x00" * 2000), limits=limits)


def test_encode_refuses_unencodable_text() -> None:
    with pytest.raises(EncodeError) as caught:
        encode_envelope(make_envelope(mission="\ud800"))
    assert caught.value.field == "mission"


def test_envelope_header_validates() -> None:
    with pytest.raises(EncodeError) as caught:
        envelope_header(make_envelope(seq=-1))
    assert caught.value.field == "seq"


def test_non_contiguous_and_big_endian_arrays_encode() -> None:
    base = np.arange(20.0).reshape(4, 5)
    payload = Payload(arrays={"t": base.T, "s": base[::2, 1::2], "be": base.astype(">f8")})
    decoded = decode_payload(encode_payload(payload))
    np.testing.assert_array_equal(decoded.arrays["t"], base.T)
    np.testing.assert_array_equal(decoded.arrays["s"], base[::2, 1::2])
    np.testing.assert_array_equal(decoded.arrays["be"], base)
    assert decoded.arrays["be"].dtype == np.dtype("<f8")


# --- expect_array -------------------------------------------------------------------------------


def test_expect_array() -> None:
    payload = decode_payload(encode_payload(make_payload()))
    x = expect_array(payload, "x", shape=(3, 4), dtype=np.float64)
    assert x.shape == (3, 4)
    assert expect_array(payload, "x", shape=(None, 4)).shape == (3, 4)
    assert expect_array(payload, "ids", shape=None, dtype=np.int64).shape == (3,)
    assert expect_array(payload, "scalar", shape=()).shape == ()
    cases: list[tuple[str, dict[str, Any], type[WireError], str]] = [
        ("nope", {"shape": None}, WrongType, "arrays.nope"),
        ("x", {"shape": (3, 4), "dtype": np.int64}, WrongType, "arrays.x.dtype"),
        ("x", {"shape": (4, 3)}, WrongShape, "arrays.x.shape"),
        ("x", {"shape": (3, 4, 1)}, WrongShape, "arrays.x.shape"),
        ("x", {"shape": (None,)}, WrongShape, "arrays.x.shape"),
    ]
    for name, kwargs, error, field in cases:
        with pytest.raises(error) as caught:
            expect_array(payload, name, **kwargs)
        assert caught.value.field == field


# --- fuzzing: nothing but WireError may escape a decoder ---------------------------------------

SAMPLES = (
    encode_envelope(make_envelope()),
    encode_envelope(make_envelope(recipient=BROADCAST, body=b"")),
    encode_payload(make_payload()),
    encode_payload(Payload(meta={"k": -1.5, "s": "é"})),
)


def decode_both(data: bytes) -> None:
    for decoder in (decode_envelope, decode_payload):
        # Only WireError is allowed out; anything else fails the test.
        with contextlib.suppress(WireError):
            decoder(data)


@settings(FAST, max_examples=3000)
@given(st.binary(max_size=200))
def test_fuzz_arbitrary_bytes(data: bytes) -> None:
    decode_both(data)


@settings(FAST, max_examples=2000)
@given(mutated(st.sampled_from(SAMPLES)))
def test_fuzz_mutated_messages(data: bytes) -> None:
    decode_both(data)


msgpack_values = st.recursive(
    st.none()
    | st.booleans()
    | st.integers(-(2**63), 2**64 - 1)
    | st.floats()
    | st.text(max_size=8)
    | st.binary(max_size=16),
    lambda children: (
        st.lists(children, max_size=5)
        | st.dictionaries(st.text(max_size=8) | st.binary(max_size=4), children, max_size=5)
    ),
    max_leaves=12,
)


def fuzz_targets() -> list[dict[Any, Any]]:
    array_payload = raw_payload(arrays={"x": raw_array(np.ones(3))}, meta={"m": 1})
    return [raw_envelope(), array_payload]


@settings(FAST, max_examples=700)
@given(st.data(), msgpack_values)
def test_fuzz_one_field_replaced(data: st.DataObject, value: object) -> None:
    """A valid message with one field (top level, or inside an array spec) set to anything."""
    message = data.draw(st.sampled_from(fuzz_targets()))
    if "arrays" in message and data.draw(st.booleans()):
        spec = message["arrays"]["x"]
        spec[data.draw(st.sampled_from([*spec, "extra"]))] = value
    else:
        message[data.draw(st.sampled_from([*message, "extra"]))] = value
    decode_both(pack(message))
