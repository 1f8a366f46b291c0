"""A mission across hosts, set up as the deployment guide says, over mutual TLS.

Each host is a network namespace of the test's own, joined to the router's by a veth pair with
an address that exists only there: a router host, four ground computers holding servers 0-3,
4-6, 7-9 and 10-12 (no host more than t = 4), and a drone per agent. Keys are provisioned once
with ``swarmshare keygen --tls --tls-host <every router address>``, then each host gets only its
nodes' files, packed and unpacked with the guide's tar commands, and the provisioning folder is
wiped. Every node's config is the example TOML of its role from ``deploy/`` with the guide's
changes for mutual TLS (a ``tls/`` endpoint, a ``[network.tls]`` table naming its own files,
its host's folders) and a shorter mission in ``state`` privacy (what crosses the links is the
same kind of traffic, without the model setup's half minute); the router runs the config
keygen wrote, with its per-node ACL. The mission flies; then a node whose certificate comes
from another CA, and one started with another node's certificate, are refused.
"""

from __future__ import annotations

import json
import shutil
import subprocess
import time
from dataclasses import dataclass
from pathlib import Path

import pytest

from tests.system.helpers import AGENTS, REPO, SERVERS, swarmshare, tracebacks
from tests.system.netns import Namespaces

pytestmark = [pytest.mark.system, pytest.mark.timeout(480)]

DEPLOY = REPO / "deploy"
PORT = 7447
#: Servers per ground computer, as in the guide's field walkthrough.
GROUND = ((0, 1, 2, 3), (4, 5, 6), (7, 8, 9), (10, 11, 12))
MISSION_S = 8.0
STEPS = round(MISSION_S / 0.1)
MISSION_TIMEOUT_S = 300.0
#: Where the example configs and the router's config expect a host's key folder.
INSTALLED_KEYS = "/var/lib/swarmshare/keys"
INSTALLED_RESULTS = "/var/lib/swarmshare/results"
#: How long a refused node is given to give up.
REFUSED_TIMEOUT_S = 60.0


@dataclass(frozen=True)
class Host:
    """One machine: its namespace, the router's address from it, its folders."""

    ns: str
    router_addr: str
    root: Path

    @property
    def keys(self) -> Path:
        return self.root / "keys"

    @property
    def results(self) -> Path:
        return self.root / "results"


def _cli(*args: str, timeout: float = 120.0) -> str:
    done = subprocess.run(
        swarmshare(*args), cwd=REPO, capture_output=True, text=True, timeout=timeout, check=False
    )
    assert done.returncode == 0, f"swarmshare {' '.join(args)}: {done.stdout}{done.stderr}"
    return done.stdout


def _sh(*argv: str) -> None:
    subprocess.run(argv, check=True, capture_output=True, timeout=60)


def _hand_over(mission_keys: Path, host: Host, names: list[str], tls: list[str]) -> None:
    """The guide's tar commands: pack these files of ``mission_keys`` with their paths, unpack
    them into the host's key folder (``ssh`` is the only step left out), fix the modes."""
    bundle = host.root / "bundle.tgz"
    host.keys.mkdir(parents=True, mode=0o700)
    _sh("tar", "-C", str(mission_keys), "-czf", str(bundle), *names, *tls)
    _sh("tar", "-C", str(host.keys), "-xzf", str(bundle))
    bundle.unlink()
    (host.keys / "tls").chmod(0o700)


def _node_files(node: str) -> tuple[list[str], list[str]]:
    return [f"{node}.key", "roster.bin"], ["tls/ca.pem", f"tls/{node}.pem", f"tls/{node}.key"]


def _node_config(example: str, host: Host, node: str, *, cert_of: str | None = None) -> str:
    """``deploy/<example>`` changed as the guide says for mutual TLS on ``host``."""
    text = (DEPLOY / example).read_text()
    plain = 'connect = ["tcp/router:7447"]'
    assert plain in text and INSTALLED_KEYS in text and INSTALLED_RESULTS in text
    text = text.replace(plain, f'connect = ["tls/{host.router_addr}:{PORT}"]')
    text = text.replace(INSTALLED_KEYS, str(host.keys))
    text = text.replace(INSTALLED_RESULTS, str(host.results))
    tls = host.keys / "tls"
    cert = cert_of or node
    return (
        f"{text}\n[network.tls]\n"
        f'root_ca = "{tls}/ca.pem"\ncert = "{tls}/{cert}.pem"\nkey = "{tls}/{cert}.key"\n'
        f'\n[mission]\nduration_s = {MISSION_S}\n\n[protocol]\nprivacy = "state"\n'
    )


def _start(
    namespaces: Namespaces, host: Host, role: str, index: int, config: Path, log: Path
) -> subprocess.Popen[bytes]:
    argv = swarmshare(role, "--id", str(index), "--config", str(config))
    return namespaces.start(host.ns, argv, log, cwd=REPO)


