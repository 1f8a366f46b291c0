"""Formation control: the plaintext finite-horizon LQR (the oracle) and its secure programs.

The joint system stacks N agents' 2-D double integrators, state ``x_i = (px, py, vx, vy)``
and input ``u_i = (ax, ay)``. The stage cost ``1/2 ||x - x_ref||_Q^2 + 1/2 ||u||_R^2`` couples
the agents through the shape term ``w_s sum_(i,j) ||(p_i - p_j) - (r_i - r_j)||^2`` over
neighbour pairs, which equals ``w_s e_p^T (L kron I_2) e_p`` for the tracking error e and the
neighbour graph's Laplacian L. Terminal weight ``P_f``.

Backward recursion (the paper's §3, corrected), for k = Np-1 .. 0::

    M_k = R + B^T P_{k+1} B
    K_k = M_k^{-1} B^T P_{k+1} A
    P_k = Q + A^T P_{k+1} A - A^T P_{k+1} B K_k
    q_k = (A - B K_k)^T q_{k+1} - Q r_k,      P_Np = P_f,  q_Np = -P_f r_Np
    u_0 = -K_0 x_0 - M_0^{-1} B^T q_1

Because q is linear in the references, ``u_0 = G @ [x_0; r_1; ...; r_Np]`` with a gain matrix
G that does not depend on the state: it can be computed once on shares and reused each step
(``cached``) or recomputed every step (``per-step``).

The recursion is the plaintext oracle (:func:`gain_matrix`). On shares G is computed from the
same problem written over the stacked inputs (:class:`Condensed`): its only sequential depth
is the powers of A (by doubling) and one masked solve, ~20 rounds where the recursion needs
Np stages of Newton inversions (~200).
"""

from __future__ import annotations

from collections.abc import Generator, Mapping, Sequence
from dataclasses import dataclass
from typing import Any

import numpy as np
from numpy.typing import NDArray

from swarmshare.protocol.arithmetic import SUMMED_TOLERANCE, Context, flush_checks, reshare_exact
from swarmshare.protocol.errors import SchemeError
from swarmshare.protocol.exact import (
    DoubleDouble,
    affine_dd,
    as_dd,
    each_part,
    scale_dd,
    share_dd,
    sum_dd,
)
from swarmshare.protocol.multiplication import masked_solve, multiply
from swarmshare.protocol.rng import GaussianSource
from swarmshare.protocol.rounds import Exchange, Received
from swarmshare.protocol.sharing import Scheme

FloatArray = NDArray[np.float64]
STATE = 4  # px, py, vx, vy
INPUT = 2  # ax, ay


@dataclass(frozen=True)
class Formation:
    """Public description of the formation-control problem.

    Attributes
    ----------
    agents:
        Number of agents N.
    dt_s:
        Sampling interval.
    horizon:
        Prediction horizon Np (steps).
    position_weight:
        Tracking weight on each agent's position error.
    shape_weight:
        Weight of the neighbour shape term.
    effort_weight:
        Weight of the control effort (R = effort_weight * I).
    neighbours:
        Undirected neighbour pairs; ``None`` means a ring.
    plan_steps:
        D: the servers answer each step with the first D inputs of the plan (u_0 .. u_{D-1}
        of the receding-horizon loop from that step's state), so that an answer up to D - 1
        steps late is still a control for the step at hand (see :func:`plan_matrix`).
    """

    agents: int
    dt_s: float = 0.1
    horizon: int = 10
    position_weight: float = 10.0
    shape_weight: float = 5.0
    effort_weight: float = 0.1
    neighbours: tuple[tuple[int, int], ...] | None = None
    plan_steps: int = 1

    def __post_init__(self) -> None:
        if self.agents < 1 or self.horizon < 1 or self.dt_s <= 0 or self.plan_steps < 1:
            raise SchemeError(
                "formation needs agents >= 1, horizon >= 1, plan_steps >= 1 and dt_s > 0"
            )
        if self.effort_weight <= 0:
            raise SchemeError("effort_weight must be positive (R must be positive definite)")

    def pairs(self) -> tuple[tuple[int, int], ...]:
        """Neighbour pairs (a ring when none were given)."""
        if self.neighbours is not None:
            return self.neighbours
        n = self.agents
        if n < 2:
            return ()
        ring = {tuple(sorted((i, (i + 1) % n))) for i in range(n)}
        return tuple(sorted((a, b) for a, b in ring))


