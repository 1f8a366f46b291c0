"""``swarmshare run`` end to end: real router, 13 servers and 6 agents as OS processes.

Missions are short (3 s at speed "max") except where wall-clock pacing matters (signals,
server crashes). Run one system test at a time on a small machine.
"""

from __future__ import annotations

import math
import os
import signal
import stat
import struct
import time
from collections import Counter
from pathlib import Path
from typing import Any

import pytest

from swarmshare.services.nodes.records import StepRecord
from tests.system.helpers import (
    AGENTS,
    DT_S,
    SERVERS,
    TRAJECTORY_HEADER,
    Eavesdropper,
    Finished,
    agent_steps,
    cmdline,
    describe,
    free_endpoint,
    launch,
    node_pid,
    read_json,
    read_trajectories,
    recovery_from_trajectories,
    run_cli,
    run_mission,
    run_processes,
    tracebacks,
    undecodable,
    wait_until,
)

pytestmark = [pytest.mark.system, pytest.mark.timeout(300)]

SHORT_S = 3.0
SHORT_STEPS = round(SHORT_S / DT_S)
#: Secure controls reconstructed by the agents vs plaintext on the same inputs.
NMSE_TOL = 1e-12
SHORT = ("--speed", "max", "--duration", str(SHORT_S))


# -- 1, 2: a mission completes and leaves nothing behind -------------------------------------

MODES = {
    "state-beaver": ("--privacy", "state", "--mult", "beaver"),
    "model-beaver": ("--privacy", "model", "--mult", "beaver"),
    "model-reshare": ("--privacy", "model", "--mult", "reshare"),
}


@pytest.fixture(
    scope="module",
    # model-beaver's mission is the costliest (55 s): its tests run with the slow ones
    params=[pytest.param(m, marks=pytest.mark.slow) if m == "model-beaver" else m for m in MODES],
)
def mission(request: pytest.FixtureRequest, tmp_path_factory: pytest.TempPathFactory) -> Finished:
    """One short mission per privacy/multiplication mode, shared by the tests below."""
    out = tmp_path_factory.mktemp(request.param) / "run"
    return run_mission(out, *SHORT, *MODES[request.param], report=True)


def test_mission_completes(mission: Finished) -> None:
    assert mission.returncode == 0, mission.tail
    assert "Traceback" not in mission.stderr
    assert tracebacks(mission.out) == []
    m = mission.metrics
    # Every check at once, so one failure does not hide the others.
    problems = []
    if m["steps"] != SHORT_STEPS:
        problems.append(f"steps {m['steps']} != {SHORT_STEPS}")
    if m["deadline_misses"] != 0:
        problems.append(
            f"deadline_misses {m['deadline_misses']}; agents said: {undecodable(mission.out)}"
        )
    if m["control_nmse"] is None or m["control_nmse"] > NMSE_TOL:
        problems.append(f"control_nmse {m['control_nmse']} > {NMSE_TOL}")
    if m["secure_steps"] != SHORT_STEPS * AGENTS:
        problems.append(f"secure_steps {m['secure_steps']} != {SHORT_STEPS * AGENTS}")
    if m["servers_flagged"]:
        problems.append(f"servers_flagged {m['servers_flagged']}")
    assert not problems, "\n".join([*problems, f"faults: {m['faults']}"])
    header, rows = read_trajectories(mission.out)
    assert header == TRAJECTORY_HEADER
    assert len(rows) == SHORT_STEPS * AGENTS
    assert Counter(int(r[1]) for r in rows) == dict.fromkeys(range(AGENTS), SHORT_STEPS)


def test_flight_metrics_agree_with_trajectories(mission: Finished) -> None:
    """metrics.json's separation and clearance match a plain recomputation from the CSV."""
    _, rows = read_trajectories(mission.out)
    by_time: dict[str, dict[int, tuple[float, float]]] = {}
    for r in rows:
        by_time.setdefault(r[0], {})[int(r[1])] = (float(r[2]), float(r[3]))
    pair = min(
        math.dist(ps[i], ps[j])
        for ps in by_time.values()
        for i in range(AGENTS)
        for j in range(i + 1, AGENTS)
    )
    obstacles = [((8.0, 5.0), 3.0), ((18.0, 7.0), 3.0)]  # scenarios/paper.toml
    clearance = min(
        math.dist(p, c) - radius
        for ps in by_time.values()
        for p in ps.values()
        for c, radius in obstacles
    )
    m = mission.metrics
    assert m["min_pair_distance_m"] == pytest.approx(pair, abs=1e-9)
    assert m["min_obstacle_clearance_m"] == pytest.approx(clearance, abs=1e-9)
    assert m["collisions"] == 0
    assert m["min_pair_distance_m"] >= 0.8
    # paper.toml's window (10-15 s) lies beyond this short run: nothing to recover from
    _assert_recovery_agrees(mission.out, m, (10.0, 15.0))
    assert m["recovery_time_s"] is None


