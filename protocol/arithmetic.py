"""Secure arithmetic on shares, written as round programs for :mod:`protocol.rounds`.

Every function here runs inside one server: it holds that server's shares, does the local
linear algebra, and yields an :class:`~protocol.rounds.Exchange` whenever it needs the others.
All servers run the same code, so the rounds line up by program counter.

Multiplication of shared matrices, both protocols:

* ``beaver``: a triple ``([A], [B], [C = AB])`` is consumed; ``D = X - A`` and ``E = Y - B``
  are opened in one round and ``[XY] = DE + D[B] + [A]E + [C]`` is local. The openings are
  noisy copies of X and Y, accounted in :mod:`protocol.leakage`.
* ``reshare``: each server multiplies its shares (a degree-2t sharing of XY), re-shares that
  product with a fresh degree-t polynomial, and everyone recombines the sub-shares with the
  degree-2t Lagrange weights at zero (Gennaro–Rabin–Rabin degree reduction). Nothing is
  opened; it needs 2t+1 responsive servers.

Triples are made by the servers themselves (no dealer): t+1 dealers each share random
matrices, the sums are the triple's A and B, and C = AB is computed by degree reduction.
"""

from __future__ import annotations

from collections.abc import Generator, Mapping
from dataclasses import dataclass, field, replace
from typing import Any

import numpy as np
from numpy.typing import NDArray

from swarmshare.protocol.decoding import EXACT, ROUNDED, decode, relation_values, relations
from swarmshare.protocol.errors import ReconstructionError, SchemeError
from swarmshare.protocol.exact import (
    DoubleDouble,
    affine_dd,
    combine_dd,
    dot_dd,
    exact_zero_weights,
    matmul_dd,
    reconstruct_dd,
    share_dd,
    sum_rows,
)
from swarmshare.protocol.rng import GaussianSource
from swarmshare.protocol.rounds import Exchange, Received
from swarmshare.protocol.sharing import Scheme, reconstruct, share

FloatArray = NDArray[np.float64]


@dataclass(frozen=True)
class Noise:
    """Public noise levels, relative to each quantity's public scale.

    Attributes
    ----------
    share_ratio:
        Sharing-polynomial coefficient std divided by the quantity's scale, for sharings the
        servers make (masks, re-sharings, model secrets).
    mask_ratio:
        Beaver mask std divided by the masked quantity's scale.
    """

    share_ratio: float = 10.0
    mask_ratio: float = 1.0


@dataclass
class Context:
    """What a server's programs need: who it is, the scheme, randomness, the triple store."""

    party: int
    scheme: Scheme
    rng: GaussianSource
    noise: Noise = field(default_factory=Noise)
    triples: list[Triple] = field(default_factory=list)
    live: frozenset[int] | None = None
    consumed: list[tuple[tuple[int, ...], tuple[int, ...]]] = field(default_factory=list)
    flagged: set[int] = field(default_factory=set)  # servers caught sending wrong values
    checks: list[ReshareCheck] = field(default_factory=list)  # re-sharings not yet checked

    @property
    def t(self) -> int:
        """Threshold (sharing degree)."""
        return self.scheme.threshold

    @property
    def everyone(self) -> frozenset[int]:
        """All server ids."""
        return frozenset(range(self.scheme.n))

    def available(self) -> frozenset[int]:
        """Live servers not caught sending a wrong value (:attr:`flagged`)."""
        return (self.everyone if self.live is None else self.live) - self.flagged

    def canonical(self, count: int) -> frozenset[int]:
        """The ``count`` lowest-numbered :meth:`available` servers.

        Rounds whose result depends on *which* servers contributed (sums of dealt sharings,
        degree reduction) wait for exactly this set, so every server combines the same
        contributions without a coordinator. A server caught lying is left out: the same
        lie reaches every server, so they all leave it out at the same round.
        """
        live = sorted(self.available())
        if len(live) < count:
            raise SchemeError(f"{len(live)} live servers, {count} needed")
        return frozenset(live[:count])

    def dealers(self) -> frozenset[int]:
        """The t+1 canonical dealers of random sharings: at least one of them is honest."""
        return self.canonical(self.t + 1)

    def take_triple(
        self, shape_a: tuple[int, ...], shape_b: tuple[int, ...]
    ) -> Generator[Exchange, Received, Triple]:
        """The first stored triple with these factor shapes, made on the spot if none is.

        Every server runs the same program against the same store, so they all run out at
        the same point and generate the missing triple together (four extra rounds).
        """
        self.consumed.append((shape_a, shape_b))
        for k, triple in enumerate(self.triples):
            if triple.a.shape == shape_a and triple.b.shape == shape_b:
                return self.triples.pop(k)
        made = yield from generate_triples(self, [(shape_a, shape_b)])
        return made[0]


@dataclass(frozen=True)
class Triple:
    """This server's shares of a unit-scale Beaver triple ``C = A @ B``."""

    a: FloatArray
    b: FloatArray
    c: FloatArray


def broadcast(ctx: Context, arrays: Mapping[str, FloatArray]) -> dict[int, Mapping[str, Any]]:
    """The same arrays for every server, this one included."""
    return {p: arrays for p in range(ctx.scheme.n)}


