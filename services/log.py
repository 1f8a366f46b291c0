"""Structured logs: one JSON object per line on stderr (the launcher sends each process's
stderr to ``DIR/logs/<node>.log``). Every process logs this way, the vehicle emulator too,
which has no keys and no Zenoh."""

from __future__ import annotations

import json
import sys
import time
from typing import Any


class Log:
    """One JSON line per event on stderr."""

    def __init__(self, node: str) -> None:
        self.node = node

    def __call__(self, event: str, **fields: Any) -> None:
        record = {"t": round(time.time(), 6), "node": self.node, "event": event, **fields}
        print(json.dumps(record, default=str), file=sys.stderr, flush=True)
