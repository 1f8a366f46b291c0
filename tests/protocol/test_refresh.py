"""Proactive refresh: every server adds its share of a checked degree-t sharing of zero to
its share of a long-lived secret (the gain). The secret is the same; the polynomial is not,
so a share taken before the refresh does not fit with the shares after it."""

from __future__ import annotations

from typing import Any

import numpy as np
import pytest

from swarmshare.protocol.arithmetic import Context, Noise
from swarmshare.protocol.dealing import deal_zero
from swarmshare.protocol.decoding import EXACT, decode
from swarmshare.protocol.errors import LocalError
from swarmshare.protocol.exact import DoubleDouble, reconstruct_dd, share_dd, sum_dd
from swarmshare.protocol.faults import biased_zero_deal
from swarmshare.protocol.rng import SeededGaussian
from swarmshare.protocol.rounds import Machine
from swarmshare.protocol.sharing import Scheme, default_points
from swarmshare.protocol.simulation import Bus
from tests.attacks import Deal, dealing

N, T = 13, 4
SCHEME = Scheme(default_points(N), T)
#: The paper mission's gain shares: entries up to ~50, coefficient scale ~7.5.
GAIN_SCALE = 7.5
DEPARTED = 0


def _gain() -> tuple[np.ndarray, dict[int, DoubleDouble]]:
    gain = SeededGaussian(1).normal((48,)) * 0.75
    hi, lo = share_dd(gain, SCHEME, SeededGaussian(2), sigma=GAIN_SCALE)
    return gain, {j: (hi[j], lo[j]) for j in range(N)}


def _refresh(
    shares: dict[int, DoubleDouble], *, seed: int, lying: dict[int, Any] | None = None
) -> tuple[dict[int, DoubleDouble], list[Context]]:
    """Every server's share after one refresh; ``lying[d]`` changes what dealer d deals
    to each server."""
    contexts = [Context(j, SCHEME, SeededGaussian(seed + j), Noise()) for j in range(N)]
    bus = Bus([Machine(j, N) for j in range(N)])

    def program(j: int) -> Deal:
        inner = deal_zero(contexts[j], (48,), degree=T, scale=GAIN_SCALE)
        return inner if lying is None or j not in lying else dealing(inner, lying[j])

    zeros = bus.run("refresh", 1, program)
    return {j: sum_dd(shares[j], zeros[j]) for j in range(N)}, contexts


def _value(shares: dict[int, DoubleDouble], parties: tuple[int, ...]) -> np.ndarray:
    hi = np.stack([shares[p][0] for p in parties])
    lo = np.stack([shares[p][1] for p in parties])
    return reconstruct_dd(hi, lo, SCHEME, parties, degree=T)


def test_refreshed_shares_are_new_shares_of_the_same_gain() -> None:
    gain, old = _gain()
    new, _ = _refresh(old, seed=10)
    for parties in ((0, 1, 2, 3, 4), (8, 9, 10, 11, 12), (1, 3, 5, 7, 11)):
        np.testing.assert_allclose(_value(new, parties), gain, rtol=0, atol=1e-24)
    # one polynomial of degree t through all 13 new shares
    hi, lo = (np.stack([new[p][k] for p in range(N)]) for k in (0, 1))
    assert decode(hi, lo, SCHEME, tuple(range(N)), degree=T, bound=EXACT).wrong == ()
    moved = np.abs(new[DEPARTED][0] - old[DEPARTED][0])
    assert np.median(moved) > GAIN_SCALE * 0.1  # every share is new


def test_a_departed_servers_share_is_worthless_with_the_current_ones() -> None:
    """The strongest coalition a refresh faces: the share of a server that left before it
    (kept, or stolen) and t current shares, t + 1 in all, enough to interpolate. Without a
    refresh they give the gain exactly; after one, the gain plus the departed server's
    share of the zero times its Lagrange weight, many times the gain's own size. Adding a
    current share more shows the old one does not fit: decoding names it."""
    gain, old = _gain()
    current = (1, 2, 3, 4)  # t current servers
    mixed = {DEPARTED: old[DEPARTED], **{p: old[p] for p in current}}
    np.testing.assert_allclose(_value(mixed, (DEPARTED, *current)), gain, atol=1e-24)

    new, _ = _refresh(old, seed=20)
    mixed = {DEPARTED: old[DEPARTED], **{p: new[p] for p in current}}
    guess = _value(mixed, (DEPARTED, *current))
    error = np.sqrt(np.mean((guess - gain) ** 2))
    assert error > 10 * np.sqrt(np.mean(gain**2)), error

    helpers = (*current, 5, 6)  # t + 2 current shares beside the old one
    mixed = {DEPARTED: old[DEPARTED], **{p: new[p] for p in helpers}}
    parties = (DEPARTED, *helpers)
    hi, lo = (np.stack([mixed[p][k] for p in parties]) for k in (0, 1))
    assert decode(hi, lo, SCHEME, parties, degree=T, bound=EXACT).wrong == (DEPARTED,)

    # two refreshes apart, shares of the middle epoch do not fit either
    newer, _ = _refresh(new, seed=30)
    mixed = {DEPARTED: new[DEPARTED], **{p: newer[p] for p in current}}
    error = np.sqrt(np.mean((_value(mixed, (DEPARTED, *current)) - gain) ** 2))
    assert error > 10 * np.sqrt(np.mean(gain**2)), error


