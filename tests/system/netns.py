"""Network namespaces joined by veth pairs, with real link faults, for system tests.

Each :class:`Namespaces` makes uniquely named namespaces (``ss-<tag>-<role>``) and veth pairs
with 10.x addresses that exist only inside them, so no traffic leaves the test's own
namespaces. Faults are applied in the kernel: ``tc netem`` (delay, jitter, loss) where the
kernel has ``sch_netem``, and random loss with an ``iptables`` ``statistic`` rule. Processes
started in a namespace are killed and the namespaces deleted by :meth:`Namespaces.close`.
"""

from __future__ import annotations

import contextlib
import re
import secrets
import signal
import subprocess
import sys
import time
from collections.abc import Iterator
from pathlib import Path

import pytest

from tests.tools import require, unavailable

#: How long a process started in a namespace gets to exit after SIGINT.
STOP_GRACE_S = 10.0


def _run(*argv: str) -> subprocess.CompletedProcess[str]:
    return subprocess.run(argv, capture_output=True, text=True, check=False, timeout=30)


def _must(*argv: str) -> str:
    done = _run(*argv)
    if done.returncode != 0:
        raise RuntimeError(f"{' '.join(argv)} failed ({done.returncode}): {done.stderr.strip()}")
    return done.stdout


def namespaces_unavailable() -> str | None:
    """Why this machine refuses network namespaces, or ``None`` if it makes them.

    Needs ``ip`` (iproute2): ask :func:`tests.tools.require` for it first.
    """
    name = f"ss-probe-{secrets.token_hex(3)}"
    done = _run("ip", "netns", "add", name)
    if done.returncode != 0:
        return f"'ip netns add' refused: {done.stderr.strip()}"
    _run("ip", "netns", "del", name)
    return None


def netem_unavailable() -> str | None:
    """Why ``tc qdisc add ... netem`` does not work here, or ``None`` if it does.

    Needs namespaces and ``tc`` (iproute2).
    """
    name = f"ss-probe-{secrets.token_hex(3)}"
    _must("ip", "netns", "add", name)
    try:
        tc = ["tc", "qdisc", "add", "dev", "lo", "root", "netem", "delay", "1ms"]
        done = _run("ip", "netns", "exec", name, *tc)
    finally:
        _run("ip", "netns", "del", name)
    if done.returncode == 0:
        return None
    error = done.stderr.strip()
    if "qdisc kind is unknown" in error:
        return f"the kernel has no sch_netem (tc: {error})"
    return f"'tc qdisc add ... netem' failed: {error}"


@pytest.fixture
def namespaces() -> Iterator[Namespaces]:
    """A test's namespaces (skipped, or under CI failed, without ``ip``), closed after it."""
    require("ip")
    reason = namespaces_unavailable()
    if reason is not None:
        unavailable(f"network namespaces are not available: {reason}", tool=False)
    ns = Namespaces()
    try:
        yield ns
    finally:
        ns.close()


