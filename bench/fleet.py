"""Fleet: many rig-sims on one mosquitto, each driven through a scan-like loop (home, then a grid
of moves with pings between) by its own client process, as one hostd per rig would. Prints ack
latency per rig against a single rig alone, measured in the same run, and any cross-talk.

    .venv/bin/python bench/fleet.py --rigs 50 --seconds 20
    .venv/bin/python bench/fleet.py --rigs 3 --seconds 5 --json      # the e2e test's run

    .venv/bin/python bench/fleet.py --clients hostd --hostds 10 --seconds 20   # real hostds

The rig-level phases ('process', 'one') drive the rigs' own topics from bench clients: the
load a fleet puts on one broker, without hostd's Python around it. The 'hostd' phases run real
`hostd run` services on the shared broker, one per rig-sim, each with its own id (its job API
under arcscan/v1/hostd/<id>/, the rig-sim its child), all scanning through the job API: first
one hostd alone, then the fleet. There the rigs' ack latency is measured by a spy on
arcscan/v1/+/cmd and +/ack (a command's first arrival to its first ack, both as the spy
receives them: under load its thread may read a command and its ack in one go, so that figure
is a lower bound), the job API's by the clients that drive the hostds (request to ack, a whole
round trip through a hostd). The spy and the clients are each a process of their own, apart
from the bench's: sharing one GIL, each one's wait for it was timed as the other's latency.
A spy on arcscan/v1/+/ack and +/event counts any message on one rig's topics that answers
another rig's command (cross-talk); a driver counts any ack or event it did not ask for.
"""

from __future__ import annotations

import argparse
import json
import math
import os
import queue
import random
import shutil
import signal
import statistics
import subprocess
import sys
import tempfile
import threading
import time
from pathlib import Path

from hostd import protocol as p
from hostd.api import ApiClient
from hostd.broker import EmbeddedBroker
from hostd.config import read_runtime
from hostd.mqttclient import new_client
from hostd.rig.sim import RigSim

GRID = [(arc, table) for arc in (-60.0, -30.0, 0.0, 30.0, 60.0) for table in (0.0, 90.0, 180.0)]


def percentile(values: list[float], q: float) -> float:
    ordered = sorted(values)
    return ordered[min(len(ordered) - 1, math.ceil(q * len(ordered)) - 1)]


# ---------------------------------------------------------------- one rig's driver (a process)

def start_delay(rig_id: str, stagger: float, seed: int) -> float:
    """How long a rig waits after the common start before it homes: 0 for every rig (lockstep, the
    worst case: every rig's commands and acks land at the same instants), else a seeded draw in
    [0, stagger), as rigs started by different people at different times would be."""
    return random.Random(f"{seed}:{rig_id}").uniform(0.0, stagger) if stagger > 0 else 0.0


def drive(broker: str, rig_id: str, seconds: float, pings_per_pose: int,
          ready: threading.Barrier | None = None, delay: float = 0.0) -> dict:
    """Connect, wait at `ready` (every driver of the phase connected, the clock not yet running),
    wait `delay`, then home the rig and move through GRID (pinging between moves) until `seconds`
    pass."""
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
    if ready is not None:
        ready.wait()
    time.sleep(delay)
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


def in_threads(count: int, work, on_error=None) -> list:
    """work(i) for i in range(count), each in a thread of this process; their results in order.
    The first exception (SystemExit too: not lost in a thread) is raised as SystemExit once every
    thread has ended; on_error() runs when one fails (to release the others)."""
    results: list = [None] * count
    errors: list[BaseException] = []

    def one(i: int) -> None:
        try:
            results[i] = work(i)
        except BaseException as exc:
            errors.append(exc)
            if on_error is not None:
                on_error()

    threads = [threading.Thread(target=one, args=(i,), daemon=True) for i in range(count)]
    for t in threads:
        t.start()
    for t in threads:
        t.join()
    if errors:
        raise SystemExit(str(errors[0]))
    return results