@pytest.mark.parametrize("bias", [1.5, 1e-12])
def test_a_dealer_cannot_move_the_gain(bias: float) -> None:
    """Dealer 2 deals its part R a consistent sharing of its value plus ``bias``: a sharing
    of zero dealt whole so shifted would move the gain, and so every control, alike on
    every server (no agent could see it). The refresh adds ``x R(x)``, zero at 0 whatever R
    shares: nobody is named, the gain is unchanged."""
    gain, old = _gain()
    new, contexts = _refresh(
        old, seed=40, lying={2: lambda arrays, _: biased_zero_deal(arrays, bias)}
    )
    assert all(not ctx.flagged for ctx in contexts)
    np.testing.assert_allclose(_value(new, tuple(range(T + 1))), gain, atol=1e-24)


def test_a_dealer_that_deals_too_high_a_degree_is_named_instead_of_stopping_every_refresh() -> None:
    """Dealer 2 deals its part R (and the blinding) of degree t instead of t - 1, a sharing
    of zero of degree t + 1: no check of it can be read. Left unnamed, it would stay a
    canonical dealer and fail every refresh (and every zero-mask deal) it deals in; 13
    answers correct t lying openers, so the unreadable check is the dealer's, and it is
    named and left out."""
    gain, old = _gain()

    def higher(arrays: dict[str, Any], recipient: int) -> dict[str, Any]:
        out = dict(arrays)
        for name, size, sigma in (("r", 48, GAIN_SCALE), ("k", 8, GAIN_SCALE * 1e3)):
            hi, lo = share_dd(np.zeros(size), SCHEME, SeededGaussian(7), sigma=sigma, degree=T)
            out[name], out[name + ".lo"] = hi[recipient], lo[recipient]
        return out

    new, contexts = _refresh(old, seed=50, lying={2: higher})
    assert all(ctx.flagged == {2} for ctx in contexts)
    np.testing.assert_allclose(_value(new, (5, 6, 7, 8, 9)), gain, atol=1e-24)
    hi, lo = (np.stack([new[p][k] for p in range(N)]) for k in (0, 1))
    assert decode(hi, lo, SCHEME, tuple(range(N)), degree=T, bound=EXACT).wrong == ()


def test_with_too_few_answers_to_blame_an_unreadable_deal_the_refresh_fails() -> None:
    """Seven servers answer a refresh's check (its parts are of degree t - 1 = 3): two lying
    openers could already make an honest
    dealer's check unreadable, so an unreadable check names nobody and fails the deal
    (rather than leave out dealers that liars chose)."""
    contexts = [Context(j, SCHEME, SeededGaussian(60 + j), Noise()) for j in range(N)]
    bus = Bus([Machine(j, N) for j in range(N)], down=frozenset(range(7, N)))
    for ctx in contexts:
        ctx.live = frozenset(range(7))

    def higher(arrays: dict[str, Any], recipient: int) -> dict[str, Any]:
        out = dict(arrays)
        hi, lo = share_dd(np.zeros(8), SCHEME, SeededGaussian(8), sigma=1e4, degree=T + 2)
        out["k"], out["k.lo"] = hi[recipient], lo[recipient]
        return out

    def program(j: int) -> Deal:
        inner = deal_zero(contexts[j], (48,), degree=T, scale=GAIN_SCALE)
        return dealing(inner, higher) if j == 2 else inner

    with pytest.raises(LocalError, match="checks of dealer 2 cannot be read"):
        bus.run("refresh", 1, program)
    assert all(not ctx.flagged for ctx in contexts)
