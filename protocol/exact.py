"""Error-free transformations and double-double arithmetic (hi + lo, ~106 bits).

Output shares are products of two large shares (a gain share and a state share, each up to
~1e5 times its secret), and the control is what is left after they cancel, so float64
rounding in those products would dominate the error (~1e-6 m/s^2). The agents therefore
share their state as double-doubles (hi + lo), the servers form output shares with exact
products (Dekker's TwoProduct) and compensated sums (Sum2), and the agents
reconstruct with exact rational Lagrange weights. The gain computation on shares runs in
double-double too (:func:`sum_dd`, :func:`scale_dd`, :func:`dot_dd`), so its shares stay on
one polynomial to ~eps^2 and its openings can be checked at that precision.
"""

from __future__ import annotations

import math
from collections.abc import Callable
from fractions import Fraction
from functools import lru_cache

import numpy as np
from numpy.typing import NDArray

from swarmshare.protocol.rng import GaussianSource
from swarmshare.protocol.sharing import Scheme

FloatArray = NDArray[np.float64]
#: A value as hi + lo, ``|lo| <= ulp(hi) / 2``: about 106 bits.
DoubleDouble = tuple[FloatArray, FloatArray]
_SPLIT = 134217729.0  # 2**27 + 1, Veltkamp's splitter for float64
#: Up to this many rows, sums use math.fsum (per-row Python calls); beyond, vectorised Sum2.
FSUM_ROWS = 16
#: From this many terms per row, vectorised sums pair the terms up level by level (a few
#: array operations per level) instead of adding them one by one (one per term).
CASCADE_TERMS = 16


def two_prod(a: FloatArray, b: FloatArray) -> tuple[FloatArray, FloatArray]:
    """``a * b == p + e`` exactly (elementwise, broadcasting), barring overflow/underflow."""
    p = a * b
    ca, cb = _SPLIT * a, _SPLIT * b
    ah = ca - (ca - a)
    bh = cb - (cb - b)
    al, bl = a - ah, b - bh
    e = ((ah * bh - p) + ah * bl + al * bh) + al * bl
    return p, e


def two_sum(a: FloatArray, b: FloatArray) -> tuple[FloatArray, FloatArray]:
    """``a + b == s + e`` exactly (Knuth's TwoSum, elementwise)."""
    s = a + b
    bb = s - a
    return s, (a - (s - bb)) + (b - bb)


def as_dd(x: FloatArray | DoubleDouble) -> DoubleDouble:
    """``x`` as a double-double (a float64 array gets a zero low part)."""
    if isinstance(x, tuple):
        return x
    hi = np.asarray(x, dtype=np.float64)
    return hi, np.zeros_like(hi)


def sum_dd(*terms: FloatArray | DoubleDouble) -> DoubleDouble:
    """The sum of float64 and double-double arrays (broadcast to one shape) as a
    double-double, to ~eps^2 of the terms (:func:`sum_rows`)."""
    parts = [part for term in terms for part in as_dd(term)]
    shape = np.broadcast_shapes(*(np.shape(part) for part in parts))
    return sum_rows(np.stack([np.broadcast_to(part, shape) for part in parts], axis=-1))


def scale_dd(alpha: float, x: FloatArray | DoubleDouble) -> DoubleDouble:
    """``alpha * x`` as a double-double: the leading product exact (TwoProduct), the low
    part's in float64 (~eps^2 of the result)."""
    hi, lo = as_dd(x)
    p, e = two_prod(np.full_like(hi, alpha), hi)
    small = e + alpha * lo
    total = p + small
    return total, small - (total - p)


def each_part(arrange: Callable[..., FloatArray], *values: DoubleDouble) -> DoubleDouble:
    """``arrange`` (a map that only moves entries: slicing, stacking, transposing) applied to
    the high parts and to the low parts of ``values`` alike."""
    return arrange(*(v[0] for v in values)), arrange(*(v[1] for v in values))


