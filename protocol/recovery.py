"""A restarted server gets its shares back from the others.

A server that restarts has lost its shares of long-lived secrets (its share of the gain
matrix, its shares of the current zero masks). Any set H of helpers that hold shares of a
sharing of degree at most ``|H| - 1`` can give the requester r its share
``s_r = sum_j lambda_j s_j`` without anyone learning anything else. Helper j answers

    a_j = lambda_j s_j + z_j,   z_j = sum_{k in H, k != j} sign(k - j) sigma PRG(seed_jk),

where ``lambda_j`` are the Lagrange coefficients that evaluate the polynomial through H's
points at r's point, and ``seed_jk`` is a secret that only helpers j and k can derive
(:func:`protocol.crypto.mask_seed`, bound to this request's :func:`context`). Each pairwise
stream enters two answers with opposite signs, so the masks cancel in the sum that r forms.

What the answers reveal: a coalition of at most t servers that includes r sees at least two
honest helpers' answers. Every honest answer carries the stream of a pair of honest helpers,
which the coalition cannot derive, at ``sigma`` = :data:`MASK_RATIO` times a public bound on
``|lambda_j s_j|``; only the honest answers' sum is unmasked, and it is determined by s_r and
the coalition's own shares. The masks are Gaussian, not uniform, so hiding is statistical:
about ``1 / (2 ln 2 MASK_RATIO**2)`` bits per scalar and recovery.

The arithmetic is double-double end to end (exact Lagrange weights, exact products,
compensated sums), so masks many orders of magnitude above the shares cost no precision.

Checking the helpers. r sees only the sum, so one lying helper moves r's share by whatever it
adds, unseen. But honest shares lie exactly on one polynomial (the gain shares are
double-doubles consistent to ~1e-24 of their size), so two *disjoint* helper sets recover
the same value up to the rounding of their masked sums (:func:`agreement_tolerance`);
:func:`agree` compares two recoveries at that precision. A liar in one set of the pair is
caught; it takes one liar in each set, adding the same amount, to pass.
"""

from __future__ import annotations

import math
import random
from collections.abc import Mapping, Sequence
from fractions import Fraction
from functools import lru_cache

import msgpack
import numpy as np
from numpy.typing import NDArray

from protocol.errors import SchemeError
from protocol.exact import DoubleDouble, sum_rows, two_prod
from protocol.rng import ChaChaGaussian
from protocol.sharing import Scheme

FloatArray = NDArray[np.float64]
#: An answer: by item name, the weighted and masked share as a double-double (hi, lo).
Answer = Mapping[str, tuple[FloatArray, FloatArray]]

#: Mask std over the public bound on one helper's weighted share.
MASK_RATIO = 1e6


def check_helpers(scheme: Scheme, requester: int, helpers: Sequence[int], *, degree: int) -> None:
    """Refuse a helper set that cannot recover a degree-``degree`` share for ``requester``.

    Raises
    ------
    SchemeError
        If the ids are not distinct servers of the scheme, include the requester, or are
        fewer than ``degree + 1`` (or ``threshold + 1``).
    """
    n = scheme.n
    if not 0 <= requester < n:
        raise SchemeError(f"requester {requester} is not a server id in [0, {n})")
    if len(set(helpers)) != len(helpers) or any(not 0 <= h < n for h in helpers):
        raise SchemeError(f"helpers must be distinct server ids in [0, {n}), got {helpers}")
    if requester in helpers:
        raise SchemeError(f"server {requester} cannot help recover its own share")
    needed = max(degree, scheme.threshold) + 1
    if len(helpers) < needed:
        raise SchemeError(f"{len(helpers)} helpers, a degree-{degree} share needs {needed}")


@lru_cache(maxsize=256)
def lagrange_at(
    points: tuple[float, ...], helpers: tuple[int, ...], target: int
) -> tuple[FloatArray, FloatArray]:
    """Weights ``lambda_j`` (one per helper, in order) with ``sum_j lambda_j q(x_j) =
    q(x_target)`` for every polynomial q of degree below ``len(helpers)``.

    Computed in exact rationals and returned as double-doubles (hi, lo), each (|H|,).
    """
    xs = [Fraction(points[h]) for h in helpers]
    at = Fraction(points[target])
    weights = []
    for j, xj in enumerate(xs):
        w = Fraction(1)
        for k, xk in enumerate(xs):
            if k != j:
                w *= (at - xk) / (xj - xk)
        weights.append(w)
    hi = np.array([float(w) for w in weights])
    lo = np.array([float(w - Fraction(h)) for w, h in zip(weights, hi, strict=True)])
    hi.setflags(write=False)
    lo.setflags(write=False)
    return hi, lo


