"""``swarmshare bench collusion``: t colluding servers pool the input shares they received in a
real run and estimate the agents' states; measured leakage next to the analytic bound.

Each setting flies a short mission with real processes (:func:`services.launcher.run`, speed
"max") in which the worst coalition of t servers (:func:`protocol.leakage.worst_coalition`)
and one more server save every input share they receive (``files.record_inputs``). Then the
coalition's best linear unbiased estimate (:mod:`protocol.coalition`) of every shared scalar
is compared with the agents' true states in ``nodes/agent-I.steps.jsonl``:

- its measured noise variance against the analytic ``sigma^2 / gain``, and the information
  that implies, ``1/2 log2(1 + tau^2 / v)`` at the leakage budget's priors (positions 100 m²,
  velocities 4 m²/s²), against :func:`protocol.leakage.share_bits`;
- the RMSE of the state estimate from the shares alone, from the public reference alone
  (agents share ``x - origin``, the origin being their public reference position, zero
  velocity) and from both (the posterior mean under that prior);
- the separation contribution ``sep_sq = ||q||^2``, which must show the same noise ratio;
- the same coalition plus one server: with t + 1 shares the error collapses.
"""

from __future__ import annotations

import math
import time
from collections.abc import Callable, Mapping, Sequence
from pathlib import Path
from typing import Any, Final

import numpy as np
from numpy.typing import NDArray
from rich.console import Console

from swarmshare.protocol.coalition import Estimator, estimator
from swarmshare.protocol.errors import SwarmshareError
from swarmshare.protocol.leakage import bits, share_bits, share_noise_var, worst_coalition
from swarmshare.protocol.parties import server_name
from swarmshare.protocol.separation import POSITION_SCALE_M
from swarmshare.services import launcher
from swarmshare.services.analysis.metrics import RunFolderError, load_steps
from swarmshare.services.bench import SCENARIOS
from swarmshare.services.config import Config, load_config
from swarmshare.services.mission import plan_of, separation_of
from swarmshare.services.nodes.records import RecordedInputs, read_inputs

FloatArray = NDArray[np.float64]

#: The settings compared: name -> state_sigma (None: the scenario's own, i.e. the default).
SETTINGS: Final[Mapping[str, float | None]] = {
    "paper_sigma2_1000": math.sqrt(1000.0),
    "defaults": None,
}
DURATION_S: Final = 10.0
PAPER: Final = SCENARIOS / "paper.toml"
#: Where ``swarmshare bench collusion`` leaves its run folders (one per setting).
RUNS_DIR: Final = Path("runs") / "collusion"
#: Priors of the leakage budget: variance per position / velocity scalar.
PRIORS: Final[Mapping[str, float]] = {"position": 100.0, "velocity": 4.0}
#: Allowed deviation of a measured noise variance, in standard errors. The estimate's errors
#: are zero-mean Gaussian (linear in the Gaussian coefficients), so with K of them
#: ``ln(v_measured / v)`` has standard error ``sqrt(2 / K)``; 5 of those is a false alarm
#: once in ~2 million runs, and still catches a noise variance off by 20 % at K = 2400.
STANDARD_ERRORS: Final = 5.0
#: Below this many standard deviations of the shares' own noise, an estimate has collapsed.
COLLAPSED: Final = 1e-9


class CollusionMismatch(SwarmshareError):
    """The measured leakage disagrees with the analytic bound (exit code 1)."""


def recorders(cfg: Config) -> tuple[tuple[int, ...], int]:
    """The worst coalition of t servers, and the one more server that makes t + 1."""
    coalition, _ = worst_coalition(cfg.protocol.scheme())
    extra = next(j for j in range(cfg.protocol.servers) if j not in coalition)
    return coalition, extra


def load_inputs(out: Path, server: int) -> tuple[list[tuple[int, int]], RecordedInputs]:
    """What ``files.record_inputs`` made server ``server`` save
    (:func:`services.nodes.records.write_inputs`): each input's (agent, step), and the inputs
    stacked."""
    path = out / "nodes" / f"{server_name(server)}.inputs.npz"
    try:
        return read_inputs(path)
    except FileNotFoundError:
        raise RunFolderError(path, "missing: was the server in files.record_inputs?") from None
    except ValueError as error:
        raise RunFolderError(path, str(error)) from None


