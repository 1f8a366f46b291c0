"""``swarmshare bench``: measured costs, as JSON.

``core`` times the protocol core on 13 in-memory servers (no network): sharing, plain and
robust reconstruction, one multiplication of each protocol at the sizes the controller uses,
the masked solve at the gain computation's size, and a whole encrypted LQR step in every mode,
each next to its error against plaintext; and what one step of the paper mission costs each
process, phase by phase, messages sealed and opened as on the wire
(:mod:`services.bench.step_cost`).
"""

from __future__ import annotations

import json
import math
import os
import platform
import statistics
import subprocess
import sys
import tempfile
import time
from collections.abc import Callable, Generator, Mapping
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import numpy as np
from rich.console import Console

from swarmshare.protocol.arithmetic import Context, Noise
from swarmshare.protocol.control import Formation, lqr_control
from swarmshare.protocol.decoding import ROUNDED, decode
from swarmshare.protocol.errors import SwarmshareError
from swarmshare.protocol.exact import DoubleDouble, reconstruct_dd, share_dd
from swarmshare.protocol.multiplication import generate_triples, masked_solve, multiply
from swarmshare.protocol.rng import ChaChaGaussian, SeededGaussian
from swarmshare.protocol.rounds import Exchange, Machine, Received
from swarmshare.protocol.settings import Settings
from swarmshare.protocol.sharing import Scheme, default_points, reconstruct, share
from swarmshare.protocol.simulation import Bus, EncryptedLQR
from swarmshare.services.bench import SCENARIOS, step_cost
from swarmshare.services.config import NetworkConfig, load_config
from swarmshare.services.extras import needed
from swarmshare.services.network.transport import sample_cost

N, T = 13, 4


def _timed(fn: Callable[[], Any], *, repeat: int) -> dict[str, float]:
    """Median and min wall time of ``fn`` in milliseconds."""
    samples = []
    for _ in range(repeat):
        start = time.perf_counter()
        fn()
        samples.append((time.perf_counter() - start) * 1e3)
    return {"median_ms": statistics.median(samples), "min_ms": min(samples), "runs": repeat}


def nmse(got: np.ndarray, want: np.ndarray) -> float:
    """Normalised mean squared error of ``got`` against ``want``."""
    return float(np.mean((got - want) ** 2) / np.mean(want**2))


def _sharing(scheme: Scheme) -> dict[str, Any]:
    secret = np.random.default_rng(0).normal(0.0, 10.0, 24)
    rng = ChaChaGaussian(bytes(32))
    shares = share(secret, scheme, rng, sigma=1000.0)
    parties = tuple(range(N))
    wrong = shares.copy()
    wrong[[1, 4, 7, 10]] += 5.0
    return {
        "share_24_chacha": _timed(lambda: share(secret, scheme, rng, sigma=1000.0), repeat=200),
        "reconstruct_24": _timed(lambda: reconstruct(shares, scheme, parties), repeat=200),
        "decode_24_clean": _timed(
            lambda: decode(shares, None, scheme, parties, degree=T, bound=ROUNDED), repeat=200
        ),
        "decode_24_4_wrong": _timed(
            lambda: decode(wrong, None, scheme, parties, degree=T, bound=ROUNDED), repeat=3
        ),
    }


def _in_memory(
    scheme: Scheme, program: Callable[[Context], Generator[Exchange, Received, Any]]
) -> tuple[dict[int, Any], Bus]:
    contexts = [Context(j, scheme, SeededGaussian(j), Noise()) for j in range(N)]
    bus = Bus([Machine(j, N) for j in range(N)])
    return bus.run("bench", 0, lambda j: program(contexts[j])), bus