def drive_all(broker: str, rig_ids: list[str], seconds: float, pings_per_pose: int,
              stagger: float = 0.0, seed: int = 0) -> dict:
    """drive() each rig in a thread of this process (its own paho client and network thread,
    as a hostd per rig would have); the results, and this process's CPU time over its wall
    time from the start. Once every rig's client is connected it prints "ready" and waits for a
    line on stdin: the phase's clock starts when every driver process is ready, so no driver
    scans while others are still importing and connecting."""
    clock: dict[str, float] = {}

    def start() -> None:  # the barrier's action: runs once, when every rig's client is connected
        print("ready", flush=True)
        sys.stdin.readline()
        clock.update(cpu0=time.process_time(), t0=time.monotonic())

    ready = threading.Barrier(len(rig_ids), action=start)

    try:
        results = in_threads(len(rig_ids), lambda i: drive(broker, rig_ids[i], seconds, pings_per_pose, ready,
                                                           start_delay(rig_ids[i], stagger, seed)),
                             on_error=ready.abort)
    except SystemExit as exc:
        raise SystemExit(f"fleet driver: {exc}") from None
    return {"results": results, "cpu_s": time.process_time() - clock["cpu0"],
            "wall_s": time.monotonic() - clock["t0"]}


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
        if rig.startswith(HOSTD_RIG):
            return  # a hostd's rig: its ids are hostd's (RigSpy checks those)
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
        groups = [rig_ids] if one_client else [[rid] for rid in rig_ids]
        drivers = [subprocess.Popen([sys.executable, __file__, "--driver", ",".join(group), "--broker",
                                     broker.address, "--seconds", str(args.seconds),
                                     "--pings", str(args.pings), "--stagger", str(args.stagger),
                                     "--seed", str(args.seed)],
                                    stdin=subprocess.PIPE, stdout=subprocess.PIPE, text=True)
                   for group in groups]
        for d in drivers:  # every driver imported and connected before any of them scans
            line = d.stdout.readline()
            if line.strip() != "ready":
                d.wait(30)
                raise SystemExit(f"fleet: a driver failed ({d.returncode}) before it was ready: "
                                 f"{(line + d.stdout.read())[-500:]}")
        cpu0, t0 = [cpu_seconds(pid) for pid in pids], time.monotonic()
        for d in drivers:
            d.stdin.write("go\n")
            d.stdin.close()
        results, clients = [], []
        for d in drivers:
            out = d.stdout.read()
            d.wait(args.seconds + args.stagger + 300)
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


# ---------------------------------------------------------------- real hostds, one per rig

HOSTD_RIG = "hrig-"  # rig ids of the hostd phases' rig-sims