class Namespaces:
    """A test's network namespaces, links, faults and processes; :meth:`close` undoes all."""

    def __init__(self) -> None:
        self.tag = secrets.token_hex(3)
        self.names: list[str] = []
        self.procs: list[subprocess.Popen[bytes]] = []
        self._links = 0
        self._net = 100 + secrets.randbelow(150)  # second octet of this test's 10.x addresses

    def add(self, role: str) -> str:
        """A new namespace with loopback up."""
        name = f"ss-{self.tag}-{role}"
        _must("ip", "netns", "add", name)
        self.names.append(name)
        _must("ip", "-n", name, "link", "set", "lo", "up")
        return name

    def link(self, a: str, b: str) -> tuple[tuple[str, str], tuple[str, str]]:
        """Join namespaces ``a`` and ``b`` with a veth pair on a fresh /24.

        Returns
        -------
        ((dev_a, addr_a), (dev_b, addr_b))
            Device names and IPv4 addresses on each side.
        """
        k = self._links
        self._links += 1
        dev_a, dev_b = f"v{self.tag}{k}a", f"v{self.tag}{k}b"
        addr_a, addr_b = f"10.{self._net}.{k}.1", f"10.{self._net}.{k}.2"
        _must("ip", "link", "add", dev_a, "type", "veth", "peer", "name", dev_b)
        for ns, dev, addr in ((a, dev_a, addr_a), (b, dev_b, addr_b)):
            _must("ip", "link", "set", dev, "netns", ns)
            _must("ip", "-n", ns, "addr", "add", f"{addr}/24", "dev", dev)
            _must("ip", "-n", ns, "link", "set", dev, "up")
        return (dev_a, addr_a), (dev_b, addr_b)

    def netem(self, ns: str, dev: str, *spec: str) -> None:
        """``tc qdisc add dev <dev> root netem <spec>`` (applies to what ``dev`` sends)."""
        _must("ip", "netns", "exec", ns, "tc", "qdisc", "add", "dev", dev, "root", "netem", *spec)

    def netem_dropped(self, ns: str, dev: str) -> int:
        """Packets netem dropped on ``dev`` so far."""
        stats = _must("ip", "netns", "exec", ns, "tc", "-s", "qdisc", "show", "dev", dev)
        return sum(int(n) for n in re.findall(r"dropped (\d+)", stats))

    def random_loss(self, ns: str, dev: str, probability: float) -> None:
        """Drop each packet ``dev`` sends with ``probability`` (iptables ``statistic``)."""
        rule = ["-o", dev, "-m", "statistic", "--mode", "random", "--probability", str(probability)]
        _must("ip", "netns", "exec", ns, "iptables", "-A", "OUTPUT", *rule, "-j", "DROP")

    def loss_dropped(self, ns: str) -> int:
        """Packets the :meth:`random_loss` rules of ``ns`` dropped so far."""
        table = _must("ip", "netns", "exec", ns, "iptables", "-L", "OUTPUT", "-v", "-n", "-x")
        return sum(int(line.split()[0]) for line in table.splitlines() if " DROP " in line)

    def start(self, ns: str, argv: list[str], log: Path, *, cwd: Path) -> subprocess.Popen[bytes]:
        """Run ``argv`` inside ``ns`` (``ip netns exec`` execs it: the pid is the program's)."""
        with open(log, "wb") as out:
            proc = subprocess.Popen(
                ["ip", "netns", "exec", ns, *argv],
                cwd=cwd,
                stdout=out,
                stderr=subprocess.STDOUT,
                stdin=subprocess.DEVNULL,
            )
        self.procs.append(proc)
        return proc

    def start_router(
        self,
        ns: str,
        listen: list[str],
        log: Path,
        *,
        cwd: Path,
        zenoh_config: Path | None = None,
        timeout_s: float = 30.0,
    ) -> subprocess.Popen[bytes]:
        """``swarmshare router`` in ``ns`` on the ``listen`` endpoints; returns once it listens."""
        argv = [sys.executable, "-m", "swarmshare.services.cli", "router"]
        argv += [arg for endpoint in listen for arg in ("--listen", endpoint)]
        if zenoh_config is not None:
            argv += ["--zenoh-config", str(zenoh_config)]
        proc = self.start(ns, argv, log, cwd=cwd)
        deadline = time.monotonic() + timeout_s
        while "router listening" not in log.read_text(errors="replace"):
            if proc.poll() is not None:
                raise RuntimeError(f"the router exited ({proc.returncode}):\n{log.read_text()}")
            if time.monotonic() > deadline:
                raise RuntimeError(
                    f"the router did not listen in {timeout_s} s:\n{log.read_text()}"
                )
            time.sleep(0.1)
        return proc

    def stop(self, procs: list[subprocess.Popen[bytes]]) -> None:
        """SIGINT ``procs``, then SIGKILL whoever is left after the grace time."""
        for proc in procs:
            if proc.poll() is None:
                proc.send_signal(signal.SIGINT)
        for proc in procs:
            try:
                proc.wait(timeout=STOP_GRACE_S)
            except subprocess.TimeoutExpired:
                proc.kill()
                proc.wait()

    def close(self) -> None:
        """Stop every process started here, then delete the namespaces (and their links)."""
        self.stop(self.procs)
        for name in reversed(self.names):
            with contextlib.suppress(subprocess.SubprocessError):
                _run("ip", "netns", "del", name)
        self.names.clear()
