"""Versioned msgpack codec for swarmshare messages, with strict validation.

Two message kinds travel between nodes:

- :class:`Envelope`, the routed outer message. Its header (every field but the body, see
  :func:`envelope_header`) is public and is the associated data of the AEAD or the signed
  prefix of a broadcast, so routing metadata cannot be changed without detection.
- :class:`Payload`, the inner plaintext: named numpy arrays and a few scalars.

On the wire each is one msgpack map carrying ``"v": WIRE_VERSION``. An array is the map
``{"dtype": "<f8", "shape": [..], "data": <bin>}`` with little-endian C-order bytes.

Decoding trusts nothing: the size is checked before unpacking, msgpack is told the largest
container it may allocate, and every field is checked for type, range, shape and finiteness.
Every failure is a :class:`~protocol.errors.WireError` subclass naming the field, so a receiver
can count and drop a bad message with one ``except WireError``. Encoding runs the same checks
and raises :class:`~protocol.errors.EncodeError`, so a bad message fails where it is built
rather than at every receiver.
"""

from __future__ import annotations

import math
import re
from collections.abc import Mapping, Sequence
from dataclasses import dataclass, field, fields
from types import MappingProxyType
from typing import Any, Final, TypeVar

import msgpack
import numpy as np
import numpy.typing as npt

from swarmshare.protocol.errors import (
    ConfigError,
    EncodeError,
    NonFinite,
    OversizedMessage,
    TruncatedMessage,
    UnsupportedVersion,
    WireError,
    WrongShape,
    WrongType,
)

WIRE_VERSION: Final = 2
KINDS: Final = ("input", "round", "output", "model", "hello")
BROADCAST: Final = -1
"""The ``recipient`` of a message addressed to every node."""

MetaValue = int | float | str | bool

_MESSAGE: Final = "<message>"
_INT64_MIN: Final = -(2**63)
_INT64_MAX: Final = 2**63 - 1
# Bytes per character in the worst case of UTF-8; msgpack limits strings in bytes.
_UTF8_MAX_BYTES: Final = 4
# Floor of msgpack's container limits: the envelope map has ten keys, and a shape list a little
# longer than max_dims should reach the codec's own check (WrongShape) rather than fail in msgpack.
_SMALL_CONTAINER: Final = 16
# Field names must stay decodable even under a tiny Limits.max_text.
_LONGEST_KEY: Final = 16
_READ_SIZE: Final = 16 * 1024

_DTYPES: Final[Mapping[str, np.dtype[Any]]] = MappingProxyType(
    {
        "<f8": np.dtype("<f8"),
        "<i8": np.dtype("<i8"),
        "|u1": np.dtype("|u1"),
        "|b1": np.dtype("|b1"),
    }
)
# Either byte order is accepted when encoding; the wire is always little-endian.
_WIRE_CODES: Final[Mapping[np.dtype[Any], str]] = MappingProxyType(
    {
        **{dtype.newbyteorder(">"): code for code, dtype in _DTYPES.items()},
        **{dtype: code for code, dtype in _DTYPES.items()},
    }
)

_HEADER_FIELDS: Final = (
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
)
_ENVELOPE_KEYS: Final = frozenset({"v", *_HEADER_FIELDS, "body"})
_PAYLOAD_KEYS: Final = frozenset({"v", "arrays", "meta"})
_ARRAY_KEYS: Final = frozenset({"dtype", "shape", "data"})

_T = TypeVar("_T", int, float, str, bool)

#: A node index, step or timestamp as this code writes it in a key or a name: ASCII digits,
#: no sign, no leading zero, at most 18 of them (an int64). ``str.isdigit`` alone would pass
#: "²", which ``int`` refuses.
_DECIMAL = re.compile(r"0|[1-9][0-9]{0,17}")


def decimal(text: str) -> int | None:
    """The number written in ``text`` in canonical decimal (see :data:`_DECIMAL`), else None."""
    return int(text) if _DECIMAL.fullmatch(text) else None


