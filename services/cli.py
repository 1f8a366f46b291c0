"""The ``swarmshare`` command: one entry point, a subcommand per job (SPEC §10).

Only :func:`main` reads argv or the environment. A problem with the user's input (a bad
flag, config value or file) is one clear line on stderr and exit code 2.
"""

from __future__ import annotations

import argparse
import signal
import sys
from collections.abc import Callable, Sequence
from pathlib import Path

from protocol.errors import LocalError, SwarmshareError

EXIT_USAGE = 2
EXIT_FAILURE = 1


def _speed(text: str) -> str:
    if text == "max":
        return text
    try:
        value = float(text)
    except ValueError:
        raise argparse.ArgumentTypeError(f"expected a number or 'max', got {text!r}") from None
    if value <= 0:
        raise argparse.ArgumentTypeError(f"speed must be positive, got {text}")
    return text


def _overrides(args: argparse.Namespace) -> dict[str, object]:
    """Config overrides from the ``run`` flags that were given."""
    from services.config import parse_override

    mapping = {
        "servers": "protocol.servers",
        "threshold": "protocol.threshold",
        "agents": "mission.agents",
        "privacy": "protocol.privacy",
        "riccati": "protocol.riccati",
        "mult": "protocol.mult",
        "seed": "mission.seed",
        "duration": "mission.duration_s",
    }
    out: dict[str, object] = {
        key: getattr(args, flag) for flag, key in mapping.items() if getattr(args, flag) is not None
    }
    if args.speed is not None:
        out["timing.speed"] = "max" if args.speed == "max" else float(args.speed)
    for text in args.set:
        key, value = parse_override(text)
        out[key] = value
    return out


def _run(args: argparse.Namespace) -> int:
    from services import launcher
    from services.config import load_config

    cfg = load_config(args.scenario, _overrides(args))
    out = args.out or Path("runs") / cfg.mission.name
    result = launcher.run(cfg, out, listen=args.listen)
    latency = result["step_latency_ms"]
    print(
        f"done: {result['steps']} steps, control NMSE {result['control_nmse']}, "
        f"latency p50 {latency['p50']} ms p99 {latency['p99']} ms, "
        f"deadline misses {result['deadline_misses']}\n"
        f"results: {out / 'metrics.json'}, {out / 'trajectories.csv'}, logs in {out / 'logs'}"
    )
    return 0


def _server(args: argparse.Namespace) -> int:
    from services import server
    from services.config import load_config

    return server.main(load_config(args.config), args.id)


def _agent(args: argparse.Namespace) -> int:
    from services import agent
    from services.config import load_config

    return agent.main(load_config(args.config), args.id)


def _router(args: argparse.Namespace) -> int:
    import signal
    import threading

    from services.transport import Router, router_config

    stop = threading.Event()
    for sig in (signal.SIGINT, signal.SIGTERM):
        signal.signal(sig, lambda *_: stop.set())
    router = Router(router_config(args.listen, config_file=args.zenoh_config))
    print(f"router listening on {args.listen}", flush=True)
    stop.wait()
    router.close()
    return 0


def _keygen(args: argparse.Namespace) -> int:
    from services.keys import keygen

    roster = keygen(args.out, servers=args.servers, agents=args.agents, overwrite=args.force)
    print(f"wrote {len(roster)} node keys and roster.bin to {args.out}")
    return 0


def _bench(args: argparse.Namespace) -> int:
    from services import bench

    result = bench.core()
    text = bench.dumps(result)
    if args.out is not None:
        args.out.write_text(text + "\n")
    print(text if args.json else bench.render(result))
    return 0


def build_parser() -> argparse.ArgumentParser:
    """The argument parser of every subcommand."""
    parser = argparse.ArgumentParser(
        prog="swarmshare",
        description="Confidential, coordinator-free formation control on secret shares.",
    )
    sub = parser.add_subparsers(dest="command", required=True, metavar="COMMAND")

    run = sub.add_parser("run", help="fly a mission with real processes on this machine")
    run.add_argument("--scenario", type=Path, required=True, help="scenario TOML file")
    run.add_argument("--out", type=Path, default=None, help="run folder (default runs/<mission>)")
    run.add_argument("--servers", type=int, default=None, help="number of servers n")
    run.add_argument("--threshold", type=int, default=None, help="sharing degree t")
    run.add_argument("--agents", type=int, default=None, help="number of agents N")
    run.add_argument("--privacy", choices=["state", "model"], default=None)
    run.add_argument("--riccati", choices=["cached", "per-step"], default=None)
    run.add_argument("--mult", choices=["beaver", "reshare"], default=None)
    run.add_argument(
        "--speed",
        type=_speed,
        default=None,
        help="real-time factor, or 'max' to step as soon as controls arrive",
    )
    run.add_argument("--seed", type=int, default=None, help="scenario randomisation seed")
    run.add_argument("--duration", type=float, default=None, help="mission length in seconds")
    run.add_argument(
        "--set",
        action="append",
        default=[],
        metavar="KEY=VALUE",
        help="override any config key, e.g. protocol.share_ratio=1 (repeatable)",
    )
    run.add_argument(
        "--listen",
        default=None,
        help="router endpoint other tools may join, e.g. tcp/127.0.0.1:7447",
    )
    run.set_defaults(handler=_run)

    for role, handler in (("server", _server), ("agent", _agent)):
        p = sub.add_parser(role, help=f"run one {role} process")
        p.add_argument("--id", type=int, required=True, help=f"{role} index")
        p.add_argument("--config", type=Path, required=True, help="config TOML file")
        p.set_defaults(handler=handler)

    router = sub.add_parser("router", help="host a Zenoh router in this process")
    router.add_argument(
        "--listen", action="append", required=True, help="endpoint to listen on (repeatable)"
    )
    router.add_argument(
        "--zenoh-config", type=Path, default=None, help="Zenoh JSON5 config file (TLS, ACL)"
    )
    router.set_defaults(handler=_router)

    keys = sub.add_parser("keygen", help="write node keys and the roster of public keys")
    keys.add_argument("--out", type=Path, required=True, help="keys folder")
    keys.add_argument("--servers", type=int, default=13)
    keys.add_argument("--agents", type=int, default=6)
    keys.add_argument("--force", action="store_true", help="overwrite existing keys")
    keys.set_defaults(handler=_keygen)

    bench = sub.add_parser("bench", help="measure costs and write JSON results")
    bench.add_argument("target", choices=["core"], help="what to measure")
    bench.add_argument("--json", action="store_true", help="print the JSON result")
    bench.add_argument("--out", type=Path, default=None, help="also write the JSON here")
    bench.set_defaults(handler=_bench)
    return parser


def main(argv: Sequence[str] | None = None) -> int:
    """Run the command line; returns the process exit code."""
    parser = build_parser()
    args = parser.parse_args(argv)
    handler: Callable[[argparse.Namespace], int] = args.handler
    from services.launcher import Terminated

    try:
        return handler(args)
    except LocalError as error:
        print(f"swarmshare {args.command}: {error}", file=sys.stderr)
        return EXIT_USAGE
    except SwarmshareError as error:
        print(f"swarmshare {args.command}: {error}", file=sys.stderr)
        return EXIT_FAILURE
    except KeyboardInterrupt:
        return 128 + signal.SIGINT
    except Terminated:
        return 128 + signal.SIGTERM


if __name__ == "__main__":
    sys.exit(main())
