"""Offline evaluation of a run folder: ``trajectories.csv`` and ``metrics.json``.

The evaluation knows what no server does: every agent's true states (each agent wrote its
own, for evaluation only) and, in ``model`` privacy, the model. It re-runs the plaintext
controller on exactly the inputs the servers used at each step (received states, or the
share-domain predictions named by the output's basis) and compares each applied secure
control with it.
"""

from __future__ import annotations

import csv
import json
from collections import Counter
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import numpy as np
from numpy.typing import NDArray

from swarmshare.protocol.control import INPUT, cold_solves, stack_inputs
from swarmshare.protocol.errors import LocalError
from swarmshare.protocol.leakage import alert_opening_bits, bearing_bits, mission_ledger
from swarmshare.protocol.mission import Join, Timeline
from swarmshare.protocol.parties import agent_name, server_name
from swarmshare.protocol.separation import BEARING_LOG_STD
from swarmshare.services.config import Config, config_to_toml, formation_of
from swarmshare.services.mission import (
    fallback_of,
    flying,
    in_formation,
    plan_of,
    public_gains,
    team_of,
    timeline_of,
)
from swarmshare.services.network.topics import Topics
from swarmshare.services.nodes.records import OUT_OF_TEAM, StepRecord

FloatArray = NDArray[np.float64]
TRAJECTORY_HEADER = ("t_s", "agent", "px_m", "py_m", "vx_m_s", "vy_m_s", "ax_m_s2", "ay_m_s2")
#: Pre-failure shape-error level never counts as less than this (numerical noise).
RECOVERY_FLOOR_M = 0.01
#: The pre-failure level is the largest shape error over this long before the window.
RECOVERY_BASELINE_S = 2.0
#: Recovered means back under the level and staying there this long (or to the end).
RECOVERY_HOLD_S = 0.5


class RunFolderError(LocalError):
    """A file of a run folder is missing or corrupt.

    Attributes
    ----------
    path:
        The file (or folder).
    reason:
        What is wrong with it.
    """

    def __init__(self, path: Path, reason: str) -> None:
        super().__init__(f"{path}: {reason}")
        self.path = path
        self.reason = reason


def write_run_files(cfg: Config, out: Path, *, endpoint: str, started_unix_s: float | None) -> None:
    """The folder's ``run.toml`` (the config every node flew) and ``run.json`` (what the run
    was: mission, Zenoh key prefix, router endpoint, team, start time if known)."""
    (out / "run.toml").write_text(config_to_toml(cfg))
    info = {
        "mission": cfg.mission.name,
        "key_prefix": Topics(cfg.mission.name).prefix,
        "endpoint": endpoint,
        "servers": cfg.protocol.servers,
        "agents": cfg.mission.agents,
        "started_unix_s": started_unix_s,
    }
    (out / "run.json").write_text(json.dumps(info, indent=2) + "\n")


def read_json(path: Path) -> dict[str, Any]:
    """A JSON object from a run folder.

    Raises
    ------
    RunFolderError
        If the file is missing, not JSON or not an object.
    """
    try:
        data = json.loads(path.read_text())
    except FileNotFoundError:
        raise RunFolderError(path, "missing") from None
    except (OSError, UnicodeDecodeError, ValueError) as error:
        raise RunFolderError(path, f"not readable as JSON ({error})") from None
    if not isinstance(data, dict):
        raise RunFolderError(path, "expected a JSON object")
    return data


def load_steps(out: Path, agents: int) -> list[list[StepRecord]]:
    """Each agent's step records (``nodes/agent-I.steps.jsonl``).

    Raises
    ------
    RunFolderError
        Naming the file (and line) if one is missing, not JSON lines, or a record is not a
        step record (:meth:`StepRecord.parse`).
    """
    steps = []
    for i in range(agents):
        path = out / "nodes" / f"{agent_name(i)}.steps.jsonl"
        try:
            lines = path.read_text().splitlines()
        except FileNotFoundError:
            raise RunFolderError(path, "missing") from None
        except (OSError, UnicodeDecodeError) as error:
            raise RunFolderError(path, f"not readable ({error})") from None
        records = []
        for n, line in enumerate(lines, start=1):
            try:
                obj = json.loads(line)
            except ValueError as error:
                raise RunFolderError(path, f"line {n} is not JSON ({error})") from None
            try:
                records.append(StepRecord.parse(obj, agents))
            except ValueError as error:
                raise RunFolderError(path, f"line {n}: {error}") from None
        steps.append(records)
    return steps


