"""The separation test on shares (SPEC §7) against plaintext distances."""

from __future__ import annotations

import numpy as np
import pytest

from protocol.errors import ReconstructionError, SchemeError
from protocol.rng import SeededGaussian
from protocol.separation import (
    PairShares,
    Separation,
    contribution,
    read,
    server_outputs,
)
from protocol.sharing import Scheme, default_points, share

N, SERVERS, T = 5, 13, 4
SCHEME = Scheme(default_points(SERVERS), T)
SEP = Separation(N, 1.5, (0.0, 0.5, 1.0), noise_ratio=100.0)
ANCHOR = np.array([30.0, 10.0])


def run_step(
    states: np.ndarray, grants: np.ndarray, seed: int, radii: np.ndarray | None = None
) -> dict[int, dict[int, PairShares]]:
    """Every server's output shares for states (N, 4) and grants[j, i] (j grants i); agent j
    asks to be tested against ``radii[j]`` (default the public radius)."""
    rng = SeededGaussian(seed)
    parts = {
        i: contribution(
            SEP,
            i,
            states[i],
            ANCHOR,
            grants[i],
            SCHEME,
            rng,
            radius_m=None if radii is None else float(radii[i]),
        )
        for i in range(N)
    }
    x = np.stack([share(states[i], SCHEME, rng, sigma=1000.0) for i in range(N)], axis=1)
    return {
        s: server_outputs(
            SEP, x[s], {i: {k: v[s] for k, v in parts[i].items()} for i in parts}, ANCHOR
        )
        for s in range(SERVERS)
    }


def plain_alerts(states: np.ndarray, i: int, radii: np.ndarray | None = None) -> np.ndarray:
    """i's alerts: partner j is tested against the radius j asked for."""
    q = SEP.predicted(states, ANCHOR)
    d2 = np.sum((q[i][None] - q) ** 2, axis=2)
    radius = np.full(N, SEP.alert_radius_m) if radii is None else radii
    alerts = np.any(d2 < radius[:, None] ** 2, axis=1)
    alerts[i] = False
    return np.asarray(alerts, dtype=bool)


def random_states(gen: np.random.Generator) -> np.ndarray:
    pos = ANCHOR + gen.uniform(-4.0, 4.0, (N, 2))
    return np.concatenate([pos, gen.uniform(-2.0, 2.0, (N, 2))], axis=1)


def test_alerts_and_bearings_match_plaintext() -> None:
    gen = np.random.default_rng(7)
    alerted = 0
    for trial in range(40):
        states = random_states(gen)
        grants = gen.random((N, N)) < 0.5
        outputs = run_step(states, grants, trial)
        for i in range(N):
            reading = read(
                SEP,
                i,
                {s: o[i] for s, o in outputs.items()},
                np.ones(N, bool),
                grants[:, i],
                SCHEME,
            )
            assert np.array_equal(reading.alerts, plain_alerts(states, i))
            alerted += int(reading.alerts.sum())
            for j in range(N):
                if j != i and grants[j, i]:
                    e = states[j, :2] - states[i, :2]
                    assert np.allclose(reading.bearings[j], e / np.linalg.norm(e), atol=1e-3)
                else:
                    assert not reading.bearings[j].any()
    assert alerted > 20  # the random layouts did exercise both outcomes


def test_a_partner_is_tested_against_the_radius_it_asks_for() -> None:
    """An agent that asks for a larger radius (to stop in time from its speed) is alerted
    about by its partners, and so granted bearings, from farther away; a smaller radius than
    the public one is refused."""
    gen = np.random.default_rng(3)
    radii = np.array([1.5, 2.5, 1.5, 3.0, 1.5])
    wider = 0
    for trial in range(20):
        states = random_states(gen)
        outputs = run_step(states, np.zeros((N, N), bool), 100 + trial, radii)
        for i in range(N):
            reading = read(
                SEP,
                i,
                {s: o[i] for s, o in outputs.items()},
                np.ones(N, bool),
                np.zeros(N, bool),
                SCHEME,
            )
            assert np.array_equal(reading.alerts, plain_alerts(states, i, radii))
            wider += int(np.sum(reading.alerts & ~plain_alerts(states, i)))
    assert wider > 0  # some alerts came only from the wider radii
    with pytest.raises(SchemeError, match="radius_m"):
        contribution(
            SEP, 0, states[0], ANCHOR, np.zeros(N, bool), SCHEME, SeededGaussian(0), radius_m=1.0
        )


