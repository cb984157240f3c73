"""hostd's own children, from the outside: a Ctrl-C at its terminal reaches hostd alone and it
exits cleanly, also with the broker gone; a killed embedded broker or rig-sim is restarted
(with backoff) and a scan running through it ends done, the restart in its record and log."""

from __future__ import annotations

import os
import signal
import time

from hostd.config import read_runtime

from hostd_proc import HostdProc, HostdWatch, alive, wait_job

SIZE = ["--size", "160x120"]


def _children(hostd: HostdProc) -> list[int]:
    info = read_runtime(hostd.data_dir)
    assert info and len(info["children"]) == 2, info
    return list(info["children"])


def test_ctrl_c_at_the_terminal_stops_hostd_cleanly_and_its_children_after_it(tmp_path):
    hostd = HostdProc(tmp_path / "data", ["--time-scale", "50", *SIZE]).start()
    children = _children(hostd)
    watch = HostdWatch(hostd.api_address())
    try:
        # What a terminal does on Ctrl-C: SIGINT to the whole foreground process group.
        os.killpg(hostd.proc.pid, signal.SIGINT)
        assert hostd.proc.wait(30) == 0, hostd.log_tail()
        # hostd said offline itself, so its broker was still up after the signal.
        watch.wait_for(lambda name, body: name == "status" and body == "offline", timeout=5)
    finally:
        watch.close()
    assert not (hostd.data_dir / "hostd.json").exists()
    assert "hostd stopped" in hostd.log_text() and "Traceback" not in hostd.log_text()
    deadline = time.monotonic() + 10
    while any(alive(pid) for pid in children) and time.monotonic() < deadline:
        time.sleep(0.1)
    assert not any(alive(pid) for pid in children)


def test_sigterm_with_the_broker_gone_still_exits_cleanly(mosquitto_broker, tmp_path):
    hostd = HostdProc(tmp_path / "data", ["--broker", mosquitto_broker.address, "--rig", "mqtt",
                                          "--rig-id", "absent", *SIZE]).start()
    mosquitto_broker.stop()
    assert hostd.stop() == 0, hostd.log_tail()
    assert not (hostd.data_dir / "hostd.json").exists()
    assert "hostd stopped" in hostd.log_text() and "Traceback" not in hostd.log_text()


def test_a_killed_rig_sim_and_broker_are_restarted_and_the_scan_ends_done(tmp_path):
    hostd = HostdProc(tmp_path / "data", ["--time-scale", "8", *SIZE]).start()
    try:
        broker_pid, sim_pid = _children(hostd)
        api = hostd.api()
        job_id = api.request("start", views=12)["job"]
        wait_job(api, job_id, min_done=2, timeout=60)
        os.kill(sim_pid, signal.SIGKILL)
        # Back well before offline_wait (600 s): the scan goes on with the new rig-sim.
        wait_job(api, job_id, min_done=5, timeout=60)
        new_sim = _children(hostd)[1]
        assert new_sim != sim_pid and alive(new_sim)
        api.close()
        os.kill(broker_pid, signal.SIGKILL)
        # Same port again: the API answers a new client there.
        deadline = time.monotonic() + 30
        while True:
            try:
                api = hostd.api()
                api.request("status", timeout=2)
                break
            except Exception:
                assert time.monotonic() < deadline, hostd.log_tail()
                time.sleep(0.3)
        rec = wait_job(api, job_id, timeout=120)
        api.close()
        assert rec["state"] == "done" and rec["done"] == 12, rec
        restarts = rec["stages"][0]["result"]["restarts"]
        assert [r["child"] for r in restarts] == ["rig-sim", "broker"], restarts
        assert all(r["exit"] == -signal.SIGKILL for r in restarts), restarts
        log = hostd.log_text()
        assert "rig-sim exited (code -9); restarting it" in log
        assert "broker exited (code -9); restarting it" in log
        assert f"job {job_id}: rig-sim restarted during capture" in log
        assert not alive(broker_pid) and not alive(sim_pid)
    finally:
        assert hostd.stop() == 0
