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
adds, unseen. But honest shares lie exactly on one polynomial (double-doubles consistent to
~1e-24 of their size), so every honest helper set recovers the same value up to the rounding
of its masked sum (:func:`agreement_tolerance`); :func:`agree` compares two recoveries at that
precision. r asks several sets and takes a share only from a group of sets that agree and have
no helper in common (:func:`confirmed`): a liar can only be in some of them, and the sets
without it give the true share. For a gain share (degree t, 5 of 12 helpers) two disjoint
sets are such a group; for a zero mask (degree 2t, 9 of 12) it takes at least four.
:func:`next_helpers` chooses the sets. It takes two liars adding the same amount, each in
some sets of the group, to pass.
"""

from __future__ import annotations

import itertools
import math
import random
from collections.abc import Callable, Mapping, Sequence
from fractions import Fraction
from functools import lru_cache

import msgpack
import numpy as np
from numpy.typing import NDArray

from swarmshare.protocol.errors import SchemeError
from swarmshare.protocol.exact import DoubleDouble, sum_rows3, two_prod, two_sum
from swarmshare.protocol.rng import ChaChaGaussian
from swarmshare.protocol.sharing import Scheme

FloatArray = NDArray[np.float64]
#: Three words of one number (hi, mid, lo): an answer, a million times the share it hides,
#: keeps the share to double-double precision only in three.
Words = tuple[FloatArray, FloatArray, FloatArray]
#: An answer: by item name, the weighted and masked share.
Answer = Mapping[str, Words]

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


#: How far honest shares may sit off their polynomial, relative to the public bound on a
#: share (:func:`mask_sigma`'s): dealt in double-double (a zero mask; two recoveries from
#: different helpers differ by 2^-109 of it)...
DEALT = 2.0**-100
#: ...or computed on shares and re-shared exactly (the gain: ~1e-24 of its entries).
COMPUTED = 2.0**-72


def agreement_tolerance(sigma: float, helpers: int, *, consistency: float) -> float:
    """The largest elementwise difference two honest recoveries of one share, each from
    ``helpers`` helpers with masks of std at most ``sigma``, can show, for shares consistent
    to ``consistency`` (:data:`DEALT`, :data:`COMPUTED`).

    Two parts, each counted twice (two recoveries):

    - The masks' rounding. An answer is a three-word sum of ``helpers + 3`` terms,
      ``helpers - 1`` of them masks, and a recovery one of ``3 helpers`` words; summing m
      terms so errs by about ``(m u)**3`` times the sum of their magnitudes (u = 2**-53).
      A mask is below 8 sigma (a Gaussian draw past 8 std has probability 1e-15 per
      scalar), an answer below ``8 sigma sqrt(helpers)``.
    - The shares' own. Each helper's weighted share is off by ``lambda_j`` times its
      share's error, below ``consistency`` times the public bound, and ``lambda_j`` times
      that bound is below ``sigma / MASK_RATIO``.

    The second dominates by far: for a zero mask (9 helpers) the tolerance is 2^-115 sigma,
    2^-83 of the requester's share (the agents' output check is at 2^-72), where two honest
    recoveries differ by 2^-128 sigma; for a gain share (5 helpers), 2^-89 sigma.
    """
    u3 = 2.0**-159
    per_answer = (helpers + 3) ** 3 * u3 * (helpers - 1) * 8 * sigma
    words = (3 * helpers) ** 3 * u3 * helpers * 8 * sigma * math.sqrt(helpers)
    shares = helpers * sigma / MASK_RATIO * consistency
    return 2 * (helpers * per_answer + words + shares)


def agree(a: DoubleDouble, b: DoubleDouble, *, tolerance: float) -> bool:
    """Whether two recoveries of one share are equal within ``tolerance``, elementwise."""
    difference = (a[0] - b[0]) + (a[1] - b[1])
    return bool(np.all(np.abs(difference) <= tolerance))


#: A helper set tried and the class of what it gave (equal classes: shares that agree).
Tried = tuple[tuple[int, ...], int]


def confirmed(tried: Sequence[Tried]) -> tuple[int, ...] | None:
    """Indices of sets of ``tried`` that gave one class and have no helper in common, if any.

    One liar can make wrong shares agree only in sets it is in, so such a group's share is
    the true one unless two or more helpers lie. For sets smaller than half the candidates
    (a gain share) the group is two disjoint sets; for larger ones (a mask, of degree 2t) it
    takes more.
    """
    for value in sorted({value for _, value in tried}):
        group = [k for k, (_, v) in enumerate(tried) if v == value]
        if not set(tried[group[0]][0]).intersection(*(tried[k][0] for k in group[1:])):
            return tuple(group)
    return None


#: Candidate sets scored per choice when their number is larger (then searched locally).
_ENUMERATED = 4096


def next_helpers(
    candidates: Sequence[int], size: int, tried: Sequence[Tried], rng: random.Random
) -> tuple[int, ...]:
    """The next helper set of a checked recovery: the one that brings a :func:`confirmed`
    group of honest sets closest, over every supposition the results still allow.

    It supposes at most one helper lies. A supposition is "nobody lies" or "helper x does";
    it holds while every tried set without x gave one class. Under it those sets are honest,
    and what is left to confirm is the helpers in all of them (every helper, if there are
    none). A new set makes progress under a supposition it is honest under (it avoids x) by
    leaving out helpers still to confirm; the set chosen makes the most progress summed over
    the suppositions, "nobody lies" first (ties: the order given for the first two sets,
    then at random). Nobody lying, 12 candidates confirm in 2 sets of 5 (a gain share) or 4
    of 9 (a mask); with one liar, whoever it is and whatever it adds, within 5 sets of 5 or
    13 of 9 (tested).

    Raises
    ------
    SchemeError
        If there are fewer than ``size`` candidates.
    """
    pool = list(candidates)
    if len(pool) < size:
        raise SchemeError(f"{len(pool)} candidates, a recovery needs {size}")
    open_by: dict[int | None, frozenset[int]] = {}  # supposition: helpers to confirm
    for x in [None, *pool]:
        honest = [(set(helpers), value) for helpers, value in tried if x not in helpers]
        if len({value for _, value in honest}) > 1:
            continue  # two honest sets disagree: x is not the only liar
        open_by[x] = frozenset(set(pool).intersection(*(h for h, _ in honest)))
    everyone = frozenset(pool)

    def score(chosen: frozenset[int]) -> tuple[float, float]:
        """Progress if nobody lies (the common case first), then over every supposition."""
        left_out = everyone - chosen
        made = {x: len(todo & left_out) / len(todo) for x, todo in open_by.items() if todo}
        return made.get(None, 0.0), sum(v for x, v in made.items() if x not in chosen)

    rank = {c: k for k, c in enumerate(pool)}
    ordered = len(tried) < 2

    def key(chosen: frozenset[int]) -> tuple[tuple[float, float], float]:
        tie = -sum(rank[c] for c in chosen) if ordered else rng.random()
        return score(chosen), tie

    if math.comb(len(pool), size) <= _ENUMERATED:
        best = max((frozenset(c) for c in itertools.combinations(pool, size)), key=key)
    else:
        best = _local_search(pool, size, score, rng)
    return tuple(sorted(best))


def _local_search(
    pool: list[int],
    size: int,
    score: Callable[[frozenset[int]], tuple[float, float]],
    rng: random.Random,
    starts: int = 8,
) -> frozenset[int]:
    """The best set found by single swaps from a few starts (the first: the first ``size``
    candidates), for pools too large to score every set."""
    found = []
    for start in range(starts):
        order = list(pool) if start == 0 else rng.sample(pool, len(pool))
        current = frozenset(order[:size])
        now = score(current)
        better = True
        while better:
            better = False
            swaps = (
                (current - {inside}) | {outside}
                for inside in sorted(current)
                for outside in pool
                if outside not in current
            )
            for swapped in swaps:
                if (after := score(swapped)) > now:
                    current, now, better = swapped, after, True
                    break
        found.append((now, current))
    return max(found, key=lambda scored: scored[0])[1]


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
) -> dict[str, Words]:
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
        By item, the answer in three words (hi, mid, lo) of the share's shape.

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
        out[name] = sum_rows3(np.stack(terms, axis=-1))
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
        hi, mid, lo = sum_rows3(np.stack(parts, axis=-1))
        top, rest = two_sum(hi, mid)
        out[name] = (top, rest + lo)
    return out
