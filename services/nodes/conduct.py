"""What a server does at each point where a Byzantine test server would lie: the honest way.

A server hands the values it sends through its :class:`Conduct`; the honest one passes them
on unchanged. :class:`services.nodes.byzantine.Byzantine` (tests and benches only) overrides it.
"""

from __future__ import annotations

from typing import Any

import numpy as np
from numpy.typing import NDArray

from swarmshare.protocol.errors import SwarmshareError
from swarmshare.protocol.exact import DoubleDouble

FloatArray = NDArray[np.float64]


class Conduct:
    """An honest server's conduct."""

    def helping(self, share: DoubleDouble) -> DoubleDouble:
        """The share it answers a restarted server's recovery with: its own."""
        return share

    def sending(
        self, tag: str, recipient: int, arrays: dict[str, FloatArray]
    ) -> dict[str, FloatArray]:
        """A round message's arrays as sent: as the program made them."""
        return arrays

    def answering(self, arrays: list[dict[str, NDArray[Any]]]) -> list[dict[str, NDArray[Any]]]:
        """The agents' answers as sent: as computed."""
        return arrays

    def without_gains(self, error: SwarmshareError, shape: tuple[int, ...]) -> DoubleDouble | None:
        """The gain share (of ``shape``) to serve with when the gain computation failed:
        none (it fails)."""
        return None

    def without_mask(self, width: int) -> DoubleDouble | None:
        """The mask (``width``) to serve with when a step has none: none (no output goes
        without one)."""
        return None
