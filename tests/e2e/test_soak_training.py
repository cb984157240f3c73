"""The soak's stage kills, short: bench/soak.py with one training job (a few steps of a tiny
model) and hostd killed -9 while its `train` stage runs in a radiance child; the job must end
with its stages done and its run folder whole, the child gone with its hostd, nothing left
behind. (The export kill needs a second child's start and an export: the 300 s run in the
README meets both; tests/e2e/test_hostd_pipeline.py kills one export.)"""

from __future__ import annotations

import json
import subprocess
import sys
from pathlib import Path

SOAK = Path(__file__).resolve().parents[2] / "bench" / "soak.py"


def test_soak_kills_hostd_during_training_and_the_job_resumes_to_done(tmp_path):
    out = subprocess.run(
        [sys.executable, str(SOAK), "--seconds", "1", "--seed", "5", "--faults", "train_kill9",
         "--no-export", "--views", "6", "--train-every", "1", "--train-steps", "5", "--kill-within", "2",
         "--drain", "150", "--work", str(tmp_path / "soak"), "--json"],
        capture_output=True, text=True, timeout=300)
    assert out.stdout.strip(), out.stderr[-2000:]
    r = json.loads(out.stdout.strip().splitlines()[-1])
    assert r["faults"] == {"train_kill9": 1} and r["hostd_starts"] == 2, r
    assert r["recovery_s"]["train_kill9"]["n"] == 1, r  # the killed stage ended done
    assert r["training"] == {"jobs": 1, "verified": 1, "children_outlived": 0, "kills_unfired": []}, r
    # How many capture-only jobs start before the fault phase ends is the machine's speed (one
    # on a loaded machine, two idle); every one of them must end done.
    assert set(r["jobs"]) == {"done"} and r["jobs"]["done"] >= 1 and r["unfinished"] == 0, r
    assert (r["lost"], r["duplicated"], r["inconsistent"], r["bad_datasets"]) == (0, 0, 0, 0), r
    assert (r["temp_files"], r["orphans"]) == (0, 0), r
    assert r["notes"] == [] and r["problems"] == [] and r["ok"], r
    assert out.returncode == 0