@dataclass(frozen=True)
class Model:
    """The LQR data: joint dynamics and weights (secret in ``model`` privacy)."""

    a: FloatArray
    b: FloatArray
    q: FloatArray
    r: FloatArray
    pf: FloatArray


def joint_model(blocks: Mapping[int, Mapping[str, FloatArray]], owner: int) -> Model:
    """The joint model from each agent's block (``a`` and ``b``; the ``owner``'s also the
    joint ``q``, ``r`` and ``pf``): block-diagonal dynamics, a structure that is public.
    Linear, so it assembles shares as well as values."""
    n = len(blocks)
    a = np.zeros((STATE * n, STATE * n))
    b = np.zeros((STATE * n, INPUT * n))
    for i, parts in blocks.items():
        a[STATE * i : STATE * (i + 1), STATE * i : STATE * (i + 1)] = parts["a"]
        b[STATE * i : STATE * (i + 1), INPUT * i : INPUT * (i + 1)] = parts["b"]
    weights = blocks[owner]
    return Model(a, b, weights["q"], weights["r"], weights["pf"])


def agent_dynamics(dt_s: float) -> tuple[FloatArray, FloatArray]:
    """Zero-order-hold 2-D double integrator: ``A (4, 4)``, ``B (4, 2)``."""
    eye = np.eye(2)
    a = np.block([[eye, dt_s * eye], [np.zeros((2, 2)), eye]])
    b = np.vstack([0.5 * dt_s**2 * eye, dt_s * eye])
    return a, b


def formation_model(f: Formation) -> Model:
    """Joint A, B and the coupled weights Q, R, P_f of ``f``."""
    a_i, b_i = agent_dynamics(f.dt_s)
    n = f.agents
    a = np.kron(np.eye(n), a_i).astype(np.float64)
    b = np.kron(np.eye(n), b_i).astype(np.float64)
    laplacian = np.zeros((n, n))
    for i, j in f.pairs():
        laplacian[[i, j], [i, j]] += 1.0
        laplacian[i, j] -= 1.0
        laplacian[j, i] -= 1.0
    pos = np.diag([1.0, 1.0, 0.0, 0.0])
    q = np.kron(f.position_weight * np.eye(n) + f.shape_weight * laplacian, pos).astype(np.float64)
    r: FloatArray = f.effort_weight * np.eye(INPUT * n)
    return Model(a, b, q, r, q.copy())


def lqr_control(model: Model, x0: FloatArray, refs: FloatArray) -> FloatArray:
    """The oracle: first input of the finite-horizon LQR by direct recursion.

    Parameters
    ----------
    x0:
        Joint state, shape (4N,).
    refs:
        References r_0 .. r_Np, shape (Np + 1, 4N) (r_0 is unused by u_0 but part of the cost).

    Returns
    -------
    u_0, shape (2N,), in m/s^2.
    """
    horizon = refs.shape[0] - 1
    a, b, q, r = model.a, model.b, model.q, model.r
    p = model.pf
    qv = -model.pf @ refs[horizon]
    for k in range(horizon - 1, -1, -1):
        m = r + b.T @ p @ b
        k_gain = np.linalg.solve(m, b.T @ p @ a)
        feed = np.linalg.solve(m, b.T @ qv)
        if k == 0:
            return -k_gain @ x0 - feed
        p, qv = q + a.T @ p @ a - a.T @ p @ b @ k_gain, (a - b @ k_gain).T @ qv - q @ refs[k]
    raise SchemeError("horizon must be at least 1")


def gain_matrix(model: Model, horizon: int) -> FloatArray:
    """G with ``u_0 = G @ [x_0; r_1; ...; r_Np]``, shape (2N, 4N (Np + 1)), in plaintext."""
    a, b, q, r = model.a, model.b, model.q, model.r
    p = model.pf
    k_gains: list[FloatArray] = []
    m_inv: list[FloatArray] = []
    for _ in range(horizon):
        m = r + b.T @ p @ b
        inv = np.linalg.inv(m).astype(np.float64)
        k_gain = inv @ b.T @ p @ a
        k_gains.insert(0, k_gain)
        m_inv.insert(0, inv)
        p = q + a.T @ p @ a - a.T @ p @ b @ k_gain
    h = m_inv[0] @ b.T
    blocks = [-k_gains[0]]
    for k in range(1, horizon + 1):
        blocks.append(h @ (model.pf if k == horizon else q))
        if k < horizon:
            h = h @ (a - b @ k_gains[k]).T
    return np.hstack(blocks)