def shift_dd(hi: FloatArray, lo: FloatArray, offset: FloatArray) -> DoubleDouble:
    """``(hi + lo) + offset`` as a double-double: exact but for ~eps^2 of the result."""
    s, e = two_sum(hi, offset)
    return s, e + lo


def sum_rows(terms: FloatArray) -> tuple[FloatArray, FloatArray]:
    """Double-double sum over the last axis (Ogita–Rump–Oishi Sum2, vectorised).

    As accurate as summing in twice the working precision: the error is below
    ``eps |sum| + (n eps)^2 sum |x|``, so cancellations of 1e16 and more survive. Few long
    rows go through ``math.fsum`` instead (exact, and faster there).
    """
    rows = int(np.prod(terms.shape[:-1]))
    if rows <= FSUM_ROWS:
        flat = terms.reshape(rows, -1)
        hi = np.array([math.fsum(row) for row in flat])
        lo = np.array([math.fsum([*row, -h]) for row, h in zip(flat, hi, strict=True)])
        return hi.reshape(terms.shape[:-1]), lo.reshape(terms.shape[:-1])
    if terms.shape[-1] >= CASCADE_TERMS:
        return _cascade(terms)
    total = np.zeros(terms.shape[:-1])
    carry = np.zeros(terms.shape[:-1])
    for k in range(terms.shape[-1]):
        total, err = two_sum(total, terms[..., k])
        carry = carry + err
    hi = total + carry
    return hi, carry - (hi - total)


#: VecSum passes before a word of :func:`sum_rows3` is taken.
_DISTILL_PASSES = 3


def sum_rows3(terms: FloatArray) -> tuple[FloatArray, FloatArray, FloatArray]:
    """Triple-word sum over the last axis: ``hi + mid + lo`` is the exact sum to about
    ``eps^3`` of the terms' magnitudes, where :func:`sum_rows` keeps ``eps^2`` of them.

    For sums that cancel by far more than 1e16: a share recovered from answers masked a
    million times its size (:mod:`protocol.recovery`) keeps ``eps^2`` of *its own* size only
    from three words. Each word is distilled out (Ogita–Rump–Oishi VecSum, repeated: the
    error-free TwoSum cascade keeps the exact sum in the vector and gathers its rounded value
    in the last entry); what is left is the exact remainder, from which the next is taken.
    """
    rest = np.array(terms, dtype=np.float64)
    words = []
    for _ in range(2):
        for _ in range(_DISTILL_PASSES):
            for k in range(1, rest.shape[-1]):
                rest[..., k], rest[..., k - 1] = two_sum(rest[..., k], rest[..., k - 1])
        words.append(rest[..., -1].copy())
        rest = rest[..., :-1]
    return words[0], words[1], rest.sum(axis=-1)


def _cascade(terms: FloatArray) -> tuple[FloatArray, FloatArray]:
    """:func:`sum_rows` for long rows: TwoSum of the two halves, level by level, the exact
    errors of each level summed in float64 (they are ~eps of the terms, so their rounding
    is ~eps^2): the same accuracy as Sum2 in log2(k) steps instead of k."""
    level = terms
    carry = np.zeros(terms.shape[:-1])
    while level.shape[-1] > 1:
        if level.shape[-1] % 2:
            level = np.concatenate([level, np.zeros((*level.shape[:-1], 1))], axis=-1)
        half = level.shape[-1] // 2
        level, err = two_sum(level[..., :half], level[..., half:])
        carry = carry + err.sum(axis=-1)
    total = level[..., 0]
    hi = total + carry
    return hi, carry - (hi - total)