def pooled(
    cfg: Config, out: Path, parties: Sequence[int]
) -> tuple[list[tuple[int, int]], dict[str, FloatArray]]:
    """The (agent, step) inputs every party received, and each shared secret's shares stacked
    ``(|parties|, K, ...)`` in party order, hi + lo: ``x`` and, with the separation test on,
    ``sep_sq``."""
    records = [load_inputs(out, j) for j in parties]
    keyed = [{key: k for k, key in enumerate(keys)} for keys, _ in records]
    keys = sorted(set.intersection(*(set(k) for k in keyed)))
    if not keys:
        raise RunFolderError(out / "nodes", f"servers {list(parties)} received no input in common")
    rows: dict[str, list[FloatArray]] = {}
    for (_, inputs), index in zip(records, keyed, strict=True):
        picked = [index[key] for key in keys]
        hi, lo = inputs.state
        rows.setdefault("x", []).append(hi[picked] + lo[picked])
        if inputs.sq is not None:
            rows.setdefault("sep_sq", []).append(inputs.sq[picked, 0] + inputs.sq[picked, 1])
    return keys, {name: np.stack(values).astype(np.float64) for name, values in rows.items()}


def secrets(
    cfg: Config, out: Path, keys: Sequence[tuple[int, int]]
) -> dict[str, tuple[FloatArray, FloatArray]]:
    """Each shared secret at ``keys``: its true value (from the agents' own records) and its
    public guess (from the reference plan), both as shared.

    ``x``: the state minus the public origin (K, 4), guessed as the reference (slot position and
    velocity) minus the origin; ``sep_sq``: ||p + tau v - anchor||^2 (K, T), guessed from the
    reference state.
    """
    steps = load_steps(out, cfg.mission.agents)
    by_key = {(i, r.step): r for i, recs in enumerate(steps) for r in recs}
    missing = [key for key in keys if key not in by_key]
    if missing:
        raise RunFolderError(out / "nodes", f"no agent record of (agent, step) {missing[:3]}")
    plan, dt = plan_of(cfg), cfg.mission.dt_s
    states = np.array([by_key[key].x for key in keys], dtype=np.float64).reshape(-1, 4)
    refs = np.array([plan.agent_refs(s * dt)[0, a] for a, s in keys]).reshape(-1, 4)
    origins = np.array([plan.origins(s, dt)[a] for a, s in keys]).reshape(-1, 4)
    found = {"x": (states - origins, refs - origins)}
    sep = separation_of(cfg)
    if sep is not None:
        anchors = np.array([plan.anchor(s, dt) for _, s in keys]).reshape(-1, 1, 2)
        true_sq, guess_sq = (
            np.sum(sep.predicted(x, anchors) ** 2, axis=-1) for x in (states, refs)
        )
        found["sep_sq"] = (true_sq, guess_sq)
    return found


def summary(
    errors: FloatArray, deviation: FloatArray, *, sigma: float, bound_var: float, prior: float
) -> dict[str, float | int | None]:
    """Measured against analytic for one kind of scalar.

    Parameters
    ----------
    errors:
        The coalition's estimate from its shares minus the truth.
    deviation:
        The truth minus its public guess (same shape).
    sigma:
        Coefficient std the secret was shared with.
    bound_var:
        The analytic noise variance of the worst coalition of t (the leakage bound's).
    prior:
        Prior variance tau^2 of the secret in the leakage budget, for the bits figure.
    """
    count = int(errors.size)
    measured = float(np.mean(errors**2))
    analytic = bound_var
    spread = float(np.mean(deviation**2))
    # Posterior mean with the public guess as prior mean and the actual spread around it as
    # prior variance: the best a coalition does that knows how closely agents track.
    gain = spread / (spread + measured)
    posterior_error = gain * (deviation + errors) - deviation
    slope = 0.5 / math.log(2.0) * (prior / analytic) / (1.0 + prior / analytic)
    return {
        "samples": count,
        "sharing_sigma": sigma,
        "noise_var_measured": measured,
        "noise_var_analytic": analytic,
        "variance_ratio": measured / analytic,
        "noise_ratio_measured": math.sqrt(measured) / sigma,
        "rmse_shares": math.sqrt(measured),
        "rmse_shares_analytic": math.sqrt(analytic),
        "rmse_public_reference": math.sqrt(spread),
        "rmse_posterior": float(np.sqrt(np.mean(posterior_error**2))),
        "prior_var": prior,
        "bits_measured": bits(prior, 1.0 / measured) if measured > 0 else None,
        "bits_analytic": bits(prior, 1.0 / analytic),
        "bits_tolerance": STANDARD_ERRORS * math.sqrt(2.0 / count) * slope,
        "bits_this_mission": bits(spread, 1.0 / measured) if measured > 0 else None,
    }


