"""``swarmshare bench``: measured costs, as JSON.

``core`` times the protocol core on 13 in-memory servers (no network): sharing, plain and
robust reconstruction, one multiplication of each protocol at the sizes the controller uses,
a Newton inverse, and a whole encrypted LQR step in every mode, each next to its error against
plaintext.
"""

from __future__ import annotations

import json
import platform
import statistics
import time
from collections.abc import Callable, Generator
from typing import Any

import numpy as np

from protocol.arithmetic import Context, Noise, generate_triples, inverse_spd, multiply
from protocol.control import Formation, lqr_control
from protocol.rng import ChaChaGaussian, SeededGaussian
from protocol.rounds import Exchange, Machine, Received
from protocol.sharing import Scheme, default_points, reconstruct, robust_reconstruct, share
from protocol.simulation import Bus, EncryptedLQR, Settings

N, T = 13, 4


def _timed(fn: Callable[[], Any], *, repeat: int) -> dict[str, float]:
    """Median and min wall time of ``fn`` in milliseconds."""
    samples = []
    for _ in range(repeat):
        start = time.perf_counter()
        fn()
        samples.append((time.perf_counter() - start) * 1e3)
    return {"median_ms": statistics.median(samples), "min_ms": min(samples), "runs": repeat}


def _nmse(got: np.ndarray, want: np.ndarray) -> float:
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
        "robust_reconstruct_24_clean": _timed(
            lambda: robust_reconstruct(shares, scheme, parties), repeat=200
        ),
        "robust_reconstruct_24_4_wrong": _timed(
            lambda: robust_reconstruct(wrong, scheme, parties), repeat=20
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
    xs = share(x, scheme, SeededGaussian(2), sigma=10.0)
    ys = share(y, scheme, SeededGaussian(3), sigma=10.0)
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
        results = bus.run("mul", step, lambda j: _mul(contexts[j], protocol, xs[j], ys[j]))
        online.append((time.perf_counter() - start) * 1e3)
    z = reconstruct(np.stack([results[j] for j in range(N)]), scheme, tuple(range(N)))
    return {
        "online_median_ms": statistics.median(online),
        "messages_per_product": (bus.stats.messages - messages_before) / runs,
        "nmse": _nmse(z, x @ y),
    }


def _mul(
    ctx: Context, protocol: str, x: np.ndarray, y: np.ndarray
) -> Generator[Exchange, Received, np.ndarray]:
    out = yield from multiply(ctx, protocol, {"z": (x, y)}, {"z": (1.0, 1.0)})
    return out["z"]


def _inverse(scheme: Scheme, protocol: str) -> dict[str, Any]:
    gen = np.random.default_rng(4)
    root = gen.normal(0, 1, (4, 4))
    m = root @ root.T / 4 + 0.5 * np.eye(4)
    bound = float(np.linalg.eigvalsh(m).max()) * 1.5
    iterations = int(np.ceil(np.log2(np.log(1e-15) / np.log(1 - 0.5 / bound)))) + 1
    ms = share(m, scheme, SeededGaussian(5), sigma=1.0)
    rms = float(np.sqrt(np.mean(m**2)))
    inv_rms = float(np.sqrt(np.mean(np.linalg.inv(m) ** 2)))
    holder: dict[str, Any] = {}

    def once() -> None:
        got, _ = _in_memory(
            scheme,
            lambda ctx: inverse_spd(
                ctx,
                protocol,
                ms[ctx.party],
                bound=bound,
                iterations=iterations,
                matrix_scale=rms,
                inverse_scale=inv_rms,
            ),
        )
        holder["inv"] = reconstruct(np.stack([got[j] for j in range(N)]), scheme, tuple(range(N)))

    timing = _timed(once, repeat=5)
    return {**timing, "iterations": iterations, "nmse": _nmse(holder["inv"], np.linalg.inv(m))}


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
    scheme = Scheme(default_points(N), T)
    result: dict[str, Any] = {
        "machine": {
            "python": platform.python_version(),
            "processor": platform.machine(),
            "system": platform.platform(),
        },
        "servers": N,
        "threshold": T,
        "sharing": _sharing(scheme),
        "multiplication": {
            f"{protocol}_{a[0]}x{a[1]}_by_{b[0]}x{b[1]}": _multiplication(scheme, protocol, a, b)
            for protocol in ("beaver", "reshare")
            for a, b in (((12, 24), (24, 1)), ((4, 4), (4, 4)))
        },
        "inverse_4x4": {p: _inverse(scheme, p) for p in ("beaver", "reshare")},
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
    lines = [f"13 in-memory servers, t = {T} (no network; per-message cost excluded)"]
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
