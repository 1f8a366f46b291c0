"""Protocol choices, and what follows from them before any server starts: the size of the
zero masks, the triples one gain computation consumes, and the shares a server holds for
the whole mission (:class:`Items`)."""

from __future__ import annotations

from dataclasses import dataclass, field
from functools import lru_cache
from typing import Literal, get_args

import numpy as np

from swarmshare.protocol.arithmetic import Context, Noise
from swarmshare.protocol.control import (
    INPUT,
    STATE,
    Formation,
    Scales,
    SharedModel,
    formation_model,
    secure_plan_gains,
)
from swarmshare.protocol.dealing import zero_parts, zero_spread
from swarmshare.protocol.errors import LocalError, SchemeError
from swarmshare.protocol.exact import exact_zero_weights
from swarmshare.protocol.rng import SeededGaussian
from swarmshare.protocol.rounds import Finished, Machine
from swarmshare.protocol.sharing import Scheme
from swarmshare.protocol.wire import decimal

#: Steps of zero masks dealt per round program (a block).
MASK_BLOCK = 64

#: What is secret: the states only (the model and gains public) or the model too.
Privacy = Literal["state", "model"]
#: When the gains are computed on shares: once at setup, or every step.
Riccati = Literal["cached", "per-step"]
#: How shares are multiplied.
Mult = Literal["beaver", "reshare"]
PRIVACY: tuple[Privacy, ...] = get_args(Privacy)
RICCATI: tuple[Riccati, ...] = get_args(Riccati)
MULT: tuple[Mult, ...] = get_args(Mult)


@dataclass(frozen=True)
class Settings:
    """Protocol choices: how the servers compute (the services' config maps onto these; the
    in-memory :class:`~protocol.simulation.EncryptedLQR` takes them too)."""

    privacy: Privacy = "model"
    riccati: Riccati = "cached"
    mult: Mult = "beaver"
    servers: int = 13
    threshold: int = 4
    state_sigma: float = 1000.0
    noise: Noise = field(default_factory=Noise)
    scales: Scales | None = None  # None: the nominal scales of the formation

    def __post_init__(self) -> None:
        choices: tuple[tuple[str, str, tuple[str, ...]], ...] = (
            ("privacy", self.privacy, PRIVACY),
            ("riccati", self.riccati, RICCATI),
            ("mult", self.mult, MULT),
        )
        for name, value, allowed in choices:
            if value not in allowed:
                raise SchemeError(f"{name} must be one of {allowed}, got {value!r}")


#: The most, in bits, that the shares of an output may outsize the value they carry
#: (:func:`precision_margin`). Double-double shares hold ~2^-106 of themselves and the value
#: is what is left after they cancel. Measured on the controls (state privacy, state noise
#: 1000): NMSE 1.5e-18 at a margin of 66 bits (64 servers, t = 15), 8e-17 at 68, 1e-5 at
#: 85, about 2^(2 margin - 187), so 70 keeps them near 1e-14 against the 1e-12 budget. The
#: separation test's degree-2t outputs: every alert and bearing right at 70 (64 servers,
#: t = 8), alerts wrong at 85 (t = 10).
PRECISION_BITS = 70.0
#: Model privacy computes the gains on shares (double-double, products of degree 2t), which
#: loses more with t than the margin says. The controls' largest deviation from the
#: plaintext, measured in memory: 1.4e-14 m/s^2 at t = 4 to 6 (13, 16 and 25 servers, both
#: multiplications), 3.6e-14 at t = 5 on 64 servers (both), 1.8e-14 at t = 8 on 18 servers
#: and 1.2e-8 on 25 (re-sharing), 3.6e-4 at t = 11 on 25; with Beaver triples at t = 8 on
#: 25 servers the openings no longer decode at 2^-72 of their terms. (In float64 the NMSE
#: was 2e-10 at t = 6 with Beaver triples and 9e2 at t = 8.)
MODEL_THRESHOLD = 5


def precision_margin(points: tuple[float, ...], degree: int, sigma: float) -> float:
    """How far, in bits (log2), shares of a degree-``degree`` output outsize the value: the
    zero weights over every point times each share's size, ``sigma sqrt(sum_l x^2l)``
    (coefficients of std ``sigma``), summed.

    The points the zero weights lean on most are the ones nearest zero, the largest shares
    sit on the farthest; with many points and a high degree the two grow apart, and the
    value is lost in the shares' rounding (see :data:`PRECISION_BITS`).
    """
    weights, _ = exact_zero_weights(points, tuple(range(len(points))), degree)
    x = np.abs(np.asarray(points, dtype=np.float64))
    sizes = np.sqrt(np.sum(x[:, None] ** (2 * np.arange(degree + 1))[None, :], axis=1))
    return float(np.log2(sigma * np.sum(np.abs(weights) * sizes)))


def zero_mask_scale(settings: Settings, scales: Scales) -> float:
    """Coefficient std of the degree-2t zero mask: the size of the product's coefficients
    (a gain share's noise times a state share's)."""
    return settings.noise.share_ratio * scales["g"] * settings.state_sigma