@dataclass(frozen=True)
class Limits:
    """Bounds on what a decoder accepts; a message beyond any of them is rejected.

    Attributes
    ----------
    max_message_bytes:
        Largest encoded message, checked before unpacking.
    max_array_elements:
        Largest number of elements in one array (and in any one dimension).
    max_arrays:
        Largest number of arrays in one payload (a Beaver round of the gain computation
        sends four per product, hi and lo of X - A and Y - B: up to ~600 at the longest
        horizon).
    max_dims:
        Largest number of dimensions of one array.
    max_text:
        Longest text field (mission, array and meta names, meta strings), in characters.
    max_meta:
        Largest number of meta entries in one payload.

    Raises
    ------
    ConfigError
        If a limit is not a positive integer.
    """

    max_message_bytes: int = 4 * 1024 * 1024
    max_array_elements: int = 1_000_000
    max_arrays: int = 1024
    max_dims: int = 4
    max_text: int = 256
    max_meta: int = 64

    def __post_init__(self) -> None:
        for item in fields(self):
            value = getattr(self, item.name)
            if type(value) is not int or value < 1:
                raise ConfigError(
                    f"limits.{item.name}", f"must be a positive integer, not {value!r}"
                )


DEFAULT_LIMITS: Final = Limits()


@dataclass(frozen=True)
class Envelope:
    """The routed outer message.

    Attributes
    ----------
    kind:
        One of :data:`KINDS`.
    mission:
        Mission name (non-empty text).
    step, round:
        Control step and protocol round the message belongs to (>= 0).
    sender:
        Party id of the sender (>= 0).
    session:
        The sender's session: a number it picks when it starts, greater than any it used
        before (>= 0).
    recipient:
        Party id of the recipient, or :data:`BROADCAST` (-1).
    recipient_session:
        The recipient's session as the sender knows it (0 in a broadcast envelope: each
        recipient's is in its own header, :func:`envelope_headers`).
    seq:
        Per-sender strictly increasing sequence number (>= 0): AEAD nonce material and replay key.
    timestamp_ns:
        Sender's clock when the message was made, in nanoseconds (>= 0).
    body:
        Ciphertext, or a signed payload for broadcasts.
    """

    kind: str
    mission: str
    step: int
    round: int
    sender: int
    session: int
    recipient: int
    recipient_session: int
    seq: int
    timestamp_ns: int
    body: bytes


_ENVELOPE_FIELDS: Final = tuple(item.name for item in fields(Envelope))


@dataclass(frozen=True, eq=False)
class Payload:
    """The inner plaintext of a message.

    Equality is identity: ``==`` on numpy arrays is elementwise, so a field-wise comparison would
    be ambiguous. Payloads returned by :func:`decode_payload` hold read-only mappings and arrays.

    Attributes
    ----------
    arrays:
        Named arrays of dtype float64, int64, uint8 or bool; float arrays must be finite.
    meta:
        Named scalars (int in the int64 range, finite float, text, bool).
    """

    arrays: Mapping[str, npt.NDArray[Any]] = field(default_factory=dict)
    meta: Mapping[str, MetaValue] = field(default_factory=dict)


# --- scalar checks, shared by encoding and decoding (they raise WireError) ---------------------


def _type_name(value: object) -> str:
    return type(value).__name__


def _short(value: object) -> str:
    # Reasons end up in logs; a peer's 4 MiB value must not.
    text = repr(value)
    return text if len(text) <= 40 else f"{text[:37]}..."


def _join(prefix: str, key: str) -> str:
    return f"{prefix}.{key}" if prefix else key


def _check_int(value: object, where: str, *, lo: int) -> int:
    # `type(...) is int` rather than isinstance: bool is an int subclass and must not pass.
    if type(value) is not int:
        raise WrongType(where, f"expected an integer, got {_type_name(value)}")
    if not _INT64_MIN <= value <= _INT64_MAX:
        raise WrongType(where, f"{value} is outside the int64 range")
    if value < lo:
        raise WrongType(where, f"{value} is below the minimum {lo}")
    return value


