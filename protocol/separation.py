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

Only pairs that can meet are tested (the work and the bytes grow with N, not N^2). Each
agent promises to keep its predicted positions within ``bound_m`` of its reference's (the
same prediction of its public reference state). Two agents whose references' predictions
stay farther apart than the widest radius an agent asks (from the public speed limit) plus
twice the bound can then be no nearer than that radius: no alert could fire, so their pair
is not tested (:meth:`Separation.nearby`, public). An agent checks its own promise locally:
past :data:`OUTSIDE_FRACTION` of the bound (or asking a radius wider than the widest) it
*covers* every partner, so they all test it from that step on, and the servers tell every
agent who covered everybody (one public bit per agent and step), so each covers those in
return from the next step on (:meth:`Separation.outside`). The margin between that fraction
and the whole bound is what the agent's prediction can move in the steps the news takes; an
agent whose news is older widens its own test by what a partner can have drifted since.
A contribution carries parts only for the partners it covers (:class:`Contribution`), and a
server answers each agent only for the partners whose contributions covered it.

Everything here is pure: shares in, shares out, randomness injected.
"""

from __future__ import annotations

import math
from collections.abc import Mapping
from dataclasses import dataclass
from functools import lru_cache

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


#: An agent covers every partner once its predicted positions are this fraction of its bound
#: off its reference's: the rest of the bound is what they can move while its partners learn
#: it (a step; at the accel limit a prediction 1 s ahead moves ~0.3 m a step).
OUTSIDE_FRACTION = 0.5

#: The parts of a contribution about each partner it covers, in wire order: those shared at
#: degree t, then the zero sharings of degree 2t. The agent's own part ``sq`` comes first.
PARTNER_PARTS: dict[str, tuple[int, ...]] = {
    "rho": (),
    "rho_q": (2,),
    "rho_c": (),
    "grant": (),
    "zero_m": (),
    "zero_b": (2,),
}
#: Parts with one value per lookahead.
PER_TAU = frozenset({"rho", "rho_q", "rho_c", "zero_m"})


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
    bound_m:
        How far each agent keeps its predicted positions from its reference's before it
        covers every partner (see the module docstring).
    mask_log_std:
        L, the std of log rho (the alert openings' masks).
    mask_ratio:
        Zero masks' std relative to the product coefficients they hide.
    """

    agents: int
    alert_radius_m: float
    lookahead_s: tuple[float, ...]
    noise_ratio: float
    bound_m: float = 1.0
    mask_log_std: float = 5.0
    mask_ratio: float = 10.0

    def __post_init__(self) -> None:
        if self.agents < 1 or self.alert_radius_m <= 0 or not self.lookahead_s:
            raise SchemeError("separation needs agents >= 1, a positive radius and lookaheads")
        if min(self.lookahead_s) < 0 or self.noise_ratio <= 0 or self.mask_log_std < 0:
            raise SchemeError("lookaheads, noise ratio and mask std must be non-negative")
        if not self.bound_m > 0:
            raise SchemeError(f"bound_m must be positive, got {self.bound_m!r}")

    @property
    def taus(self) -> int:
        """Number of lookaheads T."""
        return len(self.lookahead_s)

    def layout(self, partners: int) -> dict[str, tuple[slice, tuple[int, ...]]]:
        """Where each part of a contribution covering ``partners`` partners sits in a flat
        share: (slice, shape), in wire order (see :data:`PARTNER_PARTS`)."""
        return _layout(self.taus, partners)

    def size(self, partners: int) -> int:
        """Scalars in one share of a contribution covering ``partners`` partners (each word
        of the double-double)."""
        return int(max(where.stop for where, _ in self.layout(partners).values()))

    def part(self, flat: FloatArray, name: str, partners: int) -> FloatArray:
        """The view of part ``name`` in flat contribution shares ``(..., size)``:
        ``(..., *shape)``."""
        where, shape = self.layout(partners)[name]
        return flat[..., where].reshape(*flat.shape[:-1], *shape)

    def output_size(self, partners: int) -> int:
        """Scalars in one agent's separation outputs about ``partners`` partners: ``m``
        (k, T) then bearings (k, 2)."""
        return partners * (self.taus + 2)

    def predicted(self, x: FloatArray, anchor_m: FloatArray) -> FloatArray:
        """(..., T, 2) positions ``p + tau v - anchor`` of state(s) ``x`` (..., 4)."""
        tau = np.asarray(self.lookahead_s)[:, None]
        x = np.asarray(x, dtype=np.float64)
        return np.asarray(x[..., None, :2] + tau * x[..., None, 2:] - anchor_m, dtype=np.float64)

    def nearby(
        self, refs: FloatArray, anchor_m: FloatArray, reach_m: float, drift_m: float = 0.0
    ) -> BoolArray:
        """(N, N) the pairs to test while both agents keep their promise: those whose
        references' predicted positions (``refs`` (N, 4), public) come within ``reach_m``
        (the widest radius any agent asks while it covers only these) plus twice the bound
        at some lookahead. Any other pair is farther apart than any radius asked (the
        triangle inequality), so no alert could fire.

        ``drift_m``: how far off its reference's a partner's prediction may be when that is
        known better than the bound (it kept within :data:`OUTSIDE_FRACTION` of it when last
        heard of, plus what it can have moved since); pairs are tested out to
        ``reach_m + bound + max(bound, drift_m)``."""
        r = self.predicted(refs, anchor_m)  # (N, T, 2)
        gaps = np.linalg.norm(r[:, None] - r[None], axis=-1).min(axis=-1)
        margin = max(2.0 * self.bound_m, self.bound_m + drift_m)
        near = gaps <= max(reach_m, self.alert_radius_m) + margin
        np.fill_diagonal(near, False)
        return np.asarray(near, dtype=bool)

    def outside(self, x: FloatArray, ref: FloatArray, anchor_m: FloatArray) -> bool:
        """Whether an agent at state ``x`` (4,) has left its promise to keep its predicted
        positions near its reference state ``ref``'s: beyond :data:`OUTSIDE_FRACTION` of
        the bound at some lookahead."""
        gap = np.linalg.norm(self.predicted(x, anchor_m) - self.predicted(ref, anchor_m), axis=-1)
        return bool(np.max(gap) > OUTSIDE_FRACTION * self.bound_m)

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


