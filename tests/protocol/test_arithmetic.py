"""Secure multiplication (both protocols) and the masked solve against plaintext."""

from __future__ import annotations

from collections.abc import Callable, Generator, Mapping
from typing import Any

import numpy as np
import pytest
from hypothesis import given, settings
from hypothesis import strategies as st

from swarmshare.protocol.arithmetic import Context, Noise, agree, flush_checks, open_values
from swarmshare.protocol.dealing import ZERO_CHECKS, DealtWrong, deal_random, deal_zero
from swarmshare.protocol.decoding import EXACT, decode, relations, residuals
from swarmshare.protocol.errors import LocalError, SchemeError, SwarmshareError
from swarmshare.protocol.exact import DoubleDouble, reconstruct_dd, share_dd
from swarmshare.protocol.faults import biased_zero_deal, raised_degree_deal, wrong_share_deal
from swarmshare.protocol.multiplication import generate_triples, masked_solve, multiply, take_triple
from swarmshare.protocol.rng import SeededGaussian
from swarmshare.protocol.rounds import Exchange, Machine, Program, Received
from swarmshare.protocol.sharing import Scheme, default_points
from swarmshare.protocol.simulation import Bus, Faults
from tests.attacks import Deal, dealing

N, T = 13, 4
SCHEME = Scheme(default_points(N), T)
NMSE_MAX = 1e-12


def nmse(got: np.ndarray, want: np.ndarray) -> float:
    return float(np.mean((got - want) ** 2) / np.mean(want**2))


def parts(shares: DoubleDouble) -> list[DoubleDouble]:
    """Each server's double-double share, from :func:`share_dd`'s ``(n, ...)`` arrays."""
    return list(zip(shares[0], shares[1], strict=True))


def value_of(shares: Mapping[int, DoubleDouble], scheme: Scheme) -> np.ndarray:
    """The value of the servers' degree-t double-double shares."""
    parties = tuple(sorted(shares))
    hi, lo = (np.stack([shares[j][k] for j in parties]) for k in (0, 1))
    return reconstruct_dd(hi, lo, scheme, parties, degree=scheme.threshold)


def setup(seed: int = 0, faults: Faults | None = None) -> tuple[list[Context], Bus]:
    contexts = [Context(j, SCHEME, SeededGaussian(seed + j), Noise()) for j in range(N)]
    bus = Bus([Machine(j, N) for j in range(N)], faults=faults)
    return contexts, bus


@pytest.mark.parametrize("protocol", ["beaver", "reshare"])
@pytest.mark.parametrize("shapes", [((12, 24), (24, 1)), ((4, 4), (4, 4))])
def test_product_matches_plaintext(protocol: str, shapes: tuple[tuple[int, ...], ...]) -> None:
    """Both protocols' products are exact, and their shares lie on one polynomial to ~eps^2:
    at the precision the next opening is decoded at (a product that left them off by a
    float64 rounding would show every share wrong there)."""
    gen = np.random.default_rng(1)
    x, y = gen.normal(0, 3, shapes[0]), gen.normal(0, 3, shapes[1])
    xs = parts(share_dd(x, SCHEME, SeededGaussian(2), sigma=3.0))
    ys = parts(share_dd(y, SCHEME, SeededGaussian(3), sigma=3.0))
    contexts, bus = setup(faults=Faults(reorder=True, duplicate=0.2, seed=4))

    def program(j: int) -> Generator[Exchange, Received, DoubleDouble]:
        out = yield from multiply(contexts[j], protocol, {"z": (xs[j], ys[j])}, {"z": (3.0, 3.0)})
        return out["z"]

    got = bus.run("mul", 0, program)
    z = value_of(got, SCHEME)
    assert nmse(z, x @ y) <= 1e-28
    parties = tuple(range(N))
    hi, lo = (np.stack([got[j][k].reshape(-1) for j in parties]) for k in (0, 1))
    assert decode(hi, lo, SCHEME, parties, degree=T, bound=EXACT).wrong == ()