def test_a_mission_across_hosts_over_mutual_tls_and_who_is_refused(
    namespaces: Namespaces, tmp_path: Path
) -> None:
    router_ns = namespaces.add("router")
    hosts: dict[str, Host] = {}
    for role in [f"ground{k}" for k in range(len(GROUND))] + [f"drone{i}" for i in range(AGENTS)]:
        ns = namespaces.add(role)
        (_, router_addr), _ = namespaces.link(router_ns, ns)
        hosts[role] = Host(ns, router_addr, tmp_path / role)
    router_host = Host(router_ns, "", tmp_path / "router")
    logs = tmp_path / "logs"
    logs.mkdir()

    # Provision on one machine, hand each host its own files, wipe the provisioning folder.
    mission_keys = tmp_path / "mission-keys"
    tls_hosts = [arg for h in hosts.values() for arg in ("--tls-host", h.router_addr)]
    _cli("keygen", "--out", str(mission_keys), "--servers", str(SERVERS), "--agents",
         str(AGENTS), "--tls", *tls_hosts)  # fmt: skip
    router_tls = ["tls/ca.pem", "tls/router.pem", "tls/router.key", "tls/router-mtls.json5"]
    _hand_over(mission_keys, router_host, [], router_tls)
    for k, group in enumerate(GROUND):
        files = [_node_files(f"server-{j}") for j in group]
        names = sorted({n for own, _ in files for n in own})
        _hand_over(mission_keys, hosts[f"ground{k}"], names, [t for _, tls in files for t in tls])
    for i in range(AGENTS):
        _hand_over(mission_keys, hosts[f"drone{i}"], *_node_files(f"agent-{i}"))
    # a spare copy of agent-1's files on drone 2, for the impostor at the end
    impostor = Host(hosts["drone2"].ns, hosts["drone2"].router_addr, tmp_path / "drone2-stolen")
    _hand_over(mission_keys, impostor, *_node_files("agent-1"))
    shutil.copy(mission_keys / "agent-2.key", impostor.keys / "agent-2.key")
    shutil.rmtree(mission_keys)
    for k, group in enumerate(GROUND):
        held = {p.name for p in hosts[f"ground{k}"].keys.glob("*.key")}
        assert held == {f"server-{j}.key" for j in group}  # no host holds another's key

    # The router: keygen's config for this topology, its paths where this host keeps them.
    router_config = router_host.root / "router-mtls.json5"
    text = (router_host.keys / "tls" / "router-mtls.json5").read_text()
    router_config.write_text(text.replace(INSTALLED_KEYS, str(router_host.keys)))
    namespaces.start_router(
        router_ns, [f"tls/0.0.0.0:{PORT}"], logs / "router.log", cwd=REPO,
        zenoh_config=router_config,
    )  # fmt: skip

    servers: list[subprocess.Popen[bytes]] = []
    for k, group in enumerate(GROUND):
        host = hosts[f"ground{k}"]
        for j in group:
            config = host.root / f"server-{j}.toml"
            config.write_text(_node_config("server.toml", host, f"server-{j}"))
            servers.append(_start(namespaces, host, "server", j, config, logs / f"server-{j}.log"))
    agents: list[subprocess.Popen[bytes]] = []
    for i in range(AGENTS):
        host = hosts[f"drone{i}"]
        config = host.root / "agent.toml"
        config.write_text(_node_config("agent.toml", host, f"agent-{i}"))
        agents.append(_start(namespaces, host, "agent", i, config, logs / f"agent-{i}.log"))
    deadline = time.monotonic() + MISSION_TIMEOUT_S
    for proc in agents:
        proc.wait(timeout=max(1.0, deadline - time.monotonic()))
    assert [p.returncode for p in agents] == [0] * AGENTS, tracebacks(tmp_path)

    # Refused: drone 0 with a certificate and key of another mission's CA (it trusts ours) ...
    foreign = tmp_path / "foreign-keys"
    _cli("keygen", "--out", str(foreign), "--servers", str(SERVERS), "--agents", str(AGENTS),
         "--tls")  # fmt: skip
    drone0 = hosts["drone0"]
    for name in ("agent-0.pem", "agent-0.key"):
        shutil.copy(foreign / "tls" / name, drone0.keys / "tls" / f"foreign-{name}")
    config = drone0.root / "foreign.toml"
    config.write_text(_node_config("agent.toml", drone0, "agent-0", cert_of="foreign-agent-0"))
    log = tmp_path / "refused-foreign.log"
    refused = _start(namespaces, drone0, "agent", 0, config, log)
    assert refused.wait(timeout=REFUSED_TIMEOUT_S) == 1
    expected = f"swarmshare agent: cannot join Zenoh through tls/{drone0.router_addr}:{PORT}: "
    assert log.read_text().startswith(expected), log.read_text()
    # ... and drone 2 started as agent 2 (its own node key) with agent 1's certificate.
    config = impostor.root / "agent.toml"
    config.write_text(_node_config("agent.toml", impostor, "agent-2", cert_of="agent-1"))
    log = tmp_path / "refused-impostor.log"
    wrong = _start(namespaces, impostor, "agent", 2, config, log)
    assert wrong.wait(timeout=REFUSED_TIMEOUT_S) == 2
    message = log.read_text().strip()
    assert message.endswith("agent-1.pem is the certificate of agent-1, not of agent-2"), message

    assert tracebacks(tmp_path) == []
    namespaces.stop(servers)

    # Collect every host's results into one folder and evaluate them, as the guide says.
    collected = tmp_path / "collected" / "nodes"
    collected.mkdir(parents=True)
    for host in hosts.values():
        for path in (host.results / "nodes").iterdir():
            shutil.copy(path, collected / path.name)
    names = sorted(p.stem for p in collected.glob("*.json"))
    assert names == sorted([*(f"server-{j}" for j in range(SERVERS)),
                            *(f"agent-{i}" for i in range(AGENTS))])  # fmt: skip
    some_config = hosts["ground0"].root / "server-0.toml"
    _cli("report", str(collected.parent), "--config", str(some_config), timeout=300)
    m = json.loads((collected.parent / "metrics.json").read_text())
    assert m["steps"] == STEPS and m["collisions"] == 0
    assert m["control_nmse"] is not None and m["control_nmse"] <= 1e-12
    assert m["secure_steps"] >= 0.3 * STEPS * AGENTS, m["fallback_reasons"]
    assert m["servers_flagged"] == []
    rejected = {k: v for k, v in m["faults"].items() if k.startswith("rejected_")}
    assert sum(rejected.values()) == 0, rejected