def _shapes(taus: int, partners: int) -> dict[str, tuple[int, ...]]:
    out: dict[str, tuple[int, ...]] = {"sq": (taus,)}
    for name, tail in PARTNER_PARTS.items():
        out[name] = (partners, taus, *tail) if name in PER_TAU else (partners, *tail)
    return out


@lru_cache(maxsize=256)
def _layout(taus: int, partners: int) -> dict[str, tuple[slice, tuple[int, ...]]]:
    out, at = {}, 0
    for name, shape in _shapes(taus, partners).items():
        size = math.prod(shape)
        out[name] = (slice(at, at + size), shape)
        at += size
    return out


@dataclass(frozen=True)
class Contribution:
    """One server's share of one agent's contribution for one step.

    Attributes
    ----------
    words:
        (2, size): the high words, then the low ones, laid out as
        :meth:`Separation.layout` says for the partners covered.
    covers:
        (N,) the partners it is about (never the agent itself).
    """

    words: FloatArray
    covers: BoolArray

    @property
    def partners(self) -> int:
        """How many partners it covers."""
        return int(np.count_nonzero(self.covers))


def _mask(rng: GaussianSource, shape: tuple[int, ...], log_std: float) -> FloatArray:
    g = np.clip(rng.normal(shape), -MASK_CLIP, MASK_CLIP)
    return np.asarray(np.exp(log_std * g), dtype=np.float64)


