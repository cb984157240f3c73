"""`arcscan rig ...` against the real rig-sim on a real broker, as an operator types it."""

from __future__ import annotations

import json
import subprocess
import sys
from pathlib import Path

ARCSCAN = str(Path(sys.executable).parent / "arcscan")


def _rig(broker, *args, rig_id="rig-cli"):
    return subprocess.run([ARCSCAN, "rig", *args, "--broker", broker.address, "--rig-id", rig_id],
                          capture_output=True, text=True, timeout=60)


def test_rig_commands_drive_rig_sim_and_report_refusals(mosquitto_broker, rig_sim_factory):
    rig_sim_factory(rig_id="rig-cli", time_scale=50)
    status = _rig(mosquitto_broker, "status")
    assert status.returncode == 0, status.stderr
    assert status.stdout.startswith("rig rig-cli: online, unhomed")
    unhomed = _rig(mosquitto_broker, "move", "--arc", "10")
    assert unhomed.returncode == 1 and "E_UNHOMED" in unhomed.stderr
    home = _rig(mosquitto_broker, "home")
    assert home.returncode == 0 and home.stdout.startswith("homed: arc -95")
    move = _rig(mosquitto_broker, "move", "--arc", "30", "--table", "45", "--json")
    assert move.returncode == 0, move.stderr
    arrived = json.loads(move.stdout)
    assert arrived["ev"] == "arrived" and abs(arrived["arc"] - 30) < 0.05
    far = _rig(mosquitto_broker, "move", "--arc", "120")
    assert far.returncode == 1 and "E_RANGE" in far.stderr and "arc 120 outside [-95, 95]" in far.stderr
    changed = _rig(mosquitto_broker, "config", "--set", "settle_time=0.1", "--json")
    assert changed.returncode == 0, changed.stderr
    assert json.loads(_rig(mosquitto_broker, "config", "--json").stdout)["settle_time"] == 0.1
    bad = _rig(mosquitto_broker, "config", "--set", "warp=9")
    assert bad.returncode == 1 and "E_CONFIG" in bad.stderr and "warp" in bad.stderr
    assert _rig(mosquitto_broker, "stop").returncode == 0


def test_rig_status_of_a_rig_nobody_runs_fails_with_a_clear_line(mosquitto_broker):
    out = _rig(mosquitto_broker, "status", "--timeout", "1", rig_id="ghost")
    assert out.returncode == 1
    assert "rig ghost: unknown" in out.stdout


def test_scan_commands_without_a_running_hostd_say_so(tmp_path):
    out = subprocess.run([ARCSCAN, "scan", "list", "--data-dir", str(tmp_path), "--broker",
                          "127.0.0.1:9"], capture_output=True, text=True, timeout=30)
    assert out.returncode == 1
    assert out.stderr.startswith("arcscan: error: cannot reach the broker at 127.0.0.1:9")
    assert "is `hostd run` running?" in out.stderr and len(out.stderr.splitlines()) == 1


def test_scan_start_asks_for_a_poses_stage_and_refuses_a_bad_method(tmp_path):
    from hostd_proc import TEST_PIPELINE, HostdProc, wait_job

    data = tmp_path / "data"
    hostd = HostdProc(data, ["--time-scale", "50", "--size", "160x120"], pipeline=TEST_PIPELINE).start()
    try:
        bad = subprocess.run([ARCSCAN, "scan", "start", "--views", "6", "--poses", "sfm", "--data-dir", str(data)],
                             capture_output=True, text=True, timeout=60)
        assert bad.returncode == 2 and "--poses: invalid choice: 'sfm' (choose from 'rig', 'colmap', 'rig+colmap')" in bad.stderr
        rig = subprocess.run([ARCSCAN, "scan", "start", "--views", "6", "--poses", "rig", "--poses-intrinsics",
                              "principal", "--data-dir", str(data)], capture_output=True, text=True, timeout=60)
        assert rig.returncode == 1 and "--poses-intrinsics needs a poses stage" in rig.stderr
        out = subprocess.run([ARCSCAN, "scan", "start", "--views", "6", "--steps", "2", "--poses", "rig+colmap",
                              "--poses-intrinsics", "principal", "--data-dir", str(data)],
                             capture_output=True, text=True, timeout=120)
        assert out.returncode == 0, out.stderr + hostd.log_tail()
        assert "; capture -> poses -> train" in out.stdout
        job = out.stdout.split()[1].rstrip(":")
        cancel = subprocess.run([ARCSCAN, "scan", "cancel", job, "--data-dir", str(data)],
                                capture_output=True, text=True, timeout=60)
        assert cancel.returncode == 0, cancel.stderr
        api = hostd.api()
        try:
            record = wait_job(api, job, timeout=60)
            # The only bad starts were refused before they were sent: one job, as asked.
            assert [j["job"] for j in api.request("list")["jobs"]] == [job]
        finally:
            api.close()
        assert record["request"]["train"]["poses"] == "rig+colmap"
        assert record["request"]["train"]["poses_intrinsics"] == "principal"
        assert [s["name"] for s in record["stages"]][:3] == ["capture", "poses", "train"]
    finally:
        hostd.stop()
