"""Error-free products and sums of the output path, checked against exact rationals."""

from __future__ import annotations

import math
from fractions import Fraction

import numpy as np
from hypothesis import given, settings
from hypothesis import strategies as st

from swarmshare.protocol.exact import (
    affine_dd,
    each_part,
    exact_zero_weights,
    matmul_dd,
    reconstruct_dd,
    scale_dd,
    share_dd,
    sum_dd,
    sum_rows,
    two_prod,
)
from swarmshare.protocol.rng import SeededGaussian
from swarmshare.protocol.sharing import Scheme, default_points

# magnitudes whose products neither overflow nor underflow (TwoProduct's precondition)
finite = st.one_of(
    st.just(0.0),
    st.floats(1e-100, 1e100).flatmap(lambda m: st.sampled_from([m, -m])),
)


@given(a=finite, b=finite)
@settings(max_examples=500)
def test_two_prod_is_exact(a: float, b: float) -> None:
    p, e = two_prod(np.array(a), np.array(b))
    assert Fraction(float(p)) + Fraction(float(e)) == Fraction(a) * Fraction(b)


@given(
    rows=st.lists(
        st.lists(st.floats(-1e12, 1e12), min_size=1, max_size=30), min_size=1, max_size=5
    ).filter(lambda r: len({len(x) for x in r}) == 1)
)
@settings(max_examples=200)
def test_sum_rows_is_a_double_double_of_the_exact_sum(rows: list[list[float]]) -> None:
    hi, lo = sum_rows(np.array(rows))
    for row, h, lo_part in zip(rows, hi, lo, strict=True):
        exact = sum((Fraction(v) for v in row), Fraction(0))
        magnitude = sum((abs(Fraction(v)) for v in row), Fraction(0))
        bound = abs(exact) * 2**-100 + (len(row) * Fraction(2) ** -53) ** 2 * magnitude
        assert abs(Fraction(float(h)) + Fraction(float(lo_part)) - exact) <= bound


@given(
    seed=st.integers(0, 2**32 - 1),
    rows=st.integers(17, 40),
    columns=st.integers(16, 700),
    spread=st.integers(0, 30),
)
@settings(max_examples=30, deadline=None)
def test_long_rows_sum_as_exactly_as_short_ones(
    seed: int, rows: int, columns: int, spread: int
) -> None:
    """Many rows of many terms (the pairwise path), magnitudes over ``spread`` decades and
    cancelling: within the same bound as Sum2's."""
    gen = np.random.default_rng(seed)
    terms = gen.normal(0.0, 1.0, (rows, columns)) * 10.0 ** gen.integers(0, spread + 1, columns)
    terms[:, -1] = -np.sum(terms[:, :-1], axis=1)  # most of each row cancels
    hi, lo = sum_rows(terms)
    for row, h, lo_part in list(zip(terms, hi, lo, strict=True))[::8]:
        exact = sum((Fraction(float(v)) for v in row), Fraction(0))
        magnitude = sum((abs(Fraction(float(v))) for v in row), Fraction(0))
        bound = abs(exact) * 2**-100 + (len(row) * Fraction(2) ** -53) ** 2 * magnitude
        assert abs(Fraction(float(h)) + Fraction(float(lo_part)) - exact) <= bound


def test_affine_dd_with_a_double_double_matrix_matches_rational_arithmetic() -> None:
    gen = np.random.default_rng(4)
    m_hi, x_hi = gen.normal(0, 1e4, (20, 300)), gen.normal(0, 1e5, 300)
    m_lo, x_lo = m_hi * 3e-17, x_hi * -2e-17
    hi, lo = affine_dd((m_hi, m_lo), x_hi, x_lo)
    for r in range(0, 20, 7):
        exact = sum(
            (
                (Fraction(m_hi[r, c]) + Fraction(m_lo[r, c]))
                * (Fraction(x_hi[c]) + Fraction(x_lo[c]))
                for c in range(300)
            ),
            Fraction(0),
        )
        magnitude = sum(
            (abs(Fraction(m_hi[r, c]) * Fraction(x_hi[c])) for c in range(300)), Fraction(0)
        )
        bound = abs(exact) * 2**-100 + (2000 * Fraction(2) ** -53) ** 2 * magnitude
        assert abs(Fraction(hi[r]) + Fraction(lo[r]) - exact) <= bound


def test_affine_dd_matches_rational_arithmetic() -> None:
    gen = np.random.default_rng(0)
    m, x_hi = gen.normal(0, 1e3, (3, 7)), gen.normal(0, 1e5, 7)
    x_lo = x_hi * 1e-17
    offset = gen.normal(0, 1e6, 3)
    hi, lo = affine_dd(m, x_hi, x_lo, offset)
    for r in range(3):
        exact = sum(
            (Fraction(m[r, c]) * (Fraction(x_hi[c]) + Fraction(x_lo[c])) for c in range(7)),
            Fraction(offset[r]),
        )
        magnitude = sum((abs(Fraction(m[r, c]) * Fraction(x_hi[c])) for c in range(7)), Fraction(0))
        bound = abs(exact) * 2**-100 + (30 * Fraction(2) ** -53) ** 2 * magnitude
        assert abs(Fraction(hi[r]) + Fraction(lo[r]) - exact) <= bound


def test_dd_shares_reconstruct_exactly_and_products_keep_precision() -> None:
    scheme = Scheme(default_points(13), 4)
    gen = np.random.default_rng(1)
    x = gen.normal(0, 10, 24)
    g = gen.normal(0, 1, (12, 24))
    hi, lo = share_dd(x, scheme, SeededGaussian(2), sigma=1000.0)
    parties = tuple(range(13))
    np.testing.assert_array_equal(reconstruct_dd(hi, lo, scheme, parties, degree=4), x)
    # a public matrix times the shares: degree t, and the control-sized result is exact
    outs = [affine_dd(g, hi[j], lo[j]) for j in parties]
    u = reconstruct_dd(
        np.stack([o[0] for o in outs]),
        np.stack([o[1] for o in outs]),
        scheme,
        parties,
        degree=4,
    )
    np.testing.assert_allclose(u, g @ x, rtol=0, atol=1e-12)


