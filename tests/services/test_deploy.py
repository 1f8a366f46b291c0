"""Deployment: docker-compose.yml, deploy/ configs, keygen --tls, Zenoh mTLS + ACL.

The compose file is checked for what it says: parsed with PyYAML, and validated by
``docker-compose config`` (a skip where docker-compose is not installed, a failure under
CI). The mTLS and ACL router config from deploy/zenoh is run for real: a router from that file
on loopback and client sessions through services.network.transport.
"""

from __future__ import annotations

import asyncio
import contextlib
import datetime
import ipaddress
import re
import shutil
import stat
import subprocess
import tomllib
from collections.abc import Iterator
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import pytest
import yaml
import zenoh  # only for zenoh.Config: router configs read as the router reads them
from cryptography import x509
from cryptography.hazmat.primitives import serialization
from cryptography.x509 import verification

from swarmshare.protocol.errors import ConfigError
from swarmshare.services.cli import build_parser, main
from swarmshare.services.config import Config, NetworkConfig, TlsConfig, load_config, parse_config
from swarmshare.services.launcher import free_port
from swarmshare.services.network.keys import (
    ROUTER,
    ROUTER_CONFIG_FILE,
    check_certificate,
    keygen,
    load_node_keys,
    load_roster,
    node_names,
    provisioned,
    router_mtls_config,
    tls_paths,
)
from swarmshare.services.network.topics import Topics
from swarmshare.services.network.transport import JoinError, Router, Transport, router_config
from tests.tools import require

ROOT = Path(__file__).resolve().parents[2]
DEPLOY = ROOT / "deploy"
COMPOSE = ROOT / "docker-compose.yml"
MTLS_ROUTER = DEPLOY / "zenoh" / "router-mtls.json5"
#: Where deploy/zenoh/router-mtls.json5 expects keygen's folder.
INSTALLED_KEYS = "/var/lib/swarmshare/keys"
SERVERS, AGENTS = 13, 6
#: PX4 SITL instance i sends its MAVLink API stream to UDP 14540 + i.
PX4_API_PORT = 14540
ROUTER_PORT = 7447
#: How long a message that must not arrive is given to arrive (it arrives in milliseconds
#: when nothing stops it; test_acl_is_what_stops_it shows that).
NEGATIVE_WAIT_S = 1.5
DELIVERY_TIMEOUT_S = 10.0


# --- the compose file ---------------------------------------------------------------------------


@pytest.fixture(scope="module")
def compose() -> dict[str, Any]:
    data = yaml.safe_load(COMPOSE.read_text())
    assert isinstance(data, dict)
    return data


@pytest.fixture(scope="module")
def services(compose: dict[str, Any]) -> dict[str, dict[str, Any]]:
    services: dict[str, dict[str, Any]] = compose["services"]
    return services


@dataclass(frozen=True)
class Node:
    """A server or agent service: its subcommand, index and the config it loads."""

    service: str
    role: str
    index: int
    config_path: Path
    cfg: Config
    spec: dict[str, Any]


def host_path(spec: dict[str, Any], container_path: str) -> Path:
    """The file in this repository that a bind mount shows at ``container_path``."""
    for volume in spec.get("volumes", []):
        source, target = volume.split(":")[:2]
        if source.startswith(".") and (
            container_path == target or container_path.startswith(target + "/")
        ):
            return ROOT / str(source) / Path(container_path).relative_to(str(target))
    raise AssertionError(f"{container_path} is not bind-mounted from the repository")


def mounts(spec: dict[str, Any]) -> dict[str, tuple[str, str]]:
    """Container path -> (source, mode) of every volume of a service."""
    out = {}
    for volume in spec.get("volumes", []):
        source, target, *mode = volume.split(":")
        out[target] = (source, mode[0] if mode else "rw")
    return out


@pytest.fixture(scope="module")
def nodes(services: dict[str, dict[str, Any]]) -> list[Node]:
    """Every server and agent service, its command parsed as the CLI does, its config loaded."""
    parser = build_parser()
    nodes = []
    for name, spec in services.items():
        command = spec.get("command", [])
        if not command or command[0] not in ("server", "agent"):
            continue
        args = parser.parse_args(command)
        path = host_path(spec, str(args.config))
        if args.command == "agent":  # a deployed agent runs one drone's agent
            assert len(args.id) == 1, name
            index = args.id[0]
        else:
            index = args.id
        nodes.append(Node(name, args.command, index, path, load_config(path), spec))
    return nodes


