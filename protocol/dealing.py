"""Random sharings the servers deal among themselves, each checked before it is used: zero
masks (:func:`deal_zero`) and random matrices (:func:`deal_random`, the factors of Beaver
triples and of the masked solve). No dealer is trusted: t + 1 canonical dealers each deal,
and a sum over them is one no coalition of t knows.
"""

from __future__ import annotations

from collections.abc import Generator, Mapping
from dataclasses import dataclass, replace
from typing import Any

import numpy as np
from numpy.typing import NDArray

from swarmshare.protocol.arithmetic import (
    Context,
    agree,
    broadcast,
    coin_part,
    coin_parts,
    coin_round,
    suspect_wrong_in_many,
)
from swarmshare.protocol.decoding import EXACT, decode
from swarmshare.protocol.errors import ReconstructionError, SchemeError
from swarmshare.protocol.exact import (
    DoubleDouble,
    dot_dd,
    each_part,
    scale_dd,
    share_dd,
    sum_dd,
)
from swarmshare.protocol.rounds import Exchange, Received

FloatArray = NDArray[np.float64]


#: Random linear checks of each dealer's sharings per deal.
ZERO_CHECKS = 8
#: The blinding sharing of a check is this much larger than the combination it hides.
CHECK_BLIND = 1e3


class DealtWrong(SchemeError):
    """The others kept a deal whose share for this server was missing or wrong: this server
    has no share of what was dealt (it can recover it from the others)."""


def zero_parts(degree: int, t: int) -> tuple[int, int]:
    """How :func:`deal_zero` deals a sharing of zero of ``degree``: as ``sum_{k=1..j} x^k
    R_k(x)`` of j random sharings R_k of degree e, returned as ``(j, e)``.

    Above t, ``j = degree - t`` sharings of degree t: a coalition of t holds t points of
    each R_k and so misses one dimension of each, and the ``x^k L(x)`` (L its degree-t
    polynomial that is 1 at 0 and vanishes on its points) span every polynomial of the
    degree that vanishes at 0 and on its points: it misses as much of the sum as of a
    sharing of zero dealt whole. Up to t, ``x R(x)`` with R of degree ``degree - 1``: the
    same distribution as a sharing of zero dealt whole, coefficient by coefficient.
    """
    parts = max(degree - t, 1)
    return parts, degree - parts


def zero_spread(degree: int, t: int) -> float:
    """The largest coefficient std of one dealer's sharing of zero (:func:`deal_zero`) per
    unit of its ``scale``: x^m's coefficient sums one coefficient of each R_k it spans."""
    parts, inner = zero_parts(degree, t)
    return float(np.sqrt(min(parts, inner + 1)))


@dataclass(frozen=True)
class ZeroDeal:
    """This server's side of a zero deal: its shares of each kept dealer's parts R_k (flat,
    the j parts one after another), and the kept dealers it holds no right share of (their
    parts can be recovered from the others: each is a degree-e sharing)."""

    point: float
    shape: tuple[int, ...]
    count: int  # j, the parts per dealer
    parts: Mapping[int, DoubleDouble]
    lacking: tuple[int, ...]

    def with_parts(self, recovered: Mapping[int, DoubleDouble]) -> ZeroDeal:
        """This deal with the lacking dealers' parts ``recovered``."""
        parts = {**self.parts, **recovered}
        return replace(self, parts=parts, lacking=tuple(d for d in self.lacking if d not in parts))

    def share(self) -> DoubleDouble:
        """``sum_k x^k R_k(x)`` at this server's point, of every kept dealer's parts summed
        (by Horner in double-double, each step TwoProduct-exact: on one polynomial to
        ~eps^2)."""
        if self.lacking:
            raise DealtWrong(
                f"dealers {list(self.lacking)} gave this server no share or a wrong one"
            )
        hi, lo = (part.reshape(self.count, -1) for part in sum_dd(*self.parts.values()))
        top = self.count - 1
        acc: DoubleDouble = (hi[top], lo[top])
        for k in range(top - 1, -1, -1):
            acc = sum_dd((hi[k], lo[k]), scale_dd(self.point, acc))
        return each_part(lambda part: part.reshape(self.shape), scale_dd(self.point, acc))


