"""``swarmshare bench mpyc``: the same encrypted finite-horizon LQR in MPyC and in swarmshare.

The problem (:func:`problem`): by default one agent's 2-D double integrator (4 states,
2 inputs, Ts = 0.1 s), horizon 10, secret A, B, Q, R, P_f = Q and x, output u_0 = -K_0 x,
with :func:`~protocol.control.formation_model`'s weights for ``Formation(agents=1,
shape_weight=0)`` (Q = diag(10, 10, 0, 0), R = 0.1 I); with ``agents`` > 1 the joint
problem of that many agents in a ring with the paper's shape term (6 agents: 24 states,
12 inputs, Q dense over neighbours), what the servers solve for the paper mission. The
oracle is :func:`~protocol.control.lqr_control` with zero references.

- MPyC (:mod:`services.bench.mpyc_lqr`): one OS process per party, TCP on 127.0.0.1, secure
  fixed-point arrays (``SecFxp``, l bits with l/2 fractional, MPyC's default l = 32), random
  sharings by communication (``--no-prss``, see :func:`mpyc_side`), the Riccati recursion
  with each M_k^{-1} by a cold-start Newton iteration (:func:`newton_schedule`). Party 0
  inputs the data and receives u_0.
- swarmshare, twice: as real processes over Zenoh (:func:`zenoh_side`: the runtime's
  servers, an agent and a router, one per-step mission step), the like-for-like side; and
  :class:`~protocol.simulation.EncryptedLQR` with ``privacy="model"``,
  ``riccati="per-step"`` on the in-memory bus of one process (no network, no encryption,
  no serialisation), which shows what the transport costs. Both run
  :func:`~protocol.control.secure_gains` (the condensed problem and one masked solve; it
  also computes the reference feed-forward blocks of G) and the output.

Both sides use the same number of parties and the same threshold t (at most 4, the paper's).
Times are wall clock on a shared machine, so the CPU seconds (summed over all parties) are
reported beside them, with the load average.
"""

from __future__ import annotations

import importlib.metadata
import importlib.util
import json
import os
import resource
import subprocess
import sys
import tempfile
import time
from collections.abc import Callable
from pathlib import Path
from typing import Any

import numpy as np
from rich.console import Console

from swarmshare.protocol.arithmetic import Context, Noise
from swarmshare.protocol.control import (
    FloatArray,
    Formation,
    Model,
    Scales,
    SharedModel,
    formation_model,
    lqr_control,
    secure_gains,
)
from swarmshare.protocol.errors import ConfigError, LocalError
from swarmshare.protocol.rng import SeededGaussian
from swarmshare.protocol.rounds import Machine
from swarmshare.protocol.settings import Mult, Settings
from swarmshare.protocol.sharing import Scheme
from swarmshare.protocol.simulation import Bus, EncryptedLQR
from swarmshare.services.bench.measure import PAPER, nmse
from swarmshare.services.config import load_config
from swarmshare.services.launcher import LaunchError, free_port

#: The state the agent shares: 1 m east, 0.5 m south of its reference, slowly drifting.
X0 = (1.0, -0.5, 0.2, 0.1)
#: MPyC's default SecFxp bit length; the issue's NMSE ~1e-8 is what it gives.
MPYC_BITS = 32
INSTALL_HINT = "MPyC is not installed: pip install 'swarmshare[mpyc]'"

Progress = Callable[[str], None]


def available() -> bool:
    """Whether MPyC can be imported here."""
    return importlib.util.find_spec("mpyc") is not None


