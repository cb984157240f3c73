"""`arcscan`: the user's command line. Each command group lives in its own module under
hostd.commands and registers its subcommands here; this file only dispatches and reports errors.
"""

from __future__ import annotations

import argparse
import importlib
import logging
import sys
from typing import Sequence

from hostd.errors import HostdError

# Command-group modules; each exposes `register(subparsers)` and sets `func` on its parsers.
COMMAND_MODULES = [
    "hostd.commands.dataset",
    "hostd.commands.poses",
    "hostd.commands.rig",
    "hostd.commands.scan",
    "hostd.commands.job",
    "hostd.commands.preview",
    "hostd.commands.broker",
    "hostd.commands.calibrate",
]


def build_parser() -> argparse.ArgumentParser:
    parser = argparse.ArgumentParser(prog="arcscan", description="ArcScan: scan, train, preview.")
    parser.add_argument("-v", "--verbose", action="store_true", help="log debug details")
    parser.add_argument("--hostd", metavar="ID", default=None,
                        help="the job API of the hostd with this id (arcscan/v1/hostd/ID/), for "
                             "several hostds on one broker (also after a scan, job or preview command; "
                             "not for the rig commands)")
    subparsers = parser.add_subparsers(dest="command", metavar="COMMAND", required=True)
    for name in COMMAND_MODULES:
        importlib.import_module(name).register(subparsers)
    return parser


def main(argv: Sequence[str] | None = None) -> int:
    parser = build_parser()
    args = parser.parse_args(argv)
    logging.basicConfig(
        level=logging.DEBUG if args.verbose else logging.INFO,
        format="%(levelname)s %(name)s: %(message)s",
    )
    try:
        return int(args.func(args) or 0)
    except HostdError as exc:
        print(f"arcscan: error: {exc}", file=sys.stderr)
        return 1
    except KeyboardInterrupt:
        print("arcscan: interrupted", file=sys.stderr)
        return 130


if __name__ == "__main__":
    sys.exit(main())
