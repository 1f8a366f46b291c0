"""Share recovery for a restarted server, and the zero-mask dealers' agreement check."""

from __future__ import annotations

import itertools
import random
from typing import Any

import numpy as np
import pytest

from swarmshare.protocol.arithmetic import Context, Noise
from swarmshare.protocol.crypto import NodeKeys, mask_seed, pairwise_key
from swarmshare.protocol.dealing import deal_zero
from swarmshare.protocol.decoding import EXACT, decode, relation_values, relations
from swarmshare.protocol.errors import SchemeError
from swarmshare.protocol.exact import share_dd, two_sum
from swarmshare.protocol.recovery import (
    COMPUTED,
    DEALT,
    MASK_RATIO,
    Tried,
    agree,
    agreement_tolerance,
    answer,
    check_helpers,
    combine,
    confirmed,
    context,
    lagrange_at,
    mask_sigma,
    next_helpers,
)
from swarmshare.protocol.rng import ChaChaGaussian, SeededGaussian
from swarmshare.protocol.rounds import Failed, Finished, Machine, Output
from swarmshare.protocol.sharing import Scheme, default_points, reconstruct, share

N, T = 13, 4
SCHEME = Scheme(default_points(N), T)
#: The recovered share against a fresh evaluation of the sharing polynomial.
RECOVERY_RTOL = 1e-12


def seeds_for(helpers: tuple[int, ...], seed: int) -> dict[int, dict[int, bytes]]:
    """Symmetric pairwise seeds: ``seeds[j][k] == seeds[k][j]`` (what mask_seed gives)."""
    gen = np.random.default_rng(seed)
    pair = {(j, k): gen.bytes(32) for j, k in itertools.combinations(sorted(helpers), 2)}
    return {j: {k: pair[(min(j, k), max(j, k))] for k in helpers if k != j} for j in helpers}


def recover_dd(
    shares: dict[str, Any],
    requester: int,
    helpers: tuple[int, ...],
    *,
    coefficient_scale: float,
    seed: int = 0,
    lie: tuple[int, float] | None = None,
) -> dict[str, tuple[np.ndarray, np.ndarray]]:
    """Every helper answers (helper ``lie[0]`` adding ``lie[1]`` to its answers), the
    requester combines, all in memory: double-doubles by item. ``shares[name][j]`` is
    helper j's share, float64 or double-double."""
    seeds = seeds_for(helpers, seed)
    sigma = mask_sigma(SCHEME, helpers, requester, coefficient_scale=coefficient_scale)
    answers = {
        j: answer(
            {name: s[j] for name, s in shares.items()},
            scheme=SCHEME,
            party=j,
            requester=requester,
            helpers=helpers,
            seeds=seeds[j],
            sigmas=dict.fromkeys(shares, sigma),
        )
        for j in helpers
    }
    if lie is not None:
        liar, amount = lie
        for name, (hi, mid, lo) in answers[liar].items():
            top, carry = two_sum(hi, np.full(hi.shape, amount))
            middle, rest = two_sum(mid, carry)
            answers[liar][name] = (top, middle, lo + rest)
    return combine(answers, sorted(shares))


def recover(
    shares: dict[str, np.ndarray],
    requester: int,
    helpers: tuple[int, ...],
    *,
    coefficient_scale: float,
    seed: int = 0,
) -> dict[str, np.ndarray]:
    """:func:`recover_dd`, each share rounded to float64."""
    got = recover_dd(shares, requester, helpers, coefficient_scale=coefficient_scale, seed=seed)
    return {name: hi + lo for name, (hi, lo) in got.items()}


