"""The system tools the suite runs, and what a test does when one is missing.

A test that needs a program outside Python (``ip``, ``iptables``, ``docker-compose``,
``faketime``) asks
:func:`require` for it. On a user's machine a missing tool skips that test, naming the tool and
the Debian package that brings it. Under CI (``CI=true``) it fails instead: CI installs every
package in :data:`PACKAGES` (``.ci/run``), so a skip there would hide a missing install step.
What the machine itself cannot provide (a kernel module, a refused namespace) goes through
:func:`unavailable` with ``tool=False`` and skips everywhere, with its reason.

``python -m tests.tools CMD...`` runs a command with every tool of :data:`PACKAGES` hidden from
``PATH``, as on a fresh machine: ``python -m tests.tools make test`` is how to check that the
suite skips (and says why) rather than fails without them. ``python -m tests.tools --install
TOOL...`` installs the packages of the missing ones (``make compose-test`` starts with it).
"""

from __future__ import annotations

import os
import shutil
import subprocess
import sys
import tempfile
from collections.abc import Iterable
from pathlib import Path

import pytest

#: Every system tool a test runs, and the Debian package that installs it.
PACKAGES = {
    "ip": "iproute2",
    "tc": "iproute2",
    "iptables": "iptables",
    "docker-compose": "docker-compose",
    "docker": "docker.io",
    "dockerd": "docker.io",
    "debootstrap": "debootstrap",
    "chromium": "chromium",
    "faketime": "faketime",
}


def in_ci() -> bool:
    """Whether this run is CI's, where a test must not skip for a missing tool."""
    return os.environ.get("CI", "").lower() == "true"


def unavailable(reason: str, *, tool: bool) -> None:
    """Skip this test for ``reason``; fail under CI if it is a missing ``tool``."""
    if tool and in_ci():
        pytest.fail(f"CI must run this test, but {reason}", pytrace=False)
    pytest.skip(reason)


def missing(*tools: str) -> str | None:
    """Why ``tools`` cannot all be run here (each with its package), or ``None`` if they can."""
    absent = [tool for tool in tools if shutil.which(tool) is None]
    if not absent:
        return None
    named = ", ".join(f"'{tool}' (apt-get install {PACKAGES[tool]})" for tool in absent)
    return f"not installed: {named}"


def require(*tools: str) -> None:
    """Skip (or under CI fail) this test unless every one of ``tools`` is on ``PATH``."""
    unknown = [tool for tool in tools if tool not in PACKAGES]
    if unknown:
        raise ValueError(f"add {unknown} to tests.tools.PACKAGES with the package that has it")
    reason = missing(*tools)
    if reason is not None:
        unavailable(reason, tool=True)


def hidden_path(hide: Iterable[str], path: str, shadow: Path) -> str:
    """A ``PATH`` with the programs of ``path`` less ``hide``, as links in ``shadow``."""
    hidden = set(hide)
    for folder in path.split(os.pathsep):
        if not folder or not os.path.isdir(folder):
            continue
        for entry in os.scandir(folder):
            target = shadow / entry.name
            if entry.name in hidden or target.exists() or not os.access(entry.path, os.X_OK):
                continue
            target.symlink_to(entry.path)
    return str(shadow)


def install(tools: Iterable[str]) -> int:
    """Install the Debian packages of whichever of ``tools`` are missing (as root, with
    apt-get); returns the exit code."""
    packages = sorted({PACKAGES[tool] for tool in tools if shutil.which(tool) is None})
    if not packages:
        return 0
    if os.geteuid() != 0:
        print(f"as root: apt-get install {' '.join(packages)}", file=sys.stderr)
        return 1
    env = dict(os.environ, DEBIAN_FRONTEND="noninteractive")
    apt = ["apt-get", "-qq"]
    if subprocess.run([*apt, "update"], env=env, check=False).returncode != 0:
        return 1
    argv = [*apt, "-y", "--no-install-recommends", "install", *packages]
    return subprocess.run(argv, env=env, check=False).returncode


def main(argv: list[str]) -> int:
    if argv[:1] == ["--install"]:
        unknown = [tool for tool in argv[1:] if tool not in PACKAGES]
        if unknown:
            print(f"unknown tools {unknown}: known are {sorted(PACKAGES)}", file=sys.stderr)
            return 2
        return install(argv[1:])
    if not argv:
        print(
            "usage: python -m tests.tools CMD [ARG...]  (CMD with the tools hidden)\n"
            "       python -m tests.tools --install TOOL...  (apt-get their packages)",
            file=sys.stderr,
        )
        return 2
    with tempfile.TemporaryDirectory(prefix="ss-fresh-path-") as shadow:
        env = dict(os.environ, PATH=hidden_path(PACKAGES, os.environ["PATH"], Path(shadow)))
        env.pop("CI", None)
        return subprocess.run(argv, env=env, check=False).returncode


if __name__ == "__main__":
    sys.exit(main(sys.argv[1:]))