def profile(spec: dict[str, Any]) -> str | None:
    profiles = spec.get("profiles")
    if profiles is None:
        return None
    assert len(profiles) == 1, profiles
    return str(profiles[0])


def test_services_are_the_router_keygen_13_servers_and_6_agents_per_vehicle_kind(
    services: dict[str, dict[str, Any]],
) -> None:
    expected = {
        "router",
        "keygen",
        *(f"server-{j}" for j in range(SERVERS)),
        *(f"agent-{i}" for i in range(AGENTS)),
        *(f"px4-{i}" for i in range(AGENTS)),
        *(f"agent-px4-{i}" for i in range(AGENTS)),
    }
    assert set(services) == expected


def test_every_node_loads_a_config_from_deploy_with_its_id_in_range(nodes: list[Node]) -> None:
    assert len(nodes) == SERVERS + 2 * AGENTS
    for node in nodes:
        assert node.config_path.parent == DEPLOY and node.config_path.is_file()
        count = node.cfg.protocol.servers if node.role == "server" else node.cfg.mission.agents
        assert 0 <= node.index < count, node.service
        assert node.service.endswith(f"-{node.index}"), node.service
        assert node.cfg.protocol.servers == SERVERS and node.cfg.mission.agents == AGENTS


def test_each_profile_runs_every_node_exactly_once(
    services: dict[str, dict[str, Any]], nodes: list[Node]
) -> None:
    servers = sorted(n.index for n in nodes if n.role == "server")
    assert servers == list(range(SERVERS))
    assert all(profile(n.spec) is None for n in nodes if n.role == "server")
    for name in ("sim", "px4"):
        agents = sorted(n.index for n in nodes if n.role == "agent" and profile(n.spec) == name)
        assert agents == list(range(AGENTS)), name
    assert all(profile(n.spec) in ("sim", "px4") for n in nodes if n.role == "agent")
    for name in ("router", "keygen"):
        assert profile(services[name]) is None
    env = dict(
        line.split("=", 1)
        for line in (ROOT / ".env").read_text().splitlines()
        if line.strip() and not line.startswith("#")
    )
    assert env["COMPOSE_PROFILES"] == "sim"  # by default the built-in vehicles fly


def test_vehicles_match_the_profile_and_agent_i_listens_where_px4_instance_i_sends(
    services: dict[str, dict[str, Any]], nodes: list[Node]
) -> None:
    px4_agents = 0
    for node in nodes:
        if node.role != "agent":
            continue
        if profile(node.spec) == "sim":
            assert node.cfg.vehicle.kind == "sim"
            assert "network_mode" not in node.spec
            continue
        px4_agents += 1
        assert node.cfg.vehicle.kind == "mavsdk"
        assert node.cfg.timing.speed == 1.0
        px4 = node.spec["network_mode"].removeprefix("service:")
        spec = services[px4]
        assert profile(spec) == "px4" and spec["image"].startswith("px4io/px4-sitl:")
        assert spec["extra_hosts"] == ["host.docker.internal:127.0.0.1"]
        flag, instance = spec["command"]
        assert flag == "-i"
        assert int(instance) == node.index
        port = PX4_API_PORT + int(instance)
        assert node.cfg.vehicle.url(node.index) == f"udpin://0.0.0.0:{port}", node.service
        assert node.spec["depends_on"][px4] == {"condition": "service_started"}
    assert px4_agents == AGENTS


