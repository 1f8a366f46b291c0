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
from collections.abc import Mapping
from dataclasses import dataclass
from fractions import Fraction
from functools import lru_cache

import numpy as np
from numpy.typing import NDArray

from swarmshare.protocol.errors import ReconstructionError
from swarmshare.protocol.exact import dot_dd, reconstruct_dd
from swarmshare.protocol.sharing import Decoded, Scheme

FloatArray = NDArray[np.float64]

#: Tolerance of a relation's residual, relative to ``sum_j |c_j| |y_j|``, for shares made
#: on an exact (double-double) path: every output the agents decode.
EXACT = 2.0**-72
#: The same for float64 shares whose computation rounded each once or a few times (honest
#: residuals ~1e-16 of the scale): the re-sharing checks' own shares.
ROUNDED = 2.0**-44
#: A sender is named only if the others then hold well inside the tolerance, to this fraction
#: of it (honest residuals stay far below: 2^-101 of the scale against 2^-72 at ``EXACT``).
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
    """

    hi: FloatArray
    lo: FloatArray


@lru_cache(maxsize=4096)
def relations(points: tuple[float, ...], parties: tuple[int, ...], degree: int) -> Relations:
    """The ``m - degree - 1`` exact relations between the shares of ``parties``."""
    xs = [Fraction(points[p]) for p in parties]
    m = len(parties)
    rows = max(m - degree - 1, 0)
    hi = np.zeros((rows, m))
    lo = np.zeros((rows, m))
    base = list(range(degree + 1))
    for r in range(rows):
        members = [*base, degree + 1 + r]
        weights = {}
        for j in members:
            prod = Fraction(1)
            for other in members:
                if other != j:
                    prod *= xs[j] - xs[other]
            weights[j] = 1 / prod
        top = max(abs(w) for w in weights.values())
        for j, w in weights.items():
            scaled = w / top
            hi[r, j] = float(scaled)
            lo[r, j] = float(scaled - Fraction(hi[r, j]))
    hi.setflags(write=False)
    lo.setflags(write=False)
    return Relations(hi, lo)


def relation_values(hi: FloatArray, lo: FloatArray, rel: Relations) -> FloatArray:
    """Each relation's value ``sum_j c_j (hi_j + lo_j)`` on double-double shares ``(m, k)``,
    ``(r, k)``, to ~2^-90 of its terms (:func:`protocol.exact.dot_dd`)."""
    value, _ = dot_dd((rel.hi, rel.lo), (hi, lo))
    return value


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
    value = rel.hi @ hi if lo is None else relation_values(hi, lo, rel)
    size = (
        np.abs(hi)
        if magnitude is None
        else np.broadcast_to(magnitude.reshape(len(magnitude), -1), hi.shape)
    )
    scale = np.abs(rel.hi) @ size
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

    Raises
    ------
    ReconstructionError
        Fewer than ``degree + 2`` shares (nothing to check them with), or an inconsistency
        that ``e = (m - degree - 1) // 2`` wrong senders cannot explain.
    """
    m = len(parties)
    correctable = max((m - degree - 1) // 2, 0)
    if m < degree + 2:
        raise ReconstructionError(
            "no redundancy to check the shares", received=m, degree=degree, correctable=0
        )
    for size in range(correctable + 1):
        for drop in itertools.combinations(range(m), size):
            keep = [k for k in range(m) if k not in drop]
            kept = tuple(parties[k] for k in keep)
            known = None if magnitude is None else magnitude[keep]
            low = None if lo is None else lo[keep]
            if consistent(hi[keep], low, scheme, kept, degree, bound, known):
                zeros = np.zeros_like(hi[keep]) if low is None else low
                value = reconstruct_dd(hi[keep], zeros, scheme, kept, degree=degree)
                named = tuple(sorted(parties[k] for k in drop))
                if named and not consistent(
                    hi[keep], low, scheme, kept, degree, bound / CLEAR_LIAR, known
                ):
                    named = ()  # too near the tolerance to tell who is off
                return Decoded(value, named, kept)
    raise ReconstructionError(
        "shares are inconsistent beyond what can be corrected",
        received=m,
        degree=degree,
        correctable=correctable,
    )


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