def stack_inputs(x0: FloatArray, refs: FloatArray) -> FloatArray:
    """``[x_0; r_1; ...; r_L]`` for :func:`gain_matrix` (refs of shape (Np + 1, 4N)) or
    :func:`plan_matrix` (refs of shape (Np + D, 4N))."""
    return np.concatenate([x0, refs[1:].reshape(-1)])


def plan_matrix(model: Model, horizon: int, steps: int) -> FloatArray:
    """The plan gain: ``[u_0; ...; u_{D-1}] = plan @ [x_0; r_1; ...; r_{Np+D-1}]``, shape
    (2N D, 4N (Np + D)), where ``u_j = G [x_j; r_{j+1}; ...; r_{j+Np}]`` and
    ``x_{j+1} = A x_j + B u_j``: the inputs the receding-horizon loop would apply over the
    next D steps if the model held. ``steps = 1`` is G itself.
    """
    gain = gain_matrix(model, horizon)
    state = model.a.shape[0]
    # x_j = s_j @ [x_0; r_1; ...]: x_0 selects itself
    s_j = np.hstack([np.eye(state), np.zeros((state, state * (horizon + steps - 1)))])
    rows = []
    for j in range(steps):
        g_j = gain[:, :state] @ s_j + plan_feed(gain[:, state:], state, j, steps)
        rows.append(g_j)
        s_j = model.a @ s_j + model.b @ g_j
    return np.vstack(rows)


def embed_plan(gain: FloatArray, members: Sequence[int], agents: int) -> FloatArray:
    """The plan gain of the team ``members`` (agents of a team of ``agents``) as the whole
    team's: their rows and columns where the team's have them, zeros for the others (whose
    states then enter no control and who get none). Linear, so it applies to shares too."""
    m = len(members)
    steps, blocks = gain.shape[0] // (INPUT * m), gain.shape[1] // (STATE * m)
    at = np.asarray(members, dtype=np.intp)

    def index(width: int, count: int) -> NDArray[np.intp]:
        return (
            np.arange(count)[:, None, None] * width * agents
            + width * at[None, :, None]
            + np.arange(width)[None, None, :]
        ).ravel()

    out = np.zeros((INPUT * agents * steps, STATE * agents * blocks))
    out[np.ix_(index(INPUT, steps), index(STATE, blocks))] = gain
    return out


def plan_feed(feed: FloatArray, state: int, j: int, steps: int) -> FloatArray:
    """Reference columns for r_1..r_Np (such as G's) moved to those of r_{j+1}..r_{j+Np} of
    the plan input ``[x; r_1; ...; r_{Np+D-1}]``. Linear, so it applies to shares too."""
    out = np.zeros((feed.shape[0], state * steps + feed.shape[1]))
    out[:, state * (j + 1) : state * (j + 1) + feed.shape[1]] = feed
    return out


def origin(refs0: FloatArray) -> FloatArray:
    """Per-agent origin of the relative coordinates: the reference positions, no velocity.

    The controller is invariant to shifting an agent's position and all its references by
    the same vector (the cost sees only tracking errors; the dynamics carry a constant
    shift). Working relative to the current reference keeps the operands small, so the
    secure gains' rounding error is not multiplied by positions of tens of metres.
    ``refs0`` is the joint reference at the current step, shape (4N,).
    """
    shift = np.array(refs0, dtype=np.float64).reshape(-1, STATE)
    shift[:, 2:] = 0.0
    return shift.reshape(-1)


# -- on shares ---------------------------------------------------------------------------


#: Names of the quantities whose public magnitude sets mask and re-sharing noise.
SCALE_NAMES = (
    "a",
    "b",
    "q",
    "r",
    "apow",
    "drive",
    "gamma",
    "y",
    "psi",
    "hess",
    "rhs",
    "hinv",
    "g",
    "plan_phi",
    "plan_l",
    "plan_m",
)


