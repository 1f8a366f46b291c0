"""Launch ``swarmshare run`` as a real process, watch its run folder, find its children.

Everything here reads what a run leaves behind (``run.json``, ``logs/``, ``nodes/``,
``metrics.json``, ``trajectories.csv``) or scans ``/proc``; nothing imports the services.
"""

from __future__ import annotations

import contextlib
import csv
import json
import math
import os
import signal
import socket
import subprocess
import sys
import threading
import time
from collections import Counter
from collections.abc import Callable, Iterator
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any, TypeVar

from swarmshare.services.analysis import metrics
from swarmshare.services.nodes.records import StepRecord

REPO = Path(__file__).resolve().parents[2]
SCENARIO = REPO / "scenarios" / "paper.toml"
#: scenarios/paper.toml: 6 agents, 13 servers, dt 0.1 s.
AGENTS = 6
SERVERS = 13
DT_S = 0.1
TRAJECTORY_HEADER = ["t_s", "agent", "px_m", "py_m", "vx_m_s", "vy_m_s", "ax_m_s2", "ay_m_s2"]
#: Upper bound on one short mission, model privacy setup included, on a loaded 2-core box.
RUN_TIMEOUT_S = 240.0

T = TypeVar("T")


def swarmshare(*args: str) -> list[str]:
    """The command line of ``swarmshare <args>`` with this interpreter."""
    return [sys.executable, "-m", "swarmshare.services.cli", *args]


def run_cli(*args: str, timeout: float = 60.0) -> subprocess.CompletedProcess[str]:
    """Run ``swarmshare <args>`` from the repository root to completion."""
    return subprocess.run(
        swarmshare(*args),
        cwd=REPO,
        capture_output=True,
        text=True,
        timeout=timeout,
        check=False,
    )


def free_port() -> int:
    """An unused TCP port on loopback."""
    with socket.socket() as sock:
        sock.bind(("127.0.0.1", 0))
        return int(sock.getsockname()[1])


def free_endpoint() -> str:
    """A Zenoh endpoint on an unused loopback port: for a router to listen on (``--listen``)
    and a test's own clients (an eavesdropper, an outsider) to join."""
    return f"tcp/127.0.0.1:{free_port()}"


def wait_until(
    condition: Callable[[], T | None], timeout: float, what: str, interval: float = 0.1
) -> T:
    """Poll ``condition`` until it returns something truthy; fail after ``timeout``."""
    deadline = time.monotonic() + timeout
    while True:
        value = condition()
        if value:
            return value
        if time.monotonic() > deadline:
            raise AssertionError(f"timed out after {timeout:.0f} s waiting for {what}")
        time.sleep(interval)


# -- /proc ---------------------------------------------------------------------------------


def cmdline(pid: int) -> list[str] | None:
    """The argv of ``pid``, or None if it is gone (or a zombie with an empty cmdline)."""
    try:
        raw = Path(f"/proc/{pid}/cmdline").read_bytes()
    except OSError:
        return None
    return [a.decode(errors="replace") for a in raw.split(b"\0") if a] or None


def processes() -> Iterator[tuple[int, list[str]]]:
    """Every live process but this one, with its argv."""
    me = os.getpid()
    for entry in Path("/proc").iterdir():
        if not entry.name.isdigit() or int(entry.name) == me:
            continue
        argv = cmdline(int(entry.name))
        if argv is not None:
            yield int(entry.name), argv


def run_processes(out: Path, endpoint: str | None = None) -> dict[int, list[str]]:
    """Processes of the run in ``out``: argv naming the run folder (launcher, servers,
    agents), or a ``router`` listening on the run's ``endpoint`` (its argv names no folder).
    """
    folder = str(out.resolve())
    found = {}
    for pid, argv in processes():
        if any(folder in a for a in argv) or (
            endpoint is not None and "router" in argv and endpoint in argv
        ):
            found[pid] = argv
    return found


def node_pid(out: Path, role: str, index: int) -> int:
    """Pid of ``swarmshare <role> --id <index> --config <out>/run.toml``."""
    config = str((out / "run.toml").resolve())
    for pid, argv in processes():
        text = " ".join(argv)
        if f"{role} --id {index} --config {config}" in text:
            return pid
    raise AssertionError(f"no {role}-{index} process of the run in {out}")