def context(requester: int, nonce: int, helpers: Sequence[int], items: Sequence[str]) -> bytes:
    """The bytes that bind a recovery's mask seeds to one request.

    Helpers told different helper sets or items derive unrelated streams, so their masks do
    not cancel and the requester learns nothing from a request it made inconsistent.
    """
    packed: bytes = msgpack.packb(
        ["swarmshare/v1 recovery", requester, nonce, sorted(helpers), list(items)],
        use_bin_type=True,
    )
    return packed


def mask_sigma(
    scheme: Scheme, helpers: tuple[int, ...], target: int, *, coefficient_scale: float
) -> float:
    """Mask std for recovering a share whose polynomial coefficients are of
    ``coefficient_scale`` (public), from ``helpers`` for ``target``.

    :data:`MASK_RATIO` times the largest ``|lambda_j|`` times a bound on a share's magnitude,
    ``coefficient_scale * sum_{k <= |H| - 1} max|x|^k``. Every helper computes the same value.
    """
    hi, _ = lagrange_at(scheme.points, tuple(helpers), target)
    top = max(abs(scheme.points[h]) for h in helpers)
    bound = coefficient_scale * sum(top**k for k in range(len(helpers)))
    return MASK_RATIO * float(np.max(np.abs(hi))) * bound


def agreement_tolerance(sigma: float, helpers: int) -> float:
    """The largest elementwise difference two honest recoveries of one share, each from
    ``helpers`` helpers with masks of std at most ``sigma``, can show.

    A recovery is a double-double sum of ``2 helpers`` parts (each answer's hi and lo); each
    answer is itself a double-double sum of ``helpers + 3`` terms, ``helpers - 1`` of them
    masks. Summing m terms this way errs by at most about ``m**2 u**2`` times the sum of their
    magnitudes (u = 2**-53), and a mask is below 8 sigma (a Gaussian draw past 8 std has
    probability 1e-15 per scalar), an answer below ``8 sigma sqrt(helpers)``. Two recoveries
    differ by at most twice one's error. For 5 helpers this is 4.7e-28 sigma; measured on the
    paper mission's gain shares, 4.4e-31 sigma at most. There sigma is 3.4e9, so a lie that
    passes moves a gain share (entries up to 50) by less than 1.6e-18.
    """
    u2 = 2.0**-106
    per_answer = (helpers + 3) ** 2 * u2 * (helpers - 1) * 8 * sigma
    parts = (2 * helpers) ** 2 * u2 * helpers * 8 * sigma * math.sqrt(helpers)
    return 2 * (helpers * per_answer + parts)


def agree(a: DoubleDouble, b: DoubleDouble, *, tolerance: float) -> bool:
    """Whether two recoveries of one share are equal within ``tolerance``, elementwise."""
    difference = (a[0] - b[0]) + (a[1] - b[1])
    return bool(np.all(np.abs(difference) <= tolerance))


#: A helper set tried and the class of what it gave (equal classes: shares that agree).
Tried = tuple[tuple[int, ...], int]


def confirmed(tried: Sequence[Tried]) -> tuple[int, int] | None:
    """Indices of two disjoint helper sets of ``tried`` whose shares agree, if any."""
    for i, (first, value) in enumerate(tried):
        for k in range(i):
            earlier, other = tried[k]
            if other == value and set(earlier).isdisjoint(first):
                return k, i
    return None


