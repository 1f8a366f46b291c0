"""``swarmshare run --live``: a WebSocket client speaking Foxglove's protocol watches a real
mission fly, and ``swarmshare view`` serves a running mission's public channels only.

The client is what Foxglove does on connect: it opens ``ws://127.0.0.1:PORT`` with the
Foxglove subprotocol, reads the server's ``advertise``, subscribes to the
channels and counts the binary message frames (opcode 1, subscription id, log time, payload).
"""

from __future__ import annotations

import json
import struct
import subprocess
import threading
import time
from collections import Counter
from collections.abc import Iterator
from pathlib import Path
from typing import Any

import pytest
from mcap.reader import make_reader
from websockets.exceptions import ConnectionClosed, InvalidHandshake
from websockets.sync.client import ClientConnection, connect
from websockets.typing import Subprotocol

from tests.system.helpers import (
    AGENTS,
    REPO,
    free_endpoint,
    free_port,
    launch,
    swarmshare,
    wait_until,
)

pytestmark = [pytest.mark.system, pytest.mark.timeout(300)]

#: Long enough for a view started once the mission flies to join it and see two steps.
MISSION_S = 12.0
DT_S = 0.1
#: The Foxglove SDK's subprotocol, then the older one of the same protocol (Foxglove offers both).
SUBPROTOCOLS = (Subprotocol("foxglove.sdk.v1"), Subprotocol("foxglove.websocket.v1"))
MESSAGE_DATA = 1  # the opcode of a binary message frame
LIVE_TOPICS = ("/mission/scene", "/agents/status", "/log", "/eval/agents", "/eval/steps")


class Watcher:
    """A Foxglove WebSocket client on a thread: subscribes to every advertised channel and
    records (topic, receive time, payload) of each message frame."""

    def __init__(self, port: int) -> None:
        self.port = port
        self.channels: dict[int, dict[str, Any]] = {}
        self.frames: list[tuple[str, float, bytes]] = []
        self.error: BaseException | None = None
        self._stop = threading.Event()
        self._thread = threading.Thread(target=self._run, daemon=True)
        self._thread.start()

    def _connect(self) -> ClientConnection:
        deadline = time.monotonic() + 120
        while True:
            try:
                return connect(f"ws://127.0.0.1:{self.port}", subprotocols=list(SUBPROTOCOLS))
            except (OSError, InvalidHandshake):
                if time.monotonic() > deadline or self._stop.is_set():
                    raise
                time.sleep(0.2)

    def _run(self) -> None:
        try:
            with self._connect() as ws:
                assert ws.subprotocol in SUBPROTOCOLS
                subscriptions: dict[int, str] = {}
                while not self._stop.is_set():
                    try:
                        frame = ws.recv(timeout=0.5)
                    except TimeoutError:
                        continue
                    if isinstance(frame, str):
                        message = json.loads(frame)
                        if message.get("op") == "advertise":
                            new = []
                            for channel in message["channels"]:
                                self.channels[channel["id"]] = channel
                                sub = len(subscriptions) + 1
                                subscriptions[sub] = channel["topic"]
                                new.append({"id": sub, "channelId": channel["id"]})
                            ws.send(json.dumps({"op": "subscribe", "subscriptions": new}))
                        continue
                    if frame[0] == MESSAGE_DATA:
                        sub, _log_time = struct.unpack_from("<IQ", frame, 1)
                        self.frames.append((subscriptions[sub], time.monotonic(), frame[13:]))
        except ConnectionClosed:
            pass
        except BaseException as error:  # reported by the test
            self.error = error

    def topics(self) -> set[str]:
        return {c["topic"] for c in self.channels.values()}

    def close(self) -> None:
        self._stop.set()
        self._thread.join(timeout=10)


@pytest.fixture
def watchers() -> Iterator[list[Watcher]]:
    made: list[Watcher] = []
    yield made
    for w in made:
        w.close()