class RigSpyRecorder:
    """The hostd phases' rig traffic: each command's first arrival on arcscan/v1/<rig>/cmd and
    its first ack, as this client receives them; an ack whose id was never sent on that rig's
    cmd topic is cross-talk (or a stray). It runs in a process of its own (`--rig-spy`, see
    RigSpy): in the bench's process its network thread would wait for the GIL behind the job API
    clients' threads, and that wait would be timed as the rigs' latency."""

    def __init__(self, broker: str) -> None:
        self.lock = threading.Lock()
        self.sent: dict[tuple[str, str], float] = {}
        self.acked: set[tuple[str, str]] = set()
        self.latencies: dict[str, list[float]] = {}
        self.moves: dict[str, int] = {}
        self.stray: dict[str, int] = {}
        self.client = new_client("fleet-rigspy")
        self.client.on_message = self._on_message
        done = threading.Event()
        # QoS 0 for both: a QoS 1 delivery of the commands would wait on this client's in-flight
        # window (20 by default) while the acks (QoS 0) pass, so an ack could come before its command.
        self.client.on_connect = lambda c, u, f, rc, pr: c.subscribe(
            [(f"arcscan/v1/+/{n}", 0) for n in ("cmd", "ack")])
        self.client.on_subscribe = lambda c, u, mid, rcs, pr: done.set()
        host, port = broker.rsplit(":", 1)
        self.client.connect(host, int(port), keepalive=10)
        self.client.loop_start()
        if not done.wait(10):
            raise SystemExit("fleet rig spy: no subscription in 10 s")

    def _on_message(self, c, u, msg) -> None:
        t = time.perf_counter()
        _, _, rig, name = msg.topic.split("/", 3)
        if not rig.startswith(HOSTD_RIG):
            return
        try:
            body = json.loads(msg.payload)
        except ValueError:
            return
        key = (rig, str(body.get("id")))
        with self.lock:
            if name == "cmd":
                self.sent.setdefault(key, t)  # a resend keeps the first send's time
                if body.get("op") == "move" and key not in self.acked:
                    self.moves[rig] = self.moves.get(rig, 0) + 1
            elif key in self.acked:
                pass  # the ack of a resend
            elif key in self.sent:
                self.acked.add(key)
                self.latencies.setdefault(rig, []).append((t - self.sent[key]) * 1000)
            else:
                self.stray[rig] = self.stray.get(rig, 0) + 1

    def take(self, rigs: list[str]) -> list[dict]:
        """Each rig's results since the last take, in drive()'s shape."""
        with self.lock:
            out = [{"rig": r, "latencies_ms": self.latencies.pop(r, []), "poses": self.moves.pop(r, 0),
                    "stray": self.stray.pop(r, 0)} for r in rigs]
        return out

    def serve(self) -> None:
        """`--rig-spy`: "ready", then one JSON line for each "take RIG,RIG" line on stdin, until
        stdin ends."""
        print("ready", flush=True)
        for line in sys.stdin:
            op, _, rigs = line.strip().partition(" ")
            if op != "take":
                break
            print(json.dumps(self.take(rigs.split(",") if rigs else [])), flush=True)
        self.client.loop_stop()
        self.client.disconnect()


class RigSpy:
    """RigSpyRecorder in its own process, asked over a pipe."""

    def __init__(self, broker: EmbeddedBroker) -> None:
        self.proc = subprocess.Popen([sys.executable, __file__, "--rig-spy", "--broker", broker.address],
                                     stdin=subprocess.PIPE, stdout=subprocess.PIPE, text=True)
        line = self.proc.stdout.readline()
        if line.strip() != "ready":
            self.proc.kill()
            raise SystemExit(f"fleet: the rig spy failed before it was ready: {line[-500:]}")

    def take(self, rigs: list[str]) -> list[dict]:
        self.proc.stdin.write(f"take {','.join(rigs)}\n")
        self.proc.stdin.flush()
        return json.loads(self.proc.stdout.readline())

    def close(self) -> None:
        self.proc.stdin.close()
        try:
            self.proc.wait(10)
        except subprocess.TimeoutExpired:
            self.proc.kill()


def _hostd_children(pid: int) -> list[int]:
    out = []
    for task in Path("/proc").glob("[0-9]*"):
        try:
            if int(Path(task, "stat").read_text().rsplit(")", 1)[1].split()[1]) == pid:
                out.append(int(task.name))
        except (OSError, ValueError, IndexError):
            continue
    return out


def _is_radiance(pid: int) -> bool:
    try:
        return b"radiance" in Path(f"/proc/{pid}/cmdline").read_bytes()
    except OSError:
        return False


