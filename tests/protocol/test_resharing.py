"""Checked re-sharing and Beaver openings: a combiner that re-shares a wrong value, or a
server that opens a wrong share, is located and named, and the largest shift the checks let
through stays within the accuracy budget.

A combiner of a degree reduction (or of the final exact re-sharing of the gain) that
re-shares ``h + delta`` instead of its share ``h`` would move the product for everyone,
consistently: no agent could see it. The attacker here does exactly that, in every
re-sharing of a whole gain computation: once far past the tolerance (it must be named, and
the computation done again without it is exact), and once as the strongest lie found that
passes: a quarter of the largest shift each entry's relations would accept, from the
combiner whose shift moves the product most, the same sign in every re-sharing (half of it
is caught: the check opens random combinations of the entries, where a coherent lie adds
up). The check is as tight as the honest shares' rounding allows (one rounding of their own
size: every product is formed error-free), and that lie moves the controls by ~1.4e-7 m/s^2
(reshare) and ~2.1e-7 (beaver), inside the 1e-6 budget; with the check at 2^-44 it moved them
by 2e-6 and 1e-5.
"""

from __future__ import annotations

from collections.abc import Callable, Generator, Iterator, Mapping
from contextlib import contextmanager
from dataclasses import replace
from typing import Any, cast

import numpy as np
import pytest

import swarmshare.protocol.control as control
import swarmshare.protocol.multiplication as multiplication
import swarmshare.protocol.simulation as simulation
from swarmshare.protocol.arithmetic import RESHARE_TOLERANCE, Context, combiners_of, share_magnitude
from swarmshare.protocol.control import Formation, plan_matrix, stack_inputs
from swarmshare.protocol.decoding import EXACT, relations
from swarmshare.protocol.errors import LocalError
from swarmshare.protocol.exact import DoubleDouble, exact_zero_weights, two_sum
from swarmshare.protocol.rounds import Program
from swarmshare.protocol.settings import Mult, Settings
from swarmshare.protocol.simulation import EncryptedLQR

PAPER = Formation(agents=6, dt_s=0.1, horizon=10, position_weight=10.0, effort_weight=0.1)
BUDGET = 1e-6


def largest_hidden_shift(
    ctx: Context,
    combiners: tuple[int, ...],
    degree: int,
    liar: int,
    tolerance: float = RESHARE_TOLERANCE,
) -> float:
    """The largest ``delta`` (in units of the value's scale) that ``liar`` can add to its
    value while every relation over the combiners stays within the tolerance."""
    magnitude = share_magnitude(ctx, combiners, degree, 1.0)
    rel = relations(ctx.scheme.points, combiners, degree)
    column = np.abs(rel.hi[:, combiners.index(liar)])
    room = tolerance * (np.abs(rel.hi) @ magnitude)
    return float(np.min(room[column > 0] / column[column > 0]))


def strongest_liar(ctx: Context, combiners: tuple[int, ...], degree: int) -> int:
    """The combiner whose largest hidden shift moves the recombined value most."""
    weights = exact_zero_weights(ctx.scheme.points, combiners, degree)[0]
    moves = [
        abs(weights[k]) * largest_hidden_shift(ctx, combiners, degree, c)
        for k, c in enumerate(combiners)
    ]
    return combiners[int(np.argmax(moves))]


@contextmanager
def lying_combiner(liar: int, factor: float, only: str | None = None) -> Iterator[list[int]]:
    """Make ``liar`` re-share ``h + factor * (largest hidden shift) * scale`` in every
    re-sharing (the same sign everywhere: the most coherent lie), or only in those of the
    value named ``only``. Yields the count."""
    honest = cast(  # an outer liar's, when nested
        Callable[..., Generator[Any, Any, dict[str, DoubleDouble]]],
        vars(multiplication)["reshare_exact"],
    )
    lies: list[int] = []

    def reshare(
        ctx: Context,
        shares: Mapping[str, DoubleDouble],
        scales: Mapping[str, float],
        *,
        degree: int,
        magnitudes: Mapping[str, float] | None = None,
        tolerance: float = RESHARE_TOLERANCE,
    ) -> Generator[Any, Any, dict[str, DoubleDouble]]:
        if ctx.party == liar and (only is None or only in shares):
            combiners = tuple(sorted(combiners_of(ctx, degree)))
            if liar in combiners and len(combiners) >= degree + 2:
                room = largest_hidden_shift(ctx, combiners, degree, liar, tolerance)
                shift = factor * room
                sizes = scales if magnitudes is None else magnitudes
                shares = {name: (hi + shift * sizes[name], lo) for name, (hi, lo) in shares.items()}
                lies.append(1)
        return (
            yield from honest(
                ctx, shares, scales, degree=degree, magnitudes=magnitudes, tolerance=tolerance
            )
        )

    with pytest.MonkeyPatch.context() as patch:
        for caller in (multiplication, control):  # every module that re-shares
            patch.setattr(caller, "reshare_exact", reshare)
        yield lies


