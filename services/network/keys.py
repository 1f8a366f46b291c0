"""Node key provisioning (the ``swarmshare keygen`` backend) and loading keys back.

:func:`keygen` fills one directory (created with mode 0700):

- ``<node>.key`` for every server and agent: the node's private keys
  (:meth:`protocol.crypto.NodeKeys.to_private_bytes`), mode 0600;
- ``roster.bin``: every node's public keys (:meth:`protocol.crypto.Roster.to_bytes`), mode 0644;
- with ``tls``, a ``tls/`` folder (mode 0700) for Zenoh TLS / mutual TLS: ``ca.pem``, a CA
  certificate, and for every node and for the router ``<name>.pem`` (a certificate the CA
  signed, common name = the node's name) and ``<name>.key`` (its ECDSA P-256 private key,
  PKCS #8 PEM, mode 0600). The CA's private key is never written: it signs these certificates
  and is discarded, so nobody can issue another one; adding a node means a new keygen, as it
  does for the node keys. With them, ``tls/router-mtls.json5``: the router's Zenoh config for
  this topology (:func:`router_mtls_config`): mutual TLS, and an access-control list that lets
  each certificate speak only as its own node.

In a deployment each node gets only its own ``.key`` file and the roster (and, for TLS,
``tls/ca.pem`` and its own ``tls/<node>.pem`` and ``tls/<node>.key``; the router
``tls/ca.pem``, ``tls/router.pem`` and ``tls/router.key``). As ssh does, loading refuses a key
file that group or others can access (it would leak the node's identity) and a roster that
group or others can write (anyone could substitute a peer's public keys).
"""

from __future__ import annotations

import contextlib
import datetime
import ipaddress
import json
import os
import re
import stat
import tempfile
from collections.abc import Sequence
from pathlib import Path
from typing import Final

from cryptography import x509
from cryptography.hazmat.primitives import hashes, serialization
from cryptography.hazmat.primitives.asymmetric import ec
from cryptography.x509.oid import ExtendedKeyUsageOID, NameOID

from swarmshare.protocol.crypto import NodeKeys, Roster
from swarmshare.protocol.errors import ConfigError
from swarmshare.protocol.parties import agent_name, server_name
from swarmshare.services.config import MAX_AGENTS, MAX_SERVERS, MIN_SERVERS, TlsConfig

ROSTER_FILE: Final = "roster.bin"
KEY_SUFFIX: Final = ".key"
TLS_DIR: Final = "tls"
CA_FILE: Final = "ca.pem"
CERT_SUFFIX: Final = ".pem"
ROUTER: Final = "router"
#: Names every TLS certificate answers to besides its own: a node or router on this machine.
LOCAL_HOSTS: Final = ("localhost", "127.0.0.1")
TLS_VALID_DAYS: Final = 365
#: The router's Zenoh config that keygen writes into ``tls/`` (deploy/zenoh has the paper's).
ROUTER_CONFIG_FILE: Final = "router-mtls.json5"
#: Where the deployment guide installs a node's (and the router's) ``tls/`` folder.
INSTALLED_TLS_DIR: Final = "/var/lib/swarmshare/keys/tls"
ROUTER_PORT: Final = 7447

_KEYS_DIR: Final = "files.keys_dir"
_NODE: Final = re.compile(r"[A-Za-z0-9_-]{1,64}")
# Key files and rosters are small; a bound keeps a wrong path from being read whole.
_MAX_FILE_BYTES: Final = 16 * 1024 * 1024
_DNS_NAME: Final = re.compile(
    r"(?=.{1,253}$)[A-Za-z0-9](?:[A-Za-z0-9-]{0,61}[A-Za-z0-9])?"
    r"(?:\.[A-Za-z0-9](?:[A-Za-z0-9-]{0,61}[A-Za-z0-9])?)*"
)
# Certificates start a little in the past: a drone's clock may lag the provisioning machine's.
_CLOCK_SKEW: Final = datetime.timedelta(minutes=10)


def node_names(servers: int, agents: int) -> tuple[str, ...]:
    """Names of every node of a topology: servers first, then agents.

    Parameters
    ----------
    servers:
        Number of servers, 3..64.
    agents:
        Number of agents, 1..64.

    Returns
    -------
    tuple of str
        ``("server-0", ..., "agent-0", ...)``.

    Raises
    ------
    ConfigError
        Keyed ``protocol.servers`` or ``mission.agents`` if a count is out of range.
    """
    _check_count("protocol.servers", servers, MIN_SERVERS, MAX_SERVERS)
    _check_count("mission.agents", agents, 1, MAX_AGENTS)
    return (
        *(server_name(j) for j in range(servers)),
        *(agent_name(i) for i in range(agents)),
    )


