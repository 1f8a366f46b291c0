"""Private inter-agent separation: which pairs are, or are about to be, too close,
decided on shares without any server or agent learning a position.

For a pair (i, j) and a lookahead ``tau`` let ``q_i(tau) = p_i + tau v_i - a`` (``a`` a public
anchor, the mean of the agents' references, so the numbers stay small) and
``s = ||q_i - q_j||^2``. Agent i must learn whether ``s < R^2`` and nothing else. Expanding
``rho (s - R^2) = rho ||q_i||^2 - 2 q_i . (rho q_j) + rho (||q_j||^2 - R^2)`` shows every term is
a product of at most two degree-t sharings if *agent j* shares ``rho``, ``rho q_j`` and
``rho (||q_j||^2 - R^2)`` for its partner i (``rho > 0`` is j's fresh random mask) and agent i
shares ``||q_i||^2``; ``q_i`` itself is linear in i's state shares. So each server computes its
share of ``m_ij = rho (s - R^2)`` locally (degree 2t), adds a degree-2t sharing of zero dealt
by j (so the product polynomial's other coefficients, which would reveal j's polynomial to i,
are hidden), and sends it to agent i alone. i reconstructs it from 2t + 1 shares and reads the
sign: the alert. The magnitude is masked by ``rho = exp(L g)``, ``g ~ N(0, 1)`` clipped at
three sigma; what it still says about the distance is bounded in
:func:`protocol.leakage.alert_opening_bits`.

While alerted, i also gets a *bearing*: ``sigma_b (q_j - q_i)`` with ``sigma_b > 0`` secret, so
a direction without a distance. Agent j grants it: it shares ``c = alert_ji sigma_b`` (0 when
not alerted), the servers multiply ``[c] [q_j - q_i]`` locally and add j's zero mask. The
grant uses j's alert from the previous step, so a bearing arrives one step after the alert.
j's alert tests ``s`` against the radius *i* put in its contribution: an agent that needs
longer to stop asks for a wider radius and so gets its bearings earlier (with the default
radius both alerts of a pair agree). An agent cannot grant itself bearings; two agents that
collude already know both positions.

Everything here is pure: shares in, shares out, randomness injected.
"""

from __future__ import annotations

import math
from collections.abc import Mapping
from dataclasses import dataclass
from functools import cached_property

import numpy as np
from numpy.typing import NDArray

from swarmshare.protocol.decoding import EXACT, decode_output
from swarmshare.protocol.errors import SchemeError
from swarmshare.protocol.exact import DoubleDouble, share_dd, sum_rows, two_prod
from swarmshare.protocol.rng import GaussianSource
from swarmshare.protocol.sharing import Scheme

FloatArray = NDArray[np.float64]
BoolArray = NDArray[np.bool_]

#: Public scale of a relative position (m): sets the sharing noise like the state's.
POSITION_SCALE_M = 10.0
#: Clip of the masks' log-normal exponent, in standard deviations (keeps float64 in range).
MASK_CLIP = 3.0
#: Std of log sigma_b. Narrower than the alert masks' so that a granted bearing
#: (|sigma_b (q_j - q_i)| >= e^-3 * 0.1 m) stands well above :data:`BEARING_FLOOR`, below
#: which a reader discards a decoded bearing (an ungranted one decodes to ~0).
BEARING_LOG_STD = 1.0
BEARING_FLOOR = 1e-3


