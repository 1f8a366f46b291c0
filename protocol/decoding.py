"""Checked decoding of double-double shares: every wrong share that matters is caught.

The servers' answers are shares of a polynomial of known degree ``d``; ``m`` of them satisfy
``m - d - 1`` linear relations, and a wrong share breaks at least one. The check is only as
strong as its tolerance: a share may be off by anything the tolerance lets through, and the
decoded value moves with it. So the relations are exact and evaluated at the precision the
honest computation has, not at float64's:

- **Exact relations.** Over a base of ``d + 1`` shares and one more share ``k``, the
  divided difference of order ``d + 1`` vanishes: ``sum_j c_j y_j = 0`` with
  ``c_j = 1 / prod_{l != j} (x_j - x_l)``. The weights are rationals (the points are
  dyadic), scaled so the largest is 1 and held as double-doubles (error below ``u^2 |c|``,
  ``u = 2^-53``).
- **Double-double residuals.** ``sum_j c_j (hi_j + lo_j)`` with exact products and a
  compensated sum: its rounding is below ``(4m u)^2 sum_j |c_j| |y_j|``.
- **Honest bound.** An honest share on an exact path (the state shared as double-doubles,
  a public gain or gain shares re-shared as double-doubles, exact products and sums) is
  within a few ``(k u)^2 |terms|`` of the polynomial, with ``k`` the length of the sums that
  made it (up to ~1 300 for a plan row on a shared gain) and ``|terms|`` within a few tens
  of ``|y|``; a share recovered by a restarted server is summed from answers a
  million times its size, in three words, and keeps ``2^-90`` of it. The tolerance
  :data:`EXACT` = 2^-72 of ``sum_j |c_j| |y_j|`` is over a hundred times that bound
  (measured honest residuals are below 2^-90 of it).

What wrong shares can still do is what the tolerance lets through: the adversarial tests
solve for the corruption of the liars' shares that moves the decoded value most while every
relation holds (a linear programme) and measure that move. Decoding also
insists on redundancy: a value is decoded only from ``d + 2`` or more consistent shares, and
``e`` wrong ones are corrected only from ``d + 1 + 2e`` (so no ``e`` liars can make another
consistent polynomial of that size).
"""

from __future__ import annotations

import itertools
import math
from collections.abc import Iterator, Mapping
from dataclasses import dataclass, field
from fractions import Fraction
from functools import lru_cache

import numpy as np
from numpy.typing import NDArray

from swarmshare.protocol.errors import ReconstructionError
from swarmshare.protocol.exact import (
    DoubleDouble,
    combine_dd,
    dot_dd,
    exact_zero_weights,
    weighted_sums_dd,
)
from swarmshare.protocol.sharing import Decoded, Scheme

FloatArray = NDArray[np.float64]

#: Tolerance of a relation's residual, relative to ``sum_j |c_j| |y_j|``, for shares made
#: on an exact (double-double) path: every output the agents decode.
EXACT = 2.0**-72
#: The same for float64 shares whose computation rounded each once or a few times (honest
#: residuals ~1e-16 of the scale): the re-sharing checks' own shares.
ROUNDED = 2.0**-44
#: A sender is named only if the others then hold well inside the tolerance, to this fraction
#: of it (honest residuals stay far below: at most 2^-82.8 of the scale in the gain
#: computation's openings, 2-24 agents on 5-25 servers, against 2^-72 at ``EXACT``).
#: Near the tolerance a corruption could otherwise be pinned on an honest sender whose
#: relations happen to weigh it less: the first subset that held at the tolerance was taken.
CLEAR_LIAR = 8.0


@dataclass(frozen=True)
class Relations:
    """The exact parity relations of ``parties``' shares at one degree.

    Attributes
    ----------
    hi, lo:
        Weights as double-doubles, ``(m - d - 1, m)``: row ``r`` relates the ``d + 1`` base
        shares (the first ones) and share ``d + 1 + r``.
    members:
        Those ``d + 2`` shares of each row, ``(m - d - 1, d + 2)``: the other weights are 0.
    """

    hi: FloatArray
    lo: FloatArray
    members: NDArray[np.intp]


