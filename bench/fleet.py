"""Fleet: many rig-sims on one mosquitto, each driven through a scan-like loop (home, then a grid
of moves with pings between) by its own client process, as one hostd per rig would. Prints ack
latency per rig against a single rig alone, measured in the same run, and any cross-talk.

    .venv/bin/python bench/fleet.py --rigs 50 --seconds 20
    .venv/bin/python bench/fleet.py --rigs 3 --seconds 5 --json      # the e2e test's run

Why rig-level drivers and not 50 hostds: hostd drives one rig, and its job API lives on fixed
topics (arcscan/v1/hostd/...), so two hostds on one broker would both take every request.
Rig topics are per rig id; that is what a fleet on one broker shares, and what this measures.
A spy on arcscan/v1/+/ack and +/event counts any message on one rig's topics that answers
another rig's command (cross-talk); a driver counts any ack or event it did not ask for.
"""

from __future__ import annotations

import argparse
import json
import math
import os
import queue
import shutil
import statistics
import subprocess
import sys
import tempfile
import threading
import time
from pathlib import Path

from hostd import protocol as p
from hostd.broker import EmbeddedBroker
from hostd.mqttclient import new_client
from hostd.rig.sim import RigSim

GRID = [(arc, table) for arc in (-60.0, -30.0, 0.0, 30.0, 60.0) for table in (0.0, 90.0, 180.0)]


def percentile(values: list[float], q: float) -> float:
    ordered = sorted(values)
    return ordered[min(len(ordered) - 1, math.ceil(q * len(ordered)) - 1)]


# ---------------------------------------------------------------- one rig's driver (a process)

def drive(broker: str, rig_id: str, seconds: float, pings_per_pose: int) -> dict:
    """Home the rig, then move through GRID (pinging between moves) until `seconds` pass."""
    host, port = broker.rsplit(":", 1)
    inbox: queue.Queue = queue.Queue()
    client = new_client(f"fleet-{rig_id}")
    client.on_message = lambda c, u, m: inbox.put((time.perf_counter(), m.topic, m.payload))
    subscribed = threading.Event()
    client.on_connect = lambda c, u, f, rc, pr: c.subscribe(
        [(p.topic(rig_id, n), 1) for n in ("ack", "event")])
    client.on_subscribe = lambda c, u, mid, rcs, pr: subscribed.set()
    client.connect(host, int(port), keepalive=10)
    client.loop_start()
    subscribed.wait(10)
    sent: dict[str, float] = {}
    latencies: list[float] = []
    stray = 0
    n = 0

    def command(op: str, wait_event: str | None = None, **fields) -> None:
        nonlocal n, stray
        n += 1
        cid = f"{rig_id[-6:]}.{n}"
        sent[cid] = time.perf_counter()
        client.publish(p.topic(rig_id, "cmd"), p.encode_command(op, cid, **fields), qos=1)
        acked = False
        deadline = time.monotonic() + 120
        while time.monotonic() < deadline:
            try:
                t, topic, payload = inbox.get(timeout=1)
            except queue.Empty:
                continue
            body = json.loads(payload)
            if body.get("id") not in sent and body.get("ev") not in ("boot", "estop", "fault"):
                stray += 1
                continue
            if topic.endswith("/ack") and body.get("id") == cid:
                latencies.append((t - sent[cid]) * 1000)
                if not body.get("ok"):
                    raise SystemExit(f"{rig_id}: {op} refused: {body}")
                acked = True
                if wait_event is None:
                    return
            elif topic.endswith("/event") and body.get("id") == cid and body.get("ev") == wait_event:
                if acked:
                    return
        raise SystemExit(f"{rig_id}: no answer to {op} in 120 s")

    command("home", "homed")
    end = time.monotonic() + seconds
    poses = 0
    while time.monotonic() < end:
        arc, table = GRID[poses % len(GRID)]
        command("move", "arrived", arc=arc, table=table)
        poses += 1
        for _ in range(pings_per_pose):
            command("ping")
    client.loop_stop()
    client.disconnect()
    return {"rig": rig_id, "latencies_ms": latencies, "poses": poses, "stray": stray}