@dataclass(frozen=True)
class Scales:
    """Public magnitudes (RMS of the entries) of every quantity in the secure gain computation.

    They set the noise of masks and re-sharings, so they are the prior scale against which
    leakage is counted; they are public knowledge about magnitudes, not secrets. Take them
    from the public nominal mission with :meth:`nominal`.
    """

    rms: tuple[tuple[str, float], ...]

    def __post_init__(self) -> None:
        names = {name for name, _ in self.rms}
        if names != set(SCALE_NAMES) or any(v <= 0 for _, v in self.rms):
            raise SchemeError(f"scales need a positive value for each of {SCALE_NAMES}")

    def __getitem__(self, name: str) -> float:
        return dict(self.rms)[name]

    @classmethod
    def nominal(cls, formation: Formation) -> Scales:
        """Magnitudes seen when the computation runs on the public nominal ``formation``."""
        model = formation_model(formation)
        seen = _magnitudes(model, formation.horizon, formation.plan_steps)
        return cls(tuple(sorted(seen.items())))

    def model_sigma(self, name: str, share_ratio: float) -> float:
        """Coefficient std for sharing model matrix ``name`` (a, b, q, r, pf; P_f is Q-sized)."""
        return share_ratio * self["q" if name == "pf" else name]


@dataclass(frozen=True)
class Condensed:
    """The finite-horizon problem over the stacked inputs ``U = [u_0; ...; u_{Np-1}]``.

    The predicted states are ``X = [x_1; ...; x_Np] = Phi x_0 + Gamma U`` (``Phi`` stacks
    ``A^k``, ``Gamma`` the ``A^m B``), the weights ``Qbar = diag(Q, ..., Q, P_f)`` and
    ``Rbar = diag(R, ...)``. With ``Y = Qbar Gamma`` and ``Psi = Qbar Phi`` the cost is
    ``U' H U + 2 U' (F x_0 - Y' Rf) + const`` for the references ``Rf = [r_1; ...; r_Np]``,
    where ``H = Gamma' Y + Rbar`` and ``F = Gamma' Psi``; so ``U* = H^-1 [-F | Y'] [x_0; Rf]``
    and G is its first block row. The plaintext mirror of :func:`secure_gains`, for the
    scales and the tests.
    """

    powers: list[FloatArray]  # A^1 .. A^Np
    drives: list[FloatArray]  # A^0 B .. A^(Np-1) B
    gamma: FloatArray
    y: FloatArray
    psi: FloatArray
    hess: FloatArray
    rhs: FloatArray  # [-F | Y']

    @classmethod
    def of(cls, model: Model, horizon: int) -> Condensed:
        a, b = model.a, model.b
        powers, drives = [a], [b]
        for _ in range(horizon - 1):
            powers.append(a @ powers[-1])
            drives.append(a @ drives[-1])
        weight = [model.q] * (horizon - 1) + [model.pf]
        gamma = stack_drives(drives, horizon)
        y = stack_drives(
            [model.q @ d for d in drives[:-1]], horizon, last=[model.pf @ d for d in drives]
        )
        psi = np.vstack([weight[k] @ powers[k] for k in range(horizon)])
        hess = gamma.T @ y + np.kron(np.eye(horizon), model.r)
        rhs = np.hstack([-(gamma.T @ psi), y.T])
        return cls(powers, drives, gamma, y, psi, hess, rhs)


def stack_drives(
    drives: list[FloatArray], horizon: int, *, last: list[FloatArray] | None = None
) -> FloatArray:
    """The block lower-triangular ``(nx Np, nu Np)`` matrix whose block (k, j), k >= j, is
    ``drives[k - j]`` (``Gamma`` from the ``A^m B``; ``Y = Qbar Gamma`` from the ``Q A^m B``,
    its last block row from ``last``, the ``P_f A^m B``). Linear: it applies to shares."""
    nx, nu = (last or drives)[0].shape
    out = np.zeros((nx * horizon, nu * horizon))
    for k in range(horizon):
        source = last if last is not None and k == horizon - 1 else drives
        for j in range(k + 1):
            out[k * nx : (k + 1) * nx, j * nu : (j + 1) * nu] = source[k - j]
    return out


