"""What an agent and a server send each other every step: the one home of both schemas.

An agent sends each server an :class:`Input` (envelope kind ``input``): its share of its
state relative to the step's origin, a double-double (array ``x``, (2, 4): the high words,
then the low ones), and, with the separation test on, its share of its contribution (``sep``,
(2, size), laid out as :meth:`protocol.separation.Separation.layout` says for the partners
it covers, ``sep_to``, (N,) bool). Each server answers each agent with an :class:`Answer`
(kind ``output``): its share of the agent's plan, D inputs as a double-double (``u``,
(2, 2 D)), the step each agent's state it used is from (``basis``, int64), and, with the
test on, its shares of the agent's separation outputs about the k partners whose
contributions covered it (``sep``, (2, k (T + 2)): ``m`` then the bearings; which partners:
``sep_valid``, (N,) bool) and the agents whose contributions covered everybody (``sep_out``,
(N,) bool). Few arrays per message: each costs its own checks on both sides.

Before the mission an agent also sends each server its shares of its model block
(kind ``model``, :func:`parse_model`), and the servers' round programs exchange
float64 arrays tagged with their program (kind ``round``, a :class:`RoundPart`). The round
topics also carry the servers' heartbeats (:func:`heartbeat`) and a restarted server's
recovery: a :class:`RecoveryRequest`, answered by a :class:`RecoveryAnswer` or a
:class:`RecoveryRefusal`; :func:`round_tag` says which a message is. Nodes greet each other
with a :class:`Greeting` (kind ``hello``).

``arrays()`` writes a message's payload arrays; ``parse`` reads a received payload,
checking every array's presence, dtype and shape (the codec has checked finiteness and
sizes), and returns writable copies.
"""

from __future__ import annotations

from collections.abc import Mapping
from dataclasses import dataclass
from typing import Any

import numpy as np
from numpy.typing import NDArray

from swarmshare.protocol.control import INPUT, STATE
from swarmshare.protocol.errors import WrongType
from swarmshare.protocol.exact import DoubleDouble
from swarmshare.protocol.separation import Contribution, PairShares, Separation
from swarmshare.protocol.wire import Payload, expect_array, expect_meta

FloatArray = NDArray[np.float64]
BoolArray = NDArray[np.bool_]


@dataclass(frozen=True)
class Input:
    """One agent's input to one server for one step, double-doubles as their two words."""

    x: FloatArray  # the state share relative to the step's origin: (2, 4), high then low
    contribution: Contribution | None = None

    @property
    def state(self) -> DoubleDouble:
        """The state share as (high, low)."""
        return self.x[..., 0, :], self.x[..., 1, :]

    def arrays(self) -> dict[str, NDArray[Any]]:
        """The payload arrays."""
        out: dict[str, NDArray[Any]] = {"x": self.x}
        if self.contribution is not None:
            out["sep"] = self.contribution.words
            out["sep_to"] = self.contribution.covers
        return out

    @classmethod
    def parse(
        cls,
        payload: Payload,
        separation: Separation | None,
        *,
        agent: int,
        step: int,
        mission_steps: int,
    ) -> Input:
        """Agent ``agent``'s input for ``step`` (its contribution read only with the test on).

        Raises
        ------
        WireError
            If ``step`` is past the mission's last one, the contribution covers the agent
            itself, or naming the array that is missing or misshapen.
        """
        if step >= mission_steps:
            raise WrongType("step", f"{step} is past the mission's last step {mission_steps - 1}")
        x = np.array(expect_array(payload, "x", shape=(2, STATE)))
        if separation is None:
            return cls(x)
        n = separation.agents
        covers = np.array(expect_array(payload, "sep_to", shape=(n,), dtype=np.bool_))
        if covers[agent]:
            raise WrongType("sep_to", f"covers the sending agent {agent} itself")
        size = separation.size(int(np.count_nonzero(covers)))
        words = np.array(expect_array(payload, "sep", shape=(2, size)))
        return cls(x, Contribution(words, covers))