def key_path(keys_dir: Path, node: str) -> Path:
    """Path of a node's private key file, ``<keys_dir>/<node>.key``.

    Raises
    ------
    ConfigError
        If ``node`` is not 1–64 characters of letters, digits, ``_`` and ``-`` (so it cannot
        name a file outside ``keys_dir``).
    """
    if not isinstance(node, str) or not _NODE.fullmatch(node):
        raise ConfigError("node", f"not a node name: {node!r}")
    return keys_dir / f"{node}{KEY_SUFFIX}"


def roster_path(keys_dir: Path) -> Path:
    """Path of the roster, ``<keys_dir>/roster.bin``."""
    return keys_dir / ROSTER_FILE


def tls_paths(keys_dir: Path, name: str) -> TlsConfig:
    """Where :func:`keygen` puts the TLS material of a node or of the router.

    Parameters
    ----------
    keys_dir:
        Directory written by :func:`keygen` with ``tls=True``.
    name:
        A node name (``"agent-2"``) or ``"router"``.

    Returns
    -------
    TlsConfig
        ``<keys_dir>/tls/ca.pem``, ``<keys_dir>/tls/<name>.pem`` and
        ``<keys_dir>/tls/<name>.key``: what ``[network.tls]`` (or the router's Zenoh config)
        should point at.

    Raises
    ------
    ConfigError
        If ``name`` is not a valid node name (see :func:`key_path`).
    """
    cert, key = _tls_files(keys_dir, name)
    return TlsConfig(root_ca=keys_dir / TLS_DIR / CA_FILE, cert=cert, key=key)


def check_certificate(tls: TlsConfig | None, node: str) -> None:
    """A node presents its own TLS certificate: its common name is the node's name.

    The router's access-control list knows a node by that name, so a node started with
    another's certificate would speak to the network as that other node.

    Raises
    ------
    ConfigError
        Keyed ``network.tls.cert`` if the file cannot be read as a PEM certificate, or names
        another node.
    """
    if tls is None or tls.cert is None:
        return
    try:
        cert = x509.load_pem_x509_certificate(tls.cert.read_bytes())
    except (OSError, ValueError) as error:
        raise ConfigError(
            "network.tls.cert", f"{tls.cert}: not a readable PEM certificate ({error})"
        ) from None
    names = [a.value for a in cert.subject.get_attributes_for_oid(NameOID.COMMON_NAME)]
    if names != [node]:
        raise ConfigError(
            "network.tls.cert",
            f"{tls.cert} is the certificate of {', '.join(map(str, names)) or 'no one'}, "
            f"not of {node}",
        )


def _tls_files(keys_dir: Path, name: str) -> tuple[Path, Path]:
    key = key_path(keys_dir / TLS_DIR, name)
    return key.with_suffix(CERT_SUFFIX), key


# --- writing ------------------------------------------------------------------------------------


def keygen(
    keys_dir: Path,
    *,
    servers: int,
    agents: int,
    overwrite: bool = False,
    tls: bool = False,
    router_hosts: Sequence[str] = (),
) -> Roster:
    """Generate keys for every node of a topology and write them with the roster.

    Each file is written to a temporary file in ``keys_dir`` and renamed into place, so a
    crash leaves either the old file or the new one, never half of one. The roster is written
    last.

    Parameters
    ----------
    keys_dir:
        Directory to fill; created with mode 0700 if missing (an existing one is left as it is).
    servers:
        Number of servers, 3..64.
    agents:
        Number of agents, 1..64.
    overwrite:
        Replace existing key files and roster (and TLS files). Every node must then get its
        new files.
    tls:
        Also write a CA and a certificate and key per node and for the router (module
        docstring), for Zenoh TLS and mutual TLS.
    router_hosts:
        DNS names and IP addresses the router's certificate is valid for, besides
        ``router``, ``localhost`` and ``127.0.0.1`` (clients check the name they connect to).

    Returns
    -------
    Roster
        The public keys of every node.

    Raises
    ------
    ConfigError
        If a count is out of range, a router host is neither a DNS name nor an IP address, the
        directory already holds keys of one of the nodes (or a roster, or TLS files) and
        ``overwrite`` is false, or a file cannot be written.
    """
    nodes = node_names(servers, agents)
    hosts = _check_hosts((ROUTER, *LOCAL_HOSTS, *router_hosts))
    _make_dir(keys_dir)
    if not overwrite:
        _refuse_existing(keys_dir, nodes, tls=tls)
    keys = [NodeKeys.generate(node) for node in nodes]
    for k in keys:
        _write_atomic(key_path(keys_dir, k.node), k.to_private_bytes(), mode=0o600)
    if tls:
        _write_tls(keys_dir, {ROUTER: hosts, **{n: (n, *LOCAL_HOSTS) for n in nodes}})
        config = router_mtls_config(servers, agents).encode()
        _write_atomic(keys_dir / TLS_DIR / ROUTER_CONFIG_FILE, config, mode=0o644)
    roster = Roster(k.public() for k in keys)
    _write_atomic(roster_path(keys_dir), roster.to_bytes(), mode=0o644)
    _sync_dir(keys_dir)
    return roster


