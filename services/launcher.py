"""``swarmshare run``: the whole mission on this machine, one OS process per node.

The launcher writes keys and a resolved config for the run, starts a Zenoh router, n
servers and N agents as child processes, shows progress from the public status topic, and
stops everything on completion, Ctrl-C or SIGTERM. It is not in the data path: it holds no
node key and only starts, watches and stops processes and collects their result files.
"""

from __future__ import annotations

import asyncio
import ctypes
import shutil
import signal
import socket
import subprocess
import sys
import time
from collections import Counter
from dataclasses import replace
from pathlib import Path
from typing import IO, Any

from rich.console import Console
from rich.progress import BarColumn, Progress, TextColumn, TimeElapsedColumn

from swarmshare.protocol.errors import ConfigError, SwarmshareError
from swarmshare.protocol.parties import agent_name, server_name
from swarmshare.services.analysis import metrics, report, view
from swarmshare.services.config import Config, check_endpoint
from swarmshare.services.extras import MissingExtra
from swarmshare.services.mission import check_fits, start_state
from swarmshare.services.network.keys import keygen, provisioned
from swarmshare.services.nodes.node import private_files
from swarmshare.services.nodes.records import OUT_OF_TEAM, STATUSES, StepRecord
from swarmshare.services.signals import raise_terminated

#: How long children get to exit after SIGINT before they are killed.
STOP_GRACE_S = 10.0
_PR_SET_PDEATHSIG = 1


class LaunchError(SwarmshareError):
    """A child process the mission cannot do without failed (exit code 1, not 2)."""


def free_port() -> int:
    """An unused TCP port on loopback."""
    with socket.socket() as sock:
        sock.bind(("127.0.0.1", 0))
        return int(sock.getsockname()[1])


def _die_with_parent() -> None:  # runs in the child between fork and exec
    libc = ctypes.CDLL("libc.so.6", use_errno=True)
    libc.prctl(_PR_SET_PDEATHSIG, signal.SIGKILL)


class Children:
    """The run's child processes, each logging to ``DIR/logs/<name>.log``."""

    def __init__(self, logs: Path) -> None:
        self.logs = logs
        self.procs: dict[str, subprocess.Popen[bytes]] = {}
        self._files: list[IO[bytes]] = []

    def start(self, name: str, args: list[str], *, own_session: bool = False) -> None:
        """Start ``swarmshare <args>`` as child ``name``; with ``own_session`` a terminal's
        Ctrl-C does not reach it (only :meth:`stop` does)."""
        log = open(self.logs / f"{name}.log", "wb")  # noqa: SIM115 - lives as long as the child
        self._files.append(log)
        self.procs[name] = subprocess.Popen(
            [sys.executable, "-m", "swarmshare.services.cli", *args],
            stdout=log,
            stderr=subprocess.STDOUT,
            stdin=subprocess.DEVNULL,
            preexec_fn=_die_with_parent,
            start_new_session=own_session,
        )

    def failed(self) -> dict[str, int]:
        """Children that exited with an error, by name."""
        return {
            n: p.returncode
            for n, p in self.procs.items()
            if p.poll() is not None and p.returncode != 0
        }

    def fatal(self) -> dict[str, int]:
        """Failed children the mission cannot go on without: agents and the router.

        Servers may die: the others carry on while a quorum remains.
        """
        return {n: c for n, c in self.failed().items() if not n.startswith("server-")}

    def stop(self, names: list[str] | None = None) -> None:
        """SIGINT the children, then SIGKILL whoever is still there after the grace time."""
        chosen = [self.procs[n] for n in (names or list(self.procs))]
        for proc in chosen:
            if proc.poll() is None:
                proc.send_signal(signal.SIGINT)
        deadline = time.monotonic() + STOP_GRACE_S
        for proc in chosen:
            try:
                proc.wait(timeout=max(0.1, deadline - time.monotonic()))
            except subprocess.TimeoutExpired:
                proc.kill()
                proc.wait()

    def close(self) -> None:
        """Stop everything and close the log files."""
        self.stop()
        for f in self._files:
            f.close()


def prepare(
    cfg: Config, out: Path, listen: str | None, keys_dir: Path | None = None
) -> tuple[Config, str]:
    """Keys (new ones in ``out/keys``, or those in ``keys_dir``: :func:`check_keys`),
    resolved config and ``run.json`` for a run in ``out``."""
    servers, agents = cfg.protocol.servers, cfg.mission.agents
    for stale in ("nodes", "logs") if keys_dir else ("nodes", "logs", "keys"):
        shutil.rmtree(out / stale, ignore_errors=True)
    (out / "logs").mkdir(parents=True)
    endpoint = listen or f"tcp/127.0.0.1:{free_port()}"
    if keys_dir is None:
        keys_dir = out / "keys"
        keygen(keys_dir, servers=servers, agents=agents)
    run_cfg = replace(
        cfg,
        network=replace(cfg.network, mode="client", connect=(endpoint,), listen=()),
        files=replace(cfg.files, keys_dir=keys_dir.resolve(), out_dir=out.resolve()),
        # Partition windows count from the launch, the same instant for every child.
        faults=replace(cfg.faults, epoch_unix_s=cfg.faults.epoch_unix_s or time.time()),
    )
    metrics.write_run_files(run_cfg, out, endpoint=endpoint, started_unix_s=time.time())
    return run_cfg, endpoint