def analyse(cfg: Config, out: Path, parties: Sequence[int]) -> dict[str, Any]:
    """What coalition ``parties`` learns from its recorded shares in the run folder ``out``."""
    scheme = cfg.protocol.scheme()
    est: Estimator = estimator(scheme, tuple(parties))
    keys, shares = pooled(cfg, out, parties)
    truth = secrets(cfg, out, keys)
    sigma = cfg.protocol.state_sigma
    bound = share_noise_var(scheme, 1.0)  # per unit coefficient variance
    x_true, x_guess = truth["x"]
    x_err = est.estimate(shares["x"]) - x_true
    result: dict[str, Any] = {
        "parties": list(parties),
        "inputs": len(keys),
        "coalition_unit_noise_var": est.unit_noise_var,
    }
    for name, cols in (("position", slice(0, 2)), ("velocity", slice(2, 4))):
        result[name] = summary(
            x_err[:, cols],
            (x_true - x_guess)[:, cols],
            sigma=sigma,
            bound_var=sigma**2 * bound,
            prior=PRIORS[name],
        )
    sep = separation_of(cfg)
    if sep is not None and "sep_sq" in shares:
        sq_true, sq_guess = truth["sep_sq"]
        # Shared with the state's noise ratio times its public scale, POSITION_SCALE_M^2; the
        # prior is that scale squared, so its bits match a position's (protocol.leakage's
        # "separation_share").
        scale = POSITION_SCALE_M**2
        result["sep_sq"] = summary(
            est.estimate(shares["sep_sq"]) - sq_true,
            sq_true - sq_guess,
            sigma=sep.noise_ratio * scale,
            bound_var=(sep.noise_ratio * scale) ** 2 * bound,
            prior=scale**2,
        )
    return result


def deviations(analysis: Mapping[str, Any]) -> list[str]:
    """How the measured leakage of one coalition's analysis misses the analytic bound of the
    worst t servers (empty when it agrees within :data:`STANDARD_ERRORS`; a coalition of
    t + 1 misses it by far)."""
    problems = []
    for name in ("position", "velocity", "sep_sq"):
        s = analysis.get(name)
        if s is None:
            continue
        tolerance = STANDARD_ERRORS * math.sqrt(2.0 / s["samples"])
        off = abs(math.log(s["variance_ratio"])) if s["variance_ratio"] > 0 else math.inf
        if off > tolerance:
            problems.append(
                f"{name}: measured noise variance {s['noise_var_measured']:.4g} vs analytic "
                f"{s['noise_var_analytic']:.4g} (|ln ratio| {off:.3g} > {tolerance:.3g}); "
                f"bits {s['bits_measured']} vs {s['bits_analytic']:.4g}"
            )
    return problems


def collapsed(analysis: Mapping[str, Any]) -> bool:
    """Whether the coalition's estimates are exact (to rounding): what t + 1 shares give."""
    return all(
        analysis[name]["rmse_shares"] <= COLLAPSED * analysis[name]["sharing_sigma"]
        for name in ("position", "velocity")
    )


def fly(cfg: Config, out: Path) -> dict[str, Any]:
    """Fly ``cfg`` with real processes into ``out``; the run's metrics."""
    return launcher.run(cfg, out, console=Console(stderr=True))


def configure(
    scenario: Path, overrides: Mapping[str, object]
) -> tuple[Config, tuple[int, ...], int]:
    """The scenario with ``overrides``, at speed "max", with the worst coalition and one more
    server recording their inputs; and those servers."""
    base = {**overrides, "timing.speed": "max"}
    coalition, extra = recorders(load_config(scenario, base))
    cfg = load_config(scenario, {**base, "files.record_inputs": [*coalition, extra]})
    return cfg, coalition, extra