def describe(procs: dict[int, list[str]]) -> str:
    """One line per process, for assertion messages."""
    return "\n".join(f"  {pid}: {' '.join(argv[-6:])}" for pid, argv in sorted(procs.items()))


def kill_leftovers(out: Path, endpoint: str | None) -> None:
    """SIGKILL, by pid, whatever of this run still runs (test teardown only)."""
    for pid in run_processes(out, endpoint):
        with contextlib.suppress(ProcessLookupError):
            os.kill(pid, signal.SIGKILL)


# -- the run folder ------------------------------------------------------------------------


def read_json(path: Path) -> dict[str, Any] | None:
    """A JSON file, or None while it is missing or half written."""
    try:
        data = json.loads(path.read_text())
    except (OSError, ValueError):
        return None
    return data if isinstance(data, dict) else None


def log_events(path: Path) -> list[dict[str, Any]]:
    """The JSON event lines of a node log (tracebacks and other text are skipped)."""
    try:
        lines = path.read_text(errors="replace").splitlines()
    except OSError:
        return []
    events = []
    for line in lines:
        with contextlib.suppress(ValueError):
            record = json.loads(line)
            if isinstance(record, dict):
                events.append(record)
    return events


def event(path: Path, name: str) -> dict[str, Any] | None:
    """The first event called ``name`` in a node log."""
    return next((e for e in log_events(path) if e.get("event") == name), None)


def tracebacks(out: Path) -> list[str]:
    """``<log>: <exception>`` for each node log in ``out/logs`` that holds a Python
    traceback (the first one's exception line). Fails if there are no logs there: a wrong
    folder would find nothing."""
    logs = sorted((out / "logs").glob("*.log"))
    assert logs, f"no node logs in {out / 'logs'}"
    found = []
    for log in logs:
        text = log.read_text()
        if "Traceback" in text:
            lines = text[text.index("Traceback") :].splitlines()[1:]
            raised = next((line for line in lines if line and not line[0].isspace()), "?")
            found.append(f"{log.name}: {raised[:300]}")
    return found


def read_trajectories(out: Path) -> tuple[list[str], list[list[str]]]:
    """Header and rows of ``trajectories.csv``."""
    with open(out / "trajectories.csv", newline="") as f:
        rows = list(csv.reader(f))
    return rows[0], rows[1:]


def recovery_from_trajectories(
    out: Path, window_s: tuple[float, float] | None
) -> tuple[float | None, float | None]:
    """``(recovery_level_m, recovery_time_s)`` recomputed from ``trajectories.csv`` alone.

    The definition of metrics.json, in plain Python: team shape error at a step = RMS over the
    agents of ||(p_i - centroid) - slot_i|| (paper.toml's slots: radius 2 m, theta0 = 0);
    level = its max over the 2 s before the window, at least 1 cm; recovery = time from the
    window's end to the first step from which it stays at or under the level for 0.5 s.
    """
    if window_s is None:
        return None, None
    _, rows = read_trajectories(out)
    by_time: dict[float, dict[int, tuple[float, float]]] = {}
    for r in rows:
        by_time.setdefault(float(r[0]), {})[int(r[1])] = (float(r[2]), float(r[3]))
    slots = [
        (2.0 * math.cos(2 * math.pi * i / AGENTS), 2.0 * math.sin(2 * math.pi * i / AGENTS))
        for i in range(AGENTS)
    ]
    shape = {}
    for t, ps in by_time.items():
        cx = sum(p[0] for p in ps.values()) / AGENTS
        cy = sum(p[1] for p in ps.values()) / AGENTS
        squares = [
            (ps[i][0] - cx - slots[i][0]) ** 2 + (ps[i][1] - cy - slots[i][1]) ** 2
            for i in range(AGENTS)
        ]
        shape[t] = math.sqrt(sum(squares) / AGENTS)
    start, end = window_s
    before = [e for t, e in shape.items() if start - 2.0 <= t < start]
    level = max([*before, 0.01])
    times = sorted(shape)
    for t in (t for t in times if t >= end):
        if all(shape[u] <= level for u in times if t <= u < t + 0.5 - 1e-9):
            return level, t - end
    return level, None