def share_dd(
    secret: FloatArray,
    scheme: Scheme,
    rng: GaussianSource,
    *,
    sigma: float | FloatArray,
    secret_lo: FloatArray | None = None,
    degree: int | None = None,
) -> tuple[FloatArray, FloatArray]:
    """Shamir shares of ``secret`` (+ ``secret_lo``) as double-doubles, ``(n, *shape)`` each.

    The same polynomial as :func:`protocol.sharing.share` (Gaussian coefficients of std
    ``sigma``, a scalar or one per entry, degree ``degree``, by default the threshold),
    evaluated in double-double (:func:`dot_dd`): ``hi + lo`` is each share to ~2^-90 of its
    terms.
    """
    t = scheme.threshold if degree is None else degree
    shape = np.shape(secret)
    flat = np.asarray(secret, dtype=np.float64).reshape(-1)
    spread = sigma if isinstance(sigma, int | float) else np.reshape(sigma, -1)
    coeffs = rng.normal((t, flat.shape[0])) * spread  # (t, k)
    terms_hi, terms_lo = dot_dd(_powers_dd(scheme.points, t), coeffs)  # (n, k)
    low = terms_lo if secret_lo is None else terms_lo + np.reshape(secret_lo, (1, -1))
    hi, err = two_sum(np.broadcast_to(flat, terms_hi.shape), terms_hi)
    lo = err + low
    total = hi + lo
    n = len(scheme.points)
    return total.reshape(n, *shape), (lo - (total - hi)).reshape(n, *shape)


@lru_cache(maxsize=64)
def _powers_dd(points: tuple[float, ...], degree: int) -> tuple[FloatArray, FloatArray]:
    """``x_j ** k`` for k = 1..degree, exactly, as hi + lo (n, degree)."""
    exact = [[Fraction(x) ** k for k in range(1, degree + 1)] for x in points]
    hi = np.array([[float(v) for v in row] for row in exact]).reshape(len(points), degree)
    lo = np.array([[float(v - Fraction(float(v))) for v in row] for row in exact]).reshape(
        len(points), degree
    )
    return hi, lo


#: Slices of each factor in :func:`matmul_dd`, and the slice pairs it keeps (s + t below it).
SLICES = 4
#: The slices of products whose rounding must differ from server to server by far less
#: than :data:`protocol.decoding.EXACT` of the smallest entries (a Beaver product's local
#: terms, which are opened later): ``5 beta`` bits keep ~2^-95 of ``k`` times the line
#: maxima for inner dimensions up to 1 000, where four slices kept 2^-75 and a 16-agent
#: team's honest openings failed their check.
EXACT_SLICES = 5
#: :func:`matmul_dd` cuts longer inner dimensions into blocks of this many and sums their
#: double-doubles: a slice keeps ``(53 - log2 k) / 2`` bits, so one product over a million
#: terms (a random deal's check combination in one piece) kept only 64 bits of each factor
#: and honest deals failed their own check.
LONG_INNER = 2**14


def matmul_dd(
    x: FloatArray, y: FloatArray, *, slices: int = SLICES
) -> tuple[FloatArray, FloatArray]:
    """``x @ y`` (2-D) as a double-double, to ~``2^(-slices beta)`` of ``k max|x| max|y|``
    per entry (2^-85 with four slices; for ``k`` past :data:`LONG_INNER`, of each block's).

    Ozaki's error-free splitting: each row of x and each column of y is cut into slices of
    ``beta`` bits below the row's (column's) largest power of two, with ``2 beta + log2 k
    <= 53``, so every slice product is computed exactly by BLAS whatever the order of its
    sums; the slice products whose pair is significant are summed in double-double. Ten
    BLAS products instead of k two-products per entry (15 with five slices).
    """
    k = x.shape[1]
    if x.size == 0 or y.size == 0:
        return np.zeros((x.shape[0], y.shape[1])), np.zeros((x.shape[0], y.shape[1]))
    if k > LONG_INNER:
        blocks = [
            matmul_dd(
                x[:, start : start + LONG_INNER], y[start : start + LONG_INNER], slices=slices
            )
            for start in range(0, k, LONG_INNER)
        ]
        return sum_dd(*blocks)
    beta = (53 - max(1, math.ceil(math.log2(max(k, 2))))) // 2
    xs = _slices(x, beta, slices, axis=1)
    ys = _slices(y, beta, slices, axis=0)
    hi = np.zeros((x.shape[0], y.shape[1]))
    lo = np.zeros_like(hi)
    for order in range(slices):
        for s in range(order + 1):
            hi, err = two_sum(hi, xs[s] @ ys[order - s])
            lo = lo + err
    total = hi + lo
    return total, lo - (total - hi)


