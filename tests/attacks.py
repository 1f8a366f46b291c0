"""The strongest corruption a parity check still accepts, for the adversarial tests; and a
dealer that changes what it deals (:func:`dealing`).

An attacker controlling some servers knows the honest shares and the check's tolerance. Its
best move is the error vector, on its own shares only, that moves a decoded value the most
while every parity relation stays within tolerance: a linear programme, solved here with the
check's own relations and tolerance.
"""

from __future__ import annotations

from collections.abc import Callable, Generator
from typing import Any

import numpy as np
from scipy.optimize import linprog

from swarmshare.protocol.decoding import relations, residuals
from swarmshare.protocol.exact import exact_zero_weights
from swarmshare.protocol.rounds import Exchange, Received

Deal = Generator[Exchange, Received, Any]


def dealing(program: Deal, change: Callable[[dict[str, Any], int], dict[str, Any]]) -> Deal:
    """``program`` (a dealer's deal) with ``change(arrays, recipient)`` applied to what it
    deals to each server; every later round as the program says."""
    first = next(program)
    outgoing = {p: change(dict(a), p) for p, a in first.outgoing.items()}
    received = yield Exchange(outgoing, first.quorum, first.senders)
    try:
        while True:
            received = yield program.send(received)
    except StopIteration as done:
        return done.value


def best_attack(
    hi: np.ndarray,
    lo: np.ndarray,
    points: tuple[float, ...],
    parties: tuple[int, ...],
    liars: tuple[int, ...],
    degree: int,
    bound: float,
    sign: float,
) -> tuple[np.ndarray, float]:
    """The error on ``liars``' shares (``(m, k)``, zero elsewhere) that moves each decoded
    element the most in direction ``sign`` while every relation stays within 0.999 of the
    tolerance; and the largest move it achieves."""
    rel = relations(points, parties, degree)
    value, scale = residuals(hi, lo, rel)
    w_hi, w_lo = exact_zero_weights(points, parties, degree)
    cols = [parties.index(p) for p in liars]
    c = rel.hi[:, cols]
    error = np.zeros_like(hi)
    worst = 0.0
    for k in range(hi.shape[1]):
        room = np.maximum(0.999 * bound * scale[:, k] - value[:, k], 0.0)
        unit = float(room.max())  # solved in units of the room: the solver's tolerances
        if unit == 0.0:  # are absolute, and the room can be 1e-18
            continue
        weights = (w_hi + w_lo)[cols]
        lp = linprog(
            -sign * weights,
            A_ub=np.vstack([c, -c]),
            b_ub=np.concatenate([room, room]) / unit,
            bounds=[(None, None)] * len(cols),
            method="highs",
        )
        assert lp.status == 0, lp.message
        error[cols, k] = unit * lp.x
        worst = max(worst, float(abs(weights @ error[cols, k])))
    return error, worst