def _check_text(value: object, where: str, limits: Limits, *, allow_empty: bool = False) -> str:
    if type(value) is not str:
        raise WrongType(where, f"expected text, got {_type_name(value)}")
    if not value and not allow_empty:
        raise WrongType(where, "must not be empty")
    if len(value) > limits.max_text:
        raise OversizedMessage(where, f"{len(value)} characters, limit {limits.max_text}")
    try:
        value.encode("utf-8")
    except UnicodeEncodeError as exc:
        raise WrongType(where, "text is not encodable as UTF-8") from exc
    return value


def _check_kind(value: object) -> str:
    if type(value) is not str or value not in KINDS:
        raise WrongType("kind", f"{_short(value)} is not one of {list(KINDS)}")
    return value


def _check_bytes(value: object, where: str) -> bytes:
    if type(value) is not bytes:
        raise WrongType(where, f"expected bytes, got {_type_name(value)}")
    return value


def _check_map(value: object, where: str) -> Mapping[Any, Any]:
    if type(value) is dict:  # what msgpack gives; the ABC check below is slow
        return value
    if not isinstance(value, Mapping):
        raise WrongType(where or _MESSAGE, f"expected a map, got {_type_name(value)}")
    return value


def _check_keys(obj: Mapping[Any, Any], prefix: str, expected: frozenset[str]) -> None:
    if obj.keys() == expected:
        return
    for key in obj:
        if key not in expected:
            # An empty or non-text key still has to name something.
            name = key if type(key) is str and key else _short(key)
            raise WrongType(_join(prefix, name), "unknown field")
    for key in sorted(expected):
        if key not in obj:
            raise WrongType(_join(prefix, key), "missing field")


def _check_version(obj: Mapping[Any, Any]) -> None:
    # The version is checked before the key set: another version may have other keys.
    if "v" not in obj:
        raise WrongType("v", "missing field")
    version = obj["v"]
    if type(version) is not int:
        raise WrongType("v", f"expected an integer, got {_type_name(version)}")
    if version != WIRE_VERSION:
        raise UnsupportedVersion("v", f"version {version}, this build speaks {WIRE_VERSION}")


def _open_message(obj: object, expected: frozenset[str]) -> Mapping[Any, Any]:
    message = _check_map(obj, "")
    _check_version(message)
    _check_keys(message, "", expected)
    return message


# --- arrays -------------------------------------------------------------------------------------


def _check_dtype_code(value: object, where: str) -> np.dtype[Any]:
    if type(value) is not str or value not in _DTYPES:
        raise WrongType(where, f"{_short(value)} is not one of {sorted(_DTYPES)}")
    return _DTYPES[value]


def _wire_code(dtype: np.dtype[Any], where: str) -> str:
    code = _WIRE_CODES.get(dtype)
    if code is None:
        raise WrongType(where, f"dtype {dtype} is not one of {sorted(_DTYPES)}")
    return code


def _check_shape(value: object, where: str, limits: Limits) -> tuple[int, ...]:
    if type(value) is not list:
        raise WrongType(where, f"expected a list of integers, got {_type_name(value)}")
    if len(value) > limits.max_dims:
        raise WrongShape(where, f"{len(value)} dimensions, limit {limits.max_dims}")
    for dim in value:
        if type(dim) is not int:
            raise WrongType(where, f"dimension {_short(dim)} is not an integer")
        if dim < 0:
            raise WrongShape(where, f"negative dimension {dim}")
        # Each dimension is bounded too: with a zero elsewhere the product alone would let
        # an absurd dimension through to numpy.
        if dim > limits.max_array_elements:
            raise OversizedMessage(where, f"dimension {dim}, limit {limits.max_array_elements}")
    count = math.prod(value)
    if count > limits.max_array_elements:
        raise OversizedMessage(where, f"{count} elements, limit {limits.max_array_elements}")
    return tuple(value)