def run_hostd_phase(broker: EmbeddedBroker, spy: RigSpy, count: int, args, work: Path,
                    binary: str = "", label: str = "") -> tuple[list[dict], dict]:
    """`count` real hostds on the broker, each `hostd run --hostd-id` with its rig-sim, all
    scanning through their job APIs (start, then status every 0.25 s until done, again) for
    args.seconds; the rigs' results (from the spy), and the job API's and the CPU's figures."""
    tag = "solo" if count == 1 else "fleet"
    names = [f"{tag}{label}-{i:03d}" for i in range(count)]
    hostd = str(Path(sys.executable).parent / "hostd")
    procs, dirs = [], []
    t_start = time.monotonic()
    for name in names:
        data = work / f"hostd-{name}"
        data.mkdir(parents=True)
        (data / "hostd.toml").write_text("[pipeline]\ntrain = false\n"
                                         + (f'[rig]\nsim_binary = "{binary}"\n' if binary else ""))
        log = (data / "hostd.log").open("ab")
        procs.append(subprocess.Popen(
            [hostd, "run", "--data-dir", str(data), "--broker", broker.address, "--rig", "sim",
             "--rig-id", f"{HOSTD_RIG}{name}", "--hostd-id", name, "--time-scale", f"{args.time_scale:g}",
             "--size", args.hostd_size, "--http", "off"], stdout=log, stderr=subprocess.STDOUT,
            start_new_session=True))
        log.close()
        dirs.append(data)
    drivers: list[subprocess.Popen] = []
    try:
        deadline = time.monotonic() + 300
        for proc, data, name in zip(procs, dirs, names):
            while True:
                if proc.poll() is not None:
                    tail = (data / "hostd.log").read_text(errors="replace").splitlines()[-3:]
                    raise SystemExit(f"fleet: hostd {name} exited {proc.returncode}: {' | '.join(tail)}")
                info = read_runtime(data)
                if info and info.get("pid") == proc.pid and time.monotonic() < deadline:
                    api = None
                    try:
                        api = ApiClient(broker.host, broker.port, hostd_id=name).connect()
                        api.request("status", timeout=10)
                        break
                    except Exception:
                        pass
                    finally:
                        if api is not None:
                            api.close()
                if time.monotonic() > deadline:
                    raise SystemExit(f"fleet: hostd {name} did not answer in 300 s")
                time.sleep(0.2)
        started_s = time.monotonic() - t_start
        # Each hostd lists radiance's models once at start (a child importing torch): let those
        # end, so the scanning is measured alone.
        while any(_is_radiance(c) for proc in procs for c in _hostd_children(proc.pid)):
            if time.monotonic() > deadline:
                break
            time.sleep(0.5)
        pids = [proc.pid for proc in procs]
        sims = [c for pid in pids for c in _hostd_children(pid) if _cmdline(c).startswith("rig-sim")
                or "/rig-sim" in _cmdline(c)]
        idle = _cpu_shares(pids, args.idle)  # each hostd waiting for a request
        # The job API's clients: one process (a thread each), apart from the bench's own and the
        # rig spy's, so that neither's wait for a GIL is timed as the other's latency.
        driver = subprocess.Popen([sys.executable, __file__, "--api-driver", ",".join(names), "--broker",
                                   broker.address, "--seconds", str(args.seconds),
                                   "--hostd-views", str(args.hostd_views), "--stagger",
                                   str(args.stagger), "--seed", str(args.seed)],
                                  stdin=subprocess.PIPE, stdout=subprocess.PIPE, text=True)
        drivers.append(driver)
        line = driver.stdout.readline()
        if line.strip() != "ready":
            driver.wait(30)
            raise SystemExit(f"fleet: the job API driver failed ({driver.returncode}) before it was "
                             f"ready: {(line + driver.stdout.read())[-500:]}")
        spy.take([f"{HOSTD_RIG}{n}" for n in names])  # what came before the scanning is not counted
        cpu0 = [cpu_seconds(pid) for pid in pids]
        sim0 = {pid: cpu_seconds(pid) for pid in sims}
        t0 = time.monotonic()
        driver.stdin.write("go\n")
        driver.stdin.close()
        out = driver.stdout.read()
        driver.wait(args.seconds + args.stagger + 300)
        if driver.returncode != 0:
            raise SystemExit(f"fleet: the job API driver failed ({driver.returncode}): {out[-500:]}")
        done = json.loads(out.strip().splitlines()[-1])
        api_ms = [r["api_ms"] for r in done["results"]]
        start_ms = [x for r in done["results"] for x in r["start_ms"]]
        jobs = sum(r["jobs"] for r in done["results"])
        frames = sum(r["frames"] for r in done["results"])
        wall = time.monotonic() - t0
        busy = [(cpu_seconds(pid) - c) / wall for pid, c in zip(pids, cpu0)]
        sim_busy = [(cpu_seconds(pid) - c) / wall for pid, c in sim0.items() if Path(f"/proc/{pid}").exists()]
        results = spy.take([f"{HOSTD_RIG}{n}" for n in names])
        every = [x for one in api_ms for x in one]
        if not every:
            raise SystemExit("fleet: no job of any hostd ended within --seconds; give it more")
        extra = {"api_median_ms": round(statistics.median(every), 3),
                 "api_p99_ms": round(percentile(every, 0.99), 3),
                 "api_p99_ms_worst": round(max(percentile(one, 0.99) for one in api_ms if one), 3),
                 "api_start_median_ms": round(statistics.median(start_ms), 3),
                 "api_start_p99_ms": round(percentile(start_ms, 0.99), 3),
                 "api_requests": len(every), "jobs": jobs, "frames": frames,
                 "started_s": round(started_s, 1),
                 "cpu": {"hostd_idle": round(statistics.median(idle), 4),
                         "hostd": round(statistics.median(busy), 4), "hostds_total": round(sum(busy), 4),
                         "sim_scanning": round(statistics.median(sim_busy), 4) if sim_busy else 0.0,
                         "sims_total": round(sum(sim_busy), 4),
                         "api_client": round(done["cpu_s"] / done["wall_s"], 4)}}
        return results, extra
    finally:
        for d in drivers:
            if d.poll() is None:
                d.kill()
                d.wait()
        for proc in procs:
            if proc.poll() is None:
                proc.send_signal(signal.SIGTERM)
        for proc in procs:
            try:
                proc.wait(60)
            except subprocess.TimeoutExpired:
                proc.kill()
                proc.wait()