@lru_cache(maxsize=4096)
def relations(points: tuple[float, ...], parties: tuple[int, ...], degree: int) -> Relations:
    """The ``m - degree - 1`` exact relations between the shares of ``parties``.

    In integers: the points are dyadic, so a common power of two makes them integers ``a``
    and the weight of share ``j`` is proportional to ``1 / P_j``, ``P_j = prod_l (a_j -
    a_l)`` over the relation's other members. Scaled by the smallest ``|P|`` (largest
    weight 1), each is the ratio of two integers, whose quotient Python rounds correctly;
    the low word is the rounded remainder.
    """
    ratios = [Fraction(points[p]) for p in parties]
    common = math.lcm(*(r.denominator for r in ratios))
    ints = [int(r * common) for r in ratios]
    m = len(parties)
    rows = max(m - degree - 1, 0)
    hi = np.zeros((rows, m))
    lo = np.zeros((rows, m))
    base = range(degree + 1)
    within = [math.prod(ints[j] - ints[k] for k in base if k != j) for j in base]
    for r in range(rows):
        extra = degree + 1 + r
        products = {j: within[j] * (ints[j] - ints[extra]) for j in base}
        products[extra] = math.prod(ints[extra] - ints[k] for k in base)
        top = min(abs(p) for p in products.values())
        for j, p in products.items():
            hi[r, j] = top / p
            num, den = hi[r, j].as_integer_ratio()
            lo[r, j] = (top * den - num * p) / (p * den)
    members = np.array([[*base, degree + 1 + r] for r in range(rows)], dtype=np.intp)
    for array in (hi, lo, members):
        array.setflags(write=False)
    return Relations(hi, lo, members.reshape(rows, degree + 2))


#: :func:`relation_values` takes the error-free BLAS products (:func:`protocol.exact.dot_dd`)
#: where their error bound is below this fraction of ``sum_j |c_j| |y_j|``, 2^6 below the
#: tightest check (:data:`EXACT`), and the entry-by-entry sums elsewhere (many servers: the
#: largest weights and the largest shares then sit far apart). The bound: each of the m
#: terms drops at most 7 slice products of ``2^-96`` of its line maxima (below 2^-91 of
#: ``max_j |c_j| max_j |y_j|`` with the maxima rounded up to powers of two).
FAST_RELATIONS = 2.0**-78


def relation_values(hi: FloatArray, lo: FloatArray, rel: Relations) -> DoubleDouble:
    """Each relation's value ``sum_j c_j (hi_j + lo_j)`` on double-double shares ``(m, k)``,
    a double-double ``(r, k)``, to ~``(m eps)^2 sum_j |c_j| |y_j|``
    (:func:`protocol.exact.weighted_sums_dd` over each relation's members only), or to
    :data:`FAST_RELATIONS` of it."""
    weights, size = np.abs(rel.hi), np.abs(hi)
    scale = weights @ size
    bound = 2.0**-91 * len(hi) * np.max(weights, axis=1)[:, None] * np.max(size, axis=0)
    if np.all(bound <= FAST_RELATIONS * scale):
        return dot_dd((rel.hi, rel.lo), (hi, lo))
    members = rel.members
    sparse = (np.take_along_axis(rel.hi, members, 1), np.take_along_axis(rel.lo, members, 1))
    return weighted_sums_dd(sparse, (hi[members], lo[members]))


def residuals(
    hi: FloatArray, lo: FloatArray | None, rel: Relations, magnitude: FloatArray | None = None
) -> tuple[FloatArray, FloatArray]:
    """Each relation's residual on shares ``(m, k)`` and its scale ``sum_j |c_j| |y_j|``
    (or ``sum_j |c_j| magnitude_j``, for a public ``magnitude`` of each share, (m,) or
    (m, k)).

    Double-double shares (``lo`` given) are related exactly; float64 shares (``lo`` None)
    in float64, to ~``m eps`` of the scale: enough for shares that carry float64 rounding
    anyway (checked at :data:`ROUNDED`).
    """
    value, scale = _signed_residuals(hi, lo, rel, magnitude)
    return np.abs(value), scale


def consistent(
    hi: FloatArray,
    lo: FloatArray | None,
    scheme: Scheme,
    parties: tuple[int, ...],
    degree: int,
    bound: float = EXACT,
    magnitude: FloatArray | None = None,
) -> bool:
    """Whether the shares lie on one degree-``degree`` polynomial, to ``bound`` (relative to
    the shares' size, or to a public ``magnitude`` of each, see :func:`residuals`)."""
    rel = relations(scheme.points, parties, degree)
    if rel.hi.shape[0] == 0:
        return True
    value, scale = residuals(hi, lo, rel, magnitude)
    return bool(np.all(value <= bound * scale))