def _multiplication(
    scheme: Scheme, protocol: str, sa: tuple[int, int], sb: tuple[int, int]
) -> dict[str, Any]:
    """Online cost of one product (Beaver's triples are made beforehand, untimed)."""
    gen = np.random.default_rng(1)
    x, y = gen.normal(0, 1, sa), gen.normal(0, 1, sb)
    xs = share_dd(x, scheme, SeededGaussian(2), sigma=10.0)
    ys = share_dd(y, scheme, SeededGaussian(3), sigma=10.0)
    contexts = [Context(j, scheme, SeededGaussian(j), Noise()) for j in range(N)]
    bus = Bus([Machine(j, N) for j in range(N)])
    runs = 20
    if protocol == "beaver":
        made = bus.run("triples", 0, lambda j: generate_triples(contexts[j], [(sa, sb)] * runs))
        for j, triples in made.items():
            contexts[j].triples.extend(triples)
    messages_before = bus.stats.messages
    online = []
    results: dict[int, Any] = {}
    for step in range(runs):
        start = time.perf_counter()
        results = bus.run(
            "mul",
            step,
            lambda j: _mul(contexts[j], protocol, (xs[0][j], xs[1][j]), (ys[0][j], ys[1][j])),
        )
        online.append((time.perf_counter() - start) * 1e3)
    z = _reconstruct(results, scheme)
    return {
        "online_median_ms": statistics.median(online),
        "messages_per_product": (bus.stats.messages - messages_before) / runs,
        "nmse": nmse(z, x @ y),
    }


def _mul(
    ctx: Context, protocol: str, x: DoubleDouble, y: DoubleDouble
) -> Generator[Exchange, Received, DoubleDouble]:
    out = yield from multiply(ctx, protocol, {"z": (x, y)}, {"z": (1.0, 1.0)})
    return out["z"]


def _reconstruct(shares: Mapping[int, DoubleDouble], scheme: Scheme) -> np.ndarray:
    """The value of every server's double-double share."""
    parties = tuple(sorted(shares))
    hi, lo = (np.stack([shares[j][part] for j in parties]) for part in (0, 1))
    return reconstruct_dd(hi, lo, scheme, parties, degree=scheme.threshold)


def _solve(scheme: Scheme, size: int = 120) -> dict[str, Any]:
    """One :func:`~protocol.multiplication.masked_solve` of the gain computation's size (the
    condensed 6-agent Hessian is 120 x 120, condition ~30), 12 rows of 264 columns."""
    gen = np.random.default_rng(4)
    root = gen.normal(0, 1, (size, size))
    m = root @ root.T / size + 0.5 * np.eye(size)
    rhs = gen.normal(0, 1, (size, 264))
    ms = share_dd(m, scheme, SeededGaussian(5), sigma=1.0)
    rs = share_dd(rhs, scheme, SeededGaussian(6), sigma=10.0)
    scales = {
        "matrix_scale": float(np.sqrt(np.mean(m**2))),
        "rhs_scale": 1.0,
        "inverse_scale": float(np.sqrt(np.mean(np.linalg.inv(m) ** 2))),
    }
    holder: dict[str, Any] = {}

    def solve(ctx: Context) -> Generator[Exchange, Received, DoubleDouble]:
        solved, _ = yield from masked_solve(
            ctx,
            (ms[0][ctx.party], ms[1][ctx.party]),
            (rs[0][ctx.party], rs[1][ctx.party]),
            rows=12,
            matrix_scale=scales["matrix_scale"],
            rhs_scale=scales["rhs_scale"],
            inverse_scale=scales["inverse_scale"],
        )
        return solved

    def once() -> None:
        got, bus = _in_memory(scheme, solve)
        holder["x"] = _reconstruct(got, scheme)
        holder["rounds"] = max(bus.stats.rounds.values())

    timing = _timed(once, repeat=3)
    want = np.linalg.solve(m, rhs)[:12]
    return {**timing, "rounds": holder["rounds"], "nmse": nmse(holder["x"], want)}


def _lqr_step(settings: Settings) -> dict[str, Any]:
    formation = Formation(agents=6)
    lqr = EncryptedLQR(formation, settings, seed=1)
    start = time.perf_counter()
    lqr.pregenerate_triples()
    triples_ms = (time.perf_counter() - start) * 1e3
    gen = np.random.default_rng(2)
    err = ref = 0.0
    samples = []
    steps = 3 if settings.riccati == "per-step" else 10
    for k in range(steps):
        centre = np.tile([3.0 * k, 1.0 * k, 3.0, 1.0], formation.agents)
        refs = centre[None, :] + gen.normal(0.0, 0.5, (formation.horizon + 1, centre.size))
        x0 = refs[0] + gen.normal(0.0, 0.3, centre.size)
        start = time.perf_counter()
        u = lqr.step(x0, refs)
        samples.append((time.perf_counter() - start) * 1e3)
        want = lqr_control(lqr.model, x0, refs)
        err += float(np.sum((u - want) ** 2))
        ref += float(np.sum(want**2))
    return {
        "first_step_ms": samples[0],
        "later_step_median_ms": statistics.median(samples[1:]),
        "triples_ms": triples_ms,
        "messages": lqr.bus.stats.messages,
        "nmse": err / ref,
    }