def drive_all(broker: str, rig_ids: list[str], seconds: float, pings_per_pose: int) -> dict:
    """drive() each rig in a thread of this process (its own paho client and network thread,
    as a hostd per rig would have); the results, and this process's CPU time over its wall
    time from here (imports left out)."""
    cpu0, t0 = time.process_time(), time.monotonic()
    results: list[dict | None] = [None] * len(rig_ids)
    errors: list[BaseException] = []

    def one(i: int, rid: str) -> None:
        try:
            results[i] = drive(broker, rid, seconds, pings_per_pose)
        except BaseException as exc:  # SystemExit from drive() too: reported, not lost in a thread
            errors.append(exc)

    threads = [threading.Thread(target=one, args=(i, rid), daemon=True) for i, rid in enumerate(rig_ids)]
    for t in threads:
        t.start()
    for t in threads:
        t.join()
    if errors:
        raise SystemExit(f"fleet driver: {errors[0]}")
    return {"results": results, "cpu_s": time.process_time() - cpu0, "wall_s": time.monotonic() - t0}


# ---------------------------------------------------------------- the run

class Spy:
    """Every ack and event of every rig: each must answer a command of the rig it names."""

    def __init__(self, broker: EmbeddedBroker) -> None:
        self.crossed = 0
        self.seen = 0
        self.lock = threading.Lock()
        self.client = new_client("fleet-spy")
        self.client.on_message = self._on_message
        done = threading.Event()
        self.client.on_connect = lambda c, u, f, rc, pr: c.subscribe(
            [("arcscan/v1/+/ack", 1), ("arcscan/v1/+/event", 1)])
        self.client.on_subscribe = lambda c, u, mid, rcs, pr: done.set()
        self.client.connect(broker.host, broker.port, keepalive=10)
        self.client.loop_start()
        done.wait(10)

    def _on_message(self, c, u, msg) -> None:
        rig = msg.topic.split("/")[2]
        cid = json.loads(msg.payload).get("id")
        with self.lock:
            self.seen += 1
            if cid is not None and str(cid).split(".")[0] != rig[-6:]:
                self.crossed += 1

    def close(self) -> None:
        self.client.loop_stop()
        self.client.disconnect()


def run_phase(broker: EmbeddedBroker, rig_ids: list[str], args, work: Path,
              one_client: bool = False, binary: str = "") -> tuple[list[dict], dict]:
    """The drivers' results, and where the CPU went: each rig-sim's share of one CPU while idle
    (connected, no command) and while scanning, each client process's, as medians over them.
    A client process per rig, or (`one_client`) one for all of them, a thread per rig."""
    sims = [RigSim(broker.address, rid, args.time_scale, binary=binary,
                   log_path=work / f"{rid}.log").start() for rid in rig_ids]
    try:
        pids = [sim.proc.pid for sim in sims]
        idle = _cpu_shares(pids, args.idle)
        cpu0, t0 = [cpu_seconds(pid) for pid in pids], time.monotonic()
        groups = [rig_ids] if one_client else [[rid] for rid in rig_ids]
        drivers = [subprocess.Popen([sys.executable, __file__, "--driver", ",".join(group), "--broker",
                                     broker.address, "--seconds", str(args.seconds),
                                     "--pings", str(args.pings)],
                                    stdout=subprocess.PIPE, text=True) for group in groups]
        results, clients = [], []
        for d in drivers:
            out, _ = d.communicate(timeout=args.seconds + 300)
            if d.returncode != 0:
                raise SystemExit(f"fleet: a driver failed ({d.returncode}): {out[-500:]}")
            done = json.loads(out.strip().splitlines()[-1])
            results += done["results"]
            clients.append(done["cpu_s"] / done["wall_s"])
        wall = time.monotonic() - t0
        busy = [(cpu_seconds(pid) - c) / wall for pid, c in zip(pids, cpu0)]
        cpu = {"sim_idle": statistics.median(idle), "sim_scanning": statistics.median(busy),
               "client": statistics.median(clients),
               "sims_total": sum(busy), "clients_total": sum(clients)}
        return results, {k: round(v, 4) for k, v in cpu.items()}
    finally:
        for sim in sims:
            sim.stop()