@pytest.mark.parametrize(
    ("requester", "helpers", "degree"),
    [
        (0, (1, 2, 3, 4, 5), T),  # lowest point, neighbours as helpers
        (12, (0, 1, 2, 3, 4), T),  # largest point from the smallest: an extrapolation
        (5, (0, 2, 4, 6, 8, 10, 12), T),  # more helpers than needed
        (7, (0, 1, 2, 3, 4, 5, 6, 8, 9), 2 * T),  # a degree-2t zero mask
    ],
)
def test_recovered_share_is_the_polynomial_at_the_requesters_point(
    requester: int, helpers: tuple[int, ...], degree: int
) -> None:
    gen = np.random.default_rng(requester)
    sigma = 10.0
    secret = gen.normal(0.0, 1.0, (12, 40))
    zero = np.zeros((64, 12))
    shares = {
        "gain": share(secret, SCHEME, SeededGaussian(1), sigma=sigma),
        "zero.3": share(zero, SCHEME, SeededGaussian(2), sigma=sigma, degree=2 * T),
    }
    if degree == T:
        del shares["zero.3"]
    got = recover(shares, requester, helpers, coefficient_scale=sigma)
    for name, s in shares.items():
        want = s[requester]  # the fresh evaluation at the requester's point
        # relative to the shares it came from: their float64 rounding is what remains
        scale = np.max(np.abs(s[[requester, *helpers]]))
        error = np.max(np.abs(got[name] - want)) / scale
        assert error <= RECOVERY_RTOL, (name, error)


def test_recovered_share_reconstructs_with_the_others() -> None:
    """The recovered share takes the lost one's place in a reconstruction."""
    secret = np.random.default_rng(3).normal(0.0, 1.0, (6, 6))
    shares = share(secret, SCHEME, SeededGaussian(4), sigma=10.0)
    got = recover({"g": shares}, 2, (6, 7, 8, 9, 10), coefficient_scale=10.0)["g"]
    parties = (2, 11, 12, 0, 1)
    rows = np.stack([got if p == 2 else shares[p] for p in parties])
    assert np.allclose(reconstruct(rows, SCHEME, parties), secret, rtol=0, atol=1e-9)


def test_lagrange_weights_evaluate_at_the_target() -> None:
    hi, lo = lagrange_at(SCHEME.points, (1, 4, 6, 9, 11), 3)
    coeffs = np.random.default_rng(5).normal(size=T + 1)
    values = np.array([np.polyval(coeffs, SCHEME.points[h]) for h in (1, 4, 6, 9, 11)])
    assert float((hi + lo) @ values) == pytest.approx(np.polyval(coeffs, SCHEME.points[3]))
    assert np.all(np.abs(lo) <= 1e-15 * np.abs(hi))


def _correlation(a: np.ndarray, b: np.ndarray) -> float:
    return float(np.corrcoef(a.ravel(), b.ravel())[0, 1])


def test_a_single_answer_is_uncorrelated_with_the_weighted_share() -> None:
    """Over many recoveries, one helper's answer carries no trace of lambda_j s_j at the
    chosen mask scale (and the same test sees it at once without a mask)."""
    requester, helpers, j = 0, (1, 2, 3, 4, 5), 3
    scale = 10.0
    sigma = mask_sigma(SCHEME, helpers, requester, coefficient_scale=scale)
    w_hi, _ = lagrange_at(SCHEME.points, helpers, requester)
    lam = float(w_hi[helpers.index(j)])
    weighted, masked, bare = [], [], []
    for trial in range(200):
        secret = np.random.default_rng(trial).normal(0.0, 1.0, (50,))
        s = share(secret, SCHEME, SeededGaussian(trial), sigma=scale)[j]
        seeds = seeds_for(helpers, 1000 + trial)[j]

        def answered(mask: float, s: np.ndarray = s, seeds: dict[int, bytes] = seeds) -> np.ndarray:
            hi, mid, lo = answer(
                {"g": s},
                scheme=SCHEME,
                party=j,
                requester=requester,
                helpers=helpers,
                seeds=seeds,
                sigmas={"g": mask},
            )["g"]
            return hi + (mid + lo)

        plain = answered(0.0)
        weighted.append(lam * s)
        masked.append(answered(sigma))
        bare.append(plain)
    count = 200 * 50
    assert abs(_correlation(np.array(masked), np.array(weighted))) < 4.0 / np.sqrt(count)
    assert _correlation(np.array(bare), np.array(weighted)) > 0.999
    assert np.std(masked) > 0.1 * MASK_RATIO * np.std(weighted)


