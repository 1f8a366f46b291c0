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
"""

from __future__ import annotations

from collections.abc import Generator
from dataclasses import dataclass

import numpy as np
from numpy.typing import NDArray

from protocol.arithmetic import Context, flush_checks, inverse_spd, multiply, reshare_exact
from protocol.errors import SchemeError
from protocol.exact import DoubleDouble, affine_dd
from protocol.rounds import Exchange, Received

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
    "p",
    "pb",
    "pa",
    "btpb",
    "btpa",
    "atpa",
    "minv",
    "k",
    "t",
    "h",
    "bk",
    "chain",
    "f",
    "g",
    "plan_phi",
    "plan_l",
    "plan_m",
)


@dataclass(frozen=True)
class Scales:
    """Public magnitudes (RMS of the entries) of every quantity in the secure recursion.

    They set the noise of masks and re-sharings, so they are the prior scale against which
    leakage is counted; they are public knowledge about magnitudes, not secrets. Take them
    from the public nominal mission with :meth:`nominal`. ``m_max`` bounds the largest
    eigenvalue of every M_k (the Newton scaling) and ``m_min`` the smallest (R's).
    """

    rms: tuple[tuple[str, float], ...]
    m_max: float
    m_min: float

    def __post_init__(self) -> None:
        names = {name for name, _ in self.rms}
        if names != set(SCALE_NAMES) or any(v <= 0 for _, v in self.rms):
            raise SchemeError(f"scales need a positive value for each of {SCALE_NAMES}")
        if not 0 < self.m_min < self.m_max:
            raise SchemeError("scales need 0 < m_min < m_max")

    def __getitem__(self, name: str) -> float:
        return dict(self.rms)[name]

    @classmethod
    def nominal(cls, formation: Formation, *, margin: float = 1.5) -> Scales:
        """Magnitudes seen when the recursion runs on the public nominal ``formation``.

        ``margin`` inflates the eigenvalue bound so that a true model near the nominal one
        still has ``lambda_max(M_k) <= m_max``.
        """
        model = formation_model(formation)
        seen = _recursion_magnitudes(model, formation.horizon, formation.plan_steps)
        m_max = margin * seen.pop("m_max")
        return cls(tuple(sorted(seen.items())), m_max=m_max, m_min=formation.effort_weight)

    def model_sigma(self, name: str, share_ratio: float) -> float:
        """Coefficient std for sharing model matrix ``name`` (a, b, q, r, pf; P_f is Q-sized)."""
        return share_ratio * self["q" if name == "pf" else name]

    def newton_iterations(self, tolerance: float = 1e-15) -> int:
        """Cold-start Newton iterations for ``||I - M X|| <= tolerance``."""
        contraction = 1.0 - self.m_min / self.m_max
        needed = np.log(tolerance) / np.log(contraction)
        return int(np.ceil(np.log2(needed))) + 1


def _recursion_magnitudes(model: Model, horizon: int, steps: int) -> dict[str, float]:
    """Largest RMS over the stages of each quantity of :func:`secure_gains` and
    :func:`secure_plan` (of ``steps``), in plaintext."""
    a, b, q, r, p = model.a, model.b, model.q, model.r, model.pf
    seen: dict[str, float] = {"a": _rms(a), "b": _rms(b), "q": _rms(q), "r": _rms(r)}
    m_max = 0.0
    k_gains: list[FloatArray] = []
    m_inv0: FloatArray = np.eye(b.shape[1])

    def note(name: str, value: FloatArray) -> None:
        seen[name] = max(seen.get(name, 0.0), _rms(value))

    for _ in range(horizon):
        note("p", p)
        pb, pa = p @ b, p @ a
        note("pb", pb)
        note("pa", pa)
        btpb, btpa = b.T @ pb, b.T @ pa
        note("btpb", btpb)
        note("btpa", btpa)
        note("atpa", a.T @ pa)
        m = r + btpb
        m_max = max(m_max, float(np.linalg.eigvalsh(m).max()))
        m_inv0 = np.linalg.inv(m).astype(np.float64)
        note("minv", m_inv0)
        k_gain = m_inv0 @ btpa
        note("k", k_gain)
        note("t", btpa.T @ k_gain)
        k_gains.insert(0, k_gain)
        p = q + a.T @ pa - btpa.T @ k_gain
    h = m_inv0 @ b.T
    note("h", h)
    for k in range(1, horizon):
        note("bk", b @ k_gains[k])
        h = h @ (a - b @ k_gains[k]).T
        note("chain", h)
        note("f", h @ q)
    note("f", m_inv0 @ b.T @ q)
    gain = gain_matrix(model, horizon)
    note("g", gain)
    state = a.shape[0]
    phi = a + b @ gain[:, :state]
    note("plan_phi", phi)
    ell = gain[:, :state]
    for _ in range(steps):
        note("plan_l", ell)
        note("plan_m", ell @ b)
        ell = ell @ phi
    seen.setdefault("bk", seen["b"])
    seen.setdefault("chain", seen["h"])
    seen["m_max"] = m_max
    return seen


def _rms(x: FloatArray) -> float:
    return float(np.sqrt(np.mean(np.square(x))))


def secure_gains(
    ctx: Context, protocol: str, model: Model, horizon: int, scales: Scales
) -> Generator[Exchange, Received, FloatArray]:
    """This server's share of G (see :func:`gain_matrix`) computed on shared A, B, Q, R, P_f.

    ``model`` holds this server's *shares*. Independent products of a stage are batched into
    one round; the Newton inverse of each M_k runs from a cold start with the public bounds
    in ``scales``.
    """
    a, b, q, r = model.a, model.b, model.q, model.r
    p = model.pf
    s = scales
    iterations = s.newton_iterations()
    k_gains: list[FloatArray] = []
    m_inv0: FloatArray | None = None
    for stage in range(horizon):
        r1 = yield from multiply(
            ctx,
            protocol,
            {"pb": (p, b), "pa": (p, a)},
            {"pb": (s["p"], s["b"]), "pa": (s["p"], s["a"])},
        )
        r2 = yield from multiply(
            ctx,
            protocol,
            {"btpb": (b.T, r1["pb"]), "btpa": (b.T, r1["pa"]), "atpa": (a.T, r1["pa"])},
            {"btpb": (s["b"], s["pb"]), "btpa": (s["b"], s["pa"]), "atpa": (s["a"], s["pa"])},
        )
        m = r + r2["btpb"]
        m = 0.5 * (m + m.T)
        inv = yield from inverse_spd(
            ctx,
            protocol,
            m,
            bound=s.m_max,
            iterations=iterations,
            matrix_scale=s["btpb"] + s["r"],
            inverse_scale=s["minv"],
        )
        r3 = yield from multiply(
            ctx, protocol, {"k": (inv, r2["btpa"])}, {"k": (s["minv"], s["btpa"])}
        )
        k_gain = r3["k"]
        r4 = yield from multiply(
            ctx, protocol, {"t": (r2["btpa"].T, k_gain)}, {"t": (s["btpa"], s["k"])}
        )
        p = q + r2["atpa"] - r4["t"]
        p = 0.5 * (p + p.T)
        k_gains.insert(0, k_gain)
        if stage == horizon - 1:
            m_inv0 = inv
    if m_inv0 is None:
        raise SchemeError("horizon must be at least 1")
    first = yield from multiply(
        ctx,
        protocol,
        {"h": (m_inv0, b.T), **{f"bk{k}": (b, k_gains[k]) for k in range(1, horizon)}},
        {"h": (s["minv"], s["b"]), **{f"bk{k}": (s["b"], s["k"]) for k in range(1, horizon)}},
    )
    chain = [first["h"]]
    for k in range(1, horizon):
        closed_t = (a - first[f"bk{k}"]).T
        nxt = yield from multiply(
            ctx, protocol, {"h": (chain[-1], closed_t)}, {"h": (s["chain"], s["a"])}
        )
        chain.append(nxt["h"])
    weights = {
        str(k): (chain[k - 1], model.pf if k == horizon else q) for k in range(1, horizon + 1)
    }
    feeds = yield from multiply(
        ctx, protocol, weights, {name: (s["chain"], s["q"]) for name in weights}
    )
    return np.hstack([-k_gains[0], *(feeds[str(k)] for k in range(1, horizon + 1))])


def secure_plan(
    ctx: Context,
    protocol: str,
    model: Model,
    gain: FloatArray,
    steps: int,
    scales: Scales,
) -> Generator[Exchange, Received, FloatArray]:
    """This server's share of the plan gain (see :func:`plan_matrix`) from its shares of the
    model and of ``G = [G_x | G_r]``; with ``steps = 1`` it is G, no round.

    Unrolled, ``u_j = L_j x + sum_{m<j} M_{j-1-m} G_r r_{m+1..m+Np} + G_r r_{j+1..j+Np}`` with
    the closed loop ``Phi = A + B G_x``, ``L_j = G_x Phi^j`` and ``M_i = L_i B``: the large
    products are only the D - 1 ``M_i G_r`` (2N x 2N by 2N x 4N Np), the rest are small, in
    D + 1 rounds.
    """
    state = model.a.shape[0]
    g_x, g_r = gain[:, :state], gain[:, state:]
    if steps == 1:
        return gain
    s = scales
    closed = yield from multiply(ctx, protocol, {"bg": (model.b, g_x)}, {"bg": (s["b"], s["g"])})
    phi = model.a + closed["bg"]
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
    rows = []
    for j in range(steps):
        row = plan_feed(g_r, state, j, steps)
        row[:, :state] = ells[j]
        for m in range(j):
            row += plan_feed(feeds[str(j - 1 - m)], state, m, steps)
        rows.append(row)
    return np.vstack(rows)


def secure_plan_gains(
    ctx: Context, protocol: str, model: Model, horizon: int, steps: int, scales: Scales
) -> Generator[Exchange, Received, DoubleDouble]:
    """:func:`secure_gains` then :func:`secure_plan`: this server's share of the plan gain,
    made exactly consistent.

    The recursion runs in float64, so its shares are off their polynomial by its rounding
    (~1e-15 of their size). An output share is such a share times a state share a hundred
    thousand times the state, so that rounding would be the agents' check tolerance, and a
    Byzantine server could hide an offset of up to ~6e-3 m/s^2 in it. One more round
    re-shares the result as double-doubles (:func:`protocol.arithmetic.reshare_exact`), whose
    products with the state shares lie on one polynomial to ~eps^2: the check is then as
    tight as with a public gain.
    """
    ctx.checks = []  # a failed program's checks are no longer anybody's
    gain = yield from secure_gains(ctx, protocol, model, horizon, scales)
    plan = yield from secure_plan(ctx, protocol, model, gain, steps, scales)
    exact = yield from reshare_exact(
        ctx, {"plan": (plan, np.zeros_like(plan))}, {"plan": scales["g"]}, degree=ctx.t
    )
    yield from flush_checks(ctx)
    return exact["plan"]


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
