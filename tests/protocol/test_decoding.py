"""The output check against the strongest corruption it still accepts.

An attacker controlling some servers knows the honest shares and the check's tolerance. Its
best move is the error vector, on its own shares only, that moves the decoded control the
most while every parity relation stays within tolerance: a linear programme, solved here
with the check's own relations and tolerance. The test then sends that corruption (at
0.999 of the boundary) through the decoder, and asserts what docs/security.md claims: in both
privacy modes (exact outputs: a public gain, or gain shares re-shared exactly) no accepted
corruption moves the control by 1e-6 m/s^2 (the worst found is ~1e-13); anything larger is
caught and named.
"""

from __future__ import annotations

import functools
import math
from fractions import Fraction
from typing import Any

import numpy as np
import pytest
from hypothesis import given
from hypothesis import strategies as st

from swarmshare.protocol import decoding
from swarmshare.protocol.control import Formation
from swarmshare.protocol.decoding import (
    EXACT,
    consistent,
    decode,
    decode_output,
)
from swarmshare.protocol.errors import ReconstructionError
from swarmshare.protocol.exact import share_dd, weighted_sums_dd
from swarmshare.protocol.mission import Fallback
from swarmshare.protocol.rng import SeededGaussian
from swarmshare.protocol.settings import Privacy, Settings
from swarmshare.protocol.sharing import Scheme, default_points
from swarmshare.protocol.simulation import EncryptedLQR
from tests.attacks import best_attack
from tests.fuzzing import cases

PAPER = Formation(agents=6, dt_s=0.1, horizon=10, position_weight=10.0, effort_weight=0.1)
#: The accuracy budget of a control (NMSE 1e-12 is a 1e-6 relative error).
BUDGET = 1e-6


Outputs = dict[int, tuple[np.ndarray, np.ndarray]]


def _honest(privacy: Privacy) -> tuple[EncryptedLQR, Outputs]:
    """One step's real output shares (every server's, the whole plan) and the controller."""
    captured: list[Outputs] = []

    def spy(outputs: Outputs, scheme: object, *, degree: int, bound: float) -> object:
        captured.append(dict(outputs))
        return decode_output(outputs, scheme, degree=degree, bound=bound)  # type: ignore[arg-type]

    lqr = EncryptedLQR(PAPER, Settings(privacy=privacy), seed=5)
    gen = np.random.default_rng(3)
    centre = np.tile([3.0, 1.0, 3.0, 1.0], PAPER.agents)
    refs = centre[None, :] + gen.normal(0.0, 0.5, (PAPER.horizon + PAPER.plan_steps, centre.size))
    with pytest.MonkeyPatch.context() as patch:
        patch.setattr("swarmshare.protocol.simulation.decode_output", spy)
        lqr.step(refs[0] + gen.normal(0.0, 0.3, centre.size), refs)
    return lqr, captured[0]


@functools.cache
def honest(privacy: Privacy) -> tuple[EncryptedLQR, Outputs]:
    """:func:`_honest`, once per privacy mode (the model setup takes seconds)."""
    return _honest(privacy)


def _stack(outputs: Outputs, parties: tuple[int, ...]) -> tuple[np.ndarray, np.ndarray]:
    return (
        np.stack([outputs[p][0] for p in parties]),
        np.stack([outputs[p][1] for p in parties]),
    )


@cases(60)
@given(
    privacy=st.sampled_from(["state", "model"]),
    data=st.data(),
    sign=st.sampled_from([1.0, -1.0]),
)
def test_the_largest_accepted_corruption_stays_within_the_claimed_bound(
    privacy: Privacy, data: st.DataObject, sign: float
) -> None:
    lqr, outputs = honest(privacy)
    degree = lqr.settings.threshold * (1 if privacy == "state" else 2)
    n = lqr.settings.servers
    m = data.draw(st.integers(degree + 2, n), label="answers")
    parties = tuple(sorted(data.draw(st.permutations(range(n)), label="order")[:m]))
    # up to m - degree - 1 liars: past that a consistent wrong polynomial exists, which only
    # exceeds what the threshold model tolerates
    count = data.draw(st.integers(1, m - degree - 1), label="liars")
    liars = tuple(sorted(data.draw(st.permutations(parties), label="who")[:count]))
    bound, claimed = EXACT, BUDGET
    hi, lo = _stack(outputs, parties)
    expected = decode(hi, lo, lqr.scheme, parties, degree=degree, bound=bound).value
    error, worst = best_attack(hi, lo, lqr.scheme.points, parties, liars, degree, bound, sign)
    assert worst < claimed
    # ...and the decoder, fed that corruption (the liars' low parts carry it), agrees
    attacked = decode(hi, lo + error, lqr.scheme, parties, degree=degree, bound=bound)
    assert np.max(np.abs(attacked.value - expected)) < claimed


