"""A Byzantine test server: the faults ``faults.byzantine`` names, for tests and benches.

:class:`Byzantine` is the conduct (:class:`services.nodes.conduct.Conduct`) of a server that lies
where ``faults.byzantine_in`` says, as ``faults.byzantine_mode`` says
(:mod:`protocol.faults`):

- ``"outputs"``: every float64 array of its answers to the agents, tampered;
- ``"rounds"``: its gain computation's messages to the other servers, tampered;
- ``"masks"``: as a zero-mask dealer, wrong shares to the t highest-numbered other servers
  (:func:`protocol.faults.wrong_share_deal`), the strongest deal its check keeps;
- ``"refresh"``: as a dealer of a gain refresh, a sharing of zero one degree too high
  (:func:`protocol.faults.raised_degree_deal`);
- ``"resharing"``: as a combiner of the gain computation's and the triples' re-sharings,
  ``h +`` :data:`protocol.faults.RESHARE_SHIFT` instead of its share h;
- ``"recovery"``: as a helper of a restarted server, its gain and mask shares tampered.

It keeps lying when its own computation fails (zero gain shares, zero masks), so the tests
see what an attacker that never stops does. Only ``swarmshare server`` picks it, for the ids
the config names.
"""

from __future__ import annotations

from typing import Any

import numpy as np
from numpy.typing import NDArray

from swarmshare.protocol.dealing import zero_parts
from swarmshare.protocol.errors import SwarmshareError
from swarmshare.protocol.exact import DoubleDouble
from swarmshare.protocol.faults import (
    raised_degree_deal,
    shifted_resharing,
    tamper,
    wrong_share_deal,
)
from swarmshare.services.config import Config
from swarmshare.services.nodes.conduct import Conduct
from swarmshare.services.nodes.refresh import REFRESH

FloatArray = NDArray[np.float64]
#: The size of the raised term and of a wrong share's shift: about a gain share's
#: coefficient scale (a zero mask's is larger, but any shift off the polynomial is wrong).
DEAL_LIE_SCALE = 10.0


class Byzantine(Conduct):
    """The conduct of a server that lies (see the module docstring)."""

    def __init__(self, cfg: Config, index: int) -> None:
        self.j = index
        self.lies_in = frozenset(cfg.faults.byzantine_in)
        self.mode = cfg.faults.byzantine_mode
        self.rng = np.random.default_rng([cfg.faults.seed, index])
        self.points = cfg.protocol.scheme().points
        self.t = cfg.protocol.threshold
        others = [k for k in range(cfg.protocol.servers) if k != index]
        self.shorted = frozenset(others[-self.t :])  # the servers its mask deals wrong

    def helping(self, share: DoubleDouble) -> DoubleDouble:
        if "recovery" not in self.lies_in:
            return share
        hi, lo = share
        return tamper(hi, self.mode, self.rng), lo

    def sending(
        self, tag: str, recipient: int, arrays: dict[str, FloatArray]
    ) -> dict[str, FloatArray]:
        if "rounds" in self.lies_in and tag == "gains" and recipient != self.j:
            arrays = {k: tamper(v, self.mode, self.rng) for k, v in arrays.items()}
        if "masks" in self.lies_in and tag == "zero" and recipient in self.shorted:
            arrays = wrong_share_deal(arrays, DEAL_LIE_SCALE)
        if "refresh" in self.lies_in and tag == REFRESH:
            inner = zero_parts(self.t, self.t)[1]  # the degree of a refresh's parts
            arrays = raised_degree_deal(arrays, self.points[recipient], inner, DEAL_LIE_SCALE)
        if "resharing" in self.lies_in and tag in ("gains", "triples"):
            arrays = shifted_resharing(arrays)
        return arrays

    def answering(self, arrays: list[dict[str, NDArray[Any]]]) -> list[dict[str, NDArray[Any]]]:
        if "outputs" not in self.lies_in:
            return arrays
        return [
            {
                k: tamper(v, self.mode, self.rng) if v.dtype == np.float64 else v
                for k, v in a.items()
            }
            for a in arrays
        ]

    def without_gains(self, error: SwarmshareError, shape: tuple[int, ...]) -> DoubleDouble | None:
        return np.zeros(shape), np.zeros(shape)

    def without_mask(self, width: int) -> DoubleDouble | None:
        return np.zeros(width), np.zeros(width)
