"""Multiplication of shared matrices, and what is built on it, as round programs.

Both protocols:

* ``beaver``: a triple ``([A], [B], [C = AB])`` is consumed; ``D = X - A`` and ``E = Y - B``
  are opened in one round and ``[XY] = DE + D[B] + [A]E + [C]`` is local. The openings are
  noisy copies of X and Y, accounted in :mod:`protocol.leakage`.
* ``reshare``: each server multiplies its shares (a degree-2t sharing of XY), re-shares that
  product with a fresh degree-t polynomial, and everyone recombines the sub-shares with the
  degree-2t Lagrange weights at zero (Gennaro–Rabin–Rabin degree reduction). Nothing is
  opened; it needs 2t+1 responsive servers.

Triples are made by the servers themselves (no dealer): t+1 dealers each share random
matrices, the sums are the triple's A and B, and C = AB is computed by degree reduction.
:func:`masked_solve` solves a shared linear system with one masked opening
(:func:`masked_inverse`), or from an earlier solve's inverse of the same matrix with none,
refining it by a Newton–Schulz step (:func:`newton_rows`), by degree reductions in either
protocol.
"""

from __future__ import annotations

from collections.abc import Generator, Mapping

import numpy as np
from numpy.typing import NDArray

from swarmshare.protocol.arithmetic import (
    Context,
    Triple,
    flush_checks,
    open_values,
    reshare_exact,
)
from swarmshare.protocol.dealing import deal_random
from swarmshare.protocol.errors import SchemeError
from swarmshare.protocol.exact import (
    EXACT_SLICES,
    DoubleDouble,
    as_dd,
    dot_dd,
    each_part,
    scale_dd,
    sum_dd,
)
from swarmshare.protocol.rounds import Exchange, Received

FloatArray = NDArray[np.float64]


def mul_reshare(
    ctx: Context,
    pairs: Mapping[str, tuple[DoubleDouble, DoubleDouble]],
    scales: Mapping[str, float],
) -> Generator[Exchange, Received, dict[str, DoubleDouble]]:
    """``[X @ Y]`` for several pairs at once by degree reduction (one round, opens nothing).

    The local products of large shares are far larger than the product itself, so they are
    formed, re-shared and recombined as double-doubles (:func:`reshare_exact`).

    Parameters
    ----------
    pairs:
        This server's degree-t shares of X and Y, by name.
    scales:
        Public magnitude of each product's entries.
    """
    products = {name: dot_dd(x, y) for name, (x, y) in pairs.items()}
    return (yield from reshare_exact(ctx, products, scales, degree=2 * ctx.t))


def mul_beaver(
    ctx: Context,
    pairs: Mapping[str, tuple[DoubleDouble, DoubleDouble]],
    scales: Mapping[str, tuple[float, float]],
) -> Generator[Exchange, Received, dict[str, DoubleDouble]]:
    """``[X @ Y]`` for several pairs at once with Beaver triples (one opening round).

    Everything is a double-double: the triple, ``X - A`` and ``Y - B``, their openings and
    the product (its local terms in :data:`~protocol.exact.EXACT_SLICES`). The shares so
    stay on one polynomial to ~eps^2, the openings are decoded at
    that precision, and what a server that sends one server alone a slightly wrong share
    can make that server open differently is ~eps^2 too: far below what any later check
    sees, so nobody is framed by it (float64 shares would leave it ~eps, which the next
    re-sharing's check names).

    Parameters
    ----------
    pairs:
        This server's shares of X and Y, by name (double-doubles on one polynomial to
        ~eps^2: they are opened at that precision).
    scales:
        Public magnitudes of X's and Y's entries; the unit triple is scaled by
        ``mask_ratio`` times them so the opened ``X - A`` and ``Y - B`` hide X and Y.
    """
    used: dict[str, tuple[DoubleDouble, DoubleDouble, DoubleDouble]] = {}
    masked: dict[str, DoubleDouble] = {}
    for name, (x, y) in pairs.items():
        triple = yield from take_triple(ctx, x[0].shape, y[0].shape)
        alpha = ctx.noise.mask_ratio * scales[name][0]
        beta = ctx.noise.mask_ratio * scales[name][1]
        a, b = scale_dd(alpha, triple.a), scale_dd(beta, triple.b)
        c = scale_dd(alpha, scale_dd(beta, triple.c))  # alpha * beta would round
        used[name] = (a, b, c)
        masked[name + ".d"] = sum_dd(x, scale_dd(-1.0, a))
        masked[name + ".e"] = sum_dd(y, scale_dd(-1.0, b))
    opened = yield from open_values(ctx, masked)
    out = {}
    for name, (a, b, c) in used.items():
        d, e = opened[name + ".d"], opened[name + ".e"]
        # the terms with shares round differently on each server (d @ e is the same on all)
        terms = dot_dd(d, b, slices=EXACT_SLICES), dot_dd(a, e, slices=EXACT_SLICES)
        out[name] = sum_dd(*terms, c, dot_dd(d, e))
    return out