@pytest.mark.parametrize("privacy", ["state", "model"])
@pytest.mark.parametrize("answers", [10, 11, 13])
def test_a_corruption_past_the_tolerance_is_caught_and_its_sender_named(
    privacy: Privacy, answers: int
) -> None:
    """The same attacker at 1.01 times what the LP found (twice over, so beyond the
    boundary in every relation it touches) on one server: corrected and named, or refused."""
    lqr, outputs = honest(privacy)
    degree = lqr.settings.threshold * (1 if privacy == "state" else 2)
    parties = tuple(range(answers))
    bound, claimed = EXACT, BUDGET
    hi, lo = _stack(outputs, parties)
    expected = decode(hi, lo, lqr.scheme, parties, degree=degree, bound=bound).value
    liar = (parties[2],)
    error, _ = best_attack(hi, lo, lqr.scheme.points, parties, liar, degree, bound, 1.0)
    # a move of the budget itself, in the LP's direction
    push = error * (10 * claimed / max(np.max(np.abs(error)), 1e-300))
    try:
        got = decode(hi, lo + push, lqr.scheme, parties, degree=degree, bound=bound)
    except ReconstructionError:
        assert answers - degree - 1 < 2  # only when there is nothing left to correct with
        return
    assert got.wrong == liar
    assert np.max(np.abs(got.value - expected)) < claimed


@pytest.mark.parametrize("privacy", ["state", "model"])
def test_exactly_degree_plus_one_answers_are_never_a_control(privacy: Privacy) -> None:
    """No redundancy: one share off by 1e6 would decode to -3e5 m/s^2, so nothing decodes."""
    lqr, outputs = honest(privacy)
    degree = lqr.settings.threshold * (1 if privacy == "state" else 2)
    parties = tuple(range(degree + 1))
    bound = EXACT
    hi, lo = _stack(outputs, parties)
    hi[0] += 1e6
    with pytest.raises(ReconstructionError, match="no redundancy"):
        decode(hi, lo, lqr.scheme, parties, degree=degree, bound=bound)


@pytest.mark.parametrize("privacy", ["state", "model"])
def test_todays_attack_under_the_old_relative_tolerance_is_caught(privacy: Privacy) -> None:
    """One server offsets every share by just under 1e-9 of the largest share (what the old
    relative check let through, moving u by ~3 m/s^2): now named at once."""
    lqr, outputs = honest(privacy)
    degree = lqr.settings.threshold * (1 if privacy == "state" else 2)
    parties = tuple(range(13))
    bound = EXACT
    hi, lo = _stack(outputs, parties)
    hi[4] += 0.99e-9 * np.abs(hi).max()
    got = decode(hi, lo, lqr.scheme, parties, degree=degree, bound=bound)
    assert got.wrong == (4,)


def test_predicted_shares_stay_exactly_consistent() -> None:
    """Servers predict a silent agent's state share with the fallback's affine loop: the
    predictions of every server still lie on one polynomial at the exact tolerance (else an
    honest server answering on a prediction would be flagged), and decode to the plaintext
    prediction."""
    fallback = Fallback.for_formation(PAPER, accel_limit_m_s2=2.0)
    scheme = Scheme(default_points(13), 4)
    x = np.array([12.0, -3.0, 0.7, 0.2])
    refs = np.tile([13.0, -2.5, 1.0, 0.5], (5 + PAPER.horizon + 1, 1))
    hi, lo = share_dd(x, scheme, SeededGaussian(1), sigma=1000.0)
    predicted = [fallback.predict((hi[j], lo[j]), refs, 5) for j in range(13)]
    p_hi = np.stack([p[0] for p in predicted])
    p_lo = np.stack([p[1] for p in predicted])
    parties = tuple(range(13))
    assert consistent(p_hi, p_lo, scheme, parties, 4, EXACT)
    plain_hi, plain_lo = fallback.predict((x, np.zeros(4)), refs, 5)
    got = decode(p_hi, p_lo, scheme, parties, degree=4, bound=EXACT).value
    np.testing.assert_allclose(got, plain_hi + plain_lo, rtol=1e-12, atol=1e-9)


