"""The colluding servers' side of :mod:`protocol.leakage`: what a coalition estimates.

A coalition T of servers pools its shares ``y_j = s + sum_k a_k x_j^k`` (j in T) of a secret
s whose polynomial coefficients are ``a_k ~ N(0, sigma^2)``. Its best linear unbiased
estimate is ``s_hat = w . y`` with the weights that minimise the noise ``sigma^2 ||V_T^T w||^2``
subject to ``w . 1 = 1`` (generalised least squares with the known Vandermonde structure).
With ``|T| <= t`` the noise variance is ``sigma^2 / ||V_T^{-1} 1||^2`` for ``|T| = t``, which
:func:`protocol.leakage.worst_coalition` maximises; with ``|T| >= t + 1`` the weights are
Lagrange weights and the noise vanishes.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np
from numpy.typing import NDArray

from swarmshare.protocol.errors import SchemeError
from swarmshare.protocol.sharing import Scheme

FloatArray = NDArray[np.float64]


@dataclass(frozen=True)
class Estimator:
    """A coalition's best linear unbiased estimator of a shared secret.

    Attributes
    ----------
    parties:
        The coalition's party ids.
    weights:
        ``w`` (|T|,): ``s_hat = w . y``.
    unit_noise_var:
        Noise variance of ``s_hat`` per unit coefficient variance: multiply by ``sigma^2``.
        Zero (to rounding) once the coalition has ``t + 1`` shares.
    """

    parties: tuple[int, ...]
    weights: FloatArray
    unit_noise_var: float

    def estimate(self, shares: FloatArray) -> FloatArray:
        """``s_hat`` from the coalition's shares, stacked ``(|T|, ...)`` in party order."""
        stacked = np.asarray(shares, dtype=np.float64)
        if stacked.shape[:1] != (len(self.parties),):
            raise SchemeError(
                f"expected {len(self.parties)} stacked shares, got shape {stacked.shape}"
            )
        return np.asarray(np.tensordot(self.weights, stacked, axes=1), dtype=np.float64)


def estimator(scheme: Scheme, parties: tuple[int, ...]) -> Estimator:
    """The best linear unbiased estimator of coalition ``parties`` (see the module docstring).

    Solves the optimality (KKT) system ``[[2 C, 1], [1^T, 0]] [w; lambda] = [0; 1]`` with
    ``C = V_T V_T^T``; the system is singular beyond ``t + 1`` shares, where its least-squares
    solution is one of the (equally exact) minimisers.

    Raises
    ------
    SchemeError
        If the coalition is empty, names a party twice or a party outside the scheme.
    """
    if not parties or len(set(parties)) != len(parties):
        raise SchemeError(f"a coalition needs distinct parties, got {parties}")
    if not all(0 <= p < scheme.n for p in parties):
        raise SchemeError(f"coalition {parties} names a party outside 0..{scheme.n - 1}")
    m, t = len(parties), scheme.threshold
    vander = scheme.point_array(parties)[:, None] ** np.arange(1, t + 1)[None, :]
    kkt = np.zeros((m + 1, m + 1))
    kkt[:m, :m] = 2.0 * vander @ vander.T
    kkt[:m, m] = kkt[m, :m] = 1.0
    rhs = np.zeros(m + 1)
    rhs[m] = 1.0
    solution, *_ = np.linalg.lstsq(kkt, rhs, rcond=None)
    weights = np.asarray(solution[:m], dtype=np.float64)
    noise = vander.T @ weights
    return Estimator(tuple(parties), weights, float(noise @ noise))