def router_mtls_config(servers: int, agents: int, *, tls_dir: str = INSTALLED_TLS_DIR) -> str:
    """The router's Zenoh config (JSON5) for a topology: mutual TLS and a per-node ACL.

    - Only TLS links, and only from clients whose certificate chains to the mission's CA in
      ``tls_dir``: a client without one, or with one from another CA, fails the handshake.
    - Every mission node (by its certificate's common name) may subscribe to, query and
      receive anything under ``swarmshare/**``, but put samples and declare liveliness tokens
      only on its own keys, ``swarmshare/<mission>/<kind>/<node>[/...]``: a certificate
      cannot speak as another node, whatever keys its holder has. Everything else, and every
      other certificate (the router's own, say), is denied.

    Raises
    ------
    ConfigError
        If a count is out of range.
    """
    nodes = node_names(servers, agents)
    listen = ["declare_subscriber", "declare_liveliness_subscriber", "liveliness_query"]
    rules: list[dict[str, object]] = [
        {
            "id": "listen",
            "permission": "allow",
            "flows": ["ingress", "egress"],
            "messages": listen,
            "key_exprs": ["swarmshare/**"],
        },
        {
            "id": "receive",
            "permission": "allow",
            "flows": ["egress"],
            "messages": ["put", "liveliness_token"],
            "key_exprs": ["swarmshare/**"],
        },
    ]
    subjects: list[dict[str, object]] = [{"id": "nodes", "cert_common_names": list(nodes)}]
    policies: list[dict[str, object]] = [{"rules": ["listen", "receive"], "subjects": ["nodes"]}]
    for node in nodes:
        rules.append(
            {
                "id": f"speak as {node}",
                "permission": "allow",
                "flows": ["ingress"],
                "messages": ["put", "liveliness_token"],
                "key_exprs": [f"swarmshare/*/*/{node}/**"],
            }
        )
        subjects.append({"id": node, "cert_common_names": [node]})
        policies.append({"rules": [f"speak as {node}"], "subjects": [node]})
    config = {
        "mode": "router",
        "listen": {"endpoints": [f"tls/0.0.0.0:{ROUTER_PORT}"]},
        "scouting": {"multicast": {"enabled": False}},
        "transport": {
            "link": {
                "protocols": ["tls"],
                "tls": {
                    "root_ca_certificate": f"{tls_dir}/{CA_FILE}",
                    "listen_certificate": f"{tls_dir}/{ROUTER}{CERT_SUFFIX}",
                    "listen_private_key": f"{tls_dir}/{ROUTER}{KEY_SUFFIX}",
                    "enable_mtls": True,
                    # drop a link when the peer's certificate expires
                    "close_link_on_expiration": True,
                },
            }
        },
        "access_control": {
            "enabled": True,
            "default_permission": "deny",
            "rules": rules,
            "subjects": subjects,
            "policies": policies,
        },
    }
    listen_at = f"tls/0.0.0.0:{ROUTER_PORT}"
    header = (
        f"// Zenoh router of a swarmshare mission ({servers} servers, {agents} agents), written\n"
        "// by `swarmshare keygen --tls`: mutual TLS with the mission's CA, and an access-control\n"
        "// list that lets each node's certificate subscribe to the mission's keys but speak only\n"
        "// on its own, swarmshare/<mission>/<kind>/<node>. The TLS files are read from\n"
        f"// {tls_dir}/ (keygen's tls/ folder, installed as the deployment guide says).\n"
        "//\n"
        f"//   swarmshare router --listen {listen_at} --zenoh-config {ROUTER_CONFIG_FILE}\n"
        f"//   zenohd -c {ROUTER_CONFIG_FILE}\n"
    )
    return header + _json_text(config, 0) + "\n"


