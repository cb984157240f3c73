"""The CLI's --hostd where it means something: the job-API commands take it, the rig commands
(which talk to a rig, not to a hostd) do not, and `arcscan --hostd ID rig ...` is refused."""

from __future__ import annotations

import subprocess
import sys
from pathlib import Path

import pytest

from hostd.cli import main

ARCSCAN = str(Path(sys.executable).parent / "arcscan")


def _help(*words: str) -> str:
    out = subprocess.run([ARCSCAN, *words, "--help"], capture_output=True, text=True, timeout=60)
    assert out.returncode == 0, out.stderr
    return out.stdout


@pytest.mark.parametrize("cmd", ["status", "home", "move", "stop", "estop", "reset", "config"])
def test_rig_commands_take_no_hostd(cmd, capsys):
    with pytest.raises(SystemExit) as exc:
        main(["rig", cmd, "--hostd", "a"])
    assert exc.value.code == 2
    assert "unrecognized arguments: --hostd a" in capsys.readouterr().err


def test_help_shows_hostd_on_job_api_commands_only():
    assert "--hostd" not in _help("rig", "status")
    assert "--hostd" not in _help("rig", "move")
    assert "--hostd ID" in _help("scan", "list")
    assert "--hostd ID[:RIG[,RIG]]" in _help("broker", "init")


def test_hostd_before_a_rig_command_is_a_clear_error(capsys):
    # Refused before any connection is tried (no broker listens on port 1).
    assert main(["--hostd", "a", "rig", "status", "--broker", "127.0.0.1:1"]) == 1
    err = capsys.readouterr().err
    assert err.strip() == ("arcscan: error: --hostd a: the rig commands talk to a rig, not to a "
                           "hostd's job API; name the rig with --rig-id")