def _check_values(specs: Mapping[str, Mapping[str, Any]], where: str) -> None:
    """NaN, infinity or a bool byte other than 0 and 1 in the data of any of ``specs`` (the
    wire form of well-formed arrays; named ``{where}.{name}.data``).

    Each kind is checked in one pass over the joined bytes of all its arrays (a message
    carries a few small arrays, and on small arrays numpy's per-call cost is what counts);
    only a failed pass looks at the arrays one by one to name the culprit.
    """
    floats = b"".join(spec["data"] for spec in specs.values() if spec["dtype"] == "<f8")
    if floats:
        values = np.frombuffer(floats, dtype="<f8")
        if np.count_nonzero(np.isfinite(values)) != values.size:
            for name, spec in specs.items():
                if spec["dtype"] == "<f8" and not bool(
                    np.isfinite(np.frombuffer(spec["data"], dtype="<f8")).all()
                ):
                    raise NonFinite(f"{where}.{name}.data", "array holds NaN or infinity")
    # numpy takes any byte as a bool, but only 0 and 1 are bools (others compare unequal to
    # True), so a peer must not smuggle them in.
    bools = b"".join(spec["data"] for spec in specs.values() if spec["dtype"] == "|b1")
    if bools.translate(None, b"\x00\x01"):
        for name, spec in specs.items():
            if spec["dtype"] == "|b1" and spec["data"].translate(None, b"\x00\x01"):
                raise WrongType(f"{where}.{name}.data", "bool bytes must be 0 or 1")


def _decode_array(obj: object, where: str, limits: Limits) -> npt.NDArray[Any]:
    spec = _check_map(obj, where)
    _check_keys(spec, where, _ARRAY_KEYS)
    dtype = _check_dtype_code(spec["dtype"], f"{where}.dtype")
    shape = _check_shape(spec["shape"], f"{where}.shape", limits)
    data = _check_bytes(spec["data"], f"{where}.data")
    needed = math.prod(shape) * dtype.itemsize
    if len(data) != needed:
        raise WrongShape(f"{where}.data", f"{len(data)} bytes, shape {list(shape)} needs {needed}")
    array = np.frombuffer(data, dtype=dtype).reshape(shape)
    # frombuffer over bytes is already read-only; say so explicitly for the reader.
    array.flags.writeable = False
    return array


def _encode_array(value: object, where: str, limits: Limits) -> dict[str, object]:
    if not isinstance(value, np.ndarray):
        raise WrongType(where, f"expected a numpy array, got {_type_name(value)}")
    code = _wire_code(value.dtype, f"{where}.dtype")
    shape = _check_shape(list(value.shape), f"{where}.shape", limits)
    little = np.ascontiguousarray(value, dtype=_DTYPES[code])
    return {"dtype": code, "shape": list(shape), "data": little.tobytes()}


# --- payload parts ------------------------------------------------------------------------------


def _check_array_map(obj: object, limits: Limits) -> Mapping[Any, Any]:
    arrays = _check_map(obj, "arrays")
    if len(arrays) > limits.max_arrays:
        raise OversizedMessage("arrays", f"{len(arrays)} arrays, limit {limits.max_arrays}")
    for name in arrays:
        _check_text(name, "arrays", limits)
    return arrays


def _encode_arrays(obj: object, limits: Limits) -> dict[str, dict[str, object]]:
    arrays = _check_array_map(obj, limits)
    specs = {name: _encode_array(value, f"arrays.{name}", limits) for name, value in arrays.items()}
    _check_values(specs, "arrays")
    return specs


def _decode_arrays(obj: object, limits: Limits) -> dict[str, npt.NDArray[Any]]:
    specs = _check_array_map(obj, limits)
    arrays = {name: _decode_array(value, f"arrays.{name}", limits) for name, value in specs.items()}
    _check_values(specs, "arrays")
    return arrays


def _check_meta_value(value: object, where: str, limits: Limits) -> MetaValue:
    if type(value) is bool:
        return value
    if type(value) is str:
        return _check_text(value, where, limits, allow_empty=True)
    if type(value) is int:
        return _check_int(value, where, lo=_INT64_MIN)
    if type(value) is float:
        if not math.isfinite(value):
            raise NonFinite(where, f"{value} is not finite")
        return value
    raise WrongType(where, f"expected int, float, text or bool, got {_type_name(value)}")