def run(
    scenario: Path,
    runs_dir: Path,
    *,
    duration_s: float = DURATION_S,
    overrides: Mapping[str, object] | None = None,
    progress: Callable[[str], None] = lambda _: None,
) -> dict[str, Any]:
    """Fly each of :data:`SETTINGS` (one mission at a time) and analyse it; JSON-ready."""
    result: dict[str, Any] = {"scenario": str(scenario), "duration_s": duration_s, "settings": {}}
    for name, sigma in SETTINGS.items():
        chosen = {**(overrides or {}), "mission.duration_s": duration_s}
        if sigma is not None:
            chosen["protocol.state_sigma"] = sigma
        cfg, coalition, extra = configure(scenario, chosen)
        started = time.monotonic()
        progress(f"{name}: flying {duration_s:g} s with state_sigma {cfg.protocol.state_sigma:g}")
        metrics = fly(cfg, runs_dir / name)
        scheme = cfg.protocol.scheme()
        result["settings"][name] = {
            "run": str(runs_dir / name),
            "state_sigma": cfg.protocol.state_sigma,
            "servers": scheme.n,
            "threshold": scheme.threshold,
            "privacy": cfg.protocol.privacy,
            "steps": metrics["steps"],
            "wall_s": round(time.monotonic() - started, 1),
            "analytic_share_bits": {
                k: share_bits(scheme, cfg.protocol.state_sigma, v) for k, v in PRIORS.items()
            },
            "t": analyse(cfg, runs_dir / name, coalition),
            "t_plus_1": analyse(cfg, runs_dir / name, (*coalition, extra)),
        }
        progress(render_setting(name, result["settings"][name]))
    return result


def check(result: dict[str, Any]) -> None:
    """Raise :class:`CollusionMismatch` if a setting's t-coalition disagrees with the bound,
    or its (t + 1)-coalition did not collapse."""
    problems = []
    for name, setting in result["settings"].items():
        problems += [f"{name}: {p}" for p in deviations(setting["t"])]
        if not collapsed(setting["t_plus_1"]):
            problems.append(f"{name}: t + 1 shares did not determine the states")
    if problems:
        raise CollusionMismatch("; ".join(problems))


def render_setting(name: str, setting: Mapping[str, Any]) -> str:
    """Lines for one setting."""
    t, t1 = setting["t"], setting["t_plus_1"]
    lines = [
        f"{name}: state_sigma {setting['state_sigma']:.4g}, coalition {t['parties']}, "
        f"{t['inputs']} inputs"
    ]
    for comp, unit in (("position", "m"), ("velocity", "m/s"), ("sep_sq", "m^2")):
        s = t.get(comp)
        if s is None:
            continue
        measured = "-" if s["bits_measured"] is None else f"{s['bits_measured']:.4f}"
        lines.append(
            f"  {comp:8s} RMSE {s['rmse_shares']:9.4g} {unit} (analytic "
            f"{s['rmse_shares_analytic']:.4g}), noise/sigma {s['noise_ratio_measured']:.4f}, "
            f"bits {measured} (analytic {s['bits_analytic']:.4f} ± {s['bits_tolerance']:.4f})"
        )
    lines.append(
        "  with the public reference as prior: position RMSE "
        f"{t['position']['rmse_posterior']:.4g} m (reference alone "
        f"{t['position']['rmse_public_reference']:.4g}), velocity "
        f"{t['velocity']['rmse_posterior']:.4g} m/s "
        f"({t['velocity']['rmse_public_reference']:.4g})"
    )
    lines.append(
        f"  t + 1 = {len(t1['parties'])} shares: position RMSE "
        f"{t1['position']['rmse_shares']:.2e} m, velocity {t1['velocity']['rmse_shares']:.2e} m/s"
    )
    return "\n".join(lines)


def render(result: dict[str, Any]) -> str:
    """A short human-readable summary of :func:`run`'s result."""
    return "\n".join(render_setting(n, s) for n, s in result["settings"].items())