def next_helpers(
    candidates: Sequence[int], size: int, tried: Sequence[Tried], rng: random.Random
) -> tuple[int, ...]:
    """The next helper set of a checked recovery: one that, with an earlier set, can be the
    disjoint pair of honest sets that confirms the share.

    It supposes at most one helper lies, and keeps the suppositions the results allow
    (nobody lies, or helper x does: then every set without x gave one class). It pairs with
    the earlier set that is honest under most of them, and takes the candidates outside it
    that are the liar under fewest (ties: in the order given for the first two sets, then at
    random). With one liar among 12 candidates and sets of 5 the true share is confirmed
    within 8 sets, wherever the liar is and whatever it adds; two liars adding the same
    amount may get theirs confirmed (see the module docstring).
    """
    pool = list(candidates)
    if len(pool) < size:
        raise SchemeError(f"{len(pool)} candidates, a recovery needs {size}")
    suppositions: list[int | None] = [
        x
        for x in [None, *pool]
        if len({value for helpers, value in tried if x is None or x not in helpers}) <= 1
    ]
    suspected = {c: suppositions.count(c) for c in pool}
    best: tuple[int, tuple[int, ...]] | None = None
    for earlier in [helpers for helpers, _ in tried] or [()]:
        rest = [c for c in pool if c not in earlier]
        if len(rest) < size:
            continue
        if len(tried) >= 2:  # the first two: the best candidates, then the best others
            rng.shuffle(rest)
        rest.sort(key=suspected.__getitem__)
        chosen = tuple(sorted(rest[:size]))
        honest = sum(x is None or (x not in earlier and x not in chosen) for x in suppositions)
        if best is None or honest > best[0]:
            best = (honest, chosen)
    if best is None:  # no earlier set leaves room for a disjoint one
        rng.shuffle(pool)
        return tuple(sorted(pool[:size]))
    return best[1]


#: A helper's share of an item: float64, or a double-double (hi, lo).
Share = FloatArray | DoubleDouble


def answer(
    shares: Mapping[str, Share],
    *,
    scheme: Scheme,
    party: int,
    requester: int,
    helpers: Sequence[int],
    seeds: Mapping[int, bytes],
    sigmas: Mapping[str, float],
) -> dict[str, tuple[FloatArray, FloatArray]]:
    """Helper ``party``'s answer to a recovery: ``lambda_j s_j + z_j`` for each item.

    Parameters
    ----------
    shares:
        This helper's shares, by item name (the requester asked for these items).
    helpers:
        The helper set of the request (``party`` among them).
    seeds:
        For every other helper k, the seed this helper shares with k for this request
        (:func:`protocol.crypto.mask_seed` with :func:`context`).
    sigmas:
        Mask std per item (:func:`mask_sigma`), the same on every helper.

    Returns
    -------
    dict
        By item, the answer as a double-double (hi, lo) of the share's shape.

    Raises
    ------
    SchemeError
        If the helper set is unusable, ``party`` is not in it, or a seed or sigma is missing.
    """
    order = tuple(helpers)
    check_helpers(scheme, requester, order, degree=len(order) - 1)
    if party not in order:
        raise SchemeError(f"server {party} is not in the helper set {order}")
    others = sorted(k for k in order if k != party)
    if set(seeds) != set(others):
        raise SchemeError(f"need a seed for each other helper {others}, got {sorted(seeds)}")
    if set(sigmas) != set(shares):
        raise SchemeError(f"need a mask std for each item {sorted(shares)}")
    w_hi, w_lo = lagrange_at(scheme.points, order, requester)
    lam_hi, lam_lo = float(w_hi[order.index(party)]), float(w_lo[order.index(party)])
    streams = {k: ChaChaGaussian(seeds[k]) for k in others}
    out = {}
    for name in sorted(shares):  # every helper draws its streams in the same order
        held = shares[name]
        s, s_lo = held if isinstance(held, tuple) else (held, None)
        s = np.asarray(s, dtype=np.float64)
        p, e = two_prod(np.full(s.shape, lam_hi), s)
        terms = [p, e, lam_lo * s]
        if s_lo is not None:
            terms.append(lam_hi * np.asarray(s_lo, dtype=np.float64))
        for k in others:
            sign = 1.0 if party < k else -1.0
            terms.append(sign * (sigmas[name] * streams[k].normal(s.shape)))
        out[name] = sum_rows(np.stack(terms, axis=-1))
    return out


def combine(answers: Mapping[int, Answer], items: Sequence[str]) -> dict[str, DoubleDouble]:
    """The requester's shares, by item: the sum of every helper's answer, a double-double.

    Raises
    ------
    SchemeError
        If an answer lacks an item or the shapes disagree.
    """
    out = {}
    for name in items:
        parts: list[FloatArray] = []
        for helper in sorted(answers):
            got = answers[helper].get(name)
            if got is None:
                raise SchemeError(f"helper {helper}'s answer lacks {name!r}")
            parts.extend(np.asarray(a, dtype=np.float64) for a in got)
        if len({p.shape for p in parts}) != 1:
            raise SchemeError(f"answers for {name!r} have different shapes")
        out[name] = sum_rows(np.stack(parts, axis=-1))
    return out