@dataclass(frozen=True)
class Answer:
    """One server's answer to one agent for one step."""

    u: DoubleDouble  # the plan share, (INPUT * D,) each
    basis: tuple[int, ...]  # per agent, the step of the state share it was computed from
    pairs: PairShares | None = None
    outside: BoolArray | None = None  # agents whose contributions covered everybody

    def arrays(self) -> dict[str, NDArray[Any]]:
        """The payload arrays."""
        out: dict[str, NDArray[Any]] = {
            "u": np.stack(self.u),
            "basis": np.array(self.basis, dtype=np.int64),
        }
        if self.pairs is not None and self.outside is not None:
            p = self.pairs
            out["sep"] = np.stack(
                [
                    np.concatenate([p.m.ravel(), p.bearing.ravel()]),
                    np.concatenate([p.m_lo.ravel(), p.bearing_lo.ravel()]),
                ]
            )
            out["sep_valid"] = p.partners
            out["sep_out"] = self.outside
        return out

    @classmethod
    def parse(
        cls, payload: Payload, *, agents: int, plan_steps: int, separation: Separation | None
    ) -> Answer:
        """A received answer (its separation outputs read only with the test on, and only
        if sent).

        Raises
        ------
        WireError
            Naming the array that is missing or has the wrong dtype or shape.
        """
        n = agents
        u = np.array(expect_array(payload, "u", shape=(2, INPUT * plan_steps)))
        basis = expect_array(payload, "basis", shape=(n,), dtype=np.int64)
        pairs = outside = None
        if separation is not None and "sep" in payload.arrays:
            partners = np.array(expect_array(payload, "sep_valid", shape=(n,), dtype=np.bool_))
            k, taus = int(np.count_nonzero(partners)), separation.taus
            sep = np.array(expect_array(payload, "sep", shape=(2, separation.output_size(k))))
            m, bearing = sep[:, : k * taus], sep[:, k * taus :]
            pairs = PairShares(
                m[0].reshape(k, taus),
                m[1].reshape(k, taus),
                bearing[0].reshape(k, 2),
                bearing[1].reshape(k, 2),
                partners,
            )
            outside = np.array(expect_array(payload, "sep_out", shape=(n,), dtype=np.bool_))
        return cls((u[0], u[1]), tuple(basis.tolist()), pairs, outside)


#: The model arrays every agent sends (its block of the joint dynamics), and those the
#: mission owner adds (the joint weights).
MODEL_BLOCK = ("a", "b")
MODEL_WEIGHTS = ("q", "r", "pf")


def parse_model(payload: Payload, *, agents: int, owner: bool) -> dict[str, DoubleDouble]:
    """An agent's model shares, double-doubles (each array ``k`` with its low part
    ``k.lo``): A_i (4, 4) and B_i (4, 2); the owner's also Q, R and P_f of the joint model
    (``agents`` agents).

    Raises
    ------
    WireError
        If an array is missing or misshapen.
    """
    n4, n2 = STATE * agents, INPUT * agents
    shapes = {
        "a": (STATE, STATE),
        "b": (STATE, INPUT),
        "q": (n4, n4),
        "r": (n2, n2),
        "pf": (n4, n4),
    }
    names = MODEL_BLOCK + MODEL_WEIGHTS if owner else MODEL_BLOCK
    return {
        k: (
            np.array(expect_array(payload, k, shape=shapes[k])),
            np.array(expect_array(payload, k + ".lo", shape=shapes[k])),
        )
        for k in names
    }


#: The tag of a server's heartbeat on the round topics: a sealed message with nothing in it.
HEARTBEAT = "heartbeat"


@dataclass(frozen=True)
class RoundPart:
    """What one server sends another in one round of a round program (tagged with the
    program: ``protocol.rounds``), or, with ``request``, its request that the other send its
    part of that round again (no arrays)."""

    tag: str
    arrays: dict[str, FloatArray]
    request: bool = False

    def payload(self) -> Payload:
        """The payload."""
        meta: dict[str, Any] = {"tag": self.tag}
        if self.request:
            meta["request"] = True
        return Payload(arrays=dict(self.arrays), meta=meta)

    @classmethod
    def parse(cls, payload: Payload) -> RoundPart:
        """A received round part (every array float64).

        Raises
        ------
        WireError
            If the tag is missing or not text, or an array is not float64.
        """
        tag = expect_meta(payload, "tag", str)
        for name, array in payload.arrays.items():
            if array.dtype != np.float64:
                raise WrongType(
                    f"arrays.{name}.dtype", f"round arrays are <f8, got {array.dtype.str}"
                )
        return cls(tag, dict(payload.arrays), payload.meta.get("request") is True)