def _assert_recovery_agrees(
    out: Path, m: dict[str, Any], window_s: tuple[float, float] | None
) -> None:
    level, recovered = recovery_from_trajectories(out, window_s)
    assert m["recovery_level_m"] == (None if level is None else pytest.approx(level, abs=1e-9))
    assert m["recovery_time_s"] == (
        None if recovered is None else pytest.approx(recovered, abs=1e-6)
    )


def test_run_writes_the_report(mission: Finished) -> None:
    """``swarmshare run`` ends with the plots and report.html, and says where."""
    page = mission.out / "report.html"
    assert f"report: {page}" in mission.stdout
    html = page.read_text()
    pngs = sorted((mission.out / "plots").glob("*.png"))
    assert len(pngs) == 7
    for png in pngs:
        assert png.read_bytes()[:8] == b"\x89PNG\r\n\x1a\n"
        assert f"plots/{png.name}" in html


def test_no_process_left_behind(mission: Finished) -> None:
    assert mission.endpoint is not None
    assert mission.leftovers == {}, "still running right after the launcher exited:\n" + (
        describe(mission.leftovers)
    )
    assert run_processes(mission.out, mission.endpoint) == {}


@pytest.mark.slow
def test_agents_can_share_a_process_in_simulation(tmp_path: Path) -> None:
    """``--agents-per-process 3``: the six agents fly in two processes, each with its own
    keys, session, pilot and vehicle; the mission is the same (every step secure, exact),
    and each agent is charged its share of its process's CPU."""
    run = run_mission(tmp_path / "run", *SHORT, "--privacy", "state", "--agents-per-process", "3")
    assert run.returncode == 0, run.tail
    assert "6 agents in 2 processes" in " ".join(run.stderr.split())  # however it wraps
    assert tracebacks(run.out) == []
    m = run.metrics
    assert m["secure_steps"] == SHORT_STEPS * AGENTS, m["faults"]
    assert m["control_nmse"] is not None and m["control_nmse"] <= NMSE_TOL
    logs = sorted(p.name for p in (run.out / "logs").glob("agent*.log"))
    assert logs == ["agents-0-2.log", "agents-3-5.log"]
    for i in range(AGENTS):
        node = read_json(run.out / "nodes" / f"agent-{i}.json")
        assert node is not None and node["nodes_in_process"] == 3
    assert m["processes"]["agent"]["count"] == AGENTS


def test_failure_window_flies_on_the_fallback(tmp_path: Path) -> None:
    """Links cut from 1 s to 2 s: those steps fly locally; none is a deadline miss. (Calm
    air: with the default wind the shape error after a 1 s window need not be back under its
    level within the 1 s left, and recovery is what is checked here.)"""
    run = run_mission(
        tmp_path / "run",
        *SHORT,
        "--privacy",
        "state",
        "--set",
        "mission.failure_window_s=[1.0,2.0]",
        "--set",
        "vehicle.gust_m_s2=0",
    )
    assert run.returncode == 0, run.tail
    m = run.metrics
    cut = range(10, 20)
    assert m["steps"] == SHORT_STEPS
    assert m["deadline_misses"] == 0
    assert m["secure_steps"] == (SHORT_STEPS - len(cut)) * AGENTS
    assert m["control_nmse"] <= NMSE_TOL
    _assert_recovery_agrees(run.out, m, (1.0, 2.0))
    assert m["recovery_time_s"] is not None
    for records in agent_steps(run.out):
        down = [r.step for r in records if not r.link_up]
        assert down == list(cut)
        assert all(r.secure is None for r in records if r.step in cut)
        assert all(r.secure is not None for r in records if r.step not in cut)


# -- 3: Ctrl-C and SIGTERM -------------------------------------------------------------------