def check_keys(cfg: Config, keys_dir: Path) -> None:
    """``--keys DIR`` holds every file ``swarmshare keygen`` writes for the mission's nodes.

    Raises
    ------
    ConfigError
        Keyed ``--keys``, if not.
    """
    servers, agents = cfg.protocol.servers, cfg.mission.agents
    if not provisioned(keys_dir, servers=servers, agents=agents):
        raise ConfigError(
            "--keys",
            f"{keys_dir} does not hold the keys of {servers} servers and {agents} agents "
            "(write them with swarmshare keygen)",
        )


def check_vehicles(cfg: Config) -> None:
    """``vehicle.kind = "mavsdk"`` here means emulators on loopback: a ``udpin://`` URL."""
    if cfg.vehicle.kind == "mavsdk" and not cfg.vehicle.connection.startswith("udpin://"):
        raise ConfigError(
            "vehicle.connection",
            "swarmshare run starts emulators that send to 127.0.0.1:{port}, so it needs "
            f"'udpin://0.0.0.0:{{port}}', got {cfg.vehicle.connection!r}",
        )


def agent_groups(cfg: Config, per_process: int) -> dict[str, list[int]]:
    """The agent processes to start, by name, and the agents each runs: one each
    (``agent-3``), or ``per_process`` K in each (``agents-0-3``, ...) to simulate a large team
    on a small machine. Agents sharing a process still have their own keys, Zenoh sessions,
    pilots and vehicles, so what crosses the network is the same.

    Raises
    ------
    ConfigError
        Keyed ``--agents-per-process`` with MAVSDK vehicles (each drone is its own process).
    """
    n = cfg.mission.agents
    if per_process == 1:
        return {agent_name(i): [i] for i in range(n)}
    if cfg.vehicle.kind != "sim":
        raise ConfigError(
            "--agents-per-process",
            f"{per_process} agents per process need the built-in vehicles (vehicle.kind = "
            f"'sim'), not {cfg.vehicle.kind!r}: each drone runs its own agent",
        )
    groups = [list(range(a, min(a + per_process, n))) for a in range(0, n, per_process)]
    return {f"agents-{g[0]}-{g[-1]}": g for g in groups}


def start_vehicles(cfg: Config, children: Children) -> None:
    """One ``vehicle-sim`` per agent at its start slot, with the mission's limits. They get a
    session of their own: on Ctrl-C the agents land them before they are stopped."""
    for i in range(cfg.mission.agents):
        x, y = (repr(float(c)) for c in start_state(cfg, i)[:2])
        args = ["vehicle-sim", "--instance", str(i), "--start", x, y]
        args += ["--base-port", str(cfg.vehicle.base_port)]
        args += ["--accel-limit", repr(cfg.control.accel_limit_m_s2)]
        args += ["--speed-limit", repr(cfg.control.speed_limit_m_s)]
        children.start(f"vehicle-{i}", args, own_session=True)


def _wait_for_port(endpoint: str, timeout_s: float = 20.0) -> None:
    host, _, port = endpoint.split("/", 1)[1].rpartition(":")
    deadline = time.monotonic() + timeout_s
    while time.monotonic() < deadline:
        try:
            with socket.create_connection((host, int(port)), timeout=0.5):
                return
        except OSError:
            time.sleep(0.1)
    raise LaunchError(f"router did not start listening on {endpoint}")


