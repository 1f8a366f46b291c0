"""An in-memory network of n servers for tests, the demo and the core benchmark.

:class:`Bus` runs one :class:`~protocol.rounds.Machine` per server in a single process and
delivers their messages with optional reordering, loss and duplication (h11's
``ConnectionPair``). Time is simulated: each delivery advances a clock by ``latency_s``, and
when nothing is in flight the clock jumps by the machines' resend interval, so requests for
lost messages go out and timeouts fire without anyone sleeping.
"""

from __future__ import annotations

from collections.abc import Callable
from dataclasses import dataclass, field
from typing import Any

import numpy as np

from swarmshare.protocol.arithmetic import Context
from swarmshare.protocol.control import (
    INPUT,
    MODEL_FIELDS,
    Formation,
    Scales,
    SharedModel,
    cold_step,
    formation_model,
    origin,
    output_shares,
    plan_matrix,
    secure_plan_gains,
    share_model,
)
from swarmshare.protocol.dealing import deal_zero
from swarmshare.protocol.decoding import EXACT, decode_output
from swarmshare.protocol.errors import LocalError, SchemeError
from swarmshare.protocol.exact import DoubleDouble, share_dd
from swarmshare.protocol.multiplication import generate_triples
from swarmshare.protocol.rng import SeededGaussian
from swarmshare.protocol.rounds import (
    Failed,
    Finished,
    Machine,
    Output,
    Program,
    Request,
    RoundMessage,
)
from swarmshare.protocol.settings import Settings, gain_triple_shapes, zero_mask_scale
from swarmshare.protocol.sharing import Scheme, default_points


@dataclass
class Faults:
    """Network misbehaviour applied by the bus, drawn from a seeded generator."""

    reorder: bool = False
    drop: float = 0.0
    duplicate: float = 0.0
    seed: int = 0


@dataclass
class Stats:
    """What crossed the bus."""

    messages: int = 0
    bytes: int = 0
    requests: int = 0  # retransmission requests delivered
    rounds: dict[int, int] = field(default_factory=dict)  # of each server's last program
    anomalies: list[Any] = field(default_factory=list)


class Bus:
    """Deliver messages among ``machines``; ``down`` servers neither send nor receive."""

    #: Simulated time one delivery takes, unless given.
    LATENCY_S = 1e-4

    def __init__(
        self,
        machines: list[Machine],
        *,
        faults: Faults | None = None,
        latency_s: float | None = None,
        down: frozenset[int] = frozenset(),
    ) -> None:
        self.machines = machines
        self.faults = faults or Faults()
        self.latency_s = self.LATENCY_S if latency_s is None else latency_s
        self.down = down
        self.now = 0.0
        self.stats = Stats()
        self._rng = np.random.default_rng(self.faults.seed)
        self._queue: list[RoundMessage | Request] = []
        self._failed: list[Failed] = []

    def run(
        self, tag: str, step: int, programs: Callable[[int], Program], *, max_time_s: float = 60.0
    ) -> dict[int, Any]:
        """Start ``programs(party)`` on every live server and run until all have finished.

        Returns each live server's result.

        Raises
        ------
        LocalError
            A program failed (once every program has finished or failed, so each server
            has reached its verdict; the first failure is chained), or time ran out.
        """
        live = [m for m in self.machines if m.party not in self.down]
        results: dict[int, Any] = {}
        self._failed = []
        for machine in live:
            self._absorb(machine.start(tag, step, programs(machine.party), now=self.now), results)
        deadline = self.now + max_time_s
        while len(results) + len(self._failed) < len(live):
            if self.now > deadline:
                raise LocalError(f"{tag}/{step}: simulation ran out of time")
            if self._queue:
                self._deliver_one(results)
            else:
                self.now += self.machines[0].resend_after_s
                for machine in live:
                    self._absorb(machine.poll(now=self.now), results)
        if self._failed:
            first = self._failed[0]
            raise LocalError(f"{first.tag}/{first.step} failed: {first.error}") from first.error
        return results

    def _deliver_one(self, results: dict[int, Any]) -> None:
        index = int(self._rng.integers(len(self._queue))) if self.faults.reorder else 0
        msg = self._queue.pop(index)
        self.now += self.latency_s
        if msg.recipient in self.down or self._rng.random() < self.faults.drop:
            return
        machine = self.machines[msg.recipient]
        if isinstance(msg, Request):
            self.stats.requests += 1
            self._absorb(machine.resend(msg), results)
            return
        copies = 2 if self._rng.random() < self.faults.duplicate else 1
        for _ in range(copies):
            self._absorb(machine.receive(msg, now=self.now), results)

    def _absorb(self, out: Output, results: dict[int, Any]) -> None:
        for msg in out.messages:
            self.stats.messages += 1
            self.stats.bytes += sum(np.asarray(a).nbytes for a in msg.arrays.values())
        self._queue.extend(out.messages)
        self._queue.extend(out.requests)
        for event in out.events:
            if isinstance(event, Finished):
                results[event.party] = event.result
                self.stats.rounds[event.party] = event.rounds
            elif isinstance(event, Failed):
                self._failed.append(event)
            else:
                self.stats.anomalies.append(event)


Tamper = Callable[[int, np.ndarray], np.ndarray]


