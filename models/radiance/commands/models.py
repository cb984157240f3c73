"""`radiance models`: the registered models and their options with defaults, for people and for
services that check a request before starting a training (hostd asks at every start, as a child
process). It reads radiance.model_catalog and must never import torch or a field.
"""

from __future__ import annotations

import argparse
import json

from radiance.model_catalog import catalogue


def add_arguments(p: argparse.ArgumentParser) -> None:
    p.add_argument("--json", action="store_true", help="one JSON object: name -> description, options")


def run(args: argparse.Namespace) -> int:
    models = catalogue()
    if args.json:
        print(json.dumps(models))
        return 0
    for name, info in models.items():
        print(f"{name}: {info['description']}")
        print("  " + ", ".join(f"{k}={v}" for k, v in info["options"].items()))
    return 0