async def _watch(
    cfg: Config,
    out: Path,
    children: Children,
    agents: list[str],
    console: Console,
    live: view.Feed | None,
) -> None:
    """Show progress until every agent process has exited (and feed the live view); raise
    if a child failed. Progress comes from the agents' step logs as they are written."""
    tail = view.StepTail(out, cfg.mission.agents)
    counts: Counter[str] = Counter()
    named: set[int] = set()
    latency: list[float] = []
    with Progress(
        BarColumn(bar_width=16),
        TextColumn("step {task.completed:.0f}/{task.total:.0f}"),
        TextColumn("{task.fields[summary]}"),
        TimeElapsedColumn(),
        console=console,
        transient=False,
    ) as progress:
        task = progress.add_task("flying", total=cfg.mission.steps, summary="starting")
        reported: set[str] = set()

        def show(steps: list[dict[str, StepRecord]]) -> None:
            for step in steps:
                for rec in step.values():
                    counts[rec.status] += 1
                    named.update(rec.wrong)
                    if rec.secure is not None:
                        latency.append(rec.latency_ms)
                if live is not None:
                    live.publish_step(step, time.time_ns())
                progress.update(task, completed=next(iter(step.values())).step + 1)
            progress.update(task, summary=_progress_summary(counts, named, latency[-60:]))

        while any(children.procs[a].poll() is None for a in agents):
            fatal = children.fatal()
            if fatal:
                raise LaunchError(f"child processes failed: {fatal} (see logs/)")
            for name, code in children.failed().items():
                if name not in reported:
                    progress.console.print(f"{name} exited with {code}; carrying on")
                    reported.add(name)
            show(tail.poll(time.monotonic()))
            await asyncio.sleep(0.1)
        show(tail.poll(time.monotonic(), final=True))  # what the agents wrote before exiting
        progress.update(task, completed=cfg.mission.steps)
    fatal = children.fatal()
    if fatal:
        raise LaunchError(f"child processes failed: {fatal} (see logs/)")


def _progress_summary(counts: Counter[str], named: set[int], latency: list[float]) -> str:
    """``secure 512 · plan 40 · fallback 8 · p50 41 ms · named: server 3``."""
    parts = [
        f"{name} {counts[name]}"
        for name in STATUSES
        if counts[name] or name not in ("offline", *OUT_OF_TEAM)
    ]
    if latency:
        parts.append(f"p50 {sorted(latency)[len(latency) // 2]:.0f} ms")
    if named:
        parts.append("named: " + ", ".join(server_name(j) for j in sorted(named)))
    return " · ".join(parts)


def run(
    cfg: Config,
    out: Path,
    *,
    listen: str | None = None,
    keys_dir: Path | None = None,
    console: Console | None = None,
    with_report: bool = True,
    live_port: int | None = None,
    agents_per_process: int = 1,
) -> dict[str, Any]:
    """Fly the mission with real processes, then write metrics, ``run.mcap`` (and the
    report, unless ``with_report`` is false); returns the metrics. With ``live_port``, a
    Foxglove WebSocket server on that port of 127.0.0.1 shows the mission as it flies; with
    ``keys_dir``, the nodes use the keys there rather than new ones; with
    ``agents_per_process`` K > 1, each agent process runs K agents (:func:`agent_groups`)."""
    console = console or Console(stderr=True)
    if listen is not None:
        check_endpoint("--listen", listen)
    check_vehicles(cfg)
    groups = agent_groups(cfg, agents_per_process)
    check_fits(cfg)
    if keys_dir is not None:
        check_keys(cfg, keys_dir)
    private_files()  # the children inherit it
    out.mkdir(parents=True, exist_ok=True)
    run_cfg, endpoint = prepare(cfg, out, listen, keys_dir)
    config_path = str((out / "run.toml").resolve())
    children = Children(out / "logs")
    previous = signal.signal(signal.SIGTERM, raise_terminated)
    # Ctrl-C stops the mission even when this process inherited SIGINT ignored (a script's
    # background job): its nodes always stop on it, so the launcher must stop them all too
    previous_int = signal.signal(signal.SIGINT, signal.default_int_handler)
    server = None
    try:
        live = None
        if live_port is not None:
            server, live = view.serve(run_cfg, live_port, evaluation=True)
            console.print(f"live view: connect Foxglove to ws://127.0.0.1:{server.port}")
        if cfg.vehicle.kind == "mavsdk":
            start_vehicles(cfg, children)
        children.start("router", ["router", "--listen", endpoint])
        _wait_for_port(endpoint)
        for j in range(cfg.protocol.servers):
            children.start(server_name(j), ["server", "--id", str(j), "--config", config_path])
        for name, indices in groups.items():
            ids = [arg for i in indices for arg in ("--id", str(i))]
            children.start(name, ["agent", *ids, "--config", config_path])
        shared = f" in {len(groups)} processes" if agents_per_process > 1 else ""
        console.print(
            f"[bold]swarmshare[/] mission {cfg.mission.name!r}: "
            f"{cfg.protocol.servers} servers, {cfg.mission.agents} agents{shared}, "
            f"router {endpoint}; logs in {out / 'logs'}"
        )
        asyncio.run(_watch(run_cfg, out, children, list(groups), console, live))
        servers = [n for n in children.procs if n.startswith("server-")]
        children.stop(servers)
        children.stop(["router"])
    finally:
        children.stop([n for n in children.procs if n in groups])  # they land first
        children.close()
        signal.signal(signal.SIGTERM, previous)
        signal.signal(signal.SIGINT, previous_int)
        if server is not None:
            server.stop()
    result = metrics.write(run_cfg, out)
    view.record(out)
    if with_report:
        try:
            report.build(out)
        except MissingExtra as error:
            console.print(f"no report: {error}")
    return result