def test_a_coalition_with_the_requester_learns_only_the_honest_sum() -> None:
    """The requester and t - 1 helpers strip every mask they can derive from the two honest
    helpers' answers: each residue is still masked; only their sum is clear."""
    requester, helpers = 6, (0, 1, 2, 3, 4)
    coalition, honest = (0, 1, 2), (3, 4)  # with the requester: t servers
    scale = 10.0
    sigma = mask_sigma(SCHEME, helpers, requester, coefficient_scale=scale)
    w_hi, w_lo = lagrange_at(SCHEME.points, helpers, requester)
    lam = {h: float(w_hi[k] + w_lo[k]) for k, h in enumerate(helpers)}
    residues: dict[int, list[np.ndarray]] = {3: [], 4: []}
    weighted: dict[int, list[np.ndarray]] = {3: [], 4: []}
    for trial in range(100):
        secret = np.random.default_rng(trial).normal(0.0, 1.0, (40,))
        shares = share(secret, SCHEME, SeededGaussian(trial), sigma=scale)
        seeds = seeds_for(helpers, 500 + trial)
        for h in honest:
            hi, mid, lo = answer(
                {"g": shares[h]},
                scheme=SCHEME,
                party=h,
                requester=requester,
                helpers=helpers,
                seeds=seeds[h],
                sigmas={"g": sigma},
            )["g"]
            known = sum(
                (1.0 if h < c else -1.0) * sigma * ChaChaGaussian(seeds[h][c]).normal((40,))
                for c in coalition
            )
            residues[h].append(hi + (mid + lo) - known)
            weighted[h].append(lam[h] * shares[h])
        total = residues[3][-1] + residues[4][-1]
        # (float64 residues of sigma-sized numbers: the requester's own sum is exact)
        assert np.allclose(total, weighted[3][-1] + weighted[4][-1], rtol=0, atol=1e-14 * sigma)
    for h in honest:
        corr = _correlation(np.array(residues[h]), np.array(weighted[h]))
        assert abs(corr) < 4.0 / np.sqrt(100 * 40), (h, corr)


def test_helpers_with_different_seeds_give_garbage_not_a_share() -> None:
    """Masks cancel only when both helpers of every pair derived the same seed."""
    helpers = (1, 2, 3, 4, 5)
    s = share(np.ones(8), SCHEME, SeededGaussian(6), sigma=10.0)
    sigma = mask_sigma(SCHEME, helpers, 0, coefficient_scale=10.0)
    seeds = seeds_for(helpers, 7)
    seeds[2] = seeds_for(helpers, 8)[2]  # helper 2 was told another context
    answers = {
        j: answer(
            {"g": s[j]},
            scheme=SCHEME,
            party=j,
            requester=0,
            helpers=helpers,
            seeds=seeds[j],
            sigmas={"g": sigma},
        )
        for j in helpers
    }
    hi, lo = combine(answers, ["g"])["g"]
    got = hi + lo
    assert np.max(np.abs(got - s[0])) > 1e3 * np.max(np.abs(s[0]))


def test_context_binds_requester_nonce_helpers_and_items() -> None:
    base = context(0, 7, (1, 2, 3, 4, 5), ["gain"])
    assert context(0, 7, (5, 4, 3, 2, 1), ["gain"]) == base  # a set, in any order
    for other in (
        context(1, 7, (2, 3, 4, 5, 6), ["gain"]),
        context(0, 8, (1, 2, 3, 4, 5), ["gain"]),
        context(0, 7, (1, 2, 3, 4, 6), ["gain"]),
        context(0, 7, (1, 2, 3, 4, 5), ["gain", "zero.1"]),
    ):
        assert other != base