def _cpu_shares(pids: list[int], seconds: float) -> list[float]:
    """Each process's share of one CPU over the next `seconds`."""
    before, t0 = [cpu_seconds(pid) for pid in pids], time.monotonic()
    time.sleep(seconds)
    wall = time.monotonic() - t0
    return [(cpu_seconds(pid) - b) / wall for pid, b in zip(pids, before)]


def cpu_seconds(pid: int) -> float:
    """User + system CPU time of a process so far."""
    fields = Path(f"/proc/{pid}/stat").read_text().rsplit(")", 1)[1].split()
    return (int(fields[11]) + int(fields[12])) / os.sysconf("SC_CLK_TCK")


def summary(results: list[dict]) -> dict:
    every = [x for r in results for x in r["latencies_ms"]]
    per_rig = [(statistics.median(r["latencies_ms"]), percentile(r["latencies_ms"], 0.99))
               for r in results]
    return {"rigs": len(results), "acks": len(every), "poses": sum(r["poses"] for r in results),
            "median_ms": round(statistics.median(every), 3),
            "p99_ms": round(percentile(every, 0.99), 3),
            "rig_median_ms_worst": round(max(m for m, _ in per_rig), 3),
            "rig_p99_ms_median": round(statistics.median(q for _, q in per_rig), 3),
            "rig_p99_ms_worst": round(max(q for _, q in per_rig), 3),
            "stray": sum(r["stray"] for r in results)}


