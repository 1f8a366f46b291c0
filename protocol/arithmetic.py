"""The ground of secure arithmetic on shares: a server's context, openings, coins, and
checked re-sharing, written as round programs for :mod:`protocol.rounds`.

Every function here runs inside one server: it holds that server's shares, does the local
linear algebra, and yields an :class:`~protocol.rounds.Exchange` whenever it needs the others.
All servers run the same code, so the rounds line up by program counter.

:func:`open_values` opens shared values robustly (wrong shares corrected and named);
:func:`reshare_exact` re-shares each server's double-double share with a fresh polynomial and
recombines, every combiner's re-sharing checked against the others'. The random sharings the
servers deal are :mod:`protocol.dealing`; multiplication and the masked solve are
:mod:`protocol.multiplication`.
"""

from __future__ import annotations

from collections import Counter
from collections.abc import Generator, Iterable, Mapping, Sequence
from dataclasses import dataclass, field, replace
from typing import Any

import numpy as np
from numpy.typing import NDArray

from swarmshare.protocol.decoding import decode, relation_values, relations
from swarmshare.protocol.errors import ReconstructionError, SchemeError
from swarmshare.protocol.exact import (
    DoubleDouble,
    combine_dd,
    dot_dd,
    each_part,
    exact_zero_weights,
    reconstruct_dd,
    share_dd,
)
from swarmshare.protocol.rng import GaussianSource
from swarmshare.protocol.rounds import Exchange, Received
from swarmshare.protocol.sharing import Scheme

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
    #: Servers caught by a check whose verdict every honest server reaches alike (a
    #: re-sharing's relations, a zero deal's value): left out of every canonical set.
    flagged: set[int] = field(default_factory=set)
    #: Servers whose shares this server corrected in an opening. An opening's verdict is this
    #: server's alone (a sender can send one server a wrong share and the others right ones),
    #: so it only leaves them out of this server's own decodes, never out of a canonical set:
    #: otherwise one equivocating sender would split the servers on who takes part.
    suspects: set[int] = field(default_factory=set)
    checks: list[ReshareCheck] = field(default_factory=list)  # re-sharings not yet checked
    #: A dry run that only counts what a program consumes (:attr:`consumed`): triples it
    #: lacks are zero ones, not made with the other servers.
    dry: bool = False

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


@dataclass(frozen=True)
class Triple:
    """This server's shares of a unit-scale Beaver triple ``C = A @ B``, double-doubles."""

    a: DoubleDouble
    b: DoubleDouble
    c: DoubleDouble


def broadcast(ctx: Context, arrays: Mapping[str, FloatArray]) -> dict[int, Mapping[str, Any]]:
    """The same arrays for every server, this one included."""
    return {p: arrays for p in range(ctx.scheme.n)}


def openers(ctx: Context) -> frozenset[int]:
    """The servers whose shares an opening is decoded from: the 3t + 1 canonical ones
    (every :meth:`Context.available` server when fewer). A server caught lying is left out
    by every server at the same round, so all wait for the same senders; a suspect is one
    server's own verdict and stays (:attr:`Context.suspects`)."""
    return ctx.canonical(min(3 * ctx.t + 1, len(ctx.available())))