def open_values(
    ctx: Context,
    shares: Mapping[str, FloatArray | DoubleDouble],
    *,
    degree: int | None = None,
    scales: Mapping[str, float] | None = None,
) -> Generator[Exchange, Received, dict[str, FloatArray]]:
    """Reveal shared values to every server, correcting wrong shares (one round).

    Each server broadcasts its shares; the value is decoded from all that arrived (less the
    servers already caught, while enough are left), which is at least one share more than
    the degree needs, with wrong ones corrected and named (``ctx.flagged``). Float64 shares
    carry float64 rounding and are checked at :data:`ROUNDED`; double-double shares (hi, lo)
    are exact and checked at :data:`EXACT`. A single server, as in the dry run that counts
    triples, has nothing to check with.

    ``scales``: by name, the public magnitude of the terms a float64 share was computed
    from, when it may be far smaller than they are (``X - A``: a difference of two shares
    of similar size rounds by eps of theirs, not of its own). The check is then relative to
    the larger of a share and :func:`share_magnitude` of that scale.

    Raises
    ------
    SchemeError
        If the openings cannot be decoded (too many wrong shares).
    """
    deg = ctx.t if degree is None else degree
    arrays: dict[str, FloatArray] = {}
    for name, value in shares.items():
        if isinstance(value, tuple):
            arrays[name], arrays[name + ".lo"] = value
        else:
            arrays[name] = value
    heard = ctx.available()  # a server caught lying is not waited for (nor heard) again
    received = yield Exchange(
        broadcast(ctx, arrays), quorum=min(deg + 2, len(heard)), senders=heard
    )
    opened = {}
    for name, value in shares.items():
        # A server caught in an earlier name of this opening is not heard for the later ones
        # (while enough others are left to check with): each new error meets the full
        # correction budget.
        parties = tuple(sorted(received))
        trusted = tuple(p for p in parties if p not in ctx.flagged)
        if len(trusted) >= deg + 2:
            parties = trusted
        exact = isinstance(value, tuple)
        try:
            his = np.stack([np.asarray(received[p][name], dtype=np.float64) for p in parties])
            los = (
                np.stack([np.asarray(received[p][name + ".lo"]) for p in parties])
                if exact
                else None
            )
        except (KeyError, ValueError) as error:
            raise SchemeError(f"the opening of {name!r} is incomplete: {error!r}") from error
        shape = his.shape[1:]
        flat = his.reshape(len(parties), -1)
        if len(parties) == ctx.scheme.n == deg + 1:
            opened[name] = reconstruct(his, ctx.scheme, parties, degree=deg)
            continue
        known = None
        if scales is not None and name in scales and not exact:
            public = share_magnitude(ctx, parties, deg, scales[name])
            known = np.maximum(np.abs(flat), public[:, None])
        try:
            decoded = decode(
                flat,
                None if los is None else los.reshape(len(parties), -1),
                ctx.scheme,
                parties,
                degree=deg,
                bound=EXACT if exact else ROUNDED,
                magnitude=known,
            )
        except ReconstructionError as error:
            raise SchemeError(f"the opening of {name!r} cannot be decoded: {error}") from error
        ctx.flagged.update(decoded.wrong)
        opened[name] = decoded.value.reshape(shape)
    return opened


#: Random linear checks of each dealer's zero sharing per deal.
ZERO_CHECKS = 8
#: The blinding sharing of a check is this much larger than the combination it hides.
CHECK_BLIND = 1e3
#: Std of each dealer's part of the check's coin (the coin is their sum, rounded).
COIN_STD = 1e9
#: A check's opened value counts as zero up to this fraction of its shares' magnitude
#: (honest rounding of the double-double combination is below 2^-90 of it).
ZERO_TOLERANCE = 2.0**-80


def coin_part(ctx: Context) -> FloatArray:
    """Shares (n, 1) of this dealer's random part of a coin; the dealers' parts sum to it."""
    return share(COIN_STD * ctx.rng.normal((1,)), ctx.scheme, ctx.rng, sigma=COIN_STD)


def coin_generator(coin: FloatArray) -> np.random.Generator:
    """The public generator an opened coin seeds (rounded, so servers whose openings
    differ in the last bits agree)."""
    return np.random.default_rng(int(abs(round(float(coin[0])))))