def test_mask_seeds_are_pairwise_and_separate_from_channel_keys() -> None:
    a, b, c = (NodeKeys.generate(f"server-{k}") for k in range(3))
    ctx = context(2, 9, (0, 1, 3, 4, 5), ["gain"])
    ab = mask_seed(a, b.public(), mission="m", context=ctx)
    assert mask_seed(b, a.public(), mission="m", context=ctx) == ab
    assert len(ab) == 32
    assert mask_seed(a, b.public(), mission="m", context=ctx + b"x") != ab
    assert mask_seed(a, c.public(), mission="m", context=ctx) != ab
    assert mask_seed(a, b.public(), mission="other", context=ctx) != ab
    assert pairwise_key(a, b.public(), mission="m") != ab
    with pytest.raises(SchemeError):
        mask_seed(a, a.public(), mission="m", context=ctx)


@pytest.mark.parametrize(
    ("requester", "helpers", "degree", "names"),
    [
        (0, (1, 2, 3, 4), T, "needs 5"),
        (0, (1, 2, 3, 4, 5, 6, 7, 8), 2 * T, "needs 9"),
        (0, (0, 1, 2, 3, 4), T, "its own share"),
        (0, (1, 1, 2, 3, 4), T, "distinct"),
        (0, (1, 2, 3, 4, 13), T, "distinct server ids"),
        (13, (1, 2, 3, 4, 5), T, "requester 13"),
    ],
)
def test_unusable_helper_sets_are_refused(
    requester: int, helpers: tuple[int, ...], degree: int, names: str
) -> None:
    with pytest.raises(SchemeError, match=names):
        check_helpers(SCHEME, requester, helpers, degree=degree)


def test_answer_refuses_a_request_it_is_not_part_of() -> None:
    with pytest.raises(SchemeError, match="not in the helper set"):
        answer(
            {"g": np.zeros(3)},
            scheme=SCHEME,
            party=9,
            requester=0,
            helpers=(1, 2, 3, 4, 5),
            seeds={},
            sigmas={"g": 1.0},
        )


# -- zero masks: dealers must agree ---------------------------------------------------------


def _run(machines: list[Machine], outputs: list[Output]) -> dict[int, object]:
    """Deliver every message until none is left; each server's result or error."""
    queue = [m for out in outputs for m in out.messages]
    events = [e for out in outputs for e in out.events]
    while queue:
        msg = queue.pop(0)
        out = machines[msg.recipient].receive(msg, now=0.0)
        queue.extend(out.messages)
        events.extend(out.events)
    results: dict[int, object] = {}
    for e in events:
        if isinstance(e, Finished):
            results[e.party] = e.result
        elif isinstance(e, Failed):
            results[e.party] = e.error
    return results


def test_a_server_whose_dealer_set_differs_fails_instead_of_mixing_sharings() -> None:
    """Server 0 has just restarted and counts itself a dealer; the others have not seen it
    yet and deal without it. Server 0 fails; the others' masks are one sharing of zero."""
    n, t = 7, 2
    scheme = Scheme(default_points(n), t)
    contexts = [Context(j, scheme, SeededGaussian(j), Noise()) for j in range(n)]
    for ctx in contexts:
        ctx.live = frozenset(range(n)) if ctx.party == 0 else frozenset(range(1, n))
    machines = [Machine(j, n) for j in range(n)]
    for machine in machines[1:]:
        machine.set_live(range(1, n))  # their rounds do not wait for server 0 either
    outputs = [
        machines[j].start("zero", 0, deal_zero(contexts[j], (4,), degree=2 * t, scale=5.0), now=0.0)
        for j in range(n)
    ]
    results = _run(machines, outputs)
    assert isinstance(results[0], SchemeError)
    assert "this server picked [0, 1, 2]" in str(results[0])
    others = tuple(range(1, n))
    masks = np.stack([np.asarray(results[j])[0] for j in others])  # (hi, lo): the hi parts
    assert np.allclose(reconstruct(masks, scheme, others, degree=2 * t), 0.0, atol=1e-9)
    assert np.std(masks) > 1.0