def test_a_beaver_product_over_a_long_inner_dimension_keeps_its_shares_on_one_polynomial() -> None:
    """The gain computation's products of 16-agent teams (inner dimension 320, entries over
    three decades): four slices of each factor left the product's shares 2^-72 off one
    polynomial, at the tolerance its next opening is decoded at, and honest openings failed.
    Five keep them 2^-92 off (every entry against its own relation's scale)."""
    scheme, k = Scheme(default_points(5), 1), 320
    gen = np.random.default_rng(3)
    spread = np.geomspace(1.0, 1e3, k)
    x, y = gen.normal(0, 1, (32, k)) * spread, gen.normal(0, 1, (k, k)) / spread[:, None]
    sx, sy = (float(np.sqrt(np.mean(v**2))) for v in (x, y))
    xs = parts(share_dd(x, scheme, SeededGaussian(4), sigma=sx))
    ys = parts(share_dd(y, scheme, SeededGaussian(5), sigma=sy))
    contexts = [Context(j, scheme, SeededGaussian(10 + j), Noise()) for j in range(5)]
    bus = Bus([Machine(j, 5) for j in range(5)])

    def program(j: int) -> Generator[Exchange, Received, DoubleDouble]:
        out = yield from multiply(contexts[j], "beaver", {"z": (xs[j], ys[j])}, {"z": (sx, sy)})
        return out["z"]

    got = bus.run("mul", 0, program)
    parties = tuple(range(5))
    hi, lo = (np.stack([got[j][part].reshape(-1) for j in parties]) for part in (0, 1))
    off, scale = residuals(hi, lo, relations(scheme.points, parties, 1))
    assert np.max(off / scale) <= 2.0**-86
    assert nmse(value_of(got, scheme), x @ y) <= 1e-28


def test_a_re_sharing_of_a_large_matrix_passes_its_own_checks() -> None:
    """The re-sharing check combines every entry of the product (here 480^2, the gain
    computation's H for 24 agents): the combination must not round by more than the check
    tolerates (a float64 sum over them did, and every 24-agent gain computation failed)."""
    scheme = Scheme(default_points(5), 1)
    gen = np.random.default_rng(5)
    x, y = gen.normal(0, 1, (480, 480)), gen.normal(0, 1, (480, 480))
    xs = parts(share_dd(x, scheme, SeededGaussian(6), sigma=1.0))
    ys = parts(share_dd(y, scheme, SeededGaussian(7), sigma=1.0))
    contexts = [Context(j, scheme, SeededGaussian(j), Noise()) for j in range(5)]
    bus = Bus([Machine(j, 5) for j in range(5)])

    def program(j: int) -> Generator[Exchange, Received, DoubleDouble]:
        out = yield from multiply(contexts[j], "reshare", {"z": (xs[j], ys[j])}, {"z": (1, 1)})
        yield from flush_checks(contexts[j])
        return out["z"]

    got = bus.run("mul", 0, program)
    z = value_of(got, scheme)
    assert nmse(z, x @ y) <= NMSE_MAX
    assert not any(ctx.flagged for ctx in contexts)


def test_triples_are_valid_products() -> None:
    contexts, bus = setup(seed=9)
    made = bus.run("triples", 0, lambda j: generate_triples(contexts[j], [((3, 5), (5, 2))]))
    parties = tuple(range(N))
    a = value_of({j: made[j][0].a for j in parties}, SCHEME)
    b = value_of({j: made[j][0].b for j in parties}, SCHEME)
    c = value_of({j: made[j][0].c for j in parties}, SCHEME)
    assert nmse(c, a @ b) <= NMSE_MAX
    assert np.std(a) > 0.3  # unit-variance masks, not zeros


def test_beaver_survives_a_lost_server_and_lost_messages() -> None:
    gen = np.random.default_rng(5)
    x, y = gen.normal(0, 1, (4, 4)), gen.normal(0, 1, (4, 4))
    xs = parts(share_dd(x, SCHEME, SeededGaussian(6), sigma=1.0))
    ys = parts(share_dd(y, SCHEME, SeededGaussian(7), sigma=1.0))
    contexts, bus = setup()
    # the online phase is what must tolerate loss; triples are made beforehand
    made = bus.run("triples", 0, lambda j: generate_triples(contexts[j], [((4, 4), (4, 4))]))
    for j, triples in made.items():
        contexts[j].triples.extend(triples)
    bus.faults = Faults(reorder=True, drop=0.05, seed=8)
    down = frozenset({12})
    bus.down = down
    for ctx in contexts:
        ctx.live = frozenset(range(N)) - down
    for m in bus.machines:
        m.set_live(range(N - 1))

    def program(j: int) -> Generator[Exchange, Received, DoubleDouble]:
        out = yield from multiply(contexts[j], "beaver", {"z": (xs[j], ys[j])}, {"z": (1.0, 1.0)})
        return out["z"]

    got = bus.run("mul", 0, program)
    z = value_of(got, SCHEME)
    assert nmse(z, x @ y) <= NMSE_MAX


