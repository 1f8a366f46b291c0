"""The server's lifecycle table, and how its round messages and triples are batched."""

from __future__ import annotations

import numpy as np
import zenoh

from swarmshare.protocol.wire import Payload
from swarmshare.services.network.topics import Topics
from swarmshare.services.nodes.gains import TRIPLE_CHUNK_COUNT, chunks
from swarmshare.services.nodes.lifecycle import NEXT, Phase
from swarmshare.services.nodes.round_link import DIRECT_BYTES, round_samples, split_payloads


def test_every_phase_is_reached_from_starting_and_every_path_ends_serving() -> None:
    reached, frontier = {Phase.STARTING}, [Phase.STARTING]
    while frontier:
        for nxt in NEXT[frontier.pop()]:
            if nxt not in reached:
                reached.add(nxt)
                frontier.append(nxt)
    assert reached == set(Phase)
    assert [p for p in Phase if not NEXT[p]] == [Phase.SERVING]  # the only end
    assert Phase.STARTING not in set().union(*NEXT.values())  # nothing goes back


def test_a_rounds_payloads_are_split_under_the_budget_and_none_is_lost() -> None:
    sizes = [5, 1, 3, 9, 2, 2]  # kB; 9 is over the budget alone
    payloads = {
        f"server-{k}": Payload(arrays={"v": np.zeros(kb * 128)}) for k, kb in enumerate(sizes)
    }
    parts = split_payloads(payloads, budget=6 * 1024)
    assert [list(p) for p in parts] == [
        ["server-0", "server-1"],
        ["server-2"],
        ["server-3"],
        ["server-4", "server-5"],
    ]


def test_a_rounds_large_contributions_go_each_on_its_recipients_key_and_small_ones_together() -> (
    None
):
    topics = Topics("m")
    peers = ["server-1", "server-2", "server-3"]
    small = {p: Payload(arrays={"v": np.zeros(DIRECT_BYTES // 8 - 1)}) for p in peers}
    (together,) = round_samples(topics, "server-0", small)
    assert together == (topics.rounds("server-0"), small)
    large = {p: Payload(arrays={"v": np.zeros(DIRECT_BYTES // 8)}) for p in peers}
    direct = round_samples(topics, "server-0", large)
    assert direct == [(topics.rounds_to("server-0", p), {p: large[p]}) for p in peers]
    # each server's subscription takes what is sent to it alone, and nobody else's
    mine = zenoh.KeyExpr(topics.rounds_for("server-2"))
    assert [mine.intersects(zenoh.KeyExpr(key)) for key, _ in direct] == [False, True, False]
    assert not mine.intersects(zenoh.KeyExpr(topics.rounds("server-0")))
    assert not zenoh.KeyExpr(topics.all("round")).intersects(zenoh.KeyExpr(direct[0][0]))


def test_triples_are_made_in_chunks_within_the_byte_and_count_budgets() -> None:
    shapes = [((10, 10), (10, 10))] * 70 + [((200, 200), (200, 1))]
    batches = chunks(shapes, budget=96 * 1024)
    assert [s for batch in batches for s in batch] == shapes
    for batch in batches:
        size = sum(8 * (np.prod(a) + np.prod(b)) for a, b in batch)
        assert len(batch) <= TRIPLE_CHUNK_COUNT
        assert size <= 96 * 1024 or len(batch) == 1
