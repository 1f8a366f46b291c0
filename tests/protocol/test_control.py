"""The encrypted LQR on 13 in-memory servers against the plaintext oracle."""

from __future__ import annotations

import numpy as np
import pytest

from swarmshare.protocol.control import (
    Condensed,
    Formation,
    Model,
    agent_dynamics,
    formation_model,
    gain_matrix,
    lqr_control,
    plan_matrix,
    stack_inputs,
)
from swarmshare.protocol.errors import ReconstructionError
from swarmshare.protocol.exact import reconstruct_dd
from swarmshare.protocol.settings import Mult, Privacy, Riccati, Settings
from swarmshare.protocol.simulation import EncryptedLQR, Faults

PAPER = Formation(agents=6, dt_s=0.1, horizon=10, position_weight=10.0, effort_weight=0.1)
#: For what does not depend on the team's size (the output's correction): its gains on
#: shares cost a twentieth of the paper team's.
PAIR = Formation(agents=2, dt_s=0.1, horizon=10, position_weight=10.0, effort_weight=0.1)
NMSE_MAX = 1e-12


def _states(
    seed: int, steps: int, formation: Formation = PAPER
) -> list[tuple[np.ndarray, np.ndarray]]:
    """Joint states around a moving reference, as in flight: positions tens of metres."""
    gen = np.random.default_rng(seed)
    out = []
    for k in range(steps):
        centre = np.tile([3.0 * k, 1.0 * k, 3.0, 1.0], formation.agents)
        refs = centre[None, :] + gen.normal(0.0, 0.5, (formation.horizon + 1, centre.size))
        x0 = refs[0] + gen.normal(0.0, 0.3, centre.size)
        out.append((x0, refs))
    return out


def _nmse(lqr: EncryptedLQR, cases: list[tuple[np.ndarray, np.ndarray]]) -> float:
    err = ref = 0.0
    for x0, refs in cases:
        u = lqr.step(x0, refs)
        want = lqr_control(lqr.model, x0, refs)
        err += float(np.sum((u - want) ** 2))
        ref += float(np.sum(want**2))
    return err / ref


def test_double_integrator_is_zero_order_hold() -> None:
    a, b = agent_dynamics(0.1)
    x = np.array([1.0, 2.0, 0.5, -0.5])
    u = np.array([1.0, -2.0])
    nxt = a @ x + b @ u
    np.testing.assert_allclose(nxt[:2], x[:2] + 0.1 * x[2:] + 0.5 * 0.01 * u)
    np.testing.assert_allclose(nxt[2:], x[2:] + 0.1 * u)


def test_gain_matrix_reproduces_the_recursion() -> None:
    model = formation_model(PAPER)
    g = gain_matrix(model, PAPER.horizon)
    for x0, refs in _states(1, 3):
        np.testing.assert_allclose(
            g @ stack_inputs(x0, refs), lqr_control(model, x0, refs), rtol=1e-10, atol=1e-10
        )


def test_the_condensed_problem_has_the_recursions_gain() -> None:
    for horizon in (1, 2, 3, 10):
        formation = Formation(agents=6, horizon=horizon)
        model = formation_model(formation)
        c = Condensed.of(model, horizon)
        first_rows = np.linalg.solve(c.hess, c.rhs)[: 2 * formation.agents]
        np.testing.assert_allclose(first_rows, gain_matrix(model, horizon), atol=1e-12)


@pytest.mark.parametrize("mult", [pytest.param("beaver", marks=pytest.mark.slow), "reshare"])
def test_the_gains_take_tens_of_rounds_and_are_exact(mult: Mult) -> None:
    """The paper problem (6 agents, horizon 10, plans of 4 steps): 28 rounds with its
    checks (30 with Beaver's, whose openings after the masked solve wait for its checks),
    where the recursion with Newton inversions took 199; the plan gain as exact as the
    products that form it."""
    formation = Formation(agents=6, plan_steps=4)
    lqr = EncryptedLQR(formation, Settings(privacy="model", mult=mult), seed=2)
    lqr.pregenerate_triples()
    lqr.compute_gains()
    assert set(lqr.bus.stats.rounds.values()) == {{"reshare": 28, "beaver": 30}[mult]}
    parties = tuple(sorted(lqr.gain_shares))
    hi = np.stack([lqr.gain_shares[j][0] for j in parties])
    lo = np.stack([lqr.gain_shares[j][1] for j in parties])
    got = reconstruct_dd(
        hi.reshape(len(parties), -1), lo.reshape(len(parties), -1), lqr.scheme, parties, degree=4
    )
    want = plan_matrix(lqr.model, formation.horizon, formation.plan_steps)
    assert np.mean((got.reshape(want.shape) - want) ** 2) / np.mean(want**2) <= 1e-18


