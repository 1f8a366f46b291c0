"""One MPyC party of the encrypted finite-horizon LQR; run one process per party.

Started by :mod:`services.bench.mpyc_compare`, never imported by the rest of swarmshare. MPyC's own
flags (``-M``, ``-I``, ``-P``, ``-T``, ``--no-log``...) and this program's flags share one
command line; MPyC parses its flags when :mod:`mpyc.runtime` is imported, which happens in
:func:`main` only. Party 0 is the data owner: it alone reads the secret A, B, Q, R, P_f and
x (``--secrets``, a JSON file) and inputs them; every party learns only public sizes. The
parties then run the Riccati recursion on secure fixed-point arrays::

    M_k = R + B^T P B,  K_k = M_k^{-1} B^T P A,  P <- Q + A^T P A - (B^T P A)^T K_k

with M_k^{-1} by the same Newton-Raphson iteration swarmshare uses (``X <- X (2I - M X)``
from ``X_0 = I / bound``, the first iteration local), and open ``u_0 = -K_0 x`` to party 0.
Each party prints one JSON line: its messages and bytes sent, its wall and CPU seconds from
connection to output, and (party 0) u_0.
"""

from __future__ import annotations

import argparse
import json
import time
from pathlib import Path
from typing import Any

import numpy as np


def _arguments() -> argparse.Namespace:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--states", type=int, required=True, help="state dimension n")
    parser.add_argument("--inputs", type=int, required=True, help="input dimension m")
    parser.add_argument("--horizon", type=int, required=True, help="prediction horizon Np")
    parser.add_argument("--bound", type=float, required=True, help="public bound on eig(M_k)")
    parser.add_argument("--iterations", type=int, required=True, help="Newton iterations")
    parser.add_argument("--bits", type=int, required=True, help="SecFxp bit length l (f = l/2)")
    parser.add_argument("--secrets", type=Path, default=None, help="party 0: the secret model")
    return parser.parse_args()


def _newton_inverse(m: Any, *, bound: float, iterations: int) -> Any:
    """Secure ``M^{-1}`` for SPD ``M`` with ``lambda_max(M) <= bound`` (as protocol.arithmetic)."""
    eye = np.eye(m.shape[0])
    x = (2.0 * eye - m / bound) / bound
    for _ in range(iterations - 1):
        x = x @ (2.0 * eye - m @ x)
    return x


async def _party(mpc: Any, args: argparse.Namespace) -> dict[str, Any]:
    secfxp = mpc.SecFxp(args.bits)
    n, k = args.states, args.inputs
    shapes = {"a": (n, n), "b": (n, k), "q": (n, n), "r": (k, k), "pf": (n, n), "x": (n,)}
    if mpc.pid == 0:
        given = json.loads(args.secrets.read_text())
        local = {name: np.array(given[name], dtype=float) for name in shapes}
    else:
        local = {name: np.zeros(shape) for name, shape in shapes.items()}
    sent = [0]
    send = mpc._send_message

    def counting(peer: int, data: Any) -> None:
        sent[0] += 1
        send(peer, data)

    mpc._send_message = counting  # count messages; MPyC itself counts only bytes
    await mpc.start()
    start, cpu = time.perf_counter(), time.process_time()
    # integral=False on every party: MPyC otherwise infers it from the values, and the
    # placeholders of parties 1.. (zeros) would disagree with party 0's data.
    s = {
        name: mpc.input(secfxp.array(value, integral=False), senders=0)
        for name, value in local.items()
    }
    a, b, q, r = s["a"], s["b"], s["q"], s["r"]
    p = s["pf"]
    gain = None
    for _ in range(args.horizon):
        pa = p @ a
        btpa = b.T @ pa
        inv = _newton_inverse(r + b.T @ (p @ b), bound=args.bound, iterations=args.iterations)
        gain = inv @ btpa
        p = q + a.T @ pa - btpa.T @ gain
    u0 = await mpc.output(-(gain @ s["x"]), receivers=0)
    compute_s, cpu_s = time.perf_counter() - start, time.process_time() - cpu
    sent_bytes = sum(peer.protocol.nbytes_sent for peer in mpc.parties if peer.pid != mpc.pid)
    report = {
        "party": mpc.pid,
        "messages": sent[0],
        "bytes": sent_bytes,
        "compute_s": compute_s,
        "cpu_s": cpu_s,
    }
    if mpc.pid == 0:
        report["u0"] = [float(v) for v in u0]
    await mpc.shutdown()
    return report


def main() -> None:
    """Run this party (MPyC flags and this program's flags on the command line)."""
    from mpyc.runtime import mpc  # parses MPyC's flags from sys.argv, leaves the rest

    args = _arguments()
    print(json.dumps(mpc.run(_party(mpc, args))), flush=True)


if __name__ == "__main__":
    main()