def write_trajectories(out: Path, steps: list[list[StepRecord]]) -> Path:
    """Merge the agents' true states into ``trajectories.csv``."""
    path = out / "trajectories.csv"
    with open(path, "w", newline="") as f:
        writer = csv.writer(f)
        writer.writerow(TRAJECTORY_HEADER)
        rows = [
            (rec.t_s, i, *rec.x.tolist(), *rec.u.tolist())
            for i, recs in enumerate(steps)
            for rec in recs
        ]
        for row in sorted(rows, key=lambda r: (r[0], r[1])):
            writer.writerow([f"{row[0]:.4f}", row[1], *(f"{v:.6f}" for v in row[2:])])
    return path


def plaintext_controls(cfg: Config, steps: list[list[StepRecord]]) -> list[dict[int, FloatArray]]:
    """The plaintext controller on exactly the inputs the servers used, per secure step.

    Returns
    -------
    list of dict
        Per agent: step -> (2,) acceleration in m/s², for every step with a secure control
        (for a step flown from the plan of an answer ``ahead`` steps late, that plan's input).
    """
    formation = formation_of(cfg)
    gain_at = public_gains(cfg)
    timeline, fallback = timeline_of(cfg, plan_of(cfg)), fallback_of(cfg)
    n = cfg.mission.agents
    refs_length = formation.horizon + formation.plan_steps - 1
    states = [{rec.step: rec.x for rec in recs} for recs in steps]
    refs_at: dict[int, FloatArray] = {}  # the same for every agent at a step
    plain: list[dict[int, FloatArray]] = []
    for i, recs in enumerate(steps):
        wants = {}
        for rec in recs:
            if rec.secure is None or rec.basis is None:
                continue
            ahead = rec.ahead
            since = rec.step - ahead  # the step the servers answered
            joint = np.concatenate(
                [
                    _used_state(states[m], m, since, b, timeline, fallback, cfg)
                    for m, b in enumerate(rec.basis)
                ]
            )
            if since not in refs_at:
                refs_at[since] = timeline.window(since, refs_length + 1).reshape(
                    refs_length + 1, -1
                )
            row = INPUT * (ahead * n + i)
            plan_u = gain_at(since) @ stack_inputs(joint, refs_at[since])
            wants[rec.step] = plan_u[row : row + INPUT]
        plain.append(wants)
    return plain


def control_nmse(steps: list[list[StepRecord]], plain: list[dict[int, FloatArray]]) -> float | None:
    """NMSE of the applied secure controls against :func:`plaintext_controls`."""
    err = ref = 0.0
    for recs, wants in zip(steps, plain, strict=True):
        for rec in recs:
            if rec.secure is None:
                continue
            want = wants[rec.step]
            err += float(np.sum((rec.secure - want) ** 2))
            ref += float(np.sum(want**2))
    return err / ref if ref > 0 else None


@dataclass(frozen=True)
class Effort:
    """One agent's control effort per step, ``||u||² dt`` in m²/s³ (cumulate with cumsum).

    Attributes
    ----------
    t_s:
        (T,) step times.
    encrypted:
        (T,) of the secure control the agent reconstructed; 0 on steps without one.
    plaintext:
        (T,) of the plaintext control on the same inputs; 0 on the same steps.
    flown:
        (T,) of the acceleration flown (after the safety filter, fallback included).
    """

    t_s: FloatArray
    encrypted: FloatArray
    plaintext: FloatArray
    flown: FloatArray

    def totals(self) -> dict[str, float]:
        """Sums over the mission, by kind."""
        return {
            "encrypted": float(np.sum(self.encrypted)),
            "plaintext": float(np.sum(self.plaintext)),
            "flown": float(np.sum(self.flown)),
        }