def _check_meta(obj: object, limits: Limits) -> dict[str, MetaValue]:
    meta = _check_map(obj, "meta")
    if len(meta) > limits.max_meta:
        raise OversizedMessage("meta", f"{len(meta)} entries, limit {limits.max_meta}")
    return {
        _check_text(name, "meta", limits): _check_meta_value(value, f"meta.{name}", limits)
        for name, value in meta.items()
    }


# --- msgpack boundary ---------------------------------------------------------------------------


def _pack(obj: object, limits: Limits) -> bytes:
    try:
        data: bytes = msgpack.packb(obj, use_bin_type=True)
    except (TypeError, ValueError, OverflowError) as exc:
        # The checks above should make this unreachable; keep the error in our tree anyway.
        raise EncodeError(_MESSAGE, f"msgpack cannot encode it: {exc}") from exc
    if len(data) > limits.max_message_bytes:
        raise EncodeError(
            _MESSAGE,
            f"{len(data)} bytes, limit {limits.max_message_bytes} (Limits.max_message_bytes)",
        )
    return data


def _unpacker(limits: Limits) -> Any:
    # Explicit container limits: msgpack would otherwise size them from the buffer, and a few
    # header bytes could declare a huge map or array.
    # A small read_size: msgpack would otherwise start every decode with a 1 MiB buffer; the
    # whole message is fed at once, so the buffer grows to its size and no further.
    return msgpack.Unpacker(
        raw=False,
        strict_map_key=True,
        use_list=True,
        read_size=min(_READ_SIZE, limits.max_message_bytes),
        max_buffer_size=limits.max_message_bytes,
        max_str_len=_UTF8_MAX_BYTES * max(limits.max_text, _LONGEST_KEY),
        max_bin_len=limits.max_message_bytes,
        max_array_len=max(limits.max_dims, _SMALL_CONTAINER),
        max_map_len=max(limits.max_arrays, limits.max_meta, _SMALL_CONTAINER),
        max_ext_len=0,
    )


def _unpack(data: object, limits: Limits) -> object:
    if not isinstance(data, bytes | bytearray | memoryview):
        raise WrongType(_MESSAGE, f"expected bytes, got {_type_name(data)}")
    size = memoryview(data).nbytes
    if size > limits.max_message_bytes:
        raise OversizedMessage(_MESSAGE, f"{size} bytes, limit {limits.max_message_bytes}")
    unpacker = _unpacker(limits)
    unpacker.feed(data)
    try:
        obj: object = unpacker.unpack()
    except msgpack.OutOfData as exc:
        raise TruncatedMessage(_MESSAGE, "input ends inside a msgpack value") from exc
    except (ValueError, TypeError, RecursionError, msgpack.UnpackException) as exc:
        # ValueError covers msgpack's FormatError, StackError, its limit errors and bad UTF-8.
        raise WrongType(_MESSAGE, f"not valid msgpack: {exc}") from exc
    consumed: int = unpacker.tell()
    if consumed != size:
        raise WrongType(_MESSAGE, f"{size - consumed} trailing bytes after the message")
    return obj


def _as_encode_error(exc: WireError) -> EncodeError:
    return EncodeError(exc.field, exc.reason)


# --- envelope -----------------------------------------------------------------------------------


def _envelope_from(values: Mapping[Any, Any], limits: Limits) -> Envelope:
    return Envelope(
        kind=_check_kind(values["kind"]),
        mission=_check_text(values["mission"], "mission", limits),
        step=_check_int(values["step"], "step", lo=0),
        round=_check_int(values["round"], "round", lo=0),
        sender=_check_int(values["sender"], "sender", lo=0),
        session=_check_int(values["session"], "session", lo=0),
        recipient=_check_int(values["recipient"], "recipient", lo=BROADCAST),
        recipient_session=_check_int(values["recipient_session"], "recipient_session", lo=0),
        seq=_check_int(values["seq"], "seq", lo=0),
        timestamp_ns=_check_int(values["timestamp_ns"], "timestamp_ns", lo=0),
        body=_check_bytes(values["body"], "body"),
    )


