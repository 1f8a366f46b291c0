"""Servers that crash during the setup (model privacy, 13 servers, t = 4: the gains are
computed on shares before anything flies).

Each server is killed with SIGKILL while the gain computation runs, the hardest moment: its
rounds are in flight. Up to 3 lost, the others compute the gains again without them and the
mission flies secure; with 4 lost the 2t + 1 = 9 left finish the setup, but no answer has
redundancy left to check it, so no agent flies one (and the gains, computed unchecked, are
never handed to a restarted server); with 5 lost nobody can answer, and every node says so
and exits within 30 s.
"""

from __future__ import annotations

import json
import os
import signal
import time
from collections.abc import Callable
from pathlib import Path
from typing import Any

import pytest

from tests.system.helpers import (
    AGENTS,
    Eavesdropper,
    event,
    free_endpoint,
    kill_node,
    launch,
    log_events,
    node_pid,
    start_node,
    stop_node,
    tracebacks,
    wait_until,
)

pytestmark = [pytest.mark.system, pytest.mark.slow, pytest.mark.timeout(400)]

SERVERS = 13
#: Into the gain computation (it takes about 10 s here) when the servers are killed.
INTO_GAINS_S = 2.0


def _kill_during_gains(
    out: Path, killed: int, *flags: str, before_kill: Callable[[], None] = lambda: None
) -> tuple[Any, list[list[str]]]:
    """Launch a model-privacy mission; SIGKILL the ``killed`` highest servers while the
    gains are computed; the launch and the killed servers' command lines."""
    run = launch(
        out, "--privacy", "model", "--mult", "reshare", "--speed", "max",
        "--set", "mission.failure_window_s=[]", *flags,
    )  # fmt: skip
    before_kill()
    run.wait_for_event("server-0", "model_received")
    time.sleep(INTO_GAINS_S)
    argvs = [kill_node(node_pid(out, "server", SERVERS - 1 - k)) for k in range(killed)]
    return run, argvs


def _survivors(killed: int) -> list[str]:
    return [f"server-{j}" for j in range(SERVERS - killed)]


def _metrics(out: Path) -> dict[str, Any]:
    metrics: dict[str, Any] = json.loads((out / "metrics.json").read_text())
    return metrics


def _flew_secure(out: Path) -> None:
    """Every agent-step of the run flew a secure control, exact and without collision."""
    m = _metrics(out)
    assert m["secure_steps"] == m["steps"] * AGENTS, m["fallback_reasons"]
    assert m["control_nmse"] <= 1e-12 and m["collisions"] == 0


def test_three_servers_crashing_in_the_setup_leave_a_secure_mission(tmp_path: Path) -> None:
    out = tmp_path / "run"
    run, _ = _kill_during_gains(out, 3, "--duration", "3")
    try:
        assert run.wait() == 0, run.stderr_tail()
    finally:
        run.stop()
    _flew_secure(out)
    for name in _survivors(3):
        again = event(out / "logs" / f"{name}.log", "gains_again")
        assert again is not None and {10, 11, 12} >= set(again["down"]) != set(), (name, again)
        assert event(out / "logs" / f"{name}.log", "gains_unchecked") is None
    assert tracebacks(out) == []


def test_a_server_that_sees_three_crashes_at_once_joins_the_others_attempt(
    tmp_path: Path,
) -> None:
    """server-9 is stopped (SIGSTOP) in the gain computation; server-12 crashes, and the
    others compute again without it; 1.6 s later servers 11 and 10 crash, and they compute
    again without those too. server-9 resumes (SIGCONT) and sees all three gone at once: one
    failed attempt for it, two for the others, and they must still meet in the same one
    (a server whose crashes arrive slower than another's, as on a loaded machine)."""
    out = tmp_path / "run"
    run = launch(
        out, "--privacy", "model", "--mult", "reshare", "--speed", "max",
        "--set", "mission.failure_window_s=[]", "--duration", "3",
    )  # fmt: skip
    try:
        run.wait_for_event("server-0", "model_received")
        time.sleep(INTO_GAINS_S)
        frozen = node_pid(out, "server", 9)
        os.kill(frozen, signal.SIGSTOP)
        try:
            kill_node(node_pid(out, "server", 12))
            time.sleep(1.6)
            for j in (11, 10):
                kill_node(node_pid(out, "server", j))
            time.sleep(1.6)
        finally:
            os.kill(frozen, signal.SIGCONT)
        assert run.wait() == 0, run.stderr_tail()
    finally:
        run.stop()
    _flew_secure(out)
    downs, attempts = {}, {}
    for name in _survivors(3):
        events = log_events(out / "logs" / f"{name}.log")
        downs[name] = [e["down"] for e in events if e["event"] == "gains_again"]
        attempts[name] = next(e["step"] for e in events if e["event"] == "gains")
    assert downs["server-9"] == [[10, 11, 12]], downs
    assert all(len(seen) >= 2 for name, seen in downs.items() if name != "server-9"), downs
    assert attempts == dict.fromkeys(downs, 3), attempts  # three gone: attempt 3 for all
    assert tracebacks(out) == []