@lru_cache(maxsize=16)
def gain_triple_shapes(
    formation: Formation, noise: Noise, scales: Scales
) -> tuple[tuple[tuple[int, ...], tuple[int, ...]], ...]:
    """Factor shapes of every triple one :func:`secure_plan_gains` run consumes, in order.

    Found by running the program once on a single plaintext server (n = 1, t = 0), where
    every round completes at once and the context records what it consumed (a dry run:
    zero triples, none made); cached, since the per-step schedule asks for it every step.
    """
    solo = Context(0, Scheme((1.0,), 0), SeededGaussian(0), noise, dry=True)
    model = SharedModel.public(formation_model(formation))
    program = secure_plan_gains(
        solo, "beaver", model, formation.horizon, formation.plan_steps, scales
    )
    out = Machine(0, 1).start("dry", 0, program, now=0.0)
    if not any(isinstance(event, Finished) for event in out.events):
        raise LocalError(f"the gain program did not finish alone: {out.events}")
    return tuple(solo.consumed)


def mask_block(item: str) -> int | None:
    """The block of a ``zero.<block>`` item, else None."""
    return _numbered(item, "zero")


def mask_part(item: str) -> tuple[int, int] | None:
    """The block and dealer of a ``part.<block>.<dealer>`` item, else None."""
    head, _, tail = item.partition(".")
    block, _, dealer = tail.partition(".")
    b, d = decimal(block), decimal(dealer)
    return (b, d) if head == "part" and b is not None and d is not None else None


def gain_epoch(item: str) -> int | None:
    """The epoch of a ``gain.<epoch>`` item, else None."""
    return _numbered(item, "gain")


def _numbered(item: str, name: str) -> int | None:
    head, _, tail = item.partition(".")
    return decimal(tail) if head == name else None


@dataclass(frozen=True)
class Items:
    """The shares a server holds for the whole mission (``model`` privacy), which a
    restarted server recovers, and how each is shared: the plan gain of each refresh epoch
    (``gain.<epoch>``: degree t; an epoch is named by its first mask block, and each adds
    t + 1 dealers' sharings of zero of the gain's scale to the last) and each block of zero masks
    (``zero.<block>``: degree 2t, a row of one plan's width per step, each the sum of t + 1
    dealers' sharings), and each dealer's parts of a block's masks (``part.<block>.<dealer>``:
    degree t, what a server dealt a wrong share recovers). ``refresh_blocks`` is an epoch's
    length in mask blocks (0: the whole mission is epoch 0)."""

    threshold: int
    gain_shape: tuple[int, int]
    gain_scale: float  # the public coefficient scale of each sharing
    deal_scale: float  # that of one dealer's sharing of a zero mask
    refresh_blocks: int = 0

    @classmethod
    def of(
        cls, settings: Settings, formation: Formation, scales: Scales, *, refresh_blocks: int = 0
    ) -> Items:
        n, plan = formation.agents, formation.plan_steps
        return cls(
            threshold=settings.threshold,
            gain_shape=(INPUT * n * plan, STATE * n * (formation.horizon + plan)),
            gain_scale=settings.noise.share_ratio * scales["g"],
            deal_scale=zero_mask_scale(settings, scales),
            refresh_blocks=refresh_blocks,
        )

    @property
    def mask_width(self) -> int:
        """One plan of every agent: D inputs each."""
        return self.gain_shape[0]

    def epoch(self, block: int) -> int:
        """The refresh epoch ``block`` lies in: the first block of it."""
        every = self.refresh_blocks
        return block - block % every if every else 0

    def refreshes(self, epoch: int) -> int:
        """How many refreshes the gain shares of ``epoch`` went through."""
        return epoch // self.refresh_blocks if self.refresh_blocks else 0

    def shape(self, item: str) -> tuple[int, ...]:
        if gain_epoch(item) is not None:
            return self.gain_shape
        if mask_part(item) is not None:  # flat, as dealt
            return (self.mask_parts[0] * MASK_BLOCK * self.mask_width,)
        return (MASK_BLOCK, self.mask_width)

    @property
    def mask_parts(self) -> tuple[int, int]:
        """How many parts each dealer deals of a block's zero masks, and their degree."""
        return zero_parts(2 * self.threshold, self.threshold)

    def degree(self, item: str) -> int | None:
        """The item's sharing degree (None: not an item, or an epoch that never starts)."""
        epoch = gain_epoch(item)
        if epoch is not None:
            return self.threshold if epoch == self.epoch(epoch) else None
        if mask_part(item) is not None:
            return self.mask_parts[1]
        return 2 * self.threshold if mask_block(item) is not None else None

    def scale(self, item: str) -> float:
        epoch = gain_epoch(item)
        if epoch is not None:  # every refresh adds t + 1 dealers' sharings of that scale
            dealt = (self.threshold + 1) * self.refreshes(epoch)
            return self.gain_scale * float(np.sqrt(1 + dealt))
        if mask_part(item) is not None:
            return self.deal_scale
        t = self.threshold  # t + 1 dealers' sharings, each as :func:`deal_zero` spreads it
        return self.deal_scale * zero_spread(2 * t, t) * float(np.sqrt(t + 1))