def _json_text(value: object, indent: int, start: int | None = None, width: int = 100) -> str:
    """``value`` as JSON at ``indent``, each object or array on one line where that fits in
    ``width`` (its first line starts at column ``start``, by default ``indent``)."""
    flat = json.dumps(value, separators=(", ", ": "))
    column = indent if start is None else start
    if column + len(flat) <= width or not isinstance(value, dict | list):
        return flat
    inner = " " * (indent + 2)
    if isinstance(value, dict):
        items = []
        for k, v in value.items():
            head = f"{inner}{json.dumps(k)}: "
            items.append(head + _json_text(v, indent + 2, len(head), width))
        return "{\n" + ",\n".join(items) + "\n" + " " * indent + "}"
    items = [inner + _json_text(v, indent + 2, None, width) for v in value]
    return "[\n" + ",\n".join(items) + "\n" + " " * indent + "]"


def _check_count(key: str, value: int, low: int, high: int) -> None:
    if type(value) is not int or not low <= value <= high:
        raise ConfigError(key, f"must be an integer in [{low}, {high}], got {value!r}")


def _make_dir(keys_dir: Path) -> None:
    try:
        keys_dir.mkdir(mode=0o700, parents=True, exist_ok=True)
    except OSError as exc:
        raise ConfigError(_KEYS_DIR, f"cannot create {keys_dir}: {exc.strerror or exc}") from exc


def provisioned(keys_dir: Path, *, servers: int, agents: int, tls: bool = False) -> bool:
    """Whether ``keys_dir`` holds every file :func:`keygen` writes for this topology.

    ``swarmshare keygen --if-missing`` uses it so that a one-shot container or a first-boot
    unit provisions once and keeps the keys on later starts.

    Raises
    ------
    ConfigError
        If a count is out of range.
    """
    return all(p.is_file() for p in _written(keys_dir, node_names(servers, agents), tls=tls))


def _written(keys_dir: Path, nodes: tuple[str, ...], *, tls: bool) -> list[Path]:
    paths = [*(key_path(keys_dir, node) for node in nodes), roster_path(keys_dir)]
    if tls:
        paths += [p for name in (ROUTER, *nodes) for p in _tls_files(keys_dir, name)]
        paths += [keys_dir / TLS_DIR / CA_FILE, keys_dir / TLS_DIR / ROUTER_CONFIG_FILE]
    return paths


def _refuse_existing(keys_dir: Path, nodes: tuple[str, ...], *, tls: bool) -> None:
    paths = _written(keys_dir, nodes, tls=tls)
    existing = [str(p.relative_to(keys_dir)) for p in paths if p.exists() or p.is_symlink()]
    if existing:
        more = f" and {len(existing) - 3} more" if len(existing) > 3 else ""
        raise ConfigError(
            _KEYS_DIR,
            f"{keys_dir} already holds {', '.join(existing[:3])}{more}; refusing to overwrite "
            "keys (new keys invalidate every node's old ones): remove them, or overwrite "
            "deliberately (swarmshare keygen --force)",
        )


def _check_hosts(hosts: Sequence[str]) -> tuple[str, ...]:
    for host in hosts:
        if not isinstance(host, str) or not (_is_ip(host) or _DNS_NAME.fullmatch(host)):
            raise ConfigError(
                "--tls-host", f"not a DNS name or an IP address: {host!r} (e.g. ground-1, 10.0.0.5)"
            )
    return tuple(dict.fromkeys(hosts))


def _is_ip(host: str) -> bool:
    try:
        ipaddress.ip_address(host)
    except ValueError:
        return False
    return True


def _write_tls(keys_dir: Path, hosts_of: dict[str, tuple[str, ...]]) -> None:
    """A throw-away CA, then a certificate and key for each name, valid for its hosts."""
    folder = keys_dir / TLS_DIR
    _make_dir(folder)
    now = datetime.datetime.now(datetime.UTC) - _CLOCK_SKEW
    ca_key = ec.generate_private_key(ec.SECP256R1())
    ca_name = _common_name("swarmshare CA")
    ca = (
        _builder(ca_name, ca_name, ca_key.public_key(), now)
        .add_extension(x509.BasicConstraints(ca=True, path_length=0), critical=True)
        .add_extension(_key_usage(cert_sign=True), critical=True)
        .sign(ca_key, hashes.SHA256())
    )
    for name, hosts in hosts_of.items():
        key = ec.generate_private_key(ec.SECP256R1())
        cert = _issue(ca_key, ca_name, _common_name(name), key.public_key(), hosts, now)
        cert_path, private_path = _tls_files(keys_dir, name)
        private = key.private_bytes(
            serialization.Encoding.PEM,
            serialization.PrivateFormat.PKCS8,
            serialization.NoEncryption(),
        )
        _write_atomic(private_path, private, mode=0o600)
        _write_atomic(cert_path, cert.public_bytes(serialization.Encoding.PEM), mode=0o644)
    _write_atomic(folder / CA_FILE, ca.public_bytes(serialization.Encoding.PEM), mode=0o644)
    _sync_dir(folder)


