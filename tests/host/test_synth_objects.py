"""`arcscan synth --object NAME` through the installed console script: each object writes a
dataset that verifies and records what it is; an unknown name fails before anything is written."""

from __future__ import annotations

import json
import subprocess
import sys
from pathlib import Path

import pytest

ARCSCAN = str(Path(sys.executable).with_name("arcscan"))


def arcscan(*args: str, timeout: float = 120) -> subprocess.CompletedProcess:
    env = {"OMP_NUM_THREADS": "1", "PATH": str(Path(sys.executable).parent) + ":/usr/bin:/bin"}
    return subprocess.run([ARCSCAN, *args], capture_output=True, text=True, timeout=timeout, env=env)


@pytest.mark.parametrize("name", ["cup", "lattice"])
def test_synth_object_writes_a_dataset_that_verifies_and_records_the_object(tmp_path, name):
    from hostd.simworld import make_object

    d = tmp_path / name
    made = arcscan("synth", "--object", name, "--seed", "2", "--views", "6", "--holdout", "2",
                   "--out", str(d), "--size", "40x30")
    assert made.returncode == 0, made.stderr
    assert "wrote 8 views (2 held out) at 40x30" in made.stdout and f"object {name} seed 2" in made.stdout
    checked = arcscan("dataset", "verify", str(d))
    assert checked.returncode == 0, checked.stderr
    assert "8 frames (6 train, 2 held out), complete" in checked.stdout
    block = json.loads((d / "transforms.json").read_text())["arcscan"]
    assert block["object"] == {"name": name, "seed": 2}
    assert block["source"]["object"] == name and block["source"]["params"] == make_object(name, 2).params
    assert block["scene_aabb"] == [list(b) for b in make_object(name, 2).bounds_m()]


def test_an_unknown_object_fails_naming_the_choices_and_help_lists_them(tmp_path):
    bad = arcscan("synth", "--object", "teapot", "--views", "3", "--out", str(tmp_path / "t"))
    assert bad.returncode == 2 and "invalid choice: 'teapot'" in bad.stderr and "'spokes'" in bad.stderr
    assert not (tmp_path / "t").exists()
    helped = arcscan("synth", "--help")
    assert helped.returncode == 0
    for name in ("gear", "spokes", "lattice", "chair", "cup", "bowl", "assembly", "texture", "glossy"):
        assert name in helped.stdout