def efforts(
    cfg: Config, steps: list[list[StepRecord]], plain: list[dict[int, FloatArray]]
) -> list[Effort]:
    """Per-step control effort of every agent: encrypted, plaintext and flown."""
    dt = cfg.mission.dt_s

    def power(u: Any) -> float:
        return 0.0 if u is None else float(np.sum(np.asarray(u, dtype=np.float64) ** 2)) * dt

    out = []
    for recs, wants in zip(steps, plain, strict=True):
        out.append(
            Effort(
                t_s=np.array([rec.t_s for rec in recs], dtype=np.float64),
                encrypted=np.array([power(rec.secure) for rec in recs]),
                plaintext=np.array([power(wants.get(rec.step)) for rec in recs]),
                flown=np.array([power(rec.u) for rec in recs]),
            )
        )
    return out


def _used_state(
    states: dict[int, np.ndarray],
    agent: int,
    step: int,
    basis: int,
    timeline: Timeline,
    fallback: Any,
    cfg: Config,
) -> np.ndarray:
    if basis < 0:  # out of the team: a zero its gain does not read
        return np.zeros(4)
    x = states[basis]
    ahead = min(step - basis, cfg.protocol.prediction_steps)
    if ahead == 0:
        return x
    refs = timeline.window(basis, ahead + fallback.horizon + 1)[:, agent, :]
    hi, lo = fallback.predict((x, np.zeros_like(x)), refs, ahead)
    return np.asarray(hi + lo)


def leakage(cfg: Config, steps: int) -> dict[str, dict[str, float]]:
    """Bits per scalar that the worst coalition of t servers learns, by secret."""
    model = cfg.protocol.privacy == "model"
    beaver = model and cfg.protocol.mult == "beaver"
    per_step = cfg.protocol.riccati == "per-step"
    gains = (steps if per_step else 1) if model else 0
    ledger = mission_ledger(
        cfg.protocol.scheme(),
        state_sigma=cfg.protocol.state_sigma,
        steps=steps,
        model_share_ratio=cfg.protocol.share_ratio if model else None,
        mask_ratio=cfg.protocol.mask_ratio if beaver else None,
        gain_computations=gains,
        masked_openings=cold_solves(gains) if per_step else gains,
        separation=cfg.control.separation,
    )
    return ledger.report()


def processes(nodes: dict[str, dict[str, Any]], steps: int) -> dict[str, dict[str, float]]:
    """CPU and peak memory per process, by role: the whole run's CPU (``cpu_s_mean``), the
    setup's (``setup_cpu_s_mean``, before the first step), and the mission's per step
    (``cpu_ms_per_step_mean``: the run's less the setup's, over the steps); ``all`` sums the
    mission's CPU per step over every server and agent process."""
    out: dict[str, dict[str, float]] = {}
    total = 0.0
    for role in ("server", "agent"):
        found = [v for k, v in nodes.items() if k.startswith(f"{role}-") and "cpu_s" in v]
        if not found:
            continue
        cpu = np.array([float(v["cpu_s"]) for v in found])
        setup = np.array([float(v.get("setup_cpu_s", 0.0)) for v in found])
        per_step = (cpu - setup) * 1e3 / steps if steps else np.zeros_like(cpu)
        total += float(per_step.sum())
        out[role] = {
            "count": len(found),
            "cpu_s_mean": float(cpu.mean()),
            "setup_cpu_s_mean": float(setup.mean()),
            "cpu_ms_per_step_mean": float(per_step.mean()),
            "max_rss_mb": max(float(v.get("max_rss_mb", 0.0)) for v in found),
        }
    if out:
        out["all"] = {"cpu_ms_per_step": total}
    return out


