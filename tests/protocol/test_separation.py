"""The separation test on shares against plaintext distances and against the strongest
corruption its check accepts."""

from __future__ import annotations

import functools

import numpy as np
import pytest
from hypothesis import given
from hypothesis import strategies as st

from swarmshare.protocol.decoding import EXACT, decode
from swarmshare.protocol.errors import ReconstructionError, SchemeError
from swarmshare.protocol.exact import share_dd
from swarmshare.protocol.rng import SeededGaussian
from swarmshare.protocol.separation import (
    OUTSIDE_FRACTION,
    Contribution,
    PairShares,
    Separation,
    contribution,
    outside_agents,
    read,
    server_outputs,
)
from swarmshare.protocol.sharing import Scheme, default_points
from tests.attacks import best_attack
from tests.fuzzing import cases

N, SERVERS, T = 5, 13, 4
SCHEME = Scheme(default_points(SERVERS), T)
SEP = Separation(N, 1.5, (0.0, 0.5, 1.0), noise_ratio=100.0)
ANCHOR = np.array([30.0, 10.0])


EVERYONE = ~np.eye(N, dtype=bool)


def run_step(
    states: np.ndarray,
    grants: np.ndarray,
    seed: int,
    radii: np.ndarray | None = None,
    covers: np.ndarray = EVERYONE,
) -> dict[int, dict[int, PairShares]]:
    """Every server's output shares for states (N, 4) and grants[j, i] (j grants i); agent j
    asks to be tested against ``radii[j]`` (default the public radius), by the partners
    ``covers[j]`` (default everybody)."""
    rng = SeededGaussian(seed)
    parts = {
        i: contribution(
            SEP,
            i,
            states[i],
            ANCHOR,
            grants[i],
            covers[i],
            SCHEME,
            rng,
            radius_m=None if radii is None else float(radii[i]),
        )
        for i in range(N)
    }
    dealt = [share_dd(states[i], SCHEME, rng, sigma=1000.0) for i in range(N)]
    hi, lo = (np.stack([d[k] for d in dealt], axis=1) for k in (0, 1))
    origins = np.zeros((N, 4))
    return {
        s: server_outputs(
            SEP,
            (hi[s], lo[s]),
            origins,
            {i: Contribution(np.stack([parts[i][0][s], parts[i][1][s]]), covers[i]) for i in parts},
            ANCHOR,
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
            reading = read(SEP, i, {s: o[i] for s, o in outputs.items()}, grants[:, i], SCHEME)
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
            reading = read(SEP, i, {s: o[i] for s, o in outputs.items()}, np.zeros(N, bool), SCHEME)
            assert np.array_equal(reading.alerts, plain_alerts(states, i, radii))
            wider += int(np.sum(reading.alerts & ~plain_alerts(states, i)))
    assert wider > 0  # some alerts came only from the wider radii
    with pytest.raises(SchemeError, match="radius_m"):
        contribution(
            SEP,
            0,
            states[0],
            ANCHOR,
            np.zeros(N, bool),
            EVERYONE[0],
            SCHEME,
            SeededGaussian(0),
            radius_m=1.0,
        )


def test_an_ungranted_bearing_decodes_to_nothing() -> None:
    """Without the partner's grant the bearing shares reconstruct to ~0 even if asked."""
    states = random_states(np.random.default_rng(1))
    outputs = run_step(states, np.zeros((N, N), bool), 3)
    reading = read(SEP, 0, {s: o[0] for s, o in outputs.items()}, np.ones(N, bool), SCHEME)
    assert not reading.bearings.any()  # asking for it is not enough: j did not grant it
    parties = tuple(range(SERVERS))
    from swarmshare.protocol.sharing import reconstruct

    raw = reconstruct(
        np.stack([outputs[s][0].bearing for s in parties]), SCHEME, parties, degree=2 * T
    )
    granted = run_step(states, np.ones((N, N), bool), 3)
    raw_granted = reconstruct(
        np.stack([granted[s][0].bearing for s in parties]), SCHEME, parties, degree=2 * T
    )
    # same masks (same seed): without the grant only rounding noise is left
    ratio = np.linalg.norm(raw, axis=1) / np.linalg.norm(raw_granted, axis=1)
    assert np.all(ratio < 1e-4)


def test_the_opening_masks_the_distance() -> None:
    """m = rho (s - R^2): same layout, fresh masks give values spread over orders of magnitude."""
    states = random_states(np.random.default_rng(2))
    parties = tuple(range(SERVERS))
    from swarmshare.protocol.sharing import reconstruct

    values = []
    for seed in range(30):
        outputs = run_step(states, np.zeros((N, N), bool), seed)
        m = reconstruct(np.stack([outputs[s][0].m for s in parties]), SCHEME, parties, degree=2 * T)
        values.append(m[0, 0])  # agent 0 about partner 1
    logs = np.log(np.abs(values))
    assert np.std(logs) > 2.0
    assert len({np.sign(v) for v in values}) == 1  # the sign (the alert) is all that is stable


def test_wrong_servers_are_corrected_and_named() -> None:
    states = random_states(np.random.default_rng(3))
    grants = np.ones((N, N), bool)
    outputs = run_step(states, grants, 5)
    answers = {s: o[2] for s, o in outputs.items()}
    for bad in (4, 9):
        a = answers[bad]
        answers[bad] = PairShares(a.m * 3.0 + 1.0, a.m_lo, a.bearing, a.bearing_lo, a.partners)
    reading = read(SEP, 2, answers, grants[:, 2], SCHEME)
    assert reading.wrong == (4, 9)
    assert np.array_equal(reading.alerts, plain_alerts(states, 2))


def test_too_few_shares_raise() -> None:
    states = random_states(np.random.default_rng(4))
    outputs = run_step(states, np.zeros((N, N), bool), 6)
    few = {s: outputs[s][0] for s in range(2 * T)}
    with pytest.raises(ReconstructionError):
        read(SEP, 0, few, np.zeros(N, bool), SCHEME)


def test_only_covered_pairs_are_tested_and_each_side_by_the_others_cover() -> None:
    """Agent i's outputs are about the partners whose contributions covered it, in
    increasing order, and match the plaintext there; a pair covered one way only is tested
    for one side: the partner that covers i tests i."""
    gen = np.random.default_rng(11)
    states = random_states(gen)
    states[1, :2] = states[0, :2] + 0.1  # far too close
    covers = EVERYONE.copy()
    covers[1, 0] = False  # 1 does not cover 0: 0 gets nothing about 1; 1 still about 0
    covers[3, :] = False  # 3 covers nobody, nobody covers 3
    covers[:, 3] = False
    outputs = run_step(states, np.ones((N, N), bool), 7, covers=covers)
    for i in range(N):
        scope = {tuple(np.flatnonzero(o[i].partners)) for o in outputs.values()}
        assert scope == {tuple(j for j in range(N) if covers[j, i])}
        reading = read(SEP, i, {s: o[i] for s, o in outputs.items()}, np.ones(N, bool), SCHEME)
        expected = plain_alerts(states, i) & covers[:, i]
        assert np.array_equal(reading.alerts, expected)
    assert plain_alerts(states, 0)[1] and plain_alerts(states, 1)[0]
    one = read(SEP, 0, {s: o[0] for s, o in outputs.items()}, np.ones(N, bool), SCHEME)
    assert not one.alerts[1] and not one.bearings[1].any()
    other = read(SEP, 1, {s: o[1] for s, o in outputs.items()}, np.ones(N, bool), SCHEME)
    assert other.alerts[0] and other.bearings[0].any()
    words = {i: SEP.size(int(covers[i].sum())) for i in range(N)}
    assert words[3] == SEP.taus  # its own part only: bytes grow with the pairs covered


def test_who_covered_everybody_is_told() -> None:
    covers = EVERYONE.copy()
    covers[2, 4] = False
    parts = {
        j: Contribution(np.zeros((2, SEP.size(int(covers[j].sum())))), covers[j]) for j in (0, 2, 4)
    }
    assert list(np.flatnonzero(outside_agents(SEP, parts))) == [0, 4]


def test_refused_covers() -> None:
    state = random_states(np.random.default_rng(0))[0]
    for bad in (EVERYONE[1], np.ones(N, bool), np.ones(N + 1, bool)):  # itself, or misshapen
        covers = bad.copy()
        if covers.shape == (N,):
            covers[0] = True
        with pytest.raises(SchemeError, match="covers"):
            contribution(
                SEP, 0, state, ANCHOR, np.zeros(N, bool), covers, SCHEME, SeededGaussian(0)
            )


@cases(200)
@given(
    seed=st.integers(0, 2**32 - 1),
    reach=st.floats(1.5, 5.0),
    bound=st.floats(0.1, 3.0),
    drift=st.floats(0.0, 6.0),
)
def test_a_pair_left_out_could_not_be_alerted(
    seed: int, reach: float, bound: float, drift: float
) -> None:
    """The candidate rule's soundness: agents whose predicted positions are within the bound
    of their references' (not :meth:`Separation.outside`), one of them (agent 0) anywhere
    within ``drift`` of its reference's (a partner not heard of for a while), and the pairs
    not :meth:`Separation.nearby` for that drift, tested against any radius up to the
    reach: never within the radius at any lookahead, so no alert is lost."""
    gen = np.random.default_rng(seed)
    sep = Separation(N, 1.5, (0.0, 0.5, 1.0), noise_ratio=100.0, bound_m=bound)
    refs = np.concatenate([ANCHOR + gen.uniform(-8, 8, (N, 2)), gen.uniform(-2, 2, (N, 2))], 1)
    states = refs.copy()
    for i in range(N):
        offset = gen.normal(0.0, 1.0, 4)
        off = np.linalg.norm(sep.predicted(offset, np.zeros(2)), axis=-1).max()
        within = max(drift, OUTSIDE_FRACTION * bound) if i == 0 else OUTSIDE_FRACTION * bound
        states[i] = refs[i] + offset * (gen.uniform(0.0, 1.0) * within / off)
        assert i == 0 or not sep.outside(states[i], refs[i], ANCHOR)
    near = sep.nearby(refs, ANCHOR, reach, drift)
    q = sep.predicted(states, ANCHOR)
    gaps = np.linalg.norm(q[:, None] - q[None], axis=-1).min(axis=-1)
    far = ~near & ~np.eye(N, dtype=bool)
    assert np.all(gaps[far] > reach)
    assert np.array_equal(near, near.T)


def test_an_agent_off_its_reference_is_outside() -> None:
    sep = Separation(N, 1.5, (0.0, 0.5, 1.0), noise_ratio=100.0, bound_m=1.0)
    ref = np.array([30.0, 10.0, 1.0, 0.0])
    assert not sep.outside(ref, ref, ANCHOR)
    for offset, out in (([0.0, 0.45, 0.0, 0.0], False), ([0.0, 0.55, 0.0, 0.0], True)):
        assert sep.outside(ref + np.array(offset), ref, ANCHOR) is out
    assert sep.outside(ref + np.array([0.0, 0.0, 0.0, 0.6]), ref, ANCHOR)  # 0.6 m in 1 s


def _stack(answers: dict[int, PairShares], parties: tuple[int, ...]) -> tuple[np.ndarray, ...]:
    hi = np.stack(
        [np.concatenate([answers[p].m.ravel(), answers[p].bearing.ravel()]) for p in parties]
    )
    lo = np.stack(
        [np.concatenate([answers[p].m_lo.ravel(), answers[p].bearing_lo.ravel()]) for p in parties]
    )
    return hi, lo


def _unstack(hi: np.ndarray, lo: np.ndarray, parties: tuple[int, ...]) -> dict[int, PairShares]:
    """Agent 0's shares about its N - 1 partners."""
    k, m = N - 1, (N - 1) * SEP.taus
    return {
        p: PairShares(
            hi[r, :m].reshape(k, SEP.taus),
            lo[r, :m].reshape(k, SEP.taus),
            hi[r, m:].reshape(k, 2),
            lo[r, m:].reshape(k, 2),
            EVERYONE[0],
        )
        for r, p in enumerate(parties)
    }


@functools.cache
def close_call(seed: int) -> tuple[np.ndarray, dict[int, PairShares]]:
    """Agent 0's honest answers with partner 1 at 0.85 m (alerted: radius 1.5 m) and
    partner 2 at 1.52 m, standing (just clear)."""
    states = random_states(np.random.default_rng(seed))
    states[:, :2] += 10.0 * np.arange(N)[:, None]  # the others far away
    states[1] = states[0] + [0.85, 0.0, 0.0, 0.0]
    states[2] = states[0] + [0.0, 1.52, 0.0, 0.0]
    states[[0, 1, 2], 2:] = 0.0
    outputs = run_step(states, np.ones((N, N), bool), seed)
    return states, {s: o[0] for s, o in outputs.items()}


@cases(40)
@given(seed=st.integers(0, 5), sign=st.sampled_from([1.0, -1.0]), data=st.data())
def test_the_largest_accepted_corruption_neither_clears_nor_raises_an_alert(
    seed: int, sign: float, data: st.DataObject
) -> None:
    """The strongest attacker on agent 0's separation outputs (every relation at 0.999 of
    the tolerance, along the checks' blind directions; ``sign`` +1 pushes every m up, which
    would clear partner 1's alert, -1 down, which would raise partner 2's): the alerts are
    the plaintext ones, and no distance test moves by 1e-9 m^2."""
    states, answers = close_call(seed)
    degree = 2 * T
    m = data.draw(st.integers(degree + 2, SERVERS), label="answers")
    parties = tuple(sorted(data.draw(st.permutations(range(SERVERS)), label="order")[:m]))
    count = data.draw(st.integers(1, m - degree - 1), label="liars")
    liars = tuple(sorted(data.draw(st.permutations(parties), label="who")[:count]))
    hi, lo = _stack(answers, parties)
    error, _ = best_attack(hi, lo, SCHEME.points, parties, liars, degree, EXACT, sign)
    honest = read(SEP, 0, _unstack(hi, lo, parties), np.ones(N, bool), SCHEME)
    attacked = read(SEP, 0, _unstack(hi, lo + error, parties), np.ones(N, bool), SCHEME)
    expected = plain_alerts(states, 0)
    assert expected[1] and not expected[2]
    assert np.array_equal(honest.alerts, expected)
    assert np.array_equal(attacked.alerts, expected)
    # the move of each decoded m in units of the distance test it masks (rho (s - R^2))
    k = (N - 1) * SEP.taus
    full = tuple(range(SERVERS))
    every_hi, every_lo = _stack(answers, full)
    true_m = decode(every_hi, every_lo, SCHEME, full, degree=degree, bound=EXACT).value[:k]
    got = decode(hi, lo + error, SCHEME, parties, degree=degree, bound=EXACT).value[:k]
    q = SEP.predicted(states, ANCHOR)
    s = np.sum((q[0][None] - q[1:]) ** 2, axis=2).ravel() - SEP.alert_radius_m**2
    moved_m2 = np.abs(got - true_m) / np.abs(true_m / s)
    assert np.max(moved_m2) < 1e-9


def test_the_old_tolerances_attack_is_named_and_the_alert_kept() -> None:
    """One server offsets its m shares by just under 1e-9 of the largest share, what the
    float64 check let through (it cleared a 0.85 m alert in 40 of 40 seeds): named at once."""
    states, answers = close_call(0)
    bad = answers[4]
    push = 0.99e-9 * np.abs(bad.m).max()
    answers = {
        **answers,
        4: PairShares(bad.m + push, bad.m_lo, bad.bearing, bad.bearing_lo, bad.partners),
    }
    reading = read(SEP, 0, answers, np.ones(N, bool), SCHEME)
    assert reading.wrong == (4,)
    assert np.array_equal(reading.alerts, plain_alerts(states, 0))


def test_without_a_spare_share_nothing_is_read() -> None:
    """2t + 1 answers decode, but nothing checks them: refused, so one liar cannot clear an
    alert unseen."""
    _, answers = close_call(1)
    few = {s: answers[s] for s in range(2 * T + 1)}
    with pytest.raises(ReconstructionError, match="no redundancy"):
        read(SEP, 0, few, np.ones(N, bool), SCHEME)


def test_nobody_covered_gets_empty_outputs_that_read_as_no_alert() -> None:
    states = random_states(np.random.default_rng(8))
    outputs = run_step(states, np.zeros((N, N), bool), 2, covers=np.zeros((N, N), bool))
    for i in range(N):
        assert all(
            o[i].m.shape == (0, SEP.taus) and not o[i].partners.any() for o in outputs.values()
        )
        reading = read(SEP, i, {s: o[i] for s, o in outputs.items()}, np.zeros(N, bool), SCHEME)
        assert not reading.alerts.any() and not reading.bearings.any()