def test_nodes_mount_the_keys_read_only_and_reach_the_router(
    compose: dict[str, Any], services: dict[str, dict[str, Any]], nodes: list[Node]
) -> None:
    named_volumes = set(compose["volumes"])
    keygen_spec = services["keygen"]
    keygen_args = build_parser().parse_args(keygen_spec["command"])
    assert (keygen_args.servers, keygen_args.agents, keygen_args.tls) == (SERVERS, AGENTS, True)
    assert keygen_args.if_missing  # a second `up` keeps the keys instead of failing
    keys_volume, keys_mode = mounts(keygen_spec)[str(keygen_args.out)]
    assert keys_mode == "rw"
    assert ROOT / keygen_spec["build"]["context"] / keygen_spec["build"]["dockerfile"] == (
        DEPLOY / "Dockerfile"
    )
    router_listen = _router_listen(services["router"])
    for node in nodes:
        spec = node.spec
        assert spec["image"] == keygen_spec["image"], node.service
        volumes = mounts(spec)
        assert volumes[str(node.cfg.files.keys_dir)] == (keys_volume, "ro"), node.service
        results, mode = volumes[str(node.cfg.files.out_dir)]
        assert results in named_volumes and mode == "rw"
        assert spec["depends_on"]["keygen"] == {"condition": "service_completed_successfully"}
        assert spec["depends_on"]["router"] == {"condition": "service_healthy"}
        assert "test" in spec["healthcheck"]
        assert node.cfg.network.mode == "client"
        assert node.cfg.network.connect == (f"tcp/router:{router_listen}",)
    assert keys_volume in named_volumes


def _router_listen(spec: dict[str, Any]) -> int:
    """The router's listening port: its command's ``--listen``, which the JSON5 file it names
    says too."""
    args = build_parser().parse_args(spec["command"])
    assert args.command == "router"
    assert args.listen == [f"tcp/0.0.0.0:{ROUTER_PORT}"]
    config = zenoh.Config.from_file(str(host_path(spec, str(args.zenoh_config))))
    assert yaml.safe_load(config.get_json("listen/endpoints")) == args.listen
    return ROUTER_PORT


def test_the_router_is_swarmshare_router_from_the_node_image(
    services: dict[str, dict[str, Any]],
) -> None:
    """One image for everything: the router is the one `swarmshare run` hosts, so compose
    needs no image from a registry but the base the Dockerfile builds on."""
    spec = services["router"]
    assert spec["image"] == services["keygen"]["image"]
    assert spec["depends_on"]["keygen"] == {"condition": "service_completed_successfully"}
    assert _router_listen(spec) == ROUTER_PORT
    assert "test" in spec["healthcheck"]


def test_the_host_network_override_puts_every_container_but_px4_agents_on_the_host(
    services: dict[str, dict[str, Any]],
) -> None:
    """deploy/compose.host-network.yml (for an engine without bridge networking, as in
    `make compose-test`) names every service; agent-px4-I stays in px4-I's network."""
    override = yaml.safe_load((DEPLOY / "compose.host-network.yml").read_text())["services"]
    for name, spec in services.items():
        if "network_mode" in spec:
            assert name not in override and spec["network_mode"].startswith("service:px4-")
            continue
        assert override[name]["network_mode"] == "host", name
        assert override[name]["extra_hosts"] == ["router:127.0.0.1"], name
    assert override["keygen"]["build"]["network"] == "host"
    assert set(override) <= set(services)


def _compose_commands() -> list[list[str]]:
    """``docker-compose`` (required), and the ``docker compose`` plugin where it is installed."""
    require("docker-compose")
    commands = [["docker-compose"]]
    docker = shutil.which("docker")
    if docker:
        probe = subprocess.run(
            [docker, "compose", "version"], capture_output=True, text=True, check=False
        )
        if probe.returncode == 0:
            commands.append([docker, "compose"])
    return commands


@pytest.mark.parametrize("profiles", [[], ["--profile", "px4"]], ids=["default", "px4"])
def test_docker_compose_config_validates_the_file(profiles: list[str]) -> None:
    for command in _compose_commands():
        proc = subprocess.run(
            [*command, "-f", str(COMPOSE), *profiles, "config", "--quiet"],
            cwd=ROOT,
            capture_output=True,
            text=True,
            check=False,
        )
        assert proc.returncode == 0, f"{command}: {proc.stderr}"


# --- the example configs ------------------------------------------------------------------------


@pytest.mark.parametrize("name", ["server.toml", "agent.toml", "agent-px4.toml"])
def test_example_configs_load(name: str) -> None:
    cfg = load_config(DEPLOY / name)
    assert cfg.files.keys_dir == Path(INSTALLED_KEYS)
    assert cfg.files.out_dir == Path("/var/lib/swarmshare/results")
    assert cfg.vehicle.kind == ("mavsdk" if "px4" in name else "sim")