def take_triple(
    ctx: Context, shape_a: tuple[int, ...], shape_b: tuple[int, ...]
) -> Generator[Exchange, Received, Triple]:
    """``ctx``'s first stored triple with these factor shapes, made on the spot if none is
    (a zero one in a dry run, :attr:`Context.dry`).

    Every server runs the same program against the same store, so they all run out at
    the same point and generate the missing triple together (eight extra rounds).
    """
    ctx.consumed.append((shape_a, shape_b))
    for k, triple in enumerate(ctx.triples):
        if triple.a[0].shape == shape_a and triple.b[0].shape == shape_b:
            return ctx.triples.pop(k)
    if ctx.dry:
        zero = (np.zeros(shape_a), np.zeros(shape_b), np.zeros((shape_a[0], shape_b[-1])))
        return Triple(*(as_dd(z) for z in zero))
    made = yield from generate_triples(ctx, [(shape_a, shape_b)])
    return made[0]


def generate_triples(
    ctx: Context, shapes: list[tuple[tuple[int, ...], tuple[int, ...]]]
) -> Generator[Exchange, Received, list[Triple]]:
    """Make unit-scale triples for the given factor shapes, with no dealer (six rounds, and
    two for the checks).

    Rounds 1-5: the t+1 canonical dealers deal random A and B, checked (:func:`deal_random`).
    Round 6: ``C = A @ B`` by degree reduction. No coalition of t servers knows A or B, since
    at least one dealer is outside it.
    """
    ctx.checks = []  # a failed program's checks are no longer anybody's
    factors: dict[str, tuple[int, ...]] = {}
    for k, (sa, sb) in enumerate(shapes):
        factors[f"{k}.a"], factors[f"{k}.b"] = sa, sb
    sums = yield from deal_random(ctx, factors, ctx.dealers())
    inner = [sa[-1] for sa, _ in shapes]
    c = yield from mul_reshare(
        ctx,
        {str(k): (sums[f"{k}.a"], sums[f"{k}.b"]) for k in range(len(shapes))},
        {str(k): float(np.sqrt(inner[k])) for k in range(len(shapes))},
    )
    yield from flush_checks(ctx)
    return [Triple(sums[f"{k}.a"], sums[f"{k}.b"], c[str(k)]) for k in range(len(shapes))]


def multiply(
    ctx: Context,
    protocol: str,
    pairs: Mapping[str, tuple[DoubleDouble, DoubleDouble]],
    scales: Mapping[str, tuple[float, float]],
) -> Generator[Exchange, Received, dict[str, DoubleDouble]]:
    """``[X @ Y]`` for several pairs with the configured protocol (``beaver`` or ``reshare``),
    as double-doubles.

    ``scales`` gives the public magnitude of X's and Y's entries; reshare uses their product
    times the inner dimension as the scale of the result.
    """
    if protocol == "beaver":
        return (yield from mul_beaver(ctx, pairs, scales))
    if protocol == "reshare":
        product_scales = {
            name: sx * sy * np.sqrt(pairs[name][0][0].shape[-1])
            for name, (sx, sy) in scales.items()
        }
        return (yield from mul_reshare(ctx, pairs, product_scales))
    raise SchemeError(f"unknown multiplication protocol {protocol!r}; use beaver or reshare")


#: An opened ``S1 M S2`` this ill-conditioned is taken as singular: its float64 inverse is
#: then off by ~1e-4, which the Newton step squares to ~1e-8, and M is singular to working
#: precision (its shares' rounding) or the random factors nearly so (a regular M of
#: condition 1e4 opens at 1e7-1e9 with two random 120 x 120 factors).
SINGULAR = 1e12


def masked_solve(
    ctx: Context,
    m: DoubleDouble,
    rhs: DoubleDouble,
    *,
    rows: int,
    matrix_scale: float,
    rhs_scale: float,
    inverse_scale: float,
    inverse: DoubleDouble | None = None,
) -> Generator[Exchange, Received, tuple[DoubleDouble, DoubleDouble]]:
    """Shares of the first ``rows`` rows of ``M^-1 @ rhs`` for a shared invertible M, and
    the shares of the inverse they were refined from (:func:`masked_inverse`, 11 rounds),
    by one Newton–Schulz step on those rows (:func:`newton_rows`, 3 rounds).

    ``inverse``: shares of that inverse from an earlier solve *of the same M* (the
    per-step schedule's, whose model does not change): the 11 rounds, their random deal
    and their opening are skipped, and the step refines it as it refined it then.
    """
    if inverse is None:
        inverse = yield from masked_inverse(
            ctx, m, matrix_scale=matrix_scale, inverse_scale=inverse_scale
        )
    solved = yield from newton_rows(
        ctx,
        m,
        inverse,
        rhs,
        rows=rows,
        matrix_scale=matrix_scale,
        rhs_scale=rhs_scale,
        inverse_scale=inverse_scale,
    )
    return solved, inverse


