"""Leakage accounting for real-number sharing.

Over the reals, t shares are not independent of the secret: a coalition T of t servers holds
``y = s 1 + V_T a`` with ``a ~ N(0, sigma^2 I)``, so its best estimate of s has noise variance
``sigma^2 / ||V_T^{-1} 1||^2``. Every opened Beaver value ``X - A`` is likewise a noisy copy of
X. Treating each observation as a Gaussian channel with noise variance ``v_k`` and the secret
as Gaussian with prior variance ``tau^2`` (the worst case for a given variance), the coalition
learns::

    I = 1/2 log2(1 + tau^2 * sum_k 1 / v_k)   bits per scalar,

which is how repeated openings of the same secret accumulate. :class:`Ledger` keeps those
sums per secret; the functions below give the noise variance of each kind of observation.
What the system reveals on purpose (each agent's own control, separation alerts) is not
leakage in this sense; it is counted as a disclosure by the services layer.
"""

from __future__ import annotations

import itertools
import math
from dataclasses import dataclass, field
from functools import lru_cache

import numpy as np

from swarmshare.protocol.errors import SchemeError
from swarmshare.protocol.sharing import Scheme


def bits(prior_var: float, precision: float) -> float:
    """Information in bits about a N(0, prior_var) scalar from observations of total
    precision ``sum 1 / v_k``."""
    return 0.5 * float(np.log2(1.0 + prior_var * precision))


#: Up to this many coalitions of t servers, :func:`worst_coalition` tries them all (715 at
#: 13 servers and t = 4); beyond, it bounds the gain from above.
COALITIONS = 20_000


@lru_cache(maxsize=256)
def worst_coalition(scheme: Scheme) -> tuple[tuple[int, ...], float]:
    """The t servers whose shares say most about a secret, and that amount.

    ``V_T^{-1} 1`` are the coefficients of the degree-t polynomial ``q`` with ``q(0) = 0``
    and ``q = 1`` on the coalition's points, so ``1 - q(x) = prod_j (1 - x / x_j)`` and the
    gain is ``sum_l e_l(1 / x_T)^2`` (elementary symmetric polynomials). With more
    coalitions than :data:`COALITIONS`, the t points nearest zero with their signs dropped
    give an upper bound (each ``|e_l|`` is at most ``e_l`` of the largest ``|1 / x_j|``),
    so the ledger may overstate what a coalition learns but never understates it.

    Returns
    -------
    (parties, gain):
        ``gain = ||V_T^{-1} 1||^2``; the coalition's estimate of a secret shared with
        coefficient std sigma has noise variance ``sigma^2 / gain``. Zero when t = 0. Past
        the enumeration, ``parties`` are the t points nearest zero and ``gain`` the bound.
    """
    t = scheme.threshold
    if t == 0:
        return (), 0.0
    pts = scheme.point_array()
    if math.comb(scheme.n, t) > COALITIONS:
        nearest = tuple(sorted(np.argsort(np.abs(pts), kind="stable")[:t].tolist()))
        return nearest, _gain(np.abs(1.0 / pts[list(nearest)]))
    best: tuple[tuple[int, ...], float] = ((), -1.0)
    for coalition in itertools.combinations(range(scheme.n), t):
        gain = _gain(1.0 / pts[list(coalition)])
        if gain > best[1]:
            best = (coalition, gain)
    return best


def _gain(inverse_points: np.ndarray) -> float:
    """``sum_l e_l(z)^2`` for l = 1..t: the coefficients of ``prod_j (1 + z_j w)``."""
    poly = np.array([1.0])
    for z in inverse_points:
        poly = np.convolve(poly, [1.0, float(z)])
    return float(np.sum(poly[1:] ** 2))


def share_noise_var(scheme: Scheme, sigma: float) -> float:
    """Noise variance of the worst coalition's estimate of a secret from its t shares."""
    _, gain = worst_coalition(scheme)
    return float("inf") if gain == 0.0 else sigma**2 / gain


