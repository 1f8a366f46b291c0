"""Crash and rejoin: a server killed with SIGKILL mid-mission is started
again with the same command line and rejoins without a restart of the others; an agent
killed and started again picks the mission up at the current step.

Paced by the wall clock (at half real time: the model-privacy mission does not keep 10 Hz on
a loaded 2-core machine), the paper scenario without its communication-failure window. Run
one system test at a time on a small machine.
"""

from __future__ import annotations

import contextlib
import socket
import subprocess
import time
from pathlib import Path
from typing import Any

import pytest

from swarmshare.services.nodes.records import StepRecord
from tests.system.helpers import (
    AGENTS,
    DT_S,
    SCENARIO,
    SERVERS,
    agent_steps,
    event,
    kill_node,
    launch,
    log_events,
    node_pid,
    read_json,
    start_node,
    stop_node,
    swarmshare,
    tracebacks,
    wait_until,
)

pytestmark = [pytest.mark.system, pytest.mark.slow, pytest.mark.timeout(420)]

NMSE_TOL = 1e-12
SPEED = 0.5
PACED = ("--set", "mission.failure_window_s=[]", "--speed", str(SPEED))
#: A low id: it is one of the t + 1 canonical dealers of zero masks once it is back, so it
#: must deal again in step with the others.
VICTIM = 2
KILL_AT_S = 5.0
#: Steps of zero masks per deal (protocol.settings.MASK_BLOCK).
MASK_BLOCK = 64
#: How much less often the restarted agent may fly a secure control than the others over
#: the same steps. Deadline misses themselves are not asserted: a real-time run on a 2-core
#: machine shared with other work misses whole stretches when the load spikes (at load
#: average 30 a run without any kill missed 14 %); what shows that a rejoin went right is
#: exact (flags, NMSE, dealer agreement) or relative to the nodes that never stopped.
SECURE_SHORTFALL_MAX = 0.1


def _fly_and_restart_a_server(out: Path, *flags: str, duration_s: float) -> dict[str, Any]:
    """Launch a wall-clock mission, kill -9 server VICTIM at KILL_AT_S, start it again;
    what happened, for the assertions."""
    run = launch(out, *PACED, "--duration", str(duration_s), *flags)
    restarted = None
    log = out / "logs" / f"server-{VICTIM}.restart.log"
    try:
        t0 = float(run.wait_for_event("agent-0", "start", timeout=300)["t0"])
        kill_at = t0 + KILL_AT_S / SPEED
        wait_until(lambda: time.time() > kill_at, 60, "the mission to be under way")
        argv = kill_node(node_pid(out, "server", VICTIM))
        killed_at = time.time()
        restarted = start_node(argv, log)
        returncode = run.wait()
        stderr = run.stderr_tail()
    finally:
        code = stop_node(restarted)
        run.stop()
    events = {e["event"]: e for e in reversed(log_events(log))}  # first of each kind
    return {
        "returncode": returncode,
        "stderr": stderr,
        "t0": t0,
        "killed_step": int((killed_at - t0) * SPEED / DT_S),
        "restart_exit": code,
        "events": events,
        "log": log,
        "result": read_json(out / "nodes" / f"server-{VICTIM}.json"),
        "metrics": read_json(out / "metrics.json"),
    }