def test_config_snippets_in_the_deploy_readme_are_valid() -> None:
    text = (DEPLOY / "README.md").read_text()
    snippets = re.findall(r"```toml\n(.*?)```", text, flags=re.DOTALL)
    assert len(snippets) >= 2
    for snippet in snippets:
        cfg = parse_config(tomllib.loads(_dedent(snippet)), source="deploy/README.md")
        assert cfg.network.tls is not None
        assert cfg.network.connect[0].startswith("tls/")


def _dedent(snippet: str) -> str:
    lines = snippet.splitlines()
    indent = min(len(line) - len(line.lstrip()) for line in lines if line.strip())
    return "\n".join(line[indent:] for line in lines)


def test_systemd_units_run_the_roles_with_the_example_layout() -> None:
    units = DEPLOY / "systemd"
    server = (units / "swarmshare-server@.service").read_text()
    agent = (units / "swarmshare-agent@.service").read_text()
    router = (units / "swarmshare-router.service").read_text()
    assert "swarmshare server --id %i --config /etc/swarmshare/server.toml" in server
    assert "swarmshare agent --id %i --config /etc/swarmshare/agent.toml" in agent
    assert "--zenoh-config /etc/swarmshare/zenoh/router-mtls.json5" in router
    for text in (server, agent, router):
        assert "KillSignal=SIGINT" in text  # a node's clean stop
        assert "User=swarmshare" in text
        assert f"ReadOnlyPaths=/etc/swarmshare {INSTALLED_KEYS}" in text
    argv = re.search(r"ExecStart=/opt/swarmshare/bin/swarmshare (.*)", router)
    assert argv is not None
    args = build_parser().parse_args(argv.group(1).split())
    assert args.listen == [f"tls/0.0.0.0:{ROUTER_PORT}"]


# --- keygen --tls -------------------------------------------------------------------------------


def mode(path: Path) -> int:
    return stat.S_IMODE(path.stat().st_mode)


@pytest.fixture(scope="module")
def mission_keys(tmp_path_factory: pytest.TempPathFactory) -> Path:
    """keygen --tls for the paper topology, through the command line."""
    out = tmp_path_factory.mktemp("mission") / "keys"
    code = main(
        ["keygen", "--out", str(out), "--tls", "--tls-host", "ground-1", "--tls-host", "10.0.0.5"]
    )
    assert code == 0
    return out


@pytest.fixture(scope="module")
def foreign_keys(tmp_path_factory: pytest.TempPathFactory) -> Path:
    """Another mission's keys: a different CA."""
    out = tmp_path_factory.mktemp("foreign") / "keys"
    keygen(out, servers=SERVERS, agents=AGENTS, tls=True)
    return out


def load_cert(path: Path | None) -> x509.Certificate:
    assert path is not None
    return x509.load_pem_x509_certificate(path.read_bytes())


def verifier_store(keys_dir: Path) -> verification.Store:
    return verification.Store([load_cert(tls_paths(keys_dir, ROUTER).root_ca)])


def test_keygen_tls_writes_private_keys_0600_and_certificates(mission_keys: Path) -> None:
    names = (ROUTER, *node_names(SERVERS, AGENTS))
    folder = mission_keys / "tls"
    assert mode(folder) == 0o700
    expected = {"ca.pem", *(f"{n}.pem" for n in names), *(f"{n}.key" for n in names)}
    assert {p.name for p in folder.iterdir()} == {*expected, ROUTER_CONFIG_FILE}
    assert mode(folder / "ca.pem") == mode(folder / ROUTER_CONFIG_FILE) == 0o644
    for name in names:
        paths = tls_paths(mission_keys, name)
        assert paths.cert is not None and paths.key is not None
        assert mode(paths.key) == 0o600, name
        assert mode(paths.cert) == 0o644, name
        key = serialization.load_pem_private_key(paths.key.read_bytes(), password=None)
        assert key.public_key() == load_cert(paths.cert).public_key(), name
    # The node keys and roster are written as without --tls.
    assert sorted(load_roster(mission_keys)) == sorted(node_names(SERVERS, AGENTS))
    assert load_node_keys(mission_keys, "agent-5").node == "agent-5"