def agent_steps(out: Path, agents: int = AGENTS) -> list[list[StepRecord]]:
    """Each agent's step records (exact float64 states, for evaluation only)."""
    return metrics.load_steps(out, agents)


# -- a launched run ------------------------------------------------------------------------


@dataclass
class Launch:
    """``swarmshare run`` running as a child of the test."""

    out: Path
    proc: subprocess.Popen[bytes]
    stdout_path: Path
    stderr_path: Path

    @property
    def info(self) -> dict[str, Any] | None:
        """``run.json`` once the launcher wrote it."""
        return read_json(self.out / "run.json")

    @property
    def endpoint(self) -> str | None:
        info = self.info
        return None if info is None else str(info["endpoint"])

    def wait(self, timeout: float = RUN_TIMEOUT_S) -> int:
        return self.proc.wait(timeout=timeout)

    def stdout(self) -> str:
        return self.stdout_path.read_text(errors="replace")

    def stderr(self) -> str:
        return self.stderr_path.read_text(errors="replace")

    def stderr_tail(self, lines: int = 15) -> str:
        return "\n".join(self.stderr().splitlines()[-lines:])

    def wait_for_event(self, node: str, name: str, timeout: float = 120.0) -> dict[str, Any]:
        """Wait for ``name`` in ``logs/<node>.log``; fail early if the launcher exits."""
        path = self.out / "logs" / f"{node}.log"

        def seen() -> dict[str, Any] | None:
            found = event(path, name)
            if found is None and self.proc.poll() is not None:
                raise AssertionError(
                    f"launcher exited ({self.proc.returncode}) before {node} logged {name!r}:\n"
                    + self.stderr_tail()
                )
            return found

        return wait_until(seen, timeout, f"{node} to log {name!r}")

    def stop(self) -> None:
        """Teardown: SIGINT the launcher if it still runs, then kill any leftover by pid."""
        endpoint = self.endpoint
        if self.proc.poll() is None:
            self.proc.send_signal(signal.SIGINT)
            try:
                self.proc.wait(timeout=30)
            except subprocess.TimeoutExpired:
                self.proc.kill()
                self.proc.wait()
        kill_leftovers(self.out, endpoint)


def launch(
    out: Path,
    *flags: str,
    new_session: bool = False,
    report: bool = False,
    ignoring_sigint: bool = False,
) -> Launch:
    """Start ``swarmshare run --scenario paper.toml --out <out> <flags>`` in the background.

    The launcher's own stdout and stderr go to files next to the run folder. With
    ``new_session`` it leads its own process group (as a shell job would), so a test can
    signal the whole group like a terminal's Ctrl-C does; with ``ignoring_sigint`` it
    starts with SIGINT ignored, as a non-interactive shell starts a background job. Without
    ``report`` the run skips the plots and report.html (``--no-report``: 4 s of matplotlib a
    mission).
    """
    if not report:
        flags = (*flags, "--no-report")
    out.parent.mkdir(parents=True, exist_ok=True)
    stdout_path = out.parent / f"{out.name}.launcher.stdout"
    stderr_path = out.parent / f"{out.name}.launcher.stderr"
    with open(stdout_path, "wb") as stdout, open(stderr_path, "wb") as stderr:
        proc = subprocess.Popen(
            swarmshare("run", "--scenario", str(SCENARIO), "--out", str(out), *flags),
            cwd=REPO,
            stdout=stdout,
            stderr=stderr,
            stdin=subprocess.DEVNULL,
            start_new_session=new_session,
            preexec_fn=_ignore_sigint if ignoring_sigint else None,
        )
    return Launch(out, proc, stdout_path, stderr_path)


def _ignore_sigint() -> None:
    signal.signal(signal.SIGINT, signal.SIG_IGN)


