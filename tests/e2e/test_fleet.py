"""The fleet bench, small: three rig-sims on one mosquitto scanning at once, each driven by its
own client; no ack or event on one rig's topics answers another rig's command, and no driver
sees a message it did not ask for."""

from __future__ import annotations

import json
import subprocess
import sys
from pathlib import Path

FLEET = Path(__file__).resolve().parents[2] / "bench" / "fleet.py"


def test_three_rigs_on_one_broker_scan_at_once_without_cross_talk():
    out = subprocess.run([sys.executable, str(FLEET), "--rigs", "3", "--seconds", "3", "--json"],
                         capture_output=True, text=True, timeout=180)
    assert out.returncode == 0, out.stderr[-2000:]
    r = json.loads(out.stdout.strip().splitlines()[-1])
    assert r["fleet"]["rigs"] == 3 and r["fleet"]["poses"] >= 3, r
    assert r["single"]["acks"] > 0 and r["fleet"]["acks"] > r["single"]["acks"], r
    assert r["crossed"] == 0 and r["fleet"]["stray"] == 0 and r["single"]["stray"] == 0, r
    # The spy heard every rig: each phase's acks and events, so a silent broker cannot pass.
    assert r["spied"] >= r["single"]["acks"] + r["fleet"]["acks"], r
