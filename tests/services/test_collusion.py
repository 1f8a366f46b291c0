"""The colluding-servers analysis (services.bench.collusion) on a run folder made offline.

The agents' real sharing code (:meth:`services.nodes.pilot.Pilot.inputs`) shares states near the
references; the shares go through the codec and the server's own input validation and
recorder (:meth:`protocol.messages.Input.parse`, :func:`services.nodes.records.write_inputs`). The
real-mission version is tests/system/test_collusion.py.
"""

from __future__ import annotations

import math
from pathlib import Path

import numpy as np
import pytest

from swarmshare.protocol.coalition import estimator
from swarmshare.protocol.leakage import share_noise_var, worst_coalition
from swarmshare.protocol.messages import Input
from swarmshare.protocol.parties import agent_name, server_name
from swarmshare.protocol.rng import SeededGaussian
from swarmshare.protocol.sharing import Scheme, default_points, share
from swarmshare.protocol.wire import Payload, decode_payload, encode_payload
from swarmshare.services.analysis.metrics import RunFolderError
from swarmshare.services.bench import collusion
from swarmshare.services.config import Config, load_config
from swarmshare.services.mission import plan_of, separation_of
from swarmshare.services.nodes.pilot import Pilot
from swarmshare.services.nodes.records import StepRecord, write_inputs

STEPS = 40


def test_estimator_matches_the_analytic_noise_and_t_plus_1_is_exact() -> None:
    scheme = Scheme(default_points(13), 4)
    coalition, gain = worst_coalition(scheme)
    est = estimator(scheme, coalition)
    assert est.unit_noise_var == pytest.approx(1.0 / gain, rel=1e-9)
    assert est.unit_noise_var * 1000.0**2 == pytest.approx(share_noise_var(scheme, 1000.0))
    assert float(est.weights.sum()) == pytest.approx(1.0)
    # Any other coalition of t is no worse for the agents.
    assert estimator(scheme, (3, 5, 7, 9)).unit_noise_var > est.unit_noise_var
    secret = np.array([3.0, -7.5])
    shares = share(secret, scheme, SeededGaussian(1), sigma=1000.0)
    more = (*coalition, 12)
    assert estimator(scheme, more).unit_noise_var < 1e-20
    np.testing.assert_allclose(estimator(scheme, more).estimate(shares[list(more)]), secret)


def fake_run(out: Path, cfg: Config, recorders: tuple[int, ...], *, seed: int = 0) -> None:
    """Agents near their references share their states as in a run; the recorders keep
    what they would receive; the agents' true states go to steps.jsonl."""
    plan, dt = plan_of(cfg), cfg.mission.dt_s
    gen = np.random.default_rng(seed)
    recorded: dict[int, dict[tuple[int, int], Input]] = {j: {} for j in recorders}
    sep = separation_of(cfg)
    (out / "nodes").mkdir(parents=True)
    for i in range(cfg.mission.agents):
        pilot = Pilot(cfg, i, SeededGaussian(seed * 100 + i))
        lines = []
        for step in range(STEPS):
            x = plan.agent_refs(step * dt)[0, i] + gen.normal(0.0, [0.3, 0.3, 0.1, 0.1])
            sent = pilot.inputs(step, x)
            for j in recorders:
                payload = decode_payload(encode_payload(Payload(arrays=sent[j].arrays())))
                recorded[j][(i, step)] = Input.parse(
                    payload, sep, agent=i, step=step, mission_steps=cfg.mission.steps
                )
            record = StepRecord(step, step * dt, x, np.zeros(2), None, None, 1.0, True)
            lines.append(record.line())
        (out / "nodes" / f"{agent_name(i)}.steps.jsonl").write_text("".join(lines))
    for j in recorders:
        write_inputs(out / "nodes" / f"{server_name(j)}.inputs.npz", recorded[j], sep)


@pytest.fixture(scope="module")
def paper_run(tmp_path_factory: pytest.TempPathFactory) -> tuple[Config, Path]:
    cfg = load_config(collusion.PAPER, {"protocol.state_sigma": math.sqrt(1000.0)})
    coalition, extra = collusion.recorders(cfg)
    out = tmp_path_factory.mktemp("collusion")
    fake_run(out, cfg, (*coalition, extra))
    return cfg, out


def test_measured_leakage_agrees_with_the_bound(paper_run: tuple[Config, Path]) -> None:
    cfg, out = paper_run
    coalition, _ = collusion.recorders(cfg)
    analysis = collusion.analyse(cfg, out, coalition)
    assert analysis["inputs"] == cfg.mission.agents * STEPS
    assert collusion.deviations(analysis) == []
    position = analysis["position"]
    assert position["samples"] == 2 * cfg.mission.agents * STEPS
    assert abs(position["bits_measured"] - position["bits_analytic"]) <= position["bits_tolerance"]
    # The separation contribution ||q||^2 is shared at the state's noise ratio.
    ratio = analysis["sep_sq"]["noise_ratio_measured"] / position["noise_ratio_measured"]
    assert abs(math.log(ratio)) < 0.3
    assert not collusion.collapsed(analysis)


def test_t_plus_1_shares_collapse_the_error_and_fail_the_comparison(
    paper_run: tuple[Config, Path],
) -> None:
    cfg, out = paper_run
    coalition, extra = collusion.recorders(cfg)
    analysis = collusion.analyse(cfg, out, (*coalition, extra))
    assert collusion.collapsed(analysis)
    assert analysis["position"]["rmse_shares"] < 1e-9
    assert {p.split(":")[0] for p in collusion.deviations(analysis)} == {
        "position",
        "velocity",
        "sep_sq",
    }


def test_a_noise_level_other_than_the_agents_is_caught(paper_run: tuple[Config, Path]) -> None:
    """Analysed as if the agents had shared with 1.5 sigma: the comparison must fail."""
    cfg, out = paper_run
    coalition, _ = collusion.recorders(cfg)
    claimed = load_config(collusion.PAPER, {"protocol.state_sigma": 1.5 * math.sqrt(1000.0)})
    problems = collusion.deviations(collusion.analyse(claimed, out, coalition))
    assert any(p.startswith("position:") for p in problems)


def test_a_missing_recording_names_the_file(paper_run: tuple[Config, Path]) -> None:
    cfg, out = paper_run
    with pytest.raises(RunFolderError, match=r"server-11\.inputs\.npz: missing"):
        collusion.analyse(cfg, out, (0, 11))