STOPS = {
    "SIGINT": (signal.SIGINT, False),
    "SIGTERM": (signal.SIGTERM, False),
    # A terminal's Ctrl-C: SIGINT to the launcher and its children at once; the launcher
    # started as a script's background job is (with SIGINT ignored), which its nodes do not
    # inherit: they stop on it, so it must stop too, not report their end as the mission's.
    "ctrl-c-group": (signal.SIGINT, True),
}


@pytest.mark.parametrize(
    "how",
    # SIGINT or SIGTERM to the launcher alone is the group's case less the children's own
    # signal: with the slow tests
    [pytest.param(s, marks=pytest.mark.slow) for s in ("SIGINT", "SIGTERM")] + ["ctrl-c-group"],
)
def test_signal_stops_every_child(tmp_path: Path, how: str) -> None:
    sig, group = STOPS[how]
    out = tmp_path / "run"
    run = launch(
        out,
        *("--privacy", "state", "--speed", "1.0", "--duration", "120"),
        new_session=group,
        ignoring_sigint=group,
    )
    try:
        run.wait_for_event("agent-0", "start")
        endpoint = run.endpoint
        children = dict(run_processes(out, endpoint))
        children.pop(run.proc.pid, None)
        assert len(children) == 1 + SERVERS + AGENTS, describe(children)
        if group:
            os.killpg(run.proc.pid, sig)
        else:
            run.proc.send_signal(sig)
        started = time.monotonic()
        returncode = run.wait(timeout=20)
        took = time.monotonic() - started
        assert returncode != 0  # interrupted, not a finished mission
        assert "Traceback" not in run.stderr(), run.stderr_tail()
        alive = {pid: argv for pid, argv in children.items() if cmdline(pid) == argv}
        assert alive == {}, f"{took:.1f} s after {how}, still running:\n" + describe(alive)
        assert run_processes(out, endpoint) == {}
        # Children were stopped, not killed: every node wrote its result file on the way out.
        results = {p.stem for p in (out / "nodes").glob("*.json")}
        expected = {f"server-{j}" for j in range(SERVERS)} | {f"agent-{i}" for i in range(AGENTS)}
        assert results == expected
    finally:
        run.stop()


# -- 4: an eavesdropper on the router sees no state -----------------------------------------


def _state_needles(steps: list[list[StepRecord]]) -> dict[bytes, str]:
    """Byte patterns of every true state value, each with a description.

    Step 0 is skipped: agents start at rest on their public formation slots.
    """
    needles: dict[bytes, str] = {}
    for i, records in enumerate(steps):
        for rec in records:
            if rec.step == 0:
                continue
            x = rec.x.tolist()
            where = f"agent {i} step {rec.step}"
            for name, v in zip(("px", "py", "vx", "vy"), x, strict=True):
                needles[struct.pack("<d", v)] = f"{where} {name}={v!r} as float64 LE"
                needles[struct.pack(">d", v)] = f"{where} {name}={v!r} as float64 BE"
                texts = {repr(v)}
                if abs(v) >= 0.1:  # at least 4 significant digits
                    texts.add(f"{v:.4f}")
                if abs(v) >= 0.01:
                    texts.add(f"{v:.6f}")  # as trajectories.csv writes it
                for text in texts:
                    needles[text.encode()] = f"{where} {name}={v!r} as text {text!r}"
            # float32 scalars are only 4 bytes (random ciphertext matches by chance), so
            # look for adjacent pairs, as any float32 state array would hold them.
            for k in range(3):
                pair = struct.pack("<2f", x[k], x[k + 1])
                needles[pair] = f"{where} x[{k}:{k + 2}] as float32 LE"
    return needles


def _leaks(needles: dict[bytes, str], samples: list[tuple[str, bytes]]) -> list[str]:
    blob = b"\n".join(payload for _, payload in samples)
    return [what for needle, what in needles.items() if needle in blob]


