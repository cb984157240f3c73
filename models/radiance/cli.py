"""`python -m radiance <command>`: train, eval (and whatever else registers in COMMANDS).

Each command lives in its own module with add_arguments(parser) and run(args) -> int; this file
only wires them up, and it must never let a RadianceError escape as a traceback.
"""

from __future__ import annotations

import argparse
import importlib
import importlib.util
import logging
import sys
from typing import Sequence

from radiance.errors import RadianceError

# name -> (module, one-line help). A module that is not there (yet) is left out of the CLI.
COMMANDS: dict[str, tuple[str, str]] = {
    "train": ("radiance.commands.train", "train a model on a dataset into a run directory"),
    "eval": ("radiance.commands.evaluate", "score a run on its held-out views (eval.json, renders/)"),
    "export": ("radiance.commands.export", "export a trained run to ONNX"),
    "mesh": ("radiance.commands.mesh", "the scanned object as an STL/PLY/glTF mesh at true scale"),
    "models": ("radiance.commands.models", "list the models and their options (--json for services)"),
}


def build_parser(command: str | None = None) -> argparse.ArgumentParser:
    """The parser with every command listed; only `command`'s module is imported (None: every
    one), so a cheap command such as `models` never pays for torch, which the others import."""
    parser = argparse.ArgumentParser(prog="radiance", description="Neural radiance fields for ArcScan scans.")
    parser.add_argument("-v", "--verbose", action="store_true", help="debug logging")
    sub = parser.add_subparsers(dest="command", required=True, metavar="COMMAND")
    for name, (module_name, help_text) in COMMANDS.items():
        if command is not None and name != command:
            if importlib.util.find_spec(module_name) is not None:  # listed, not imported
                sub.add_parser(name, help=help_text, description=help_text)
            continue
        try:
            module = importlib.import_module(module_name)
        except ModuleNotFoundError as exc:
            if exc.name == module_name:
                continue
            raise
        p = sub.add_parser(name, help=help_text, description=help_text)
        module.add_arguments(p)
        p.set_defaults(_run=module.run)
    return parser


def _command(argv: Sequence[str]) -> str | None:
    """The command named on the line (the first word that is not an option), if it is one."""
    first = next((a for a in argv if not a.startswith("-")), None)
    return first if first in COMMANDS else None


def main(argv: Sequence[str] | None = None) -> int:
    argv = list(sys.argv[1:] if argv is None else argv)
    command = _command(argv)
    parser = build_parser(command) if command else build_parser()
    args = parser.parse_args(argv)
    logging.basicConfig(level=logging.DEBUG if args.verbose else logging.INFO,
                        format="%(asctime)s %(levelname)s %(name)s: %(message)s", stream=sys.stderr)
    try:
        return int(args._run(args) or 0)
    except RadianceError as exc:
        print(f"radiance {args.command}: error: {exc}", file=sys.stderr)
        return 2
    except KeyboardInterrupt:
        print(f"radiance {args.command}: interrupted", file=sys.stderr)
        return 130