def deal_zero(
    ctx: Context, shape: tuple[int, ...], *, degree: int, scale: float
) -> Generator[Exchange, Received, DoubleDouble]:
    """A fresh sharing of zero of the given degree, summed over the canonical dealers whose
    sharing checks out (three rounds).

    Added to a degree-2t output share it re-randomises the output polynomial's higher
    coefficients without changing its value. A dealer that shared ``c`` instead of zero would
    add ``c`` to every control, consistently, so no agent could see it: each deal is checked.

    1. Each dealer deals its zero sharing Z_d (a double-double, so it adds no rounding to the
       outputs), a blinding sharing of :data:`ZERO_CHECKS` zeros K_d, and a degree-t sharing
       of a random coin part.
    2. Every server opens the coin (robustly: wrong openings are corrected and named). The
       coin, unknown to any dealer when it dealt, seeds a public random matrix rho.
    3. Every server opens ``rho Z_d + K_d`` for each dealer, in double-double; each must
       decode to zero. K_d hides the combination it opens. A dealer whose check is not zero
       is named (``ctx.flagged``) and left out of the sum; at least one of the t + 1 dealers is
       honest, so the rest is still a sharing of zero no coalition of t knows. With only
       ``degree + 1`` servers up the checks still show that each deal is of zero, but a
       wrong one cannot be pinned on anybody: the program fails.

    Each dealer names the dealer set it picked; a server whose own pick differs (its live view
    disagreed, e.g. around a server's restart) fails the program rather than sum
    contributions that do not form one sharing.

    Raises
    ------
    SchemeError
        If a dealer picked another dealer set than this server, sent an incomplete deal, or
        the checks could not be decoded (too few servers answered, or too many lied).
    """
    dealers = ctx.dealers()
    order = sorted(dealers)
    picked = np.array(order, dtype=np.float64)
    size = int(np.prod(shape))
    n = ctx.scheme.n
    outgoing: dict[int, dict[str, FloatArray]] = {p: {} for p in range(n)}
    if ctx.party in dealers:
        z_hi, z_lo = share_dd(np.zeros(size), ctx.scheme, ctx.rng, sigma=scale, degree=degree)
        blind = scale * np.sqrt(size) * CHECK_BLIND
        k_hi, k_lo = share_dd(
            np.zeros(ZERO_CHECKS), ctx.scheme, ctx.rng, sigma=blind, degree=degree
        )
        coin = coin_part(ctx)
        outgoing = {
            p: {
                "z": z_hi[p].reshape(shape),
                "z.lo": z_lo[p].reshape(shape),
                "k": k_hi[p],
                "k.lo": k_lo[p],
                "coin": coin[p],
                "dealers": picked,
            }
            for p in range(n)
        }
    dealt = yield Exchange(outgoing, quorum=len(dealers), senders=dealers)
    for d in order:
        theirs = dealt[d].get("dealers")
        if theirs is None or not np.array_equal(theirs, picked):
            named = None if theirs is None else [int(v) for v in np.ravel(theirs)]
            raise SchemeError(
                f"server {d} dealt zero masks for dealers {named}, "
                f"this server picked {sorted(dealers)}"
            )
        missing = {"z", "z.lo", "k", "k.lo", "coin"} - set(dealt[d])
        if missing:
            raise SchemeError(f"server {d}'s zero-mask deal lacks {sorted(missing)}")
    coin_share = np.sum([np.asarray(dealt[d]["coin"]) for d in order], axis=0)
    opened = yield from open_values(ctx, {"coin": coin_share})
    rho = coin_generator(opened["coin"]).standard_normal((ZERO_CHECKS, size))
    checks: dict[str, FloatArray] = {}
    for d in order:
        z_hi, z_lo = (np.asarray(dealt[d][k]).reshape(-1) for k in ("z", "z.lo"))
        v_hi, v_lo = affine_dd(rho, z_hi, z_lo, np.asarray(dealt[d]["k"]), dealt[d]["k.lo"])
        checks[f"{d}"], checks[f"{d}.lo"] = v_hi, v_lo
    heard = ctx.available()
    # With only degree + 1 servers up, the checks are read without redundancy: a check that
    # is not zero then shows that somebody lied but not who, and the deal fails as a whole.
    quorum = min(degree + 2, max(len(heard), degree + 1))
    answers = yield Exchange(broadcast(ctx, checks), quorum=quorum, senders=heard)
    parties = tuple(sorted(answers))
    honest = []
    for d in order:
        try:
            his = np.stack([np.asarray(answers[p][f"{d}"]) for p in parties])
            los = np.stack([np.asarray(answers[p][f"{d}.lo"]) for p in parties])
            if len(parties) > degree + 1:
                decoded = decode(his, los, ctx.scheme, parties, degree=degree, bound=EXACT)
                ctx.flagged.update(decoded.wrong)
                value = decoded.value
            else:
                value = reconstruct_dd(his, los, ctx.scheme, parties, degree=degree)
        except (KeyError, ValueError, ReconstructionError) as error:
            raise SchemeError(
                f"the zero-mask checks of dealer {d} cannot be read: {error}"
            ) from error
        if np.all(np.abs(value) <= ZERO_TOLERANCE * np.abs(his).max()):
            honest.append(d)
        elif len(parties) > degree + 1:
            ctx.flagged.add(d)
        else:
            raise SchemeError(
                f"the zero-mask check of dealer {d} is not zero, and with {len(parties)} "
                f"servers (degree {degree}) there is no redundancy to tell who lied"
            )
    if not honest:
        raise SchemeError(f"no dealer's zero mask passed its check (dealers {order})")
    ones = (np.ones(len(honest)), np.zeros(len(honest)))
    return combine_dd(
        ones,
        np.stack([np.asarray(dealt[d]["z"]) for d in honest]),
        np.stack([np.asarray(dealt[d]["z.lo"]) for d in honest]),
    )


#: A combiner's re-shared value may be off the others' polynomial by this fraction of the
#: public magnitude of the shares it re-shares (see :func:`share_magnitude`). The products
#: re-shared are formed error-free from float64 shares (and Beaver's products from
#: error-free terms), so an honest share carries one rounding of its own size: honest
#: relations reach 2^-51.4 of the magnitude (measured over gain computations of 2-24
#: agents on 5-13 servers, both protocols). What a liar can still hide below it is measured
#: in the tests (``tests/protocol/test_resharing.py``).
RESHARE_TOLERANCE = 2.0**-48
#: The same for values summed in float64 from several products (the plan gain's rows), whose
#: shares carry a few roundings of their terms: honest relations reach 2^-49.6.
SUMMED_TOLERANCE = 2.0**-44