def test_eavesdropper_sees_no_state(tmp_path: Path) -> None:
    out = tmp_path / "run"
    endpoint = free_endpoint()
    run = launch(out, *SHORT, "--privacy", "state", "--listen", endpoint)
    spy = None
    try:
        wait_until(lambda: run.info, 30, "run.json")
        assert run.endpoint == endpoint
        spy = Eavesdropper(endpoint)
        assert run.wait() == 0, run.stderr_tail()
    finally:
        if spy is not None:
            spy.close()
        run.stop()
    samples = spy.capture.snapshot()
    kinds = Counter(key.split("/")[2] for key, _ in samples)
    # Non-trivial: every agent's input at every step (the first step's may race the spy's
    # subscription on a busy machine: the agents start a second after the servers are
    # ready), the servers' outputs, and the public status from step 0 on (published once
    # step 0 is flown, so the spy was listening during the first step).
    assert kinds["in"] >= (SHORT_STEPS - 1) * AGENTS, kinds
    assert kinds["out"] >= SHORT_STEPS * SERVERS // 2, kinds
    status = [payload for key, payload in samples if "/status/" in key]
    assert sum(b'"step": 0,' in p for p in status) == AGENTS
    assert sum(len(p) for _, p in samples) > 100_000

    steps = agent_steps(out)
    needles = _state_needles(steps)
    assert len(needles) > 10 * SHORT_STEPS * AGENTS
    # The detector finds a state value when it is there...
    planted = next(n for n, what in needles.items() if "float64 LE" in what)
    assert _leaks(needles, [("x", os.urandom(64) + planted + os.urandom(64))])
    # ...and the real capture has none.
    leaks = _leaks(needles, samples)
    assert leaks == [], f"{len(leaks)} state values visible on swarmshare/**, e.g. {leaks[:5]}"
    # The states compared are the ones trajectories.csv reports.
    _, rows = read_trajectories(out)
    assert len(rows) == SHORT_STEPS * AGENTS
    row = next(r for r in rows if r[0] == "1.0000" and r[1] == "0")
    assert [float(v) for v in row[2:6]] == pytest.approx(steps[0][10].x.tolist(), abs=1e-6)


# -- 5: servers crash down to the quorum ------------------------------------------------------


def test_kill_servers_down_to_quorum(tmp_path: Path) -> None:
    """kill -9 four of 13 servers mid-mission (t = 4: t + 1 = 5 suffice in state privacy)."""
    out = tmp_path / "run"
    duration, steps = 8.0, 80
    run = launch(out, "--privacy", "state", "--speed", "1.0", "--duration", str(duration))
    try:
        start = run.wait_for_event("agent-0", "start")
        t0 = float(start["t0"])  # wall clock of step 0
        wait_until(lambda: time.time() > t0 + 1.5, 30, "the mission to be 1.5 s in")
        victims = [node_pid(out, "server", j) for j in range(9, 13)]
        killed_at = time.time()
        for pid in victims:
            os.kill(pid, signal.SIGKILL)
        returncode = run.wait()
        stderr = run.stderr_tail()
    finally:
        run.stop()
    assert returncode == 0, f"killed at t = {killed_at - t0:.1f} s; launcher said:\n{stderr}"
    metrics = read_json(out / "metrics.json")
    assert metrics is not None
    assert metrics["steps"] == steps
    # Real time on a possibly loaded machine: the claim checked is that the mission goes on
    # with correct controls; how many steps the kill costs is measured by `bench faults`.
    assert metrics["secure_steps"] >= 0.5 * steps * AGENTS, metrics["faults"]
    assert metrics["control_nmse"] <= NMSE_TOL


# -- 6: a delayed server ----------------------------------------------------------------------


def test_delayed_server_costs_no_step(tmp_path: Path) -> None:
    """A server whose every answer is up to 0.1 s late (the process is frozen for 100 ms
    out of every 150 ms with SIGSTOP/SIGCONT) does not stop the mission or spoil a control:
    the others answer."""
    out = tmp_path / "run"
    duration, steps = 5.0, 50
    run = launch(out, "--privacy", "state", "--speed", "1.0", "--duration", str(duration))
    try:
        start = run.wait_for_event("agent-0", "start")
        t0 = float(start["t0"])
        wait_until(lambda: time.time() > t0 + 0.5, 30, "the mission to be under way")
        pid = node_pid(out, "server", 3)
        pauses = 0
        while time.time() < t0 + duration - 0.5:
            os.kill(pid, signal.SIGSTOP)
            time.sleep(0.1)
            os.kill(pid, signal.SIGCONT)
            time.sleep(0.05)
            pauses += 1
        returncode = run.wait()
        stderr = run.stderr_tail()
    finally:
        run.stop()
    assert pauses > 10
    assert returncode == 0, stderr
    metrics = read_json(out / "metrics.json")
    assert metrics is not None
    assert metrics["steps"] == steps
    # Real time on a possibly loaded machine: correctness here, the step cost in `bench`.
    assert metrics["secure_steps"] >= 0.5 * steps * AGENTS, metrics["faults"]
    assert metrics["control_nmse"] <= NMSE_TOL