def test_a_live_client_sees_the_mission_fly_at_10_hz_and_a_view_serves_public_channels_only(
    tmp_path: Path, watchers: list[Watcher]
) -> None:
    """One mission, two watchers: a client of the run's own live view (``--live``), from the
    setup to the end, and one of a ``swarmshare view`` started beside the running mission
    (it joins the mission's router), which serves the public channels only."""
    port, router = free_port(), free_endpoint()
    out = tmp_path / "run"
    run = launch(
        out, "--speed", "1", "--privacy", "state", "--set", f"mission.duration_s={MISSION_S}",
        "--live", str(port), "--listen", router,
    )  # fmt: skip
    view = None
    try:
        watcher = Watcher(port)
        watchers.append(watcher)
        run.wait_for_event("agent-0", "start", timeout=180)
        view_port = free_port()
        view = subprocess.Popen(
            swarmshare("view", "--config", str(out / "run.toml"), "--connect", router,
                       "--port", str(view_port)),
            cwd=REPO, stdout=subprocess.PIPE, stderr=subprocess.STDOUT,
        )  # fmt: skip
        public = Watcher(view_port)
        watchers.append(public)
        wait_until(
            lambda: sum(1 for t, _, _ in public.frames if t == "/agents/status") >= 2 * AGENTS,
            60.0,
            "public statuses through the view",
        )
        time.sleep(2.0)
        public.close()
        assert run.proc.wait(timeout=240) == 0, run.stderr_tail()
    finally:
        if view is not None:
            view.terminate()
            view.wait(timeout=30)
        run.stop()
    watcher.close()
    assert watcher.error is None, repr(watcher.error)
    assert watcher.topics() == set(LIVE_TOPICS)
    schemas = {c["topic"]: c["schemaName"] for c in watcher.channels.values()}
    assert schemas["/mission/scene"] == "foxglove.SceneUpdate"
    assert schemas["/agents/status"] == "swarmshare.AgentStatus"
    counts = Counter(topic for topic, _, _ in watcher.frames)
    steps = round(MISSION_S / DT_S)
    # all steps flown after the client subscribed arrive; it connects during setup
    assert counts["/mission/scene"] >= 0.9 * steps, counts
    assert counts["/agents/status"] >= 0.9 * steps * AGENTS, counts
    scenes = [t for topic, t, _ in watcher.frames if topic == "/mission/scene"]
    rate = (len(scenes) - 1) / (scenes[-1] - scenes[0])
    assert rate >= 5.0, f"scene updates at {rate:.1f} Hz"
    statuses = [json.loads(p) for topic, _, p in watcher.frames if topic == "/agents/status"]
    assert {s["agent"] for s in statuses} == {f"agent-{i}" for i in range(AGENTS)}
    assert all(s["status"] in ("secure", "plan", "fallback", "offline") for s in statuses)
    assert "live view: connect Foxglove to ws://127.0.0.1:" in run.stderr()
    # and the recording holds every step the agents logged, on each channel
    with (out / "run.mcap").open("rb") as f:
        summary = make_reader(f).get_summary()
    assert summary is not None and summary.statistics is not None
    recorded = {
        c.topic: summary.statistics.channel_message_counts[c.id] for c in summary.channels.values()
    }
    logged = sum(len(p.read_text().splitlines()) for p in (out / "nodes").glob("*.steps.jsonl"))
    assert logged == steps * AGENTS
    assert recorded["/agents/status"] == recorded["/eval/steps"] == logged
    assert recorded["/mission/scene"] == recorded["/eval/agents"] == steps
    # the view beside it: what anybody on the router may see, no evaluation channel
    assert public.error is None, repr(public.error)
    assert public.topics() == {"/mission/scene", "/agents/status", "/log"}  # no /eval/...
    seen = Counter(topic for topic, _, _ in public.frames)
    assert seen["/mission/scene"] >= 10, seen  # the plan at 10 Hz
    public_statuses = [json.loads(p) for t, _, p in public.frames if t == "/agents/status"]
    assert all("x" not in s for s in public_statuses)