#: Random combinations of each re-shared value's entries that its check opens.
CHECK_COMBINATIONS = 4


@dataclass(frozen=True)
class ReshareCheck:
    """This server's part of checking one re-sharing, carried by the next two rounds.

    Attributes
    ----------
    combiners:
        Who re-shared, in order; ``degree`` the degree of the shares they re-shared.
    syndromes:
        By name, this server's float64 shares ``(r, k)`` of the
        ``r = len(combiners) - degree - 1`` parity relations over the combiners' values
        (float64 is ample: they are compared with ``tolerance``).
    magnitudes:
        By name, the public magnitude of each combiner's share, ``(len(combiners),)``.
    coin:
        This server's share of the check's coin (the sum of the combiners' parts, dealt
        with the sub-shares, so no combiner knew it when it re-shared).
    tolerance:
        How far off the polynomial a value may be, relative to its magnitude.
    combined, sizes:
        Once the coin is open: this server's shares ``(r, c)`` of ``c`` random combinations
        of the relations' entries, and each combiner's public magnitude in them ``(m, c)``.
    """

    combiners: tuple[int, ...]
    degree: int
    syndromes: dict[str, FloatArray]
    magnitudes: dict[str, FloatArray]
    coin: FloatArray
    tolerance: float = RESHARE_TOLERANCE
    combined: FloatArray | None = None
    sizes: FloatArray | None = None


def share_magnitude(
    ctx: Context, parties: tuple[int, ...], degree: int, scale: float
) -> FloatArray:
    """Public size of the parties' shares of a degree-``degree`` sharing whose value has
    entries of size ``scale``: a degree-t share (noise ``share_ratio`` times its scale) or
    a local product of two, ``(share_ratio sum_k |x|^k)^(degree / t) scale``."""
    t = max(ctx.t, 1)
    x = np.abs(ctx.scheme.point_array(parties))
    per_factor = ctx.noise.share_ratio * sum(x**k for k in range(t + 1))
    return np.asarray(scale * per_factor ** (degree / t), dtype=np.float64)


def combiners_of(ctx: Context, degree: int) -> frozenset[int]:
    """Who re-shares degree-``degree`` shares (see :func:`reshare_exact`)."""
    wanted = min(len(ctx.available()), degree + 1 + max(ctx.t, 1))
    return ctx.canonical(max(degree + 1, wanted))


def reshare_exact(
    ctx: Context,
    shares: Mapping[str, DoubleDouble],
    scales: Mapping[str, float],
    *,
    degree: int,
    magnitudes: Mapping[str, float] | None = None,
    tolerance: float = RESHARE_TOLERANCE,
) -> Generator[Exchange, Received, dict[str, DoubleDouble]]:
    """Degree-``degree`` shares re-shared as degree-t shares, double-doubles (one round).

    The ``degree + 1 + t`` lowest-numbered available servers (or all of them, if fewer) are
    the combiners (t relations: with fewer than there are liars, the liars could choose
    their shifts so that the relations cancel): each re-shares its share with a fresh degree-t
    polynomial (a double-double, so nothing is rounded), and every server recombines the
    sub-shares with the exact least-squares weights at zero. The new shares lie on one
    degree-t polynomial to ~eps^2 of their size, however far from one the old shares were
    (a float64 computation leaves them off by its rounding). Nothing is opened.

    A combiner that re-shared a wrong value ``h + delta`` would shift the result for
    everyone, consistently. So with at least ``degree + 2`` combiners every re-sharing is
    checked, two rounds behind (:func:`flush_checks` ends a program with them): each server
    forms its shares of the parity relations over the combiners' values
    (:func:`protocol.decoding.relations`: zero for values on one polynomial). The combiners
    deal a coin with their sub-shares; the next round opens it, and the one after opens
    :data:`CHECK_COMBINATIONS` random combinations (seeded by the coin, so unknown to a
    combiner when it chose its lie) of each relation's entries, instead of every entry.
    Combiners whose values break them beyond ``tolerance`` (of their public
    share size, combined the same way) are located, named in ``ctx.flagged`` and the program
    fails (the caller computes again without them). What the opened combinations show is
    the honest shares' rounding (~1e-15 of their size) and the lies.

    Parameters
    ----------
    shares:
        This server's shares, by name, as double-doubles (hi, lo).
    scales:
        Public magnitude of each value's entries; the sub-sharing noise is
        ``ctx.noise.share_ratio`` times it.
    magnitudes:
        Where the shares are larger than ``scales`` says (a product whose factors cancel,
        as in :func:`masked_solve`), the public magnitude that sizes the check instead.
    tolerance:
        :data:`RESHARE_TOLERANCE`, or :data:`SUMMED_TOLERANCE` for values summed in float64.

    Raises
    ------
    SchemeError
        A check of an earlier re-sharing failed (see :func:`_verify`).
    """
    n = ctx.scheme.n
    sizes = scales if magnitudes is None else magnitudes
    combiners = combiners_of(ctx, degree)
    pending = ctx.checks
    outgoing: dict[int, dict[str, Any]] = {}
    if ctx.party in combiners:  # only they are waited for, so only they send
        outgoing = {p: _check_arrays(pending) for p in range(n)}
        coin = coin_part(ctx)
        for name, (h_hi, h_lo) in shares.items():
            hi, lo = share_dd(
                h_hi.reshape(-1),
                ctx.scheme,
                ctx.rng,
                sigma=ctx.noise.share_ratio * scales[name],
                secret_lo=h_lo.reshape(-1),
            )
            for p in range(n):
                outgoing[p][name], outgoing[p][name + ".lo"] = hi[p], lo[p]
        for p in range(n):
            outgoing[p]["coinpart"] = coin[p]
    received = yield Exchange(outgoing, quorum=len(combiners), senders=combiners)
    ctx.checks = _advance(ctx, pending, received)
    parties = tuple(sorted(combiners))
    weights = exact_zero_weights(ctx.scheme.points, parties, degree)
    out = {}
    syndromes = {}
    rel = relations(ctx.scheme.points, parties, degree)
    for name, (h_hi, _) in shares.items():
        try:
            hi = np.stack([np.asarray(received[p][name]) for p in parties])
            lo = np.stack([np.asarray(received[p][name + ".lo"]) for p in parties])
        except (KeyError, ValueError) as error:
            raise SchemeError(f"a re-sharing of {name!r} is incomplete: {error!r}") from error
        v_hi, v_lo = combine_dd(weights, hi, lo)
        out[name] = (v_hi.reshape(h_hi.shape), v_lo.reshape(h_hi.shape))
        if rel.hi.shape[0]:
            syndromes[name] = relation_values(hi, lo, rel)
    if syndromes:
        try:
            coin_share = np.sum([np.asarray(received[p]["coinpart"]) for p in parties], axis=0)
        except (KeyError, ValueError) as error:
            raise SchemeError(f"a re-sharing lacks its coin: {error!r}") from error
        ctx.checks.append(
            ReshareCheck(
                parties,
                degree,
                syndromes,
                {name: share_magnitude(ctx, parties, degree, sizes[name]) for name in syndromes},
                coin_share,
                tolerance,
            )
        )
    return out


