"""Gaussian sources: the CSPRNG's statistics, determinism where it is meant."""

from __future__ import annotations

import numpy as np
import pytest

from swarmshare.protocol.errors import SchemeError
from swarmshare.protocol.rng import ChaChaGaussian, SeededGaussian


def test_chacha_normal_has_standard_moments() -> None:
    z = ChaChaGaussian(bytes(range(32))).normal((200_000,))
    assert abs(z.mean()) < 0.01
    assert abs(z.std() - 1.0) < 0.01
    # a fourth moment of 3 rules out a uniform or a mis-scaled transform
    assert abs(np.mean(z**4) - 3.0) < 0.1


def test_chacha_streams_differ_by_key_and_continue() -> None:
    a = ChaChaGaussian(bytes(32))
    b = ChaChaGaussian(bytes(31) + b"\x01")
    first, second = a.normal((8,)), a.normal((8,))
    assert not np.array_equal(first, second)
    assert not np.array_equal(first, b.normal((8,)))
    assert np.array_equal(first, ChaChaGaussian(bytes(32)).normal((8,)))


def test_chacha_rejects_short_keys() -> None:
    with pytest.raises(SchemeError):
        ChaChaGaussian(b"short")


def test_seeded_source_is_reproducible() -> None:
    assert np.array_equal(SeededGaussian(5).normal((3, 2)), SeededGaussian(5).normal((3, 2)))