def core() -> dict[str, Any]:
    """Run the core benchmark; returns the JSON-ready result."""
    from swarmshare.services.launcher import (
        free_port,  # like the missions', imported only when asked for
    )

    scheme = Scheme(default_points(N), T)
    result: dict[str, Any] = {
        "machine": _machine(),
        "servers": N,
        "threshold": T,
        "sharing": _sharing(scheme),
        "multiplication": {
            f"{protocol}_{a[0]}x{a[1]}_by_{b[0]}x{b[1]}": _multiplication(scheme, protocol, a, b)
            for protocol in ("beaver", "reshare")
            for a, b in (((12, 24), (24, 1)), ((4, 4), (4, 4)))
        },
        "masked_solve_120": _solve(scheme),
        "zenoh_sample": sample_cost(NetworkConfig(mode="client"), free_port()),
        "step_cost": {privacy: step_cost.paper(privacy) for privacy in ("state", "model")},
        "lqr_step": {
            f"{s.privacy}_{s.riccati}_{s.mult}": _lqr_step(s)
            for s in (
                Settings(privacy="state"),
                Settings(privacy="model", riccati="cached", mult="beaver"),
                Settings(privacy="model", riccati="cached", mult="reshare"),
                Settings(privacy="model", riccati="per-step", mult="beaver"),
                Settings(privacy="model", riccati="per-step", mult="reshare"),
            )
        },
    }
    return result


def render(result: dict[str, Any]) -> str:
    """A short human-readable summary of :func:`core`'s result."""
    z = result["zenoh_sample"]
    lines = [
        f"13 in-memory servers, t = {T} (no network; per-message cost excluded)",
        f"  one Zenoh sample of {z['bytes']} B through a router (publisher, router and "
        f"subscriber in one process): {z['burst_cpu_us_per_sample']:.0f} us CPU in a burst, "
        f"{z['ping_pong_cpu_us_per_sample']:.0f} us CPU and "
        f"{z['ping_pong_wall_us_per_sample']:.0f} us wall one at a time",
    ]
    for privacy, r in result["step_cost"].items():
        phases = ", ".join(f"{k} {v:.2f}" for k, v in r["ms_per_process_step"].items())
        lines.append(
            f"  one paper-mission step, {privacy} privacy, CPU ms per process: {phases}; "
            f"an agent {r['agent_ms']:.2f}, a server {r['server_ms']:.2f}, "
            f"all {r['agents']} + {r['servers']} processes {r['all_processes_ms']:.1f}"
        )
    for name, r in result["lqr_step"].items():
        lines.append(
            f"  encrypted LQR {name:28s} first step {r['first_step_ms']:8.1f} ms, "
            f"then {r['later_step_median_ms']:8.2f} ms/step, NMSE vs plaintext {r['nmse']:.1e}"
        )
    for name, r in result["multiplication"].items():
        lines.append(f"  multiply {name:28s} {r['online_median_ms']:7.2f} ms, NMSE {r['nmse']:.1e}")
    return "\n".join(lines)


def dumps(result: dict[str, Any]) -> str:
    """JSON text of a benchmark result."""
    return json.dumps(result, indent=2, sort_keys=True)


# -- missions with real processes -----------------------------------------------------------

PAPER = SCENARIOS / "paper.toml"
#: Privacy / Riccati / multiplication combinations timed by :func:`latency`.
MODES: dict[str, dict[str, object]] = {
    "state": {"protocol.privacy": "state"},
    "model_cached_beaver": {"protocol.privacy": "model", "protocol.mult": "beaver"},
    "model_cached_reshare": {"protocol.privacy": "model", "protocol.mult": "reshare"},
}
#: What a mission benchmark keeps of ``metrics.json``.
KEPT = (
    "steps",
    "agents",
    "servers",
    "privacy",
    "riccati",
    "mult",
    "step_latency_ms",
    "deadline_misses",
    "secure_steps",
    "control_nmse",
    "rounds_per_step",
    "bytes_per_step",
    "messages_per_step",
    "processes",
    "collisions",
    "min_pair_distance_m",
)