def controls_error(lqr: EncryptedLQR, seed: int) -> float:
    """Largest deviation of the decoded plans from the plaintext ones over a few states."""
    gen = np.random.default_rng(seed)
    plain = plan_matrix(lqr.model, PAPER.horizon, PAPER.plan_steps)
    centre = np.tile([3.0, 1.0, 0.5, -0.2], PAPER.agents)
    worst = 0.0
    for _ in range(3):
        refs = centre[None, :] + gen.normal(0.0, 1.0, (PAPER.horizon + PAPER.plan_steps, 24))
        x = refs[0] + gen.normal(0.0, 1.0, 24)
        got = lqr.step(x, refs)
        shift = control.origin(refs[0])
        want = plain @ stack_inputs(x - shift, refs - shift[None, :])
        worst = max(worst, float(np.max(np.abs(got - want))))
    return worst


# (beaver: a minute in memory, with the slow tests)
@pytest.mark.parametrize("mult", ["reshare", pytest.param("beaver", marks=pytest.mark.slow)])
def test_a_combiner_shifting_its_value_past_the_tolerance_is_named_then_left_out(
    mult: Mult,
) -> None:
    lqr = EncryptedLQR(PAPER, Settings(privacy="model", mult=mult), seed=3)
    lqr.pregenerate_triples()
    with lying_combiner(5, 100.0) as lies, pytest.raises(LocalError, match=r"\[5\] re-shared"):
        lqr.compute_gains()
    assert lies
    honest = [c for c in lqr.contexts if c.party != 5]
    assert all(c.flagged == {5} and 5 not in c.available() for c in honest)
    # every honest server now computes without it (what it still sends counts for nothing)
    lqr.bus.down = frozenset({5})
    lqr.steps += 1  # a fresh program
    lqr.pregenerate_triples()
    lqr.compute_gains()
    assert controls_error(lqr, 1) < BUDGET


@pytest.mark.parametrize("mult", ["reshare", "beaver"])
def test_the_largest_shift_the_check_lets_through_moves_no_control_by_the_budget(
    mult: Mult,
) -> None:
    lqr = EncryptedLQR(PAPER, Settings(privacy="model", mult=mult), seed=4)
    lqr.pregenerate_triples()
    ctx = lqr.contexts[0]
    liar = strongest_liar(ctx, tuple(sorted(combiners_of(ctx, 2 * ctx.t))), 2 * ctx.t)
    with lying_combiner(liar, 0.25) as lies:
        lqr.compute_gains()
    assert len(lies) >= (12 if mult == "reshare" else 3)  # every re-sharing lied
    assert all(not c.flagged for c in lqr.contexts)
    assert controls_error(lqr, 2) < BUDGET


def test_the_strongest_lie_in_the_inverse_alone_moves_no_control_by_the_budget() -> None:
    """X0 = S2 O^-1 S1 is re-shared with a check sized by its factors, which cancel: the
    most room any one re-sharing leaves. The largest lie there that passes (the whole room
    the liar reckons; twice it is caught) moves the controls by ~2.4e-7 m/s^2, through the
    Newton step (when that step opened X0 with Beaver's, 0.75 of the room was caught
    there, and 0.7 moved them by 4e-7)."""
    lqr = EncryptedLQR(PAPER, Settings(privacy="model", mult="beaver"), seed=4)
    lqr.pregenerate_triples()
    ctx = lqr.contexts[0]
    liar = strongest_liar(ctx, tuple(sorted(combiners_of(ctx, 2 * ctx.t))), 2 * ctx.t)
    with lying_combiner(liar, 1.0, only="x0") as lies:
        lqr.compute_gains()
    assert len(lies) == 1 and all(not c.flagged for c in lqr.contexts)
    assert controls_error(lqr, 2) < BUDGET


def test_two_lying_combiners_are_both_named() -> None:
    """t relations per re-sharing (d + 1 + t combiners) locate up to t / 2 liars at once."""
    lqr = EncryptedLQR(PAPER, Settings(privacy="model", mult="reshare"), seed=6)
    with (
        lying_combiner(2, 100.0),
        lying_combiner(7, 100.0),
        pytest.raises(LocalError, match=r"\[2, 7\] re-shared"),
    ):
        lqr.compute_gains()
    honest = [c for c in lqr.contexts if c.party not in (2, 7)]
    assert all(c.flagged == {2, 7} for c in honest)
    lqr.bus.down = frozenset({2, 7})
    lqr.steps += 1
    lqr.compute_gains()
    assert controls_error(lqr, 3) < BUDGET


