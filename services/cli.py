"""The ``swarmshare`` command: one entry point, a subcommand per job.

Only :func:`main` reads argv or the environment. A problem with the user's input (a bad
flag, config value or file) is one clear line on stderr and exit code 2.
"""

from __future__ import annotations

import argparse
import functools
import os
import signal
import sys
from collections.abc import Callable, Sequence
from pathlib import Path
from typing import Any

from swarmshare.protocol.errors import ConfigError, LocalError, SwarmshareError

EXIT_USAGE = 2
EXIT_FAILURE = 1

#: Every swarmshare process multiplies small matrices (a few hundred a side at most) and
#: shares the cores with the other nodes, so BLAS runs on the calling thread only unless the
#: user asks otherwise: its worker threads spin while they wait, which cost a 13-server gain
#: setup on 2 cores more than half its CPU (8.2 s per server, 3.1 s with one thread).
BLAS_THREADS = {"OPENBLAS_NUM_THREADS": "1", "MKL_NUM_THREADS": "1", "OMP_NUM_THREADS": "1"}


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


def _positive_int(text: str) -> int:
    try:
        value = int(text)
    except ValueError:
        raise argparse.ArgumentTypeError(f"expected a whole number, got {text!r}") from None
    if value < 1:
        raise argparse.ArgumentTypeError(f"must be at least 1, got {value}")
    return value


def _overrides(args: argparse.Namespace) -> dict[str, object]:
    """Config overrides from the ``run`` flags that were given."""
    from swarmshare.services.config import faults_overrides, parse_override

    mapping = {
        "servers": "protocol.servers",
        "threshold": "protocol.threshold",
        "agents": "mission.agents",
        "privacy": "protocol.privacy",
        "riccati": "protocol.riccati",
        "mult": "protocol.mult",
        "seed": "mission.seed",
        "duration": "mission.duration_s",
        "vehicle": "vehicle.kind",
    }
    out: dict[str, object] = {
        key: getattr(args, flag) for flag, key in mapping.items() if getattr(args, flag) is not None
    }
    if args.speed is not None:
        out["timing.speed"] = "max" if args.speed == "max" else float(args.speed)
    if args.faults is not None:
        out.update(faults_overrides(args.faults))
    for text in args.set:
        key, value = parse_override(text)
        out[key] = value
    return out


def _run(args: argparse.Namespace) -> int:
    from swarmshare.services import launcher
    from swarmshare.services.config import load_config

    cfg = load_config(args.scenario, _overrides(args))
    out = args.out or Path("runs") / cfg.mission.name
    result = launcher.run(
        cfg,
        out,
        listen=args.listen,
        keys_dir=args.keys,
        with_report=not args.no_report,
        live_port=args.live,
        agents_per_process=args.agents_per_process,
    )
    _summary(result, out, with_report=not args.no_report)
    return 0


def _summary(result: dict[str, Any], out: Path, *, with_report: bool) -> None:
    from swarmshare.services.analysis import report, view

    print(f"done: {result['steps']} steps of {result['agents']} agents.")
    for line in report.verdict(result):
        print(f"  {line}")
    logs = f", logs in {out / 'logs'}" if (out / "logs").is_dir() else ""
    recording = f", {out / view.RECORDING}" if (out / view.RECORDING).is_file() else ""
    print(f"results: {out / 'metrics.json'}, {out / 'trajectories.csv'}{recording}{logs}")
    if with_report and (out / report.REPORT_NAME).is_file():
        print(f"report: {out / report.REPORT_NAME}")


def _report(args: argparse.Namespace) -> int:
    from swarmshare.services.analysis import report, view
    from swarmshare.services.config import load_config

    folder = args.dir
    if args.dir.suffix == ".mcap":
        if args.config is not None:
            raise ConfigError("--config", "a recording holds its config: leave --config out")
        folder = view.unpack(args.dir, args.dir.with_name(args.dir.stem + "-report"))
    elif args.config is not None:
        result = report.collect(load_config(args.config), args.dir)
        view.record(args.dir)
        _summary(result, args.dir, with_report=False)
    print(f"report: {report.build(folder)}")
    return 0


def _view(args: argparse.Namespace) -> int:
    from swarmshare.services.analysis import view
    from swarmshare.services.config import load_config

    cfg = load_config(args.config)
    return view.watch(cfg, args.connect, args.port)


def _server(args: argparse.Namespace) -> int:
    from swarmshare.services.config import load_config
    from swarmshare.services.nodes import byzantine, conduct, server

    cfg = load_config(args.config)
    lying = args.id in cfg.faults.byzantine
    return server.main(
        cfg, args.id, byzantine.Byzantine(cfg, args.id) if lying else conduct.Conduct()
    )