@pytest.mark.parametrize("caught", [frozenset(), frozenset({0, 5})])
def test_an_opening_among_many_servers_is_decoded_from_3t_plus_1_of_them(
    caught: frozenset[int],
) -> None:
    """25 servers, t = 4: the 13 lowest-numbered servers not caught lying send their
    shares of an opening, the others none (their shares would add bytes and decoding
    work, not safety). t of those 13 sending grossly wrong shares are corrected by every
    server and suspected, and nobody else; a server caught before is neither waited for nor
    heard, and the next one opens in its place."""
    n, t = 25, 4
    scheme = Scheme(default_points(n), t)
    x = np.random.default_rng(9).normal(0, 3, (6, 5))
    shares = parts(share_dd(x, scheme, SeededGaussian(10), sigma=3.0))
    contexts = [Context(j, scheme, SeededGaussian(j), Noise()) for j in range(n)]
    for ctx in contexts:
        ctx.flagged |= caught
    openers = sorted(set(range(n)) - caught)[: 3 * t + 1]
    liars = set(openers[-t:])
    bus = Bus([Machine(j, n) for j in range(n)], down=caught)

    def program(j: int) -> Generator[Exchange, Received, DoubleDouble]:
        hi, lo = shares[j]
        if j in liars:
            hi = hi + 1e3
        out = yield from open_values(contexts[j], {"x": (hi, lo)})
        return out["x"]

    got = bus.run("open", 0, program)
    assert bus.stats.messages == len(openers) * (n - 1)  # to every other server
    for j, (hi, lo) in got.items():
        assert np.max(np.abs((hi + lo) - x)) <= 1e-14 * np.max(np.abs(x))
        assert contexts[j].suspects == liars


def _masked_solve(
    m: np.ndarray,
    rhs: np.ndarray,
    rows: int,
    *,
    seed: int = 1,
    inverses: dict[int, DoubleDouble] | None = None,
) -> tuple[np.ndarray, int]:
    """Rows of M^-1 rhs computed on shares of M and rhs (refining ``inverses``, each
    server's share of an earlier solve's inverse, if given; the shares of this one's are
    left in it); and the rounds it took."""
    ms = parts(
        share_dd(m, SCHEME, SeededGaussian(seed), sigma=10.0 * float(np.sqrt(np.mean(m**2))))
    )
    rs = parts(
        share_dd(
            rhs, SCHEME, SeededGaussian(seed + 1), sigma=10.0 * float(np.sqrt(np.mean(rhs**2)))
        )
    )
    contexts, bus = setup(seed=seed, faults=Faults(reorder=True, seed=seed))

    earlier = {} if inverses is None else dict(inverses)

    def program(j: int) -> Generator[Exchange, Received, DoubleDouble]:
        solved, inverse = yield from masked_solve(
            contexts[j],
            ms[j],
            rs[j],
            rows=rows,
            matrix_scale=float(np.sqrt(np.mean(m**2))),
            rhs_scale=float(np.sqrt(np.mean(rhs**2))),
            inverse_scale=float(np.sqrt(np.mean(np.linalg.inv(m) ** 2))),
            inverse=earlier.get(j),
        )
        if inverses is not None:
            inverses[j] = inverse
        return solved

    got = bus.run("solve", 0, program)
    value = value_of(got, SCHEME)
    assert len(set(bus.stats.rounds.values())) == 1
    return value, bus.stats.rounds[0]


