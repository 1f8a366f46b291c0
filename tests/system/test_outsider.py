"""An outsider without keys joins the router (``--listen``) and attacks a mission.

It captures traffic on ``swarmshare/**``, then at a bounded rate replays captured samples,
publishes mutations of them (bit flips, truncations, a re-signed header) and random bytes on
the mission's key expressions. Every forged or replayed message must be rejected and counted,
and the flight must not notice beyond CPU load. The mission runs at speed "max" so that
this test checks correctness, not real time on a loaded machine; the benchmark's fault matrix
measures the real-time cost.
"""

from __future__ import annotations

import json
import random
import threading
import time
from collections import Counter
from pathlib import Path
from typing import Any

import msgpack
import pytest

from tests.system.helpers import (
    Eavesdropper,
    agent_steps,
    free_endpoint,
    kill_node,
    launch,
    log_events,
    node_pid,
    read_json,
    wait_until,
)

pytestmark = [pytest.mark.system, pytest.mark.timeout(300)]

RATE_HZ = 1000.0
ATTACK_S = 6.0


class Attacker(Eavesdropper):
    """The eavesdropper, also publishing at ``rate_hz`` for ``seconds`` once it has a capture."""

    def __init__(self, endpoint: str, mission: str) -> None:
        super().__init__(endpoint)
        self.prefix = f"swarmshare/{mission}"
        self.sent: Counter[str] = Counter()
        self.thread: threading.Thread | None = None

    def start(self, rate_hz: float, seconds: float, seed: int = 1) -> None:
        self.thread = threading.Thread(target=self._attack, args=(rate_hz, seconds, seed))
        self.thread.start()

    def join(self) -> None:
        if self.thread is not None:
            self.thread.join()

    def _attack(self, rate_hz: float, seconds: float, seed: int) -> None:
        gen = random.Random(seed)
        captured = [
            (k, p)
            for k, p in self.capture.snapshot()
            if any(part in k for part in ("/in/", "/out/", "/round/"))
        ]
        assert captured, "nothing captured to replay"
        keys = [f"{self.prefix}/in/agent-{i}" for i in range(6)]
        keys += [f"{self.prefix}/out/server-{j}" for j in range(13)]
        keys += [f"{self.prefix}/round/server-{j}" for j in range(13)]
        # Every sample is made before the clock starts, so the loop below only publishes:
        # the attacker's thread shares two cores with the whole mission.
        samples = []
        for k in range(round(rate_hz * seconds)):
            kind = ("replay", "flip", "truncate", "reheader", "random")[k % 5]
            key, payload = gen.choice(captured)
            if kind == "flip":
                data = bytearray(payload)
                data[gen.randrange(len(data))] ^= 1 << gen.randrange(8)
                payload = bytes(data)
            elif kind == "truncate":
                payload = payload[: gen.randrange(len(payload))]
            elif kind == "reheader":  # a fresh, plausible header on captured ciphertexts
                payload = _reheader(payload, gen)
            elif kind == "random":
                key = gen.choice(keys)
                payload = gen.randbytes(gen.randrange(1, 2048))
            samples.append((kind, key, payload))
        publishers: dict[str, Any] = {}
        start = time.monotonic()
        for k, (kind, key, payload) in enumerate(samples, start=1):
            if time.monotonic() >= start + seconds:
                break
            publisher = publishers.get(key)
            if publisher is None:
                publisher = publishers[key] = self.session.declare_publisher(key)
            publisher.put(payload)
            self.sent[kind] += 1
            time.sleep(max(0.0, start + k / rate_hz - time.monotonic()))
        for publisher in publishers.values():
            publisher.undeclare()


def _reheader(payload: bytes, gen: random.Random) -> bytes:
    """The envelope with a new step and sequence number (its ciphertexts no longer match)."""
    try:
        env = msgpack.unpackb(payload, raw=False, strict_map_key=False)
    except Exception:
        return payload
    if not isinstance(env, dict):
        return payload
    for field in ("step", "seq"):
        if isinstance(env.get(field), int):
            env[field] = env[field] + gen.randrange(1, 1000)
    return bytes(msgpack.packb(env))