def masked_inverse(
    ctx: Context, m: DoubleDouble, *, matrix_scale: float, inverse_scale: float
) -> Generator[Exchange, Received, DoubleDouble]:
    """Shares of ``X0 ~ M^-1`` for a shared invertible M, in 11 rounds whatever M's size or
    condition, by degree reductions in double-double whatever the multiplication protocol of
    the rest (nothing is opened but O).

    1-5. Two secret random matrices S1, S2 with N(0, 1) entries are dealt, checked and the
       dealers kept agreed on (:func:`deal_random`, by 2t + 1 dealers).
    6-10. ``O = S1 M S2`` is computed (two products), their re-sharings checked (an opening
       waits for the checks of what it opens) and O opened; every server inverts it in the
       clear.
    11. ``X0 = S2 O^-1 S1`` (one product): a share of M^-1. O's inverse magnifies any
       inconsistency between O, S1 and S2 by O's condition, so O is formed in double-double;
       and X0's factors are ~cond(S1) cond(S2) times larger than X0, so its shares lie on
       one polynomial only to ~eps^2 of the factors (2^-75 of X0's shares with 6 agents):
       a Beaver opening of it, checked at :data:`~protocol.decoding.EXACT` of its own
       shares, would fail when the random factors come out ill-conditioned.

    The opening replaces the ~``2 log2(cond M)`` rounds of a Newton iteration from a cold
    start; over the reals O is not independent of M, but Gaussian factors are rotation
    invariant, so with both unknown O depends on M only through its singular values (counted
    by :func:`protocol.leakage.masked_opening_noise_var`). X0 is as exact as O's inverse in
    float64 times the random factors' condition (cond(O) reaches 1e5-1e7 for M of size
    120): :func:`newton_rows` squares that error.

    Parameters
    ----------
    m:
        This server's share of M, shape (k, k).
    matrix_scale, inverse_scale:
        Public magnitudes (RMS of the entries) of M and of M^-1; they set masks and
        re-sharing noise.

    Raises
    ------
    SchemeError
        If the opened O is singular to working precision (:data:`SINGULAR`: M is, or, with
        probability near zero, the random factors are), or as the rounds it runs.
    """
    k = m[0].shape[0]
    root = float(np.sqrt(k))
    dealers = ctx.canonical(min(2 * ctx.t + 1, len(ctx.available())))
    masks = yield from deal_random(ctx, {"s1": (k, k), "s2": (k, k)}, dealers)
    s1, s2 = masks["s1"], masks["s2"]
    # O in double-double whatever the protocol: its inverse is multiplied by the factors'
    # condition, so O must be consistent with S1, M and S2 to more than float64 shares give
    ms = yield from reshare_exact(
        ctx, {"ms": dot_dd(m, s2)}, {"ms": matrix_scale * root}, degree=2 * ctx.t
    )
    o = yield from reshare_exact(
        ctx, {"o": dot_dd(s1, ms["ms"])}, {"o": matrix_scale * k}, degree=2 * ctx.t
    )
    opened, _ = (yield from open_values(ctx, o))["o"]  # rounded once: the same everywhere
    condition = np.linalg.cond(opened)
    if not condition < SINGULAR:
        raise SchemeError(f"the masked matrix is singular (condition {condition:.1e})")
    inverse = np.asarray(np.linalg.inv(opened), dtype=np.float64)
    # S2 O^-1 is public times shares, so local. Its factors are as large as O^-1 is (S1^-1
    # and S2^-1 are in it) and cancel to M^-1: reduced with noise of M^-1's size, its check
    # sized by the factors'.
    s2p = dot_dd(s2, inverse)
    factor_scale = float(np.sqrt(np.mean(inverse**2))) * root
    x0 = yield from reshare_exact(
        ctx,
        {"x0": dot_dd(s2p, s1)},
        {"x0": inverse_scale},
        degree=2 * ctx.t,
        magnitudes={"x0": factor_scale * root},
    )
    return x0["x0"]


def newton_rows(
    ctx: Context,
    m: DoubleDouble,
    x: DoubleDouble,
    rhs: DoubleDouble,
    *,
    rows: int,
    matrix_scale: float,
    rhs_scale: float,
    inverse_scale: float,
) -> Generator[Exchange, Received, DoubleDouble]:
    """The first ``rows`` rows of ``X1 rhs`` for one Newton–Schulz step ``X1 = X (2I - M X)``
    from shares of an approximate inverse X of M, in three rounds of degree reductions:
    ``T = X[:rows] M``, then ``X1[:rows] = 2 X[:rows] - T X``, then times ``rhs``. Only
    the rows wanted are formed (each product is ``rows`` by k), and the step squares X's
    error, so the result is as exact as the products that form it."""
    root = float(np.sqrt(m[0].shape[0]))
    top = each_part(lambda part: part[:rows], x)
    near = yield from multiply(
        ctx, "reshare", {"t": (top, m)}, {"t": (inverse_scale, matrix_scale)}
    )
    rows_x = yield from multiply(
        ctx, "reshare", {"tx": (near["t"], x)}, {"tx": (1.0 / root, inverse_scale)}
    )
    refined = sum_dd(scale_dd(2.0, top), scale_dd(-1.0, rows_x["tx"]))
    out = yield from multiply(
        ctx, "reshare", {"z": (refined, rhs)}, {"z": (inverse_scale, rhs_scale)}
    )
    return out["z"]
