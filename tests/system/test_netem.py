"""Real network faults: Zenoh across network namespaces with kernel delay and loss.

A router runs in one namespace and its clients in others, joined by veth pairs. The faults
are the kernel's: ``tc netem`` delay, jitter and loss where the kernel has ``sch_netem``
(skipped with that reason where it does not), and random loss from an ``iptables``
``statistic`` rule, which needs only netfilter. Zenoh runs over TCP, so lost packets must be
retransmitted: every sample arrives, once, in order.
"""

from __future__ import annotations

import json
import sys
import time
from collections.abc import Callable
from dataclasses import dataclass, replace
from pathlib import Path

import pytest

from swarmshare.services.analysis import metrics
from swarmshare.services.config import config_to_toml, load_config
from swarmshare.services.launcher import prepare
from tests.system.helpers import (
    AGENTS,
    DT_S,
    REPO,
    SCENARIO,
    SERVERS,
    tracebacks,
)
from tests.system.netns import Namespaces, netem_unavailable
from tests.tools import require, unavailable

pytestmark = [pytest.mark.system, pytest.mark.timeout(300)]

PORT = 7447
PYTHON = [sys.executable, "-m"]
#: netem as in the fault matrix: 100 ms +- 30 ms and 5 % loss on what each end sends.
NETEM = ("delay", "100ms", "30ms", "loss", "5%")
LOSS = 0.05
MISSION_S = 8.0
MISSION_TIMEOUT_S = 240.0


@dataclass(frozen=True)
class Impairment:
    """A kernel fault put on both ends of a link, and how to read how much it dropped."""

    name: str
    #: The programs that put the fault on (see tests.tools.PACKAGES).
    tools: tuple[str, ...]
    #: Why the kernel cannot apply the fault, or None (asked once the tools are there).
    unsupported: Callable[[], str | None]
    apply: Callable[[Namespaces, str, str], None]
    dropped: Callable[[Namespaces, str, str], int]
    #: Least one-way delay one crossing of the link adds.
    min_delay_s: float


NETEM_IMPAIRMENT = Impairment(
    "netem-delay-jitter-loss",
    ("tc",),
    netem_unavailable,
    lambda ns, name, dev: ns.netem(name, dev, *NETEM),
    lambda ns, name, dev: ns.netem_dropped(name, dev),
    0.070,
)
LOSS_IMPAIRMENT = Impairment(
    "iptables-loss",
    ("iptables",),
    lambda: None,  # the statistic match is part of every netfilter kernel
    lambda ns, name, dev: ns.random_loss(name, dev, LOSS),
    lambda ns, name, dev: ns.loss_dropped(name),
    0.0,
)
IMPAIRMENTS = [pytest.param(i, id=i.name) for i in (NETEM_IMPAIRMENT, LOSS_IMPAIRMENT)]


def skip_unless_available(impairment: Impairment) -> None:
    require(*impairment.tools)
    reason = impairment.unsupported()
    if reason is not None:
        unavailable(f"{impairment.name} cannot run here: {reason}", tool=False)


def impair(ns: Namespaces, impairment: Impairment, ends: list[tuple[str, str]]) -> None:
    for name, dev in ends:
        impairment.apply(ns, name, dev)


def dropped(ns: Namespaces, impairment: Impairment, ends: list[tuple[str, str]]) -> int:
    return sum(impairment.dropped(ns, name, dev) for name, dev in ends)


# -- samples across one impaired link -------------------------------------------------------


@pytest.mark.parametrize("impairment", IMPAIRMENTS)
def test_samples_cross_an_impaired_link_delayed_and_all_recovered(
    namespaces: Namespaces, impairment: Impairment, tmp_path: Path
) -> None:
    skip_unless_available(impairment)
    router, clients = namespaces.add("router"), namespaces.add("clients")
    (dev_r, addr_r), (dev_c, _) = namespaces.link(router, clients)
    ends = [(router, dev_r), (clients, dev_c)]
    impair(namespaces, impairment, ends)
    namespaces.start_router(router, [f"tcp/{addr_r}:{PORT}"], tmp_path / "router.log", cwd=REPO)

    count = 200
    log = tmp_path / "probe.log"
    probe = namespaces.start(
        clients,
        [*PYTHON, "tests.system.zenoh_probe", f"tcp/{addr_r}:{PORT}", str(count), "0.01"],
        log,
        cwd=REPO,
    )
    assert probe.wait(timeout=180) == 0, log.read_text()
    result = json.loads(log.read_text().strip().splitlines()[-1])

    # publisher -> router -> subscriber crosses the link twice
    assert min(result["latency_s"]) >= 2 * impairment.min_delay_s
    assert result["order"] == list(range(count)), "TCP should recover every lost packet"
    assert dropped(namespaces, impairment, ends) > 0, "the link lost nothing: no fault applied"


# -- the paper mission with the agents behind an impaired link ------------------------------


@pytest.mark.parametrize("impairment", IMPAIRMENTS)
def test_paper_mission_with_impaired_agent_links(
    namespaces: Namespaces, impairment: Impairment, tmp_path: Path
) -> None:
    """Router, servers and agents in three namespaces; the agents' link is impaired."""
    skip_unless_available(impairment)
    router, servers, agents = (namespaces.add(r) for r in ("router", "servers", "agents"))
    (_, addr_rs), _ = namespaces.link(router, servers)
    (dev_ra, addr_ra), (dev_a, _) = namespaces.link(router, agents)
    ends = [(router, dev_ra), (agents, dev_a)]
    impair(namespaces, impairment, ends)

    out = tmp_path / "run"
    # state privacy: what crosses the impaired link is the same kind of traffic, without
    # the model setup's half minute
    cfg = load_config(SCENARIO, {"mission.duration_s": MISSION_S, "protocol.privacy": "state"})
    run_cfg, _ = prepare(cfg, out, f"tcp/{addr_rs}:{PORT}")
    agents_toml = out / "agents.toml"
    agent_net = replace(run_cfg.network, connect=(f"tcp/{addr_ra}:{PORT}",))
    agents_toml.write_text(config_to_toml(replace(run_cfg, network=agent_net)))
    logs = out / "logs"
    namespaces.start_router(
        router, [f"tcp/{a}:{PORT}" for a in (addr_rs, addr_ra)], logs / "router.log", cwd=REPO
    )
    server_procs = [
        namespaces.start(
            servers,
            [
                *PYTHON,
                "swarmshare.services.cli",
                "server",
                "--id",
                str(j),
                "--config",
                str(out / "run.toml"),
            ],
            logs / f"server-{j}.log",
            cwd=REPO,
        )
        for j in range(SERVERS)
    ]
    agent_procs = [
        namespaces.start(
            agents,
            [
                *PYTHON,
                "swarmshare.services.cli",
                "agent",
                "--id",
                str(i),
                "--config",
                str(agents_toml),
            ],
            logs / f"agent-{i}.log",
            cwd=REPO,
        )
        for i in range(AGENTS)
    ]
    deadline = time.monotonic() + MISSION_TIMEOUT_S
    for proc in agent_procs:
        proc.wait(timeout=max(1.0, deadline - time.monotonic()))
    assert [p.returncode for p in agent_procs] == [0] * AGENTS, tracebacks(out)
    assert tracebacks(out) == []  # before the servers are stopped (shutdown is not under test)
    namespaces.stop(server_procs)

    result = metrics.write(run_cfg, out)
    steps = round(MISSION_S / DT_S)
    assert result["steps"] == steps
    assert result["collisions"] == 0
    assert dropped(namespaces, impairment, ends) > 0, "the link lost nothing: no fault applied"
