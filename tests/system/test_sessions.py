"""A run's traffic is its own: nothing recorded in an earlier run (same keys, same mission
name) is taken by a new one, and a node restarted with its clock set back never seals two
messages under the same key and nonce.

The keys are the same in every run here (``swarmshare run --keys``), as they are on a
deployed swarm, so these attacks have everything but the nodes' sessions: every node starts
a new one, the senders seal for the session their recipient is in, and a node acts on a
signed token only once its node is confirmed up in the session that signed it.
"""

from __future__ import annotations

import json
import threading
import time
from collections import Counter
from pathlib import Path
from typing import Any

import msgpack
import pytest

from tests.system.helpers import (
    Eavesdropper,
    free_endpoint,
    kill_node,
    launch,
    log_events,
    node_pid,
    read_json,
    run_cli,
    start_node,
    stop_node,
    tracebacks,
    wait_until,
)
from tests.tools import require

pytestmark = [pytest.mark.system, pytest.mark.slow, pytest.mark.timeout(600)]

PREFIX = "swarmshare/paper"
NODES = [f"server-{j}" for j in range(13)] + [f"agent-{i}" for i in range(6)]
#: How fast the recording is played back into the new run (samples per second).
REPLAY_HZ = 1000.0
#: How often the recorded tokens are declared again.
REDECLARE_S = 2.0


class Recorder(Eavesdropper):
    """An eavesdropper that also notes every liveliness token declared."""

    def __init__(self, endpoint: str) -> None:
        super().__init__(endpoint)
        self.tokens: set[str] = set()
        self.watcher = self.session.liveliness().declare_subscriber(
            f"{PREFIX}/**", lambda sample: self.tokens.add(str(sample.key_expr)), history=True
        )

    def close(self) -> None:
        self.watcher.undeclare()
        super().close()


class Replayer(Eavesdropper):
    """A keyless client on the new run's router: declares every recorded token at once, and
    again every :data:`REDECLARE_S` (so that nodes read them mid-run too), and publishes
    every recorded sample, in order, at :data:`REPLAY_HZ`, until stopped."""

    def __init__(self, endpoint: str, tokens: set[str], samples: list[tuple[str, bytes]]):
        super().__init__(endpoint)
        self.subscriber.undeclare()  # it only talks
        self.tokens = sorted(tokens)
        self.declared = [self.session.liveliness().declare_token(key) for key in self.tokens]
        self.samples = samples
        self.sent = 0
        self.done = threading.Event()
        self.thread = threading.Thread(target=self._replay)
        self.thread.start()

    def _replay(self) -> None:
        publishers = {key: self.session.declare_publisher(key) for key, _ in self.samples}
        due = redeclare = time.monotonic()
        while not self.done.is_set():
            for key, payload in self.samples:
                if self.done.is_set():
                    return
                publishers[key].put(payload)
                self.sent += 1
                due += 1 / REPLAY_HZ
                time.sleep(max(0.0, due - time.monotonic()))
                if time.monotonic() - redeclare > REDECLARE_S:
                    for token in self.declared:
                        token.undeclare()
                    liveliness = self.session.liveliness()
                    self.declared = [liveliness.declare_token(key) for key in self.tokens]
                    redeclare = time.monotonic()

    def close(self) -> None:
        self.done.set()
        self.thread.join()
        for token in self.declared:
            token.undeclare()
        super().close()


def _fly(out: Path, keys: Path, endpoint: str) -> Any:
    return launch(
        out, "--keys", str(keys), "--listen", endpoint, "--privacy", "model",
        "--mult", "reshare", "--speed", "max", "--duration", "3",
        "--set", "mission.failure_window_s=[]",
    )  # fmt: skip


