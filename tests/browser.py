"""Headless Chromium driven over the DevTools protocol, for tests of pages the project writes.

:func:`open_page` starts Debian's ``chromium`` headless on a local file, waits for the page's
load event and returns what a person would see: whether every image loaded (and at what
size), the console's errors and uncaught exceptions, the text, and a PNG screenshot.
Chromium is started as the machine's probe starts it (no sandbox as root, no background
networking: this machine's network is closed) with its own empty profile.
"""

from __future__ import annotations

import base64
import contextlib
import itertools
import json
import shutil
import subprocess
import tempfile
import time
import urllib.request
from dataclasses import dataclass
from pathlib import Path
from typing import Any

from websockets.sync.client import connect

FLAGS = (
    "--headless",
    "--no-sandbox",
    "--disable-gpu",
    "--disable-quic",
    "--no-first-run",
    "--disable-background-networking",
    "--disable-component-update",
    "--disable-sync",
    "--hide-scrollbars",
)
START_TIMEOUT_S = 60.0
LOAD_TIMEOUT_S = 60.0


@dataclass(frozen=True)
class Page:
    """What a loaded page showed."""

    images: list[dict[str, Any]]  # src, complete, naturalWidth, naturalHeight
    errors: list[str]  # console errors, uncaught exceptions, failed loads
    text: str
    screenshot_png: bytes


def _devtools_port(profile: Path, proc: subprocess.Popen[bytes]) -> int:
    marker = profile / "DevToolsActivePort"
    deadline = time.monotonic() + START_TIMEOUT_S
    while not marker.is_file() or not marker.read_text().strip():
        if proc.poll() is not None or time.monotonic() > deadline:
            raise RuntimeError(f"chromium did not start (exit {proc.poll()})")
        time.sleep(0.1)
    return int(marker.read_text().split()[0])


def open_page(path: Path, *, width: int = 1280, height: int = 2400) -> Page:
    """Load ``path`` in headless Chromium and read it back (see the module docstring)."""
    chromium = shutil.which("chromium")
    if chromium is None:
        raise RuntimeError("chromium is not installed")
    with tempfile.TemporaryDirectory(prefix="ss-chromium-") as tmp:
        profile = Path(tmp)
        argv = [chromium, *FLAGS, f"--user-data-dir={profile}", "--remote-debugging-port=0",
                f"--window-size={width},{height}", "about:blank"]  # fmt: skip
        proc = subprocess.Popen(argv, stdout=subprocess.DEVNULL, stderr=subprocess.DEVNULL)
        try:
            port = _devtools_port(profile, proc)
            with urllib.request.urlopen(f"http://127.0.0.1:{port}/json/list", timeout=10) as r:
                targets = json.load(r)
            (page,) = [t for t in targets if t["type"] == "page"]
            with connect(page["webSocketDebuggerUrl"], max_size=None) as ws:
                return _load(ws, path.resolve().as_uri())
        finally:
            proc.terminate()
            with contextlib.suppress(subprocess.TimeoutExpired):
                proc.wait(timeout=10)
            if proc.poll() is None:
                proc.kill()
                proc.wait()


def _load(ws: Any, url: str) -> Page:
    ids = itertools.count(1)
    errors: list[str] = []
    loaded = False

    def handle(event: dict[str, Any]) -> None:
        nonlocal loaded
        method, params = event.get("method"), event.get("params", {})
        if method == "Page.loadEventFired":
            loaded = True
        elif method == "Runtime.consoleAPICalled" and params.get("type") == "error":
            errors.append("console: " + " ".join(str(a.get("value")) for a in params["args"]))
        elif method == "Runtime.exceptionThrown":
            errors.append("exception: " + params["exceptionDetails"].get("text", ""))
        elif method == "Log.entryAdded" and params["entry"].get("level") == "error":
            errors.append(f"log: {params['entry'].get('text')} {params['entry'].get('url', '')}")

    def call(method: str, **params: Any) -> dict[str, Any]:
        n = next(ids)
        ws.send(json.dumps({"id": n, "method": method, "params": params}))
        while True:
            message = json.loads(ws.recv(timeout=LOAD_TIMEOUT_S))
            if message.get("id") == n:
                if "error" in message:
                    raise RuntimeError(f"{method}: {message['error']}")
                result: dict[str, Any] = message.get("result", {})
                return result
            handle(message)

    for domain in ("Page", "Runtime", "Log"):
        call(f"{domain}.enable")
    call("Page.navigate", url=url)
    deadline = time.monotonic() + LOAD_TIMEOUT_S
    while not loaded:
        if time.monotonic() > deadline:
            raise RuntimeError(f"{url} did not finish loading")
        handle(json.loads(ws.recv(timeout=LOAD_TIMEOUT_S)))
    script = (
        "JSON.stringify({images: Array.from(document.images).map(i => ({src: i.getAttribute("
        "'src'), complete: i.complete, naturalWidth: i.naturalWidth, naturalHeight: "
        "i.naturalHeight})), text: document.body.innerText})"
    )
    value = call("Runtime.evaluate", expression=script, returnByValue=True)["result"]["value"]
    shown = json.loads(value)
    shot = call("Page.captureScreenshot", format="png", captureBeyondViewport=False)
    return Page(shown["images"], errors, shown["text"], base64.b64decode(shot["data"]))