def flush_checks(ctx: Context) -> Generator[Exchange, Received, None]:
    """Finish the checks of the last re-sharings (two rounds, none if nothing is pending):
    a program that re-shares ends with this.

    Raises
    ------
    SchemeError
        See :func:`_verify`.
    """
    while ctx.checks:
        pending = ctx.checks
        senders = frozenset(pending[-1].combiners)
        arrays = _check_arrays(pending) if ctx.party in senders else None
        received = yield Exchange(
            {} if arrays is None else broadcast(ctx, arrays), quorum=len(senders), senders=senders
        )
        ctx.checks = _advance(ctx, pending, received)


def _check_arrays(pending: list[ReshareCheck]) -> dict[str, Any]:
    """What a round carries for the pending checks: a coin share, or combined relations."""
    arrays: dict[str, Any] = {}
    for k, check in enumerate(pending):
        if check.combined is None:
            arrays[f"coin{k}"] = check.coin
        else:
            arrays[f"check{k}"] = check.combined.ravel()
    return arrays


def _opened(
    ctx: Context, received: Received, name: str, magnitude: FloatArray | None = None
) -> FloatArray:
    """A degree-t value opened from everyone's float64 shares of it, liars named; checked
    to :data:`ROUNDED` of the shares' size, or of a public ``magnitude`` of the value's
    terms (one per entry)."""
    parties = tuple(sorted(received))
    try:
        values = np.stack([np.asarray(received[p][name], dtype=np.float64) for p in parties])
        known = None if magnitude is None else np.tile(magnitude.ravel(), (len(parties), 1))
        decoded = decode(
            values, None, ctx.scheme, parties, degree=ctx.t, bound=ROUNDED, magnitude=known
        )
    except (KeyError, ValueError, ReconstructionError) as error:
        raise SchemeError(f"the re-sharing checks cannot be opened: {error!r}") from error
    ctx.flagged.update(decoded.wrong)
    return decoded.value


def _advance(ctx: Context, pending: list[ReshareCheck], received: Received) -> list[ReshareCheck]:
    """After a round that carried the pending checks' arrays: open the coins and combine,
    or verify; returns the checks still pending."""
    left = []
    for k, check in enumerate(pending):
        if check.combined is not None:
            # Each share of a relation's value is a sum of the combiners' sub-shares, which
            # cancel when the values lie on one polynomial: its rounding is a fraction of
            # those terms' size, not of its own (which may be far smaller).
            assert check.sizes is not None
            rel = relations(ctx.scheme.points, check.combiners, check.degree)
            terms = np.abs(rel.hi) @ check.sizes
            _verify(ctx, check, _opened(ctx, received, f"check{k}", terms))
            continue
        coin = _opened(ctx, received, f"coin{k}")
        gen = coin_generator(coin)
        combined, sizes = [], []
        for name, values in check.syndromes.items():
            rho = gen.standard_normal((CHECK_COMBINATIONS, values.shape[1]))
            # error-free: a float64 sum over a large matrix's entries would round by more
            # than the check's tolerance (k = 480^2 entries: ~eps sqrt(k) of the sum)
            combined.append(matmul_dd(values, rho.T)[0])
            sizes.append(np.outer(check.magnitudes[name], np.linalg.norm(rho, axis=1)))
        left.append(
            replace(
                check,
                combined=np.concatenate(combined, axis=1),
                sizes=np.concatenate(sizes, axis=1),
            )
        )
    return left