@pytest.mark.parametrize(("size", "condition"), [(4, 10.0), (12, 1e4), (60, 1e3)])
def test_masked_solve_is_exact_in_a_dozen_rounds(size: int, condition: float) -> None:
    """Any size and condition: 14 rounds (a cold-start Newton inverse of
    condition 1e4 takes ~30), and the error is what M's shares carry (~1e-12 of M, times
    its condition), not the random factors' condition, which the opened matrix's inverse
    multiplies."""
    gen = np.random.default_rng(size)
    basis, _ = np.linalg.qr(gen.normal(0, 1, (size, size)))
    m = basis @ np.diag(np.geomspace(1.0, condition, size)) @ basis.T
    m += 0.1 * gen.normal(0, 1, (size, size))  # not symmetric: any invertible M
    rhs = gen.normal(0, 1, (size, 5))
    rows = max(1, size // 4)
    got, rounds = _masked_solve(m, rhs, rows)
    assert rounds == 14
    assert nmse(got, np.linalg.solve(m, rhs)[:rows]) <= 1e-20 + (condition * 3e-12) ** 2


def test_a_solve_from_an_earlier_inverse_of_the_same_matrix_is_as_exact_in_three_rounds() -> None:
    """The per-step schedule's refined solve: given each server's share of the inverse an
    earlier solve of the same M found, the 11 rounds of the random deal, the masked opening
    and X0 are skipped, and the Newton step gives the rows as exactly as the cold solve."""
    gen = np.random.default_rng(12)
    basis, _ = np.linalg.qr(gen.normal(0, 1, (12, 12)))
    m = basis @ np.diag(np.geomspace(1.0, 1e3, 12)) @ basis.T
    rhs = gen.normal(0, 1, (12, 5))
    inverses: dict[int, DoubleDouble] = {}
    cold, cold_rounds = _masked_solve(m, rhs, 3, inverses=inverses)
    warm, warm_rounds = _masked_solve(m, 2.0 * rhs, 3, seed=5, inverses=inverses)
    want = np.linalg.solve(m, rhs)[:3]
    assert (cold_rounds, warm_rounds) == (14, 3)
    assert nmse(cold, want) <= 1e-20 + (1e3 * 3e-12) ** 2
    assert nmse(warm, 2.0 * want) <= 1e-20 + (1e3 * 3e-12) ** 2


def test_masked_solve_refuses_a_singular_matrix() -> None:
    gen = np.random.default_rng(3)
    root = gen.normal(0, 1, (6, 5))
    with pytest.raises(LocalError, match="singular"):
        _masked_solve(root @ root.T, gen.normal(0, 1, (6, 2)), 2)


# -- zero masks: a dealer that shares something other than zero ---------------------------


def _random_deal(
    change: dict[int, Callable[[int, dict[str, Any]], dict[str, Any]]], *, lie_in_checks: int = -1
) -> tuple[list[Context], dict[int, dict[str, DoubleDouble]]]:
    """A checked random deal by the 2t + 1 canonical dealers of 13 servers; ``change[d]``
    alters what dealer d deals to each server (given the recipient), and server
    ``lie_in_checks`` reports noise in every check opening."""
    contexts = [Context(j, SCHEME, SeededGaussian(90 + j), Noise()) for j in range(N)]
    bus = Bus([Machine(j, N) for j in range(N)])
    dealers = frozenset(range(2 * T + 1))

    def program(j: int) -> Deal:
        inner = deal_random(contexts[j], {"s": (6, 6)}, dealers)
        first = next(inner)
        outgoing = first.outgoing
        if j in change:
            outgoing = {p: change[j](p, dict(a)) for p, a in outgoing.items()}
        received = yield Exchange(outgoing, first.quorum, first.senders)
        try:
            while True:
                exchange = inner.send(received)
                if j == lie_in_checks and "coin" not in next(iter(exchange.outgoing.values())):
                    noise = np.random.default_rng(j).normal(0, 1e3, ZERO_CHECKS)
                    exchange = Exchange(
                        {p: {k: noise for k in a} for p, a in exchange.outgoing.items()},
                        exchange.quorum,
                        exchange.senders,
                    )
                received = yield exchange
        except StopIteration as done:
            return done.value

    return contexts, bus.run("deal", 0, program)


def _consistent(dealt: dict[int, dict[str, DoubleDouble]]) -> np.ndarray:
    parties = tuple(range(N))
    hi, lo = (np.stack([dealt[j]["s"][k].reshape(-1) for j in parties]) for k in (0, 1))
    decoded = decode(hi, lo, SCHEME, parties, degree=T)
    assert decoded.wrong == ()  # one degree-t sharing on every server
    return decoded.value


@pytest.mark.parametrize(("part", "shift"), [("s", 0.3), ("s.lo", 1e-14)])
def test_a_dealer_whose_random_sharing_is_off_its_polynomial_is_left_out_unnamed(
    part: str, shift: float
) -> None:
    """Dealer 3 shifts the shares it deals to servers 5 and 8 (as if they lied about them:
    which, one check cannot tell): grossly, or by ~eps of a share in its low parts only
    (what a float64 check cannot see, and would make every Beaver opening computed from it
    unreadable at the precision it is decoded at). It is left out, nobody is named, and the
    rest is still one sharing of a unit random matrix, exact to ~eps^2."""

    def shifted(p: int, arrays: dict[str, Any]) -> dict[str, Any]:
        if p in (5, 8):
            arrays[part] = arrays[part] + shift * np.abs(arrays["s"])
        return arrays

    contexts, dealt = _random_deal({3: shifted})
    assert all(not ctx.flagged for ctx in contexts)
    value = _consistent(dealt)
    assert 0.3 < np.std(value) < 3.0


def test_a_server_lying_in_every_check_is_suspected_and_the_deal_kept() -> None:
    """Server 6 opens wrong shares of every dealer's check: each server leaves it out of its
    own decodes (an opening's verdict is each server's own), and no dealer is dropped."""
    contexts, dealt = _random_deal({}, lie_in_checks=6)
    assert all(ctx.suspects == {6} and not ctx.flagged for ctx in contexts if ctx.party != 6)
    _consistent(dealt)


SCHEME_13_4 = Scheme(default_points(13), 4)


def _zero_deal(
    lying: Mapping[int, Callable[[dict[str, Any], int], dict[str, Any]]],
    *,
    seed: int,
    up: frozenset[int] = frozenset(range(13)),
    coin_liar: tuple[int, int] | None = None,
) -> tuple[list[Context], dict[int, Any]]:
    """A zero-mask deal (degree 2t, t = 4) on the ``up`` servers of 13, ``lying[d]``
    changing what dealer d deals to each recipient, and ``coin_liar = (liar, target)``
    sending ``target`` alone a wrong share of dealer 2's coin part: every server's masks,
    or the error its deal ended with."""
    n, t = 13, 4
    contexts = [Context(j, SCHEME_13_4, SeededGaussian(seed + j), Noise()) for j in range(n)]
    machines = [Machine(j, n) for j in range(n)]
    for j in up:
        contexts[j].live = up
        machines[j].set_live(up)
    bus = Bus(machines, down=frozenset(range(n)) - up)

    def deal(j: int) -> Deal:
        program = deal_zero(contexts[j], (64, 8), degree=2 * t, scale=1e5)
        if j in lying:
            program = dealing(program, lying[j])
        try:
            exchange = next(program)
            while True:
                mine = exchange.outgoing[j]
                if coin_liar and j == coin_liar[0] and "coin" in mine and "r" not in mine:
                    target = coin_liar[1]
                    coin = np.array(exchange.outgoing[target]["coin"], dtype=np.float64)
                    coin[2] += 1e3
                    outgoing = {
                        **exchange.outgoing,
                        target: {**exchange.outgoing[target], "coin": coin},
                    }
                    exchange = Exchange(outgoing, exchange.quorum, exchange.senders)
                exchange = program.send((yield exchange))
        except StopIteration as done:
            return done.value
        except SwarmshareError as error:
            return error

    return contexts, bus.run("zero", 0, deal)


def _zero(masks: dict[int, Any], scheme: Scheme) -> np.ndarray:
    """The value of the masks the servers hold, decoded (nobody wrong) from every server
    that holds some: must be a sharing of zero of degree 2t."""
    parties = tuple(j for j in sorted(masks) if not isinstance(masks[j], SwarmshareError))
    hi = np.stack([masks[j][0].reshape(-1) for j in parties])
    lo = np.stack([masks[j][1].reshape(-1) for j in parties])
    degree = 2 * scheme.threshold
    assert np.std(hi) > 1e5  # and they mask something
    if len(parties) == degree + 1:
        return reconstruct_dd(hi, lo, scheme, parties, degree=degree)
    decoded = decode(hi, lo, scheme, parties, degree=degree, bound=EXACT)
    assert decoded.wrong == ()
    return decoded.value


def test_honest_zero_masks_pass_their_checks() -> None:
    contexts, masks = _zero_deal({}, seed=60)
    assert all(not ctx.flagged and not ctx.suspects for ctx in contexts)
    assert np.max(np.abs(_zero(masks, SCHEME_13_4))) < 1e-12


@pytest.mark.parametrize("bias", [1.5, 1e-6])
def test_a_dealer_cannot_move_the_masks_off_zero(bias: float) -> None:
    """Dealer 2 of the canonical five deals every part R_k a sharing of its value plus
    ``bias`` (exactly, every share consistent: dealt whole, a sharing of zero so shifted
    would add ``bias`` to every control, where no agent could see it). The masks are
    ``sum x^k R_k``, zero at 0 whatever the R_k share: nobody is named, and they are a
    sharing of zero."""
    contexts, masks = _zero_deal({2: lambda a, _: biased_zero_deal(a, bias)}, seed=40)
    assert all(not ctx.flagged for ctx in contexts)
    assert np.max(np.abs(_zero(masks, SCHEME_13_4))) < 1e-12


@pytest.mark.parametrize("attack", ["raised degree", "scrambled"])
def test_a_dealer_whose_parts_are_not_of_their_degree_is_named_on_13_servers(
    attack: str,
) -> None:
    """n = 13, t = 4. Dealer 2 deals its parts (blinding included) one degree too high, or
    sends every server an unrelated share: no check of its deal reads at degree t. The 13
    answers correct any 4 lying openers, so the check is the dealer's doing: it is named by
    every server, left out, and the masks are a sharing of zero. (Dealt whole at degree 2t,
    13 answers corrected only 2, and such a dealer stopped every block it dealt in.)"""
    points = SCHEME_13_4.points
    gen = np.random.default_rng(1)

    def lie(a: dict[str, Any], p: int) -> dict[str, Any]:
        if attack == "scrambled":
            return {**a, "r": gen.normal(0.0, 1e9, a["r"].shape)}
        return raised_degree_deal(a, points[p], 4, 1e5)

    contexts, masks = _zero_deal({2: lie}, seed=80)
    assert all(ctx.flagged == {2} for ctx in contexts)
    assert not any(isinstance(m, DealtWrong) for m in masks.values())
    assert np.max(np.abs(_zero(masks, SCHEME_13_4))) < 1e-12


def test_a_dealer_giving_t_servers_wrong_shares_is_kept_and_they_know() -> None:
    """The strongest deal the check keeps: dealer 2 moves the shares it deals servers 9 to
    12 off their polynomials (4 = t of them: its check reads past them). It is not named
    and nobody is suspected (one dealer's check cannot tell a dealer's wrong share from a
    lying opener); each of the four sees that its own answer was read past, so it knows it
    holds no share (it recovers the block from the others) instead of answering the
    agents with a wrong one. The others hold a sharing of zero."""
    wronged = {9, 10, 11, 12}

    def lie(a: dict[str, Any], p: int) -> dict[str, Any]:
        return wrong_share_deal(a, 10.0) if p in wronged else a

    contexts, masks = _zero_deal({2: lie}, seed=20)
    assert all(not ctx.flagged and not ctx.suspects for ctx in contexts)
    assert {j for j, m in masks.items() if isinstance(m, DealtWrong)} == wronged
    assert np.max(np.abs(_zero(masks, SCHEME_13_4))) < 1e-12


@pytest.mark.parametrize("shorted", [1, 5])
def test_a_dealer_leaving_servers_out_of_its_deal_is_named_past_t_of_them(shorted: int) -> None:
    """Dealer 2 deals ``shorted`` servers no part (an incomplete deal). Up to t, the check
    reads from the rest and those servers know they hold nothing; past t the check cannot
    be read, with answers enough to blame the dealer (the shorted say so), and every server
    names it and leaves it out. Either way no deal fails."""
    left_out = set(range(13 - shorted, 13))

    def lie(a: dict[str, Any], p: int) -> dict[str, Any]:
        return {k: v for k, v in a.items() if k not in ("r", "r.lo")} if p in left_out else a

    contexts, masks = _zero_deal({2: lie}, seed=30)
    failed = {j for j, m in masks.items() if isinstance(m, DealtWrong)}
    if shorted <= 4:
        assert all(not ctx.flagged for ctx in contexts) and failed == left_out
    else:
        assert all(ctx.flagged == {2} for ctx in contexts) and not failed
    assert np.max(np.abs(_zero(masks, SCHEME_13_4))) < 1e-12


def test_a_dealer_naming_another_dealer_set_is_named_instead_of_stopping_the_deal() -> None:
    """Dealer 2 tells every server it dealt for another dealer set (which made every server
    fail the deal, for every block it dealt in): each counts it as having left it out, so
    it is named, and the masks are a sharing of zero."""
    contexts, masks = _zero_deal({2: lambda a, _: {**a, "dealers": np.arange(5.0) + 1}}, seed=35)
    assert all(ctx.flagged == {2} for ctx in contexts)
    assert np.max(np.abs(_zero(masks, SCHEME_13_4))) < 1e-12


def test_an_opener_splitting_the_coin_frames_no_dealer() -> None:
    """Dealer 2 deals servers 9 to 12 wrong shares of its coin part (t of them: every server
    can read the part past them) and server 3, an opener, sends server 0 alone a wrong share
    of that part too: server 0 cannot read it, and opens another coin than the rest. Its
    checks, and everyone's of its answers, are then of other combinations: read together
    with the rest they would look unreadable, and name honest dealers. Answers are read only
    with the same coin's: nobody is named or suspected, and the masks are a sharing of
    zero."""
    wronged = {9, 10, 11, 12}

    def coin_lie(a: dict[str, Any], p: int) -> dict[str, Any]:
        return {**a, "coin": a["coin"] + 1e3} if p in wronged else a

    contexts, masks = _zero_deal({2: coin_lie}, seed=50, coin_liar=(3, 0))
    assert isinstance(masks[0], SchemeError)  # it sits the block out
    assert all(not ctx.flagged for ctx in contexts)
    assert all(not ctx.suspects for ctx in contexts)
    assert np.max(np.abs(_zero(masks, SCHEME_13_4))) < 1e-12


def test_zero_masks_on_only_2t_plus_1_servers_cannot_blame_a_dealer() -> None:
    """4 of 13 servers down (t = 4): 9 answers correct only 2 lying openers, so a dealer
    whose check cannot be read might be the victim of liars: the deal fails, nobody named.
    Honest deals on the 9 are still checked (with redundancy) and summed."""
    up = frozenset(range(9))
    contexts, masks = _zero_deal({}, seed=70, up=up)
    assert np.max(np.abs(_zero(masks, SCHEME_13_4))) < 1e-12
    points = SCHEME_13_4.points
    lying = {2: lambda a, p: raised_degree_deal(a, points[p], 4, 1e5)}
    contexts, masks = _zero_deal(lying, seed=70, up=up)
    assert all(not ctx.flagged for ctx in contexts)
    assert all(
        isinstance(masks[j], SchemeError) and "checks of dealer 2 cannot be read" in str(masks[j])
        for j in up
    )


def _lockstep(programs: dict[int, Program]) -> dict[int, Any]:
    """Run round programs in lockstep, each round's messages delivered to all at once:
    every party's result, or the error it failed with."""
    results: dict[int, Any] = {}
    waiting: dict[int, Exchange] = {}
    for p, program in programs.items():
        try:
            waiting[p] = next(program)
        except (StopIteration, SwarmshareError) as end:
            results[p] = end.value if isinstance(end, StopIteration) else end
    while waiting:
        sent = {q: ex.outgoing for q, ex in waiting.items()}
        nxt: dict[int, Exchange] = {}
        for p in waiting:
            got = {q: out[p] for q, out in sent.items() if p in out}
            try:
                nxt[p] = programs[p].send(got)
            except StopIteration as done:
                results[p] = done.value
            except SwarmshareError as error:
                results[p] = error
        waiting = nxt
    return results


def _liar(ctx: Context, votes: Callable[[int, int], float]) -> Program:
    """A server voting ``votes(round, recipient)`` on the one verdict ``"d"``."""
    for r in range(2):
        yield Exchange(
            {p: {"votes": np.array([votes(r, p)])} for p in range(ctx.scheme.n)},
            quorum=ctx.scheme.n,
        )
    return {}


@settings(max_examples=200, deadline=None)
@given(
    honest_yes=st.integers(0, 9),
    liars=st.integers(0, 4),
    told_yes=st.lists(st.sets(st.integers(0, 12)), min_size=2, max_size=2),
    undecided=st.sets(st.integers(0, 12)),
)
def test_servers_agree_on_a_verdict_or_fail_but_never_split(
    honest_yes: int, liars: int, told_yes: list[set[int]], undecided: set[int]
) -> None:
    """13 servers, t = 4: ``honest_yes`` of the honest servers reached "yes", the rest "no";
    up to 4 liars (the highest-numbered) tell each server what splits best, in either round:
    "yes" to those in ``told_yes[round]``, "undecided" in the second round to those in
    ``undecided``, "no" to the rest. The honest servers that finish all agree on one verdict;
    if the honest ones all reached the same verdict, every one finishes with it."""
    n, t = 13, 4
    scheme = Scheme(default_points(n), t)
    contexts = {j: Context(j, scheme, SeededGaussian(j)) for j in range(n)}
    liar_ids = set(range(n - liars, n))
    honest = [j for j in range(n) if j not in liar_ids]

    def vote(r: int, p: int) -> float:
        if r == 1 and p in undecided:
            return 0.5
        return 1.0 if p in told_yes[r] else 0.0

    programs = {
        j: _liar(contexts[j], vote) if j in liar_ids else agree(contexts[j], {"d": j < honest_yes})
        for j in range(n)
    }
    results = _lockstep(programs)
    agreed = {results[j]["d"] for j in honest if not isinstance(results[j], SwarmshareError)}
    assert len(agreed) <= 1
    verdicts = {j < honest_yes for j in honest}
    if len(verdicts) == 1:
        assert agreed == verdicts and all(isinstance(results[j], dict) for j in honest)


def test_fewer_than_3t_plus_1_servers_agree_only_unanimously() -> None:
    """9 servers, t = 4: one server that saw a dealer's check otherwise makes the agreement
    fail on every server (one liar could, too): nobody acts on a split."""
    n, t = 9, 4
    scheme = Scheme(default_points(n), t)
    contexts = {j: Context(j, scheme, SeededGaussian(j)) for j in range(n)}
    results = _lockstep({j: agree(contexts[j], {"d": j != 3}) for j in range(n)})
    assert all(isinstance(r, SchemeError) and "unanimous" in str(r) for r in results.values())
    results = _lockstep({j: agree(contexts[j], {"d": True}) for j in range(n)})
    assert all(r == {"d": True} for r in results.values())


def test_a_dry_run_takes_zero_triples_it_lacks_without_a_round_and_counts_them() -> None:
    """What lets every server count a gain computation's triples in a tenth of a second:
    alone, it would otherwise deal and multiply each one it lacks."""
    ctx = Context(0, Scheme((1.0,), 0), SeededGaussian(0), dry=True)
    program = take_triple(ctx, (3, 4), (4, 2))
    with pytest.raises(StopIteration) as done:
        next(program)
    triple = done.value.value
    assert [part[0].shape for part in (triple.a, triple.b, triple.c)] == [(3, 4), (4, 2), (3, 2)]
    assert not any(np.any(x) for part in (triple.a, triple.b, triple.c) for x in part)
    assert ctx.consumed == [((3, 4), (4, 2))]
    # an ordinary context makes the one it lacks with the others: its first round goes out
    real = Context(0, Scheme((1.0,), 0), SeededGaussian(0))
    assert isinstance(next(take_triple(real, (3, 4), (4, 2))), Exchange)