def heartbeat() -> Payload:
    """A server's heartbeat (:data:`HEARTBEAT`)."""
    return Payload(meta={"tag": HEARTBEAT})


def round_tag(payload: Payload) -> str | None:
    """The tag of a message on the round topics, which says how to read it (a round part,
    a heartbeat, a recovery message), or None if it has none."""
    tag = payload.meta.get("tag")
    return tag if isinstance(tag, str) else None


@dataclass(frozen=True)
class Greeting:
    """A node's greeting (envelope kind ``hello``): opening it confirms its sender's session;
    one that asks is answered with one that does not, which confirms the other way."""

    ask: bool

    def payload(self) -> Payload:
        """The payload."""
        return Payload(meta={"ask": self.ask})

    @classmethod
    def parse(cls, payload: Payload) -> Greeting:
        """A received greeting (anything but ``ask = true`` asks for nothing)."""
        return cls(payload.meta.get("ask") is True)


#: The round tags of the recovery messages.
RECOVERY_REQUEST, RECOVERY_ANSWER, RECOVERY_REFUSED = (
    "recover_request",
    "recover_answer",
    "recover_refused",
)
RECOVERY_TAGS = frozenset({RECOVERY_REQUEST, RECOVERY_ANSWER, RECOVERY_REFUSED})
_WORDS = ("hi", "mid", "lo")


@dataclass(frozen=True)
class RecoveryRequest:
    """A restarted server asks ``helpers`` for its shares of ``items`` (the envelope's step
    is the request's nonce)."""

    helpers: tuple[int, ...]
    items: tuple[str, ...]

    def payload(self) -> Payload:
        return Payload(
            arrays={"helpers": np.array(self.helpers, dtype=np.int64)},
            meta={"tag": RECOVERY_REQUEST, "items": " ".join(self.items)},
        )

    @classmethod
    def parse(cls, payload: Payload) -> RecoveryRequest:
        """Raises WireError if the helpers or the items are missing or malformed."""
        helpers = expect_array(payload, "helpers", shape=(None,), dtype=np.int64)
        items = expect_meta(payload, "items", str).split(" ")
        return cls(tuple(int(h) for h in helpers), tuple(items))


@dataclass(frozen=True)
class RecoveryAnswer:
    """A helper's answer: each item's masked share in three words (hi, mid, lo)."""

    shares: dict[str, tuple[FloatArray, FloatArray, FloatArray]]

    def payload(self) -> Payload:
        arrays = {
            f"{item}.{name}": word
            for item, words in self.shares.items()
            for name, word in zip(_WORDS, words, strict=True)
        }
        return Payload(arrays=arrays, meta={"tag": RECOVERY_ANSWER})

    @classmethod
    def parse(cls, payload: Payload, shapes: Mapping[str, tuple[int, ...]]) -> RecoveryAnswer:
        """The answer for the items of ``shapes``. Raises WireError naming a missing or
        misshapen word."""

        def word(item: str, name: str) -> FloatArray:
            return np.array(expect_array(payload, f"{item}.{name}", shape=shapes[item]))

        return cls(
            {item: (word(item, "hi"), word(item, "mid"), word(item, "lo")) for item in shapes}
        )


@dataclass(frozen=True)
class RecoveryRefusal:
    """A helper cannot give a share, and says why."""

    reason: str

    def payload(self) -> Payload:
        return Payload(meta={"tag": RECOVERY_REFUSED, "reason": self.reason})

    @classmethod
    def parse(cls, payload: Payload) -> RecoveryRefusal:
        reason = payload.meta.get("reason")
        return cls(reason if isinstance(reason, str) else "?")