def test_the_ca_key_is_not_kept(mission_keys: Path) -> None:
    ca = load_cert(tls_paths(mission_keys, ROUTER).root_ca)
    files = [p for p in mission_keys.rglob("*") if p.is_file()]
    keys = [p for p in files if b"PRIVATE KEY" in p.read_bytes()[:64]]
    assert len(keys) == 1 + SERVERS + AGENTS
    for path in keys:
        key = serialization.load_pem_private_key(path.read_bytes(), password=None)
        assert key.public_key() != ca.public_key(), path


def test_node_certificates_verify_against_the_ca_as_client_and_server(mission_keys: Path) -> None:
    store = verifier_store(mission_keys)
    for name in node_names(SERVERS, AGENTS):
        cert = load_cert(tls_paths(mission_keys, name).cert)
        assert cert.subject.rfc4514_string() == f"CN={name}"
        client = verification.PolicyBuilder().store(store).build_client_verifier()
        verified = client.verify(cert, [])
        assert verified.chain[-1] == load_cert(tls_paths(mission_keys, name).root_ca)
        for host in (name, "localhost"):
            server = verification.PolicyBuilder().store(store)
            server.build_server_verifier(x509.DNSName(host)).verify(cert, [])
        ip = x509.IPAddress(ipaddress.ip_address("127.0.0.1"))
        verification.PolicyBuilder().store(store).build_server_verifier(ip).verify(cert, [])


def test_router_certificate_is_valid_for_its_hosts_only(mission_keys: Path) -> None:
    store = verifier_store(mission_keys)
    cert = load_cert(tls_paths(mission_keys, ROUTER).cert)
    builder = verification.PolicyBuilder().store(store)
    for host in ("router", "localhost", "ground-1"):
        builder.build_server_verifier(x509.DNSName(host)).verify(cert, [])
    for ip in ("127.0.0.1", "10.0.0.5"):
        address = x509.IPAddress(ipaddress.ip_address(ip))
        builder.build_server_verifier(address).verify(cert, [])
    with pytest.raises(verification.VerificationError):
        builder.build_server_verifier(x509.DNSName("ground-2")).verify(cert, [])
    now = datetime.datetime.now(datetime.UTC)
    assert cert.not_valid_before_utc < now < cert.not_valid_after_utc


def test_certificates_of_another_mission_do_not_verify(
    mission_keys: Path, foreign_keys: Path
) -> None:
    builder = verification.PolicyBuilder().store(verifier_store(mission_keys))
    cert = load_cert(tls_paths(foreign_keys, "agent-0").cert)
    with pytest.raises(verification.VerificationError):
        builder.build_client_verifier().verify(cert, [])


def test_keygen_if_missing_keeps_a_complete_set(tmp_path: Path) -> None:
    out = tmp_path / "keys"
    args = ["keygen", "--out", str(out), "--servers", "3", "--agents", "1", "--tls"]
    assert main([*args, "--if-missing"]) == 0
    before = {p: p.read_bytes() for p in out.rglob("*") if p.is_file()}
    assert provisioned(out, servers=3, agents=1, tls=True)
    assert main([*args, "--if-missing"]) == 0
    assert {p: p.read_bytes() for p in out.rglob("*") if p.is_file()} == before


def test_keygen_if_missing_still_refuses_a_partial_set(
    tmp_path: Path, capsys: pytest.CaptureFixture[str]
) -> None:
    out = tmp_path / "keys"
    keygen(out, servers=3, agents=1, tls=True)
    left = out / "tls" / "server-2.key"
    for path in out.rglob("*"):
        if path.is_file() and path != left:
            path.unlink()
    assert not provisioned(out, servers=3, agents=1, tls=True)
    args = ["keygen", "--out", str(out), "--servers", "3", "--agents", "1", "--tls"]
    assert main([*args, "--if-missing"]) == 2
    err = capsys.readouterr().err
    assert f"{out} already holds tls/server-2.key; refusing to overwrite" in err