def _verify(ctx: Context, check: ReshareCheck, opened: FloatArray) -> None:
    """Locate combiners whose values break the opened combinations of the relations.

    Raises
    ------
    SchemeError
        If a combiner re-shared a wrong value (it is added to ``ctx.flagged``), or more did
        than can be located: the re-sharing's result cannot be trusted.
    """
    combiners, degree = check.combiners, check.degree
    assert check.sizes is not None
    rel = relations(ctx.scheme.points, combiners, degree)
    rows = rel.hi.shape[0]
    syndrome = opened.reshape(rows, -1)  # (rows, K): relation r's combined values
    # values that differ from the combiners' by a degree-``degree`` polynomial: zero on the
    # base, and on combiner d + 1 + r what makes relation r hold
    pivots = rel.hi[np.arange(rows), degree + 1 + np.arange(rows)]
    shifted = np.zeros((len(combiners), syndrome.shape[1]))
    shifted[degree + 1 :] = syndrome / pivots[:, None]
    try:
        located = decode(
            shifted,
            None,
            ctx.scheme,
            combiners,
            degree=degree,
            bound=check.tolerance,
            magnitude=check.sizes,
        )
    except ReconstructionError as error:
        raise SchemeError(
            f"more combiners among {list(combiners)} re-shared wrong values than can be "
            f"located: {error}"
        ) from error
    if len(located.used) == len(combiners):
        return
    if not located.wrong:
        # Off the polynomial, but so near the tolerance that the decoder names nobody
        # (CLEAR_LIAR): rather than pin it on an honest combiner, the program fails.
        raise SchemeError(
            f"a re-sharing among {list(combiners)} is off the combiners' polynomial, but no "
            "combiner can be told apart"
        )
    ctx.flagged.update(located.wrong)
    raise SchemeError(f"servers {list(located.wrong)} re-shared values off the others' polynomial")


def reshare_many(
    ctx: Context,
    products: Mapping[str, DoubleDouble],
    scales: Mapping[str, float],
) -> Generator[Exchange, Received, dict[str, FloatArray]]:
    """Reduce degree-2t shares of several products to degree t in one round.

    The local products of large shares are far larger than the product itself, so they are
    formed, re-shared and recombined as double-doubles (:func:`reshare_exact`); the new
    degree-t shares are rounded to float64 once.

    Parameters
    ----------
    products:
        This server's degree-2t shares (local products of degree-t shares), by name, as
        double-doubles (hi, lo).
    scales:
        Public magnitude of each product's entries.
    """
    out = yield from reshare_exact(ctx, products, scales, degree=2 * ctx.t)
    return {name: hi for name, (hi, _) in out.items()}


def mul_reshare(
    ctx: Context, pairs: Mapping[str, tuple[FloatArray, FloatArray]], scales: Mapping[str, float]
) -> Generator[Exchange, Received, dict[str, FloatArray]]:
    """``[X @ Y]`` for several pairs at once by degree reduction (one round, opens nothing)."""
    products = {name: matmul_dd(x, y) for name, (x, y) in pairs.items()}
    return (yield from reshare_many(ctx, products, scales))


def mul_beaver(
    ctx: Context,
    pairs: Mapping[str, tuple[FloatArray, FloatArray]],
    scales: Mapping[str, tuple[float, float]],
) -> Generator[Exchange, Received, dict[str, FloatArray]]:
    """``[X @ Y]`` for several pairs at once with Beaver triples (one opening round).

    Parameters
    ----------
    pairs:
        This server's shares of X and Y, by name.
    scales:
        Public magnitudes of X's and Y's entries; the unit triple is scaled by
        ``mask_ratio`` times them so the opened ``X - A`` and ``Y - B`` hide X and Y.
    """
    used: dict[str, tuple[FloatArray, FloatArray, FloatArray]] = {}
    masked: dict[str, FloatArray] = {}
    terms: dict[str, float] = {}
    for name, (x, y) in pairs.items():
        triple = yield from ctx.take_triple(x.shape, y.shape)
        alpha = ctx.noise.mask_ratio * scales[name][0]
        beta = ctx.noise.mask_ratio * scales[name][1]
        a, b, c = alpha * triple.a, beta * triple.b, alpha * beta * triple.c
        used[name] = (a, b, c)
        masked[name + ".d"] = x - a
        masked[name + ".e"] = y - b
        terms[name + ".d"] = (1.0 + ctx.noise.mask_ratio) * scales[name][0]
        terms[name + ".e"] = (1.0 + ctx.noise.mask_ratio) * scales[name][1]
    opened = yield from open_values(ctx, masked, scales=terms)
    out = {}
    for name, (a, b, c) in used.items():
        d, e = opened[name + ".d"], opened[name + ".e"]
        # The share-dependent products error-free, so every server's share carries one
        # rounding of its own size: the shares stay on one polynomial to ~eps, which the
        # checks of later re-sharings can then be held to (float64 products left them off
        # by ~sqrt(k) eps of their terms). D E is public, the same on every server.
        hi, lo = sum_rows(np.stack([*matmul_dd(d, b), *matmul_dd(a, e), c], axis=-1))
        out[name] = hi + (lo + d @ e)
    return out


