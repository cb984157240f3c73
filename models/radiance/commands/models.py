"""`radiance models`: the registered models and their options with defaults, for people and for
services that check a request before starting a training (hostd asks once, as a child process).
"""

from __future__ import annotations

import argparse
import dataclasses
import json
from typing import Any

from radiance.model import _REGISTRY, resolve_model


def add_arguments(p: argparse.ArgumentParser) -> None:
    p.add_argument("--json", action="store_true", help="one JSON object: name -> description, options")


def catalogue() -> dict[str, Any]:
    out: dict[str, Any] = {}
    for name, entry in _REGISTRY.items():
        config_cls, _ = resolve_model(name)
        defaults = dataclasses.asdict(config_cls())
        out[name] = {"description": entry.description,
                     "options": json.loads(json.dumps(defaults, default=str))}
    return out


def run(args: argparse.Namespace) -> int:
    models = catalogue()
    if args.json:
        print(json.dumps(models))
        return 0
    for name, info in models.items():
        print(f"{name}: {info['description']}")
        print("  " + ", ".join(f"{k}={v}" for k, v in info["options"].items()))
    return 0