def disclosures(cfg: Config, steps: list[list[StepRecord]]) -> dict[str, Any]:
    """What the separation test told each agent on purpose, and what its masked
    openings leak to that agent about its partners' distances.

    Per agent: ``alert_openings`` (masked values ``rho (s - R^2)`` it opened: one per partner
    and lookahead each step it read the test), ``alerts`` (partner-steps it was alerted) and
    ``bearings`` (partner-steps it got a direction). The bound is for one pair over the whole
    mission, assuming the distance never changed (the worst case).
    """
    if not cfg.control.separation:
        return {}
    taus, partners = len(cfg.control.lookahead_s), cfg.mission.agents - 1
    per_agent = {}
    for i, recs in enumerate(steps):
        read = sum(1 for r in recs if r.separation_read)
        per_agent[agent_name(i)] = {
            "alert_openings": read * partners * taus,
            "alerts": sum(len(r.alerts) for r in recs),
            "bearings": sum(len(r.bearings) for r in recs),
        }
    n_steps = max((len(recs) for recs in steps), default=0)
    log_std = cfg.protocol.separation_mask_log_std
    return {
        "per_agent": per_agent,
        "to_whom": "alerts and bearings go only to the two agents of a pair",
        "distance_bits_per_alert_opening": alert_opening_bits(log_std),
        "distance_bits_per_pair_mission": alert_opening_bits(log_std, n_steps * taus),
        "distance_bits_per_bearing": bearing_bits(BEARING_LOG_STD),
    }


@dataclass(frozen=True)
class Flight:
    """The true flight of the team, read from ``trajectories.csv``.

    Attributes
    ----------
    t_s:
        (T,) step times in s.
    pos_m, vel_m_s, accel_m_s2:
        (T, N, 2) positions, velocities and flown accelerations.
    formation_error_m:
        (T, N) ``||p_i - p_i_ref||``; NaN once the agent has left the formation.
    shape_error_m:
        (T, N) the same around the actual centroid with the slots' centroid-relative shape,
        which ignores a common offset of the whole team (:func:`shape_error`).
    airborne:
        (T, N) the agent has not landed after leaving.
    """

    t_s: FloatArray
    pos_m: FloatArray
    vel_m_s: FloatArray
    accel_m_s2: FloatArray
    formation_error_m: FloatArray
    shape_error_m: FloatArray
    airborne: NDArray[np.bool_]

    @property
    def slotted(self) -> NDArray[np.bool_]:
        """(T, N) the agent holds a slot (has joined, has not left)."""
        return ~np.isnan(self.formation_error_m)

    @property
    def team_shape_error_m(self) -> FloatArray:
        """(T,) RMS of the shape error over the slotted agents."""
        return np.asarray(np.sqrt(np.nanmean(self.shape_error_m**2, axis=1)))


def read_flight(cfg: Config, trajectory_csv: Path) -> Flight:
    """The flight in ``trajectory_csv`` (as :func:`write_trajectories` wrote it).

    Raises
    ------
    RunFolderError
        If the file is missing, its header is not :data:`TRAJECTORY_HEADER`, or its rows are
        not numbers for every agent at every step.
    """
    try:
        with open(trajectory_csv, newline="") as f:
            table = list(csv.reader(f))
    except FileNotFoundError:
        raise RunFolderError(trajectory_csv, "missing") from None
    except (OSError, UnicodeDecodeError, csv.Error) as error:
        raise RunFolderError(trajectory_csv, f"not readable as CSV ({error})") from None
    if not table or tuple(table[0]) != TRAJECTORY_HEADER:
        raise RunFolderError(trajectory_csv, f"header is not {','.join(TRAJECTORY_HEADER)}")
    n, width = cfg.mission.agents, len(TRAJECTORY_HEADER)
    try:
        rows = [[float(v) for v in r] for r in table[1:]]
        data = np.array(rows, dtype=np.float64).reshape(-1, n, width)
    except ValueError:
        raise RunFolderError(
            trajectory_csv, f"expected {width} numbers per row, one row per agent and step"
        ) from None
    if not np.all(data[:, :, 1] == np.arange(n)) or not np.all(np.isfinite(data)):
        raise RunFolderError(trajectory_csv, f"rows are not agents 0..{n - 1} at every step")
    t, pos = data[:, 0, 0], data[:, :, 2:4]
    steps = np.rint(t / cfg.mission.dt_s).astype(np.intp)
    timeline = timeline_of(cfg, plan_of(cfg))
    refs = timeline.refs[np.minimum(steps, len(timeline.refs) - 1), :, :2]
    slotted, airborne = in_formation(cfg, len(t)), flying(cfg, len(t))
    return Flight(
        t_s=t,
        pos_m=pos,
        vel_m_s=data[:, :, 4:6],
        accel_m_s2=data[:, :, 6:8],
        formation_error_m=np.where(slotted, np.linalg.norm(pos - refs, axis=2), np.nan),
        shape_error_m=shape_error(pos, refs, slotted),
        airborne=airborne,
    )