def deal_zero(
    ctx: Context, shape: tuple[int, ...], *, degree: int, scale: float
) -> Generator[Exchange, Received, DoubleDouble]:
    """This server's share of a fresh sharing of zero (:func:`deal_zero_parts`).

    Raises
    ------
    DealtWrong
        If a kept dealer gave this server no whole deal, or a share its check shows wrong:
        the others hold a sharing this server has no share of.
    SchemeError
        As :func:`deal_zero_parts`.
    """
    dealt = yield from deal_zero_parts(ctx, shape, degree=degree, scale=scale)
    return dealt.share()


def deal_zero_parts(
    ctx: Context, shape: tuple[int, ...], *, degree: int, scale: float
) -> Generator[Exchange, Received, ZeroDeal]:
    """A fresh sharing of zero of the given degree, summed over the canonical dealers whose
    sharing checks out (five rounds; four with fewer than 3t + 1 servers).

    Added to a degree-2t output share it re-randomises the output polynomial's higher
    coefficients without changing its value; added to a gain share, it refreshes it. Each
    dealer deals j random sharings R_k of degree e (:func:`zero_parts`), and this server's
    share is ``sum_k x^k R_k(x)`` at its own point x: zero at 0 whatever the R_k share, so a
    dealer cannot move the secret (a constant added to every control, invisible to the
    agents); it can only deal R_k that are not of degree e, which is what the checks find.
    Dealt at degree e (t for the zero masks of degree 2t), each check is read from 13
    answers past any t lying openers, where a sharing of degree 2t dealt whole could be
    read past only 2: a dealer whose check cannot be read is named.

    1. Each dealer deals its R_k (coefficients of std ``scale``, double-doubles, so they
       add no rounding to the outputs), a blinding sharing K_d of :data:`ZERO_CHECKS`
       values, and a degree-t sharing of a random coin part.
    2. Every server opens the coin (robustly). The coin, unknown to any dealer when it
       dealt, seeds a public random matrix rho.
    3. Every server opens ``rho R_d + K_d`` for each dealer d, in double-double, decoded at
       degree e; it says which coin parts it summed, and only answers made with the same
       coin are read together (liars can make some servers read a part others cannot). A
       server that got no whole deal from d sends no answer but says so: it can neither be
       blamed for d's check nor use d's deal. A check that cannot be read from enough
       answers to correct t lying openers (``e + 1 + 2t`` with the same coin, those that
       say they were shorted included) shows the dealer's sharing is not of degree e: the
       dealer is named (``ctx.flagged``) and left out. With fewer, an unreadable check
       could be the openers' doing, and the deal fails. A server wrong in the checks of
       more than t dealers (one of them honest) is suspected; one wrong in fewer may have
       been dealt wrong shares, and if it is this server, it knows its share is wrong.
    4-5. Each verdict is this server's own (a dealer can send some servers wrong shares), so
       the servers agree on them (:func:`protocol.arithmetic.agree`) before anything is
       summed or anybody named.

    Each dealer names the dealer set it picked; a dealer whose pick differs from this
    server's counts as one that gave it no whole deal, and when most of the others' picks
    differ, this server's live view is the odd one (around a server's restart) and it fails.

    The kept dealers whose deal to this server was not whole, or whose check shows this
    server's own answer wrong, are :attr:`ZeroDeal.lacking`.

    Raises
    ------
    SchemeError
        If a check could not be read from answers enough to blame its dealer, or the coin
        or the verdicts could not be opened or agreed.
    """
    parts, inner = zero_parts(degree, ctx.t)
    dealers = ctx.dealers()
    order = sorted(dealers)
    picked = np.array(order, dtype=np.float64)
    size = int(np.prod(shape))
    width = parts * size
    n = ctx.scheme.n
    outgoing: dict[int, dict[str, FloatArray]] = {p: {} for p in range(n)}
    if ctx.party in dealers:
        r_hi, r_lo = share_dd(
            scale * ctx.rng.normal((width,)), ctx.scheme, ctx.rng, sigma=scale, degree=inner
        )
        blind = scale * np.sqrt(width) * CHECK_BLIND
        k_hi, k_lo = share_dd(
            blind * ctx.rng.normal((ZERO_CHECKS,)), ctx.scheme, ctx.rng, sigma=blind, degree=inner
        )
        part = coin_part(ctx)
        outgoing = {
            p: {
                "r": r_hi[p],
                "r.lo": r_lo[p],
                "k": k_hi[p],
                "k.lo": k_lo[p],
                "coin": part[0][p],
                "coin.lo": part[1][p],
                "dealers": picked,
            }
            for p in range(n)
        }
    dealt = yield Exchange(outgoing, quorum=len(dealers), senders=dealers)
    lengths = {"r": width, "k": ZERO_CHECKS, "coin": 1}
    others = [d for d in order if d != ctx.party]
    picks = {d: _picked(dealt[d]) for d in others}
    differ = {d: pick for d, pick in picks.items() if pick != order}
    # Most of the others picked another set: this server's view differs (it just restarted,
    # or missed a verdict), and it fails at once rather than wait out the rounds of a deal
    # nobody else is in. (One liar saying so cannot stop anyone's deal: it counts as having
    # left this server out.)
    if 2 * len(differ) > len(others):
        d, theirs = next(iter(differ.items()))
        raise SchemeError(
            f"server {d} dealt zero masks for dealers {theirs}, this server picked {order}"
        )
    whole = {d: _whole(dealt[d], lengths, order) for d in order}
    shorted = {d for d in order if whole[d] is None}
    zeros = {name: (np.zeros(length), np.zeros(length)) for name, length in lengths.items()}
    mine = {d: whole[d] or zeros for d in order}
    # a part this server lacks is a wrong share of the coin: corrected, or the part unread
    coin = yield from coin_round(ctx, coin_parts([mine[d]["coin"] for d in order]))
    rho = coin.gen.standard_normal((ZERO_CHECKS, width))
    summed = coin.made_of(order)
    checks: dict[str, FloatArray] = {"coin.parts": summed, "shorted": np.zeros(len(order))}
    checks["shorted"][[i for i, d in enumerate(order) if d in shorted]] = 1.0
    answered = [d for d in order if d not in shorted]
    if answered:
        # one error-free BLAS product for every dealer (a column each): summing each long
        # row exactly instead cost 70 ms a server per block, on every server at once
        r_hi, r_lo = (np.stack([mine[d]["r"][part] for d in answered], 1) for part in (0, 1))
        combined = dot_dd(rho, (r_hi, r_lo))
        for column, d in enumerate(answered):
            mixed = each_part(lambda part, c=column: part[:, c], combined)
            checks[f"{d}"], checks[f"{d}.lo"] = sum_dd(mixed, mine[d]["k"])
    heard = ctx.available()
    # With only e + 1 servers up, the checks are read without redundancy: nothing is checked.
    quorum = min(inner + 2, max(len(heard), inner + 1))
    answers = yield Exchange(broadcast(ctx, checks), quorum=quorum, senders=heard)
    same = _same_coin(ctx, answers, summed, order)
    wrong: dict[int, set[int]] = {}  # the answers each readable check was read past
    named: dict[int, bool] = {}
    for i, d in enumerate(order):
        said_shorted = {p for p in same if float(np.asarray(answers[p]["shorted"])[i]) == 1.0}
        # an opener's malformed answer is left out (and it suspected), never the dealer's
        opened = _well_formed(ctx, {p: answers[p] for p in same - said_shorted}, d, ZERO_CHECKS)
        # Enough answers that t lying openers are always corrected: a check that cannot be
        # read then shows the dealer's sharing is not of degree e.
        blameable = len(opened) + len(said_shorted) >= inner + 1 + 2 * ctx.t
        # more than t servers saying they were shorted: one of them is honest
        named[d] = len(said_shorted) > ctx.t
        if named[d]:
            continue
        if len(opened) <= inner:
            raise SchemeError(
                f"only {len(opened)} servers answered the zero-deal check of dealer {d} "
                f"(degree {inner})"
            )
        if len(opened) == inner + 1:  # nothing to check with
            continue
        his, los = (
            np.stack([np.asarray(answers[p][key]) for p in opened]) for key in (f"{d}", f"{d}.lo")
        )
        try:
            decoded = decode(his, los, ctx.scheme, opened, degree=inner, bound=EXACT)
        except ReconstructionError as error:
            if not blameable:
                raise SchemeError(
                    f"the zero-deal checks of dealer {d} cannot be read: {error}"
                ) from error
            named[d] = True
            continue
        wrong[d] = set(opened) - set(decoded.used)
    suspect_wrong_in_many(ctx, wrong.values())
    agreed = yield from agree(ctx, {f"named.{d}": named[d] for d in order})
    ctx.flagged.update(d for d in order if agreed[f"named.{d}"])
    kept = [d for d in order if not agreed[f"named.{d}"]]
    if not kept:
        raise SchemeError(f"every zero dealer was named (dealers {order})")
    # this server's own answer read past (when it heard itself: not once it is flagged)
    lacking = tuple(d for d in kept if d in shorted or ctx.party in wrong.get(d, ()))
    return ZeroDeal(
        point=ctx.scheme.points[ctx.party],
        shape=shape,
        count=parts,
        parts={d: mine[d]["r"] for d in kept if d not in lacking},
        lacking=lacking,
    )