def deal_random(
    ctx: Context, shapes: Mapping[str, tuple[int, ...]], dealers: frozenset[int]
) -> Generator[Exchange, Received, dict[str, FloatArray]]:
    """Shares of secret random matrices with unit-variance N(0, 1) entries, by name, summed
    over the dealers whose sharings check out (three rounds).

    1. Each of ``dealers`` shares its own N(0, 1 / d) matrices (d dealers, sharing noise
       ``share_ratio / sqrt(d)``), a blinding sharing of :data:`ZERO_CHECKS` random values
       :data:`CHECK_BLIND` times larger, and a part of a coin.
    2. The coin is opened; unknown to any dealer when it dealt, it seeds a public matrix rho.
    3. Every server opens ``rho S_d + K_d`` for each dealer d, decoded with redundancy. A
       dealer's sharing that is not one degree-t polynomial shows as wrong openings; so does
       a server that lies about its opening. Which of the two cannot be told for one dealer,
       but a liar lies about honest dealers too: a server wrong in the checks of t + 1 or
       more dealers (one of them honest) is named, and a dealer whose check still shows
       anything wrong, or cannot be decoded, is left out (not named). At least t + 1 of
       2t + 1 dealers are honest, so what is summed is still random to any coalition of t.

    A coalition that holds some kept dealers knows their parts; the rest stays hidden as long
    as one kept dealer is outside it.

    Raises
    ------
    SchemeError
        If a deal is incomplete, the coin cannot be opened, or no dealer's sharing checked
        out.
    """
    order = sorted(dealers)
    unit = 1.0 / np.sqrt(len(order))
    n = ctx.scheme.n
    size = sum(int(np.prod(shape)) for shape in shapes.values())
    outgoing: dict[int, dict[str, FloatArray]] = {p: {} for p in range(n)}
    if ctx.party in dealers:
        blind = CHECK_BLIND * ctx.noise.share_ratio * unit * np.sqrt(size)
        parts = {
            name: share(
                unit * ctx.rng.normal(shape),
                ctx.scheme,
                ctx.rng,
                sigma=ctx.noise.share_ratio * unit,
            )
            for name, shape in shapes.items()
        }
        parts["k"] = share(blind * ctx.rng.normal((ZERO_CHECKS,)), ctx.scheme, ctx.rng, sigma=blind)
        parts["coin"] = coin_part(ctx)
        for p in range(n):
            outgoing[p] = {name: part[p] for name, part in parts.items()}
    dealt = yield Exchange(outgoing, quorum=len(order), senders=dealers)
    try:
        mine = {
            d: {
                name: np.asarray(dealt[d][name], dtype=np.float64).reshape(shape)
                for name, shape in {**shapes, "k": (ZERO_CHECKS,), "coin": (1,)}.items()
            }
            for d in order
        }
    except (KeyError, ValueError) as error:
        raise SchemeError(f"a random deal is incomplete: {error!r}") from error
    opened = yield from open_values(ctx, {"coin": np.sum([mine[d]["coin"] for d in order], axis=0)})
    rho = coin_generator(opened["coin"]).standard_normal((ZERO_CHECKS, size))
    checks = {
        str(d): rho @ np.concatenate([mine[d][name].reshape(-1) for name in shapes]) + mine[d]["k"]
        for d in order
    }
    heard = ctx.available()
    answers = yield Exchange(
        broadcast(ctx, checks), quorum=min(ctx.t + 2, len(heard)), senders=heard
    )
    parties = tuple(sorted(answers))
    wrong: dict[int, set[int] | None] = {}
    for d in order:
        if len(parties) <= ctx.t + 1:  # nothing to check with (a single server's dry run)
            wrong[d] = set()
            continue
        try:
            values = np.stack([np.asarray(answers[p][str(d)], dtype=np.float64) for p in parties])
            wrong[d] = set(
                decode(values, None, ctx.scheme, parties, degree=ctx.t, bound=ROUNDED).wrong
            )
        except (KeyError, ValueError, ReconstructionError):
            wrong[d] = None
    liars = {
        p for p in parties if sum(1 for w in wrong.values() if w is not None and p in w) > ctx.t
    }
    ctx.flagged.update(liars)
    kept = [d for d in order if (w := wrong[d]) is not None and not w - liars]
    if not kept:
        raise SchemeError(f"no dealer's random sharing checked out (dealers {order})")
    rescale = np.sqrt(len(order) / len(kept))  # public: unit variance with fewer dealers
    return {name: rescale * np.sum([mine[d][name] for d in kept], axis=0) for name in shapes}