def shape_error(pos_m: FloatArray, refs_m: FloatArray, slotted: NDArray[np.bool_]) -> FloatArray:
    """(T, N) each slotted agent's distance from its reference, both around the centroid of
    the slotted agents (NaN for the others)."""
    weight = slotted[:, :, None]
    count = np.maximum(weight.sum(axis=1, keepdims=True), 1)
    centre = (pos_m * weight).sum(axis=1, keepdims=True) / count
    ref_centre = (refs_m * weight).sum(axis=1, keepdims=True) / count
    error = np.linalg.norm(pos_m - centre - (refs_m - ref_centre), axis=2)
    return np.asarray(np.where(slotted, error, np.nan))


def reforming(cfg: Config, fl: Flight) -> list[dict[str, Any]]:
    """Per leave or join of ``mission.events``: the team's shape error before it (its
    largest over :data:`RECOVERY_BASELINE_S`, at least :data:`RECOVERY_FLOOR_M`) and how
    long after it the new team's shape error around its own slots (not the blend the
    references move through, nor a joiner's way in) is back under that level, for
    :data:`RECOVERY_HOLD_S` (None if it never is)."""
    results: list[dict[str, Any]] = []
    plan, team = plan_of(cfg), team_of(cfg)
    steps = np.rint(fl.t_s / cfg.mission.dt_s).astype(np.intp)
    for event in team.events():
        joining = isinstance(event, Join)
        out = team.out(event.step)  # without a slot once it happened
        at_s = event.step * cfg.mission.dt_s
        refs = plan.without(out).agent_refs(fl.t_s)[:, :, :2]
        stay = np.ones(fl.pos_m.shape[:2], dtype=bool)
        stay[:, sorted(out)] = False
        new = np.sqrt(np.nanmean(shape_error(fl.pos_m, refs, stay) ** 2, axis=1))
        shape = np.asarray(fl.team_shape_error_m)
        before = (fl.t_s >= at_s - RECOVERY_BASELINE_S) & (steps < event.step)
        level = max(float(np.max(shape[before])) if before.any() else 0.0, RECOVERY_FLOOR_M)
        results.append(
            {
                "at_s": round(at_s, 6),
                "join" if joining else "leave": event.agent,
                "level_m": level,
                "reformed_s": _back_under(fl.t_s, new, level, at_s),
            }
        )
    return results


def recovery(
    t_s: FloatArray, shape_m: FloatArray, window_s: tuple[float, float] | None
) -> tuple[float | None, float | None]:
    """Pre-failure level and recovery time of the shape error after the failure window.

    The level is the largest team shape error (``shape_m``, (T,) in m) over the
    :data:`RECOVERY_BASELINE_S` before the window starts, at least :data:`RECOVERY_FLOOR_M`.
    The recovery time is measured from the window's end to the first step at which the shape
    error is at or below the level and stays there for :data:`RECOVERY_HOLD_S` (or until the
    run ends); 0 if it never rose above it.

    Returns
    -------
    (level_m, recovery_time_s)
        Both None without a window; the time is None if the shape error is not back under
        the level before the run ends (or the run ends inside the window).
    """
    if window_s is None:
        return None, None
    start, end = window_s
    before = (t_s >= start - RECOVERY_BASELINE_S) & (t_s < start)
    level = max(float(np.max(shape_m[before])) if before.any() else 0.0, RECOVERY_FLOOR_M)
    return level, _back_under(t_s, shape_m, level, end)