def _whole(
    deal: Mapping[str, Any], lengths: Mapping[str, int], order: list[int]
) -> dict[str, DoubleDouble] | None:
    """A dealer's deal to this server as double-doubles of the expected lengths, or None if
    it is not whole (a part missing, malformed or not finite, or another dealer set)."""
    if _picked(deal) != order:
        return None
    try:
        arrays = {
            name: (
                np.asarray(deal[name], dtype=np.float64).reshape(length),
                np.asarray(deal[name + ".lo"], dtype=np.float64).reshape(length),
            )
            for name, length in lengths.items()
        }
    except (KeyError, TypeError, ValueError):
        return None
    finite = all(np.all(np.isfinite(part)) for pair in arrays.values() for part in pair)
    return arrays if finite else None


def _picked(deal: Mapping[str, Any]) -> list[int] | None:
    """The dealer set a dealer says it picked (None if it says nothing readable)."""
    try:
        return [int(v) for v in np.ravel(np.asarray(deal["dealers"], dtype=np.float64))]
    except (KeyError, TypeError, ValueError):
        return None


def _same_coin(ctx: Context, answers: Received, summed: FloatArray, order: list[int]) -> set[int]:
    """The servers whose check answers were made with this server's coin (the same dealers'
    parts ``summed``); an answer that names no set of the dealers is no answer (its sender
    suspected), one made with another coin is simply not read here."""
    same = set()
    for p in sorted(answers):
        try:
            theirs = [int(v) for v in np.asarray(answers[p]["coin.parts"], dtype=np.float64)]
            flags = np.asarray(answers[p].get("shorted", np.zeros(len(order))), dtype=np.float64)
        except (KeyError, TypeError, ValueError):
            theirs, flags = [], np.zeros(0)
        if flags.shape != (len(order),) or not theirs or theirs != sorted(set(theirs) & set(order)):
            ctx.suspects.add(p)
        elif theirs == [int(v) for v in summed]:
            same.add(p)
    return same


