"""Leakage accounting agrees with what t shares empirically reveal, and the defaults meet the
leakage budget."""

from __future__ import annotations

import itertools

import numpy as np
import pytest

from swarmshare.protocol import leakage
from swarmshare.protocol.leakage import (
    Ledger,
    bits,
    masked_opening_noise_var,
    mission_ledger,
    opening_noise_var,
    share_bits,
    sigma_for,
    worst_coalition,
)
from swarmshare.protocol.rng import SeededGaussian
from swarmshare.protocol.settings import Settings
from swarmshare.protocol.sharing import Scheme, default_points, share


def _empirical_bits(
    scheme: Scheme, coalition: tuple[int, ...], sigma: float, prior_var: float, draws: int = 40_000
) -> float:
    """Regression estimate of I(s; t shares): fit the best linear predictor of s."""
    gen = np.random.default_rng(11)
    secrets = gen.normal(0.0, np.sqrt(prior_var), draws)
    shares = share(secrets, scheme, SeededGaussian(12), sigma=sigma)[list(coalition)].T
    coef, *_ = np.linalg.lstsq(shares, secrets, rcond=None)
    residual_var = np.var(secrets - shares @ coef)
    return 0.5 * float(np.log2(prior_var / residual_var))


@pytest.mark.parametrize("sigma", [3.0, 10.0, 30.0])
def test_worst_coalition_bound_matches_regression_estimate(sigma: float) -> None:
    scheme = Scheme(default_points(13), 4)
    coalition, _ = worst_coalition(scheme)
    analytic = share_bits(scheme, sigma, prior_var=100.0)
    empirical = _empirical_bits(scheme, coalition, sigma, prior_var=100.0)
    assert empirical == pytest.approx(analytic, rel=0.08, abs=0.01)


def test_worst_coalition_is_the_worst() -> None:
    scheme = Scheme(default_points(9), 3)
    worst, _ = worst_coalition(scheme)
    sigma = 5.0
    worst_bits = _empirical_bits(scheme, worst, sigma, 100.0)
    for coalition in itertools.islice(itertools.combinations(range(9), 3), 0, 84, 17):
        assert _empirical_bits(scheme, coalition, sigma, 100.0) <= worst_bits + 0.02


def test_points_near_zero_leak_more() -> None:
    near = Scheme((0.1, 0.2, 0.3, 1.0, 2.0), 2)
    far = Scheme((1.0, 1.5, 2.0, 2.5, 3.0), 2)
    assert share_bits(near, 10.0, 100.0) > share_bits(far, 10.0, 100.0)


def test_repeated_openings_accumulate() -> None:
    ledger = Ledger()
    ledger.declare("x", 100.0)
    ledger.observe("x", 1000.0)
    one = ledger.bits("x")
    for _ in range(9):
        ledger.observe("x", 1000.0)
    assert ledger.bits("x") == pytest.approx(bits(100.0, 10 / 1000.0))
    assert ledger.bits("x") > 5 * one


def test_sigma_for_inverts_share_bits() -> None:
    scheme = Scheme(default_points(13), 4)
    sigma = sigma_for(scheme, 100.0, 0.005)
    assert share_bits(scheme, sigma, 100.0) == pytest.approx(0.005)


def test_default_mission_leaks_at_most_a_hundredth_of_a_bit_per_state_scalar() -> None:
    settings = Settings()
    scheme = Scheme(default_points(settings.servers), settings.threshold)
    # each state scalar is shared once and never opened (outputs are computed locally)
    ledger = mission_ledger(
        scheme,
        state_sigma=settings.state_sigma,
        steps=400,
        model_share_ratio=settings.noise.share_ratio,
        mask_ratio=settings.noise.mask_ratio,
        gain_computations=1,
    )
    report = ledger.report()
    assert report["position"]["bits"] <= 0.01
    assert report["velocity"]["bits"] <= 0.01
    # the honest worst case: one position shared at all 400 steps accumulates
    assert report["position_if_constant"]["bits"] > 50 * report["position"]["bits"]


def test_opening_noise_counts_one_hidden_dealer() -> None:
    scheme = Scheme(default_points(13), 4)
    assert opening_noise_var(scheme, 5.0) == pytest.approx(1.0)


def test_a_masked_opening_hides_more_the_more_dealers_the_coalition_misses() -> None:
    scheme = Scheme(default_points(13), 4)
    # t of t + 1 dealers known: the hidden part is a quarter of the known one
    assert masked_opening_noise_var(scheme, 5) == pytest.approx(2 * 0.25 + 0.25**2)
    # the 2t + 1 dealers the masked solve uses: 0.16 bit per entry of H per opening
    ledger = mission_ledger(
        scheme, state_sigma=1000.0, steps=1, model_share_ratio=10.0, gain_computations=1
    )
    assert ledger.report()["hessian_entry"]["bits"] == pytest.approx(0.159, abs=1e-3)
    assert masked_opening_noise_var(scheme, 13) > masked_opening_noise_var(scheme, 9)
    # the per-step schedule: 40 computations, 4 of them cold solves that open S1 H S2
    per_step = mission_ledger(
        scheme,
        state_sigma=1000.0,
        steps=40,
        model_share_ratio=10.0,
        gain_computations=40,
        masked_openings=4,
    )
    four = mission_ledger(
        scheme, state_sigma=1000.0, steps=40, model_share_ratio=10.0, gain_computations=4
    )
    assert per_step.report()["hessian_entry"] == four.report()["hessian_entry"]


@pytest.mark.parametrize(("n", "t"), [(7, 2), (13, 4), (13, 6), (16, 5)])
def test_past_the_enumeration_the_worst_coalition_is_bounded_from_above(
    n: int, t: int, monkeypatch: pytest.MonkeyPatch
) -> None:
    """The gain of every coalition is ``||V_T^{-1} 1||^2``; with too many coalitions to try,
    the t points nearest zero with their signs dropped bound it from above (the ledger
    overstates what a coalition learns, by 2-12 times here, never understates it)."""
    scheme = Scheme(default_points(n), t)
    pts = scheme.point_array()
    exact = max(
        float(np.sum(np.linalg.solve(pts[list(c), None] ** np.arange(1, t + 1), np.ones(t)) ** 2))
        for c in itertools.combinations(range(n), t)
    )
    assert worst_coalition.__wrapped__(scheme)[1] == pytest.approx(exact, rel=1e-9)
    monkeypatch.setattr(leakage, "COALITIONS", 0)
    _, bound = worst_coalition.__wrapped__(scheme)
    assert exact <= bound <= 12 * exact