def _magnitudes(model: Model, horizon: int, steps: int) -> dict[str, float]:
    """RMS of each quantity of :func:`secure_gains` and :func:`secure_plan` (of ``steps``),
    in plaintext; families (the powers of A, ...) by their largest member."""
    c = Condensed.of(model, horizon)
    gain = gain_matrix(model, horizon)
    state = model.a.shape[0]
    seen = {
        "a": _rms(model.a),
        "b": _rms(model.b),
        "q": _rms(model.q),
        "r": _rms(model.r),
        "apow": max(_rms(p) for p in c.powers),
        "drive": max(_rms(d) for d in c.drives),
        "gamma": _rms(c.gamma),
        "y": _rms(c.y),
        "psi": _rms(c.psi),
        "hess": _rms(c.hess),
        "rhs": _rms(c.rhs),
        "hinv": _rms(np.linalg.inv(c.hess)),
        "g": _rms(gain),
    }
    phi = model.a + model.b @ gain[:, :state]
    seen["plan_phi"] = _rms(phi)
    ell, ells = gain[:, :state], []
    for _ in range(steps):
        ells.append(ell)
        ell = ell @ phi
    seen["plan_l"] = max(_rms(e) for e in ells)
    seen["plan_m"] = max(_rms(e @ model.b) for e in ells)
    return seen


def _rms(x: NDArray[Any]) -> float:
    return float(np.sqrt(np.mean(np.square(x))))


@dataclass(frozen=True)
class SharedModel:
    """A server's shares of the LQR data (``model`` privacy), as double-doubles: the agents
    deal them so (:func:`share_model`), and every product on them keeps them on one
    polynomial to ~eps^2, so what the gain computation opens can be checked at that
    precision."""

    a: DoubleDouble
    b: DoubleDouble
    q: DoubleDouble
    r: DoubleDouble
    pf: DoubleDouble

    @classmethod
    def joint(cls, blocks: Mapping[int, Mapping[str, DoubleDouble]], owner: int) -> SharedModel:
        """:func:`joint_model` of each agent's shares, high and low parts alike."""
        hi, lo = (
            joint_model({i: {k: v[part] for k, v in b.items()} for i, b in blocks.items()}, owner)
            for part in (0, 1)
        )
        return cls(*((getattr(hi, k), getattr(lo, k)) for k in MODEL_FIELDS))

    @classmethod
    def public(cls, model: Model) -> SharedModel:
        """``model`` itself, as a single server's shares (the dry run that counts triples)."""
        return cls(*(as_dd(getattr(model, k)) for k in MODEL_FIELDS))


#: The fields of :class:`Model`, in order.
MODEL_FIELDS = ("a", "b", "q", "r", "pf")


def share_model(
    parts: Mapping[str, FloatArray],
    scheme: Scheme,
    rng: GaussianSource,
    scales: Scales,
    share_ratio: float,
) -> dict[str, DoubleDouble]:
    """Double-double Shamir shares of model matrices (by name: a, b, q, r, pf), the noise
    of each sized by :meth:`Scales.model_sigma`; ``(n, *shape)`` each."""
    return {
        name: share_dd(value, scheme, rng, sigma=scales.model_sigma(name, share_ratio))
        for name, value in parts.items()
    }