def dot_dd(
    w: FloatArray | DoubleDouble, v: FloatArray | DoubleDouble, *, slices: int = SLICES
) -> DoubleDouble:
    """``w @ v`` (2-D) for float64 or double-double factors, as a double-double: the leading
    product by :func:`matmul_dd` (in ``slices``), the products with low parts (~eps of it)
    in float64."""
    w_hi, w_lo = w if isinstance(w, tuple) else (w, None)
    v_hi, v_lo = v if isinstance(v, tuple) else (v, None)
    hi, lo = matmul_dd(w_hi, v_hi, slices=slices)
    if v_lo is not None:
        lo = lo + w_hi @ v_lo
    if w_lo is not None:
        lo = lo + w_lo @ v_hi
    total = hi + lo
    return total, lo - (total - hi)


def _slices(x: FloatArray, beta: int, count: int, *, axis: int) -> list[FloatArray]:
    """``count`` arrays summing to x but for ~2^(-beta count) of each line's largest
    entry (lines along ``axis``); slice s holds multiples of ``2^(e + 1 - beta (s + 1))``
    below ``2^(e - beta s)`` in magnitude, where ``2^e`` bounds the line (Rump's
    ExtractVector: adding and subtracting ``1.5 * 2^(e + 53 - beta (s + 1))`` rounds away
    the lower bits, exactly)."""
    top = np.max(np.abs(x), axis=axis, keepdims=True)
    exponent = np.ceil(np.log2(np.where(top > 0, top, 1.0)))
    rest = np.array(x, dtype=np.float64)
    out = []
    for s in range(count):
        sigma = 1.5 * np.exp2(exponent + 53 - beta * (s + 1))
        head = (rest + sigma) - sigma
        rest = rest - head
        out.append(head)
    return out


def affine_dd(
    matrix: FloatArray | DoubleDouble, x_hi: FloatArray, x_lo: FloatArray, *offsets: FloatArray
) -> DoubleDouble:
    """``matrix @ (x_hi + x_lo) + sum(offsets)`` as a double-double; ``matrix`` is a
    float64 array or a double-double (hi, lo).

    Ogita–Rump–Oishi's Dot2: the leading products are exact (TwoProduct) and summed exactly
    with the offsets; their errors and the low parts' products, each ~eps of a term, are
    summed in float64, which costs ~eps^2 of the terms (the same bound as summing all of
    it in double-double).
    """
    m_hi, m_lo = matrix if isinstance(matrix, tuple) else (matrix, None)
    p, e = two_prod(m_hi, x_hi[None, :])
    small = e.sum(axis=1) + m_hi @ x_lo
    if m_lo is not None:
        small = small + m_lo @ x_hi
    parts = [p, small[:, None], *(offset[:, None] for offset in offsets)]
    return sum_rows(np.concatenate(parts, axis=1))


def weighted_sums_dd(weights: DoubleDouble, values: DoubleDouble) -> DoubleDouble:
    """``weights @ values`` for double-double weights ``(r, m)`` and values ``(m, k)``, as a
    double-double ``(r, k)``, to ~``(m eps)^2 sum_j |w_j| |v_j|`` per entry whatever the
    spread of the weights and the values. Values ``(r, m, k)`` give each row of weights its
    own ``m`` values (the few shares a sparse row weighs, gathered).

    Every leading product is exact (TwoProduct) and their sum compensated (Sum2); the
    products' errors and those with the low parts (~eps of a term) are summed in float64.
    This is what weights over many servers need: :func:`dot_dd`'s error is a fraction of
    ``max_j |w_j| max_j |v_j|``, and with many evaluation points the largest weights sit
    on the points nearest zero while the largest shares sit on the farthest (at 64 servers
    and degree 31 the two differ by 2^120).
    """
    w_hi, w_lo = weights[0][:, :, None], weights[1][:, :, None]
    v_hi, v_lo = values  # (m, k) broadcasts against the weights' (r, m, 1)
    products, errors = two_prod(w_hi, v_hi)  # (r, m, k)
    small = (errors + w_hi * v_lo + w_lo * v_hi).sum(axis=1)
    total, carry = sum_rows(np.moveaxis(products, 1, -1))
    lo = carry + small
    hi = total + lo
    return hi, lo - (hi - total)