def _issue(
    ca_key: ec.EllipticCurvePrivateKey,
    ca_name: x509.Name,
    subject: x509.Name,
    key: ec.EllipticCurvePublicKey,
    hosts: tuple[str, ...],
    now: datetime.datetime,
) -> x509.Certificate:
    """An end-entity certificate for TLS clients and servers, signed by the CA."""
    usage = [ExtendedKeyUsageOID.SERVER_AUTH, ExtendedKeyUsageOID.CLIENT_AUTH]
    return (
        _builder(subject, ca_name, key, now)
        .add_extension(x509.BasicConstraints(ca=False, path_length=None), critical=True)
        .add_extension(_key_usage(cert_sign=False), critical=True)
        .add_extension(x509.ExtendedKeyUsage(usage), critical=False)
        .add_extension(x509.SubjectAlternativeName([_san(h) for h in hosts]), critical=False)
        .add_extension(
            x509.AuthorityKeyIdentifier.from_issuer_public_key(ca_key.public_key()),
            critical=False,
        )
        .sign(ca_key, hashes.SHA256())
    )


def _common_name(name: str) -> x509.Name:
    return x509.Name([x509.NameAttribute(NameOID.COMMON_NAME, name)])


def _builder(
    subject: x509.Name, issuer: x509.Name, key: ec.EllipticCurvePublicKey, now: datetime.datetime
) -> x509.CertificateBuilder:
    return (
        x509.CertificateBuilder()
        .subject_name(subject)
        .issuer_name(issuer)
        .public_key(key)
        .serial_number(x509.random_serial_number())
        .not_valid_before(now)
        .not_valid_after(now + datetime.timedelta(days=TLS_VALID_DAYS))
        .add_extension(x509.SubjectKeyIdentifier.from_public_key(key), critical=False)
    )


def _key_usage(*, cert_sign: bool) -> x509.KeyUsage:
    return x509.KeyUsage(
        digital_signature=not cert_sign,
        content_commitment=False,
        key_encipherment=False,
        data_encipherment=False,
        key_agreement=False,
        key_cert_sign=cert_sign,
        crl_sign=cert_sign,
        encipher_only=False,
        decipher_only=False,
    )


def _san(host: str) -> x509.GeneralName:
    if _is_ip(host):
        return x509.IPAddress(ipaddress.ip_address(host))
    return x509.DNSName(host)


def _write_atomic(path: Path, data: bytes, *, mode: int) -> None:
    try:
        fd, tmp = tempfile.mkstemp(dir=path.parent, prefix=f".{path.name}.", suffix=".tmp")
    except OSError as exc:
        raise ConfigError(_KEYS_DIR, f"cannot write in {path.parent}: {exc.strerror}") from exc
    try:
        with os.fdopen(fd, "wb") as f:
            os.fchmod(f.fileno(), mode)
            f.write(data)
            f.flush()
            os.fsync(f.fileno())
        os.replace(tmp, path)
    except OSError as exc:
        with contextlib.suppress(OSError):
            os.unlink(tmp)
        raise ConfigError(_KEYS_DIR, f"cannot write {path}: {exc.strerror or exc}") from exc


def _sync_dir(directory: Path) -> None:
    # Makes the renames durable; not every file system lets a directory be fsync'ed.
    with contextlib.suppress(OSError):
        fd = os.open(directory, os.O_RDONLY)
        try:
            os.fsync(fd)
        finally:
            os.close(fd)


# --- reading ------------------------------------------------------------------------------------


