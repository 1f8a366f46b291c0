"""What nodes tell about themselves besides the protocol: an agent's step records and its
public progress, and a server's recorded input shares.

An agent writes a :class:`StepRecord` for every step it flies, one JSON line of
``nodes/<agent>.steps.jsonl`` (its true state among them, for evaluation only: nothing here is
sent to a server); the evaluation, the report, the live view and a rejoining agent read them
back with :meth:`StepRecord.parse`, the one reader of the format. Every step it also publishes
its :class:`Progress` on its public status topic (no state: what flew, how often, who was
named), which ``swarmshare view`` shows. A server in ``files.record_inputs`` saves every
input share it received (:func:`write_inputs`), which the collusion analysis reads back
(:func:`read_inputs`).
"""

from __future__ import annotations

import json
from collections.abc import Mapping
from dataclasses import dataclass
from pathlib import Path
from typing import Any, Final, Literal

import numpy as np
from numpy.typing import NDArray

from swarmshare.protocol.control import INPUT, STATE
from swarmshare.protocol.messages import Input
from swarmshare.protocol.parties import AGENT_BASE, agent_name, party_of
from swarmshare.protocol.separation import Separation

FloatArray = NDArray[np.float64]

Status = Literal["secure", "plan", "fallback", "offline", "standby", "landed"]
#: What an agent flew at a step (:attr:`StepRecord.status`).
STATUSES: Final[tuple[Status, ...]] = (
    "secure",
    "plan",
    "fallback",
    "offline",
    "standby",
    "landed",
)
#: What an agent out of the team does: waits to join, or stands where it landed.
OUT_OF_TEAM: Final[tuple[Status, ...]] = ("standby", "landed")
#: :attr:`StepRecord.why` of a step before the agent joined the team (it holds at its spot).
STANDBY: Final = "standby"
#: :attr:`StepRecord.why` of a step after the agent left the team and landed.
LANDED: Final = "landed"
#: Fields every record carries; the rest were added later and default when absent.
REQUIRED: Final = ("step", "t_s", "x", "u", "secure", "basis", "latency_ms", "link_up")


@dataclass(frozen=True, eq=False)
class StepRecord:
    """One step of one agent.

    Attributes
    ----------
    step, t_s:
        The step and its mission time.
    x:
        (4,) the true state the step started from (evaluation only).
    u:
        (2,) the acceleration flown (after the safety filter, fallback included).
    secure:
        (2,) the secure control reconstructed for this step, or None if none flew.
    basis:
        Per agent, the step whose input the servers used (None with no secure control).
    wrong, left_out:
        Servers named for inconsistent shares; servers left out with nobody named.
    shares:
        How many servers' answers were decoded.
    alerts, bearings, held_bearings:
        Partners the separation test alerted on, partners with a bearing read, partners
        whose last bearing was held (the test unreadable this step).
    separation_read:
        The separation outputs were read this step.
    ahead:
        The secure control is the plan of answers this many steps late (0: this step's).
    why:
        Why no secure control flew (None when one did).
    latency_ms:
        From sending the input to deciding.
    link_up:
        The agent's link to the servers was up.
    safety:
        What the safety filter did (``"secure"``: passed unchanged).
    agent_down:
        A step the agent was down for, filled in by it when it rejoined (held, braking).
    """

    step: int
    t_s: float
    x: FloatArray
    u: FloatArray
    secure: FloatArray | None
    basis: tuple[int, ...] | None
    latency_ms: float
    link_up: bool
    wrong: tuple[int, ...] = ()
    left_out: tuple[int, ...] = ()
    shares: int = 0
    alerts: tuple[int, ...] = ()
    bearings: tuple[int, ...] = ()
    separation_read: bool = False
    held_bearings: tuple[int, ...] = ()
    ahead: int = 0
    why: str | None = None
    safety: str = ""
    agent_down: bool = False

    @property
    def status(self) -> Status:
        """What flew: this step's secure control, a secure plan made for it earlier, the
        local fallback with the link up (no answer in time), or offline; or nothing, the
        agent having left and landed; or its local hold at its spot, waiting to join."""
        if self.secure is not None:
            return "plan" if self.ahead else "secure"
        if self.why == LANDED:
            return "landed"
        if self.why == STANDBY:
            return "standby"
        return "fallback" if self.link_up else "offline"

    def to_json(self) -> dict[str, Any]:
        """The record as a JSON object (``agent_down`` only when set)."""
        out: dict[str, Any] = {
            "step": self.step,
            "t_s": self.t_s,
            "x": self.x.tolist(),
            "u": self.u.tolist(),
            "secure": None if self.secure is None else self.secure.tolist(),
            "basis": None if self.basis is None else list(self.basis),
            "wrong": list(self.wrong),
            "left_out": list(self.left_out),
            "shares": self.shares,
            "alerts": list(self.alerts),
            "bearings": list(self.bearings),
            "separation_read": self.separation_read,
            "held_bearings": list(self.held_bearings),
            "ahead": self.ahead,
            "why": self.why,
            "latency_ms": self.latency_ms,
            "link_up": self.link_up,
            "safety": self.safety,
        }
        if self.agent_down:
            out["agent_down"] = True
        return out

    def line(self) -> str:
        """The record as one line of ``steps.jsonl`` (newline included)."""
        return json.dumps(self.to_json()) + "\n"

    @classmethod
    def parse(cls, obj: object, agents: int) -> StepRecord:
        """A record read back from JSON, for a team of ``agents``.

        Raises
        ------
        ValueError
            Naming the field that is missing or of the wrong kind.
        """
        if not isinstance(obj, dict):
            raise ValueError("not a JSON object")
        missing = [name for name in REQUIRED if name not in obj]
        if missing:
            raise ValueError(f"lacks {', '.join(missing)}")
        step = _count(obj, "step")
        secure = None if obj["secure"] is None else _numbers(obj, "secure", INPUT)
        basis = None if obj["basis"] is None else _basis(obj, agents)
        if secure is not None and basis is None:
            raise ValueError("a secure control needs the basis it was computed from")
        ahead = _count(obj, "ahead", 0)  # absent from runs made before plans
        if ahead > step:
            raise ValueError(f"ahead is not a step count in [0, step], got {ahead}")
        why = obj.get("why")
        if why is not None and not isinstance(why, str):
            raise ValueError(f"why is not text or null, got {why!r}")
        return cls(
            step=step,
            t_s=_number(obj, "t_s"),
            x=_numbers(obj, "x", STATE),
            u=_numbers(obj, "u", INPUT),
            secure=secure,
            basis=basis,
            latency_ms=_number(obj, "latency_ms"),
            link_up=_flag(obj, "link_up"),
            wrong=_indices(obj, "wrong"),
            left_out=_indices(obj, "left_out"),
            shares=_count(obj, "shares", 0),
            alerts=_indices(obj, "alerts"),
            bearings=_indices(obj, "bearings"),
            separation_read=_flag(obj, "separation_read", False),
            held_bearings=_indices(obj, "held_bearings"),
            ahead=ahead,
            why=why,
            safety=_text(obj, "safety"),
            agent_down=_flag(obj, "agent_down", False),
        )