def test_vectorised_sum_keeps_cancelling_terms() -> None:
    """Many rows take the Sum2 path: 1e17 + x - 1e17 must still give x."""
    gen = np.random.default_rng(3)
    small = gen.normal(0, 1, (40, 1))
    big = gen.normal(0, 1e17, (40, 1))
    terms = np.concatenate([big, small, -big, small * 1e-20], axis=1)
    hi, lo = sum_rows(terms)
    for r in range(40):
        exact = sum((Fraction(v) for v in terms[r]), Fraction(0))
        magnitude = sum((abs(Fraction(v)) for v in terms[r]), Fraction(0))
        bound = abs(exact) * 2**-100 + (4 * Fraction(2) ** -53) ** 2 * magnitude
        assert abs(Fraction(hi[r]) + Fraction(lo[r]) - exact) <= bound


@settings(max_examples=40, deadline=None)
@given(
    st.lists(
        st.floats(min_value=-8.0, max_value=8.0, allow_nan=False).filter(lambda v: abs(v) > 1e-3),
        min_size=3,
        max_size=9,
        unique=True,
    ),
    st.integers(min_value=1, max_value=6),
)
def test_zero_weights_are_the_exact_least_squares_weights(points: list[float], degree: int) -> None:
    """The integer elimination gives w = V (V^T V)^{-1} e0 exactly (rational oracle)."""
    degree = min(degree, len(points) - 1)
    hi, lo = exact_zero_weights(tuple(points), tuple(range(len(points))), degree)
    xs = [Fraction(p) for p in points]
    vander = [[x**k for k in range(degree + 1)] for x in xs]
    gram = [
        [sum((r[i] * r[j] for r in vander), Fraction(0)) for j in range(degree + 1)]
        for i in range(degree + 1)
    ]
    # Gauss-Jordan in rationals
    rows = [[*gram[i], Fraction(int(i == 0))] for i in range(degree + 1)]
    for c in range(degree + 1):
        rows[c] = [v / rows[c][c] for v in rows[c]]
        for r in range(degree + 1):
            if r != c:
                rows[r] = [v - rows[r][c] * w for v, w in zip(rows[r], rows[c], strict=True)]
    first = [row[-1] for row in rows]
    for i, row in enumerate(vander):
        exact = sum((a * f for a, f in zip(row, first, strict=True)), Fraction(0))
        assert hi[i] == float(exact)
        assert lo[i] == float(exact - Fraction(hi[i]))


def _exact(value: tuple[np.ndarray, np.ndarray]) -> list[Fraction]:
    return [Fraction(float(h)) + Fraction(float(lo)) for h, lo in zip(*value, strict=True)]


@given(
    terms=st.lists(
        st.tuples(finite.filter(lambda h: abs(h) < 1e12), st.floats(-1.0, 1.0)),
        min_size=1,
        max_size=12,
    ),
    alpha=st.floats(-1e6, 1e6).filter(lambda a: a == 0 or abs(a) > 1e-6),
)
@settings(max_examples=300)
def test_sums_and_scalings_of_double_doubles_keep_about_106_bits(
    terms: list[tuple[float, float]], alpha: float
) -> None:
    """The gain computation's arithmetic on shares: a sum of double-doubles and float64
    arrays, and a double-double scaled, are within ~eps^2 of the terms of the exact result
    (what lets its shares be opened at 2^-72 of their terms)."""
    dds = [(np.array([h]), np.array([h * lo * 2.0**-54])) for h, lo in terms]  # |lo| < ulp/2
    total = sum_dd(*dds, np.array([1.0]))
    exact = sum(_exact(d)[0] for d in dds) + 1
    size = sum(abs(Fraction(h)) for h, _ in terms) + 1
    assert abs(_exact(total)[0] - exact) <= size * Fraction(2) ** -100
    scaled = scale_dd(alpha, dds[0])
    want = Fraction(alpha) * _exact(dds[0])[0]
    assert abs(_exact(scaled)[0] - want) <= abs(want) * Fraction(2) ** -100
    moved = each_part(lambda *p: np.concatenate(p), *dds)
    assert _exact(moved) == [_exact(d)[0] for d in dds]


def test_a_product_over_a_million_terms_keeps_double_double_precision() -> None:
    """A random deal's check combines every dealt entry in one product: its slices of
    (53 - log2 k) / 2 bits each kept only 64 bits of the factors at k = 2^20, and honest
    deals of 12-agent teams failed their own check. Against the exact sum (every product
    split exactly by two_prod; fsum rounds the sum correctly, and its remainder too)."""
    rng = np.random.default_rng(7)
    k = 2**20 + 3
    x = rng.normal(size=(2, k))
    y = rng.normal(size=(k, 2))
    hi, lo = matmul_dd(x, y)
    for i in range(2):
        for j in range(2):
            terms = np.concatenate(two_prod(x[i], y[:, j])).tolist()
            top = math.fsum(terms)
            exact = Fraction(top) + Fraction(math.fsum([*terms, -top]))
            size = float(np.abs(x[i]) @ np.abs(y[:, j]))
            # the check holds it to 2^-72 of its terms: before, this was 2^-72.6
            assert abs(Fraction(hi[i, j]) + Fraction(lo[i, j]) - exact) <= size * 2.0**-80