def test_per_step_gains_refine_the_last_cold_solve_in_eleven_rounds_fewer() -> None:
    """``per-step``: a cold solve at step 0 (the random deal and the masked opening), then at
    steps 1-9 one Newton step from that solve's inverse, nothing opened; step 10 is cold
    again. Every step's plan gain is as exact as the cold one's."""
    formation = Formation(agents=3, plan_steps=4)
    settings = Settings(privacy="model", riccati="per-step", mult="reshare")
    lqr = EncryptedLQR(formation, settings, seed=2)
    want = plan_matrix(lqr.model, formation.horizon, formation.plan_steps)
    rounds = {}
    for step in (0, 1, 9, 10):
        lqr.steps = step
        lqr.compute_gains()
        rounds[step] = set(lqr.bus.stats.rounds.values())
        parties = tuple(sorted(lqr.gain_shares))
        hi, lo = (np.stack([lqr.gain_shares[j][k].reshape(-1) for j in parties]) for k in (0, 1))
        got = reconstruct_dd(hi, lo, lqr.scheme, parties, degree=4).reshape(want.shape)
        assert np.mean((got - want) ** 2) / np.mean(want**2) <= 1e-18, step
    assert rounds == {0: {28}, 1: {17}, 9: {17}, 10: {28}}


def test_a_large_team_gets_exact_gains_from_a_small_committee() -> None:
    """24 agents (H is 480 x 480) on 5 servers: the re-sharing checks combine 480^2 entries
    and must round less than they tolerate (a float64 sum over them failed every 24-agent
    computation); nobody is named."""
    formation = Formation(agents=24, plan_steps=4)
    lqr = EncryptedLQR(formation, Settings(privacy="model", mult="reshare", servers=5, threshold=1))
    lqr.compute_gains()
    assert not any(ctx.flagged for ctx in lqr.contexts)
    parties = tuple(sorted(lqr.gain_shares))
    hi = np.stack([lqr.gain_shares[j][0].ravel() for j in parties])
    lo = np.stack([lqr.gain_shares[j][1].ravel() for j in parties])
    got = reconstruct_dd(hi, lo, lqr.scheme, parties, degree=1)
    want = plan_matrix(lqr.model, formation.horizon, formation.plan_steps)
    assert np.mean((got.reshape(want.shape) - want) ** 2) / np.mean(want**2) <= 1e-18


def test_shape_term_couples_agents() -> None:
    model = formation_model(PAPER)
    x0, refs = _states(2, 1)[0]
    moved = x0.copy()
    moved[0] += 1.0  # agent 0 off its slot
    du = lqr_control(model, moved, refs) - lqr_control(model, x0, refs)
    assert abs(du[2]) > 1e-3  # its neighbour (agent 1) reacts
    uncoupled = formation_model(Formation(agents=6, horizon=10, shape_weight=0.0, neighbours=()))
    du0 = lqr_control(uncoupled, moved, refs) - lqr_control(uncoupled, x0, refs)
    assert abs(du0[2]) < 1e-12


@pytest.mark.parametrize(
    ("privacy", "riccati", "mult"),
    [
        ("state", "cached", "beaver"),
        ("model", "cached", "beaver"),
        ("model", "cached", "reshare"),
        # a minute in memory: the per-step gains with triples (cached beaver is above)
        pytest.param("model", "per-step", "beaver", marks=pytest.mark.slow),
        ("model", "per-step", "reshare"),
    ],
)
def test_encrypted_lqr_matches_plaintext(privacy: Privacy, riccati: Riccati, mult: Mult) -> None:
    lqr = EncryptedLQR(
        PAPER,
        Settings(privacy=privacy, riccati=riccati, mult=mult),
        seed=3,
        faults=Faults(reorder=True, duplicate=0.1, seed=4),
    )
    lqr.pregenerate_triples()
    steps = 2 if riccati == "per-step" else 4
    assert _nmse(lqr, _states(5, steps)) <= NMSE_MAX
    if lqr.bus.stats.messages:  # state privacy with public gains needs no server round
        assert lqr.bus.stats.anomalies  # duplicates were delivered and recognised