@dataclass(frozen=True)
class Progress:
    """An agent's public progress after a step (its status topic: anyone who reaches the
    router may read it, or write to it, so a reader trusts nothing in it).

    Attributes
    ----------
    agent, step, steps:
        The agent's index, the step just flown, and the mission's steps.
    status:
        What flew at that step.
    latency_ms:
        That step's latency (None when not known).
    counts:
        Steps flown so far, by status.
    named:
        Servers the agent has named for inconsistent shares so far.
    """

    agent: int
    step: int
    steps: int
    status: Status
    latency_ms: float | None
    counts: dict[Status, int]
    named: tuple[int, ...]

    def encode(self) -> bytes:
        """The status topic's JSON."""
        return json.dumps(
            {
                "node": agent_name(self.agent),
                "step": self.step,
                "steps": self.steps,
                "latency_ms": None if self.latency_ms is None else round(self.latency_ms, 2),
                "status": self.status,
                "counts": {name: self.counts.get(name, 0) for name in STATUSES},
                "named": list(self.named),
            }
        ).encode()

    @classmethod
    def parse(cls, data: bytes, agents: int) -> Progress:
        """An agent's progress read from its status topic, for a team of ``agents``.

        Raises
        ------
        ValueError
            Naming what is wrong: not JSON, not an agent of the team, a field of the wrong
            kind.
        """
        try:
            obj = json.loads(data)
        except (ValueError, UnicodeDecodeError) as error:
            raise ValueError(f"not JSON ({error})") from None
        if not isinstance(obj, dict):
            raise ValueError("not a JSON object")
        node = obj.get("node")
        try:
            party = party_of(node) if isinstance(node, str) else -1
        except ValueError:
            party = -1
        if not AGENT_BASE <= party < AGENT_BASE + agents:
            raise ValueError(f"node is not an agent of the team, got {node!r}")
        status = obj.get("status", "offline")
        if status not in STATUSES:
            raise ValueError(f"status is not one of {', '.join(STATUSES)}, got {status!r}")
        latency = obj.get("latency_ms")
        counts = obj.get("counts", {})
        if not isinstance(counts, dict) or not all(
            name in STATUSES and type(v) is int and v >= 0 for name, v in counts.items()
        ):
            raise ValueError("counts is not a count per status")
        return cls(
            agent=party - AGENT_BASE,
            step=_count(obj, "step"),
            steps=_count(obj, "steps", 0),
            status=status,
            latency_ms=None if latency is None else _number(obj, "latency_ms"),
            counts=counts,
            named=_indices(obj, "named"),
        )