def test_a_copied_token_of_a_server_crashing_in_the_setup_does_not_hold_it(
    tmp_path: Path,
) -> None:
    """An outsider declares a copy of every genuine live token (anyone on the router can
    declare a key it saw); server-12 is killed in the gain computation. Its token lives on,
    but it is silent: within ``timing.silence_s`` (8 s here) the others drop it
    (``silent``) and compute the gains without it. Held live, it would fail every attempt
    of the setup at the round deadline."""
    out = tmp_path / "run"
    endpoint = free_endpoint()
    copies: dict[str, Any] = {}
    watchers: list[Any] = []

    def copy_tokens() -> None:
        outsider = Eavesdropper(endpoint)
        outsider.subscriber.undeclare()  # it watches tokens only

        def copy(sample: Any) -> None:
            key = str(sample.key_expr)
            if "/live/server-" in key and key not in copies:
                copies[key] = outsider.session.liveliness().declare_token(key)

        watchers.extend([outsider, outsider.session.liveliness().declare_subscriber(
            "swarmshare/paper/live/**", copy, history=True
        )])  # fmt: skip

    run, _ = _kill_during_gains(
        out, 1, "--duration", "3", "--listen", endpoint, "--set", "timing.silence_s=8.0",
        before_kill=copy_tokens,
    )  # fmt: skip
    try:
        assert any("/server-12/" in key for key in copies), sorted(copies)
        assert run.wait() == 0, run.stderr_tail()
    finally:
        if watchers:
            watchers[1].undeclare()
            for token in copies.values():
                token.undeclare()
            watchers[0].close()
        run.stop()
    _flew_secure(out)
    for name in _survivors(1):
        events = log_events(out / "logs" / f"{name}.log")
        assert any(e["event"] == "silent" and e["server"] == "server-12" for e in events), name
        again = event(out / "logs" / f"{name}.log", "gains_again")
        assert again is not None and again["down"] == [12], (name, again)
    assert tracebacks(out) == []


def test_four_servers_crashing_leave_2t_plus_1_that_finish_but_fly_nothing_unchecked(
    tmp_path: Path,
) -> None:
    """The 9 left complete the setup; every agent-step flies the local fallback and says
    why; a killed server started again is refused the unchecked gains and says why."""
    out = tmp_path / "run"
    run, argvs = _kill_during_gains(out, 4, "--duration", "20")
    restarted = None
    try:
        wait_until(lambda: (out / "nodes" / "agent-0.steps.jsonl").exists(), 120, "flying")
        log = out / "logs" / "server-12.again.log"
        restarted = start_node(argvs[0], log)
        assert restarted.wait(timeout=120) != 0
        assert run.wait() == 0, run.stderr_tail()
    finally:
        stop_node(restarted)
        run.stop()
    m = _metrics(out)
    steps = m["steps"] * AGENTS
    assert m["secure_steps"] == 0
    assert m["fallback_reasons"] == {"no redundancy to check the shares": steps}
    assert m["collisions"] == 0
    for name in _survivors(4):
        unchecked = event(out / "logs" / f"{name}.log", "gains_unchecked")
        assert unchecked is not None and unchecked["servers"] == list(range(9)), name
        refusals = [
            e for e in log_events(out / "logs" / f"{name}.log") if e["event"] == "recovery_refused"
        ]
        assert all("without redundancy" in e["reason"] for e in refusals), refusals
    last = log.read_text().strip().splitlines()[-1]
    assert last.startswith("swarmshare server: no helper set gave ['gain.0']"), last
    assert "computed by only 9 servers" in last and "without redundancy" in last, last


def test_five_servers_crashing_stop_every_node_within_30_s(tmp_path: Path) -> None:
    out = tmp_path / "run"
    run, _ = _kill_during_gains(out, 5, "--duration", "3")
    killed_at = time.monotonic()
    try:
        assert run.wait(timeout=60) != 0
        took = time.monotonic() - killed_at
    finally:
        run.stop()
    assert took <= 30.0, f"the run took {took:.0f} s to fail"
    down = ", ".join(f"server-{j}" for j in range(8, 13))
    for name in [*_survivors(5), *(f"agent-{i}" for i in range(AGENTS))]:
        last = (out / "logs" / f"{name}.log").read_text().strip().splitlines()[-1]
        # one line that names what is missing (a server may also have seen another give up)
        assert last.startswith(f"swarmshare {name.split('-')[0]}: "), (name, last)
        assert "servers are needed" in last or "quorum lost" in last, (name, last)
        assert down in last or "down [8, 9, 10, 11, 12]" in last, (name, last)