def open_values(
    ctx: Context, shares: Mapping[str, DoubleDouble]
) -> Generator[Exchange, Received, dict[str, DoubleDouble]]:
    """Reveal degree-t double-double shares to every server, correcting wrong shares (one
    round, after any pending re-sharing checks).

    The 3t + 1 canonical servers (:func:`openers`) broadcast their shares; the value is
    decoded from all that arrived (less the servers already caught or suspected, while
    enough are left), which is at least one share more than the degree needs, at
    :data:`EXACT` (the shares lie on one polynomial to ~eps^2), with wrong ones corrected
    and suspected (``ctx.suspects``: what one server decodes, another need not, so it is not
    a verdict they share). 3t + 1 shares correct the t wrong ones any coalition can send;
    more would add bytes and decoding work, not safety. A single server, as in the dry run
    that counts triples, has nothing to check with.

    Raises
    ------
    SchemeError
        If the openings cannot be decoded (too many wrong shares), or as
        :func:`flush_checks`.
    """
    deg = ctx.t
    if ctx.checks:
        # What is opened may come from re-sharings not yet checked: a combiner that re-shared
        # garbage would make it unreadable with nobody named. Their checks come first (two
        # rounds), so such a combiner is named by every server before anything is opened.
        yield from flush_checks(ctx)
    arrays: dict[str, FloatArray] = {}
    for name, (hi, lo) in shares.items():
        arrays[name], arrays[name + ".lo"] = hi, lo
    heard = openers(ctx)  # a server caught lying is not waited for (nor heard) again
    outgoing = broadcast(ctx, arrays) if ctx.party in heard else {}
    received = yield Exchange(outgoing, quorum=min(deg + 2, len(heard)), senders=heard)
    opened = {}
    for name in shares:
        # A server caught or suspected earlier is not heard for the later names (while enough
        # others are left to check with): each new error meets the full correction budget.
        parties = tuple(sorted(received))
        distrusted = ctx.flagged | ctx.suspects
        trusted = tuple(p for p in parties if p not in distrusted)
        if len(trusted) >= deg + 2:
            parties = trusted
        try:
            his, los = (
                np.stack([np.asarray(received[p][key], dtype=np.float64) for p in parties])
                for key in (name, name + ".lo")
            )
        except (KeyError, ValueError) as error:
            raise SchemeError(f"the opening of {name!r} is incomplete: {error!r}") from error
        shape = his.shape[1:]
        if len(parties) == ctx.scheme.n == deg + 1:
            weights = exact_zero_weights(ctx.scheme.points, parties, deg)
            opened[name] = combine_dd(weights, his, los)
            continue
        try:
            decoded = decode(
                his.reshape(len(parties), -1),
                los.reshape(len(parties), -1),
                ctx.scheme,
                parties,
                degree=deg,
            )
        except ReconstructionError as error:
            raise SchemeError(f"the opening of {name!r} cannot be decoded: {error}") from error
        ctx.suspects.update(decoded.wrong)
        opened[name] = (decoded.value.reshape(shape), decoded.low.reshape(shape))
    return opened


#: Std of each dealer's part of a coin (the coin is the sum of the parts that open, rounded).
COIN_STD = 1e9


def coin_part(ctx: Context) -> DoubleDouble:
    """Shares (n, 1) of this dealer's random part of a coin, double-doubles."""
    return share_dd(COIN_STD * ctx.rng.normal((1,)), ctx.scheme, ctx.rng, sigma=COIN_STD)


def coin_parts(parts: list[tuple[Any, Any]]) -> DoubleDouble:
    """This server's shares of the dealers' coin parts, one column each, from the (hi, lo)
    shares it got.

    Raises
    ------
    SchemeError
        If a part is not one number in two words.
    """
    try:
        hi = np.concatenate([np.asarray(h, dtype=np.float64).reshape(1) for h, _ in parts])
        lo = np.concatenate([np.asarray(w, dtype=np.float64).reshape(1) for _, w in parts])
    except (TypeError, ValueError) as error:
        raise SchemeError(f"a coin part is malformed: {error!r}") from error
    return hi, lo


@dataclass(frozen=True)
class Coin:
    """An opened coin: the public generator it seeds, and which dealers' parts made it (a
    server that could not read a part opened another coin than one that could)."""

    gen: np.random.Generator
    parts: FloatArray  # 1.0 for each part summed, 0.0 for one that could not be read

    def made_of(self, dealers: Sequence[int]) -> FloatArray:
        """The ids of the dealers (of ``dealers``, one per part) whose parts it sums: what a
        check answer says of the coin it was made with."""
        ids: FloatArray = np.asarray(dealers, dtype=np.float64)[self.parts == 1.0]
        return ids