def _number(obj: dict[str, Any], name: str) -> float:
    value = obj[name]
    if isinstance(value, bool) or not isinstance(value, int | float):
        raise ValueError(f"{name} is not a number, got {value!r}")
    return float(value)


def _numbers(obj: dict[str, Any], name: str, size: int) -> FloatArray:
    value = obj[name]
    if not (
        isinstance(value, list)
        and len(value) == size
        and all(isinstance(v, int | float) and not isinstance(v, bool) for v in value)
    ):
        raise ValueError(f"{name} is not a list of {size} numbers")
    return np.array(value, dtype=np.float64)


def _count(obj: dict[str, Any], name: str, default: int | None = None) -> int:
    value = obj.get(name, default)
    if type(value) is not int or value < 0:
        raise ValueError(f"{name} is not a count, got {value!r}")
    return value


def _basis(obj: dict[str, Any], agents: int) -> tuple[int, ...]:
    """Per agent, the step the servers used, or -1 for an agent out of the team."""
    value = obj["basis"]
    if not (
        isinstance(value, list)
        and len(value) == agents
        and all(type(v) is int and v >= -1 for v in value)
    ):
        raise ValueError(
            f"basis is not a list of {agents} steps (non-negative, or -1 for an agent that "
            "has left)"
        )
    return tuple(value)


def _indices(obj: dict[str, Any], name: str) -> tuple[int, ...]:
    value = obj.get(name, [])
    if not (isinstance(value, list) and all(type(v) is int and v >= 0 for v in value)):
        raise ValueError(f"{name} is not a list of non-negative integers")
    return tuple(value)


def _flag(obj: dict[str, Any], name: str, default: bool | None = None) -> bool:
    value = obj.get(name, default)
    if not isinstance(value, bool):
        raise ValueError(f"{name} is not true or false, got {value!r}")
    return value


def _text(obj: dict[str, Any], name: str) -> str:
    value = obj.get(name, "")
    if not isinstance(value, str):
        raise ValueError(f"{name} is not text, got {value!r}")
    return value


@dataclass(frozen=True)
class RecordedInputs:
    """The K input shares a server recorded, stacked: ``x`` (K, 2, 4), both words of each
    state share, and with the separation test on ``sq`` (K, 2, T), both words of each
    contribution's own part ``||p + tau v - anchor||^2``."""

    x: FloatArray
    sq: FloatArray | None

    @property
    def state(self) -> tuple[FloatArray, FloatArray]:
        """The state shares as (high, low), (K, 4) each."""
        return self.x[:, 0], self.x[:, 1]


def write_inputs(
    path: Path, recorded: Mapping[tuple[int, int], Input], separation: Separation | None
) -> Path:
    """Save a server's received input shares, by (agent, step), as the ``.npz`` file
    ``path``: ``agent`` and ``step`` (K,) int64, ``x`` and, with the separation test on,
    ``sq`` stacked over the K inputs (see :class:`RecordedInputs`)."""
    path.parent.mkdir(parents=True, exist_ok=True)
    keys = sorted(recorded)
    arrays: dict[str, Any] = {
        "agent": np.array([a for a, _ in keys], dtype=np.int64),
        "step": np.array([k for _, k in keys], dtype=np.int64),
        "x": np.array([recorded[key].x for key in keys], dtype=np.float64).reshape(-1, 2, STATE),
    }
    parts = [recorded[key].contribution for key in keys]
    if separation is not None and keys and all(c is not None for c in parts):
        arrays["sq"] = np.stack(
            [separation.part(c.words, "sq", c.partners) for c in parts if c is not None]
        )
    np.savez(path, **arrays)
    return path


def read_inputs(path: Path) -> tuple[list[tuple[int, int]], RecordedInputs]:
    """What :func:`write_inputs` saved: the (agent, step) of each input, and the K inputs
    stacked.

    Raises
    ------
    FileNotFoundError
        If there is no such file.
    ValueError
        If it is not such a file.
    """
    try:
        with np.load(path, allow_pickle=False) as data:
            arrays = {name: data[name] for name in data.files}
        keys = list(zip(arrays["agent"].tolist(), arrays["step"].tolist(), strict=True))
        return keys, RecordedInputs(arrays["x"], arrays.get("sq"))
    except FileNotFoundError:
        raise
    except (OSError, ValueError, KeyError) as error:
        raise ValueError(f"not a server's recorded inputs ({error})") from None