class EncryptedLQR:
    """The encrypted controller on n in-memory servers, with the agents' side built in.

    The mission owner and the agents share the model (``model`` privacy); the servers make
    their triples, compute the gains on shares, and each step turn the agents' state shares
    into output shares that the agents reconstruct robustly. ``tamper`` maps a server id to
    a function that corrupts its output shares (Byzantine servers).
    """

    def __init__(
        self,
        formation: Formation,
        settings: Settings,
        *,
        seed: int = 0,
        faults: Faults | None = None,
        tamper: dict[int, Tamper] | None = None,
    ) -> None:
        self.formation = formation
        self.settings = settings
        self.scheme = Scheme(default_points(settings.servers), settings.threshold)
        self.model = formation_model(formation)
        self.scales = settings.scales or Scales.nominal(formation)
        self.tamper = tamper or {}
        self._owner_rng = SeededGaussian(seed)
        n = settings.servers
        self.contexts = [
            Context(j, self.scheme, SeededGaussian(seed * 1000 + 17 + j), settings.noise)
            for j in range(n)
        ]
        # the bus delivers one message per latency_s, so an all-to-all round of n servers
        # takes n^2 of them: the deadline grows with it (25 servers: 62 ms of simulated time)
        timeout = max(0.05, 4 * n * n * Bus.LATENCY_S)
        self.bus = Bus([Machine(j, n, round_timeout_s=timeout) for j in range(n)], faults=faults)
        self.public_gain = (
            plan_matrix(self.model, formation.horizon, formation.plan_steps)
            if settings.privacy == "state"
            else None
        )
        self._model_shares = self._share_model() if settings.privacy == "model" else None
        self._gain_shares: dict[int, DoubleDouble] | None = None
        #: The per-step schedule's last cold solve's inverse shares (see compute_gains).
        self._inverses: dict[int, DoubleDouble] = {}
        self.steps = 0
        self.wrong_servers: set[int] = set()

    def _share_model(self) -> list[SharedModel]:
        parts = share_model(
            {name: getattr(self.model, name) for name in MODEL_FIELDS},
            self.scheme,
            self._owner_rng,
            self.scales,
            self.settings.noise.share_ratio,
        )
        return [
            SharedModel(*((parts[k][0][j], parts[k][1][j]) for k in MODEL_FIELDS))
            for j in range(self.settings.servers)
        ]

    def pregenerate_triples(self) -> int:
        """Fill every server's triple store for one gain computation; returns the count."""
        if self.settings.mult != "beaver" or self._model_shares is None:
            return 0
        shapes = gain_triple_shapes(self.formation, self.settings.noise, self.scales)
        made = self.bus.run(
            "triples", self.steps, lambda j: generate_triples(self.contexts[j], list(shapes))
        )
        for j, triples in made.items():
            self.contexts[j].triples.extend(triples)
        return len(shapes)

    def compute_gains(self) -> None:
        """Compute the gains on shares (``model`` privacy)."""
        if self._model_shares is None:
            return
        shares = self._model_shares
        s = self.settings
        per_step = s.riccati == "per-step"
        inverses = self._inverses if per_step and cold_step(self.steps) != self.steps else {}
        computed = self.bus.run(
            "gains",
            self.steps,
            lambda j: secure_plan_gains(
                self.contexts[j],
                s.mult,
                shares[j],
                self.formation.horizon,
                self.formation.plan_steps,
                self.scales,
                inverses.get(j),
            ),
        )
        self._gain_shares = {j: got.plan for j, got in computed.items()}
        if per_step and not inverses:
            self._inverses = {j: got.inverse for j, got in computed.items()}

    @property
    def gain_shares(self) -> dict[int, DoubleDouble]:
        """Every server's share of the plan gain (``model`` privacy, once computed)."""
        if self._gain_shares is None:
            raise SchemeError("gains have not been computed")
        return self._gain_shares

    def step(self, x0: np.ndarray, refs: np.ndarray) -> np.ndarray:
        """One control step: agents share ``x0``, servers answer, agents reconstruct u_0
        (with ``plan_steps`` D > 1, the plan ``[u_0; ...; u_{D-1}]``, see
        :func:`protocol.control.plan_matrix`).

        Parameters
        ----------
        x0:
            Joint state (4N,).
        refs:
            References r_0..r_{Np+D-1}, shape (Np + D, 4N) (public).
        """
        s = self.settings
        if s.privacy == "model" and (s.riccati == "per-step" or self._gain_shares is None):
            self.compute_gains()
        shift = origin(refs[0])
        x_hi, x_lo = share_dd(x0 - shift, self.scheme, self._owner_rng, sigma=s.state_sigma)
        refs = refs - shift[None, :]
        degree = s.threshold if s.privacy == "state" else 2 * s.threshold
        masks = self._zero_masks(degree)
        outputs: dict[int, tuple[np.ndarray, np.ndarray]] = {}
        for j in range(s.servers):
            if j in self.bus.down:
                continue
            hi, lo = output_shares(self._gain(j), (x_hi[j], x_lo[j]), refs, zero_mask=masks[j])
            outputs[j] = (self.tamper[j](self.steps, hi), lo) if j in self.tamper else (hi, lo)
        decoded = decode_output(outputs, self.scheme, degree=degree, bound=EXACT)
        self.wrong_servers.update(decoded.wrong)
        self.steps += 1
        return decoded.value

    def _gain(self, j: int) -> np.ndarray | DoubleDouble:
        """G itself (``state``) or server j's share of it (``model``)."""
        if self._gain_shares is not None:
            return self._gain_shares[j]
        if self.public_gain is None:
            raise SchemeError("gains have not been computed")
        return self.public_gain

    def _zero_masks(self, degree: int) -> dict[int, DoubleDouble | None]:
        if degree == self.settings.threshold:
            return dict.fromkeys(range(self.settings.servers))
        n_out = INPUT * self.formation.agents * self.formation.plan_steps
        scale = zero_mask_scale(self.settings, self.scales)
        return self.bus.run(
            "zero",
            self.steps,
            lambda j: deal_zero(self.contexts[j], (n_out,), degree=degree, scale=scale),
        )