def suspect_wrong_in_many(ctx: Context, wrong: Iterable[Iterable[int]]) -> set[int]:
    """Suspect (and return) the senders found wrong in more than t of the dealers' sharings
    (``wrong``: one collection per dealer). One of those dealers is honest, so the sender
    lied; one wrong in fewer may only have been dealt wrong shares."""
    times = Counter(p for senders in wrong for p in senders)
    liars = {p for p, count in times.items() if count > ctx.t}
    ctx.suspects.update(liars)
    return liars


def open_coin(ctx: Context, shares: Mapping[int, tuple[Any, Any]]) -> Coin:
    """The coin from every server's shares ``(hi, lo)`` of the dealers' parts
    (:func:`coin_parts`).

    Each part is decoded on its own, and the coin is the sum of the parts that decode: a
    dealer whose part is no sharing cannot make the coin unreadable, and one honest part
    keeps it secret. The parts are double-doubles decoded at :data:`EXACT`, so every server
    opens each one to ~2^-60 of its size whatever shares it decoded from (and whatever a
    liar sent it alone, inside the tolerance): rounded to an integer, the coin is the same
    on every server that read the same parts but with probability ~2^-29. Which parts a
    server reads can differ (a dealer's part with t wrong shares, and liars sending one
    server more wrong ones), so the coin says which it summed (:attr:`Coin.parts`). Senders
    wrong in more than t parts are suspected (:func:`suspect_wrong_in_many`).

    Raises
    ------
    SchemeError
        If the shares are malformed or no part decodes.
    """
    parties = tuple(sorted(shares))
    try:
        his = np.stack([np.asarray(shares[p][0], dtype=np.float64).reshape(-1) for p in parties])
        los = np.stack([np.asarray(shares[p][1], dtype=np.float64).reshape(-1) for p in parties])
    except (TypeError, ValueError) as error:
        raise SchemeError(f"the coin's shares are malformed: {error!r}") from error
    count = his.shape[1]
    if len(parties) == ctx.scheme.n == ctx.t + 1:  # a single server's dry run: no check
        values = list(reconstruct_dd(his, los, ctx.scheme, parties, degree=ctx.t))
        return Coin(_seeded(values), np.ones(count))
    values, read, wrong = [], np.zeros(count), []
    for k in range(count):
        try:
            decoded = decode(
                his[:, k : k + 1], los[:, k : k + 1], ctx.scheme, parties, degree=ctx.t
            )
        except ReconstructionError:
            continue
        wrong.append(decoded.wrong)
        values.append(decoded.value[0])
        read[k] = 1.0
    suspect_wrong_in_many(ctx, wrong)
    if not values:
        raise SchemeError(f"none of the coin's {count} parts can be opened")
    return Coin(_seeded(values), read)


def _seeded(values: list[Any]) -> np.random.Generator:
    return np.random.default_rng(int(abs(round(float(np.sum(values))))))


def coin_round(ctx: Context, parts: DoubleDouble) -> Generator[Exchange, Received, Coin]:
    """Open a coin from this server's shares of its parts (one round, see :func:`open_coin`)."""
    heard = ctx.available()
    arrays = {"coin": parts[0], "coin.lo": parts[1]}
    received = yield Exchange(
        broadcast(ctx, arrays), quorum=min(ctx.t + 2, len(heard)), senders=heard
    )
    try:
        shares = {p: (got["coin"], got["coin.lo"]) for p, got in received.items()}
    except KeyError as error:
        raise SchemeError(f"a coin opening lacks {error}") from error
    return open_coin(ctx, shares)


#: A verdict's vote, on the wire: no, yes, or (in the second round) undecided.
_NO, _YES, _UNDECIDED = 0.0, 1.0, 0.5


