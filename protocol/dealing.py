"""Random sharings the servers deal among themselves, each checked before it is used: zero
masks (:func:`deal_zero`) and random matrices (:func:`deal_random`, the factors of Beaver
triples and of the masked solve). No dealer is trusted: t + 1 canonical dealers each deal,
and a sum over them is one no coalition of t knows.
"""

from __future__ import annotations

from collections.abc import Generator, Mapping

import numpy as np
from numpy.typing import NDArray

from swarmshare.protocol.arithmetic import (
    Context,
    agree,
    broadcast,
    coin_part,
    coin_parts,
    coin_round,
)
from swarmshare.protocol.decoding import EXACT, decode
from swarmshare.protocol.errors import ReconstructionError, SchemeError
from swarmshare.protocol.exact import (
    DoubleDouble,
    affine_dd,
    combine_dd,
    dot_dd,
    each_part,
    reconstruct_dd,
    scale_dd,
    share_dd,
    sum_dd,
)
from swarmshare.protocol.rounds import Exchange, Received

FloatArray = NDArray[np.float64]


#: Random linear checks of each dealer's zero sharing per deal.
ZERO_CHECKS = 8
#: The blinding sharing of a check is this much larger than the combination it hides.
CHECK_BLIND = 1e3
#: A check's opened value counts as zero up to this fraction of its shares' magnitude
#: (honest rounding of the double-double combination is below 2^-90 of it).
ZERO_TOLERANCE = 2.0**-80


def deal_zero(
    ctx: Context, shape: tuple[int, ...], *, degree: int, scale: float
) -> Generator[Exchange, Received, DoubleDouble]:
    """A fresh sharing of zero of the given degree, summed over the canonical dealers whose
    sharing checks out (five rounds; four with fewer than 3t + 1 servers).

    Added to a degree-2t output share it re-randomises the output polynomial's higher
    coefficients without changing its value. A dealer that shared ``c`` instead of zero would
    add ``c`` to every control, consistently, so no agent could see it: each deal is checked.

    1. Each dealer deals its zero sharing Z_d (a double-double, so it adds no rounding to the
       outputs), a blinding sharing of :data:`ZERO_CHECKS` zeros K_d, and a degree-t sharing
       of a random coin part.
    2. Every server opens the coin (robustly: wrong openings are corrected and suspected). The
       coin, unknown to any dealer when it dealt, seeds a public random matrix rho.
    3. Every server opens ``rho Z_d + K_d`` for each dealer, in double-double; each must
       decode to zero. K_d hides the combination it opens. A dealer whose check is not zero,
       or cannot be read at all from answers enough to correct t liars among the openers
       (``degree + 1 + 2t``: its sharing is not one of the degree, which would stop every
       deal it is a dealer of), is named (``ctx.flagged``); it and any dealer whose check
       cannot be read are left out of the sum. At least one of the t + 1 dealers is
       honest, so the rest is still a sharing of zero no coalition of t knows. With only
       ``degree + 1`` servers up the checks still show that each deal is of zero, but a
       wrong one cannot be pinned on anybody: the program fails.
    4-5. Each verdict is this server's own (a dealer can send some servers wrong shares), so
       the servers agree on them (:func:`protocol.arithmetic.agree`) before anything is
       summed or anybody named.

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
                "coin": coin[0][p],
                "coin.lo": coin[1][p],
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
        missing = {"z", "z.lo", "k", "k.lo", "coin", "coin.lo"} - set(dealt[d])
        if missing:
            raise SchemeError(f"server {d}'s zero-mask deal lacks {sorted(missing)}")
    gen = yield from coin_round(
        ctx, coin_parts([(dealt[d]["coin"], dealt[d]["coin.lo"]) for d in order])
    )
    rho = gen.standard_normal((ZERO_CHECKS, size))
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
    verdicts: dict[str, bool] = {}
    for d in order:
        # an opener's malformed answer is left out (and it suspected), never the dealer's
        parties = _well_formed(ctx, answers, (f"{d}", f"{d}.lo"), ZERO_CHECKS)
        redundant = len(parties) > degree + 1
        # Enough answers that t lying openers are always corrected: a check that cannot be
        # read then shows the dealer's sharing is not one of this degree.
        blameable = len(parties) >= degree + 1 + 2 * ctx.t
        if len(parties) <= degree:
            raise SchemeError(
                f"only {len(parties)} servers answered the zero-mask check of dealer {d} "
                f"(degree {degree})"
            )
        his = np.stack([np.asarray(answers[p][f"{d}"]) for p in parties])
        los = np.stack([np.asarray(answers[p][f"{d}.lo"]) for p in parties])
        try:
            if redundant:
                decoded = decode(his, los, ctx.scheme, parties, degree=degree, bound=EXACT)
                ctx.suspects.update(decoded.wrong)
                value = decoded.value
                # sized by the shares decoded from: one a liar sent this server alone must
                # not widen the verdict here and not elsewhere
                his = his[[parties.index(p) for p in decoded.used]]
            else:
                value = reconstruct_dd(his, los, ctx.scheme, parties, degree=degree)
        except (ValueError, ReconstructionError) as error:
            if not blameable:
                raise SchemeError(
                    f"the zero-mask checks of dealer {d} cannot be read: {error}"
                ) from error
            verdicts[f"zero.{d}"], verdicts[f"named.{d}"] = False, True
            continue
        zero = bool(np.all(np.abs(value) <= ZERO_TOLERANCE * np.abs(his).max()))
        if not zero and not redundant:
            raise SchemeError(
                f"the zero-mask check of dealer {d} is not zero, and with {len(parties)} "
                f"servers (degree {degree}) there is no redundancy to tell who lied"
            )
        verdicts[f"zero.{d}"], verdicts[f"named.{d}"] = zero, not zero
    agreed = yield from agree(ctx, verdicts)
    ctx.flagged.update(d for d in order if agreed[f"named.{d}"])
    honest = [d for d in order if agreed[f"zero.{d}"]]
    if not honest:
        raise SchemeError(f"no dealer's zero mask passed its check (dealers {order})")
    ones = (np.ones(len(honest)), np.zeros(len(honest)))
    return combine_dd(
        ones,
        np.stack([np.asarray(dealt[d]["z"]) for d in honest]),
        np.stack([np.asarray(dealt[d]["z.lo"]) for d in honest]),
    )


def _well_formed(
    ctx: Context, answers: Received, keys: tuple[str, ...], length: int
) -> tuple[int, ...]:
    """The parties whose answer holds each of ``keys`` as ``length`` finite numbers; the
    others are suspected (what they sent this server is not an answer)."""
    good = []
    for p in sorted(answers):
        try:
            arrays = [np.asarray(answers[p][k], dtype=np.float64) for k in keys]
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
    gen = yield from coin_round(ctx, coin_parts([mine[d]["coin"] for d in order]))
    rho = gen.standard_normal((ZERO_CHECKS, size))
    checks: dict[str, FloatArray] = {}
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
    parties = tuple(sorted(answers))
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
    liars = {
        p for p in parties if sum(1 for w in wrong.values() if w is not None and p in w) > ctx.t
    }
    ctx.suspects.update(liars)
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