def _back_under(
    t_s: FloatArray, error_m: FloatArray, level_m: float, since_s: float
) -> float | None:
    """How long after ``since_s`` ``error_m`` is at or under ``level_m`` and stays there for
    :data:`RECOVERY_HOLD_S` (or until the run ends); None if it never is."""
    under = error_m <= level_m
    eps = 1e-9  # times come from a CSV with four decimals
    for k in np.flatnonzero(t_s >= since_s - eps):
        hold = (t_s >= t_s[k] - eps) & (t_s < t_s[k] + RECOVERY_HOLD_S - eps)
        if under[hold].all():
            return round(float(t_s[k]) - since_s, 6)
    return None


def flight(cfg: Config, trajectory_csv: Path) -> dict[str, Any]:
    """Formation and safety figures from the true states in ``trajectories.csv`` alone.

    Formation and shape error (see :class:`Flight`) are taken over all agents and steps
    outside the communication-failure window; ``recovery_level_m`` and ``recovery_time_s`` are
    :func:`recovery` of the team shape error.
    """
    fl = read_flight(cfg, trajectory_csv)
    t, pos = fl.t_s, fl.pos_m
    window = cfg.mission.failure_window_s
    outside = (
        np.ones(t.shape, dtype=bool) if window is None else ~((t >= window[0]) & (t < window[1]))
    )
    error = _flat(fl.formation_error_m[outside])
    shape = _flat(fl.shape_error_m[outside])
    level, recovery_s = recovery(t, fl.team_shape_error_m, window)
    n = cfg.mission.agents
    up = fl.airborne  # a landed agent is out of the others' way
    pairs = [
        np.where(up[:, i] & up[:, j], np.linalg.norm(pos[:, i] - pos[:, j], axis=1), np.inf)
        for i in range(n)
        for j in range(i + 1, n)
    ]
    min_pair = float(np.min(pairs)) if pairs else None
    clearance = [
        np.linalg.norm(pos - np.array(o.center_m), axis=2) - o.radius_m
        for o in cfg.mission.obstacles
    ]
    min_clearance = float(np.min(clearance)) if clearance else None
    collisions = sum(
        int(
            np.sum(
                np.diff(np.concatenate([[0], d < cfg.control.min_separation_m, [0]]).astype(int))
                == 1
            )
        )
        for d in pairs
    )
    incursions = sum(int(np.sum(c < 0)) for c in clearance)
    plan = plan_of(cfg)
    stay = fl.slotted[-1]
    goals = plan.without(frozenset(np.flatnonzero(~stay).tolist())).agent_refs(
        max(p.duration_s for p in plan.paths)
    )[0, :, :2]
    reached = all(
        np.linalg.norm(pos[-1, g[stay[g]]].mean(axis=0) - goals[g[stay[g]]].mean(axis=0)) < 0.5
        for g in plan.groups()
    )
    return {
        "formation_error_rms_m": float(np.sqrt(np.mean(error**2))),
        "formation_error_max_m": float(np.max(error)),
        "shape_error_rms_m": float(np.sqrt(np.mean(shape**2))),
        "min_pair_distance_m": min_pair,
        "min_obstacle_clearance_m": min_clearance,
        "collisions": collisions + incursions,
        "reached_goal": bool(reached),
        "recovery_level_m": level,
        "recovery_time_s": recovery_s,
        "events": reforming(cfg, fl),
    }


def _flat(values: FloatArray) -> FloatArray:
    """The values that are numbers (the slotted agents' errors)."""
    return np.asarray(values[~np.isnan(values)])


def _percentile(values: list[float], q: float) -> float | None:
    return float(np.percentile(values, q)) if values else None