@dataclass(frozen=True)
class Separation:
    """Public parameters of the separation test.

    Attributes
    ----------
    agents:
        N.
    alert_radius_m:
        R: a pair is alerted when its predicted distance at any lookahead is below R.
    lookahead_s:
        Prediction times tau (s), e.g. (0, 0.5, 1).
    noise_ratio:
        Sharing noise std per unit of a secret's public scale (the state's: sigma / 10 m).
    mask_log_std:
        L, the std of log rho (the alert openings' masks).
    mask_ratio:
        Zero masks' std relative to the product coefficients they hide.
    """

    agents: int
    alert_radius_m: float
    lookahead_s: tuple[float, ...]
    noise_ratio: float
    mask_log_std: float = 5.0
    mask_ratio: float = 10.0

    def __post_init__(self) -> None:
        if self.agents < 1 or self.alert_radius_m <= 0 or not self.lookahead_s:
            raise SchemeError("separation needs agents >= 1, a positive radius and lookaheads")
        if min(self.lookahead_s) < 0 or self.noise_ratio <= 0 or self.mask_log_std < 0:
            raise SchemeError("lookaheads, noise ratio and mask std must be non-negative")

    @property
    def taus(self) -> int:
        """Number of lookaheads T."""
        return len(self.lookahead_s)

    def shapes(self) -> dict[str, tuple[int, ...]]:
        """Shape of one share of each contribution part, in wire order: the parts shared at
        degree t, then the zero sharings of degree 2t."""
        n, t = self.agents, self.taus
        return {
            "sq": (t,),
            "rho": (n, t),
            "rho_q": (n, t, 2),
            "rho_c": (n, t),
            "grant": (n,),
            "zero_m": (n, t),
            "zero_b": (n, 2),
        }

    @cached_property
    def layout(self) -> dict[str, tuple[slice, tuple[int, ...]]]:
        """Where each part sits in a flat contribution share: (slice, shape)."""
        out, at = {}, 0
        for name, shape in self.shapes().items():
            size = math.prod(shape)
            out[name] = (slice(at, at + size), shape)
            at += size
        return out

    @cached_property
    def size(self) -> int:
        """Scalars in one share of a contribution (each word of the double-double)."""
        return sum(math.prod(shape) for _, shape in self.layout.values())

    def part(self, flat: FloatArray, name: str) -> FloatArray:
        """The view of part ``name`` in flat contribution shares ``(..., size)``:
        ``(..., *shape)``."""
        where, shape = self.layout[name]
        return flat[..., where].reshape(*flat.shape[:-1], *shape)

    @cached_property
    def output_size(self) -> int:
        """Scalars in one agent's separation outputs: ``m`` (N, T) then bearings (N, 2)."""
        return self.agents * (self.taus + 2)

    def predicted(self, x: FloatArray, anchor_m: FloatArray) -> FloatArray:
        """(..., T, 2) positions ``p + tau v - anchor`` of state(s) ``x`` (..., 4)."""
        tau = np.asarray(self.lookahead_s)[:, None]
        x = np.asarray(x, dtype=np.float64)
        return np.asarray(x[..., None, :2] + tau * x[..., None, 2:] - anchor_m, dtype=np.float64)

    def predicted_shares(
        self, hi: FloatArray, lo: FloatArray, origins: FloatArray, anchor_m: FloatArray
    ) -> DoubleDouble:
        """(N, T, 2) shares of ``p + tau v - anchor``, as double-doubles, from double-double
        shares ``(N, 4)`` of the states relative to public ``origins`` (N, 4). Exact but for
        ~eps^2 of the terms, so the shares stay on one polynomial."""
        tau = np.asarray(self.lookahead_s)[:, None]
        offset = self.predicted(origins, anchor_m)  # public, the same on every server
        moved, moved_err = two_prod(tau, hi[:, None, 2:])
        terms = np.broadcast_arrays(
            hi[:, None, :2], lo[:, None, :2], moved, moved_err, tau * lo[:, None, 2:], offset
        )
        return sum_rows(np.stack(terms, axis=-1))


def _mask(rng: GaussianSource, shape: tuple[int, ...], log_std: float) -> FloatArray:
    g = np.clip(rng.normal(shape), -MASK_CLIP, MASK_CLIP)
    return np.asarray(np.exp(log_std * g), dtype=np.float64)