def agree(
    ctx: Context, verdicts: Mapping[str, bool]
) -> Generator[Exchange, Received, dict[str, bool]]:
    """The yes/no verdicts every server reached on its own, agreed on by all (one or two
    rounds), or the program fails.

    A verdict reached from what each server decoded (is this dealer's sharing whole?) can
    differ between servers when a server sent some of them wrong shares and the others right
    ones, and servers acting on different verdicts would compute on different sharings.

    With 3t + 1 or more servers heard it is graded agreement (two rounds): each votes its
    verdicts; each then says, for each verdict, the value that ``m - t`` of the ``m`` votes
    had (of those it got: each round takes ``m - t`` at its deadline), or that none had; a
    value that ``m - t`` of those say is agreed. If one
    honest server agrees on a value, no honest server agrees on the other; one that agrees
    on neither fails the program, and the others fail at the next round, which waits for
    it: a split is never acted on. When every honest server reached the same verdict, every
    one agrees on it, whatever up to t liars vote. With fewer servers heard (n < 3t + 1) a
    verdict is agreed only if every server heard voted it (one round), so one liar can make
    the program fail, never split it.

    Raises
    ------
    SchemeError
        If the servers' verdicts could not be agreed on (a liar among them, or servers that
        saw different shares).
    """
    names = sorted(verdicts)
    heard = ctx.available()
    m, t = len(heard), ctx.t
    mine = np.array([_YES if verdicts[k] else _NO for k in names])
    if m == 1:
        return dict(verdicts)
    # graded agreement needs no more than m - t of the votes at the deadline (a server
    # seconds late costs no agreement); unanimity needs them all
    quorum = m if m < 3 * t + 1 else m - t
    first = yield Exchange(broadcast(ctx, {"votes": mine}), quorum=quorum, senders=heard)
    votes = _votes(first, len(names))
    if m < 3 * t + 1:
        agreed = {k: bool(mine[i]) for i, k in enumerate(names) if np.all(votes[:, i] == mine[i])}
        if len(agreed) < len(names):
            raise SchemeError(
                f"the servers' verdicts on {sorted(set(names) - set(agreed))} differ "
                f"({m} servers, t = {t}: fewer than 3t + 1 need them unanimous)"
            )
        return agreed
    yes, no = (votes == _YES).sum(axis=0), (votes == _NO).sum(axis=0)
    said = np.where(yes >= m - t, _YES, np.where(no >= m - t, _NO, _UNDECIDED))
    second = yield Exchange(broadcast(ctx, {"votes": said}), quorum=quorum, senders=heard)
    grades = _votes(second, len(names))
    yes, no = (grades == _YES).sum(axis=0), (grades == _NO).sum(axis=0)
    undecided = [k for i, k in enumerate(names) if max(yes[i], no[i]) < m - t]
    if undecided:
        raise SchemeError(
            f"the servers did not agree on the verdicts on {undecided} (a server sent some "
            "of them other shares than the rest)"
        )
    return {k: bool(yes[i] >= m - t) for i, k in enumerate(names)}


def _votes(received: Received, count: int) -> NDArray[np.float64]:
    """The votes ``(senders, count)`` a round brought; a malformed one counts as undecided."""
    rows = []
    for p in sorted(received):
        try:
            v = np.asarray(received[p]["votes"], dtype=np.float64).reshape(count)
        except (KeyError, TypeError, ValueError):
            v = np.full(count, _UNDECIDED)
        rows.append(np.where(np.isin(v, (_NO, _YES, _UNDECIDED)), v, _UNDECIDED))
    return np.stack(rows) if rows else np.zeros((0, count))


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
#: What the combinations are opened at, relative to their public terms. Each share is a
#: double-double sum over a re-shared value's entries (:func:`protocol.exact.dot_dd`, off
#: by ~2^-85 k of its largest term): honest residuals reach 2^-68.6 of the terms with
#: 24 agents (k = 480^2) and 2^-73 with 6. Whatever a liar makes one server open
#: differently from the rest stays 2^8 below the verdict's own tolerance
#: (:data:`RESHARE_TOLERANCE`), so every server reaches the same verdict.
COMBINED_TOLERANCE = 2.0**-56


