"""Real-number Shamir sharing of float64 arrays and plain reconstruction (checked decoding,
which names wrong senders, is :mod:`protocol.decoding`).

A secret ``s`` (any float64 array) is the constant term of a polynomial of degree ``t`` whose
other coefficients are drawn from N(0, sigma^2); party ``j`` holds the polynomial evaluated at
its point ``x_j``. Reconstruction evaluates the interpolating polynomial at zero.
"""

from __future__ import annotations

from dataclasses import dataclass
from functools import lru_cache

import numpy as np
from numpy.typing import NDArray

from swarmshare.protocol.errors import ReconstructionError, SchemeError
from swarmshare.protocol.rng import GaussianSource

FloatArray = NDArray[np.float64]


def default_points(n: int) -> tuple[float, ...]:
    """Evaluation points 0.5, -0.5, 1.0, -1.0, ... for ``n`` parties.

    Points on both sides of zero keep reconstruction at zero an interpolation rather than an
    extrapolation (small Lagrange weights, so little float64 error), while the spacing of 0.5
    keeps the smallest points away from zero (points near zero leak more; see
    :mod:`protocol.leakage`).

    Parameters
    ----------
    n:
        Number of parties, at least 1.
    """
    if n < 1:
        raise SchemeError(f"need at least one party, got n={n}")
    return tuple(0.5 * (k // 2 + 1) * (1 if k % 2 == 0 else -1) for k in range(n))


@dataclass(frozen=True)
class Scheme:
    """Public parameters of a sharing: one evaluation point per party and the degree.

    Parameters
    ----------
    points:
        ``points[j]`` is party ``j``'s evaluation point; distinct, finite and non-zero.
    threshold:
        Degree ``t`` of the sharing polynomial: any ``t`` shares reveal little, any ``t + 1``
        reconstruct. ``0 <= t < n``.
    """

    points: tuple[float, ...]
    threshold: int

    def __post_init__(self) -> None:
        pts = np.asarray(self.points, dtype=np.float64)
        if pts.ndim != 1 or pts.size == 0:
            raise SchemeError("points must be a non-empty sequence of numbers")
        if not np.all(np.isfinite(pts)) or np.any(pts == 0.0):
            raise SchemeError("evaluation points must be finite and non-zero")
        if np.unique(pts).size != pts.size:
            raise SchemeError("evaluation points must be distinct")
        if not 0 <= self.threshold < pts.size:
            raise SchemeError(f"threshold must be in [0, {pts.size - 1}], got {self.threshold}")

    @property
    def n(self) -> int:
        """Number of parties."""
        return len(self.points)

    def point_array(self, parties: tuple[int, ...] | None = None) -> FloatArray:
        """Evaluation points of ``parties`` (all parties when ``None``)."""
        pts = np.asarray(self.points, dtype=np.float64)
        return pts if parties is None else pts[list(parties)]


def share(
    secret: NDArray[np.floating] | float,
    scheme: Scheme,
    rng: GaussianSource,
    *,
    sigma: float | FloatArray,
    degree: int | None = None,
) -> FloatArray:
    """Split ``secret`` into one share per party.

    Parameters
    ----------
    secret:
        Array of any shape (float64), or a scalar.
    scheme:
        Points and default degree.
    rng:
        Source of the Gaussian coefficients; production code passes a CSPRNG.
    sigma:
        Standard deviation of the random coefficients, a scalar or an array broadcastable to
        ``secret``'s shape (per-element noise scales).
    degree:
        Polynomial degree; defaults to ``scheme.threshold``.

    Returns
    -------
    Array of shape ``(n, *secret.shape)``: row ``j`` is party ``j``'s share.
    """
    s = np.asarray(secret, dtype=np.float64)
    deg = scheme.threshold if degree is None else degree
    if deg < 0:
        raise SchemeError(f"degree must be non-negative, got {deg}")
    coeffs = rng.normal((deg, *s.shape)) * np.asarray(sigma, dtype=np.float64)
    powers = _powers(scheme.points, deg)  # (n, deg)
    return s[None, ...] + np.tensordot(powers, coeffs, axes=1)


def reconstruct(
    shares: FloatArray, scheme: Scheme, parties: tuple[int, ...], *, degree: int | None = None
) -> FloatArray:
    """Evaluate at zero the degree-``degree`` polynomial through the given shares.

    With more shares than ``degree + 1`` the polynomial is the least-squares fit, which
    averages rounding error; consistent shares give the same value from any subset.

    Parameters
    ----------
    shares:
        Array ``(m, ...)``; ``shares[k]`` is the share of ``parties[k]``.
    parties:
        Distinct party ids, one per share.
    degree:
        Degree of the sharing; defaults to ``scheme.threshold``.

    Raises
    ------
    ReconstructionError
        Fewer than ``degree + 1`` shares.
    """
    deg = scheme.threshold if degree is None else degree
    _check_parties(shares, scheme, parties, deg)
    weights = _zero_weights(scheme.points, parties, deg)
    return np.tensordot(weights, np.asarray(shares, dtype=np.float64), axes=1)


@dataclass(frozen=True)
class Decoded:
    """Result of :func:`protocol.decoding.decode`.

    Attributes
    ----------
    value:
        The secret, shape of one share.
    wrong:
        Party ids whose shares were found inconsistent, excluded and named (sorted); empty
        when excluded shares were too near the tolerance to tell who was off.
    used:
        Party ids whose shares made the value.
    low:
        What ``value`` (correctly rounded) leaves of the secret: ``value + low`` is the
        secret as a double-double.
    """

    value: FloatArray
    wrong: tuple[int, ...]
    used: tuple[int, ...]
    low: FloatArray


def _check_parties(
    shares: NDArray[np.floating], scheme: Scheme, parties: tuple[int, ...], degree: int
) -> None:
    if len(set(parties)) != len(parties) or any(not 0 <= p < scheme.n for p in parties):
        raise SchemeError(f"parties must be distinct ids in [0, {scheme.n}), got {parties}")
    if np.shape(shares)[0] != len(parties):
        raise SchemeError(f"{np.shape(shares)[0]} shares for {len(parties)} parties")
    if len(parties) < degree + 1:
        raise ReconstructionError(
            "too few shares", received=len(parties), degree=degree, correctable=0
        )


@lru_cache(maxsize=4096)
def _powers(points: tuple[float, ...], degree: int) -> FloatArray:
    """``x_j ** k`` for k = 1..degree, shape (n, degree)."""
    pts = np.asarray(points, dtype=np.float64)
    out = pts[:, None] ** np.arange(1, degree + 1)[None, :]
    out.setflags(write=False)
    return out


@lru_cache(maxsize=4096)
def _zero_weights(points: tuple[float, ...], parties: tuple[int, ...], degree: int) -> FloatArray:
    """Weights w with ``sum_k w_k q(x_k) = q(0)`` for any polynomial q of degree ``degree``.

    With exactly ``degree + 1`` parties these are the Lagrange weights at zero; with more, the
    first row of the Vandermonde pseudo-inverse (least squares).
    """
    pts = np.asarray(points, dtype=np.float64)[list(parties)]
    vander = np.vander(pts, degree + 1, increasing=True)
    weights: FloatArray = np.linalg.pinv(vander)[0]
    weights.setflags(write=False)
    return weights