@pytest.mark.parametrize("privacy", ["state", "model"])
def test_a_corruption_near_the_tolerance_is_never_pinned_on_an_honest_sender(
    privacy: Privacy,
) -> None:
    """One liar pushes its share just past what the check accepts, in the LP's worst
    direction, by 1 to 4 times: the decoder may correct it and name it, or correct it and
    name nobody (the others then hold only marginally), but it never names another server.
    Before, the first subset that held at the tolerance was taken, and near the boundary that
    could be one without an honest server."""
    lqr, outputs = honest(privacy)
    degree = lqr.settings.threshold * (1 if privacy == "state" else 2)
    parties = tuple(range(lqr.settings.servers))
    hi, lo = _stack(outputs, parties)
    expected = decode(hi, lo, lqr.scheme, parties, degree=degree, bound=EXACT).value
    named: set[tuple[int, ...]] = set()
    for liar in parties:
        error, _ = best_attack(hi, lo, lqr.scheme.points, parties, (liar,), degree, EXACT, 1.0)
        for factor in np.linspace(1.0, 4.0, 13):
            got = decode(hi, lo + factor * error, lqr.scheme, parties, degree=degree, bound=EXACT)
            assert got.wrong in ((), (liar,)), (liar, factor, got.wrong)
            assert np.max(np.abs(got.value - expected)) < BUDGET
            named.add(got.wrong)
    assert len(named) > 1  # some pushes are named: the check still names clear liars


# Many servers: the relations and the reconstruction stay exact whatever the spread of the
# points, and the search for wrong senders is bounded.


def _shared(
    n: int, degree: int, seed: int = 1
) -> tuple[Scheme, np.ndarray, np.ndarray, np.ndarray]:
    """A secret (12 entries) shared as double-doubles over ``n`` default points, as the
    agents share their state (coefficient std 1000)."""
    scheme = Scheme(default_points(n), degree)
    secret = np.random.default_rng(seed).normal(size=12)
    hi, lo = share_dd(secret, scheme, SeededGaussian(seed), sigma=1000.0)
    return scheme, secret, hi, lo


def _lie(hi: np.ndarray, liars: list[int], seed: int) -> np.ndarray:
    """Shares of ``liars`` off by 1, 1e-6 or 1e-12 of their size (mixed: a small lie must
    be found next to a large one)."""
    gen = np.random.default_rng(seed)
    out = hi.copy()
    for k, j in enumerate(liars):
        out[j] = hi[j] * (1.0 + (1.0, 1e-6, 1e-12)[k % 3] * gen.normal(size=hi.shape[1]))
    return out


@pytest.mark.parametrize(("n", "degree"), [(25, 12), (40, 19), (64, 8), (64, 15)])
def test_honest_shares_over_many_servers_are_consistent_and_decode_within_the_budget(
    n: int, degree: int
) -> None:
    """At 64 servers the points reach ±16: the largest relation weights sit on the points
    nearest zero and the largest shares on the farthest. Relations and reconstruction sum
    exact products, so honest shares hold at the exact tolerance and decode to the secret
    (a sliced product, off by a fraction of max weight × max share, flagged them all). What
    is left is the shares' own precision: 2^-106 of shares up to 2^66 times the secret
    here (see :func:`protocol.settings.precision_margin`)."""
    scheme, secret, hi, lo = _shared(n, degree)
    got = decode(hi, lo, scheme, tuple(range(n)), degree=degree, bound=EXACT)
    assert got.wrong == () and len(got.used) == n
    np.testing.assert_allclose(got.value, secret, rtol=0, atol=BUDGET / 10)


@pytest.mark.parametrize(("n", "degree", "most"), [(25, 12, 6), (64, 8, 27), (64, 15, 16)])
def test_many_liars_among_many_servers_are_named(n: int, degree: int, most: int) -> None:
    """Past what every subset can be tried for, the peeling locator finds the liars, large
    and small lies mixed: up to the correctable number ``(n - degree - 1) // 2`` at 25 and
    at 64 servers with degree 8; at degree 15 up to 16 of the 24 (5 of 5 draws; from 20 on
    some draws are refused rather than corrected, which the agents fly as a fallback)."""
    scheme, secret, hi, lo = _shared(n, degree)
    gen = np.random.default_rng(7)
    for e in sorted({1, 2, 5, most}):
        liars = sorted(gen.choice(n, e, replace=False).tolist())
        got = decode(_lie(hi, liars, e), lo, scheme, tuple(range(n)), degree=degree)
        assert list(got.wrong) == liars, e
        np.testing.assert_allclose(got.value, secret, rtol=0, atol=BUDGET / 10)


