"""Fault decisions: rates, delays, determinism, partitions and key-expression matching."""

from __future__ import annotations

import math

import numpy as np
import pytest
from hypothesis import given, settings
from hypothesis import strategies as st

from swarmshare.protocol.faults import (
    FaultInjector,
    Partition,
    Rule,
    key_expr_error,
    key_matches,
    node_rng,
)

KEY = "swarmshare/paper/round/server-3"
SAMPLES = 20_000


def injector(*rules: Rule, partitions: tuple[Partition, ...] = (), seed: int = 1) -> FaultInjector:
    return FaultInjector(rules, partitions, node="server-3", rng=np.random.default_rng(seed))


def decisions(inj: FaultInjector, n: int = SAMPLES) -> list[tuple[float, ...]]:
    return [inj.on_receive(KEY, 0.0) for _ in range(n)]


def within(observed: float, p: float, n: int) -> bool:
    """``observed`` frequency is within 5 standard errors of ``p`` over ``n`` trials."""
    return abs(observed - p) <= 5 * math.sqrt(p * (1 - p) / n) + 1e-12


# -- rates and delays -----------------------------------------------------------------------


@pytest.mark.parametrize("drop", [0.0, 0.05, 0.3, 1.0])
def test_drop_rate_converges(drop: float) -> None:
    inj = injector(Rule(KEY, drop=drop))
    lost = sum(not d for d in decisions(inj))
    assert within(lost / SAMPLES, drop, SAMPLES)
    assert inj.counts["dropped"] == lost


@pytest.mark.parametrize("duplicate", [0.0, 0.1, 0.5, 1.0])
def test_duplicate_rate_converges(duplicate: float) -> None:
    inj = injector(Rule(KEY, duplicate=duplicate))
    copies = [len(d) for d in decisions(inj)]
    assert set(copies) <= {1, 2}
    twice = copies.count(2)
    assert within(twice / SAMPLES, duplicate, SAMPLES)
    assert inj.counts["duplicated"] == twice


def test_reordered_copies_are_held_by_exactly_reorder_ms() -> None:
    inj = injector(Rule(KEY, delay_ms=20.0, reorder=0.2, reorder_ms=70.0))
    delays = [d for copies in decisions(inj) for d in copies]
    held = [d for d in delays if d != pytest.approx(0.020)]
    assert all(d == pytest.approx(0.090) for d in held)
    assert within(len(held) / len(delays), 0.2, len(delays))
    assert inj.counts["reordered"] == len(held)
    assert inj.counts["delayed"] == len(delays)


def test_delay_and_jitter_stay_in_range_with_the_configured_mean() -> None:
    inj = injector(Rule(KEY, delay_ms=100.0, jitter_ms=30.0))
    delays = np.array([d for copies in decisions(inj) for d in copies])
    assert delays.min() >= 0.070 and delays.max() <= 0.130
    assert abs(delays.mean() - 0.100) < 0.001
    # uniform on [70, 130] ms: std 30 / sqrt(3) ms
    assert abs(delays.std() - 0.030 / math.sqrt(3)) < 0.001


def test_jitter_larger_than_the_delay_never_delivers_early() -> None:
    inj = injector(Rule(KEY, delay_ms=10.0, jitter_ms=50.0))
    delays = [d for copies in decisions(inj) for d in copies]
    assert min(delays) == 0.0
    assert max(delays) <= 0.060
    assert inj.counts["delayed"] == sum(d > 0 for d in delays)


def test_a_sample_no_rule_matches_passes_untouched() -> None:
    inj = injector(Rule("swarmshare/*/in/**", drop=1.0, delay_ms=50.0))
    assert decisions(inj, 100) == [(0.0,)] * 100
    assert not inj.counts


def test_the_first_matching_rule_applies() -> None:
    inj = injector(Rule("swarmshare/*/round/**", drop=1.0), Rule("swarmshare/**", delay_ms=40.0))
    assert inj.on_receive(KEY, 0.0) == ()
    assert inj.on_receive("swarmshare/paper/out/server-1", 0.0) == pytest.approx((0.040,))


# -- determinism ----------------------------------------------------------------------------

RICH = Rule(KEY, delay_ms=50.0, jitter_ms=20.0, drop=0.1, reorder=0.2, duplicate=0.1)


def test_the_same_seed_makes_the_same_decisions() -> None:
    first = decisions(injector(RICH, seed=42), 2000)
    assert decisions(injector(RICH, seed=42), 2000) == first
    assert decisions(injector(RICH, seed=43), 2000) != first