def _check_mission(got: dict[str, Any], steps: int) -> dict[str, Any]:
    """What every rejoin must keep: a complete, correct, collision-free mission."""
    assert got["returncode"] == 0, got["stderr"]
    assert got["restart_exit"] == 0, got["log"].read_text()[-2000:]
    assert tracebacks(got["log"].parent.parent) == []
    m: dict[str, Any] | None = got["metrics"]
    assert m is not None
    problems = []
    if m["steps"] != steps:
        problems.append(f"steps {m['steps']} != {steps}")
    if m["control_nmse"] is None or m["control_nmse"] > NMSE_TOL:
        problems.append(f"control_nmse {m['control_nmse']}")
    # Nobody is named: the restarted server's recovered shares are as exact as the others'
    # (recovered masks once kept only 2^-72 of their size, the agents' tolerance itself,
    # and under load an honest helper was at times named for one share of that block).
    named_steps = [s for recs in agent_steps(got["log"].parent.parent) for s in recs if s.wrong]
    if m["servers_flagged"] or named_steps:
        problems.append(f"servers_flagged {m['servers_flagged']} in {len(named_steps)} steps")
    if m["collisions"] != 0:
        problems.append(f"collisions {m['collisions']}")
    # A rejoin must never leave servers with different dealer sets for a zero-mask block.
    out = got["log"].parent.parent
    mixed = [
        e
        for log in sorted((out / "logs").glob("server-*.log"))
        for e in log_events(log)
        if e.get("event") == "masks_failed" and "dealt zero masks" in str(e.get("error"))
    ]
    if mixed:
        problems.append(f"dealer sets disagreed: {mixed}")
    assert not problems, "\n".join([*problems, f"faults: {m['faults']}"])
    return m


def test_killed_server_recovers_its_shares_and_serves_again(tmp_path: Path) -> None:
    """Model privacy, cached gains, Beaver, the gain shares refreshed every mask block: the
    restarted server gets its gain share of the current epoch and its current zero-mask
    shares back from the others, declares ready and answers again; an epoch refreshed
    without it it recovers too, and the next it refreshes with the others. The agents never
    flag it, and the control stays exact."""
    duration_s = 20.0
    got = _fly_and_restart_a_server(
        tmp_path / "run",
        "--privacy", "model", "--riccati", "cached", "--mult", "beaver",
        "--set", "protocol.refresh_every_s=6.4",
        duration_s=duration_s,
    )  # fmt: skip
    m = _check_mission(got, round(duration_s / DT_S))
    events = got["events"]
    for name in ("rejoining", "gain_recovered", "recovered", "ready", "serving_again"):
        assert name in events, f"restarted server never logged {name!r}: {sorted(events)}"
    # it held a gain share of every epoch from its rejoin on (epochs start at blocks 1-3)
    victim = log_events(got["log"])
    held = {e["epoch"] for e in victim if e.get("event") == "gain_recovered"}
    held |= {e["epoch"] for e in victim if e.get("event") in ("refresh_recovered", "refreshed")}
    assert held == set(range(min(held), 4)), victim
    logs = got["log"].parent
    for j in (0, 7, 12):
        refreshed = [e["epoch"] for e in log_events(logs / f"server-{j}.log")
                     if e.get("event") == "refreshed"]  # fmt: skip
        assert refreshed == [1, 2, 3], (j, refreshed)
    # No false rejoin: the servers that started with the mission (and the victim's first
    # run) computed their gains themselves.
    assert [j for j in range(SERVERS) if event(logs / f"server-{j}.log", "rejoining")] == []
    assert all(event(logs / f"server-{j}.log", "gains") for j in range(SERVERS))
    recovered = events["recovered"]
    assert recovered["mask_blocks"], recovered  # it did not wait for a block dealt with it
    back = events["serving_again"]["step"]
    silent = back - got["killed_step"]
    assert got["result"] is not None and got["result"]["rejoined"] is True
    served = got["result"]["steps_served"]
    assert served >= 0.8 * (round(duration_s / DT_S) - back), got["result"]
    # ...and agents took its answers: steps decoded from all 13 servers after it was back.
    full = [
        r.step
        for records in agent_steps(got["log"].parent.parent)
        for r in records
        if r.step > back and r.shares == SERVERS
    ]
    assert full, "no agent step after the rejoin had all 13 servers' answers"
    # ...also in the first mask block dealt with it again (as one of the t + 1 dealers).
    dealt = MASK_BLOCK * recovered["first_dealt_block"]
    assert dealt < round(duration_s / DT_S), recovered
    assert [k for k in full if k >= dealt], f"no step from {dealt} on had all 13 answers"
    print(
        f"\nrejoin (model): killed at step {got['killed_step']}, serving again at step {back} "
        f"(silent {silent} steps), recovery {recovered['seconds']} s, mask blocks "
        f"{recovered['mask_blocks']}, served {served}, NMSE {m['control_nmse']:.2e}, "
        f"deadline misses {m['deadline_misses']}"
    )