@pytest.mark.parametrize(("privacy", "correctable"), [("state", 4), ("model", 2)])
def test_wrong_output_shares_are_corrected_and_named(privacy: Privacy, correctable: int) -> None:
    bad = {
        1: lambda k, s: s + 7.0,
        6: lambda k, s: -s,
        9: lambda k, s: s * 1.001,
        11: lambda k, s: s + 1e-3,
    }
    chosen = dict(list(bad.items())[:correctable])
    lqr = EncryptedLQR(PAIR, Settings(privacy=privacy), seed=6, tamper=chosen)
    assert _nmse(lqr, _states(7, 2, PAIR)) <= NMSE_MAX
    assert lqr.wrong_servers == set(chosen)


@pytest.mark.parametrize(("privacy", "too_many"), [("state", 5), ("model", 3)])
def test_too_many_wrong_servers_is_an_error_not_a_value(privacy: Privacy, too_many: int) -> None:
    gen = np.random.default_rng(8)
    tamper = {j: (lambda k, s: s + gen.normal(0, 10.0, s.shape)) for j in range(too_many)}
    lqr = EncryptedLQR(PAIR, Settings(privacy=privacy), seed=9, tamper=tamper)
    x0, refs = _states(10, 1, PAIR)[0]
    with pytest.raises(ReconstructionError):
        lqr.step(x0, refs)


def _receding(model: Model, x0: np.ndarray, refs: np.ndarray, steps: int) -> np.ndarray:
    """The oracle of a plan: the receding-horizon loop run on the model for ``steps``."""
    horizon = refs.shape[0] - steps
    x, out = x0, []
    for j in range(steps):
        u = lqr_control(model, x, refs[j : j + horizon + 1])
        out.append(u)
        x = model.a @ x + model.b @ u
    return np.concatenate(out)


def test_plan_matrix_is_the_receding_horizon_loop_on_the_model() -> None:
    model = formation_model(PAPER)
    assert np.array_equal(plan_matrix(model, PAPER.horizon, 1), gain_matrix(model, PAPER.horizon))
    gen = np.random.default_rng(7)
    plan = plan_matrix(model, PAPER.horizon, 4)
    x0 = gen.normal(0.0, 2.0, 24)
    refs = gen.normal(0.0, 2.0, (PAPER.horizon + 4, 24))
    np.testing.assert_allclose(
        plan @ stack_inputs(x0, refs), _receding(model, x0, refs, 4), rtol=1e-9, atol=1e-10
    )


@pytest.mark.parametrize(
    ("privacy", "mult"),
    # (model-beaver: 45 s in memory, with the slow tests)
    [
        ("state", "beaver"),
        pytest.param("model", "beaver", marks=pytest.mark.slow),
        ("model", "reshare"),
    ],
)
def test_encrypted_plan_matches_the_receding_horizon_loop(privacy: Privacy, mult: Mult) -> None:
    formation = Formation(agents=6, horizon=10, plan_steps=4)
    lqr = EncryptedLQR(formation, Settings(privacy=privacy, mult=mult), seed=8)
    lqr.pregenerate_triples()
    gen = np.random.default_rng(9)
    err = ref = 0.0
    for k in range(3):
        centre = np.tile([3.0 * k, 1.0 * k, 3.0, 1.0], 6)
        refs = centre[None, :] + gen.normal(0.0, 0.5, (formation.horizon + 4, 24))
        x0 = refs[0] + gen.normal(0.0, 0.3, 24)
        got = lqr.step(x0, refs)
        want = _receding(lqr.model, x0, refs, 4)
        err += float(np.sum((got - want) ** 2))
        ref += float(np.sum(want**2))
    assert err / ref <= NMSE_MAX