def _agent(args: argparse.Namespace) -> int:
    from swarmshare.services.config import load_config
    from swarmshare.services.nodes import agent

    repeated = sorted({i for i in args.id if args.id.count(i) > 1})
    if repeated:
        raise ConfigError("--id", f"agent {repeated[0]} is named twice: each runs once")
    return agent.main(load_config(args.config), args.id)


def _router(args: argparse.Namespace) -> int:
    import signal
    import threading

    from swarmshare.services.network.transport import Router, router_config

    stop = threading.Event()
    for sig in (signal.SIGINT, signal.SIGTERM):
        signal.signal(sig, lambda *_: stop.set())
    router = Router(router_config(args.listen, config_file=args.zenoh_config))
    print(f"router listening on {args.listen}", flush=True)
    stop.wait()
    router.close()
    return 0


def _vehicle_sim(args: argparse.Namespace) -> int:
    from swarmshare.services.extras import needed

    with needed("px4", "swarmshare vehicle-sim"):
        from swarmshare.services.vehicles import emulator

    options = emulator.EmulatorOptions(
        instance=args.instance,
        start_m=(args.start[0], args.start[1]),
        host=args.host,
        base_port=args.base_port,
        accel_limit_m_s2=args.accel_limit,
        speed_limit_m_s=args.speed_limit,
        offboard_loss_s=args.offboard_loss,
        refuse_arm=args.refuse_arm,
        reject_offboard=args.reject_offboard,
    )
    return emulator.main(options)


def _keygen(args: argparse.Namespace) -> int:
    from swarmshare.services.network.keys import keygen, provisioned

    if args.tls_host and not args.tls:
        raise ConfigError("--tls-host", "names the router's certificate hosts: it needs --tls")
    if args.if_missing and provisioned(
        args.out, servers=args.servers, agents=args.agents, tls=args.tls
    ):
        print(f"{args.out} already holds every key of this topology; kept them")
        return 0
    roster = keygen(
        args.out,
        servers=args.servers,
        agents=args.agents,
        overwrite=args.force,
        tls=args.tls,
        router_hosts=args.tls_host,
    )
    tls = ", and a CA, certificates, TLS keys and the router's config in tls/" if args.tls else ""
    print(f"wrote {len(roster)} node keys and roster.bin{tls} to {args.out}")
    return 0


def _bench(args: argparse.Namespace) -> int:
    from swarmshare.services.bench import collusion, measure, mpyc_compare, stress, teams

    if args.target == "collusion":
        scenario = _one_scenario(args.scenario, collusion.PAPER)
        result = collusion.run(
            scenario,
            collusion.RUNS_DIR,
            duration_s=args.duration,
            progress=lambda line: print(line, file=sys.stderr),
        )
        render = collusion.render
    elif args.target == "stress":
        paths = args.scenario or stress.scenarios()
        for path in paths:
            if not path.is_file():
                raise ConfigError("--scenario", f"no such file: {path}")
        seeds = 20 if args.seeds is None else args.seeds
        result = stress.run(paths, seeds, progress=lambda line: print(line, file=sys.stderr))
        render = stress.render
    elif args.target == "teams":
        result = teams.run(
            args.agents or teams.AGENTS,
            args.servers or teams.SERVERS,
            seeds=3 if args.seeds is None else args.seeds,
            progress=lambda line: print(line, file=sys.stderr),
        )
        render = teams.render
    elif args.target == "mpyc":
        if args.agents is not None and len(args.agents) > 1:
            raise ConfigError("--agents", f"mpyc takes one team size, got {args.agents}")
        result = mpyc_compare.run(
            parties=args.parties,
            agents=1 if args.agents is None else args.agents[0],
            progress=lambda line: print(line, file=sys.stderr),
        )
        render = mpyc_compare.render
    elif args.target == "faults":
        result, render = measure.fault_matrix(), measure.render_faults
    elif args.target == "all":
        result, render = measure.suite(), measure.render_missions
        # MPyC is an optional extra: without it the suite says so instead of comparing
        available = mpyc_compare.available()
        result["mpyc"] = mpyc_compare.run() if available else mpyc_compare.INSTALL_HINT
    elif args.target in measure.MISSION_TARGETS:
        result = measure.MISSION_TARGETS[args.target]()
        render = functools.partial(measure.render_missions, path=(args.target,))
    else:
        result, render = measure.core(), measure.render
    if args.out is not None and args.target in ("scaling", "all"):
        scaling = result["scaling"] if args.target == "all" else result
        print(
            f"plot: {measure.plot_scaling(scaling, args.out.with_suffix('.png'))}", file=sys.stderr
        )
    text = measure.dumps(result)
    if args.out is not None:
        args.out.write_text(text + "\n")
    print(text if args.json else render(result))
    if args.target == "stress":
        stress.check(result)
    if args.target == "teams":
        teams.check(result)
    if args.target == "faults":
        measure.check_faults(result)
    if args.target == "collusion":
        collusion.check(result)
    return 0


