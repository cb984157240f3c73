"""Two hostds on one broker, each with its own id, rig-sim and data dir: the job API of each lives
under arcscan/v1/hostd/<id>/, a start to one scans on its rig only and leaves the other's jobs
alone, the CLI reaches either by id, and a third hostd with an id already served is refused."""

from __future__ import annotations

import json
import subprocess
import sys
import threading
from pathlib import Path

from hostd.api import ApiClient
from hostd.config import read_runtime

from hostd_proc import HostdProc, wait_job

ARCSCAN = str(Path(sys.executable).parent / "arcscan")


class IdHostd(HostdProc):
    """HostdProc whose client asks the job API of the id the hostd wrote to its hostd.json."""

    def api(self) -> ApiClient:
        info = read_runtime(self.data_dir)
        assert info, "hostd wrote no runtime file"
        host, port = info["broker"].rsplit(":", 1)
        return ApiClient(host, int(port), hostd_id=info.get("hostd_id")).connect()


def _hostd(tmp_path: Path, broker: str, hostd_id: str, rig_id: str) -> IdHostd:
    return IdHostd(tmp_path / hostd_id, ["--broker", broker, "--rig", "sim", "--rig-id", rig_id,
                                         "--hostd-id", hostd_id, "--time-scale", "50",
                                         "--size", "32x24"])


def _cli(*commands: list[str]) -> list[subprocess.CompletedProcess]:
    """`arcscan` with each argument list, all running at once."""
    procs = [subprocess.Popen([ARCSCAN, *args], stdout=subprocess.PIPE, stderr=subprocess.PIPE,
                              text=True) for args in commands]
    out = []
    for args, proc in zip(commands, procs):
        stdout, stderr = proc.communicate(timeout=30)
        out.append(subprocess.CompletedProcess(args, proc.returncode, stdout, stderr))
    return out


def test_two_hostds_with_ids_share_a_broker_and_a_third_on_a_served_id_is_refused(
        mosquitto_broker, mqtt_probe, tmp_path):
    broker = mosquitto_broker.address
    probe = mqtt_probe("watch").subscribe("arcscan/v1/+/cmd").subscribe("arcscan/v1/hostd/#")
    a, b = _hostd(tmp_path, broker, "a", "rig-a"), _hostd(tmp_path, broker, "b", "rig-b")
    errors: list[BaseException] = []

    def start(h: IdHostd) -> None:
        try:
            h.start()
        except BaseException as exc:
            errors.append(exc)

    threads = [threading.Thread(target=start, args=(h,)) for h in (a, b)]
    for t in threads:
        t.start()
    for t in threads:
        t.join()
    try:
        assert not errors, errors
        # A third hostd on id `a` while a serves it: refused before it starts anything.
        twin = IdHostd(tmp_path / "twin", ["--broker", broker, "--rig", "sim", "--rig-id", "rig-twin",
                                           "--hostd-id", "a", "--size", "32x24"])
        twin.data_dir.mkdir()
        log = twin.log_path.open("ab")
        twin.proc = subprocess.Popen([str(Path(sys.executable).parent / "hostd"), "run", "--data-dir",
                                      str(twin.data_dir), "--http", "off", *twin.args],
                                     stdout=log, stderr=subprocess.STDOUT, start_new_session=True)
        log.close()
        with a.api() as api_a, b.api() as api_b:
            job_b = api_b.request("start", views=2, name="bee")["job"]
            wait_job(api_b, job_b, timeout=60)
            before_b = api_b.request("list")["jobs"]
            assert [j["job"] for j in before_b] == [job_b]
            moves_b = len([m for m in probe.messages if m.topic == "arcscan/v1/rig-b/cmd"
                           and json.loads(m.payload).get("op") == "move"])
            job_a = api_a.request("start", views=3, name="ant")["job"]
            rec = wait_job(api_a, job_a, timeout=60)
            assert rec["state"] == "done" and rec["done"] == 3, rec
            # b's jobs and b's rig were left alone.
            assert api_b.request("list")["jobs"] == before_b
            cmds = [(m.topic, json.loads(m.payload)) for m in probe.messages if m.topic.endswith("/cmd")]
            assert len([1 for t, c in cmds if t == "arcscan/v1/rig-a/cmd" and c.get("op") == "move"]) >= 3
            assert len([1 for t, c in cmds if t == "arcscan/v1/rig-b/cmd" and c.get("op") == "move"]) == moves_b
            assert len(list((a.data_dir / "scans" / "ant" / "images").glob("*.png"))) == 3
            assert not (b.data_dir / "scans" / "ant").exists()
            # Every job-API message was on an id's root: none on the single root's topics.
            roots = {m.topic.split("/")[3] for m in probe.messages if m.topic.startswith("arcscan/v1/hostd/")}
            assert roots == {"a", "b"}, roots
        for hostd_id in ("a", "b"):
            probe.wait_for(f"arcscan/v1/hostd/{hostd_id}/status", lambda m: m.payload == b"online")
        status = mqtt_probe("late").subscribe("arcscan/v1/hostd/+/status")
        for hostd_id in ("a", "b"):  # retained: a client that comes later sees both online
            status.wait_for(f"arcscan/v1/hostd/{hostd_id}/status", lambda m: m.payload == b"online")
        # The CLI (three at once): by id on the broker, the id before the command, or by the
        # data dir (its hostd.json names the id).
        by_id, before, by_dir = _cli(["scan", "list", "--broker", broker, "--hostd", "b", "--json"],
                                     ["--hostd", "a", "scan", "list", "--broker", broker, "--json"],
                                     ["scan", "list", "--data-dir", str(a.data_dir)])
        assert [j["job"] for j in json.loads(by_id.stdout)] == [job_b], by_id.stderr
        assert [j["job"] for j in json.loads(before.stdout)] == [job_a], before.stderr
        assert by_dir.returncode == 0 and job_a in by_dir.stdout and job_b not in by_dir.stdout, by_dir
        # The twin gave up with one line naming the root, and took nothing over.
        assert twin.proc.wait(30) == 1, twin.log_tail()
        refusal = [line for line in twin.log_text().splitlines() if "ERROR" in line]
        assert len(refusal) == 1 and "another hostd already serves the job API at arcscan/v1/hostd/a/" \
            in refusal[0], twin.log_tail()
        assert not any(m.topic == "arcscan/v1/rig-twin/cmd" for m in probe.messages)
        assert read_runtime(twin.data_dir) is None
        with a.api() as api_a:
            assert api_a.request("status")["rig"]["id"] == "rig-a"
    finally:
        a.stop()
        b.stop()
    status.wait_for("arcscan/v1/hostd/a/status", lambda m: m.payload == b"offline")