@dataclass
class Finished:
    """A completed ``swarmshare run``: exit code, output and what it left behind."""

    out: Path
    returncode: int
    stdout: str
    stderr: str
    endpoint: str | None
    #: Processes of the run still alive right after the launcher exited.
    leftovers: dict[int, list[str]]
    seconds: float

    @property
    def metrics(self) -> dict[str, Any]:
        data = read_json(self.out / "metrics.json")
        assert data is not None, f"no metrics.json in {self.out}; launcher said:\n{self.tail}"
        return data

    @property
    def tail(self) -> str:
        return "\n".join(self.stderr.splitlines()[-15:])


def run_mission(
    out: Path, *flags: str, timeout: float = RUN_TIMEOUT_S, report: bool = False
) -> Finished:
    """Fly a mission to completion and scan for processes it left behind."""
    started = time.monotonic()
    run = launch(out, *flags, report=report)
    try:
        returncode = run.wait(timeout)
        endpoint = run.endpoint
        leftovers = run_processes(out, endpoint)
        return Finished(
            out,
            returncode,
            run.stdout(),
            run.stderr(),
            endpoint,
            leftovers,
            time.monotonic() - started,
        )
    finally:
        run.stop()


# -- an eavesdropper -----------------------------------------------------------------------


@dataclass
class Capture:
    """Every sample a Zenoh client subscribed to ``swarmshare/**`` received."""

    samples: list[tuple[str, bytes]] = field(default_factory=list)
    lock: threading.Lock = field(default_factory=threading.Lock)

    def add(self, key: str, payload: bytes) -> None:
        with self.lock:
            self.samples.append((key, payload))

    def snapshot(self) -> list[tuple[str, bytes]]:
        with self.lock:
            return list(self.samples)


class Eavesdropper:
    """A plain Zenoh client (no keys) on a router endpoint, recording ``swarmshare/**``."""

    def __init__(self, endpoint: str, timeout: float = 30.0) -> None:
        import zenoh  # tests may talk Zenoh directly; the services go through transport.py

        self.capture = Capture()
        config = zenoh.Config()
        config.insert_json5("mode", json.dumps("client"))
        config.insert_json5("connect/endpoints", json.dumps([endpoint]))
        config.insert_json5("scouting/multicast/enabled", "false")

        def try_open() -> Any:
            try:
                return zenoh.open(config)
            except Exception:  # the router is not listening yet
                return None

        self.session = wait_until(try_open, timeout, f"a Zenoh session to {endpoint}", 0.05)

        def on_sample(sample: Any) -> None:
            self.capture.add(str(sample.key_expr), sample.payload.to_bytes())

        self.subscriber = self.session.declare_subscriber("swarmshare/**", on_sample)

    def close(self) -> None:
        with contextlib.suppress(Exception):
            self.subscriber.undeclare()
        self.session.close()


def undecodable(out: Path, agents: int = AGENTS) -> dict[str, int]:
    """Why agents could not reconstruct a control: error text -> (agent, step) count."""
    reasons: Counter[str] = Counter()
    for i in range(agents):
        for e in log_events(out / "logs" / f"agent-{i}.log"):
            if e.get("event") == "undecodable":
                reasons[str(e.get("error"))] += 1
    return dict(reasons)


def start_node(argv: list[str], log: Path) -> subprocess.Popen[bytes]:
    """Start a node's command line (a killed node's own, to restart it) from the repository."""
    with open(log, "wb") as f:
        return subprocess.Popen(
            argv, cwd=REPO, stdout=f, stderr=subprocess.STDOUT, stdin=subprocess.DEVNULL
        )


def stop_node(proc: subprocess.Popen[bytes] | None) -> int | None:
    """SIGINT a node we started, as the launcher does; its exit code."""
    if proc is None:
        return None
    if proc.poll() is None:
        proc.send_signal(signal.SIGINT)
        try:
            proc.wait(timeout=20)
        except subprocess.TimeoutExpired:
            proc.kill()
            proc.wait()
    return proc.returncode


def kill_node(pid: int) -> list[str]:
    """SIGKILL ``pid`` after reading its command line; wait until it is gone."""
    argv = cmdline(pid)
    assert argv is not None, f"process {pid} is gone already"
    os.kill(pid, signal.SIGKILL)
    wait_until(lambda: cmdline(pid) != argv, 10, f"process {pid} to die")
    return argv