def drive_hostd(api: ApiClient, name: str, seconds: float, views: int, delay: float) -> dict:
    """One hostd's scanning through its job API: after `delay`, start a job, then ask its status
    every 0.25 s until it ends, again, for `seconds`; each request's round trip, the starts'
    alone, jobs and frames."""
    time.sleep(delay)
    end, n = time.monotonic() + seconds, 0
    api_ms: list[float] = []
    start_ms: list[float] = []
    jobs = frames = 0
    while time.monotonic() < end:
        n += 1
        t = time.perf_counter()
        job = api.request("start", timeout=30, views=views, name=f"j{n}")["job"]
        took = [(time.perf_counter() - t) * 1000]
        while True:
            time.sleep(0.25)
            t = time.perf_counter()
            rec = api.request("status", timeout=30, job=job)["job"]
            took.append((time.perf_counter() - t) * 1000)
            if rec["state"] in ("done", "failed", "cancelled", "paused", "stopped"):
                break
        if rec["state"] != "done":
            raise SystemExit(f"job {job} of hostd {name} ended {rec['state']}: {rec.get('error')}")
        api_ms += took
        start_ms.append(took[0])
        jobs += 1
        frames += rec["done"]
    return {"api_ms": api_ms, "start_ms": start_ms, "jobs": jobs, "frames": frames}


def drive_hostds(broker: str, names: list[str], seconds: float, views: int, stagger: float,
                 seed: int) -> dict:
    """`--api-driver`: the hostds' job API clients, a thread and an ApiClient each in this one
    process (as one lab script driving them all), apart from the rig spy's process so that the
    two do not share a GIL. Prints "ready" once every client has its hostd's answer, and scans
    after a line on stdin. Each hostd's figures, and this process's CPU time over its wall time."""
    host, port = broker.rsplit(":", 1)
    apis = [ApiClient(host, int(port), hostd_id=name).connect() for name in names]
    try:
        for api in apis:
            api.request("status", timeout=30)
        print("ready", flush=True)
        sys.stdin.readline()
        cpu0, t0 = time.process_time(), time.monotonic()
        try:
            results = in_threads(len(names), lambda i: drive_hostd(apis[i], names[i], seconds, views,
                                                                   start_delay(names[i], stagger, seed)))
        except SystemExit as exc:
            raise SystemExit(f"fleet job API driver: {exc}") from None
        return {"results": results, "cpu_s": time.process_time() - cpu0, "wall_s": time.monotonic() - t0}
    finally:
        for api in apis:
            api.close()