def mission(
    overrides: dict[str, object],
    seconds: float,
    *,
    agents_per_process: int = 1,
    busy_cores: int = 0,
) -> dict[str, Any]:
    """One paper-scenario mission through real processes (router, servers, agents; K agents
    to a process with ``agents_per_process``), without the failure window; the metrics that
    matter for performance, plus the wall time. ``busy_cores`` other processes spin for the
    whole mission (another load on the machine)."""
    from swarmshare.services import launcher  # real processes: imported only when asked for

    settings: dict[str, object] = {
        "mission.duration_s": seconds,
        "mission.failure_window_s": [],
        **overrides,
    }
    cfg = load_config(PAPER, settings)
    started = time.perf_counter()
    result: dict[str, Any]
    spin = "while True: pass"
    busy = [subprocess.Popen([sys.executable, "-c", spin]) for _ in range(busy_cores)]
    with tempfile.TemporaryDirectory() as tmp:
        out = Path(tmp) / "run"
        try:
            metrics = launcher.run(
                cfg,
                out,
                console=Console(stderr=True, quiet=True),
                with_report=False,
                agents_per_process=agents_per_process,
            )
        except launcher.LaunchError as error:
            # one failed mission is a result of its own, not the end of a long suite
            result = {"error": str(error), "last_words": last_words(out / "logs")}
        else:
            result = {k: metrics.get(k) for k in KEPT}
        finally:
            for process in busy:
                process.kill()
                process.wait()
    result["wall_s"] = round(time.perf_counter() - started, 1)
    result["overrides"] = {k: v for k, v in settings.items() if k != "mission.failure_window_s"}
    result["agents_per_process"] = agents_per_process
    result["busy_cores"] = busy_cores
    return result


def last_words(logs: Path) -> dict[str, str]:
    """The last line of every node log that did not end on a logged event (a process that
    exited with an error prints it there)."""
    words = {}
    for path in sorted(logs.glob("*.log")):
        lines = path.read_text(errors="replace").strip().splitlines()
        if lines and not lines[-1].startswith("{"):
            words[path.stem] = lines[-1][:500]
    return words


def latency(seconds: float = 40.0) -> dict[str, Any]:
    """Per-step secure latency of the paper scenario in real time, every cached mode, and
    ``state`` again with one core kept busy by another process."""
    out = {name: mission(overrides, seconds) for name, overrides in MODES.items()}
    out["state_one_core_busy"] = mission(MODES["state"], seconds, busy_cores=1)
    return out


def per_step(steps: int = 12) -> dict[str, Any]:
    """The whole gain computation on shares every step (paper-faithful), at speed "max",
    where agents wait up to 10 minutes for each step's answer (seconds over Zenoh; the
    default 2 s wait would time every step out). Twelve steps: two of them (0 and 10) solve
    cold (:data:`~protocol.control.COLD_EVERY_STEPS`), the rest refine, as a long mission's
    do."""
    return {
        mult: mission(
            {
                "protocol.riccati": "per-step",
                "protocol.mult": mult,
                "timing.speed": "max",
                "timing.max_wait_s": 600.0,
            },
            steps * 0.1,
        )
        for mult in ("beaver", "reshare")
    }


#: Agent processes of ``bench scaling``'s teams (the paper's six): larger teams share them.
AGENT_PROCESSES = 6


def _team(agents: int) -> dict[str, object]:
    """A formation of ``agents`` (its radius from the team: neighbours 2 m apart) and no
    obstacles in the way."""
    return {"mission.agents": agents, "mission.obstacles": []}