def secure_gains(
    ctx: Context,
    protocol: str,
    model: SharedModel,
    horizon: int,
    scales: Scales,
    inverse: DoubleDouble | None = None,
) -> Generator[Exchange, Received, tuple[DoubleDouble, DoubleDouble]]:
    """This server's share of G (see :func:`gain_matrix`) computed on shared A, B, Q, R, P_f,
    in the condensed form (:class:`Condensed`): ``ceil(log2 Np) + 16`` rounds; and its share
    of the inverse Hessian the solve refined.

    The powers ``A^k`` and ``A^m B`` come by repeated doubling (each round multiplies the
    highest power so far by all the lower ones); one round weights them by Q and P_f; one
    forms H and F; :func:`protocol.multiplication.masked_solve` gives the first block row of
    ``H^-1 [-F | Y']``. ``model`` holds this server's *shares*; every value is a
    double-double. ``inverse``: that inverse from an earlier computation on the same model
    (H is the same): the solve then refines it, with no random deal and nothing opened
    (``ceil(log2 Np) + 5`` rounds).
    """
    s = scales
    a, b = model.a, model.b
    q, pf = (scale_dd(0.5, sum_dd(m, each_part(np.transpose, m))) for m in (model.q, model.pf))
    nu = b[0].shape[1]
    powers, drives = [a], [b]
    while len(powers) < horizon:
        top, new = powers[-1], range(min(len(powers), horizon - len(powers)))
        pairs = {f"a{k}": (top, powers[k]) for k in new}
        pairs |= {f"d{k}": (top, drives[k]) for k in new}
        got = yield from multiply(
            ctx,
            protocol,
            pairs,
            {name: (s["apow"], s["apow"] if name[0] == "a" else s["drive"]) for name in pairs},
        )
        powers += [got[f"a{k}"] for k in new]
        drives += [got[f"d{k}"] for k in new]
    weighted = {f"qd{m}": (q, drives[m]) for m in range(horizon - 1)}
    weighted |= {f"pd{m}": (pf, drives[m]) for m in range(horizon)}
    weighted |= {f"qa{k}": (q, powers[k]) for k in range(horizon - 1)}
    weighted["pa"] = (pf, powers[-1])
    got = yield from multiply(
        ctx,
        protocol,
        weighted,
        {name: (s["q"], s["drive"] if name[1] == "d" else s["apow"]) for name in weighted},
    )
    qdrives = [got[f"qd{m}"] for m in range(horizon - 1)]
    pdrives = [got[f"pd{m}"] for m in range(horizon)]
    gamma = each_part(lambda *d: stack_drives(list(d), horizon), *drives)
    y = each_part(
        lambda *d: stack_drives(list(d[: horizon - 1]), horizon, last=list(d[horizon - 1 :])),
        *qdrives,
        *pdrives,
    )
    psi = each_part(
        lambda *p: np.vstack(p), *(got[f"qa{k}"] for k in range(horizon - 1)), got["pa"]
    )
    gamma_t = each_part(np.transpose, gamma)
    got = yield from multiply(
        ctx,
        protocol,
        {"h": (gamma_t, y), "f": (gamma_t, psi)},
        {"h": (s["gamma"], s["y"]), "f": (s["gamma"], s["psi"])},
    )
    hess = sum_dd(
        got["h"], each_part(lambda r: np.kron(np.eye(horizon), r).astype(np.float64), model.r)
    )
    hess = scale_dd(0.5, sum_dd(hess, each_part(np.transpose, hess)))
    rhs = each_part(lambda f, y_t: np.hstack([-f, y_t]), got["f"], each_part(np.transpose, y))
    return (
        yield from masked_solve(
            ctx,
            hess,
            rhs,
            rows=nu,
            matrix_scale=s["hess"],
            rhs_scale=s["rhs"],
            inverse_scale=s["hinv"],
            inverse=inverse,
        )
    )


def secure_plan(
    ctx: Context,
    protocol: str,
    model: SharedModel,
    gain: DoubleDouble,
    steps: int,
    scales: Scales,
) -> Generator[Exchange, Received, DoubleDouble]:
    """This server's share of the plan gain (see :func:`plan_matrix`) from its shares of the
    model and of ``G = [G_x | G_r]``; with ``steps = 1`` it is G, no round.

    Unrolled, ``u_j = L_j x + sum_{m<j} M_{j-1-m} G_r r_{m+1..m+Np} + G_r r_{j+1..j+Np}`` with
    the closed loop ``Phi = A + B G_x``, ``L_j = G_x Phi^j`` and ``M_i = L_i B``: the large
    products are only the D - 1 ``M_i G_r`` (2N x 2N by 2N x 4N Np), the rest are small, in
    D + 1 rounds.
    """
    state = model.a[0].shape[0]
    g_x = each_part(lambda g: g[:, :state], gain)
    g_r = each_part(lambda g: g[:, state:], gain)
    if steps == 1:
        return gain
    s = scales
    closed = yield from multiply(ctx, protocol, {"bg": (model.b, g_x)}, {"bg": (s["b"], s["g"])})
    phi = sum_dd(model.a, closed["bg"])
    ells, ems = [g_x], []
    for i in range(steps - 1):
        got = yield from multiply(
            ctx,
            protocol,
            {"m": (ells[i], model.b), "l": (ells[i], phi)},
            {"m": (s["plan_l"], s["b"]), "l": (s["plan_l"], s["plan_phi"])},
        )
        ems.append(got["m"])
        ells.append(got["l"])
    feeds = yield from multiply(
        ctx,
        protocol,
        {str(i): (m, g_r) for i, m in enumerate(ems)},
        {str(i): (s["plan_m"], s["g"]) for i in range(len(ems))},
    )
    width = state * steps + g_r[0].shape[1]
    rows = []
    for j in range(steps):
        terms = [each_part(lambda g, j=j: plan_feed(g, state, j, steps), g_r)]
        terms.append(each_part(lambda ell: np.pad(ell, ((0, 0), (0, width - state))), ells[j]))
        for m in range(j):
            feed = feeds[str(j - 1 - m)]
            terms.append(each_part(lambda f, m=m: plan_feed(f, state, m, steps), feed))
        rows.append(sum_dd(*terms))
    return each_part(lambda *r: np.vstack(r), *rows)