@contextmanager
def lying_opener(liar: int, factor: float, to: int | None = None) -> Iterator[list[int]]:
    """Make ``liar`` add ``factor`` times the largest shift the decoder accepts to its shares
    of every Beaver opening (the same sign everywhere): in what it sends everyone, or only
    server ``to`` (an equivocator: the others get its true shares). The decoder holds each
    relation to :data:`EXACT` of ``sum_j |c_j| |y_j|`` over the shares it got; the liar
    knows only its own share, so it takes the others' from its own by the public profile of
    share sizes over the points (:func:`share_magnitude`). Yields the count."""
    honest = cast(  # an outer liar's, when nested
        Callable[..., Generator[Any, Any, dict[str, DoubleDouble]]],
        vars(multiplication)["open_values"],
    )
    lies: list[int] = []

    def open_values(
        ctx: Context, shares: Mapping[str, Any], **options: Any
    ) -> Generator[Any, Any, dict[str, DoubleDouble]]:
        beaver = all(name.endswith((".d", ".e")) for name in shares)
        if ctx.party != liar or not beaver:
            return (yield from honest(ctx, shares, **options))
        parties = tuple(range(ctx.scheme.n))
        rel = relations(ctx.scheme.points, parties, ctx.t)
        column = np.abs(rel.hi[:, liar])
        profile = share_magnitude(ctx, parties, ctx.t, 1.0)
        reach = float(
            np.min(((np.abs(rel.hi) @ profile) / profile[liar])[column > 0] / column[column > 0])
        )

        def shifted(arrays: Mapping[str, Any]) -> dict[str, Any]:
            out = dict(arrays)
            for name in shares:
                hi, lo = two_sum(arrays[name], factor * EXACT * reach * np.abs(arrays[name]))
                out[name], out[name + ".lo"] = hi, lo + arrays[name + ".lo"]
            return out

        lies.append(1)
        program = honest(ctx, shares, **options)
        try:
            exchange = next(program)
            while True:  # the opening's round (after any pending checks' rounds)
                if all(name in exchange.outgoing.get(ctx.party, {}) for name in shares):
                    bent = {
                        p: shifted(arrays) if to in (None, p) else arrays
                        for p, arrays in exchange.outgoing.items()
                    }
                    exchange = replace(exchange, outgoing=bent)
                exchange = program.send((yield exchange))
        except StopIteration as done:
            return done.value  # type: ignore[no-any-return]

    with pytest.MonkeyPatch.context() as patch:
        patch.setattr(multiplication, "open_values", open_values)  # Beaver's openings
        yield lies


@pytest.mark.parametrize(("factor", "named"), [(0.1, False), (1.0, True)])
def test_a_lie_in_every_beaver_opening_is_named_or_moves_no_control_by_the_budget(
    factor: float, named: bool
) -> None:
    """Beaver openings are of double-double shares, decoded at 2^-72 of their terms' size:
    a tenth of the room the liar estimates passes and moves the controls by nothing the
    budget sees; the whole of it is corrected and suspected by every honest server (left out
    of its decodes, not of any canonical set), and the gain is still exact."""
    lqr = EncryptedLQR(PAPER, Settings(privacy="model", mult="beaver"), seed=4)
    lqr.pregenerate_triples()
    with lying_opener(10, factor) as lies:
        lqr.compute_gains()
    assert len(lies) == 6  # every opening (the masked solve's Newton step opens nothing)
    honest = [c for c in lqr.contexts if c.party != 10]
    assert all(c.suspects == ({10} if named else set()) and not c.flagged for c in honest)
    assert controls_error(lqr, 2) < BUDGET


def equivocating(program: Program, victim: int, size: float, only: str | None) -> Program:
    """``program`` as an equivocator runs it: every array it sends everyone alike (opening
    shares, coins, the re-sharing checks' combinations) goes to ``victim`` shifted by
    ``size`` of itself, or only the array named ``only``; the others get the true ones."""

    def shared(name: str, full: bool) -> bool:
        if name.endswith(".lo") or name == "dealers":
            return False
        check = name.startswith(("coin", "check")) and name.rstrip("0123456789") in (
            "coin",
            "check",
        )
        return (full or check) and (only is None or name == only)

    try:
        exchange = next(program)
        while True:
            sent = list(exchange.outgoing.values())
            full = len(sent) > 1 and all(arrays is sent[0] for arrays in sent)
            theirs = exchange.outgoing.get(victim, {})
            bent = {
                name: np.asarray(v) * (1.0 + size) if shared(name, full) else v
                for name, v in theirs.items()
            }
            if victim in exchange.outgoing:
                exchange = replace(exchange, outgoing={**exchange.outgoing, victim: bent})
            exchange = program.send((yield exchange))
    except StopIteration as done:
        return done.value


