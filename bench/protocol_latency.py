"""Benchmark of protocol v1 on loopback: ack latency of pings, and rig-sim's move durations
against the trapezoid formula. A script, not a test: it prints a table and asserts nothing.

    .venv/bin/python bench/protocol_latency.py [--pings 1000] [--time-scale 20]

Move durations are the rig's own (state stamps in rig time), so the time scale does not skew
them. It starts its own private mosquitto and rig-sim (`make firmware` builds it;
$ARCSCAN_RIG_SIM overrides).
"""

from __future__ import annotations

import argparse
import math
import queue
import statistics
import sys
import tempfile
import time
from pathlib import Path


from hostd import protocol as p
from hostd.broker import EmbeddedBroker
from hostd.mqttclient import new_client
from hostd.rig.sim import RigSim

RIG_ID = "bench"
ARC_MOVES = (0.5, 2.0, 5.0, 10.0, 30.0, 60.0, 90.0, 150.0)  # degrees; the arc spans 190
TABLE_MOVES = (180.0, 90.0, 45.0, 10.0)  # from 0, in an order that stays in [0, 180]


def trapezoid_s(distance: float, v_max: float, accel: float) -> float:
    """Time of a rest-to-rest move under a trapezoidal (or, if short, triangular) profile."""
    if distance <= v_max * v_max / accel:
        return 2.0 * math.sqrt(distance / accel)
    return distance / v_max + v_max / accel


def percentile(values: list[float], q: float) -> float:
    ordered = sorted(values)
    return ordered[min(len(ordered) - 1, math.ceil(q * len(ordered)) - 1)]


class Link:
    """Publishes commands and hands every ack/event/state to a queue, timestamped on arrival."""

    def __init__(self, broker: EmbeddedBroker) -> None:
        self.inbox: queue.Queue = queue.Queue()
        self.client = new_client()
        self.client.on_message = lambda c, u, m: self.inbox.put(
            (time.perf_counter(), m.topic.rsplit("/", 1)[-1], m.payload))
        self.client.connect(broker.host, broker.port)
        # The rig's four topics, not `+`: that would bring our own cmd publishes back too.
        for name in ("status", "ack", "event", "state"):
            self.client.subscribe(p.topic(RIG_ID, name), qos=1)
        self.client.loop_start()

    def send(self, op: str, cid: str, **fields) -> float:
        sent = time.perf_counter()
        self.client.publish(p.topic(RIG_ID, "cmd"), p.encode_command(op, cid, **fields), qos=1)
        return sent

    def wait(self, name: str, pred, timeout: float = 30.0):
        deadline = time.monotonic() + timeout
        while True:
            left = deadline - time.monotonic()
            if left <= 0:
                sys.exit(f"bench: no {name} message in {timeout}s")
            try:
                t, topic_name, payload = self.inbox.get(timeout=left)
            except queue.Empty:
                continue
            if topic_name != name:
                continue
            body = {"ack": lambda b: p.decode_ack(b).__dict__, "event": lambda b: p.decode_event(b).data,
                    "state": lambda b: p.decode_state(b).data, "status": p.decode_status}[name](payload)
            if pred(body):
                return t, body

    def drain(self) -> None:
        while not self.inbox.empty():
            self.inbox.get_nowait()


def bench_pings(link: Link, count: int) -> list[float]:
    latencies = []
    started = time.monotonic()
    for i in range(count):
        cid = f"p{i}"
        sent = link.send("ping", cid)
        got, _ = link.wait("ack", lambda a, cid=cid: a["id"] == cid)
        latencies.append((got - sent) * 1000.0)
        if (i + 1) % max(1, count // 5) == 0:
            rate = (i + 1) / (time.monotonic() - started)
            print(f"  pings {i + 1}/{count}  ETA {(count - i - 1) / rate:.1f} s", flush=True)
    return latencies


def timed_move(link: Link, cid: str, **target: float) -> float:
    """Rig seconds from the move's start to the end of motion, from the rig's own stamps: the
    state sent when the mode changes to moving, and the one sent when it changes to settling."""
    link.drain()
    link.send("move", cid, **target)
    _, moving = link.wait("state", lambda s: s["mode"] == "moving")
    _, settling = link.wait("state", lambda s: s["mode"] == "settling", timeout=120)
    link.wait("event", lambda e: e.get("id") == cid and e["ev"] == "arrived", timeout=120)
    return (settling["uptime_ms"] - moving["uptime_ms"]) / 1000.0


def bench_moves(link: Link) -> tuple[list[tuple[str, float, float, float]], dict]:
    """(axis, degrees, measured s, formula s) for arc moves (trapezoid) and table slews (d/v)."""
    link.send("get_config", "cfg")
    _, ack = link.wait("ack", lambda a: a["id"] == "cfg")
    config = ack["config"]
    link.send("home", "home")
    _, homed = link.wait("event", lambda e: e.get("id") == "home" and e["ev"] == "homed",
                         timeout=120)
    rows = []
    arc, table = homed["arc"], homed["table"]
    moves = [("arc", d) for d in ARC_MOVES] + [("table", d) for d in TABLE_MOVES]
    for n, (axis, distance) in enumerate(moves):
        at = arc if axis == "arc" else table
        lo, hi = config[f"{axis}_min"], config[f"{axis}_max"]
        target = at + distance if at + distance <= hi else at - distance
        if target < lo:
            raise SystemExit(f"bench: a {distance} degree {axis} move does not fit the limits")
        measured = timed_move(link, f"m{n}", **{axis: target})
        if axis == "arc":
            formula = trapezoid_s(distance, config["arc_max_speed"], config["arc_accel"])
            arc = target
        else:
            formula = distance / config["table_max_speed"]
            table = target
        rows.append((axis, distance, measured, formula))
        print(f"  move {n + 1}/{len(moves)} done", flush=True)
    return rows, config


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--pings", type=int, default=1000)
    parser.add_argument("--time-scale", type=float, default=20.0,
                        help="rig-sim clock speed for the move part (pings do not depend on it)")
    args = parser.parse_args()
    with tempfile.TemporaryDirectory(prefix="arcscan-bench-") as tmp, \
            EmbeddedBroker(folder=Path(tmp) / "broker") as broker:
        sim = RigSim(broker.address, RIG_ID, args.time_scale, log_path=Path(tmp) / "rig-sim.log")
        sim.start()
        try:
            link = Link(broker)
            link.wait("status", lambda s: s == "online")
            print(f"ack latency over {args.pings} pings (loopback, QoS 1 cmd, QoS 0 ack):", flush=True)
            lat = bench_pings(link, args.pings)
            rows, config = bench_moves(link)
        finally:
            sim.stop()
    print()
    print(f"{'pings':>6} {'median ms':>10} {'p99 ms':>8} {'max ms':>8}")
    print(f"{len(lat):>6} {statistics.median(lat):>10.3f} {percentile(lat, 0.99):>8.3f} {max(lat):>8.3f}")
    print()
    print(f"moves, rig-sim at time scale {args.time_scale:g}, in rig seconds; arc: trapezoid "
          f"at v_max {config['arc_max_speed']:g} deg/s, accel {config['arc_accel']:g} deg/s^2; "
          f"table: slew at {config['table_max_speed']:g} deg/s")
    print(f"{'axis':>5} {'deg':>6} {'measured s':>11} {'formula s':>10} {'ratio':>7}")
    for axis, distance, measured, formula in rows:
        print(f"{axis:>5} {distance:>6.1f} {measured:>11.3f} {formula:>10.3f} "
              f"{measured / formula:>7.3f}")


if __name__ == "__main__":
    main()