def contribution(
    sep: Separation,
    index: int,
    x: FloatArray,
    anchor_m: FloatArray,
    grants: BoolArray,
    scheme: Scheme,
    rng: GaussianSource,
    radius_m: float | None = None,
) -> DoubleDouble:
    """Agent ``index``'s separation shares for one step.

    Parameters
    ----------
    x:
        The agent's true state (px, py, vx, vy), m and m/s.
    anchor_m:
        The public anchor (2,) of this step.
    grants:
        (N,) which partners may have a bearing this step (this agent's alerts of last step).
    radius_m:
        The radius the partners' alerts test this agent against (default
        ``sep.alert_radius_m``). Since a partner's alert grants this agent its bearing, an
        agent that needs longer to stop (a fast one) asks with a larger radius to get its
        bearings earlier; the partner learns only the alert bit, not the radius.

    Returns
    -------
    The shares, ``(n, size)`` each word, laid out as :attr:`Separation.layout` says; the
    entries for the agent itself are zero sharings, computed but never used.
    """
    n, t, ratio = sep.agents, sep.taus, sep.noise_ratio
    radius = sep.alert_radius_m if radius_m is None else radius_m
    if not np.isfinite(radius) or radius < sep.alert_radius_m:
        raise SchemeError(f"radius_m must be at least {sep.alert_radius_m!r}, got {radius!r}")
    q = sep.predicted(x, anchor_m)  # (T, 2)
    sq = np.sum(q**2, axis=1)
    rho = _mask(rng, (n, t), sep.mask_log_std)
    bearing_scale = _mask(rng, (n,), BEARING_LOG_STD)
    grant = np.where(np.asarray(grants, dtype=bool), bearing_scale, 0.0)
    grant[index] = 0.0
    pos2 = POSITION_SCALE_M**2
    product = ratio**2 * pos2  # coefficient scale of [noise-ratio share] x [noise-ratio share]
    # (secret, sigma) of every part shared at degree t, in wire order
    plain = (
        (sq, np.full(t, ratio * pos2)),
        (rho, ratio * rho),
        (rho[..., None] * q, ratio * POSITION_SCALE_M * rho[..., None] * np.ones(2)),
        (rho * (sq - radius**2), ratio * pos2 * rho),
        (grant, ratio * bearing_scale),
    )
    zeros = (
        sep.mask_ratio * product * rho,
        sep.mask_ratio * ratio**2 * POSITION_SCALE_M * bearing_scale[:, None] * np.ones(2),
    )
    values = np.concatenate([v.ravel() for v, _ in plain])
    sigmas = np.concatenate([s.ravel() for _, s in plain])
    shared = share_dd(values, scheme, rng, sigma=sigmas)
    masks = np.concatenate([z.ravel() for z in zeros])
    hidden = share_dd(np.zeros(masks.size), scheme, rng, sigma=masks, degree=2 * scheme.threshold)
    return (
        np.concatenate([shared[0], hidden[0]], axis=1),
        np.concatenate([shared[1], hidden[1]], axis=1),
    )


def _product(a: DoubleDouble, b: DoubleDouble) -> list[FloatArray]:
    """Terms whose sum is ``a * b`` but for ~eps^2 of it (elementwise, broadcasting)."""
    p, e = two_prod(a[0], b[0])
    return [p, e, a[0] * b[1], a[1] * b[0]]


@dataclass(frozen=True)
class PairShares:
    """One server's output shares for one agent, double-doubles: ``m`` (N, T) and
    ``bearing`` (N, 2), their low parts ``m_lo`` and ``bearing_lo``."""

    m: FloatArray
    m_lo: FloatArray
    bearing: FloatArray
    bearing_lo: FloatArray

    @classmethod
    def zeros(cls, agents: int, taus: int) -> PairShares:
        """Shares of nothing: what a server sends for an agent it has no outputs for."""
        m, bearing = np.zeros((agents, taus)), np.zeros((agents, 2))
        return cls(m, m.copy(), bearing, bearing.copy())