def share_bits(scheme: Scheme, sigma: float, prior_var: float) -> float:
    """Bits per scalar that the worst coalition learns from one sharing."""
    return bits(prior_var, 1.0 / share_noise_var(scheme, sigma))


def opening_noise_var(scheme: Scheme, mask_var: float) -> float:
    """Noise variance of an opened ``X - A`` for the worst coalition.

    A is the sum of t+1 dealers' contributions of variance ``mask_var / (t+1)`` each; the
    coalition can contain t of the dealers, so one contribution stays hidden.
    """
    return mask_var / (scheme.threshold + 1)


def masked_opening_noise_var(scheme: Scheme, dealers: int) -> float:
    """Noise variance, relative to an entry's prior variance, of what an opened ``S1 M S2``
    (:func:`protocol.multiplication.masked_solve`) says about an entry of M, for the worst
    coalition.

    Each S is the sum of ``dealers`` parts; a coalition holding t of the dealers knows
    ``K`` (variance t / d per entry) and not ``U`` (variance (d - t) / d). It sees
    ``K1 M K2`` (a known linear image of M) plus ``K1 M U2 + U1 M K2 + U1 M U2``, whose
    variance relative to it is ``2 rho + rho^2`` with ``rho = (d - t) / t``. Counting that
    as a Gaussian channel on each entry of M is an approximation (the noise multiplies M,
    and K1's and K2's condition spreads it unevenly), stated as such in docs/security.md. With no
    dealer in the coalition the opened matrix depends on M only through its singular values.
    """
    t = scheme.threshold
    if t == 0:
        return float("inf")
    rho = (dealers - t) / t
    return 2.0 * rho + rho**2


def sigma_for(scheme: Scheme, prior_var: float, budget_bits: float) -> float:
    """Smallest coefficient std with ``share_bits(scheme, sigma, prior_var) <= budget_bits``."""
    if budget_bits <= 0:
        raise SchemeError("leakage budget must be positive")
    _, gain = worst_coalition(scheme)
    snr = 2.0 ** (2.0 * budget_bits) - 1.0
    return float(np.sqrt(prior_var * gain / snr))


@dataclass
class Ledger:
    """Accumulated observations per named secret (precision = sum of 1 / noise variance)."""

    prior_var: dict[str, float] = field(default_factory=dict)
    precision: dict[str, float] = field(default_factory=dict)
    openings: dict[str, int] = field(default_factory=dict)

    def declare(self, secret: str, prior_var: float) -> None:
        """Name a secret and its prior variance (public, e.g. 100 m^2 for positions)."""
        self.prior_var[secret] = prior_var
        self.precision.setdefault(secret, 0.0)
        self.openings.setdefault(secret, 0)

    def observe(self, secret: str, noise_var: float) -> None:
        """Record one observation of ``secret`` with the given noise variance."""
        if secret not in self.prior_var:
            raise SchemeError(f"undeclared secret {secret!r}")
        self.precision[secret] += 1.0 / noise_var
        self.openings[secret] += 1

    def bits(self, secret: str) -> float:
        """Bits learned so far about one scalar of ``secret``."""
        return bits(self.prior_var[secret], self.precision[secret])

    def report(self) -> dict[str, dict[str, float]]:
        """Bits and observation counts per secret, for ``metrics.json``."""
        return {
            name: {"bits": self.bits(name), "observations": float(self.openings[name])}
            for name in sorted(self.prior_var)
        }


#: Prior spread of ln|s - R^2| behind an alert opening (|s - R^2| from 1e-2 to 1e4 m^2).
ALERT_LOG_RANGE = float(np.log(1e6))
#: Prior spread of ln d behind a bearing (alerted pairs are 0.1 to 10 m apart).
BEARING_LOG_RANGE = float(np.log(100.0))