def test_keygen_rejects_a_bad_tls_host(tmp_path: Path, capsys: pytest.CaptureFixture[str]) -> None:
    out = tmp_path / "keys"
    assert main(["keygen", "--out", str(out), "--tls", "--tls-host", "not a host"]) == 2
    err = capsys.readouterr().err.strip()
    assert err == (
        "swarmshare keygen: --tls-host: not a DNS name or an IP address: 'not a host' "
        "(e.g. ground-1, 10.0.0.5)"
    )
    assert not out.exists()
    assert main(["keygen", "--out", str(out), "--tls-host", "ground-1"]) == 2
    assert "--tls-host: names the router's certificate hosts: it needs --tls" in (
        capsys.readouterr().err
    )
    assert not out.exists()
    with pytest.raises(ConfigError):
        keygen(out, servers=3, agents=1, tls=True, router_hosts=["-leading-dash"])


# --- mutual TLS and the ACL on loopback ---------------------------------------------------------


@pytest.fixture(scope="module")
def mtls_router(mission_keys: Path, tmp_path_factory: pytest.TempPathFactory) -> Iterator[str]:
    """deploy/zenoh/router-mtls.json5, its paths pointed at the test's keys; the endpoint."""
    with running_router(mission_keys, tmp_path_factory, acl=True) as endpoint:
        yield endpoint


@contextlib.contextmanager
def running_router(keys: Path, tmp: pytest.TempPathFactory, *, acl: bool) -> Iterator[str]:
    """A router from the config keygen wrote into ``keys`` (the shipped one, with the test's
    paths: see test_the_shipped_router_config_is_the_one_keygen_writes), on a free port."""
    text = (keys / "tls" / ROUTER_CONFIG_FILE).read_text()
    assert text.count(INSTALLED_KEYS) == 4  # the header's mention and three files
    text = text.replace(INSTALLED_KEYS, str(keys))
    if not acl:
        acl_on = '"access_control": {\n    "enabled": true,'
        assert acl_on in text
        text = text.replace(acl_on, acl_on.replace("true", "false"))
    path = tmp.mktemp("router") / "router.json5"
    path.write_text(text)
    endpoint = f"tls/127.0.0.1:{free_port()}"
    router = Router(router_config([endpoint], config_file=path))
    try:
        yield endpoint
    finally:
        router.close()


def client(endpoint: str, tls: TlsConfig) -> NetworkConfig:
    return NetworkConfig(mode="client", connect=(endpoint,), tls=tls)


TOPICS = Topics("paper")


async def published_until_received(
    publisher: Transport, key: str, received: asyncio.Queue[tuple[str, bytes]], timeout_s: float
) -> tuple[str, bytes] | None:
    """Publish on ``key`` every 0.1 s until something arrives (or ``timeout_s`` passes).

    Repeating covers the moment a fresh subscription takes to reach the router.
    """
    deadline = asyncio.get_running_loop().time() + timeout_s
    while (left := deadline - asyncio.get_running_loop().time()) > 0:
        publisher.put(key, b"share")
        try:
            return await asyncio.wait_for(received.get(), min(0.1, left))
        except TimeoutError:
            continue
    return None


def test_a_node_with_a_mission_certificate_publishes_subscribes_and_is_seen_alive(
    mission_keys: Path, mtls_router: str
) -> None:
    async def go() -> None:
        loop = asyncio.get_running_loop()
        received: asyncio.Queue[tuple[str, bytes]] = asyncio.Queue()
        alive: asyncio.Queue[tuple[str, bool]] = asyncio.Queue()
        server = Transport(client(mtls_router, tls_paths(mission_keys, "server-0")), loop)
        agent = Transport(client(mtls_router, tls_paths(mission_keys, "agent-0")), loop)
        try:
            server.subscribe(TOPICS.all("in"), lambda k, d: received.put_nowait((k, d)))
            server.watch_liveliness(TOPICS.all("live"), lambda k, a: alive.put_nowait((k, a)))
            agent.declare_token(f"{TOPICS.prefix}/live/agent-0")
            key = TOPICS.inputs("agent-0")
            got = await published_until_received(agent, key, received, DELIVERY_TIMEOUT_S)
            assert got == (key, b"share")
            token = await asyncio.wait_for(alive.get(), DELIVERY_TIMEOUT_S)
            assert token == (f"{TOPICS.prefix}/live/agent-0", True)
        finally:
            agent.close()
            server.close()

    asyncio.run(go())