def generate_triples(
    ctx: Context, shapes: list[tuple[tuple[int, ...], tuple[int, ...]]]
) -> Generator[Exchange, Received, list[Triple]]:
    """Make unit-scale triples for the given factor shapes, with no dealer (four rounds).

    Rounds 1-3: the t+1 canonical dealers deal random A and B, checked (:func:`deal_random`).
    Round 4: ``C = A @ B`` by degree reduction. No coalition of t servers knows A or B, since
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
    pairs: Mapping[str, tuple[FloatArray, FloatArray]],
    scales: Mapping[str, tuple[float, float]],
) -> Generator[Exchange, Received, dict[str, FloatArray]]:
    """``[X @ Y]`` for several pairs with the configured protocol (``beaver`` or ``reshare``).

    ``scales`` gives the public magnitude of X's and Y's entries; reshare uses their product
    times the inner dimension as the scale of the result.
    """
    if protocol == "beaver":
        return (yield from mul_beaver(ctx, pairs, scales))
    if protocol == "reshare":
        product_scales = {
            name: sx * sy * np.sqrt(pairs[name][0].shape[-1]) for name, (sx, sy) in scales.items()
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
    protocol: str,
    m: FloatArray,
    rhs: FloatArray,
    *,
    rows: int,
    matrix_scale: float,
    rhs_scale: float,
    inverse_scale: float,
) -> Generator[Exchange, Received, FloatArray]:
    """Shares of the first ``rows`` rows of ``M^-1 @ rhs`` for a shared invertible M, in ten
    rounds whatever M's size or condition.

    1-3. Two secret random matrices S1, S2 with N(0, 1) entries are dealt and checked
       (:func:`deal_random`, by 2t + 1 dealers).
    4-6. ``O = S1 M S2`` is computed (two products) and opened; every server inverts it in
       the clear.
    7. ``X0 = S2 O^-1 S1`` (one product): a share of M^-1. These three products are degree
       reductions in double-double whatever ``protocol`` says: O's inverse magnifies any
       inconsistency between O, S1 and S2 by O's condition.
    8-10. One Newton–Schulz step on the rows wanted, ``X1 = X0 (2I - M X0)``: ``T = X0[:rows]
       M``, then ``X1[:rows] = 2 X0[:rows] - T X0``, then times ``rhs``: only the first
       product is of full size.

    The opening replaces the ~``2 log2(cond M)`` rounds of a Newton iteration from a cold
    start; over the reals O is not independent of M, but Gaussian factors are rotation
    invariant, so with both unknown O depends on M only through its singular values (counted
    by :func:`protocol.leakage.masked_opening_noise_var`). The Newton step squares the error
    of X0, which the random factors' condition multiplies (cond(O) reaches 1e5-1e7 for
    M of size 120), so the result is as exact as the products that form it.

    Parameters
    ----------
    m:
        This server's share of M, shape (k, k).
    rhs:
        This server's share of the right-hand side, shape (k, c).
    matrix_scale, rhs_scale, inverse_scale:
        Public magnitudes (RMS of the entries) of M, of ``rhs`` and of M^-1; they set masks
        and re-sharing noise.

    Raises
    ------
    SchemeError
        If the opened O is singular to working precision (:data:`SINGULAR`: M is, or, with
        probability near zero, the random factors are), or as the rounds it runs.
    """
    k = m.shape[0]
    root = float(np.sqrt(k))
    dealers = ctx.canonical(min(2 * ctx.t + 1, len(ctx.available())))
    masks = yield from deal_random(ctx, {"s1": (k, k), "s2": (k, k)}, dealers)
    s1, s2 = masks["s1"], masks["s2"]
    # O in double-double whatever the protocol: its inverse is multiplied by the factors'
    # condition, so O must be consistent with S1, M and S2 to more than float64 shares give
    ms = yield from reshare_exact(
        ctx, {"ms": matmul_dd(m, s2)}, {"ms": matrix_scale * root}, degree=2 * ctx.t
    )
    o = yield from reshare_exact(
        ctx, {"o": dot_dd(s1, ms["ms"])}, {"o": matrix_scale * k}, degree=2 * ctx.t
    )
    opened = yield from open_values(ctx, o)
    condition = np.linalg.cond(opened["o"])
    if not condition < SINGULAR:
        raise SchemeError(f"the masked matrix is singular (condition {condition:.1e})")
    inverse = np.linalg.inv(opened["o"])
    # S2 O^-1 is public times shares, so local. Its factors are as large as O^-1 is (S1^-1
    # and S2^-1 are in it) and cancel to M^-1: reduced with noise of M^-1's size, its check
    # sized by the factors'.
    s2p = s2 @ inverse
    factor_scale = float(np.sqrt(np.mean(inverse**2))) * root
    x0 = yield from reshare_exact(
        ctx,
        {"x0": matmul_dd(s2p, s1)},
        {"x0": inverse_scale},
        degree=2 * ctx.t,
        magnitudes={"x0": factor_scale * root},
    )
    x = x0["x0"][0]
    near = yield from multiply(
        ctx, protocol, {"t": (x[:rows], m)}, {"t": (inverse_scale, matrix_scale)}
    )
    rows_x = yield from multiply(
        ctx, protocol, {"tx": (near["t"], x)}, {"tx": (1.0 / root, inverse_scale)}
    )
    refined = 2.0 * x[:rows] - rows_x["tx"]
    out = yield from multiply(
        ctx, protocol, {"z": (refined, rhs)}, {"z": (inverse_scale, rhs_scale)}
    )
    return out["z"]