def test_an_ungranted_bearing_decodes_to_nothing() -> None:
    """Without the partner's grant the bearing shares reconstruct to ~0 even if asked."""
    states = random_states(np.random.default_rng(1))
    outputs = run_step(states, np.zeros((N, N), bool), 3)
    reading = read(
        SEP, 0, {s: o[0] for s, o in outputs.items()}, np.ones(N, bool), np.ones(N, bool), SCHEME
    )
    assert not reading.bearings.any()  # asking for it is not enough: j did not grant it
    parties = tuple(range(SERVERS))
    from protocol.sharing import reconstruct

    raw = reconstruct(
        np.stack([outputs[s][0].bearing for s in parties]), SCHEME, parties, degree=2 * T
    )
    granted = run_step(states, np.ones((N, N), bool), 3)
    raw_granted = reconstruct(
        np.stack([granted[s][0].bearing for s in parties]), SCHEME, parties, degree=2 * T
    )
    # same masks (same seed): without the grant only rounding noise is left
    ratio = np.linalg.norm(raw[1:], axis=1) / np.linalg.norm(raw_granted[1:], axis=1)
    assert np.all(ratio < 1e-4)


def test_the_opening_masks_the_distance() -> None:
    """m = rho (s - R^2): same layout, fresh masks give values spread over orders of magnitude."""
    states = random_states(np.random.default_rng(2))
    parties = tuple(range(SERVERS))
    from protocol.sharing import reconstruct

    values = []
    for seed in range(30):
        outputs = run_step(states, np.zeros((N, N), bool), seed)
        m = reconstruct(np.stack([outputs[s][0].m for s in parties]), SCHEME, parties, degree=2 * T)
        values.append(m[1, 0])
    logs = np.log(np.abs(values))
    assert np.std(logs) > 2.0
    assert len({np.sign(v) for v in values}) == 1  # the sign (the alert) is all that is stable


def test_wrong_servers_are_corrected_and_named() -> None:
    states = random_states(np.random.default_rng(3))
    grants = np.ones((N, N), bool)
    outputs = run_step(states, grants, 5)
    answers = {s: o[2] for s, o in outputs.items()}
    for bad in (4, 9):
        answers[bad] = PairShares(answers[bad].m * 3.0 + 1.0, answers[bad].bearing)
    reading = read(SEP, 2, answers, np.ones(N, bool), grants[:, 2], SCHEME)
    assert reading.wrong == (4, 9)
    assert np.array_equal(reading.alerts, plain_alerts(states, 2))


def test_too_few_shares_raise() -> None:
    states = random_states(np.random.default_rng(4))
    outputs = run_step(states, np.zeros((N, N), bool), 6)
    few = {s: outputs[s][0] for s in range(2 * T)}
    with pytest.raises(ReconstructionError):
        read(SEP, 0, few, np.ones(N, bool), np.zeros(N, bool), SCHEME)


def test_invalid_partners_are_never_alerted() -> None:
    states = random_states(np.random.default_rng(5))
    states[1, :2] = states[0, :2] + 0.1  # far too close
    outputs = run_step(states, np.ones((N, N), bool), 7)
    valid = np.ones(N, bool)
    valid[1] = False
    reading = read(SEP, 0, {s: o[0] for s, o in outputs.items()}, valid, np.ones(N, bool), SCHEME)
    assert not reading.alerts[1] and not reading.bearings[1].any()