def _refused(endpoint: str, tls: TlsConfig) -> None:
    async def go() -> None:
        with pytest.raises(JoinError, match=r"cannot join Zenoh through tls/.*Unable to connect"):
            Transport(client(endpoint, tls), asyncio.get_running_loop()).close()

    asyncio.run(go())


def test_a_client_without_a_certificate_cannot_join(mission_keys: Path, mtls_router: str) -> None:
    # It trusts the router (the mission's CA) but has no certificate to show: the router ends
    # the TLS handshake, so the session never opens and nothing can be sent or received.
    _refused(mtls_router, TlsConfig(root_ca=tls_paths(mission_keys, "agent-0").root_ca))


def test_a_certificate_from_another_ca_cannot_join(
    mission_keys: Path, foreign_keys: Path, mtls_router: str
) -> None:
    # It trusts the router, but its own certificate chains to another CA: refused by the router.
    foreign = tls_paths(foreign_keys, "agent-0")
    ours = tls_paths(mission_keys, "agent-0")
    _refused(mtls_router, TlsConfig(root_ca=ours.root_ca, cert=foreign.cert, key=foreign.key))


def test_a_client_of_another_mission_does_not_trust_the_router(
    foreign_keys: Path, mtls_router: str
) -> None:
    # Everything from the other mission's CA: the client itself rejects the router's certificate.
    _refused(mtls_router, tls_paths(foreign_keys, "agent-0"))


async def _deliveries(endpoint: str, keys: Path, publisher_name: str, key: str) -> bool:
    """Whether server-0 receives what ``publisher_name`` publishes on ``key``."""
    loop = asyncio.get_running_loop()
    received: asyncio.Queue[tuple[str, bytes]] = asyncio.Queue()
    server = Transport(client(endpoint, tls_paths(keys, "server-0")), loop)
    publisher = Transport(client(endpoint, tls_paths(keys, publisher_name)), loop)
    try:
        server.subscribe(key, lambda k, d: received.put_nowait((k, d)))
        got = await published_until_received(publisher, key, received, NEGATIVE_WAIT_S)
        return got is not None
    finally:
        publisher.close()
        server.close()


def test_the_shipped_router_config_is_the_one_keygen_writes(mission_keys: Path) -> None:
    """deploy/zenoh/router-mtls.json5 is keygen's file for the paper topology, byte for byte;
    another topology gets its own from keygen."""
    shipped = MTLS_ROUTER.read_text()
    assert shipped == router_mtls_config(SERVERS, AGENTS)
    assert (mission_keys / "tls" / ROUTER_CONFIG_FILE).read_text() == shipped
    config = zenoh.Config.from_file(str(MTLS_ROUTER))
    subjects = yaml.safe_load(config.get_json("access_control/subjects"))
    assert sorted(subjects[0]["cert_common_names"]) == sorted(node_names(SERVERS, AGENTS))
    assert yaml.safe_load(config.get_json("access_control/default_permission")) == "deny"
    other = router_mtls_config(4, 2)
    assert '"cert_common_names": ["agent-1"]' in other and "server-4" not in other


def test_the_acl_denies_keys_outside_swarmshare(mission_keys: Path, mtls_router: str) -> None:
    # agent-0 is a mission node with a valid certificate: it joins, and its mission traffic
    # passes (previous tests), but a subscription and puts on another key are dropped.
    assert not asyncio.run(_deliveries(mtls_router, mission_keys, "agent-0", "elsewhere/x"))
    assert asyncio.run(_deliveries(mtls_router, mission_keys, "agent-0", TOPICS.inputs("agent-0")))


def test_the_acl_denies_certificates_that_are_not_mission_nodes(
    mission_keys: Path, mtls_router: str
) -> None:
    # The router's certificate comes from the mission's CA, so its holder joins, but its
    # common name is not a node's: the ACL lets none of its traffic through.
    assert not asyncio.run(_deliveries(mtls_router, mission_keys, ROUTER, TOPICS.inputs("agent-0")))