def test_a_helper_lying_about_its_shares_is_not_believed(tmp_path: Path) -> None:
    """Server 5 answers the restarted server's recoveries with its shares plus 1e-6 of
    themselves (``faults.byzantine_in = ["recovery"]``, mode ``offset``): its gain share and
    its zero masks. The restarted server takes a share only from a group of helper sets
    with no helper in common that agree: the gain share from two or more sets of 5 without
    server 5, each mask block from four or more sets of 9 without it.
    The agents never name the restarted server. Believed, either lie would have had every
    agent name it (an honest server): the gain's for the rest of the mission, a mask's from
    the first step of its block."""
    duration_s = 20.0
    got = _fly_and_restart_a_server(
        tmp_path / "run",
        "--privacy", "model", "--riccati", "cached", "--mult", "beaver",
        "--set", "faults.byzantine=[5]", "--set", 'faults.byzantine_in=["recovery"]',
        "--set", 'faults.byzantine_mode="offset"',
        duration_s=duration_s,
    )  # fmt: skip
    events = got["events"]  # how the shares were taken first: it explains what follows
    assert "recovery_unchecked" not in events, events["recovery_unchecked"]
    assert "recovery_disagreed" in events, sorted(events)
    helpers = events["gain_recovered"]["helpers"]  # of the agreeing sets (2 or more)
    assert 5 not in helpers, helpers
    masks = [e for e in log_events(got["log"]) if e.get("event") == "masks_recovered"]
    assert masks, f"no mask block recovered: {events.get('masks_not_recovered')}"
    for e in masks:  # the helpers of the sets that confirmed
        assert 5 not in e["helpers"] and len(e["helpers"]) >= 9, e
    m = _check_mission(got, round(duration_s / DT_S))
    assert VICTIM not in m["servers_flagged"], m["servers_flagged"]
    assert "serving_again" in events, sorted(events)
    print(f"\nlying helper: mask blocks {[e['block'] for e in masks]} recovered, checked")


def test_killed_server_rejoins_in_state_privacy(tmp_path: Path) -> None:
    """State privacy has no long-lived secret: the restarted server just serves again."""
    duration_s = 12.0
    got = _fly_and_restart_a_server(tmp_path / "run", "--privacy", "state", duration_s=duration_s)
    m = _check_mission(got, round(duration_s / DT_S))
    assert "rejoining" not in got["events"]  # nothing to recover
    assert got["result"] is not None
    served = got["result"]["steps_served"]
    assert served > 0
    print(
        f"\nrejoin (state): killed at step {got['killed_step']}, served {served} steps after "
        f"the restart, NMSE {m['control_nmse']:.2e}"
    )


# -- an agent stops and starts again ---------------------------------------------------------

#: At the back of the formation (slot angle 180 deg, the path heads east-north-east): while
#: it holds position the others fly away from it, and it catches up from behind.
AGENT_VICTIM = 3