def combine_dd(
    weights: tuple[FloatArray, FloatArray], hi: FloatArray, lo: FloatArray
) -> tuple[FloatArray, FloatArray]:
    """``sum_k w_k (hi_k + lo_k)`` over the first axis as a double-double (weights hi + lo),
    see :func:`weighted_sums_dd`."""
    shape = hi.shape[1:]
    flat = (hi.reshape(hi.shape[0], -1), lo.reshape(lo.shape[0], -1))
    w_hi, w_lo = weights
    out_hi, out_lo = weighted_sums_dd((w_hi[None, :], w_lo[None, :]), flat)
    return out_hi.reshape(shape), out_lo.reshape(shape)


@lru_cache(maxsize=1024)
def exact_zero_weights(
    points: tuple[float, ...], parties: tuple[int, ...], degree: int
) -> tuple[FloatArray, FloatArray]:
    """Zero weights (least squares for extra shares) in exact arithmetic, as hi + lo.

    The weights are ``w = V (V^T V)^{-1} e0`` for the Vandermonde matrix ``V`` of the
    parties' points. Every float is a dyadic rational, so scaling the points by a common
    power of two makes them integers ``a``; with ``V = A D`` (``D`` the powers of the scale)
    the scale cancels, ``w = A (A^T A)^{-1} e0``, and the solve is fraction-free integer
    elimination: milliseconds instead of tens of them in rationals for each new set of
    answering servers.
    """
    ratios = [Fraction(points[p]) for p in parties]
    scale = math.lcm(*(r.denominator for r in ratios))
    ints = [int(r * scale) for r in ratios]
    vander = [[a**k for k in range(degree + 1)] for a in ints]
    gram = [
        [sum(row[i] * row[j] for row in vander) for j in range(degree + 1)]
        for i in range(degree + 1)
    ]
    first, det = _solve_integer(gram, [1] + [0] * degree)  # (A^T A)^{-1} e0 = first / det
    weights = [Fraction(sum(r * f for r, f in zip(row, first, strict=True)), det) for row in vander]
    hi = np.array([float(w) for w in weights])
    lo = np.array([float(w - Fraction(h)) for w, h in zip(weights, hi, strict=True)])
    hi.setflags(write=False)
    lo.setflags(write=False)
    return hi, lo


def _solve_integer(a: list[list[int]], b: list[int]) -> tuple[list[int], int]:
    """``x * det = adj(a) b`` for a symmetric positive definite integer matrix: Bareiss'
    fraction-free Gauss-Jordan elimination (every division is exact; no pivoting, the
    leading minors are positive). Returns the numerators and ``det(a)``."""
    n = len(b)
    rows = [[*a[i], b[i]] for i in range(n)]
    previous = 1
    for k in range(n):
        pivot = rows[k]
        for i in range(n):
            if i != k:
                row, factor = rows[i], rows[i][k]
                rows[i] = [
                    (pivot[k] * v - factor * w) // previous for v, w in zip(row, pivot, strict=True)
                ]
        previous = pivot[k]
    return [rows[i][n] for i in range(n)], previous


def reconstruct_dd(
    hi: FloatArray, lo: FloatArray, scheme: Scheme, parties: tuple[int, ...], *, degree: int
) -> FloatArray:
    """The secret from double-double shares ``(m, k)``, correctly rounded to float64."""
    value, _ = combine_dd(exact_zero_weights(scheme.points, parties, degree), hi, lo)
    return value