def test_a_certificate_speaks_only_as_its_own_node(mission_keys: Path, mtls_router: str) -> None:
    # agent-2's holder has a valid mission certificate, but the router knows it as agent-2:
    # its puts on agent-1's input key and on server-3's output key are dropped.
    assert asyncio.run(_deliveries(mtls_router, mission_keys, "agent-2", TOPICS.inputs("agent-2")))
    assert not asyncio.run(
        _deliveries(mtls_router, mission_keys, "agent-2", TOPICS.inputs("agent-1"))
    )
    assert not asyncio.run(
        _deliveries(mtls_router, mission_keys, "agent-2", TOPICS.outputs("server-3"))
    )
    assert asyncio.run(
        _deliveries(mtls_router, mission_keys, "server-3", TOPICS.outputs("server-3"))
    )


def test_a_certificate_declares_liveliness_tokens_only_as_its_own_node(
    mission_keys: Path, mtls_router: str
) -> None:
    async def seen(holder: str, key: str) -> bool:
        loop = asyncio.get_running_loop()
        alive: asyncio.Queue[tuple[str, bool]] = asyncio.Queue()
        watcher = Transport(client(mtls_router, tls_paths(mission_keys, "server-0")), loop)
        speaker = Transport(client(mtls_router, tls_paths(mission_keys, holder)), loop)
        try:
            watcher.watch_liveliness(
                f"{TOPICS.prefix}/ready/**", lambda k, a: alive.put_nowait((k, a))
            )
            speaker.declare_token(key)
            try:
                got = await asyncio.wait_for(alive.get(), NEGATIVE_WAIT_S * 2)
            except TimeoutError:
                return False
            return got == (key, True)
        finally:
            speaker.close()
            watcher.close()

    assert asyncio.run(seen("server-5", f"{TOPICS.prefix}/ready/server-5/1/ab"))
    assert not asyncio.run(seen("agent-2", f"{TOPICS.prefix}/ready/server-5/1/ab"))


def test_a_node_refuses_to_start_with_another_nodes_certificate(mission_keys: Path) -> None:
    check_certificate(tls_paths(mission_keys, "agent-2"), "agent-2")
    with pytest.raises(
        ConfigError, match=r"agent-1\.pem is the certificate of agent-1, not of agent-2"
    ):
        check_certificate(tls_paths(mission_keys, "agent-1"), "agent-2")
    ca = tls_paths(mission_keys, "agent-2").root_ca
    with pytest.raises(ConfigError, match=r"ca\.pem is the certificate of swarmshare CA, not of"):
        check_certificate(TlsConfig(root_ca=ca, cert=ca, key=ca), "agent-2")
    garbage = mission_keys.parent / "garbage.pem"
    garbage.write_text("not a certificate")
    with pytest.raises(ConfigError, match=r"garbage\.pem: not a readable PEM certificate"):
        check_certificate(TlsConfig(root_ca=ca, cert=garbage, key=garbage), "agent-2")


def test_the_acl_is_what_stops_it(
    mission_keys: Path, tmp_path_factory: pytest.TempPathFactory
) -> None:
    # The same router config with access_control disabled delivers both: the denials above
    # come from the ACL, and NEGATIVE_WAIT_S is ample for a message that is not stopped.
    with running_router(mission_keys, tmp_path_factory, acl=False) as endpoint:
        assert asyncio.run(_deliveries(endpoint, mission_keys, "agent-0", "elsewhere/x"))
        assert asyncio.run(_deliveries(endpoint, mission_keys, ROUTER, TOPICS.inputs("agent-0")))
        assert asyncio.run(_deliveries(endpoint, mission_keys, "agent-2", TOPICS.inputs("agent-1")))


def test_every_package_of_the_code_is_in_the_distribution() -> None:
    """pyproject.toml lists the packages (the folders map onto swarmshare.*): a new folder
    left out would be missing from every install but the editable one."""
    listed = set(
        tomllib.loads((ROOT / "pyproject.toml").read_text())["tool"]["setuptools"]["packages"]
    )
    found = {
        "swarmshare." + ".".join(init.parent.relative_to(ROOT).parts)
        for top in ("protocol", "services")
        for init in (ROOT / top).rglob("__init__.py")
    }
    assert found <= listed, sorted(found - listed)
