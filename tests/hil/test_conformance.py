"""`make hil` (hil/conformance.py) against the real rig-sim on a real mosquitto: the suite a rig
owner runs on the bench must pass on the simulator and must fail, loudly, on a broken rig."""

from __future__ import annotations

import re
import subprocess
import sys
from pathlib import Path

import pytest

pytestmark = pytest.mark.timeout(90)

REPO = Path(__file__).resolve().parents[2]
SUITE = REPO / "hil" / "conformance.py"
CHECKS = ("online", "ping latency", "move refused unhomed", "home", "moves arrive",
          "move retargets", "repeated id", "range errors", "garbage payloads", "stop",
          "estop and reset", "power off (LWT)", "schemas")


def rows(output: str) -> dict[str, tuple[str, str]]:
    """check name -> (PASS|FAIL|SKIP, detail), from the suite's table."""
    found = {}
    for line in output.splitlines():
        m = re.match(r"(.+?)\s+(PASS|FAIL|SKIP)\s+[\d.]+\s+(.*)$", line)
        if m:
            found[m.group(1)] = (m.group(2), m.group(3))
    return found


def suite(*args: str, timeout: float = 60) -> subprocess.CompletedProcess:
    return subprocess.run([sys.executable, str(SUITE), *args], cwd=REPO, capture_output=True,
                          text=True, timeout=timeout)


def test_make_hil_passes_every_check_against_rig_sim_and_reports_ack_latency(
        mosquitto_broker, rig_sim_factory):
    sim = rig_sim_factory(rig_id="rig-hil", time_scale=50)
    done = subprocess.run(
        ["make", "--no-print-directory", "-s", "hil", f"BROKER={mosquitto_broker.address}",
         "RIG=rig-hil", f"HIL_ARGS=--sim-pid {sim.proc.pid} --pings 20"],
        cwd=REPO, capture_output=True, text=True, timeout=60)
    table = rows(done.stdout)
    assert done.returncode == 0, done.stdout + done.stderr
    assert {name: table.get(name, ("missing",))[0] for name in CHECKS} == dict.fromkeys(CHECKS, "PASS")
    assert re.search(r"ack latency over 20 pings: median [\d.]+ ms, p99 [\d.]+ ms", done.stdout)
    assert "13 checks: 13 passed, 0 failed, 0 skipped" in done.stdout
    assert not sim.running  # the power-off check killed it


def test_a_rig_id_nobody_answers_fails_online_skips_the_rest_and_exits_1(
        mosquitto_broker, rig_sim_factory):
    rig_sim_factory(rig_id="rig-hil", time_scale=50)
    done = suite("--broker", mosquitto_broker.address, "--rig", "rig-wrong",
                 "--online-timeout", "1", "--skip-power-off")
    table = rows(done.stdout)
    assert done.returncode == 1, done.stdout + done.stderr
    assert table["online"][0] == "FAIL" and "rig id" in table["online"][1]
    assert {table[name][0] for name in CHECKS[1:-1]} == {"SKIP"}
    assert "1 failed" in done.stdout


def test_a_rig_that_cannot_home_fails_home_with_the_fault_and_does_not_home_again(
        mosquitto_broker, rig_sim_factory):
    sim = rig_sim_factory(rig_id="rig-hil", time_scale=50, faults=("endstop-never",))
    done = suite("--broker", mosquitto_broker.address, "--rig", "rig-hil", "--pings", "5",
                 "--sim-pid", str(sim.proc.pid))
    table = rows(done.stdout)
    assert done.returncode == 1, done.stdout + done.stderr
    assert table["home"][0] == "FAIL" and "F_HOME_TIMEOUT" in table["home"][1]
    # Checks that need a homed rig are skipped rather than driving into the frame again.
    for name in ("moves arrive", "move retargets", "repeated id", "range errors", "stop",
                 "estop and reset"):
        assert table[name] == ("SKIP", "needs a homed rig, and homing failed (F_HOME_TIMEOUT)")
    for name in ("online", "move refused unhomed", "garbage payloads", "power off (LWT)", "schemas"):
        assert table[name][0] == "PASS", table[name]


def test_a_bad_command_line_exits_2_naming_the_bad_value():
    done = suite("--broker", "127.0.0.1:99999", "--rig", "rig-1")
    assert done.returncode == 2 and "port '99999' is not 1-65535" in done.stderr
    done = suite("--broker", "127.0.0.1:1883", "--rig", "Rig_1")
    assert done.returncode == 2 and "rig id 'Rig_1'" in done.stderr