def alert_opening_bits(mask_log_std: float, openings: int = 1) -> float:
    """What an agent learns about one pair's distance from ``openings`` alert openings
    ``rho (s - R^2)`` of (nearly) the same distance, beyond the sign.

    ``ln|m| = ln rho + ln|s - R^2|`` with ``ln rho ~ N(0, L^2)``: a Gaussian channel with
    noise variance ``L^2`` per opening on a secret of prior variance ``range^2 / 12``
    (uniform over :data:`ALERT_LOG_RANGE`). Repeated openings with fresh masks accumulate.
    """
    if mask_log_std == 0:
        return float("inf")
    return bits(ALERT_LOG_RANGE**2 / 12, openings / mask_log_std**2)


def bearing_bits(bearing_log_std: float, openings: int = 1) -> float:
    """What ``openings`` bearings ``sigma_b (q_j - q_i)`` of one pair say about its distance
    (the direction is disclosed on purpose); as :func:`alert_opening_bits`."""
    if bearing_log_std == 0:
        return float("inf")
    return bits(BEARING_LOG_RANGE**2 / 12, openings / bearing_log_std**2)


def mission_ledger(
    scheme: Scheme,
    *,
    state_sigma: float,
    steps: int,
    model_share_ratio: float | None = None,
    mask_ratio: float | None = None,
    gain_computations: int = 0,
    masked_openings: int | None = None,
    separation: bool = False,
) -> Ledger:
    """What t colluding servers learn in a mission, secret by secret.

    - ``position`` / ``velocity``: one fresh state scalar, shared once per step (priors 100 m^2
      and 4 m^2/s^2); the state never enters a multiplication round.
    - ``position_if_constant``: the worst case of the same position shared at every step
      (hovering): ``steps`` observations of one scalar accumulate.
    - ``model_entry`` (``model`` privacy): an entry of A, B, Q, R, P_f, shared once with noise
      ``model_share_ratio`` times its public scale (prior: that scale).
    - ``riccati_intermediate`` (Beaver): an intermediate of the gain computation, opened as
      X - A with a mask of ``mask_ratio`` times its scale, once per gain computation;
      recomputing the same gains every step (``per-step``) re-opens the same values under
      fresh masks.
    - ``hessian_entry`` (``model`` privacy): an entry of the condensed problem's H, opened
      as ``S1 H S2`` with factors dealt by 2t + 1 servers (:func:`masked_opening_noise_var`)
      once per cold solve: ``masked_openings`` of them (every gain computation's, unless
      given; the per-step schedule solves cold every
      :data:`~protocol.control.COLD_EVERY_STEPS` steps and refines in between, opening
      nothing).
    - ``separation_share``: a separation contribution scalar (e.g. ``||q_i||^2``), shared once
      per step at the state's noise ratio; the servers never open anything of the test.
    """
    ledger = Ledger()
    state_noise = share_noise_var(scheme, state_sigma)
    for name, prior in (("position", 100.0), ("velocity", 4.0)):
        ledger.declare(name, prior)
        ledger.observe(name, state_noise)
    ledger.declare("position_if_constant", 100.0)
    for _ in range(steps):
        ledger.observe("position_if_constant", state_noise)
    if separation:
        ledger.declare("separation_share", 100.0)
        ledger.observe("separation_share", state_noise)
    if model_share_ratio is not None:
        ledger.declare("model_entry", 1.0)
        ledger.observe("model_entry", share_noise_var(scheme, model_share_ratio))
    opened = gain_computations if masked_openings is None else masked_openings
    if model_share_ratio is not None and opened > 0:
        dealers = min(2 * scheme.threshold + 1, scheme.n)
        ledger.declare("hessian_entry", 1.0)
        for _ in range(opened):
            ledger.observe("hessian_entry", masked_opening_noise_var(scheme, dealers))
    if mask_ratio is not None and gain_computations > 0:
        ledger.declare("riccati_intermediate", 1.0)
        for _ in range(gain_computations):
            ledger.observe("riccati_intermediate", opening_noise_var(scheme, mask_ratio**2))
    return ledger