#: When every drop set of up to the correctable size is at most this many (1 092 at 13
#: servers and degree 4), :func:`decode` screens them all (:func:`_fits`), smallest first,
#: and checks exactly those that pass. A true set always passes the screen; checking all
#: 1 092 exactly cost 2.6 s of CPU on every server whenever a dealer's check could not be
#: read (the strongest such dealer then stalled the swarm for seconds), the screen ~50 ms.
EXHAUSTIVE = 1100
#: Beyond, it checks exactly at most this many: a peeling locator's set (:func:`_peel`),
#: then sets screened on the relations of all the shares (the misfit fitted to the dropped
#: senders' columns in float64, :func:`_fits`), smallest sizes first, at most
#: :data:`SCREENED` of them. So no set of answers can make a decode cost more than a
#: bounded amount of work.
CHECKS = 64
SCREENED = 4096
#: A screened drop set passes when what is left of the misfit is below this fraction of it
#: (float64 rounding of a true fit is ~1e-16 of it times the fit's condition) or within a
#: margin of the tolerance; the exact check decides.
SCREEN_FIT = 2.0**-26
SCREEN_MARGIN = 2.0**8


def decode(
    hi: FloatArray,
    lo: FloatArray | None,
    scheme: Scheme,
    parties: tuple[int, ...],
    *,
    degree: int,
    bound: float = EXACT,
    magnitude: FloatArray | None = None,
) -> Decoded:
    """The secret from double-double shares ``(m, k)`` (or float64 ones, ``lo`` None),
    checked (see :func:`consistent`), with wrong senders named.

    The fewest senders whose shares the others do not hold with are left out. They are named
    (``wrong``) only if the others then hold within ``bound / CLEAR_LIAR``; otherwise the
    inconsistency is too close to the tolerance to tell who is off, and the value (which the
    rest hold to ``bound``) comes with nobody named: ``used`` shows who was left out.

    Who to leave out is searched in bounded time (:func:`_drop_sets`): with few senders
    every set up to the correctable size that passes a float64 screen, smallest first;
    with many, a peeling locator's set, then every screened set a budget reaches. Whatever
    set is found is checked exactly, and the redundancy rule makes its polynomial the only
    one (two consistent sets of ``m - e`` shares share ``degree + 1``), so the search can
    miss but not mislead.

    Raises
    ------
    ReconstructionError
        Fewer than ``degree + 2`` shares (nothing to check them with), or an inconsistency
        that ``e = (m - degree - 1) // 2`` wrong senders cannot explain (or that the
        bounded search did not locate).
    """
    m = len(parties)
    correctable = max((m - degree - 1) // 2, 0)
    if m < degree + 2:
        raise ReconstructionError(
            "no redundancy to check the shares", received=m, degree=degree, correctable=0
        )
    answers = _Answers(hi, lo, magnitude, scheme, parties, degree)
    for drop in itertools.chain([()], _drop_sets(answers, correctable, bound)):
        if answers.holds(drop, bound):
            keep = answers.keep(drop)
            low = np.zeros_like(hi[keep]) if lo is None else lo[keep]
            kept = tuple(parties[k] for k in keep)
            value, rest = combine_dd(exact_zero_weights(scheme.points, kept, degree), hi[keep], low)
            named = tuple(sorted(parties[k] for k in drop))
            if named and not answers.holds(drop, bound / CLEAR_LIAR):
                named = ()  # too near the tolerance to tell who is off
            return Decoded(value, named, kept, rest)
    raise ReconstructionError(
        "shares are inconsistent beyond what can be corrected",
        received=m,
        degree=degree,
        correctable=correctable,
    )


@dataclass(frozen=True)
class _Answers:
    """The shares :func:`decode` reads, and the relations of those left after a drop set
    (each drop set's computed once: the search, the check and the naming share them)."""

    hi: FloatArray
    lo: FloatArray | None
    magnitude: FloatArray | None
    scheme: Scheme
    parties: tuple[int, ...]
    degree: int
    seen: dict[tuple[int, ...], tuple[Relations, FloatArray, FloatArray]] = field(
        default_factory=dict, compare=False
    )

    def keep(self, drop: tuple[int, ...]) -> list[int]:
        """Indices of the shares left after leaving out ``drop`` (indices)."""
        return [k for k in range(len(self.parties)) if k not in drop]

    def misfit(self, drop: tuple[int, ...]) -> tuple[Relations, FloatArray, FloatArray]:
        """The relations of the shares left, their signed values and their scales."""
        if drop in self.seen:
            return self.seen[drop]
        keep = self.keep(drop)
        rel = relations(self.scheme.points, tuple(self.parties[k] for k in keep), self.degree)
        low = None if self.lo is None else self.lo[keep]
        known = None if self.magnitude is None else self.magnitude[keep]
        value, scale = _signed_residuals(self.hi[keep], low, rel, known)
        self.seen[drop] = rel, value, scale
        return rel, value, scale

    def holds(self, drop: tuple[int, ...], bound: float) -> bool:
        """Whether the shares left lie on one polynomial, to ``bound``."""
        _, value, scale = self.misfit(drop)
        return bool(np.all(np.abs(value) <= bound * scale))


def _signed_residuals(
    hi: FloatArray, lo: FloatArray | None, rel: Relations, magnitude: FloatArray | None
) -> tuple[FloatArray, FloatArray]:
    """:func:`residuals` with their signs: the misfit a drop set must explain."""
    value = rel.hi @ hi if lo is None else relation_values(hi, lo, rel)[0]
    size = (
        np.abs(hi)
        if magnitude is None
        else np.broadcast_to(magnitude.reshape(len(magnitude), -1), hi.shape)
    )
    return value, np.abs(rel.hi) @ size


def _drop_sets(answers: _Answers, correctable: int, bound: float) -> Iterator[tuple[int, ...]]:
    """Sets of senders (indices) to leave out, for :func:`decode` to check exactly."""
    m = len(answers.parties)
    sizes = range(1, correctable + 1)
    rel, misfit, scale = answers.misfit(())
    columns, target = _in_units(rel, misfit, scale)
    if sum(math.comb(m, e) for e in sizes) <= EXHAUSTIVE:
        for e in sizes:
            for drop in itertools.combinations(range(m), e):
                if _fits(columns[:, drop], target, bound):
                    yield drop
        return
    peeled = _peel(answers, correctable, bound)
    if peeled is not None:
        yield peeled
    screened = (
        drop
        for e in itertools.takewhile(
            lambda e: sum(math.comb(m, f) for f in range(1, e + 1)) <= SCREENED, sizes
        )
        for drop in itertools.combinations(range(m), e)
        if drop != peeled and _fits(columns[:, drop], target, bound)
    )
    yield from itertools.islice(screened, CHECKS - 1)


def _peel(answers: _Answers, correctable: int, bound: float) -> tuple[int, ...] | None:
    """A drop set found by peeling: the sender whose relation column explains most of the
    misfit of the shares left is left out too, and the misfit recomputed exactly, until the
    rest hold (then whoever the rest hold with is taken back) or ``correctable`` are out.

    Recomputing exactly after each sender matters: a share off by 1e-12 of its size is far
    outside the tolerance but invisible in float64 next to one off by its whole size.
    """
    drop: tuple[int, ...] = ()
    for _ in range(correctable):
        rel, misfit, scale = answers.misfit(drop)
        columns, target = _in_units(rel, misfit, scale)
        norms = np.linalg.norm(columns, axis=0)
        score = np.linalg.norm(columns.T @ target, axis=1) / np.where(norms > 0, norms, 1.0)
        drop = tuple(sorted((*drop, answers.keep(drop)[int(np.argmax(score))])))
        if answers.holds(drop, bound):
            for j in drop:
                fewer = tuple(k for k in drop if k != j)
                if answers.holds(fewer, bound):
                    drop = fewer
            return drop
    return None


def _in_units(
    rel: Relations, misfit: FloatArray, scale: FloatArray
) -> tuple[FloatArray, FloatArray]:
    """Relation weights and misfits with each relation in units of its own scale (where
    honest misfits are ~``bound`` everywhere)."""
    unit = np.max(scale, axis=1)
    unit = np.where(unit > 0, unit, 1.0)
    return rel.hi / unit[:, None], misfit / unit[:, None]


def _fits(columns: FloatArray, target: FloatArray, bound: float) -> bool:
    """Whether the misfit is (nearly) a combination of these senders' columns alone."""
    fit, *_ = np.linalg.lstsq(columns, target, rcond=None)
    rest = np.abs(target - columns @ fit)
    limit = SCREEN_FIT * np.max(np.abs(target), axis=0) + SCREEN_MARGIN * bound
    return bool(np.all(rest <= limit))


def decode_output(
    outputs: Mapping[int, tuple[FloatArray, FloatArray]],
    scheme: Scheme,
    *,
    degree: int,
    bound: float = EXACT,
) -> Decoded:
    """What an agent reads from the servers' output shares (double-doubles, by server): its
    plan, or its separation outputs.

    Checked at ``bound`` (see :func:`protocol.control.output_shares` for why every output
    is exact). A value that overflows float64 (shares
    near its range) is refused rather than returned as a NaN or infinite control.

    Raises
    ------
    ReconstructionError
        As :func:`decode`, or the shares overflow.
    """
    parties = tuple(sorted(outputs))
    hi = np.stack([np.asarray(outputs[p][0], dtype=np.float64) for p in parties])
    lo = np.stack([np.asarray(outputs[p][1], dtype=np.float64) for p in parties])
    with np.errstate(over="ignore", invalid="ignore"):
        decoded = decode(hi, lo, scheme, parties, degree=degree, bound=bound)
    if not np.all(np.isfinite(decoded.value)):
        raise ReconstructionError(
            "the shares overflow float64",
            received=len(parties),
            degree=degree,
            correctable=(len(parties) - degree - 1) // 2,
        )
    return decoded