def _validated(env: Envelope, limits: Limits) -> Envelope:
    try:
        return _envelope_from({name: getattr(env, name) for name in _ENVELOPE_FIELDS}, limits)
    except WireError as exc:
        raise _as_encode_error(exc) from exc


def _header_map(env: Envelope) -> dict[str, object]:
    header: dict[str, object] = {"v": WIRE_VERSION}
    header.update((name, getattr(env, name)) for name in _HEADER_FIELDS)
    return header


def envelope_header(env: Envelope, *, limits: Limits = DEFAULT_LIMITS) -> bytes:
    """Canonical encoding of every envelope field except the body.

    This is the associated data of the AEAD and the signed prefix of a broadcast, so a change to
    any routed field fails authentication. Both ends compute it from the fields (the receiver
    from the decoded envelope), never from received bytes, so the encoding is canonical by
    construction: fixed key order, and msgpack's shortest form for every integer.

    Parameters
    ----------
    env:
        The envelope; its ``body`` is ignored (a sender computes the header before the body).
    limits:
        Limits to validate against (text length).

    Returns
    -------
    bytes
        A msgpack map ``{"v", "kind", "mission", "step", "round", "sender", "session",
        "recipient", "recipient_session", "seq", "timestamp_ns"}`` in that order.

    Raises
    ------
    EncodeError
        If a header field is invalid.
    """
    return envelope_headers(env, ((env.recipient, env.recipient_session),), limits=limits)[0]


def envelope_headers(
    env: Envelope, recipients: Sequence[tuple[int, int]], *, limits: Limits = DEFAULT_LIMITS
) -> list[bytes]:
    """:func:`envelope_header` of ``env`` addressed to each ``(recipient, recipient_session)``
    of ``recipients`` in turn (a batch's per-recipient associated data; the other fields are
    validated once).

    Raises
    ------
    EncodeError
        If a header field, a recipient or its session is invalid.
    """
    header = _header_map(_validated(env, limits))
    out = []
    for recipient, session in recipients:
        try:
            header["recipient"] = _check_int(recipient, "recipient", lo=BROADCAST)
            header["recipient_session"] = _check_int(session, "recipient_session", lo=0)
        except WireError as exc:
            raise _as_encode_error(exc) from exc
        out.append(_pack(header, limits))
    return out


def encode_envelope(env: Envelope, *, limits: Limits = DEFAULT_LIMITS) -> bytes:
    """Encode an envelope for the wire.

    Parameters
    ----------
    env:
        The envelope.
    limits:
        Limits the receivers apply.

    Returns
    -------
    bytes
        The msgpack map of :func:`envelope_header` with ``"body"`` appended.

    Raises
    ------
    EncodeError
        If a field is invalid or the message exceeds ``limits.max_message_bytes``.
    """
    checked = _validated(env, limits)
    message = _header_map(checked)
    message["body"] = checked.body
    return _pack(message, limits)


def decode_envelope(data: bytes, limits: Limits = DEFAULT_LIMITS) -> Envelope:
    """Decode and validate an envelope received from the network.

    Parameters
    ----------
    data:
        The received bytes.
    limits:
        Limits to enforce.

    Returns
    -------
    Envelope
        The validated envelope. Its body is not authenticated yet.

    Raises
    ------
    WireError
        Only subclasses of it: :class:`~protocol.errors.OversizedMessage`,
        :class:`~protocol.errors.TruncatedMessage`, :class:`~protocol.errors.WrongType`,
        :class:`~protocol.errors.UnsupportedVersion`, each naming the field.
    """
    message = _open_message(_unpack(data, limits), _ENVELOPE_KEYS)
    return _envelope_from(message, limits)


# --- payload ------------------------------------------------------------------------------------


