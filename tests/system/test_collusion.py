"""The colluding-servers experiment on a real mission (what ``swarmshare bench collusion``
measures): the worst t = 4 servers record the input shares the runtime delivered to them, and
their estimate of the agents' states must be exactly as noisy as protocol.leakage says.

One short mission, paper noise (sigma^2 = 1000), ``state`` privacy to skip the model setup: the
agents share their states the same way in both privacy modes.
"""

from __future__ import annotations

import math
from pathlib import Path

import pytest

from swarmshare.services.bench import collusion
from tests.system.helpers import AGENTS, DT_S, SERVERS

pytestmark = [pytest.mark.system, pytest.mark.timeout(400)]

DURATION_S = 4.0
STEPS = round(DURATION_S / DT_S)


def test_real_input_shares_leak_what_the_bound_says(tmp_path: Path) -> None:
    overrides = {
        "protocol.state_sigma": math.sqrt(1000.0),
        "protocol.privacy": "state",
        "mission.duration_s": DURATION_S,
    }
    cfg, coalition, extra = collusion.configure(collusion.PAPER, overrides)
    out = tmp_path / "run"
    metrics = collusion.fly(cfg, out)
    assert metrics["steps"] == STEPS
    recorded = sorted(p.name for p in (out / "nodes").glob("*.inputs.npz"))
    assert recorded == sorted(f"server-{j}.inputs.npz" for j in (*coalition, extra))
    assert len(coalition) == 4 and extra not in coalition and 0 <= extra < SERVERS

    t = collusion.analyse(cfg, out, coalition)
    # Nearly every input reached every recorder (a lost one only shrinks the sample).
    assert t["inputs"] >= 0.9 * STEPS * AGENTS
    assert collusion.deviations(t) == []
    for name in ("position", "velocity"):
        s = t[name]
        assert abs(s["bits_measured"] - s["bits_analytic"]) <= s["bits_tolerance"], s
        assert s["rmse_shares"] == pytest.approx(s["rmse_shares_analytic"], rel=0.3)

    # One more server's shares: the states are determined, and the comparison fails.
    t1 = collusion.analyse(cfg, out, (*coalition, extra))
    assert collusion.collapsed(t1)
    assert t1["position"]["rmse_shares"] < 1e-9
    assert collusion.deviations(t1)
