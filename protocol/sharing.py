"""Real-number Shamir sharing of float64 arrays, plain and robust reconstruction.

A secret ``s`` (any float64 array) is the constant term of a polynomial of degree ``t`` whose
other coefficients are drawn from N(0, sigma^2); party ``j`` holds the polynomial evaluated at
its point ``x_j`` (SPEC §5). Reconstruction evaluates the interpolating polynomial at zero.

Robust reconstruction treats the received shares as a real-valued Reed–Solomon code word:
``m`` shares of a degree-``t`` polynomial satisfy ``m - t - 1`` parity checks; a wrong share
shows as a syndrome that lies in the span of its parity-check column. Up to
``(m - t - 1) // 2`` wrong senders are located by trying the smallest error supports first
and are then excluded.
"""

from __future__ import annotations

import itertools
from dataclasses import dataclass
from functools import lru_cache

import numpy as np
from numpy.typing import NDArray

from protocol.errors import ReconstructionError, SchemeError
from protocol.rng import GaussianSource

FloatArray = NDArray[np.float64]

#: Relative size of a syndrome, against the shares' magnitude, that still counts as rounding.
CONSISTENCY_RTOL = 1e-11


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
    """Result of :func:`robust_reconstruct`.

    Attributes
    ----------
    value:
        The secret, shape of one share.
    wrong:
        Party ids whose shares were found inconsistent and excluded (sorted).
    used:
        Party ids whose shares made the value.
    """

    value: FloatArray
    wrong: tuple[int, ...]
    used: tuple[int, ...]


def robust_reconstruct(
    shares: FloatArray,
    scheme: Scheme,
    parties: tuple[int, ...],
    *,
    degree: int | None = None,
    rtol: float = CONSISTENCY_RTOL,
) -> Decoded:
    """Reconstruct from every received share, correcting and naming wrong ones.

    From ``m`` shares of a degree-``t`` sharing, up to ``e = (m - t - 1) // 2`` wrong senders
    are corrected (a sender is wrong if any element of its share is). An element counts as
    consistent when its parity-check residual is below ``rtol`` times the largest share
    magnitude of that element, which is well above float64 rounding for the default schemes.

    Raises
    ------
    ReconstructionError
        Too few shares, or the inconsistency cannot be explained by ``e`` wrong senders.
    """
    deg = scheme.threshold if degree is None else degree
    _check_parties(shares, scheme, parties, deg)
    y = np.asarray(shares, dtype=np.float64).reshape(len(parties), -1)
    m = len(parties)
    correctable = (m - deg - 1) // 2
    if m == deg + 1 or _consistent(y, scheme.points, parties, deg, rtol):
        return Decoded(reconstruct(shares, scheme, parties, degree=deg), (), tuple(parties))
    keep = _locate_errors(y, scheme.points, parties, deg, correctable, rtol)
    if keep is None:
        raise ReconstructionError(
            "shares are inconsistent beyond what can be corrected",
            received=m,
            degree=deg,
            correctable=correctable,
        )
    kept = tuple(parties[k] for k in keep)
    value = reconstruct(np.asarray(shares)[list(keep)], scheme, kept, degree=deg)
    wrong = tuple(sorted(set(parties) - set(kept)))
    return Decoded(value, wrong, kept)


def _locate_errors(
    y: FloatArray,
    points: tuple[float, ...],
    parties: tuple[int, ...],
    degree: int,
    correctable: int,
    rtol: float,
) -> tuple[int, ...] | None:
    """Indices (into ``parties``) of the shares that lie on the decoded polynomial.

    Any consistent subset of at least ``m - e`` shares determines the polynomial uniquely
    (two such subsets share ``t + 1`` members), so the first one found is the answer; the
    wrong shares are then exactly those off that polynomial. A greedy pass that drops the
    worst-fitting share finds it in the common case; the exhaustive search over supports of
    increasing size is the fallback that makes the result exact up to ``e`` errors.
    """
    m = len(parties)
    candidates = itertools.chain(
        [_greedy_support(y, points, parties, degree, correctable)],
        (
            tuple(k for k in range(m) if k not in drop)
            for size in range(1, correctable + 1)
            for drop in itertools.combinations(range(m), size)
        ),
    )
    for keep in candidates:
        if keep is None:
            continue
        kept = tuple(parties[k] for k in keep)
        if not _consistent(y[list(keep)], points, kept, degree, rtol):
            continue
        return _on_polynomial(y, points, parties, kept, degree, rtol)
    return None


def _greedy_support(
    y: FloatArray, points: tuple[float, ...], parties: tuple[int, ...], degree: int, drops: int
) -> tuple[int, ...] | None:
    """Drop, ``drops`` times, the share farthest from the least-squares polynomial."""
    keep = list(range(len(parties)))
    pts = np.asarray(points, dtype=np.float64)
    for _ in range(drops):
        sub = pts[[parties[k] for k in keep]]
        vander = np.vander(sub, degree + 1, increasing=True)
        coef, *_ = np.linalg.lstsq(vander, y[keep], rcond=None)
        misfit = np.abs(vander @ coef - y[keep]) / (np.abs(y[keep]).max(axis=0) + 1.0)
        keep.pop(int(np.argmax(misfit.max(axis=1))))
    return tuple(keep)


def _on_polynomial(
    y: FloatArray,
    points: tuple[float, ...],
    parties: tuple[int, ...],
    kept: tuple[int, ...],
    degree: int,
    rtol: float,
) -> tuple[int, ...]:
    """Indices of all shares that agree with the polynomial through the ``kept`` parties."""
    pts = np.asarray(points, dtype=np.float64)
    vander_kept = np.vander(pts[list(kept)], degree + 1, increasing=True)
    index = {p: k for k, p in enumerate(parties)}
    coef, *_ = np.linalg.lstsq(vander_kept, y[[index[p] for p in kept]], rcond=None)
    predicted = np.vander(pts[list(parties)], degree + 1, increasing=True) @ coef
    scale = np.abs(y).max(axis=0) + 1.0
    agrees = np.all(np.abs(predicted - y) <= rtol * scale, axis=1)
    return tuple(int(k) for k in np.flatnonzero(agrees))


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


def _consistent(
    y: FloatArray, points: tuple[float, ...], parties: tuple[int, ...], degree: int, rtol: float
) -> bool:
    """True when every column of ``y`` lies on a degree-``degree`` polynomial."""
    check = _parity_check(points, parties, degree)
    if check.shape[0] == 0:
        return True
    residual = np.abs(check @ y).max(axis=0)
    scale = np.abs(y).max(axis=0) + 1.0
    return bool(np.all(residual <= rtol * scale))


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


@lru_cache(maxsize=4096)
def _parity_check(points: tuple[float, ...], parties: tuple[int, ...], degree: int) -> FloatArray:
    """Orthonormal rows spanning the left null space of the Vandermonde matrix.

    ``H @ y == 0`` exactly when ``y`` are values of a degree-``degree`` polynomial at the
    parties' points; rows are orthonormal so residuals are on the scale of the shares.
    """
    pts = np.asarray(points, dtype=np.float64)[list(parties)]
    vander = np.vander(pts, degree + 1, increasing=True)
    u, _, _ = np.linalg.svd(vander, full_matrices=True)
    check = np.ascontiguousarray(u[:, degree + 1 :].T)
    check.setflags(write=False)
    return check
