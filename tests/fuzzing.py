"""Shared pieces of the malformed-input fuzz suites (``tests/*/test_fuzz_*.py``).

Two Hypothesis profiles: ``fuzz-fast`` (the default, a few thousand cases in all, so
``make test`` stays quick) and ``fuzz`` (``SWARMSHARE_FUZZ=1``, as ``make fuzz`` sets), which
runs every fuzz test :data:`FUZZ_SCALE` times longer: over 100 000 cases in all. Each test
states its fast-profile example count with :func:`cases`.

The property every suite checks: hostile input raises nothing but a
:class:`~protocol.errors.RemoteError` subclass, and that error says what is wrong.
"""

from __future__ import annotations

import os
from collections.abc import Callable, Iterator
from contextlib import contextmanager
from typing import Any, TypeVar

from hypothesis import HealthCheck, settings
from hypothesis import strategies as st

from swarmshare.protocol.errors import RemoteError, WireError

FUZZ_ENV = "SWARMSHARE_FUZZ"
#: How many times more examples the ``fuzz`` profile runs than ``fuzz-fast``.
FUZZ_SCALE = 25

settings.register_profile(
    "fuzz-fast",
    deadline=None,
    suppress_health_check=[HealthCheck.too_slow, HealthCheck.data_too_large],
    database=None,
)
settings.register_profile("fuzz", parent=settings.get_profile("fuzz-fast"), print_blob=True)
PROFILE = "fuzz" if os.environ.get(FUZZ_ENV, "") not in ("", "0") else "fuzz-fast"
SCALE = FUZZ_SCALE if PROFILE == "fuzz" else 1

_F = TypeVar("_F", bound=Callable[..., Any])


def cases(fast: int) -> Callable[[_F], _F]:
    """Hypothesis settings for a fuzz test: ``fast`` examples, times :data:`SCALE`."""
    return settings(settings.get_profile(PROFILE), max_examples=fast * SCALE)


@contextmanager
def only_remote_errors() -> Iterator[list[RemoteError]]:
    """Let a :class:`RemoteError` with a useful message through (recorded); fail on anything
    else, which escapes as it is."""
    caught: list[RemoteError] = []
    try:
        yield caught
    except RemoteError as error:
        check_message(error)
        caught.append(error)


def check_message(error: RemoteError) -> None:
    """A rejection must say what is wrong: a message, and for a codec error the field."""
    assert str(error).strip(), f"{type(error).__name__} without a message"
    if isinstance(error, WireError):
        assert error.field, f"{error!r} names no field"
        assert error.reason.strip(), f"{error!r} gives no reason"


# --- byte mutations -------------------------------------------------------------------------

MUTATIONS = ("flip", "set", "insert", "delete", "cut", "splice_header")


@st.composite
def mutated(draw: st.DrawFn, samples: st.SearchStrategy[bytes]) -> bytes:
    """A valid message with 1-6 byte-level mutations: bit flips, byte sets, insertions,
    deletions, truncation, and msgpack headers that declare huge lengths."""
    data = bytearray(draw(samples))
    for _ in range(draw(st.integers(1, 6))):
        op = draw(st.sampled_from(MUTATIONS))
        at = draw(st.integers(0, max(len(data) - 1, 0)))
        if op == "flip" and data:
            data[at] ^= 1 << draw(st.integers(0, 7))
        elif op == "set" and data:
            data[at] = draw(st.integers(0, 255))
        elif op == "insert":
            data[at:at] = draw(st.binary(min_size=1, max_size=16))
        elif op == "delete":
            del data[at : at + draw(st.integers(1, 16))]
        elif op == "cut":
            del data[at:]
        else:
            data[at:at] = draw(huge_headers)
    return bytes(data)


#: msgpack headers (str32, bin32, array32, map32, ext32) declaring up to 4 GiB of content.
huge_headers = st.builds(
    lambda tag, size: bytes([tag]) + size.to_bytes(4, "big"),
    st.sampled_from([0xDB, 0xC6, 0xDD, 0xDF, 0xC9]),
    st.integers(0, 2**32 - 1),
)