def main(argv: list[str] | None = None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("--rigs", type=int, default=50)
    ap.add_argument("--seconds", type=float, default=20.0, help="scanning time per phase")
    ap.add_argument("--time-scale", type=float, default=50.0)
    ap.add_argument("--pings", type=int, default=3, help="pings after each move")
    ap.add_argument("--clients", default="process,one",
                    help="how the fleet is driven, one phase each: 'process' (a client process "
                         "per rig) and/or 'one' (one process, a thread and a paho client per rig)")
    ap.add_argument("--rig-sim", action="append", default=[], metavar="LABEL=PATH",
                    help="a rig-sim binary to run the phases with, named LABEL in the table "
                         "(repeatable, e.g. to compare a build before a change; default: the built one)")
    ap.add_argument("--idle", type=float, default=2.0,
                    help="seconds the rig-sims sit idle before scanning (their idle CPU is measured)")
    ap.add_argument("--json", action="store_true")
    ap.add_argument("--driver", help=argparse.SUPPRESS)
    ap.add_argument("--broker", help=argparse.SUPPRESS)
    args = ap.parse_args(argv)
    if args.driver:
        print(json.dumps(drive_all(args.broker, args.driver.split(","), args.seconds, args.pings)))
        return 0
    if args.rigs < 1:
        ap.error("--rigs must be at least 1")
    kinds = [k.strip() for k in args.clients.split(",") if k.strip()]
    if not kinds or set(kinds) - {"process", "one"}:
        ap.error(f"--clients {args.clients!r}: 'process', 'one' or both, comma-separated")
    args.clients = [k == "one" for k in kinds]
    sims = []
    for item in args.rig_sim:
        label, sep, path = item.partition("=")
        if not sep or not label or not Path(path).is_file():
            ap.error(f"--rig-sim {item!r}: give LABEL=PATH of a rig-sim binary")
        sims.append((label, path))
    args.rig_sim = sims or [("", "")]
    work = Path(tempfile.mkdtemp(prefix="arcscan-fleet-"))
    work.chmod(0o755)  # run by root, mosquitto drops to its own user, which must get in
    broker = EmbeddedBroker(folder=work / "broker").start()
    spy = Spy(broker)
    try:
        phases = []
        fleet_ids = [f"fleet-{i:03d}" for i in range(args.rigs)]
        runs = [(label, binary, ids, one) for label, binary in args.rig_sim
                for ids, one in [(["solo"], False)] + [(fleet_ids, one) for one in args.clients]]
        for label, binary, ids, one in runs:
            cpu0, t0 = cpu_seconds(broker.proc.pid), time.monotonic()
            results, cpu = run_phase(broker, ids, args, work, one_client=one, binary=binary)
            phase = summary(results)
            phase["cpu"] = cpu
            # Is the broker the bottleneck? Its share of one CPU while the phase ran.
            phase["broker_cpu"] = round((cpu_seconds(broker.proc.pid) - cpu0)
                                        / (time.monotonic() - t0), 3)
            phase["clients"] = "one process" if one else "a process per rig"
            phase["rig_sim"] = label
            phases.append(phase)
        # The first rig-sim's phases are the result; any other's are printed beside them.
        per_sim = 1 + len(args.clients)
        single, fleets = phases[0], phases[1:per_sim]
    finally:
        spy.close()
        broker.close()
        shutil.rmtree(work, ignore_errors=True)
    fleet = fleets[0]
    result = {"single": single, "fleet": fleet, "fleets": fleets, "crossed": spy.crossed,
              "spied": spy.seen, "p99_ratio": round(fleet["p99_ms"] / single["p99_ms"], 2),
              "p99_ratios": [round(f["p99_ms"] / single["p99_ms"], 2) for f in fleets],
              "phases": phases,
              "time_scale": args.time_scale, "seconds": args.seconds, "cpus": os.cpu_count(),
              "load": [round(x, 2) for x in os.getloadavg()]}
    if args.json:
        print(json.dumps(result))
        return 0
    rows = [(("" if not ph["rig_sim"] else f"{ph['rig_sim']}: ")
             + ("single rig alone" if ph["rigs"] == 1 and n % per_sim == 0 else f"fleet, {ph['clients']}"), ph)
            for n, ph in enumerate(phases)]
    print(f"fleet: {args.rigs} rig-sims on one mosquitto, {args.seconds:g} s of scanning each "
          f"phase at time scale {args.time_scale:g}, {os.cpu_count()} CPUs, load at the end "
          f"{result['load'][0]}")
    print("| run | rigs | acks | poses | ack median ms | ack p99 ms | worst rig's p99 ms | stray "
          "| broker CPU |")
    print("| --- | --- | --- | --- | --- | --- | --- | --- | --- |")
    for name, s in rows:
        print(f"| {name} | {s['rigs']} | {s['acks']} | {s['poses']} | {s['median_ms']} | "
              f"{s['p99_ms']} | {s['rig_p99_ms_worst']} | {s['stray']} | "
              f"{s['broker_cpu'] * 100:.0f} % |")
    ratios = ", ".join(f"{round(f['p99_ms'] / phases[n - n % per_sim]['p99_ms'], 2)}x ({name})"
                       for n, (name, f) in enumerate(rows) if n % per_sim)
    print(f"p99 fleet / single: {ratios} (target 2x); cross-talk: {spy.crossed} of {spy.seen} "
          "acks and events")
    print("CPU, share of one core (median per process; totals over the phase's processes):")
    print("| run | rig-sim idle | rig-sim scanning | client process | all rig-sims | all clients |")
    print("| --- | --- | --- | --- | --- | --- |")
    for name, s in rows:
        c = s["cpu"]
        print(f"| {name} | {c['sim_idle'] * 100:.1f} % | {c['sim_scanning'] * 100:.1f} % | "
              f"{c['client'] * 100:.1f} % | {c['sims_total'] * 100:.0f} % | {c['clients_total'] * 100:.0f} % |")
    return 0


if __name__ == "__main__":
    sys.exit(main())