def default_threshold(parties: int) -> int:
    """The paper's t = 4, or the largest t with 2t + 2 <= parties if that is smaller (our
    agents decode degree-2t outputs with a share to spare)."""
    return min(4, (parties - 2) // 2)


def problem(horizon: int, agents: int = 1) -> tuple[Formation, Model, FloatArray]:
    """The compared problem: formation, model and state x_0 (4 per agent: agent i is
    :data:`X0` turned by i sixths of a turn, so that no two agents' errors are alike)."""
    shape = 0.0 if agents == 1 else Formation(agents=agents).shape_weight
    formation = Formation(agents=agents, horizon=horizon, shape_weight=shape)
    turns = [np.exp(1j * np.pi * i / 3) for i in range(agents)]
    x0 = [
        part
        for turn in turns
        for z in (complex(*X0[:2]) * turn, complex(*X0[2:]) * turn)
        for part in (z.real, z.imag)
    ]
    return formation, formation_model(formation), np.array(x0)


def run(
    *,
    parties: int = 13,
    agents: int = 1,
    horizon: int = 10,
    threshold: int | None = None,
    bits: int = MPYC_BITS,
    prss: bool = False,
    timeout_s: float = 1800.0,
    progress: Progress | None = None,
) -> dict[str, Any]:
    """Run both sides once; returns the JSON-ready result with times, NMSE and ratios.

    ``bits`` is MPyC's SecFxp bit length; ``prss`` turns MPyC's pseudorandom secret
    sharing back on (off by default: see :func:`mpyc_side`).

    Raises
    ------
    ConfigError
        ``parties`` < 4, ``agents`` or ``horizon`` < 1, or ``threshold`` out of range.
    LocalError
        MPyC is not installed.
    LaunchError
        An MPyC party failed or the run exceeded ``timeout_s``.
    """
    if parties < 4:
        raise ConfigError("--parties", f"needs at least 4 parties (t >= 1), got {parties}")
    if horizon < 1:
        raise ConfigError("horizon", f"must be at least 1, got {horizon}")
    if agents < 1:
        raise ConfigError("--agents", f"must be at least 1, got {agents}")
    t = default_threshold(parties) if threshold is None else threshold
    if not 1 <= t <= (parties - 2) // 2:
        raise ConfigError("threshold", f"needs 1 <= t <= (parties - 2) / 2, got {t}")
    if not available():
        raise LocalError(INSTALL_HINT)
    say = progress or (lambda _line: None)
    formation, model, x0 = problem(horizon, agents)
    want = lqr_control(model, x0, np.zeros((horizon + 1, x0.size)))
    load_before = os.getloadavg()[0]
    say(f"MPyC {importlib.metadata.version('mpyc')}: {parties} local parties, t = {t} ...")
    theirs = mpyc_side(
        formation,
        model,
        x0,
        parties=parties,
        threshold=t,
        bits=bits,
        prss=prss,
        timeout_s=timeout_s,
    )
    theirs["nmse"] = nmse(np.array(theirs["u0"]), want)
    ours: dict[str, Any] = {}
    zenoh: dict[str, Any] = {}
    for mult in ("beaver", "reshare"):
        say(f"swarmshare {mult}: {parties} in-memory servers, t = {t} ...")
        ours[mult] = our_side(formation, x0, parties=parties, threshold=t, mult=mult)
        ours[mult]["nmse"] = nmse(np.array(ours[mult]["u0"]), want)
        say(f"swarmshare {mult}: {parties} server processes over Zenoh, t = {t} ...")
        zenoh[mult] = zenoh_side(horizon, agents=agents, parties=parties, threshold=t, mult=mult)
    return {
        "problem": {
            "agents": agents,
            "shape_weight": formation.shape_weight,
            "states": x0.size,
            "inputs": want.size,
            "horizon": horizon,
            "dt_s": formation.dt_s,
            "x0": x0.tolist(),
            "q_diag": np.diag(model.q).tolist(),
            "r_diag": np.diag(model.r).tolist(),
            "u0_plain": want.tolist(),
        },
        "parties": parties,
        "threshold": t,
        "machine": {
            "cpus": os.cpu_count(),
            "python": sys.version.split()[0],
            "load_avg_1m_before": load_before,
            "load_avg_1m_after": os.getloadavg()[0],
        },
        "mpyc": theirs,
        "ours": ours,
        "ours_zenoh": zenoh,
        # like with like only: both sides as one process per party over sockets
        "ratio_mpyc_over_ours_zenoh": {
            mult: {"time": theirs["compute_s"] / r["total_s"], "cpu": theirs["cpu_s"] / r["cpu_s"]}
            for mult, r in zenoh.items()
        },
    }


def mpyc_side(
    formation: Formation,
    model: Model,
    x0: FloatArray,
    *,
    parties: int,
    threshold: int,
    bits: int,
    prss: bool,
    timeout_s: float,
) -> dict[str, Any]:
    """Run :mod:`services.bench.mpyc_lqr` as ``parties`` processes on loopback; their reports.

    Without ``prss`` MPyC makes its random sharings by communication (``--no-prss``) instead
    of pseudorandom secret sharing, whose cost per random grows as C(m - 1, t): with 13
    parties and t = 4, one Riccati stage took 145 s with PRSS and 6 s without (this machine).
    """
    bound, iterations = newton_schedule(formation)
    ports: set[int] = set()
    while len(ports) < parties:
        ports.add(free_port())
    flags = [arg for port in sorted(ports) for arg in ("-P", f"127.0.0.1:{port}")]
    flags += ["-T", str(threshold), "--no-log", *([] if prss else ["--no-prss"])]
    flags += ["--states", str(x0.size), "--inputs", str(model.r.shape[0])]
    flags += ["--horizon", str(formation.horizon), "--bound", repr(bound)]
    flags += ["--iterations", str(iterations), "--bits", str(bits)]
    with tempfile.TemporaryDirectory(prefix="swarmshare-mpyc-") as tmp:
        secrets = Path(tmp) / "secrets.json"
        secrets.write_text(
            json.dumps(
                {
                    "a": model.a.tolist(),
                    "b": model.b.tolist(),
                    "q": model.q.tolist(),
                    "r": model.r.tolist(),
                    "pf": model.pf.tolist(),
                    "x": x0.tolist(),
                }
            )
        )
        reports, wall_s, cpu_s = _run_parties(parties, flags, secrets, timeout_s)
    owner = reports[0]
    return {
        "version": importlib.metadata.version("mpyc"),
        "transport": "TCP on 127.0.0.1, one OS process per party",
        "bits": bits,
        "fraction_bits": bits // 2,
        "prss": prss,
        "newton_iterations": iterations,
        "newton_bound": bound,
        "compute_s": owner["compute_s"],
        "cpu_s": sum(r["cpu_s"] for r in reports),
        "wall_s": wall_s,
        "process_cpu_s": cpu_s,
        "messages": sum(r["messages"] for r in reports),
        "messages_per_party_per_peer": sum(r["messages"] for r in reports[1:])
        / ((parties - 1) ** 2),
        "bytes": sum(r["bytes"] for r in reports),
        "u0": owner["u0"],
    }


def _run_parties(
    parties: int, flags: list[str], secrets: Path, timeout_s: float
) -> tuple[list[dict[str, Any]], float, float]:
    """Start every party, wait for all; their JSON reports, wall and CPU seconds."""
    command = [sys.executable, "-m", "swarmshare.services.bench.mpyc_lqr", *flags]
    cpu_before = _children_cpu_s()
    start = time.perf_counter()
    procs: list[subprocess.Popen[str]] = []
    try:
        for i in range(parties):
            extra = ["-I", str(i)] + (["--secrets", str(secrets)] if i == 0 else [])
            procs.append(
                subprocess.Popen(
                    command + extra, stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True
                )
            )
        deadline = start + timeout_s
        outputs = []
        for i, proc in enumerate(procs):
            try:
                out, err = proc.communicate(timeout=max(deadline - time.perf_counter(), 0.1))
            except subprocess.TimeoutExpired:
                raise LaunchError(f"MPyC party {i} did not finish within {timeout_s:g} s") from None
            if proc.returncode != 0:
                tail = err.strip().splitlines()[-1:] or ["(no output)"]
                raise LaunchError(f"MPyC party {i} exited with {proc.returncode}: {tail[0]}")
            outputs.append(out)
    finally:
        for proc in procs:
            if proc.poll() is None:
                proc.kill()
                proc.wait()
    wall_s = time.perf_counter() - start
    reports = [json.loads(out.strip().splitlines()[-1]) for out in outputs]
    return reports, wall_s, _children_cpu_s() - cpu_before


def _children_cpu_s() -> float:
    usage = resource.getrusage(resource.RUSAGE_CHILDREN)
    return usage.ru_utime + usage.ru_stime


def our_side(
    formation: Formation, x0: FloatArray, *, parties: int, threshold: int, mult: Mult
) -> dict[str, Any]:
    """One per-step gain computation and output on ``parties`` in-memory servers."""
    settings = Settings(
        privacy="model", riccati="per-step", mult=mult, servers=parties, threshold=threshold
    )
    start, cpu = time.perf_counter(), time.process_time()
    lqr = EncryptedLQR(formation, settings, seed=1)
    setup_s, setup_cpu_s = time.perf_counter() - start, time.process_time() - cpu
    start, cpu = time.perf_counter(), time.process_time()
    triples = lqr.pregenerate_triples()
    triples_s, triples_cpu_s = time.perf_counter() - start, time.process_time() - cpu
    triple_messages = lqr.bus.stats.messages
    start, cpu = time.perf_counter(), time.process_time()
    u0 = lqr.step(x0, np.zeros((formation.horizon + 1, x0.size)))
    online_s, online_cpu_s = time.perf_counter() - start, time.process_time() - cpu
    online_messages = lqr.bus.stats.messages - triple_messages
    return {
        "transport": "in-memory bus, one process, no network",
        "setup_s": setup_s,
        "triples": triples,
        "triples_s": triples_s,
        "triples_cpu_s": triples_cpu_s,
        "online_s": online_s,
        "total_s": triples_s + online_s,
        "cpu_s": setup_cpu_s + triples_cpu_s + online_cpu_s,
        "triple_messages": triple_messages,
        "online_messages": online_messages,
        "online_rounds": online_rounds(formation),
        "bytes": lqr.bus.stats.bytes,
        "u0": u0.tolist(),
    }


def zenoh_side(
    horizon: int, *, agents: int, parties: int, threshold: int, mult: Mult
) -> dict[str, Any]:
    """The same gain computation and output through the real runtime: ``parties`` server
    processes, ``agents`` agents and a router over Zenoh, sealed messages, one per-step
    mission step at speed "max" (the agents' states are their own, so NMSE is against the
    plaintext control of those states). The time is the servers', from their logs: the
    triples the computation takes (``beaver``: made before it, where MPyC makes its
    randomness online) and the gain computation; CPU is the servers' whole processes,
    start-up included."""
    from swarmshare.services import launcher  # real processes: imported only when asked for

    overrides: dict[str, object] = {
        "mission.agents": agents,
        "mission.horizon": horizon,
        "mission.duration_s": 0.1,
        "mission.failure_window_s": [],
        "mission.obstacles": [],
        "control.separation": False,
        "control.plan_steps": 1,
        "protocol.servers": parties,
        "protocol.threshold": threshold,
        "protocol.privacy": "model",
        "protocol.riccati": "per-step",
        "protocol.mult": mult,
        "timing.speed": "max",
        "timing.max_wait_s": 600.0,
    }
    cfg = load_config(PAPER, overrides)
    with tempfile.TemporaryDirectory(prefix="swarmshare-mpyc-ours-") as tmp:
        out = Path(tmp) / "run"
        metrics = launcher.run(
            cfg, out, console=Console(stderr=True, quiet=True), with_report=False
        )
        events = [
            event for path in sorted((out / "logs").glob("server-*.log")) for event in _events(path)
        ]
    gains_s = float(np.median([e["seconds"] for e in events if e.get("event") == "gains"]))
    first = [e["seconds"] for e in events if e.get("event") == "triples" and e["batch"] == 0]
    triples_s = float(np.median(first)) if first else 0.0
    servers = metrics["processes"]["server"]
    return {
        "transport": (
            f"Zenoh through a router, {parties} server processes and {agents} agent "
            f"process{'es' if agents > 1 else ''}, sealed"
        ),
        "gains_s": gains_s,
        "triples_s": triples_s,
        "total_s": triples_s + gains_s,
        "cpu_s": servers["cpu_s_mean"] * servers["count"],
        "bytes": metrics["bytes_per_step"],
        "rounds": metrics["rounds_per_step"],
        "nmse": metrics["control_nmse"],
    }


def _events(path: Path) -> list[dict[str, Any]]:
    events = []
    for line in path.read_text(errors="replace").splitlines():
        if line.startswith("{"):
            try:
                events.append(json.loads(line))
            except json.JSONDecodeError:
                continue
    return events


def newton_schedule(formation: Formation, *, margin: float = 1.5) -> tuple[float, int]:
    """The public bound on every Riccati stage's ``M_k = R + B' P B`` (its largest eigenvalue
    on the nominal model, times ``margin``) and the cold-start Newton iterations that reach
    ``||I - M X|| <= 1e-15`` from ``X0 = I / bound``: what the MPyC side's recursion needs."""
    model = formation_model(formation)
    p, largest = model.pf, 0.0
    for _ in range(formation.horizon):
        m = model.r + model.b.T @ p @ model.b
        largest = max(largest, float(np.linalg.eigvalsh(m).max()))
        gain = np.linalg.solve(m, model.b.T @ p @ model.a)
        p = model.q + model.a.T @ p @ model.a - model.a.T @ p @ model.b @ gain
    bound = margin * largest
    contraction = 1.0 - formation.effort_weight / bound
    return bound, int(np.ceil(np.log2(np.log(1e-15) / np.log(contraction)))) + 1


def online_rounds(formation: Formation) -> int:
    """Sequential rounds of one gain computation and output: the rounds of
    :func:`~protocol.control.secure_gains` with ``reshare`` (``beaver``'s are two more once
    its triples exist: its first opening after the masked solve waits for the solve's
    checks), counted on a single plaintext server, plus the output's zero-mask round."""
    solo = Context(0, Scheme((1.0,), 0), SeededGaussian(0), Noise())
    model = SharedModel.public(formation_model(formation))
    bus = Bus([Machine(0, 1)])
    scales = Scales.nominal(formation)
    bus.run("dry", 0, lambda _: secure_gains(solo, "reshare", model, formation.horizon, scales))
    return bus.stats.rounds[0] + 1


def render(result: dict[str, Any]) -> str:
    """The side-by-side table of :func:`run`'s result; ratios only between like and like
    (one process per party over sockets on both sides)."""
    m, ours, zenoh = result["mpyc"], result["ours"], result["ours_zenoh"]
    ratio = result["ratio_mpyc_over_ours_zenoh"]
    load = result["machine"]
    mpyc_label = f"MPyC {m['version']} SecFxp{m['bits']}, TCP" + ("" if m["prss"] else ", no PRSS")
    head = ("time s", "CPU s", "MB", "NMSE", "rounds", "MPyC/ours time", "CPU")
    lines = [
        f"encrypted finite-horizon LQR, {result['problem']['states']} states, "
        f"horizon {result['problem']['horizon']}, "
        f"{result['parties']} parties, t = {result['threshold']} "
        f"(load {load['load_avg_1m_before']:.1f} -> {load['load_avg_1m_after']:.1f} "
        f"on {load['cpus']} CPUs)",
        f"{'':38s}{head[0]:>9s}{head[1]:>9s}{head[2]:>9s}{head[3]:>10s}{head[4]:>8s}"
        f"{head[5]:>16s}{head[6]:>7s}",
        f"{mpyc_label:38s}{m['compute_s']:9.2f}{m['cpu_s']:9.2f}{m['bytes'] / 1e6:9.1f}"
        f"{m['nmse']:10.1e}{m['messages_per_party_per_peer']:8.0f}",
    ]
    for mult, r in zenoh.items():
        label = f"swarmshare {mult}, Zenoh processes"
        lines.append(
            f"{label:38s}{r['total_s']:9.2f}{r['cpu_s']:9.2f}{r['bytes'] / 1e6:9.1f}"
            f"{r['nmse']:10.1e}{r['rounds']:8.0f}"
            f"{ratio[mult]['time']:15.1f}x{ratio[mult]['cpu']:6.1f}x"
        )
    for mult, r in ours.items():
        label = f"swarmshare {mult}, in memory"
        lines.append(
            f"{label:38s}{r['total_s']:9.2f}{r['cpu_s']:9.2f}{r['bytes'] / 1e6:9.1f}"
            f"{r['nmse']:10.1e}"
        )
    lines.append(
        f"MPyC wall incl. process start {m['wall_s']:.1f} s (CPU of ours over Zenoh includes "
        f"process start-up); time of ours over Zenoh: triples and gains; rounds: ours as "
        f"each server ran them (its triples' included), MPyC's messages per party per peer"
    )
    return "\n".join(lines)