def test_killed_agent_resumes_at_the_current_step(tmp_path: Path) -> None:
    """An agent killed with SIGKILL and started again takes the mission's start time from
    the others, rejoins at the step due, and keeps its earlier steps: steps.jsonl holds
    every step once (those it was down for are held on the fallback, flagged agent_down),
    and the metrics of the whole run are computed as usual."""
    from swarmshare.services.analysis import metrics
    from swarmshare.services.config import load_config
    from swarmshare.services.launcher import prepare

    duration_s = 20.0  # a restarted process may take 20 s to start on a loaded machine
    steps = round(duration_s / DT_S)
    servers = 7  # fewer processes than the paper's 13, for the same reason
    overrides: dict[str, object] = {
        "protocol.servers": servers,
        "protocol.threshold": 2,
        "protocol.privacy": "state",
        "timing.speed": SPEED,
        "mission.duration_s": duration_s,
        "mission.failure_window_s": [],
    }
    cfg = load_config(SCENARIO, overrides)
    out = tmp_path / "run"
    out.mkdir(parents=True)
    run_cfg, endpoint = prepare(cfg, out, None)
    config = str((out / "run.toml").resolve())
    logs = out / "logs"
    procs: dict[str, subprocess.Popen[bytes]] = {}
    victim = f"agent-{AGENT_VICTIM}"
    try:
        procs["router"] = start_node(
            swarmshare("router", "--listen", endpoint), logs / "router.log"
        )
        host, port = endpoint.split("/", 1)[1].rsplit(":", 1)
        wait_until(lambda: _listening(host, int(port)), 30, "the router to listen")
        for role, count in (("server", servers), ("agent", AGENTS)):
            for k in range(count):
                name = f"{role}-{k}"
                argv = swarmshare(role, "--id", str(k), "--config", config)
                procs[name] = start_node(argv, logs / f"{name}.log")
        t0 = float(wait_until(lambda: event(logs / "agent-0.log", "start"), 120, "the start")["t0"])
        kill_at = t0 + KILL_AT_S / SPEED
        wait_until(lambda: time.time() > kill_at, 60, "the mission to be under way")
        argv = kill_node(procs[victim].pid)
        killed_step = int((time.time() - t0) * SPEED / DT_S)
        procs[victim] = start_node(argv, logs / f"{victim}.restart.log")
        agents = [procs[f"agent-{i}"] for i in range(AGENTS)]
        for proc in agents:
            proc.wait(timeout=duration_s / SPEED + 120)
        codes = {f"agent-{i}": p.returncode for i, p in enumerate(agents)}
    finally:
        for proc in procs.values():
            stop_node(proc)
    assert codes == dict.fromkeys(codes, 0), codes
    assert tracebacks(out) == []
    rejoin = event(logs / f"{victim}.restart.log", "rejoin")
    assert rejoin is not None, (logs / f"{victim}.restart.log").read_text()[-2000:]
    first = rejoin["first_step"]
    assert killed_step < first < steps

    records = agent_steps(out)[AGENT_VICTIM]
    assert [r.step for r in records] == list(range(steps))
    down = [r.step for r in records if r.agent_down]
    assert down == list(range(down[0], first)) and down[0] <= killed_step + 1, down
    assert all(r.secure is None and not r.link_up for r in records if r.agent_down)
    secure_after = _secure_share(records, first)
    others = [_secure_share(r, first) for i, r in enumerate(agent_steps(out)) if i != AGENT_VICTIM]
    assert secure_after >= min(others) - SECURE_SHORTFALL_MAX, (secure_after, others)

    m = metrics.write(run_cfg, out)
    assert m["steps"] == steps
    assert m["control_nmse"] is not None and m["control_nmse"] <= NMSE_TOL
    assert m["collisions"] == 0
    assert m["servers_flagged"] == []
    print(
        f"\nagent rejoin: killed at step {killed_step}, resumed at step {first} "
        f"({len(down)} steps held), secure after resuming {secure_after:.1%} (others "
        f"{min(others):.1%}-{max(others):.1%}), "
        f"NMSE {m['control_nmse']:.2e}, min pair distance {m['min_pair_distance_m']:.2f} m"
    )


def _secure_share(records: list[StepRecord], first: int) -> float:
    """Fraction of the steps from ``first`` on flown with a secure control."""
    after = [r for r in records if r.step >= first]
    return sum(r.secure is not None for r in after) / len(after)


def _listening(host: str, port: int) -> bool:
    with contextlib.suppress(OSError), socket.create_connection((host, port), timeout=0.5):
        return True
    return False