def _one_scenario(given: list[Path] | None, default: Path) -> Path:
    if given is not None and len(given) > 1:
        raise ConfigError("--scenario", "collusion takes one scenario file")
    path = default if given is None else given[0]
    if not path.is_file():
        raise ConfigError("--scenario", f"no such file: {path}")
    return path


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
        "--vehicle",
        choices=["sim", "mavsdk"],
        default=None,
        help="built-in vehicles, or MAVSDK driving one 'vehicle-sim' emulator per agent",
    )
    run.add_argument(
        "--speed",
        type=_speed,
        default=None,
        help="real-time factor, or 'max' to step as soon as controls arrive",
    )
    run.add_argument(
        "--agents-per-process",
        type=_positive_int,
        default=1,
        metavar="K",
        help="simulate K agents in each agent process (each keeps its own keys, Zenoh session, "
        "pilot and vehicle; built-in vehicles only): a large team on a small machine",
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
        "--faults",
        type=Path,
        default=None,
        metavar="FILE",
        help="TOML file with a [faults] table; its keys override the scenario's (--set wins)",
    )
    run.add_argument(
        "--listen",
        default=None,
        help="router endpoint other tools may join, e.g. tcp/127.0.0.1:7447",
    )
    run.add_argument(
        "--keys",
        type=Path,
        default=None,
        metavar="DIR",
        help="fly with the node keys swarmshare keygen wrote to DIR (default: new ones)",
    )
    run.add_argument(
        "--live",
        type=int,
        nargs="?",
        const=8765,
        default=None,
        metavar="PORT",
        help="serve the mission as it flies to Foxglove on ws://127.0.0.1:PORT (default 8765)",
    )
    run.add_argument(
        "--no-report",
        action="store_true",
        help="write metrics.json and the recordings but not the plots and report.html "
        "(`swarmshare report DIR` makes them later)",
    )
    run.set_defaults(handler=_run)

    server = sub.add_parser("server", help="run one server process")
    server.add_argument("--id", type=int, required=True, help="server index")
    server.add_argument("--config", type=Path, required=True, help="config TOML file")
    server.set_defaults(handler=_server)
    agent = sub.add_parser("agent", help="run an agent process")
    agent.add_argument(
        "--id",
        type=int,
        action="append",
        required=True,
        help="agent index (repeat it to run several agents in this process, in simulation)",
    )
    agent.add_argument("--config", type=Path, required=True, help="config TOML file")
    agent.set_defaults(handler=_agent)

    router = sub.add_parser("router", help="host a Zenoh router in this process")
    router.add_argument(
        "--listen", action="append", required=True, help="endpoint to listen on (repeatable)"
    )
    router.add_argument(
        "--zenoh-config", type=Path, default=None, help="Zenoh JSON5 config file (TLS, ACL)"
    )
    router.set_defaults(handler=_router)

    sim = sub.add_parser(
        "vehicle-sim", help="emulate one PX4 quadrotor over MAVLink (for MAVSDK, without PX4)"
    )
    sim.add_argument(
        "--instance", type=int, required=True, help="PX4 SITL instance i: system id i + 1"
    )
    sim.add_argument(
        "--start",
        type=float,
        nargs=2,
        default=[0.0, 0.0],
        metavar=("X", "Y"),
        help="home in the mission frame, m (x east, y north; local NED origin = mission origin)",
    )
    sim.add_argument("--host", default="127.0.0.1", help="where MAVSDK listens")
    sim.add_argument(
        "--base-port", type=int, default=14540, help="MAVSDK listens on base port + instance"
    )
    sim.add_argument("--accel-limit", type=float, default=2.0, help="per-axis limit, m/s²")
    sim.add_argument("--speed-limit", type=float, default=3.0, help="speed limit, m/s")
    sim.add_argument(
        "--offboard-loss",
        type=float,
        default=0.5,
        help="seconds without setpoints after which Offboard falls back to Hold",
    )
    sim.add_argument("--refuse-arm", action="store_true", help="deny every arm command")
    sim.add_argument("--reject-offboard", action="store_true", help="deny switching to Offboard")
    sim.set_defaults(handler=_vehicle_sim)

    keys = sub.add_parser("keygen", help="write node keys and the roster of public keys")
    keys.add_argument("--out", type=Path, required=True, help="keys folder")
    keys.add_argument("--servers", type=int, default=13)
    keys.add_argument("--agents", type=int, default=6)
    keys.add_argument("--force", action="store_true", help="overwrite existing keys")
    keys.add_argument(
        "--if-missing",
        action="store_true",
        help="do nothing if the folder already holds every file of this topology "
        "(a partial set is still refused)",
    )
    keys.add_argument(
        "--tls",
        action="store_true",
        help="also write a CA and a certificate and key per node and for the router (Zenoh mTLS)",
    )
    keys.add_argument(
        "--tls-host",
        action="append",
        default=[],
        metavar="HOST",
        help="DNS name or IP address the router's certificate is valid for, besides router, "
        "localhost and 127.0.0.1 (repeatable)",
    )
    keys.set_defaults(handler=_keygen)

    bench = sub.add_parser("bench", help="measure costs and write JSON results")
    bench.add_argument(
        "target",
        choices=[
            "core",
            "latency",
            "per-step",
            "scaling",
            "all",
            "stress",
            "teams",
            "faults",
            "collusion",
            "mpyc",
        ],
        help="core: protocol primitives in memory; latency: real-time step latency of the "
        "paper mission per mode; per-step: the Riccati on shares every step; scaling: agents "
        "6-50 and servers 5-25; all: those four (and the scaling plot next to --out); "
        "stress: stress scenarios over seeds; teams: every team size on every server count, "
        "both privacy modes, in process; faults: the fault matrix (docs/faults.md); "
        "collusion: t colluding servers estimate the states from a real run's shares; "
        "mpyc: the same encrypted LQR in MPyC beside ours (needs the mpyc extra)",
    )
    bench.add_argument(
        "--seeds",
        type=_positive_int,
        default=None,
        help="stress: seeds per scenario (default 20); teams: per team (default 3)",
    )
    bench.add_argument(
        "--agents",
        type=_positive_int,
        action="append",
        default=None,
        help="teams: a team size (repeatable; default 2 3 4 5 7 9 12 16 24); mpyc: the "
        "agents of the joint problem (default 1: one agent's 4 states)",
    )
    bench.add_argument(
        "--servers",
        type=_positive_int,
        action="append",
        default=None,
        help="teams: a server count (repeatable; default 5 7 13 25)",
    )
    bench.add_argument(
        "--scenario",
        type=Path,
        action="append",
        default=None,
        help="stress: scenario file (repeatable; default scenarios/stress/*.toml); "
        "collusion: the one scenario (default scenarios/paper.toml)",
    )
    bench.add_argument(
        "--duration",
        type=float,
        default=10.0,
        help="collusion: seconds of each mission (default 10; runs in runs/collusion/)",
    )
    bench.add_argument(
        "--parties",
        type=_positive_int,
        default=13,
        help="mpyc: parties on each side, at least 4 (default 13)",
    )
    bench.add_argument("--json", action="store_true", help="print the JSON result")
    bench.add_argument("--out", type=Path, default=None, help="also write the JSON here")
    bench.set_defaults(handler=_bench)

    rep = sub.add_parser("report", help="rebuild the plots and report.html of a run folder")
    rep.add_argument(
        "dir",
        type=Path,
        metavar="DIR",
        help="run folder written by 'swarmshare run'; or its run.mcap alone (the report is "
        "made in RUN-report/ beside it); or (with --config) the results collected from a "
        "deployment's nodes: DIR/nodes/ with every node's files",
    )
    rep.add_argument(
        "--config",
        type=Path,
        default=None,
        metavar="FILE",
        help="DIR holds results collected from a deployment flown with this config (any "
        "node's: they share the scenario); compute metrics.json from them first",
    )
    rep.set_defaults(handler=_report)

    watch = sub.add_parser(
        "view",
        help="show a deployed mission live in Foxglove: its public plan and status only",
    )
    watch.add_argument(
        "--config", type=Path, required=True, help="any node's config TOML (the scenario)"
    )
    watch.add_argument(
        "--connect",
        default=None,
        metavar="ENDPOINT",
        help="Zenoh endpoint of the mission's router (default: the config's network.connect)",
    )
    watch.add_argument(
        "--port", type=int, default=8765, help="Foxglove WebSocket port on 127.0.0.1"
    )
    watch.set_defaults(handler=_view)
    return parser


def main(argv: Sequence[str] | None = None) -> int:
    """Run the command line; returns the process exit code."""
    for name, value in BLAS_THREADS.items():  # before numpy is first imported
        os.environ.setdefault(name, value)
    parser = build_parser()
    args = parser.parse_args(argv)
    handler: Callable[[argparse.Namespace], int] = args.handler
    from swarmshare.services.signals import Terminated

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
