"""The soak, short: bench/soak.py with each fault kind once (the fault phase goes on past its 5 s until every kind
has been met: 20-40 s), in an order drawn from a fixed seed (hostd, broker and
rig-sim killed, frozen and restarted, an e-stop, a full disk, a camera glitch and a pulled camera cable; the kills
during training and export are in test_soak_training.py), then every job must have ended with every frame on disk once,
nothing left behind."""

from __future__ import annotations

import json
import subprocess
import sys
from pathlib import Path

SOAK = Path(__file__).resolve().parents[2] / "bench" / "soak.py"
sys.path.insert(0, str(SOAK.parent))
from soak import CAPTURE_FAULTS  # noqa: E402  (bench/ is not a package)


def test_short_soak_survives_every_fault_kind_with_nothing_lost(tmp_path):
    out = subprocess.run(
        [sys.executable, str(SOAK), "--seconds", "5", "--seed", "7", "--mean-gap", "0.8", "--faults", "capture",
         "--views", "8", "--drain", "60", "--scans-size", "32m", "--work", str(tmp_path / "soak"), "--json"],
        capture_output=True, text=True, timeout=180)
    assert out.stdout.strip(), out.stderr[-2000:]
    r = json.loads(out.stdout.strip().splitlines()[-1])
    # Each kind at least once; a full disk needs a tmpfs, which only root may mount.
    assert set(r["faults"]) == set(CAPTURE_FAULTS) - set(r["skipped"]), r
    assert set(r["skipped"]) <= {"disk_full"}, r
    assert r["jobs"].get("done", 0) >= 1 and r["unfinished"] == 0, r
    assert (r["lost"], r["duplicated"], r["inconsistent"], r["bad_datasets"]) == (0, 0, 0, 0), r
    assert (r["temp_files"], r["orphans"]) == (0, 0), r
    assert r["notes"] == [] and r["ok"], r
    assert out.returncode == 0
