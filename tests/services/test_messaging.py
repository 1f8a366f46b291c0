"""Freshness of the encrypted batches: nonces never repeat across restarts, whatever the
clock does; a batch recorded before its recipient restarted (in this run or an earlier one,
same keys) is refused; a token counts only while its node is up in the session that signed
it.

The attacker here is the strongest the design admits without keys: it records every batch a
node ever sent and plays them back to any node at any time, and the node's clock may step
back (a companion computer without a real-time clock, an NTP correction).
"""

from __future__ import annotations

from pathlib import Path

import numpy as np
import pytest

from swarmshare.protocol.crypto import NodeKeys, Roster
from swarmshare.protocol.errors import ConfigError
from swarmshare.protocol.wire import Payload, decode_envelope
from swarmshare.services.network import messaging
from swarmshare.services.network.messaging import Endpoint, Tokens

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
    receiver = Endpoint(KEYS["server-0"], ROSTER, MISSION, clock=Clock(T0 - HOUR))
    again.learn("server-0", receiver.session)
    later = [_send(again, k) for k in range(5)]
    assert min(map(_seq, later)) > max(map(_seq, sent))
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


def _restart(name: str, seq_file: Path, now: int) -> Endpoint:
    return Endpoint(KEYS[name], ROSTER, MISSION, seq_file=seq_file, clock=Clock(now))


def _pair(tmp_path: Path) -> tuple[Endpoint, Endpoint]:
    """An agent and a server that know each other's sessions."""
    agent = _restart("agent-0", tmp_path / "agent-0.seq", T0)
    server = _restart("server-0", tmp_path / "server-0.seq", T0)
    agent.learn("server-0", server.session)
    server.learn("agent-0", agent.session)
    return agent, server


def test_sessions_grow_across_restarts_whatever_the_clock(tmp_path: Path) -> None:
    seq_file = tmp_path / "agent-0.seq"
    sessions = [_restart("agent-0", seq_file, now).session for now in (T0, T0 - HOUR, 0, T0)]
    assert sessions == sorted(set(sessions))


def test_a_batch_sealed_before_its_recipient_restarted_is_refused(tmp_path: Path) -> None:
    """Whenever it was recorded (this run or an earlier one under the same keys) and
    whatever the clocks say: the recipient's new session was not known to the sender."""
    agent, server = _pair(tmp_path)
    recorded = [_send(agent, k) for k in range(3)]
    assert server.open(recorded[0]) is not None
    again = _restart("server-0", tmp_path / "server-0.seq", T0)  # same clock reading
    assert [again.open(d) for d in recorded] == [None] * 3
    assert again.rejected == {"stale": 3}
    # what the node logs: the first refused for each reason, and why
    assert list(again.first_rejected) == ["stale"]
    assert "not this one" in again.first_rejected["stale"]
    agent.learn("server-0", again.session)
    assert again.open(_send(agent, 3)) is not None


def test_a_batch_from_a_session_its_sender_has_left_is_refused(tmp_path: Path) -> None:
    agent, server = _pair(tmp_path)
    unseen = _send(agent, 0)  # recorded on the way, never delivered
    later = _restart("agent-0", tmp_path / "agent-0.seq", T0 - HOUR)
    later.learn("server-0", server.session)
    assert server.open(_send(later, 1)) is not None
    assert server.open(unseen) is None
    assert server.rejected == {"stale": 1}


def test_a_token_counts_only_while_its_session_is_confirmed(tmp_path: Path) -> None:
    """A signed token can be copied and replayed by anyone: it counts once its node sealed
    something for the reader's own session, and only for that node's newest session."""
    prefix = f"swarmshare/{MISSION}"
    server = _restart("server-0", tmp_path / "server-0.seq", T0)
    agent = _restart("agent-0", tmp_path / "agent-0.seq", T0)
    old = agent.read_token(prefix, "ready", server.token(prefix, "ready", 5))
    assert old is not None and not agent.current(old)  # a replay looks just like this
    server.learn("agent-0", agent.session)
    assert agent.open(server.seal("hello", step=0, round=0, payloads={"agent-0": Payload()}))
    assert agent.current(old) and agent.unconfirmed() == []
    # the server restarts: its token of the earlier session no longer counts, nor its new
    # one until the new session is confirmed
    restarted = _restart("server-0", tmp_path / "server-0.seq", T0 - HOUR)
    new = agent.read_token(prefix, "ready", restarted.token(prefix, "ready", 6))
    assert new is not None and not agent.current(new) and not agent.current(old)
    assert agent.unconfirmed() == ["server-0"]
    restarted.learn("agent-0", agent.session)
    agent.open(restarted.seal("hello", step=0, round=0, payloads={"agent-0": Payload()}))
    assert agent.current(new) and not agent.current(old)
    # the old token read again (a replay) is refused and changes nothing
    assert agent.read_token(prefix, "ready", server.token(prefix, "ready", 5)) is None
    assert agent.rejected == {"old_token": 1}
    assert agent.current(new) and not agent.current(old)


def test_a_book_of_tokens_counts_each_node_once_and_only_while_it_is_up(tmp_path: Path) -> None:
    """What agents and servers act on: the newest token of each accepted node, while its
    session is confirmed. The strongest input a keyless outsider has is a genuine token
    declared again after its node crashed (or after it restarted): neither counts."""
    prefix = f"swarmshare/{MISSION}"
    agent, server = _pair(tmp_path)
    live = Tokens(agent, "live", lambda name: name.startswith("server-"))
    ready = Tokens(agent, "ready", lambda name: True, keep=True)
    first = agent.read_token(prefix, "live", server.token(prefix, "live", 5))
    mine = agent.read_token(prefix, "ready", agent.token(prefix, "ready", 5))
    live.update(first, alive=True)
    live.update(mine, alive=True)  # not a server: not kept
    ready.update(mine, alive=True)
    assert live.current() == {} and ready.current() == {"agent-0": mine}
    agent.open(server.seal("hello", step=0, round=0, payloads={"agent-0": Payload()}))
    assert live.current() == {"server-0": first}
    # the server restarts: the first session's token, declared again by anyone, no longer
    # counts, and an older one read after the newer is not taken over it
    restarted = _restart("server-0", tmp_path / "server-0.seq", T0 - HOUR)
    second = agent.read_token(prefix, "live", restarted.token(prefix, "live", 6))
    live.update(second, alive=True)
    live.update(first, alive=True)
    assert live.held == {"server-0": second} and live.current() == {}
    restarted.learn("agent-0", agent.session)
    agent.open(restarted.seal("hello", step=0, round=0, payloads={"agent-0": Payload()}))
    assert live.current() == {"server-0": second}
    # the old token going (its copy undeclared) leaves the new one; the new one going ends it
    live.update(first, alive=False)
    assert live.current() == {"server-0": second}
    live.update(second, alive=False)
    assert live.current() == {}
    ready.update(mine, alive=False)  # kept: a ready node stays ready
    assert ready.current() == {"agent-0": mine}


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