def server_outputs(
    sep: Separation,
    states: DoubleDouble,
    origins: FloatArray,
    parts: Mapping[int, FloatArray],
    anchor_m: FloatArray,
) -> dict[int, PairShares]:
    """This server's separation output shares, for every agent with a fresh contribution.

    Every product and sum is formed without rounding loss (double-double), so honest output
    shares lie on one degree-2t polynomial to ~eps^2 and the agents check them at
    :data:`protocol.decoding.EXACT`: a wrong share cannot hide in float64's rounding.

    Parameters
    ----------
    states:
        (N, 4) this server's double-double shares of the agents' states relative to
        ``origins``.
    origins:
        (N, 4) the step's public origins.
    parts:
        Agent -> this server's share of its contribution: (2, size), its high words then
        its low ones, laid out as :attr:`Separation.layout` says.
        Only these agents take part; pairs with an absent agent get zeros and are marked
        invalid by the caller.
    anchor_m:
        The public anchor (2,).
    """
    n = sep.agents
    present = np.zeros(n, dtype=bool)
    present[list(parts)] = True
    every = np.zeros((2, n, sep.size))  # [word, j, :]: agent j's share, zeros if absent
    for j, words in parts.items():
        every[:, j] = words

    def about(name: str) -> DoubleDouble:  # [i, j, ...]: partner j's part about agent i
        hi, lo = sep.part(every, name).swapaxes(1, 2)
        return hi, lo

    def own(name: str) -> DoubleDouble:  # agent i's part, as [i, 1, ...]
        hi, lo = sep.part(every, name)[:, :, None]
        return hi, lo

    q_hi, q_lo = sep.predicted_shares(*states, origins, anchor_m)  # (N, T, 2)
    rho_q = about("rho_q")  # (i, j, T, 2)
    cross = [
        -2.0 * term
        for c in range(2)
        for term in _product(
            (q_hi[:, None, :, c], q_lo[:, None, :, c]), (rho_q[0][..., c], rho_q[1][..., c])
        )
    ]
    m_terms = [
        *_product(about("rho"), own("sq")),
        *cross,
        *about("rho_c"),
        *about("zero_m"),
    ]
    m_hi, m_lo = sum_rows(np.stack(np.broadcast_arrays(*m_terms), axis=-1))
    now_hi, now_lo = q_hi[:, 0, :], q_lo[:, 0, :]  # (N, 2)
    apart = sum_rows(
        np.stack(
            np.broadcast_arrays(now_hi[None], now_lo[None], -now_hi[:, None], -now_lo[:, None]),
            axis=-1,
        )
    )  # [i, j] = q_j - q_i
    grant = tuple(g[..., None] for g in about("grant"))
    b_hi, b_lo = sum_rows(
        np.stack(
            np.broadcast_arrays(*_product((grant[0], grant[1]), apart), *about("zero_b")),
            axis=-1,
        )
    )
    pair = present[:, None] & present[None, :] & ~np.eye(n, dtype=bool)
    for values in (m_hi, m_lo, b_hi, b_lo):
        values[~pair] = 0.0
    return {
        i: PairShares(m_hi[i], m_lo[i], b_hi[i], b_lo[i]) for i in np.flatnonzero(present).tolist()
    }


@dataclass(frozen=True)
class Reading:
    """What one agent learns at one step.

    Attributes
    ----------
    alerts:
        (N,) partners that are, or are about to be, closer than the alert radius.
    bearings:
        (N, 2) unit directions towards granted, alerted partners (zero rows otherwise).
    wrong:
        Servers whose shares were inconsistent.
    """

    alerts: BoolArray
    bearings: FloatArray
    wrong: tuple[int, ...]


def read(
    sep: Separation,
    index: int,
    shares: Mapping[int, PairShares],
    valid: BoolArray,
    granted: BoolArray,
    scheme: Scheme,
) -> Reading:
    """Agent ``index``'s alerts and bearings from the servers' output shares.

    ``valid`` marks the partners the servers computed; ``granted`` the partners whose bearing
    was granted (this agent's alerts of the previous step, which the partner shares).

    Raises
    ------
    ReconstructionError
        Fewer than 2t + 2 shares (nothing to check them with), more wrong ones than can be
        corrected, or shares that overflow.
    """
    stacked = {
        p: (
            np.concatenate([s.m.ravel(), s.bearing.ravel()]),
            np.concatenate([s.m_lo.ravel(), s.bearing_lo.ravel()]),
        )
        for p, s in shares.items()
    }
    decoded = decode_output(stacked, scheme, degree=2 * scheme.threshold, bound=EXACT)
    n, t = sep.agents, sep.taus
    m = decoded.value[: n * t].reshape(n, t)
    raw = decoded.value[n * t :].reshape(n, 2)
    mask = np.asarray(valid, dtype=bool).copy()
    mask[index] = False
    alerts = mask & np.any(m < 0.0, axis=1)
    norms = np.linalg.norm(raw, axis=1)
    use = mask & np.asarray(granted, dtype=bool) & (norms > BEARING_FLOOR)
    bearings = np.zeros((n, 2))
    bearings[use] = raw[use] / norms[use, None]
    return Reading(alerts, bearings, decoded.wrong)


def quorum(scheme: Scheme) -> int:
    """Shares an agent needs to read its separation outputs: the degree-2t sharing's
    2t + 1, and one more, so that every share is checked against the others."""
    return 2 * scheme.threshold + 2