def _cmdline(pid: int) -> str:
    try:
        return Path(f"/proc/{pid}/cmdline").read_bytes().split(b"\0")[0].decode(errors="replace")
    except OSError:
        return ""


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
    ap.add_argument("--rigs", type=int, default=50, help="rig-sims of the rig-level fleet phases")
    ap.add_argument("--seconds", type=float, default=20.0, help="scanning time per phase")
    ap.add_argument("--time-scale", type=float, default=50.0)
    ap.add_argument("--pings", type=int, default=3, help="pings after each move")
    ap.add_argument("--clients", default="process,one",
                    help="how the fleet is driven, one phase each: 'process' (a client process "
                         "per rig), 'one' (one process, a thread and a paho client per rig) and/or "
                         "'hostd' (a real hostd per rig, --hostds of them, after one hostd alone)")
    ap.add_argument("--hostds", type=int, default=10, help="hostds of the 'hostd' fleet phase")
    ap.add_argument("--hostd-views", type=int, default=6, help="views of each job a hostd scans")
    ap.add_argument("--hostd-size", default="32x24", help="the hostds' sim camera WxH")
    ap.add_argument("--rig-sim", action="append", default=[], metavar="LABEL=PATH",
                    help="a rig-sim binary to run the phases with, named LABEL in the table "
                         "(repeatable, e.g. to compare a build before a change; default: the built one)")
    ap.add_argument("--idle", type=float, default=2.0,
                    help="seconds the rig-sims sit idle before scanning (their idle CPU is measured)")
    ap.add_argument("--stagger", type=float, default=0.0,
                    help="each rig (or hostd) starts scanning after a seeded random wait in [0, S) "
                         "s; 0 (default): all at once, in lockstep, the worst case")
    ap.add_argument("--seed", type=int, default=0, help="seed of the --stagger waits")
    ap.add_argument("--json", action="store_true")
    ap.add_argument("--driver", help=argparse.SUPPRESS)
    ap.add_argument("--api-driver", help=argparse.SUPPRESS)
    ap.add_argument("--rig-spy", action="store_true", help=argparse.SUPPRESS)
    ap.add_argument("--broker", help=argparse.SUPPRESS)
    args = ap.parse_args(argv)
    if args.driver:
        print(json.dumps(drive_all(args.broker, args.driver.split(","), args.seconds, args.pings,
                                   args.stagger, args.seed)))
        return 0
    if args.api_driver:
        print(json.dumps(drive_hostds(args.broker, args.api_driver.split(","), args.seconds,
                                      args.hostd_views, args.stagger, args.seed)))
        return 0
    if args.rig_spy:
        RigSpyRecorder(args.broker).serve()
        return 0
    if args.rigs < 1 or args.hostds < 1 or args.hostd_views < 1:
        ap.error("--rigs, --hostds and --hostd-views must be at least 1")
    if not 0 <= args.stagger <= 3600:
        ap.error(f"--stagger {args.stagger:g}: give seconds from 0 to 3600")
    kinds = [k.strip() for k in args.clients.split(",") if k.strip()]
    if not kinds or set(kinds) - {"process", "one", "hostd"}:
        ap.error(f"--clients {args.clients!r}: 'process', 'one' and/or 'hostd', comma-separated")
    with_hostds = "hostd" in kinds
    args.clients = [k == "one" for k in kinds if k != "hostd"]
    sims = []
    for item in args.rig_sim:
        label, sep, path = item.partition("=")
        if not sep or not label or not Path(path).is_file():
            ap.error(f"--rig-sim {item!r}: give LABEL=PATH of a rig-sim binary")
        sims.append((label, str(Path(path).resolve())))
    args.rig_sim = sims or [("", "")]
    work = Path(tempfile.mkdtemp(prefix="arcscan-fleet-"))
    work.chmod(0o755)  # run by root, mosquitto drops to its own user, which must get in
    broker = EmbeddedBroker(folder=work / "broker").start()
    spy = Spy(broker)
    rig_spy = RigSpy(broker) if with_hostds else None
    # Each phase: its figures, and the index of the single-rig phase it is compared with.
    phases: list[dict] = []
    try:
        fleet_ids = [f"fleet-{i:03d}" for i in range(args.rigs)]
        for n_sim, (label, binary) in enumerate(args.rig_sim):
            runs = []
            if args.clients:
                runs += [("rig", ["solo"], False)] + [("rig", fleet_ids, one) for one in args.clients]
            if with_hostds:
                runs += [("hostd", 1, None), ("hostd", args.hostds, None)]
            base = len(phases)
            for n, (kind, ids, one) in enumerate(runs):
                if kind == "hostd" and ids == 1:
                    base = len(phases)
                cpu0, t0 = cpu_seconds(broker.proc.pid), time.monotonic()
                if kind == "rig":
                    results, cpu = run_phase(broker, ids, args, work, one_client=one, binary=binary)
                    phase = summary(results)
                    phase["cpu"] = cpu
                    phase["clients"] = "one process" if one else "a process per rig"
                else:
                    results, extra = run_hostd_phase(broker, rig_spy, ids, args, work, binary,
                                                     label=f"{n_sim}" if len(args.rig_sim) > 1 else "")
                    phase = summary(results)
                    phase.update(extra)
                    phase["clients"] = "a hostd per rig"
                # Is the broker the bottleneck? Its share of one CPU while the phase ran.
                phase["broker_cpu"] = round((cpu_seconds(broker.proc.pid) - cpu0)
                                            / (time.monotonic() - t0), 3)
                phase["rig_sim"] = label
                phase["kind"] = kind
                phase["base"] = base
                phase["load"] = round(os.getloadavg()[0], 2)
                phases.append(phase)
    finally:
        spy.close()
        if rig_spy:
            rig_spy.close()
        broker.close()
        shutil.rmtree(work, ignore_errors=True)
    for ph in phases:
        ph["p99_ratio"] = round(ph["p99_ms"] / phases[ph["base"]]["p99_ms"], 2)
    # The first rig-sim's phases are the result; any other's are printed beside them.
    first = [ph for ph in phases if ph["rig_sim"] == args.rig_sim[0][0]]
    rig_level = [ph for ph in first if ph["kind"] == "rig"]
    hostd_level = [ph for ph in first if ph["kind"] == "hostd"]
    result = {"crossed": spy.crossed, "spied": spy.seen, "phases": phases,
              "time_scale": args.time_scale, "seconds": args.seconds, "stagger": args.stagger,
              "seed": args.seed, "cpus": os.cpu_count(),
              "load": [round(x, 2) for x in os.getloadavg()]}
    if rig_level:
        single, fleets = rig_level[0], rig_level[1:]
        result.update(single=single, fleet=fleets[0], fleets=fleets,
                      p99_ratio=fleets[0]["p99_ratio"], p99_ratios=[f["p99_ratio"] for f in fleets])
    if hostd_level:
        result["hostd"] = {"single": hostd_level[0], "fleet": hostd_level[1],
                           "p99_ratio": hostd_level[1]["p99_ratio"],
                           "api_p99_ratio": round(hostd_level[1]["api_p99_ms"]
                                                  / hostd_level[0]["api_p99_ms"], 2)}
    if args.json:
        print(json.dumps(result))
        return 0

    def name(ph: dict) -> str:
        alone = ph["base"] == phases.index(ph)
        what = ("single hostd alone" if ph["kind"] == "hostd" else "single rig alone") if alone \
            else f"fleet, {ph['clients']}"
        return ("" if not ph["rig_sim"] else f"{ph['rig_sim']}: ") + what

    driven = ([f"{args.rigs} driven by bench clients"] if args.clients else []) + (
        [f"{args.hostds} by a hostd each"] if with_hostds else [])
    print(f"fleet: rig-sims on one mosquitto ({', '.join(driven)}), {args.seconds:g} s of "
          f"scanning each phase at time scale {args.time_scale:g}, "
          + (f"starts staggered over {args.stagger:g} s (seed {args.seed}), " if args.stagger else "all starting at once, ")
          + f"{os.cpu_count()} CPUs, load at "
          f"the end {result['load'][0]}")
    print("| run | rigs | acks | poses | ack median ms | ack p99 ms | worst rig's p99 ms | stray "
          "| broker CPU | load |")
    print("| --- | --- | --- | --- | --- | --- | --- | --- | --- | --- |")
    for ph in phases:
        print(f"| {name(ph)} | {ph['rigs']} | {ph['acks']} | {ph['poses']} | {ph['median_ms']} | "
              f"{ph['p99_ms']} | {ph['rig_p99_ms_worst']} | {ph['stray']} | "
              f"{ph['broker_cpu'] * 100:.0f} % | {ph['load']} |")
    ratios = ", ".join(f"{ph['p99_ratio']}x ({name(ph)})" for ph in phases if ph["base"] != phases.index(ph))
    api = ", ".join(f"{round(ph['api_p99_ms'] / phases[ph['base']]['api_p99_ms'], 2)}x ({name(ph)})"
                    for ph in phases if ph["kind"] == "hostd" and ph["base"] != phases.index(ph))
    print(f"p99 fleet / single: {ratios} (target 2x); cross-talk: {spy.crossed} of {spy.seen} "
          "acks and events")
    if any(ph["kind"] == "hostd" for ph in phases):
        print("The hostd phases: each hostd scans jobs through its own job API; the rigs' acks as a "
              "spy on cmd/ack receives them, the job API's as the bench's client does:")
        print("| run | hostds | started in s | jobs | frames | job API requests | API median ms | "
              "API p99 ms | worst hostd's p99 ms | hostd CPU idle | scanning | all hostds | all rig-sims | "
              "API clients |")
        print("| --- | --- | --- | --- | --- | --- | --- | --- | --- | --- | --- | --- | --- | --- |")
        for ph in phases:
            if ph["kind"] != "hostd":
                continue
            c = ph["cpu"]
            print(f"| {name(ph)} | {ph['rigs']} | {ph['started_s']} | {ph['jobs']} | {ph['frames']} | "
                  f"{ph['api_requests']} | {ph['api_median_ms']} | {ph['api_p99_ms']} | "
                  f"{ph['api_p99_ms_worst']} | "
                  f"{c['hostd_idle'] * 100:.1f} % | {c['hostd'] * 100:.1f} % | {c['hostds_total'] * 100:.0f} % | {c['sims_total'] * 100:.0f} % | "
                  f"{c['api_client'] * 100:.0f} % |")
        print(f"job API p99 fleet / single hostd: {api}; the start requests alone: " + ", ".join(
            f"median {ph['api_start_median_ms']} ms, p99 {ph['api_start_p99_ms']} ms ({name(ph)})"
            for ph in phases if ph["kind"] == "hostd"))
    if any(ph["kind"] == "rig" for ph in phases):
        print("CPU, share of one core (median per process; totals over the phase's processes):")
        print("| run | rig-sim idle | rig-sim scanning | client process | all rig-sims | all clients |")
        print("| --- | --- | --- | --- | --- | --- |")
        for ph in phases:
            if ph["kind"] != "rig":
                continue
            c = ph["cpu"]
            print(f"| {name(ph)} | {c['sim_idle'] * 100:.1f} % | {c['sim_scanning'] * 100:.1f} % | "
                  f"{c['client'] * 100:.1f} % | {c['sims_total'] * 100:.0f} % | {c['clients_total'] * 100:.0f} % |")
    return 0


if __name__ == "__main__":
    sys.exit(main())
