"""Real Shamir sharing: round trips, robust decoding, error naming."""

from __future__ import annotations

import itertools

import numpy as np
import pytest
from hypothesis import given, settings
from hypothesis import strategies as st

from swarmshare.protocol.decoding import ROUNDED, decode
from swarmshare.protocol.errors import ReconstructionError, SchemeError
from swarmshare.protocol.rng import SeededGaussian
from swarmshare.protocol.sharing import Scheme, default_points, reconstruct, share

RTOL = 1e-9


@st.composite
def schemes(draw: st.DrawFn) -> Scheme:
    n = draw(st.integers(min_value=1, max_value=13))
    t = draw(st.integers(min_value=0, max_value=n - 1))
    mags = draw(
        st.lists(st.floats(0.25, 4.0), min_size=n, max_size=n, unique=True).filter(
            lambda xs: (
                min(abs(a - b) for a, b in itertools.combinations(xs, 2)) > 0.05
                if len(xs) > 1
                else True
            )
        )
    )
    signs = draw(st.lists(st.sampled_from([-1.0, 1.0]), min_size=n, max_size=n))
    points = tuple(m * s for m, s in zip(mags, signs, strict=True))
    if len({abs(p) for p in points}) != n:  # keep +x and -x from both appearing by accident
        points = tuple(abs(p) for p in points)
    return Scheme(points, t)


@given(
    scheme=schemes(),
    shape=st.lists(st.integers(1, 4), min_size=0, max_size=3).map(tuple),
    seed=st.integers(0, 2**31),
)
@settings(max_examples=200, deadline=None)
def test_round_trip_any_shape_degree_and_points(
    scheme: Scheme, shape: tuple[int, ...], seed: int
) -> None:
    rng = SeededGaussian(seed)
    secret = np.random.default_rng(seed).normal(0.0, 10.0, shape)
    shares = share(secret, scheme, rng, sigma=5.0)
    assert shares.shape == (scheme.n, *shape)
    # any t+1 parties reconstruct
    parties = tuple(np.random.default_rng(seed + 1).permutation(scheme.n)[: scheme.threshold + 1])
    got = reconstruct(shares[list(parties)], scheme, parties)
    np.testing.assert_allclose(got, secret, atol=_rounding_bound(scheme, parties, shares))
    # and so do all n
    got_all = reconstruct(shares, scheme, tuple(range(scheme.n)))
    np.testing.assert_allclose(got_all, secret, atol=_rounding_bound(scheme, parties, shares))


def _rounding_bound(scheme: Scheme, parties: tuple[int, ...], shares: np.ndarray) -> float:
    """Float64 error allowed: a margin over eps times the Lagrange constant times |share|."""
    pts = scheme.point_array(parties)
    vander = np.vander(pts, len(pts), increasing=True)
    lebesgue = np.abs(np.linalg.solve(vander.T, np.eye(len(pts))[:, 0])).sum()
    return float(1e-13 * lebesgue * (np.abs(shares).max() + 1.0))


def test_default_scheme_is_accurate_to_float64() -> None:
    scheme = Scheme(default_points(13), 4)
    secret = np.random.default_rng(0).normal(0.0, 10.0, (24,))
    shares = share(secret, scheme, SeededGaussian(1), sigma=1000.0)
    for parties in itertools.combinations(range(13), 5):
        err = reconstruct(shares[list(parties)], scheme, parties) - secret
        assert np.sqrt(np.mean(err**2) / np.mean(secret**2)) < 1e-9


def test_too_few_shares_is_a_clear_error() -> None:
    scheme = Scheme(default_points(5), 2)
    shares = share(np.ones(3), scheme, SeededGaussian(0), sigma=1.0)
    with pytest.raises(ReconstructionError, match="too few shares"):
        reconstruct(shares[:2], scheme, (0, 1))


@pytest.mark.parametrize(
    "points",
    [(1.0, 1.0, 2.0), (0.0, 1.0, 2.0), (1.0, float("nan"), 2.0), ()],
)
def test_bad_points_are_rejected(points: tuple[float, ...]) -> None:
    with pytest.raises(SchemeError):
        Scheme(points, 1)


def test_threshold_out_of_range_is_rejected() -> None:
    with pytest.raises(SchemeError, match="threshold"):
        Scheme((1.0, 2.0), 2)


@given(
    seed=st.integers(0, 2**31),
    wrong=st.integers(0, 4),
    kind=st.sampled_from(["random", "scaled", "offset"]),
)
@settings(max_examples=60, deadline=None)
def test_float_shares_decode_correcting_and_naming_up_to_e_wrong_senders(
    seed: int, wrong: int, kind: str
) -> None:
    scheme = Scheme(default_points(13), 4)  # e = (13 - 4 - 1) // 2 = 4
    gen = np.random.default_rng(seed)
    secret = gen.normal(0.0, 10.0, (3, 2))
    shares = share(secret, scheme, SeededGaussian(seed), sigma=1000.0)
    bad = sorted(gen.choice(13, size=wrong, replace=False).tolist())
    for j in bad:
        shares[j] = _corrupt(shares[j], kind, gen)
    decoded = decode(
        shares.reshape(13, -1), None, scheme, tuple(range(13)), degree=4, bound=ROUNDED
    )
    assert decoded.wrong == tuple(bad)
    np.testing.assert_allclose(decoded.value.reshape(secret.shape), secret, atol=1e-7)


def test_decoding_with_missing_shares_uses_what_arrived() -> None:
    scheme = Scheme(default_points(13), 4)
    secret = np.arange(6.0)
    shares = share(secret, scheme, SeededGaussian(3), sigma=1000.0)
    parties = (0, 2, 3, 5, 6, 7, 9, 11, 12)  # m = 9, e = 2
    received = shares[list(parties)].copy()
    received[1] += 50.0  # party 2
    received[6] -= 0.3  # party 9
    decoded = decode(received, None, scheme, parties, degree=4, bound=ROUNDED)
    assert decoded.wrong == (2, 9)
    np.testing.assert_allclose(decoded.value, secret, atol=1e-7)


@given(seed=st.integers(0, 2**31), wrong=st.integers(5, 8))
@settings(max_examples=30, deadline=None)
def test_more_than_e_wrong_is_an_error_never_a_silent_value(seed: int, wrong: int) -> None:
    scheme = Scheme(default_points(13), 4)
    gen = np.random.default_rng(seed)
    secret = gen.normal(0.0, 10.0, (4,))
    shares = share(secret, scheme, SeededGaussian(seed), sigma=1000.0)
    for j in gen.choice(13, size=wrong, replace=False):
        shares[j] = _corrupt(shares[j], "random", gen)
    with pytest.raises(ReconstructionError, match="inconsistent"):
        decode(shares, None, scheme, tuple(range(13)), degree=4, bound=ROUNDED)


def _corrupt(share_j: np.ndarray, kind: str, gen: np.random.Generator) -> np.ndarray:
    if kind == "random":
        return np.asarray(gen.normal(0.0, 1e4, share_j.shape))
    if kind == "scaled":
        return np.asarray(share_j * 1.01)
    return np.asarray(share_j + 0.05)  # a small, consistent-looking offset on every element