@contextmanager
def equivocator(liar: int, victim: int, size: float, only: str | None = None) -> Iterator[None]:
    """Make ``liar`` run every gain computation :func:`equivocating` towards ``victim``."""
    honest = control.secure_plan_gains

    def plan_gains(ctx: Context, *args: Any, **kwargs: Any) -> Program:
        program = honest(ctx, *args, **kwargs)
        return equivocating(program, victim, size, only) if ctx.party == liar else program

    with pytest.MonkeyPatch.context() as patch:
        patch.setattr(simulation, "secure_plan_gains", plan_gains)
        yield


@pytest.mark.parametrize(
    ("mult", "size"),
    [
        ("reshare", 1e-25),
        ("reshare", 1e-12),
        pytest.param("reshare", 1e-3, marks=pytest.mark.slow),
        pytest.param("beaver", 1e-25, marks=pytest.mark.slow),
        pytest.param("beaver", 1e-12, marks=pytest.mark.slow),
        pytest.param("beaver", 1e-3, marks=pytest.mark.slow),
    ],
)
def test_an_equivocating_server_frames_nobody_and_moves_no_control(mult: Mult, size: float) -> None:
    """Server 10 sends server 3 (only) every array it sends everyone, shifted by ``size`` of
    itself: inside every tolerance (1e-25), past the tolerance of the double-double
    openings but inside the float64 ones' (1e-12), and grossly (1e-3). Coins, the masked
    solve's opening and the checks' combinations are opened from double-double shares at a
    tolerance far below every verdict, so server 3 opens what the others open, or corrects
    the lie: nobody is left out of any canonical set, the gains are exact. In ``reshare``
    nobody honest is even suspected. In ``beaver`` a Beaver opening that server 3 decodes
    a little differently (by what the decoder lets through, ~eps^2 of the terms) can make its
    later shares suspect to the others (they decode without it), which costs correction
    budget, not a server."""
    lqr = EncryptedLQR(PAPER, Settings(privacy="model", mult=mult), seed=4)
    lqr.pregenerate_triples()
    with equivocator(10, 3, size):
        lqr.compute_gains()
    assert not any(c.flagged for c in lqr.contexts)
    if mult == "reshare":
        assert all(c.suspects <= {10} for c in lqr.contexts)
    assert controls_error(lqr, 2) < BUDGET


# caught well past the tolerance (3.0) as at it (1.0): that case runs with the slow tests
@pytest.mark.parametrize("factor", [0.1, 1.0, pytest.param(3.0, marks=pytest.mark.slow)])
def test_a_beaver_opener_telling_one_server_another_share_at_the_tolerance_frames_nobody(
    factor: float,
) -> None:
    """The strongest equivocation of a Beaver opening: server 10 sends server 3 (only) its
    shares plus ``factor`` times the largest shift it reckons the decoder accepts, in every
    opening. Accepted (0.1), server 3 opens values off by ~eps^2 of their terms: its later
    shares are off the others' polynomial by that much, which the next Beaver opening may
    correct (the others then suspect server 3, their own verdict) but no re-sharing check
    sees. Caught (1.0, 3.0), server 3 alone suspects server 10. Nobody is named, the gains
    are exact."""
    lqr = EncryptedLQR(PAPER, Settings(privacy="model", mult="beaver"), seed=4)
    lqr.pregenerate_triples()
    with lying_opener(10, factor, to=3) as lies:
        lqr.compute_gains()
    assert len(lies) == 6
    assert not any(c.flagged for c in lqr.contexts)
    assert all(c.suspects <= {3, 10} for c in lqr.contexts)
    assert controls_error(lqr, 2) < BUDGET


def test_an_equivocator_lying_about_one_dealers_check_frames_nobody() -> None:
    """Server 10 sends server 3 alone a wrong share of dealer 0's check (in the masked
    solve's random deal). Server 3 cannot tell a dealer that dealt it a bad share from a
    server lying about its own, so on its own it would leave dealer 0 out while the others
    keep it, and its shares of the random factors would be of another matrix (before the
    servers agreed on the dealers kept, every other server then named server 3). The
    servers agree to keep dealer 0; nobody is named, the gains are exact."""
    lqr = EncryptedLQR(PAPER, Settings(privacy="model", mult="reshare"), seed=4)
    with equivocator(10, 3, 1e-6, only="0"):
        lqr.compute_gains()
    assert not any(c.flagged for c in lqr.contexts)
    assert controls_error(lqr, 2) < BUDGET