# -- checking the helpers: two disjoint sets must agree ---------------------------------------

FIRST, SECOND = (0, 1, 3, 4, 5), (6, 7, 8, 9, 10)
#: The paper mission's gain shares: entries up to ~50, coefficient scale ~7.5.
GAIN_SCALE = 7.5


def _masked(
    shares: tuple[np.ndarray, np.ndarray],
    helpers: tuple[int, ...],
    *,
    seed: int,
    lie: tuple[int, float] | None = None,
) -> tuple[tuple[np.ndarray, np.ndarray], float]:
    """Server 2's share recovered from ``helpers`` (one of them adding ``lie``), and the
    masks' std."""
    per_server = list(zip(*shares, strict=True))
    got = recover_dd(
        {"g": per_server}, 2, helpers, coefficient_scale=GAIN_SCALE, seed=seed, lie=lie
    )
    return got["g"], mask_sigma(SCHEME, helpers, 2, coefficient_scale=GAIN_SCALE)


@pytest.mark.parametrize("seed", range(4))
def test_disjoint_helper_sets_agree_to_the_tolerance_and_a_lie_past_it_is_caught(
    seed: int,
) -> None:
    """Honest gain shares (double-double, on one polynomial) recovered from two disjoint
    sets differ far inside :func:`agreement_tolerance`. The largest lie the check accepts
    moves the share by that tolerance (~5e-18 for these masks, against entries up to 50);
    twice it is caught."""
    secret = np.random.default_rng(seed).normal(0.0, 20.0, 600)
    shares = share_dd(secret, SCHEME, SeededGaussian(seed), sigma=GAIN_SCALE)
    a, s1 = _masked(shares, FIRST, seed=seed)
    b, s2 = _masked(shares, SECOND, seed=seed + 100)
    tolerance = agreement_tolerance(max(s1, s2), len(FIRST), consistency=COMPUTED)
    difference = np.max(np.abs((a[0] - b[0]) + (a[1] - b[1])))
    assert difference <= tolerance / 100, (difference, tolerance)
    assert agree(a, b, tolerance=tolerance)
    assert tolerance < 1e-17
    for liar in (6, 10):
        lied, _ = _masked(shares, SECOND, seed=seed + 100, lie=(liar, 2 * tolerance))
        assert not agree(a, lied, tolerance=tolerance)


#: Helper sets of 9 for a degree-2t zero mask of server 2 (no helper in all three).
MASK_SETS = (
    (0, 1, 3, 4, 5, 6, 7, 8, 9),
    (1, 3, 4, 5, 6, 7, 10, 11, 12),
    (0, 4, 5, 6, 8, 9, 10, 11, 12),
)