@pytest.mark.parametrize(
    "frozen_s",
    # 8 s: the answers sent while it was frozen are lost in transit, not just late
    [2.0, pytest.param(8.0, marks=pytest.mark.slow)],
)
def test_a_frozen_agent_flies_with_the_team_again_soon_after_it_thaws(
    tmp_path: Path, frozen_s: float
) -> None:
    """agent-2 is frozen (SIGSTOP) for 2 s, 20 steps, well over a plan (or for 8 s): the
    servers answer those steps without it, predicting its state, and once it thaws it must
    catch up with them and fly secure controls again within about 2 s, not wait out each
    step it is behind for answers that will not come and fly its fallback to the end."""
    out = tmp_path / "run"
    duration = frozen_s + 7.0
    run = launch(
        out,
        *("--privacy", "state", "--speed", "1.0", "--duration", str(duration)),
        *("--set", "mission.failure_window_s=[]"),  # no link cut: every step is the test's
    )
    try:
        start = run.wait_for_event("agent-0", "start")
        t0 = float(start["t0"])
        wait_until(lambda: time.time() > t0 + 2.0, 30, "the mission to be 2 s in")
        pid = node_pid(out, "agent", 2)
        os.kill(pid, signal.SIGSTOP)
        time.sleep(frozen_s)
        os.kill(pid, signal.SIGCONT)
        thawed_step = math.ceil((time.time() - t0) / DT_S)
        returncode = run.wait()
        stderr = run.stderr_tail()
    finally:
        run.stop()
    assert returncode == 0, stderr
    steps = agent_steps(out)[2]
    assert len(steps) == round(duration / DT_S)
    # The team's step when it thawed, plus 2 s: from there on it flies with the others.
    after = [r for r in steps if r.step >= thawed_step + round(2.0 / DT_S)]
    secure = sum(r.secure is not None for r in after)
    assert after and secure >= 0.5 * len(after), (thawed_step, secure, len(after))


# -- 6b: messages lost on every key ----------------------------------------------------------


@pytest.mark.slow
def test_loss_on_every_key_including_rounds_is_repaired(tmp_path: Path) -> None:
    """The transport drops 5 % of the samples on every key, the servers' round messages
    included (model privacy: the Riccati recursion and the mask deals are rounds that wait
    for every live server): the rounds ask for what they miss and get it again, so the
    setup completes and the controls are right. Degree reduction (``reshare``) needs half
    the rounds of Beaver and no triples: every lost message still costs a request."""
    run = run_mission(
        tmp_path / "run",
        *SHORT,
        "--privacy",
        "model",
        "--mult",
        "reshare",
        "--set",
        'faults.rules=[{keys = "swarmshare/**", drop = 0.05}]',
    )
    assert run.returncode == 0, run.tail
    m = run.metrics
    faults = m["faults"]
    assert faults["injected_dropped"] > 0, faults
    assert faults["round_requests"] > 0 and faults["round_resent"] > 0, faults
    assert m["steps"] == SHORT_STEPS
    assert m["control_nmse"] <= NMSE_TOL
    assert m["collisions"] == 0
    # A lost input or output costs its step (per-step samples are not asked for again), and
    # a server that misses one agent's input answers on a different basis than the others,
    # so fewer answers agree: about a third of the agent-steps stay secure at 5 % loss.
    assert m["secure_steps"] >= 0.15 * SHORT_STEPS * AGENTS, faults


# -- 6c: every link delayed by about a sampling interval ------------------------------------