def test_node_generators_are_reproducible_and_distinct() -> None:
    assert node_rng(7, "agent-0").random(4).tolist() == node_rng(7, "agent-0").random(4).tolist()
    assert node_rng(7, "agent-0").random(4).tolist() != node_rng(7, "agent-1").random(4).tolist()
    assert node_rng(7, "agent-0").random(4).tolist() != node_rng(8, "agent-0").random(4).tolist()


def test_which_samples_are_lost_does_not_depend_on_the_other_rates() -> None:
    plain = decisions(injector(Rule(KEY, drop=0.3)), 2000)
    busy = decisions(injector(Rule(KEY, drop=0.3, duplicate=0.5, reorder=0.5, jitter_ms=9)), 2000)
    assert [not d for d in plain] == [not d for d in busy]


# -- partitions -----------------------------------------------------------------------------


def test_a_partition_cuts_both_directions_inside_its_window_only() -> None:
    cut = Partition(("server-3", "agent-1"), (10.0, 15.0))
    inj = injector(partitions=(cut,))
    assert inj.active
    for t_s, inside in [(0.0, False), (9.999, False), (10.0, True), (14.999, True), (15.0, False)]:
        assert inj.cut(t_s) is inside
        assert inj.on_send(t_s) is not inside
        assert inj.on_receive(KEY, t_s) == (() if inside else (0.0,))
    assert inj.counts == {"cut_in": 2, "cut_out": 2}


def test_a_partition_of_other_nodes_does_not_concern_this_one() -> None:
    inj = injector(partitions=(Partition(("server-4",), (0.0, 100.0)),))
    assert not inj.active
    assert inj.on_send(50.0)
    assert inj.on_receive(KEY, 50.0) == (0.0,)


def test_a_partition_overrides_the_rules() -> None:
    inj = injector(Rule(KEY, duplicate=1.0), partitions=(Partition(("server-3",), (1.0, 2.0)),))
    assert inj.on_receive(KEY, 1.5) == ()
    assert len(inj.on_receive(KEY, 2.5)) == 2


# -- key expressions ------------------------------------------------------------------------


@pytest.mark.parametrize(
    ("pattern", "key", "expected"),
    [
        ("swarmshare/*/round/**", "swarmshare/paper/round/server-3", True),
        ("swarmshare/*/round/**", "swarmshare/paper/round", True),
        ("swarmshare/*/round/**", "swarmshare/paper/in/agent-0", False),
        ("swarmshare/*/round/*", "swarmshare/paper/round/server-3/x", False),
        ("**", "a", True),
        ("**/server-3", "swarmshare/paper/round/server-3", True),
        ("a/**/b", "a/b", True),
        ("a/**/b", "a/x/y/b", True),
        ("a/**/b", "a/x/y/c", False),
        ("a/*", "a", False),
        ("swarmshare/paper/out/server-$*", "swarmshare/paper/out/server-12", True),
        ("swarmshare/paper/out/server-$*", "swarmshare/paper/out/agent-1", False),
        ("a/x$*", "a/x", True),
        ("a/$*x$*", "a/yxy", True),
        ("a/b", "a/b", True),
        ("a/b", "a/bb", False),
    ],
)
def test_key_matching(pattern: str, key: str, expected: bool) -> None:
    assert key_expr_error(pattern) is None
    assert key_matches(pattern, key) is expected


@pytest.mark.parametrize(
    ("pattern", "reason"),
    [
        ("", "empty chunks"),
        ("/a", "empty chunks"),
        ("a/", "empty chunks"),
        ("a//b", "empty chunks"),
        ("a/#", "'#'"),
        ("a/?b", "'?'"),
        ("a/$*", "must be written '*'"),
        ("a/b$*$*", "'$*$*'"),
        ("a/b*", "whole chunk"),
        ("a/$x", "'$' is only allowed"),
        ("**/**", "'**/**' must be written '**'"),
        ("a/**/*", "'**/*' must be written '*/**'"),
    ],
)
def test_malformed_key_expressions_are_named(pattern: str, reason: str) -> None:
    problem = key_expr_error(pattern)
    assert problem is not None and reason in problem


CHUNK = st.text("abc-", min_size=1, max_size=4)


@given(chunks=st.lists(CHUNK, min_size=1, max_size=6), data=st.data())
@settings(max_examples=200, deadline=None)
def test_wildcards_in_place_of_chunks_still_match(chunks: list[str], data: st.DataObject) -> None:
    key = "/".join(chunks)
    assert key_matches(key, key)
    assert key_matches("**", key)
    i = data.draw(st.integers(0, len(chunks) - 1))
    starred = [*chunks[:i], "*", *chunks[i + 1 :]]
    assert key_matches("/".join(starred), key)
    assert key_matches("/".join([*chunks[:i], "**"]), key)
    assert not key_matches("/".join([*chunks, "*"]), key)