def load_node_keys(keys_dir: Path, node: str) -> NodeKeys:
    """Load one node's private keys.

    Parameters
    ----------
    keys_dir:
        Directory written by :func:`keygen`.
    node:
        Node name (``"server-3"``).

    Returns
    -------
    NodeKeys
        The node's keys.

    Raises
    ------
    ConfigError
        Keyed ``files.keys_dir`` if there is no key file for the node; keyed by the file's
        path if it is not a regular file, group or others can access it, someone other than
        this user or root owns it, it cannot be read, or it is corrupt or holds another
        node's keys; keyed by the folder if group or others can write it or someone other
        than this user or root owns it.
    """
    path = key_path(keys_dir, node)
    data = _read_checked(path, what=f"key file for {node}", private=True)
    try:
        return NodeKeys.from_private_bytes(node, data)
    except (ConfigError, ValueError) as exc:
        raise ConfigError(str(path), f"corrupt key file: {exc}") from exc


def load_roster(keys_dir: Path) -> Roster:
    """Load the roster of public keys.

    Parameters
    ----------
    keys_dir:
        Directory written by :func:`keygen`.

    Returns
    -------
    Roster
        Every provisioned node's public keys.

    Raises
    ------
    ConfigError
        Keyed ``files.keys_dir`` if there is no roster; keyed by the file's path if it is not a
        regular file, group or others can write it, someone other than this user or root
        owns it, it cannot be read, or it is corrupt; keyed by the folder as for
        :func:`load_node_keys`.
    """
    path = roster_path(keys_dir)
    data = _read_checked(path, what="roster", private=False)
    try:
        return Roster.from_bytes(data)
    except (ConfigError, ValueError) as exc:
        raise ConfigError(str(path), f"corrupt roster: {exc}") from exc


def check_roster(roster: Roster, servers: int, agents: int) -> None:
    """Check that a roster lists every node of the configured topology.

    Extra nodes (say, from a larger earlier topology) are allowed.

    Parameters
    ----------
    roster:
        The loaded roster.
    servers, agents:
        The configured counts (``protocol.servers``, ``mission.agents``).

    Raises
    ------
    ConfigError
        Keyed ``files.keys_dir``, naming the missing nodes.
    """
    missing = [node for node in node_names(servers, agents) if node not in roster]
    if missing:
        raise ConfigError(
            _KEYS_DIR,
            f"the roster lacks {', '.join(missing)} (configured: {servers} servers, {agents} "
            "agents); run 'swarmshare keygen' for this topology",
        )


def _read_checked(path: Path, *, what: str, private: bool) -> bytes:
    try:
        with path.open("rb") as f:
            _check_mode(path, os.fstat(f.fileno()), private=private)
            _check_folder(path.parent)
            data = f.read(_MAX_FILE_BYTES + 1)
    except FileNotFoundError:
        raise ConfigError(_KEYS_DIR, f"no {what} at {path}; run 'swarmshare keygen'") from None
    except OSError as exc:
        raise ConfigError(str(path), f"cannot read the {what}: {exc.strerror or exc}") from exc
    if len(data) > _MAX_FILE_BYTES:
        raise ConfigError(str(path), f"corrupt {what}: larger than {_MAX_FILE_BYTES} bytes")
    return data


def _check_owner(path: Path, st: os.stat_result, what: str) -> None:
    """Keys are trusted only from files and folders this user (or root) owns: their owner
    could replace them."""
    me = os.geteuid()
    if st.st_uid not in (me, 0):
        raise ConfigError(
            str(path),
            f"{what} is owned by uid {st.st_uid}, not by this user (uid {me}) or root: its "
            f"owner could replace the keys; run 'chown {me} {path}'",
        )


def _check_folder(folder: Path) -> None:
    st = os.stat(folder)
    _check_owner(folder, st, "the keys folder")
    mode = stat.S_IMODE(st.st_mode)
    if mode & 0o022:
        raise ConfigError(
            str(folder),
            f"permissions {mode:04o} are too open: group or others could replace the keys "
            f"in this folder; run 'chmod go-w {folder}'",
        )


def _check_mode(path: Path, st: os.stat_result, *, private: bool) -> None:
    if not stat.S_ISREG(st.st_mode):
        raise ConfigError(str(path), "not a regular file")
    _check_owner(path, st, "the file")
    mode = stat.S_IMODE(st.st_mode)
    if private and mode & 0o077:
        raise ConfigError(
            str(path),
            f"permissions {mode:04o} are too open: a private key file must not be accessible "
            f"by group or others; run 'chmod 600 {path}'",
        )
    if not private and mode & 0o022:
        raise ConfigError(
            str(path),
            f"permissions {mode:04o} are too open: group or others could replace the public "
            f"keys; run 'chmod 644 {path}'",
        )