def _well_formed(ctx: Context, answers: Received, dealer: int, length: int) -> tuple[int, ...]:
    """The parties whose answer holds ``dealer``'s check as ``length`` finite numbers in two
    words; the others are suspected (what they sent this server is not an answer)."""
    good = []
    for p in sorted(answers):
        try:
            arrays = [
                np.asarray(answers[p][k], dtype=np.float64) for k in (f"{dealer}", f"{dealer}.lo")
            ]
        except (KeyError, TypeError, ValueError):
            arrays = []
        if arrays and all(a.shape == (length,) and np.all(np.isfinite(a)) for a in arrays):
            good.append(p)
        else:
            ctx.suspects.add(p)
    return tuple(good)


def deal_random(
    ctx: Context, shapes: Mapping[str, tuple[int, ...]], dealers: frozenset[int]
) -> Generator[Exchange, Received, dict[str, DoubleDouble]]:
    """Shares of secret random matrices with unit-variance N(0, 1) entries, by name, summed
    over the dealers whose sharings check out (five rounds; four with fewer than 3t + 1
    servers), as double-doubles: they lie on one polynomial to ~eps^2, so what is computed
    from them can be opened at that precision.

    1. Each of ``dealers`` shares its own N(0, 1 / d) matrices (d dealers, sharing noise
       ``share_ratio / sqrt(d)``) as double-doubles, a blinding sharing of
       :data:`ZERO_CHECKS` random values :data:`CHECK_BLIND` times larger, and a part of a
       coin.
    2. The coin is opened; unknown to any dealer when it dealt, it seeds a public matrix rho.
    3. Every server opens ``rho S_d + K_d`` for each dealer d (in double-double), decoded
       with redundancy at the precision the sharings have. A
       dealer's sharing that is not one degree-t polynomial shows as wrong openings; so does
       a server that lies about its opening. Which of the two cannot be told for one dealer,
       but a liar lies about honest dealers too: a server wrong in the checks of t + 1 or
       more dealers (one of them honest) is suspected (:attr:`Context.suspects`: what this
       server saw, which another need not have), and a dealer whose check still shows
       anything wrong, or cannot be decoded, is left out (not named). At least t + 1 of
       2t + 1 dealers are honest, so what is summed is still random to any coalition of t.
    4-5. Which dealers are kept is each server's own verdict (a server can send one server a
       wrong check share and the others right ones), so the servers agree on it
       (:func:`protocol.arithmetic.agree`) before anything is summed.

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
            name: share_dd(
                unit * ctx.rng.normal((int(np.prod(shape)),)),
                ctx.scheme,
                ctx.rng,
                sigma=ctx.noise.share_ratio * unit,
            )
            for name, shape in shapes.items()
        }
        parts["k"] = share_dd(
            blind * ctx.rng.normal((ZERO_CHECKS,)), ctx.scheme, ctx.rng, sigma=blind
        )
        parts["coin"] = coin_part(ctx)
        for p in range(n):
            for name, (hi, lo) in parts.items():
                outgoing[p][name], outgoing[p][name + ".lo"] = hi[p], lo[p]
    dealt = yield Exchange(outgoing, quorum=len(order), senders=dealers)
    sizes = {**{name: int(np.prod(shape)) for name, shape in shapes.items()}, "k": ZERO_CHECKS}
    try:
        mine: dict[int, dict[str, DoubleDouble]] = {
            d: {
                name: (
                    np.asarray(dealt[d][name], dtype=np.float64).reshape(length),
                    np.asarray(dealt[d][name + ".lo"], dtype=np.float64).reshape(length),
                )
                for name, length in {**sizes, "coin": 1}.items()
            }
            for d in order
        }
    except (KeyError, ValueError) as error:
        raise SchemeError(f"a random deal is incomplete: {error!r}") from error
    coin = yield from coin_round(ctx, coin_parts([mine[d]["coin"] for d in order]))
    rho = coin.gen.standard_normal((ZERO_CHECKS, size))
    summed = coin.made_of(order)
    checks: dict[str, FloatArray] = {"coin.parts": summed}
    # rho's rows are long (every entry dealt), so the combinations are error-free BLAS
    # products (:func:`dot_dd`, summed by blocks past ``LONG_INNER`` entries), every
    # dealer's a column: the blinding K_d is 1e3 times their error's bound
    dealt_hi, dealt_lo = (
        np.stack([np.concatenate([mine[d][name][part] for name in shapes]) for d in order], 1)
        for part in (0, 1)
    )
    combined = dot_dd(rho, (dealt_hi, dealt_lo))
    for column, d in enumerate(order):
        mixed = each_part(lambda part, c=column: part[:, c], combined)
        checks[str(d)], checks[f"{d}.lo"] = sum_dd(mixed, mine[d]["k"])
    heard = ctx.available()
    answers = yield Exchange(
        broadcast(ctx, checks), quorum=min(ctx.t + 2, len(heard)), senders=heard
    )
    # answers made with another coin check nothing here (see deal_zero)
    parties = tuple(sorted(_same_coin(ctx, answers, summed, order)))
    wrong: dict[int, set[int] | None] = {}
    for d in order:
        if len(parties) <= ctx.t + 1:  # nothing to check with (a single server's dry run)
            wrong[d] = set()
            continue
        try:
            his, los = (
                np.stack([np.asarray(answers[p][key], dtype=np.float64) for p in parties])
                for key in (str(d), f"{d}.lo")
            )
            wrong[d] = set(decode(his, los, ctx.scheme, parties, degree=ctx.t).wrong)
        except (KeyError, ValueError, ReconstructionError):
            wrong[d] = None
    liars = suspect_wrong_in_many(ctx, (w for w in wrong.values() if w is not None))
    whole = {str(d): (w := wrong[d]) is not None and not w - liars for d in order}
    agreed = yield from agree(ctx, whole)
    kept = [d for d in order if agreed[str(d)]]
    if not kept:
        raise SchemeError(f"no dealer's random sharing checked out (dealers {order})")
    rescale = float(np.sqrt(len(order) / len(kept)))  # public: unit variance with fewer dealers
    return {
        name: each_part(
            lambda part, shape=shape: part.reshape(shape),
            scale_dd(rescale, sum_dd(*(mine[d][name] for d in kept))),
        )
        for name, shape in shapes.items()
    }
