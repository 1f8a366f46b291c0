"""The ``swarmshare`` command: one entry point, a subcommand per job (SPEC §10).

Only :func:`main` reads argv or the environment. A problem with the user's input (a bad
flag, config value or file) is one clear line on stderr and exit code 2.
"""

from __future__ import annotations

import argparse
import sys
from collections.abc import Callable, Sequence
from pathlib import Path

from protocol.errors import LocalError

EXIT_USAGE = 2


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
    try:
        return handler(args)
    except LocalError as error:
        print(f"swarmshare {args.command}: {error}", file=sys.stderr)
        return EXIT_USAGE
    except KeyboardInterrupt:
        return 130


if __name__ == "__main__":
    sys.exit(main())