def contribution(
    sep: Separation,
    index: int,
    x: FloatArray,
    anchor_m: FloatArray,
    grants: BoolArray,
    covers: BoolArray,
    scheme: Scheme,
    rng: GaussianSource,
    radius_m: float | None = None,
) -> DoubleDouble:
    """Agent ``index``'s separation shares for one step, about the partners it covers.

    Parameters
    ----------
    x:
        The agent's true state (px, py, vx, vy), m and m/s.
    anchor_m:
        The public anchor (2,) of this step.
    grants:
        (N,) which partners may have a bearing this step (this agent's alerts of last step).
    covers:
        (N,) the partners to be tested against this agent (not itself; see the module
        docstring for which).
    radius_m:
        The radius the partners' alerts test this agent against (default
        ``sep.alert_radius_m``). Since a partner's alert grants this agent its bearing, an
        agent that needs longer to stop (a fast one) asks with a larger radius to get its
        bearings earlier; the partner learns only the alert bit, not the radius.

    Returns
    -------
    The shares, ``(n, size)`` each word, laid out as :meth:`Separation.layout` says for the
    partners covered, in increasing order.

    Raises
    ------
    SchemeError
        If the radius is below R, or ``covers`` is not (N,) or covers the agent itself.
    """
    t, ratio = sep.taus, sep.noise_ratio
    radius = sep.alert_radius_m if radius_m is None else radius_m
    if not np.isfinite(radius) or radius < sep.alert_radius_m:
        raise SchemeError(f"radius_m must be at least {sep.alert_radius_m!r}, got {radius!r}")
    covers = np.asarray(covers, dtype=bool)
    if covers.shape != (sep.agents,) or covers[index]:
        raise SchemeError(f"covers must be ({sep.agents},) without agent {index} itself")
    partners = np.flatnonzero(covers)
    k = len(partners)
    q = sep.predicted(x, anchor_m)  # (T, 2)
    sq = np.sum(q**2, axis=1)
    rho = _mask(rng, (k, t), sep.mask_log_std)
    bearing_scale = _mask(rng, (k,), BEARING_LOG_STD)
    grant = np.where(np.asarray(grants, dtype=bool)[partners], bearing_scale, 0.0)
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
    """One server's output shares for one agent about the partners whose contributions
    covered it (``partners``, (N,) bool), in increasing order: ``m`` (k, T) and ``bearing``
    (k, 2), double-doubles with their low parts ``m_lo`` and ``bearing_lo``."""

    m: FloatArray
    m_lo: FloatArray
    bearing: FloatArray
    bearing_lo: FloatArray
    partners: BoolArray

    @classmethod
    def empty(cls, agents: int, taus: int) -> PairShares:
        """Shares about nobody: what a server sends an agent it has no outputs for."""
        m, bearing = np.zeros((0, taus)), np.zeros((0, 2))
        return cls(m, m.copy(), bearing, bearing.copy(), np.zeros(agents, dtype=bool))


def outside_agents(sep: Separation, parts: Mapping[int, Contribution]) -> BoolArray:
    """(N,) the agents whose contributions cover every partner: those that have left their
    promise (or, harmlessly, are near every partner), whom every agent covers in return."""
    out = np.zeros(sep.agents, dtype=bool)
    for j, c in parts.items():
        out[j] = c.partners == sep.agents - 1
    return out


