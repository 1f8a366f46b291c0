"""A publisher and a subscriber on two Zenoh sessions to one router, timing every sample.

Run inside a network namespace by the netem tests:
``python -m tests.system.zenoh_probe ENDPOINT COUNT INTERVAL_S``. It waits until the
subscriber hears the publisher, sends ``COUNT`` numbered samples ``INTERVAL_S`` apart, waits
for them, and prints one JSON object: ``sent``, ``order`` (sequence numbers in arrival order)
and ``latency_s`` (send to receive, per arrival).
"""

from __future__ import annotations

import asyncio
import json
import struct
import sys
import time

from swarmshare.services.config import NetworkConfig
from swarmshare.services.network.transport import Transport

KEY = "probe/data"
HELLO = "probe/hello"
#: How long to wait for the link, and for stragglers after the last sample.
WAIT_S = 60.0
_FRAME = struct.Struct("<Id")


async def probe(endpoint: str, count: int, interval_s: float) -> dict[str, object]:
    loop = asyncio.get_running_loop()
    net = NetworkConfig(mode="client", connect=(endpoint,))
    pub, sub = Transport(net, loop), Transport(net, loop)
    order: list[int] = []
    latency: list[float] = []
    heard = asyncio.Event()

    def on_sample(key: str, data: bytes) -> None:
        if key == HELLO:
            heard.set()
            return
        seq, sent = _FRAME.unpack(data)
        order.append(seq)
        latency.append(time.monotonic() - sent)

    sub.subscribe("probe/**", on_sample)
    try:
        deadline = time.monotonic() + WAIT_S
        while not heard.is_set():
            if time.monotonic() > deadline:
                raise SystemExit("the subscriber never heard the publisher")
            pub.put(HELLO, b"")
            await asyncio.sleep(0.1)
        for seq in range(count):
            pub.put(KEY, _FRAME.pack(seq, time.monotonic()))
            await asyncio.sleep(interval_s)
        deadline = time.monotonic() + WAIT_S
        while len(order) < count and time.monotonic() < deadline:
            await asyncio.sleep(0.05)
    finally:
        pub.close()
        sub.close()
    return {"sent": count, "order": order, "latency_s": latency}


def main() -> None:
    endpoint, count, interval_s = sys.argv[1], int(sys.argv[2]), float(sys.argv[3])
    print(json.dumps(asyncio.run(probe(endpoint, count, interval_s))), flush=True)


if __name__ == "__main__":
    main()