def compute(cfg: Config, out: Path) -> dict[str, Any]:
    """Every metric of the run in ``out``; also writes ``trajectories.csv``."""
    steps = load_steps(out, cfg.mission.agents)
    trajectory_csv = write_trajectories(out, steps)
    plain = plaintext_controls(cfg, steps)
    nodes = {p.stem: read_json(p) for p in (out / "nodes").glob("*.json")}
    latencies = [r.latency_ms for recs in steps for r in recs if r.secure is not None]
    flown = [[r for r in recs if r.status not in OUT_OF_TEAM] for recs in steps]
    misses = sum(1 for recs in flown for r in recs if r.link_up and r.secure is None)
    n_steps = max((len(recs) for recs in steps), default=0)
    servers = [v for k, v in nodes.items() if k.startswith("server-")]
    mission_bytes = sum(v["bytes_sent"] - v.get("setup_bytes", 0) for v in nodes.values())
    mission_rounds = [v["rounds"] - v.get("setup_rounds", 0) for v in servers]
    faults: dict[str, int] = {}
    for v in nodes.values():
        for key, count in v.get("faults", {}).items():
            faults[key] = faults.get(key, 0) + int(count)
    wrong = sorted({s for v in nodes.values() for s in v.get("wrong_servers", [])})
    reasons = Counter(r.why or "unknown" for recs in flown for r in recs if r.secure is None)
    first_named: dict[str, int] = {}
    left_out: Counter[str] = Counter()
    for recs in steps:
        for r in recs:
            for server in r.wrong:
                name = server_name(server)
                first_named[name] = min(first_named.get(name, r.step), r.step)
            left_out.update(server_name(s) for s in r.left_out)
    flown_metrics = flight(cfg, trajectory_csv)
    for event in flown_metrics["events"]:
        event["secure_fraction"] = secure_around(flown, event["at_s"], cfg.mission.dt_s)
    return {
        "steps": n_steps,
        "agents": cfg.mission.agents,
        "servers": cfg.protocol.servers,
        "privacy": cfg.protocol.privacy,
        "riccati": cfg.protocol.riccati,
        "mult": cfg.protocol.mult,
        "control_nmse": control_nmse(steps, plain),
        "control_effort": {
            agent_name(i): e.totals() for i, e in enumerate(efforts(cfg, steps, plain))
        },
        "step_latency_ms": {
            "p50": _percentile(latencies, 50),
            "p99": _percentile(latencies, 99),
            "max": max(latencies) if latencies else None,
        },
        "secure_steps": len(latencies),
        "secure_steps_from_plan": sum(1 for recs in steps for r in recs if r.status == "plan"),
        "deadline_misses": misses,
        "landed_steps": sum(r.status == "landed" for recs in steps for r in recs),
        "standby_steps": sum(r.status == "standby" for recs in steps for r in recs),
        "rounds_per_step": (
            float(np.mean(mission_rounds)) / n_steps if mission_rounds and n_steps else 0.0
        ),
        "bytes_per_step": mission_bytes / n_steps if n_steps else 0.0,
        "messages_per_step": (
            sum(v.get("messages_sent", 0) for v in nodes.values()) / n_steps if n_steps else 0.0
        ),
        "processes": processes(nodes, n_steps),
        "leakage_bits_per_scalar": leakage(cfg, n_steps),
        "disclosures": disclosures(cfg, steps),
        "faults": faults,
        "servers_flagged": wrong,
        "servers_first_named_at_step": dict(sorted(first_named.items())),
        "servers_left_out_unnamed": dict(sorted(left_out.items())),
        "fallback_reasons": dict(sorted(reasons.items())),
        **flown_metrics,
    }


#: How far either side of a team's change its secure fraction is taken, s.
AROUND_EVENT_S = 5.0


def secure_around(flown: list[list[StepRecord]], at_s: float, dt_s: float) -> float | None:
    """The fraction of the team's agent-steps within :data:`AROUND_EVENT_S` of ``at_s`` that
    flew a secure control (``flown``: each agent's records while in the team)."""
    near = [
        r.secure is not None
        for recs in flown
        for r in recs
        if abs(r.step * dt_s - at_s) <= AROUND_EVENT_S + 1e-9
    ]
    return sum(near) / len(near) if near else None


def write(cfg: Config, out: Path) -> dict[str, Any]:
    """Compute and write ``metrics.json``; returns the metrics."""
    metrics = compute(cfg, out)
    (out / "metrics.json").write_text(json.dumps(metrics, indent=2, sort_keys=True) + "\n")
    return metrics