def test_a_whole_earlier_run_played_back_into_a_new_one_is_refused(tmp_path: Path) -> None:
    """Run 1 is recorded: every sample (setup rounds, model and state shares, outputs) and
    every genuine signed token (live, ready, start of every node). Run 2, with the same keys
    and mission, starts at once with all of run 1's tokens declared on its router before
    its nodes are up and run 1's samples played back into it throughout. Run 1's ready and
    start tokens used to send servers into a rejoin and agents into a start time in the
    past, and its samples were within the clock-skew allowance of run 2's start."""
    keys = tmp_path / "keys"
    made = run_cli("keygen", "--out", str(keys), "--servers", "13", "--agents", "6")
    assert made.returncode == 0, made.stderr
    out = tmp_path / "run"
    first_endpoint = free_endpoint()
    first = _fly(out, keys, first_endpoint)
    recorder = Recorder(first_endpoint)
    try:
        assert first.wait() == 0, first.stderr_tail()
    finally:
        recorder.close()
        first.stop()
    samples = [
        (k, p) for k, p in recorder.capture.snapshot() if k.split("/")[2] in ("in", "out", "round")
    ]
    tokens = {k for k in recorder.tokens if k.split("/")[2] in ("live", "ready", "start")}
    kinds = Counter(k.split("/")[2] for k in tokens)
    assert kinds["live"] >= 19 and kinds["ready"] >= 19 and kinds["start"] >= 6, kinds
    assert len(samples) > 1000, len(samples)

    endpoint = free_endpoint()
    second = _fly(out, keys, endpoint)
    replayer = Replayer(endpoint, tokens, samples)
    try:
        assert second.wait() == 0, second.stderr_tail()
    finally:
        replayer.close()
        second.stop()
    assert tracebacks(out) == []
    m = json.loads((out / "metrics.json").read_text())
    assert m["secure_steps"] == m["steps"] * m["agents"], m["faults"]
    assert m["control_nmse"] <= 1e-12
    assert m["collisions"] == 0
    assert m["servers_flagged"] == []
    for name in NODES:
        events = log_events(out / "logs" / f"{name}.log")
        assert not {e["event"] for e in events} & {"rejoining", "late_start"}, name
        starts = [e for e in events if e["event"] == "start"]
        assert all(e["rejoining"] is False for e in starts), (name, starts)
    # Every played-back ciphertext was sealed for a session of run 1: each one refused
    # (every sample carries one for at least one node that reads its key).
    stale = m["faults"].get("rejected_stale", 0)
    assert replayer.sent > 0 and stale >= replayer.sent, (stale, replayer.sent, m["faults"])
    # ...and run 1's tokens, once their nodes were up again, as replays
    old = m["faults"].get("rejected_old_token", 0)
    assert old > 0, m["faults"]
    print(
        f"\nplayed back {replayer.sent} samples and {len(tokens)} tokens: {stale} ciphertexts "
        f"and {old} token readings refused"
    )


def _envelopes(samples: list[tuple[str, bytes]], sender: int) -> list[dict[str, Any]]:
    """The distinct envelopes ``sender`` published (a resent sample is the same bytes)."""
    found = []
    for payload in sorted({p for _, p in samples}):
        try:
            env = msgpack.unpackb(payload, strict_map_key=False)
        except Exception:
            continue
        if isinstance(env, dict) and env.get("sender") == sender:
            found.append(env)
    return found


def _an_hour_behind() -> list[str]:
    """A command prefix that runs a program with its wall clock an hour behind (libfaketime,
    preloaded by ``env``, which execs: signals reach the program itself)."""
    require("faketime")
    libs = sorted(Path("/usr/lib").glob("*/faketime/libfaketime.so.1"))
    assert libs, "no libfaketime.so.1 under /usr/lib (apt-get install libfaketime)"
    return [
        "env",
        f"LD_PRELOAD={libs[0]}",
        "FAKETIME=-1h",
        "FAKETIME_DONT_FAKE_MONOTONIC=1",  # an NTP step moves the wall clock only
    ]


def test_a_server_restarted_with_its_clock_an_hour_back_never_repeats_a_nonce(
    tmp_path: Path,
) -> None:
    """server-2 is killed mid-flight and started again under libfaketime, its wall clock an
    hour behind (a companion computer without a real-time clock, an NTP step). Every
    envelope it ever sent is captured: no sequence number (its nonces) is used twice, the
    restart is a new and greater session, and the server serves again."""
    behind = _an_hour_behind()
    out = tmp_path / "run"
    endpoint = free_endpoint()
    run = launch(
        out, "--privacy", "state", "--speed", "1", "--duration", "12", "--listen", endpoint,
        "--set", "mission.failure_window_s=[]",
    )  # fmt: skip
    recorder = Eavesdropper(endpoint)
    restarted = None
    log = out / "logs" / "server-2.restart.log"
    try:
        t0 = float(run.wait_for_event("agent-0", "start", timeout=300)["t0"])
        wait_until(lambda: time.time() > t0 + 4.0, 60, "the flight to be under way")
        argv = kill_node(node_pid(out, "server", 2))
        restarted = start_node([*behind, *argv], log)
        assert run.wait() == 0, run.stderr_tail()
    finally:
        code = stop_node(restarted)
        recorder.close()
        run.stop()
    assert code == 0, log.read_text()[-2000:]
    sent = _envelopes(recorder.capture.snapshot(), sender=2)
    seqs = Counter(env["seq"] for env in sent)
    assert max(seqs.values()) == 1, [s for s, n in seqs.items() if n > 1][:5]
    sessions = sorted({env["session"] for env in sent})
    assert len(sessions) == 2, sessions
    before = [env for env in sent if env["session"] == sessions[0]]
    after = [env for env in sent if env["session"] == sessions[1]]
    assert min(e["seq"] for e in after) > max(e["seq"] for e in before)
    # the restarted process really ran an hour behind
    lag = min(e["timestamp_ns"] for e in before) - min(e["timestamp_ns"] for e in after)
    assert lag > 3000 * 10**9, lag
    result = read_json(out / "nodes" / "server-2.json")
    assert result is not None and result["steps_served"] > 0, result
    m = read_json(out / "metrics.json")
    assert m is not None and m["collisions"] == 0 and m["control_nmse"] <= 1e-12
    assert m["servers_flagged"] == [], m["servers_flagged"]
    print(
        f"\nserver-2 sent {len(before)} envelopes, then {len(after)} an hour behind: "
        f"{len(seqs)} sequence numbers, none twice; served {result['steps_served']} steps "
        "after the restart"
    )