@pytest.mark.parametrize("seed", range(3))
def test_a_recovered_zero_mask_is_exact_enough_for_the_agents_check(seed: int) -> None:
    """A zero-mask share recovered from answers masked a million times its size keeps it
    to 2^-90 (three-word answers; with two words it kept only 2^-72, the agents' output
    tolerance itself, and an honest server's output was at times named). Put in place of
    the true share, every relation of the 13 shares holds within 2^-80 of its scale, and
    nobody is named. Recoveries from different sets agree far inside the tolerance, and a
    lie of twice it is caught."""
    hi, lo = share_dd(np.zeros(768), SCHEME, SeededGaussian(seed), sigma=1.0, degree=2 * T)
    per_server = list(zip(hi, lo, strict=True))
    got, sigmas = [], []
    for k, helpers in enumerate(MASK_SETS):
        recovered = recover_dd({"z": per_server}, 2, helpers, coefficient_scale=1.0, seed=k)
        got.append(recovered["z"])
        sigmas.append(mask_sigma(SCHEME, helpers, 2, coefficient_scale=1.0))
    error = (got[0][0] - hi[2]) + (got[0][1] - lo[2])
    assert np.max(np.abs(error)) < 2.0**-90 * np.max(np.abs(hi[2]))
    hi[2], lo[2] = got[0]
    parties = tuple(range(N))
    rel = relations(SCHEME.points, parties, 2 * T)
    scale = np.abs(rel.hi) @ np.abs(hi)
    assert np.all(np.abs(relation_values(hi, lo, rel)[0]) < 2.0**-80 * scale)
    assert decode(hi, lo, SCHEME, parties, degree=2 * T, bound=EXACT).wrong == ()
    tolerance = agreement_tolerance(max(sigmas), 9, consistency=DEALT)
    for other in got[1:]:
        difference = np.max(np.abs((got[0][0] - other[0]) + (got[0][1] - other[1])))
        assert difference <= tolerance / 100, (difference, tolerance)
    lied = recover_dd(
        {"z": per_server}, 2, MASK_SETS[1], coefficient_scale=1.0, seed=1, lie=(5, 2 * tolerance)
    )["z"]
    assert not agree(got[0], lied, tolerance=tolerance)


def _check(liar: int | None, lies: str, seed: int, candidates: int, size: int) -> tuple[int, bool]:
    """Run the helper-set choice against one liar: how many sets until a group of them
    agreed with no helper in common, and whether what they agreed on is the true share."""
    rng = random.Random(seed)
    tried: list[Tried] = []
    values: list[int] = []
    for attempt in range(1, CHECKED_SETS + 1):
        helpers = next_helpers(range(candidates), size, tried, rng)
        lie = 1 if lies == "the same" else 100 + attempt
        value = lie if liar in helpers else 0
        cls = values.index(value) if value in values else len(values)
        values.append(value)
        tried.append((helpers, cls))
        group = confirmed(tried)
        if group is not None:
            return attempt, all(values[k] == 0 for k in group)
    raise AssertionError(f"nothing confirmed in {CHECKED_SETS} sets: {tried}")


#: services.nodes.rejoin.CHECKED_ATTEMPTS.
CHECKED_SETS = 16


@pytest.mark.parametrize("lies", ["the same", "differently"])
@pytest.mark.parametrize(
    ("size", "honest_sets", "most_sets"),
    [(5, 2, 5), (9, 4, 13)],
    ids=["gain share, degree t", "zero mask, degree 2t"],
)
def test_one_lying_helper_never_gets_its_share_confirmed(
    lies: str, size: int, honest_sets: int, most_sets: int
) -> None:
    """Whoever of 12 candidates lies, and whether it adds the same amount to every set it
    is in or a new one each time, the true share is confirmed, within ``most_sets`` sets;
    with nobody lying, in the fewest sets that can have no helper in common."""
    counts = []
    for liar in [None, *range(12)]:
        for seed in range(3):
            sets, true = _check(liar, lies, seed, 12, size)
            assert true, (liar, seed)
            counts.append(sets)
    assert max(counts) <= most_sets, counts
    assert counts[:3] == [honest_sets] * 3  # nobody lies


def test_a_group_of_agreeing_sets_confirms_only_without_a_common_helper() -> None:
    """Agreeing sets confirm once no helper is in all of them (the whole class is the
    group); four sets that all have helper 0 do not (helper 0 alone could have made them
    agree), and a fifth without it does."""
    assert confirmed([((0, 1), 0), ((1, 2), 0), ((2, 3), 0)]) == (0, 1, 2)
    assert confirmed([((0, 1), 0), ((2, 3), 1)]) is None
    shared = [(tuple(sorted({0, *rest})), 0) for rest in ((1, 2, 3), (4, 5, 6), (7, 8), (9, 1))]
    assert confirmed(shared) is None
    assert confirmed([*shared, ((1, 2, 3), 0)]) == (0, 1, 2, 3, 4)