@dataclass(frozen=True)
class ReshareCheck:
    """This server's part of checking one re-sharing, carried by the next two rounds.

    Attributes
    ----------
    combiners:
        Who re-shared, in order; ``degree`` the degree of the shares they re-shared.
    syndromes:
        By name, this server's shares ``(r, k)`` of the ``r = len(combiners) - degree - 1``
        parity relations over the combiners' values, double-doubles: what they open must be
        the same on every server whoever's shares it was decoded from, so that every
        server reaches the same verdict.
    magnitudes:
        By name, the public magnitude of each combiner's share, ``(len(combiners),)``.
    coin:
        This server's shares of the check's coin parts (:func:`coin_parts`: the combiners'
        parts, dealt with the sub-shares, so no combiner knew the coin when it re-shared).
    tolerance:
        How far off the polynomial a value may be, relative to its magnitude.
    combined, sizes:
        Once the coin is open: this server's shares ``(r, c)`` of ``c`` random combinations
        of the relations' entries (double-doubles), and each combiner's public magnitude in
        them ``(m, c)``.
    """

    combiners: tuple[int, ...]
    degree: int
    syndromes: dict[str, DoubleDouble]
    magnitudes: dict[str, FloatArray]
    coin: DoubleDouble
    tolerance: float = RESHARE_TOLERANCE
    combined: DoubleDouble | None = None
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
            outgoing[p]["coinpart"], outgoing[p]["coinpart.lo"] = coin[0][p], coin[1][p]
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
            coin_share = coin_parts(
                [(received[p]["coinpart"], received[p]["coinpart.lo"]) for p in parties]
            )
        except KeyError as error:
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
        name, words = (
            (f"coin{k}", check.coin) if check.combined is None else (f"check{k}", check.combined)
        )
        arrays[name], arrays[name + ".lo"] = words[0].ravel(), words[1].ravel()
    return arrays


def _combinations(ctx: Context, received: Received, name: str, magnitude: FloatArray) -> FloatArray:
    """A check's combinations opened from everyone's double-double shares of them, liars
    suspected (see :attr:`Context.suspects`); checked to :data:`COMBINED_TOLERANCE` of a
    public ``magnitude`` of their terms (one per entry). So tight a check leaves a liar no
    room to make one server open other values than the rest."""
    parties = tuple(sorted(received))
    try:
        his = np.stack([np.asarray(received[p][name], dtype=np.float64) for p in parties])
        los = np.stack([np.asarray(received[p][name + ".lo"], dtype=np.float64) for p in parties])
        known = np.tile(magnitude.ravel(), (len(parties), 1))
        decoded = decode(
            his, los, ctx.scheme, parties, degree=ctx.t, bound=COMBINED_TOLERANCE, magnitude=known
        )
    except (KeyError, ValueError, ReconstructionError) as error:
        raise SchemeError(f"the re-sharing checks cannot be opened: {error!r}") from error
    ctx.suspects.update(decoded.wrong)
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
            _verify(ctx, check, _combinations(ctx, received, f"check{k}", terms))
            continue
        try:
            gen = open_coin(
                ctx, {p: (got[f"coin{k}"], got[f"coin{k}.lo"]) for p, got in received.items()}
            ).gen
        except KeyError as error:
            raise SchemeError(f"the re-sharing checks lack a coin: {error}") from error
        combined, sizes = [], []
        for name, values in check.syndromes.items():
            rho = gen.standard_normal((CHECK_COMBINATIONS, values[0].shape[1]))
            # error-free: a float64 sum over a large matrix's entries would round by more
            # than the check's tolerance (k = 480^2 entries: ~eps sqrt(k) of the sum)
            combined.append(dot_dd(values, rho.T))
            sizes.append(np.outer(check.magnitudes[name], np.linalg.norm(rho, axis=1)))
        left.append(
            replace(
                check,
                combined=each_part(lambda *c: np.concatenate(c, axis=1), *combined),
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