def encode_payload(payload: Payload, *, limits: Limits = DEFAULT_LIMITS) -> bytes:
    """Encode a payload (the plaintext that goes inside an envelope's body).

    Parameters
    ----------
    payload:
        The payload. Arrays of either byte order are accepted and sent little-endian, C order.
    limits:
        Limits the receivers apply.

    Returns
    -------
    bytes
        The msgpack map ``{"v", "arrays", "meta"}``.

    Raises
    ------
    EncodeError
        If a name, array or meta value is invalid (dtype, dimensions, element count, NaN or
        infinity, int64 range) or the message exceeds ``limits.max_message_bytes``.
    """
    try:
        message = {
            "v": WIRE_VERSION,
            "arrays": _encode_arrays(payload.arrays, limits),
            "meta": _check_meta(payload.meta, limits),
        }
    except WireError as exc:
        raise _as_encode_error(exc) from exc
    return _pack(message, limits)


def decode_payload(data: bytes, limits: Limits = DEFAULT_LIMITS) -> Payload:
    """Decode and validate a payload.

    Parameters
    ----------
    data:
        The plaintext bytes (after decryption or signature verification).
    limits:
        Limits to enforce.

    Returns
    -------
    Payload
        A payload whose mappings and arrays are read-only; arrays are little-endian, C order.

    Raises
    ------
    WireError
        Only subclasses of it, each naming the field (``"arrays.x.shape"``, ``"meta.gain"``):
        :class:`~protocol.errors.OversizedMessage`, :class:`~protocol.errors.TruncatedMessage`,
        :class:`~protocol.errors.WrongType`, :class:`~protocol.errors.WrongShape`,
        :class:`~protocol.errors.NonFinite`, :class:`~protocol.errors.UnsupportedVersion`.
    """
    message = _open_message(_unpack(data, limits), _PAYLOAD_KEYS)
    arrays = _decode_arrays(message["arrays"], limits)
    meta = _check_meta(message["meta"], limits)
    return Payload(arrays=MappingProxyType(arrays), meta=MappingProxyType(meta))


# --- helpers for the receivers ------------------------------------------------------------------


def _shape_matches(actual: tuple[int, ...], wanted: tuple[int | None, ...]) -> bool:
    if len(actual) != len(wanted):
        return False
    return all(want is None or want == got for got, want in zip(actual, wanted, strict=True))


def expect_array(
    payload: Payload,
    name: str,
    *,
    shape: tuple[int | None, ...] | None,
    dtype: npt.DTypeLike = np.float64,
) -> npt.NDArray[Any]:
    """Fetch a named array from a received payload and check its dtype and shape.

    Parameters
    ----------
    payload:
        A decoded payload.
    name:
        The array's name.
    shape:
        Expected shape; ``None`` in a position accepts any length there, and ``shape=None``
        accepts any shape.
    dtype:
        Expected dtype (default float64).

    Returns
    -------
    numpy.ndarray
        The array itself (read-only if the payload was decoded).

    Raises
    ------
    WrongType
        If the array is missing (field ``"arrays.<name>"``) or has another dtype
        (``"arrays.<name>.dtype"``).
    WrongShape
        If the shape differs (``"arrays.<name>.shape"``).
    """
    where = f"arrays.{name}"
    array = payload.arrays.get(name)
    if array is None:
        raise WrongType(where, "missing array")
    wanted = np.dtype(dtype)
    if array.dtype != wanted:
        raise WrongType(f"{where}.dtype", f"expected {wanted.str}, got {array.dtype.str}")
    if shape is not None and not _shape_matches(array.shape, shape):
        raise WrongShape(f"{where}.shape", f"expected {list(shape)}, got {list(array.shape)}")
    return array


def expect_meta(payload: Payload, name: str, kind: type[_T]) -> _T:
    """Fetch a named meta scalar from a received payload and check its exact type.

    Parameters
    ----------
    payload:
        A decoded payload.
    name:
        The entry's name.
    kind:
        ``int``, ``float``, ``str`` or ``bool``; matched exactly (a bool is not an int here,
        and an int is not a float).

    Returns
    -------
    int | float | str | bool
        The value.

    Raises
    ------
    WrongType
        If the entry is missing or of another type (field ``"meta.<name>"``).
    """
    where = f"meta.{name}"
    if name not in payload.meta:
        raise WrongType(where, "missing entry")
    value = payload.meta[name]
    if type(value) is not kind:
        raise WrongType(where, f"expected {kind.__name__}, got {_type_name(value)}")
    return value
