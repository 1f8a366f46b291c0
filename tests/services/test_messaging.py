"""Freshness of the encrypted batches: nonces never repeat across restarts, whatever the
clock does, and a batch from an earlier run (same keys) is refused.

The attacker here is the strongest the design admits without keys: it records every batch a
node ever sent and plays them back to any node at any time, and the node's clock may step
back (a companion computer without a real-time clock, an NTP correction).
"""

from __future__ import annotations

from pathlib import Path

import numpy as np
import pytest

from protocol.crypto import NodeKeys, Roster
from protocol.errors import ConfigError
from protocol.wire import Payload, decode_envelope
from services import messaging
from services.messaging import CLOCK_SKEW_S, Endpoint

MISSION = "paper"
KEYS = {name: NodeKeys.generate(name) for name in ("server-0", "agent-0")}
ROSTER = Roster(k.public() for k in KEYS.values())
T0 = 1_797_000_000 * 10**9  # a clock reading, ns
HOUR = 3600 * 10**9


class Clock:
    def __init__(self, now: int) -> None:
        self.now = now

    def __call__(self) -> int:
        return self.now


def _send(sender: Endpoint, step: int) -> bytes:
    payload = Payload(arrays={"x": np.array([float(step)])})
    return sender.seal("input", step=step, round=0, payloads={"server-0": payload})


def _seq(data: bytes) -> int:
    return decode_envelope(data).seq


def test_a_restart_with_the_clock_stepped_back_never_reuses_a_nonce(tmp_path: Path) -> None:
    seq_file = tmp_path / "state" / "agent-0.seq"
    first = Endpoint(KEYS["agent-0"], ROSTER, MISSION, seq_file=seq_file, clock=Clock(T0))
    sent = [_send(first, k) for k in range(5)]
    # the process dies; its clock comes back an hour early
    again = Endpoint(KEYS["agent-0"], ROSTER, MISSION, seq_file=seq_file, clock=Clock(T0 - HOUR))
    later = [_send(again, k) for k in range(5)]
    assert min(map(_seq, later)) > max(map(_seq, sent))
    receiver = Endpoint(KEYS["server-0"], ROSTER, MISSION, clock=Clock(T0 - HOUR))
    assert all(receiver.open(d) is not None for d in later)
    # without the high-water file the same restart reuses the first run's numbers: the
    # nonces repeat under the same key (and the receiver takes the new batches for replays)
    forgetful = Endpoint(KEYS["agent-0"], ROSTER, MISSION, clock=Clock(T0 - HOUR))
    assert _seq(_send(forgetful, 0)) < max(map(_seq, sent))


def test_a_crash_between_reservations_still_never_reuses_a_nonce(
    tmp_path: Path, monkeypatch: pytest.MonkeyPatch
) -> None:
    """The mark on disk is ahead of every number used, written before it is needed."""
    monkeypatch.setattr(messaging, "SEQ_RESERVE", 4)
    seq_file = tmp_path / "agent-0.seq"
    first = Endpoint(KEYS["agent-0"], ROSTER, MISSION, seq_file=seq_file, clock=Clock(T0))
    used = [_seq(_send(first, k)) for k in range(11)]  # three reservations
    assert int(seq_file.read_text()) > max(used)
    after = Endpoint(KEYS["agent-0"], ROSTER, MISSION, seq_file=seq_file, clock=Clock(0))
    assert _seq(_send(after, 0)) > max(used)


def test_a_batch_from_an_earlier_run_is_refused_as_stale(tmp_path: Path) -> None:
    old_run = Endpoint(KEYS["agent-0"], ROSTER, MISSION, clock=Clock(T0 - HOUR))
    recorded = _send(old_run, 7)
    skew = int(CLOCK_SKEW_S * 1e9)
    # a server started just now, or restarted later in this run, refuses it
    for started in (T0, T0 + HOUR):
        server = Endpoint(KEYS["server-0"], ROSTER, MISSION, clock=Clock(started))
        assert server.open(recorded) is None
        assert server.rejected == {"stale": 1}
    # what a peer sent shortly before the server (re)started is still taken (resent rounds)
    server = Endpoint(KEYS["server-0"], ROSTER, MISSION, clock=Clock(T0))
    recent = Endpoint(KEYS["agent-0"], ROSTER, MISSION, clock=Clock(T0 - skew + 10**9))
    assert server.open(_send(recent, 7)) is not None


def test_a_batch_dated_beyond_the_clock_skew_is_refused(tmp_path: Path) -> None:
    skew = int(CLOCK_SKEW_S * 1e9)
    server = Endpoint(KEYS["server-0"], ROSTER, MISSION, clock=Clock(T0))
    ahead = Endpoint(KEYS["agent-0"], ROSTER, MISSION, clock=Clock(T0 + skew + 10**9))
    assert server.open(_send(ahead, 1)) is None
    assert server.rejected == {"future": 1}
    near = Endpoint(KEYS["agent-0"], ROSTER, MISSION, clock=Clock(T0 + skew - 10**9))
    assert server.open(_send(near, 1)) is not None


def test_a_high_water_file_that_is_not_one_stops_the_node(tmp_path: Path) -> None:
    seq_file = tmp_path / "agent-0.seq"
    seq_file.write_text("twelve\n")
    with pytest.raises(ConfigError, match=r"agent-0\.seq is not a sequence high-water mark"):
        Endpoint(KEYS["agent-0"], ROSTER, MISSION, seq_file=seq_file)
    blocked = tmp_path / "file"
    blocked.write_text("")
    with pytest.raises(ConfigError, match=r"cannot read .*Not a directory"):
        Endpoint(KEYS["agent-0"], ROSTER, MISSION, seq_file=blocked / "agent-0.seq")
    unwritable = tmp_path / "agent-1.seq"
    unwritable.with_suffix(".tmp").mkdir()  # where the new mark would be written first
    with pytest.raises(ConfigError, match=r"cannot write .*agent-1\.seq"):
        Endpoint(KEYS["agent-0"], ROSTER, MISSION, seq_file=unwritable)