def test_delay_on_every_link_is_flown_from_the_late_answers_plans(tmp_path: Path) -> None:
    """100 ms +- 30 ms on every sample: an answer arrives two to four steps after its
    inputs were sent, and the agents fly its plan's input for the step at hand (such a
    delay must not cost a control step). Plans of 6 inputs: on a loaded machine, in the
    full suite, answers come up to a step later than alone. Measured on 2 cores with the
    checked decoding (a control needs t + 2 agreeing answers): 171-271 of 360 agent-steps
    secure with 6 (113-158 with 4 in the suite, down to 55-77 in the suite on a fresh
    clone, 277-289 alone); without plans about none. The floor is what tells the two apart
    on a loaded machine, not a latency target (that is `bench latency`'s)."""
    duration = 6.0
    run = run_mission(
        tmp_path / "run",
        "--privacy",
        "state",
        "--duration",
        str(duration),
        "--set",
        'faults.rules=[{keys = "swarmshare/**", delay_ms = 100, jitter_ms = 30}]',
        "--set",
        "control.plan_steps=6",
    )
    assert run.returncode == 0, run.tail
    m = run.metrics
    assert m["faults"]["injected_delayed"] > 0, m["faults"]
    assert m["steps"] == round(duration / 0.1)
    assert m["control_nmse"] <= NMSE_TOL
    assert m["collisions"] == 0
    # Without the plans every step but the odd fast one flies the fallback (4 of 2100 in
    # the paper mission); the first three steps have no answer yet whatever is done.
    assert m["secure_steps_from_plan"] >= 0.1 * m["steps"] * AGENTS, m["faults"]


# -- 7: bad input is one line and exit code 2 -------------------------------------------------


def _write(path: Path, text: str) -> Path:
    path.write_text(text)
    return path


BAD_RUNS: dict[str, tuple[Any, str]] = {
    "missing-scenario": (lambda d: ["--scenario", "nonexistent.toml"], "nonexistent.toml"),
    "unknown-key": (
        lambda d: ["--scenario", str(_write(d / "s.toml", "[mission]\nbogus = 1\n"))],
        "mission.bogus",
    ),
    "wrong-type": (
        lambda d: ["--scenario", str(_write(d / "s.toml", '[mission]\nagents = "six"\n'))],
        "mission.agents",
    ),
    "bad-privacy": (
        lambda d: ["--scenario", "scenarios/paper.toml", "--privacy", "bogus"],
        "bogus",
    ),
    "negative-speed": (
        lambda d: ["--scenario", "scenarios/paper.toml", "--speed", "-1"],
        "--speed",
    ),
    "bad-override": (
        lambda d: ["--scenario", "scenarios/paper.toml", "--set", "mission.agents=many"],
        "mission.agents",
    ),
    "bad-listen": (
        lambda d: ["--scenario", "scenarios/paper.toml", "--listen", "garbage"],
        "garbage",
    ),
    "no-agents-per-process": (
        lambda d: ["--scenario", "scenarios/paper.toml", "--agents-per-process", "0"],
        "--agents-per-process",
    ),
    "agents-per-process-with-px4": (
        lambda d: [
            "--scenario",
            "scenarios/paper.toml",
            "--vehicle",
            "mavsdk",
            "--agents-per-process",
            "2",
        ],
        "--agents-per-process",
    ),
}


def _assert_usage_error(proc: Any, names: str) -> None:
    assert "Traceback" not in proc.stderr, proc.stderr
    assert proc.returncode == 2, proc.stderr
    lines = proc.stderr.strip().splitlines()
    assert lines, "nothing on stderr"
    assert names in lines[-1]


@pytest.mark.parametrize("case", list(BAD_RUNS))
def test_bad_run_input_exits_2(tmp_path: Path, case: str) -> None:
    make_args, names = BAD_RUNS[case]
    out = tmp_path / "run"
    proc = run_cli("run", *make_args(tmp_path), "--out", str(out), "--duration", "1")
    _assert_usage_error(proc, names)
    assert run_processes(out) == {}


def test_server_without_key_file_exits_2(tmp_path: Path) -> None:
    (tmp_path / "keys").mkdir()
    config = _write(tmp_path / "node.toml", '[files]\nkeys_dir = "keys"\n')
    proc = run_cli("server", "--id", "3", "--config", str(config))
    _assert_usage_error(proc, "server-3")


def test_every_file_a_run_writes_is_private(mission: Finished) -> None:
    """Step logs hold the agents' true trajectories, node files their shares' traces: the
    launcher and every node create files for their user alone (umask 0077). The roster of
    public keys is the one file meant for others (keygen writes it 0644 on purpose)."""
    opened = [
        f"{path.relative_to(mission.out)} {stat.S_IMODE(path.stat().st_mode):04o}"
        for path in sorted(mission.out.rglob("*"))
        if not path.is_symlink() and stat.S_IMODE(path.stat().st_mode) & 0o077
    ]
    assert opened == ["keys/roster.bin 0644"]
