"""The fleet bench, small: three rig-sims on one mosquitto scanning at once, driven by a client
process each and then by one process for all three; no ack or event on one rig's topics answers
another rig's command, no driver sees a message it did not ask for, and an idle rig-sim does not
spin (its CPU while it waits for a command)."""

from __future__ import annotations

import importlib.util
import json
import subprocess
import sys
from pathlib import Path

FLEET = Path(__file__).resolve().parents[2] / "bench" / "fleet.py"


def test_three_rigs_on_one_broker_scan_at_once_without_cross_talk():
    out = subprocess.run([sys.executable, str(FLEET), "--rigs", "3", "--seconds", "2", "--idle", "1",
                          "--stagger", "0.5", "--json"], capture_output=True, text=True, timeout=180)
    assert out.returncode == 0, out.stderr[-2000:]
    r = json.loads(out.stdout.strip().splitlines()[-1])
    assert r["stagger"] == 0.5, r
    assert r["fleet"]["rigs"] == 3 and r["fleet"]["poses"] >= 3, r
    assert r["single"]["acks"] > 0 and r["fleet"]["acks"] > r["single"]["acks"], r
    assert [f["clients"] for f in r["fleets"]] == ["a process per rig", "one process"], r
    for fleet in r["fleets"]:
        assert fleet["rigs"] == 3 and fleet["poses"] >= 3 and fleet["stray"] == 0, r
    assert r["crossed"] == 0 and r["single"]["stray"] == 0, r
    # Waiting for a command, a rig-sim sleeps in its socket wait (it used 1-2.5 % of a core each
    # when it woke every millisecond); a CPU-time tick is 10 ms, so over 1 s this is at most one.
    assert max(f["cpu"]["sim_idle"] for f in [r["single"], *r["fleets"]]) <= 0.015, r
    # The spy heard every rig: each phase's acks and events, so a silent broker cannot pass.
    assert r["spied"] >= r["single"]["acks"] + r["fleet"]["acks"], r


def test_staggered_starts_are_seeded_and_within_the_window():
    spec = importlib.util.spec_from_file_location("fleet_bench", FLEET)
    fleet = importlib.util.module_from_spec(spec)
    spec.loader.exec_module(fleet)
    rigs = [f"fleet-{i:03d}" for i in range(50)]
    waits = [fleet.start_delay(r, 4.0, seed=1) for r in rigs]
    assert waits == [fleet.start_delay(r, 4.0, seed=1) for r in rigs]  # the same run again
    assert all(0.0 <= w < 4.0 for w in waits) and len(set(waits)) == 50
    assert waits != [fleet.start_delay(r, 4.0, seed=2) for r in rigs]
    assert {fleet.start_delay(r, 0.0, seed=1) for r in rigs} == {0.0}  # lockstep


def test_a_negative_stagger_is_refused_by_name():
    out = subprocess.run([sys.executable, str(FLEET), "--stagger", "-1"], capture_output=True,
                         text=True, timeout=60)
    assert out.returncode == 2 and "--stagger -1" in out.stderr, out.stderr