@pytest.mark.slow
def test_outsider_replaying_and_forging_at_1000_per_second(tmp_path: Path) -> None:
    out = tmp_path / "run"
    endpoint = free_endpoint()
    run = launch(
        out, "--privacy", "state", "--speed", "max", "--duration", "20", "--listen", endpoint,
        "--set", "mission.failure_window_s=[]",
    )  # fmt: skip
    attacker = None
    try:
        wait_until(lambda: run.info, 30, "run.json")
        attacker = Attacker(endpoint, "paper")
        wait_until(
            lambda: sum("/out/" in k for k, _ in attacker.capture.snapshot()) > 50,
            120,
            "captured outputs",
        )
        attacker.start(RATE_HZ, ATTACK_S)
        attacker.join()
        assert run.wait() == 0, run.stderr_tail()
    finally:
        if attacker is not None:
            attacker.join()
            attacker.close()
        run.stop()
    sent = sum(attacker.sent.values())
    # the attacker's own thread shares two loaded cores: it holds most of the rate
    assert sent >= 0.5 * RATE_HZ * ATTACK_S, attacker.sent
    m = json.loads((out / "metrics.json").read_text())
    faults = m["faults"]
    rejected = {k: v for k, v in faults.items() if k.startswith("rejected_")}
    # every injected sample reached at least one node, and each was turned away there
    assert sum(rejected.values()) >= sent, (rejected, attacker.sent)
    assert rejected.get("rejected_replayed", 0) >= attacker.sent["replay"]
    assert rejected.get("rejected_forged", 0) > 0
    assert rejected.get("rejected_malformed", 0) > 0
    # nothing got in: no invalid payload reached a handler, and the flight is intact
    assert not any(k.startswith("invalid") for k in faults), faults
    assert m["collisions"] == 0
    assert m["control_nmse"] <= 1e-12
    assert m["secure_steps"] >= 0.9 * m["steps"] * m["agents"], m["deadline_misses"]
    for j in range(13):
        assert read_json(out / "nodes" / f"server-{j}.json") is not None  # nobody crashed


def test_outsider_declaring_fake_tokens_for_every_node_changes_nothing(tmp_path: Path) -> None:
    """Before the nodes start, a keyless client declares ``ready``, ``live`` and ``start``
    tokens for every node, dated in the past, now and 31 years ahead, in the old unsigned
    layout and with made-up signatures: 13 "ready" servers used to send every server into a
    rejoin with no helper, and a far-future start time every agent into waiting for 2058.
    Signed tokens only count: the mission starts and flies as if nobody were there."""
    out = tmp_path / "run"
    endpoint = free_endpoint()
    run = launch(
        out, "--privacy", "model", "--mult", "reshare", "--speed", "max", "--duration", "3",
        "--listen", endpoint, "--set", "mission.failure_window_s=[]",
    )  # fmt: skip
    attacker = Eavesdropper(endpoint)
    gen = random.Random(3)
    now_ms = int(time.time() * 1e3)
    prefix = "swarmshare/paper"
    nodes = [f"server-{j}" for j in range(13)] + [f"agent-{i}" for i in range(6)]
    keys = []
    for node in nodes:
        for kind in ("ready", "live", "start"):
            for ms in (now_ms - 10**6, now_ms, now_ms + 10**12):
                keys.append(f"{prefix}/{kind}/{node}/{ms}")
                keys.append(f"{prefix}/{kind}/{node}/{ms}/{gen.randbytes(64).hex()}")
        keys.append(f"{prefix}/live/{node}")
    tokens = [attacker.session.liveliness().declare_token(key) for key in keys]
    try:
        assert run.wait() == 0, run.stderr_tail()
    finally:
        for token in tokens:
            token.undeclare()
        attacker.close()
        run.stop()
    m = json.loads((out / "metrics.json").read_text())
    assert m["secure_steps"] == m["steps"] * m["agents"]
    assert m["control_nmse"] <= 1e-12
    assert m["collisions"] == 0
    # every node saw the fakes (each watches some kinds) and refused them all
    assert m["faults"].get("rejected_fake_token", 0) >= len(keys)
    for name in nodes:
        events = {e["event"] for e in log_events(out / "logs" / f"{name}.log")}
        assert not events & {"rejoining", "late_start"}, (name, events)
        result = read_json(out / "nodes" / f"{name}.json")
        assert result is not None and result["faults"].get("rejected_fake_token", 0) > 0


#: Steps of zero masks per deal (protocol.settings.MASK_BLOCK): block b + 1 is dealt as
#: block b begins, by the 2t + 1 lowest-numbered live servers.
MASK_BLOCK = 64


