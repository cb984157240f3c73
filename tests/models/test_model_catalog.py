"""radiance.model_catalog says what the model registry and the fields' config dataclasses say
(names, descriptions, every option with its default), and `radiance models --json` answers from
it without importing torch (hostd asks at every start)."""

from __future__ import annotations

import dataclasses
import json
import subprocess
import sys

from radiance.model import _REGISTRY, make_config, resolve_model
from radiance.model_catalog import MODELS, catalogue


def test_the_catalog_names_every_registered_model_with_its_description():
    assert list(MODELS) == list(_REGISTRY)
    for name, entry in _REGISTRY.items():
        assert MODELS[name]["description"] == entry.description, name


def test_each_models_options_are_its_config_fields_with_their_defaults():
    for name in _REGISTRY:
        config_cls, _ = resolve_model(name)
        defaults = json.loads(json.dumps(dataclasses.asdict(config_cls()), default=str))
        assert MODELS[name]["options"] == defaults, name
        # Same types too (1 == 1.0 == True in Python): a float default stays a float on the wire.
        for key, value in defaults.items():
            assert type(MODELS[name]["options"][key]) is type(value), (name, key)
        assert dataclasses.asdict(make_config(name, MODELS[name]["options"])) == \
            dataclasses.asdict(config_cls())


def test_radiance_models_json_prints_the_catalog_without_importing_torch():
    code = ("import sys; from radiance.cli import main; rc = main(['models', '--json']); "
            "print(rc, 'torch' in sys.modules, any(m.startswith('radiance.fields') for m in sys.modules))")
    out = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True, timeout=60)
    assert out.returncode == 0, out.stderr
    *printed, last = out.stdout.strip().splitlines()
    assert last == "0 False False", out.stdout
    assert json.loads(printed[-1]) == MODELS


def test_a_caller_changing_its_copy_leaves_the_catalog_alone():
    mine = catalogue()
    mine["fast"]["options"]["levels"] = 99
    assert MODELS["fast"]["options"]["levels"] == 8