def scaling(
    agents: tuple[int, ...] = (6, 12, 25, 50),
    servers: tuple[int, ...] = (5, 9, 13, 25),
    seconds: float = 15.0,
) -> dict[str, Any]:
    """Real-time cost against team size (``state`` privacy: the ``model`` setup of a 200-state
    joint system on shares would take hours; past 6 agents, at most 6 agent processes, as
    ``--agents-per-process`` runs them) and against the number of servers (``model``
    privacy, cached gains; t = min(4, (n - 2) // 2)), at Ts = 0.1 s."""
    return {
        "agents": {
            str(n): mission(
                {"protocol.privacy": "state", **_team(n)},
                seconds,
                agents_per_process=math.ceil(n / AGENT_PROCESSES),
            )
            for n in agents
        },
        "servers": {
            str(n): mission(
                {"protocol.servers": n, "protocol.threshold": min(4, (n - 2) // 2)}, seconds
            )
            for n in servers
        },
    }


def suite() -> dict[str, Any]:
    """Every figure of this module's benchmark in one go: core, latency, per-step, scaling
    (``bench all`` adds MPyC's, :mod:`services.bench.mpyc_compare`)."""
    return {
        "machine": _machine(),
        "core": core(),
        "latency": latency(),
        "per_step": per_step(),
        "scaling": scaling(),
    }


def _machine() -> dict[str, Any]:
    return {
        "python": platform.python_version(),
        "processor": platform.machine(),
        "system": platform.platform(),
        "cpus": os.cpu_count(),
        "load_avg_1m": os.getloadavg()[0],
    }


def plot_scaling(result: dict[str, Any], path: Path) -> Path:
    """Step latency (p50, p99) and deadline misses against agents and servers, as a PNG."""
    with needed("plots", "the scaling plot"):
        import matplotlib

        matplotlib.use("Agg")
        import matplotlib.pyplot as plt

    fig, axes = plt.subplots(1, 2, figsize=(10, 4))
    for ax, (key, label) in zip(
        axes,
        (
            ("agents", "agents N (13 servers, state privacy)"),
            ("servers", "servers n (6 agents, model privacy)"),
        ),
        strict=True,
    ):
        runs = {  # failed: no point; in order of size (the JSON sorts its keys as text)
            k: r
            for k, r in sorted(result[key].items(), key=lambda kv: int(kv[0]))
            if "error" not in r
        }
        xs = [int(k) for k in runs]
        for q, style in (("p50", "o-"), ("p99", "s--")):
            ax.plot(
                xs,
                [runs[k]["step_latency_ms"][q] or np.nan for k in runs],  # None: no secure step
                style,
                label=f"step latency {q}",
            )
        ax.axhline(100.0, color="r", lw=1, label="Ts = 100 ms")
        misses = [runs[k]["deadline_misses"] for k in runs]
        for x, miss in zip(xs, misses, strict=True):
            ax.annotate(
                f"{miss} missed",
                (x, 100.0),
                textcoords="offset points",
                xytext=(0, 6),
                fontsize=7,
                ha="center",
            )
        ax.set_xlabel(label)
        ax.set_ylabel("ms")
        ax.set_xticks(xs)
        ax.grid(alpha=0.3)
        ax.legend(fontsize=8)
    fig.suptitle("swarmshare: real processes on this machine, Ts = 0.1 s")
    fig.tight_layout()
    fig.savefig(path, dpi=110)
    plt.close(fig)
    return path


#: ``swarmshare bench`` targets that fly missions.
MISSION_TARGETS: dict[str, Callable[[], dict[str, Any]]] = {
    "latency": latency,
    "per-step": per_step,
    "scaling": scaling,
}


@dataclass(frozen=True)
class Target:
    """What a mission benchmark aims at: each bound given is checked and printed next to
    the result (:func:`render_missions`)."""

    p50_ms: float | None = None
    p99_ms: float | None = None
    misses: int | None = None
    secure: float | None = None  # the fraction of link-up agent-steps flown secure
    cpu_ms: float | None = None  # CPU per step summed over every process

    def verdict(self, value: dict[str, Any]) -> str:
        """``target ...: met`` or ``... not met (what)`` for one mission's result."""
        lat = value["step_latency_ms"]
        secure = value.get("secure_steps") or 0
        flown = secure + value["deadline_misses"]
        cpu = value.get("processes", {}).get("all", {}).get("cpu_ms_per_step")
        # (bound, what it says, what was measured, whether the measure must be at least it)
        checks: list[tuple[float | None, str, float | None, bool]] = [
            (self.p50_ms, f"p50 <= {self.p50_ms} ms", lat["p50"], False),
            (self.p99_ms, f"p99 <= {self.p99_ms} ms", lat["p99"], False),
            (self.misses, f"{self.misses} misses", value["deadline_misses"], False),
            (
                self.secure,
                f">= {100 * (self.secure or 0):g} % secure",
                secure / flown if flown else None,
                True,
            ),
            (self.cpu_ms, f"CPU <= {self.cpu_ms} ms", cpu, False),
        ]
        wanted = [
            (text, got is not None and (got >= bound if least else got <= bound))
            for bound, text, got, least in checks
            if bound is not None
        ]
        missed = [text for text, ok in wanted if not ok]
        head = "target " + ", ".join(text for text, _ in wanted)
        return f"{head}: " + ("met" if not missed else f"NOT met ({'; '.join(missed)})")


#: The real-time targets, by the path of a mission in a benchmark's result (the longest
#: prefix applies): the paper team in every cached mode, larger teams in ``state`` privacy.
PAPER_TEAM = Target(p50_ms=15, p99_ms=35, misses=0, cpu_ms=40)
TARGETS: dict[tuple[str, ...], Target] = {
    ("latency",): PAPER_TEAM,
    ("latency", "state_one_core_busy"): Target(secure=0.99),
    ("scaling", "agents", "6"): PAPER_TEAM,
    ("scaling", "agents", "12"): Target(misses=0),
    ("scaling", "agents", "25"): Target(secure=0.99),
    ("scaling", "agents", "50"): Target(secure=0.95),
}


def render_missions(result: dict[str, Any], path: tuple[str, ...] = ()) -> str:
    """One line per mission found (nested) in a mission benchmark's result, each with its
    target if it has one (:data:`TARGETS`); ``path`` is where ``result`` sits in the suite
    (a benchmark's own name when run alone)."""
    lines = []

    def walk(node: dict[str, Any], here: tuple[str, ...]) -> None:
        for name, value in node.items():
            if not isinstance(value, dict):
                continue
            at = (*here, name)
            label = " ".join(at[len(path) :])
            if "error" in value:
                lines.append(f"  {label:28s} failed: {value['error']}")
            elif "step_latency_ms" in value:
                lines.append(f"  {label:28s} {_mission_line(value)}")
                found = [key for key in TARGETS if at[: len(key)] == key]
                if found:
                    lines.append(f"  {'':28s} {TARGETS[max(found, key=len)].verdict(value)}")
            elif name == "core":
                lines.append(render(value))
            else:
                walk(value, at)

    walk(result, path)
    return "\n".join(line for line in lines if line)


def _mission_line(value: dict[str, Any]) -> str:
    lat = value["step_latency_ms"]
    cpu = {k: v.get("cpu_ms_per_step_mean") for k, v in value.get("processes", {}).items()}
    total = value.get("processes", {}).get("all", {}).get("cpu_ms_per_step")
    return (
        f"p50 {lat['p50'] or 0:7.1f} ms  p99 {lat['p99'] or 0:7.1f} ms"
        f"  misses {value['deadline_misses']:4d}"
        f"  {value['bytes_per_step'] / 1e3:7.1f} kB/step"
        f"  CPU/step {cpu.get('server') or 0:5.1f} ms a server,"
        f" {cpu.get('agent') or 0:5.1f} an agent, {total or 0:6.1f} all"
    )


# -- the fault matrix ------------------------------------------------------------------------

_ALL = "swarmshare/**"
#: Each fault or attack of the fault matrix (docs/faults.md), as config overrides of the paper
#: mission (real time; the agents' 10-15 s link cut is part of the paper scenario itself).
FAULTS: dict[str, dict[str, object]] = {
    "none": {"mission.failure_window_s": []},
    "agents_cut_10_15_s": {},
    "delay_100ms_jitter_30ms": {"faults.rules": [{"keys": _ALL, "delay_ms": 100, "jitter_ms": 30}]},
    "loss_5pct": {"faults.rules": [{"keys": _ALL, "drop": 0.05}]},
    "reorder_20pct_duplicate_10pct": {
        "faults.rules": [{"keys": _ALL, "reorder": 0.2, "reorder_ms": 50, "duplicate": 0.1}]
    },
    "4_servers_cut_from_25_s": {
        "faults.partitions": [
            {"nodes": ["server-1", "server-4", "server-8", "server-11"], "window_s": [25.0, 3600.0]}
        ]
    },
    "2_byzantine_servers": {"faults.byzantine": [3, 7]},
    "combined_delay_loss_byzantine": {
        "faults.rules": [{"keys": _ALL, "delay_ms": 40, "jitter_ms": 20, "drop": 0.02}],
        "faults.byzantine": [3, 7],
    },
}
#: Rows that must also fly this share of their link-up agent-steps secure (a late answer's
#: plan counts: it is the point of the row).
SECURE_FLOORS: dict[str, float] = {"delay_100ms_jitter_30ms": 0.6}
#: What the fault matrix reports of each run.
FAULT_KEPT = (
    "steps",
    "agents",
    "secure_steps",
    "secure_steps_from_plan",
    "deadline_misses",
    "formation_error_rms_m",
    "formation_error_max_m",
    "shape_error_rms_m",
    "min_pair_distance_m",
    "collisions",
    "recovery_time_s",
    "control_nmse",
    "servers_flagged",
    "faults",
    "step_latency_ms",
)


class FaultMatrixFailure(SwarmshareError):
    """A fault-matrix run collided, decoded a wrong control, lost its formation or (a row
    of :data:`SECURE_FLOORS`) too many secure steps."""


def fault_matrix(seconds: float = 25.0) -> dict[str, Any]:
    """Fly the paper mission under each fault of :data:`FAULTS`; fails on a regression."""
    from swarmshare.services import launcher

    out: dict[str, Any] = {}
    for name, overrides in FAULTS.items():
        cfg = load_config(PAPER, {"mission.duration_s": seconds, **overrides})
        started = time.perf_counter()
        with tempfile.TemporaryDirectory() as tmp:
            m = launcher.run(
                cfg, Path(tmp) / "run", console=Console(stderr=True, quiet=True), with_report=False
            )
        row = {k: m.get(k) for k in FAULT_KEPT}
        row["steps_lost"] = m["steps"] * m["agents"] - m["secure_steps"]
        link_up = m["secure_steps"] + m["deadline_misses"]
        row["secure_share_of_link_up"] = m["secure_steps"] / link_up if link_up else None
        row["rejected"] = sum(v for k, v in m["faults"].items() if k.startswith("rejected_"))
        row["wall_s"] = round(time.perf_counter() - started, 1)
        out[name] = row
    out["failed"] = failed_rows(out)
    return out


def failed_rows(rows: dict[str, Any]) -> list[str]:
    """The fault-matrix rows that collided, decoded a wrong control (NMSE above 1e-12), lost
    the formation (RMS error above 0.5 m) or flew too few secure steps (:data:`SECURE_FLOORS`)."""
    return [
        name
        for name, r in rows.items()
        if r["collisions"]
        or (r["control_nmse"] or 0.0) > 1e-12
        or r["formation_error_rms_m"] > 0.5
        or (r["secure_share_of_link_up"] or 0.0) < SECURE_FLOORS.get(name, 0.0)
    ]


def check_faults(result: dict[str, Any]) -> None:
    """Raise :class:`FaultMatrixFailure` naming the rows that regressed."""
    if result["failed"]:
        raise FaultMatrixFailure(f"fault matrix rows failed: {', '.join(result['failed'])}")


def render_faults(result: dict[str, Any]) -> str:
    """The fault matrix as a Markdown table."""
    lines = [
        "| fault | steps lost | formation error RMS | min pair | collisions | rejected | flagged |",
        "|---|---|---|---|---|---|---|",
    ]
    for name, r in result.items():
        if name == "failed":
            continue
        lines.append(
            f"| {name} | {r['steps_lost']} of {r['steps'] * r['agents']} "
            f"| {r['formation_error_rms_m']:.3f} m | {r['min_pair_distance_m']:.2f} m "
            f"| {r['collisions']} | {r['rejected']} | {r['servers_flagged']} |"
        )
    return "\n".join(lines)