@pytest.mark.slow
@pytest.mark.timeout(600)
def test_a_copied_genuine_token_does_not_keep_a_crashed_server_live(tmp_path: Path) -> None:
    """The outsider declares a copy of every genuine live token it sees (a signed token is
    any key anyone on the router may declare again); server-0, a zero-mask dealer, is then
    killed as the flight starts. Its token lives on, but it is silent: block 2's masks,
    dealt at step 64 (12.8 s in, at half real time), are dealt waiting for it and fail;
    within ``timing.silence_s`` (16 s) the others drop it, and block 3's masks, dealt at
    step 128 (25.6 s in), are dealt without it.
    Holding a dead dealer in the live view would cost every step from block 2 on. Half real
    time, as in the rejoin tests: at full speed, under the suite's load (load average 20),
    a third of the steps before the kill were secure, too few to compare blocks by."""
    out = tmp_path / "run"
    endpoint = free_endpoint()
    run = launch(
        out, "--privacy", "model", "--mult", "reshare", "--speed", "0.5", "--duration", "30",
        "--listen", endpoint, "--set", "mission.failure_window_s=[]",
        "--set", "timing.silence_s=16.0",
    )  # fmt: skip
    outsider = Eavesdropper(endpoint)
    # it watches tokens only: a client taking all traffic, slower than the router sends it,
    # holds up every blocking publisher (a load of its own, not what this test is about)
    outsider.subscriber.undeclare()
    copies: dict[str, Any] = {}

    def copy(sample: Any) -> None:
        key = str(sample.key_expr)
        if "/live/server-" in key and key not in copies:
            copies[key] = outsider.session.liveliness().declare_token(key)

    watcher = outsider.session.liveliness().declare_subscriber(
        "swarmshare/paper/live/**", copy, history=True
    )
    try:
        t0 = float(run.wait_for_event("agent-0", "start", timeout=300)["t0"])
        assert any("/server-0/" in key for key in copies), sorted(copies)
        wait_until(lambda: time.time() > t0, 60, "the flight to start")
        kill_node(node_pid(out, "server", 0))
        assert run.wait() == 0, run.stderr_tail()
    finally:
        watcher.undeclare()
        for token in copies.values():
            token.undeclare()
        outsider.close()
        run.stop()
    for j in range(1, 13):
        events = log_events(out / "logs" / f"server-{j}.log")
        assert any(e["event"] == "silent" and e["server"] == "server-0" for e in events), j
    records = [r for recs in agent_steps(out) for r in recs]

    def secure(low: int, high: int) -> float:
        chosen = [r for r in records if low <= r.step < high]
        return sum(r.secure is not None for r in chosen) / len(chosen)

    # Paced flight on a loaded 2-core machine misses deadlines in every block alike; with the
    # dead dealer still in the live view, block 3 on would have no secure step at all.
    before, after = secure(0, 2 * MASK_BLOCK), secure(3 * MASK_BLOCK, 10**9)
    assert after >= 0.5 * before, (before, after)
    m = read_json(out / "metrics.json")
    assert m is not None and m["collisions"] == 0
    assert m["faults"].get("silent_with_token", 0) >= 12


FLOOD_S = 20.0
FLOOD_BYTES = 4 << 20


@pytest.mark.slow
def test_an_outsider_flooding_4_mib_samples_on_every_key_leaves_memory_bounded(
    tmp_path: Path,
) -> None:
    """For 20 s the outsider puts 4 MiB of random bytes, 20 times a second, round-robin on
    every input, output and round key of the mission (about 1.5 GB): each node reads what
    it can and drops the rest past its backlog bound, and nothing else changes."""
    out = tmp_path / "run"
    endpoint = free_endpoint()
    run = launch(
        out, "--privacy", "state", "--speed", "max", "--duration", "20", "--listen", endpoint,
        "--set", "mission.failure_window_s=[]",
    )  # fmt: skip
    outsider = Eavesdropper(endpoint)
    outsider.subscriber.undeclare()  # it only sends
    prefix = "swarmshare/paper"
    keys = [f"{prefix}/in/agent-{i}" for i in range(6)]
    keys += [f"{prefix}/{kind}/server-{j}" for kind in ("out", "round") for j in range(13)]
    publishers = [outsider.session.declare_publisher(key) for key in keys]
    blob = random.Random(7).randbytes(FLOOD_BYTES)
    sent = 0
    try:
        wait_until(lambda: (out / "nodes" / "agent-0.steps.jsonl").exists(), 120, "flying")
        start = time.monotonic()
        while time.monotonic() - start < FLOOD_S:
            publishers[sent % len(publishers)].put(blob)
            sent += 1
            time.sleep(0.05)
        assert run.wait() == 0, run.stderr_tail()
    finally:
        for publisher in publishers:
            publisher.undeclare()
        outsider.close()
        run.stop()
    m = json.loads((out / "metrics.json").read_text())
    assert m["secure_steps"] >= 0.9 * m["steps"] * m["agents"]
    assert m["collisions"] == 0
    # the router may drop some under the load; what arrived was turned away
    assert m["faults"].get("rejected_malformed", 0) >= 0.5 * sent, (sent, m["faults"])
    for node in [f"server-{j}" for j in range(13)] + [f"agent-{i}" for i in range(6)]:
        result = read_json(out / "nodes" / f"{node}.json")
        assert result is not None, node
        # ~270 MB (servers) and ~420 MB (agents) measured under this flood; a node that
        # kept what it was sent (0.6-0.9 GB of it) would not stay under 1 GB
        assert result["max_rss_mb"] < 1024, (node, result["max_rss_mb"])