#: The per-step schedule solves cold (a masked solve: a random deal and one opening) at the
#: steps that are multiples of this, and at the steps between refines that solve's inverse
#: (:func:`secure_gains`; the model does not change during a mission): a server whose cold
#: solve failed sits out until the next one, which every server reaches at the same step.
COLD_EVERY_STEPS = 10


def cold_step(step: int) -> int:
    """The step whose cold solve a per-step computation at ``step`` refines (``step`` itself
    when it is a cold one)."""
    return step - step % COLD_EVERY_STEPS


def cold_solves(steps: int) -> int:
    """How many of steps ``0 .. steps - 1`` solve cold (:func:`cold_step`)."""
    return -(-steps // COLD_EVERY_STEPS)


@dataclass(frozen=True)
class GainShares:
    """What one gain computation leaves a server: its share of the plan gain, and of the
    inverse Hessian it was solved with (which the per-step schedule gives the next
    computation on the same model, see :func:`secure_gains`)."""

    plan: DoubleDouble
    inverse: DoubleDouble


def secure_plan_gains(
    ctx: Context,
    protocol: str,
    model: SharedModel,
    horizon: int,
    steps: int,
    scales: Scales,
    inverse: DoubleDouble | None = None,
) -> Generator[Exchange, Received, GainShares]:
    """:func:`secure_gains` (from ``inverse``, if given) then :func:`secure_plan`: this
    server's share of the plan gain, made exactly consistent.

    The computation's shares lie on one polynomial to ~eps^2 of their size already (every
    value a double-double), but a final re-sharing gives the agents a sharing with fresh
    randomness that no multiplication protocol's internals shape (an output share is such a
    share times a state share a hundred thousand times the state, so only a sharing this
    exact lets the agents check outputs as tightly as with a public gain).
    """
    ctx.checks = []  # a failed program's checks are no longer anybody's
    gain, inverse = yield from secure_gains(ctx, protocol, model, horizon, scales, inverse)
    plan = yield from secure_plan(ctx, protocol, model, gain, steps, scales)
    exact = yield from reshare_exact(
        ctx,
        {"plan": plan},
        {"plan": scales["g"]},
        degree=ctx.t,
        tolerance=SUMMED_TOLERANCE,
    )
    yield from flush_checks(ctx)
    return GainShares(exact["plan"], inverse)


def output_shares(
    gain: FloatArray | DoubleDouble,
    x_share: DoubleDouble,
    refs: FloatArray,
    *,
    zero_mask: DoubleDouble | None = None,
) -> DoubleDouble:
    """This server's share of u_0 = G [x_0; r_1..r_Np] for the agents (local, no round).

    ``gain`` is G itself (``state`` privacy: public, float64) or this server's share of it
    (``model``: a double-double, exactly consistent, see :func:`secure_plan_gains`);
    ``x_share`` is the state share as a double-double (hi, lo). With a public G the result
    is a degree-t share. With a shared G it is the local product of two degree-t shares, a
    degree-2t share that the agents reconstruct directly from 2t+1 or more shares;
    ``zero_mask`` (a degree-2t sharing of zero, a double-double) re-randomises its higher
    coefficients so they reveal nothing about the operands. Every product and sum is exact
    (:mod:`protocol.exact`), returned as a double-double, because the control is a small
    difference of large terms: the shares lie on one polynomial to ~1e-32 of their size,
    and :mod:`protocol.decoding` checks them at that precision.
    """
    x_hi, x_lo = x_share
    n = x_hi.shape[0]
    masks = () if zero_mask is None else zero_mask
    if isinstance(gain, tuple):
        # a shared G: its reference columns times the public references are shares too
        feed = refs[1:].reshape(-1)
        full_hi, full_lo = np.concatenate([x_hi, feed]), np.concatenate([x_lo, np.zeros_like(feed)])
        return affine_dd(gain, full_hi, full_lo, *masks)
    # The reference term of a public G is the same float64 on every server, so it moves
    # only the constant term.
    offset = gain[:, n:] @ refs[1:].reshape(-1)
    return affine_dd(gain[:, :n], x_hi, x_lo, offset, *masks)