def _counting_exact_checks(patch: pytest.MonkeyPatch) -> list[tuple[int, ...]]:
    """The drop sets :func:`decode` checks exactly, from now on (each as often as it is
    looked at)."""
    exact: list[tuple[int, ...]] = []
    misfit = decoding._Answers.misfit

    def counted(answers: decoding._Answers, drop: tuple[int, ...]) -> Any:
        exact.append(drop)
        return misfit(answers, drop)

    patch.setattr(decoding._Answers, "misfit", counted)
    return exact


def test_no_set_of_answers_makes_a_decode_work_without_bound() -> None:
    """One more liar than can be corrected at 64 servers, one lie large and the rest tiny
    (every drop set with the large liar passes the float64 screen): the decode refuses
    after at most CHECKS exact checks besides the peel's, and SCREENED screens."""
    n, degree = 64, 8
    scheme, _, hi, lo = _shared(n, degree)
    liars = list(range(0, 2 * ((n - degree - 1) // 2 + 1), 2))
    lied = hi.copy()
    lied[liars] *= 1.0 + 1e-12
    lied[liars[0]] *= 2.0
    screens: list[int] = []
    fits = decoding._fits

    def counted_fits(*args: Any) -> bool:
        screens.append(1)
        return fits(*args)

    with pytest.MonkeyPatch.context() as patch:
        exact = _counting_exact_checks(patch)
        patch.setattr(decoding, "_fits", counted_fits)
        with pytest.raises(ReconstructionError, match="beyond what can be corrected"):
            decode(lied, lo, scheme, tuple(range(n)), degree=degree)
    peel = 2 * ((n - degree - 1) // 2) + 1  # a misfit and a check per sender peeled
    assert len(exact) <= 1 + peel + decoding.CHECKS
    assert len(screens) <= decoding.SCREENED


@pytest.mark.parametrize("degree", [3, 4])
def test_every_correctable_set_of_liars_among_13_is_found_past_the_screen(degree: int) -> None:
    """13 servers: every drop set up to the correctable size (4) is screened in float64
    before its exact check. The lies the screen could lose are mixed sizes (1, 1e-6 and
    1e-12 of a share: next to the large one the small ones are below float64's resolution
    of the misfit): every number of liars up to 4, in 6 draws each, is named exactly."""
    scheme, secret, hi, lo = _shared(13, degree)
    gen = np.random.default_rng(11)
    for e in range(1, 5):
        for draw in range(6):
            liars = sorted(gen.choice(13, e, replace=False).tolist())
            got = decode(_lie(hi, liars, draw), lo, scheme, tuple(range(13)), degree=degree)
            assert list(got.wrong) == liars, (e, draw)
            np.testing.assert_allclose(got.value, secret, rtol=0, atol=BUDGET / 10)


def test_shares_of_the_wrong_degree_are_refused_without_checking_every_set() -> None:
    """A dealer whose deal is not of the degree makes a check no drop set can read: each of
    the 1 092 sets used to be checked exactly on every server (2.6 s of CPU each, the swarm
    stalled for seconds). The screen refuses them all: only the full set is checked. The
    strongest input against the screen, one share off by its size and four by 1e-12 (every
    set with the large one passes the screen), is checked at most on those 299 sets."""
    scheme = Scheme(default_points(13), 3)
    wrong_degree = Scheme(default_points(13), 6)
    hi, lo = share_dd(np.ones(8), wrong_degree, SeededGaussian(3), sigma=100.0)
    with pytest.MonkeyPatch.context() as patch:
        exact = _counting_exact_checks(patch)
        with pytest.raises(ReconstructionError, match="beyond what can be corrected"):
            decode(hi, lo, scheme, tuple(range(13)), degree=3)
    assert set(exact) == {()}
    _, _, hi, lo = _shared(13, 3)
    lied = hi.copy()
    lied[[1, 4, 7, 9, 12]] *= 1.0 + 1e-12
    lied[4] *= 2.0
    with pytest.MonkeyPatch.context() as patch:
        exact = _counting_exact_checks(patch)
        with pytest.raises(ReconstructionError, match="beyond what can be corrected"):
            decode(lied, lo, scheme, tuple(range(13)), degree=3)
    checked = set(exact) - {()}
    assert 0 < len(checked) <= sum(math.comb(12, k) for k in range(4))
    assert all(4 in drop for drop in checked)


@pytest.mark.parametrize("seed", range(4))
def test_liars_that_steer_the_locator_onto_an_honest_sender_frame_nobody(seed: int) -> None:
    """The strongest lie against the peel: the liars' errors are the projection, onto their
    own relation columns, of an honest sender's column, so the misfit looks as much like
    that sender's as e liars can make it. The decode then names exactly the liars or
    refuses; it never names the honest sender or returns a wrong value."""
    n, degree, e = 64, 8, 6
    scheme, secret, hi, lo = _shared(n, degree, seed)
    gen = np.random.default_rng(seed)
    framed = int(gen.integers(degree + 1))  # a base sender: its column spans every relation
    others = [j for j in range(n) if j != framed]
    liars = sorted(gen.choice(others, e, replace=False).tolist())
    rel = decoding.relations(scheme.points, tuple(range(n)), degree)
    _, scale = decoding.residuals(hi, lo, rel)
    columns = rel.hi / np.max(scale, axis=1)[:, None]
    errors, *_ = np.linalg.lstsq(columns[:, liars], columns[:, framed], rcond=None)
    lied = lo.copy()  # the misfit a million times the tolerance, in the low words
    lied[liars] += errors[:, None] * 1e6 * EXACT / np.max(np.abs(columns[:, framed]))
    try:
        got = decode(hi, lied, scheme, tuple(range(n)), degree=degree)
    except ReconstructionError:
        return
    assert list(got.wrong) == liars
    np.testing.assert_allclose(got.value, secret, rtol=0, atol=BUDGET / 10)


@cases(40)
@given(
    numerators=st.lists(
        st.integers(-4000, 4000).filter(bool), min_size=5, max_size=24, unique=True
    ),
    shift=st.integers(0, 12),
    degree=st.integers(1, 10),
)
def test_relations_are_exact_for_any_dyadic_points(
    numerators: list[int], shift: int, degree: int
) -> None:
    """The relations are computed in integers (points scaled by a power of two): on the
    exact values of any polynomial of the degree they vanish to double-double rounding."""
    points = tuple(k / 2.0**shift for k in numerators)
    if len(points) < degree + 2:
        return
    rel = decoding.relations(points, tuple(range(len(points))), degree)
    coeffs = [
        Fraction(int(c)) for c in np.random.default_rng(len(points)).integers(-9, 9, degree + 1)
    ]
    values = [sum(c * Fraction(x) ** k for k, c in enumerate(coeffs)) for x in points]
    for r in range(rel.hi.shape[0]):
        weights = [Fraction(h) + Fraction(w) for h, w in zip(rel.hi[r], rel.lo[r], strict=True)]
        terms = [w * v for w, v in zip(weights, values, strict=True)]
        total: Fraction = sum(terms, Fraction(0))
        size: Fraction = sum((abs(x) for x in terms), Fraction(0))
        assert abs(total) <= size / 2**100
    # every weight outside a relation's members is zero: its value is summed over them only
    outside = np.ones_like(rel.hi, dtype=bool)
    np.put_along_axis(outside, rel.members, False, axis=1)
    assert not rel.hi[outside].any() and not rel.lo[outside].any()


@pytest.mark.parametrize(("n", "degree"), [(25, 4), (40, 9), (64, 8)])
def test_relation_values_over_members_equal_the_sums_over_every_share(n: int, degree: int) -> None:
    """Many servers take the exact sums (their largest weights and shares sit apart); those
    run over each relation's d + 2 members, and give what the sums over all n would."""
    points = default_points(n)
    rel = decoding.relations(points, tuple(range(n)), degree)
    rng = np.random.default_rng(n)
    hi = rng.normal(size=(n, 300)) * np.abs(np.array(points))[:, None] ** degree
    lo = hi * rng.uniform(-1e-17, 1e-17, size=hi.shape)
    fast = decoding.relation_values(hi, lo, rel)
    every = weighted_sums_dd((rel.hi, rel.lo), (hi, lo))
    scale = np.abs(rel.hi) @ np.abs(hi)
    assert np.max(np.abs((fast[0] - every[0]) + (fast[1] - every[1])) / scale) < 2.0**-100