def server_outputs(
    sep: Separation,
    states: DoubleDouble,
    origins: FloatArray,
    parts: Mapping[int, Contribution],
    anchor_m: FloatArray,
) -> dict[int, PairShares]:
    """This server's separation output shares, for every agent with a fresh contribution,
    about each partner whose contribution covers it.

    Every product and sum is formed without rounding loss (double-double), so honest output
    shares lie on one degree-2t polynomial to ~eps^2 and the agents check them at
    :data:`protocol.decoding.EXACT`: a wrong share cannot hide in float64's rounding. The
    work is one row per covered pair.

    Parameters
    ----------
    states:
        (N, 4) this server's double-double shares of the agents' states relative to
        ``origins``.
    origins:
        (N, 4) the step's public origins.
    parts:
        Agent -> this server's share of its contribution. Only these agents take part: an
        agent without one gets no outputs, and nobody gets outputs about it.
    anchor_m:
        The public anchor (2,).
    """
    n, taus = sep.agents, sep.taus
    present = sorted(parts)
    own_sq = np.zeros((2, n, taus))
    rows_i: list[NDArray[np.intp]] = []
    rows_j: list[NDArray[np.intp]] = []
    slabs: dict[str, list[FloatArray]] = {name: [] for name in PARTNER_PARTS}
    for j in present:
        words, covered = parts[j].words, np.flatnonzero(parts[j].covers)
        k = len(covered)
        own_sq[:, j] = sep.part(words, "sq", k)
        keep = np.isin(covered, present)  # outputs go to agents that contributed
        rows_i.append(covered[keep])
        rows_j.append(np.full(int(keep.sum()), j))
        for name in PARTNER_PARTS:
            slabs[name].append(sep.part(words, name, k)[:, keep])
    i_of = np.concatenate(rows_i) if present else np.zeros(0, dtype=np.intp)
    j_of = np.concatenate(rows_j) if present else np.zeros(0, dtype=np.intp)
    if len(i_of) == 0:  # nobody covers anybody who contributed
        return {i: PairShares.empty(n, taus) for i in present}
    # row p: agent i_of[p]'s output about partner j_of[p]
    about = {name: np.concatenate(slab, axis=1) for name, slab in slabs.items()}

    def pair(name: str) -> DoubleDouble:  # (P, ...) partner j's part about agent i
        return about[name][0], about[name][1]

    q_hi, q_lo = sep.predicted_shares(*states, origins, anchor_m)  # (N, T, 2)
    mine_hi, mine_lo = q_hi[i_of], q_lo[i_of]  # (P, T, 2)
    rho_q = pair("rho_q")
    cross = [
        -2.0 * term
        for c in range(2)
        for term in _product(
            (mine_hi[..., c], mine_lo[..., c]), (rho_q[0][..., c], rho_q[1][..., c])
        )
    ]
    m_terms = [
        *_product(pair("rho"), (own_sq[0][i_of], own_sq[1][i_of])),
        *cross,
        *pair("rho_c"),
        *pair("zero_m"),
    ]
    m_hi, m_lo = sum_rows(np.stack(np.broadcast_arrays(*m_terms), axis=-1))  # (P, T)
    apart = sum_rows(
        np.stack([q_hi[j_of, 0], q_lo[j_of, 0], -mine_hi[:, 0], -mine_lo[:, 0]], axis=-1)
    )  # (P, 2): q_j - q_i now
    grant = tuple(g[:, None] for g in pair("grant"))
    b_hi, b_lo = sum_rows(
        np.stack(
            np.broadcast_arrays(*_product((grant[0], grant[1]), apart), *pair("zero_b")),
            axis=-1,
        )
    )
    out = {}
    for i in present:
        rows = i_of == i  # partners in increasing order: rows were gathered partner by partner
        partners = np.zeros(n, dtype=bool)
        partners[j_of[rows]] = True
        out[i] = PairShares(m_hi[rows], m_lo[rows], b_hi[rows], b_lo[rows], partners)
    return out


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
    granted: BoolArray,
    scheme: Scheme,
) -> Reading:
    """Agent ``index``'s alerts and bearings from the servers' output shares, all about the
    same partners (``PairShares.partners``).

    ``granted`` marks the partners whose bearing was granted (this agent's alerts of the
    previous step, which the partner shares).

    Raises
    ------
    ReconstructionError
        Fewer than 2t + 2 shares (nothing to check them with), more wrong ones than can be
        corrected, or shares that overflow.
    SchemeError
        If the shares are not all about the same partners, or are about the agent itself.
    """
    if not shares:
        raise SchemeError("no separation shares to read")
    first = next(iter(shares.values())).partners
    if any(not np.array_equal(s.partners, first) for s in shares.values()):
        raise SchemeError("the separation shares are about different partners")
    if first.shape != (sep.agents,) or first[index]:
        raise SchemeError(f"separation shares must be about ({sep.agents},) partners, not {index}")
    stacked = {
        p: (
            np.concatenate([s.m.ravel(), s.bearing.ravel()]),
            np.concatenate([s.m_lo.ravel(), s.bearing_lo.ravel()]),
        )
        for p, s in shares.items()
    }
    n, t = sep.agents, sep.taus
    partners = np.flatnonzero(first)
    k = len(partners)
    alerts = np.zeros(n, dtype=bool)
    bearings = np.zeros((n, 2))
    if k == 0:
        return Reading(alerts, bearings, ())
    decoded = decode_output(stacked, scheme, degree=2 * scheme.threshold, bound=EXACT)
    m = decoded.value[: k * t].reshape(k, t)
    raw = decoded.value[k * t : k * (t + 2)].reshape(k, 2)
    alerts[partners] = np.any(m < 0.0, axis=1)
    norms = np.linalg.norm(raw, axis=1)
    use = np.asarray(granted, dtype=bool)[partners] & (norms > BEARING_FLOOR)
    bearings[partners[use]] = raw[use] / norms[use, None]
    return Reading(alerts, bearings, decoded.wrong)


def quorum(scheme: Scheme) -> int:
    """Shares an agent needs to read its separation outputs: the degree-2t sharing's
    2t + 1, and one more, so that every share is checked against the others."""
    return 2 * scheme.threshold + 2
