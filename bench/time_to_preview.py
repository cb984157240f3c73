"""Time from a scan's last frame to the three ONNX previews on disk: the demo's training (3 minutes
of the fast field at 160x120) then `radiance export` with its defaults, each as the subprocess
hostd runs, and the export's own phases. Prints a table.

Usage: .venv/bin/python bench/time_to_preview.py [--scan DIR] [--work DIR] [--minutes 3] [--threads 2]
Without --scan it makes the demo's scan first (`arcscan synth --views 96 --holdout 8 --size 640x480`),
off the clock. Run it on an otherwise idle machine: every figure is wall time.
"""

from __future__ import annotations

import argparse
import json
import subprocess
import sys
import time
from pathlib import Path

ROOT = Path(__file__).resolve().parents[1]
PY = sys.executable


def timed(cmd: list[str], log: Path) -> tuple[float, str]:
    """Run cmd with its stderr in `log`; (seconds, stdout). A failure names the command and the log."""
    log.parent.mkdir(parents=True, exist_ok=True)
    t = time.monotonic()
    with log.open("w") as err:
        proc = subprocess.run(cmd, stdout=subprocess.PIPE, stderr=err, text=True, cwd=ROOT)
    if proc.returncode != 0:
        raise SystemExit(f"bench/time_to_preview.py: {' '.join(cmd[:4])} failed (exit {proc.returncode}); see {log}")
    return time.monotonic() - t, proc.stdout


def main(argv: list[str] | None = None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--scan", type=Path, help="an existing scan (default: make the demo's)")
    ap.add_argument("--work", type=Path, default=ROOT / "build" / "time_to_preview")
    ap.add_argument("--minutes", type=float, default=3.0)
    ap.add_argument("--threads", type=int, default=2)
    args = ap.parse_args(argv)
    scan = args.scan
    if scan is None:
        scan = args.work / "scan"
        if not (scan / "transforms.json").is_file():
            timed([str(Path(PY).with_name("arcscan")), "synth", "--views", "96", "--holdout", "8", "--size", "640x480",
                   "--out", str(scan)], args.work / "synth.log")
    run = args.work / "run"
    if run.exists():
        raise SystemExit(f"bench/time_to_preview.py: {run} exists; remove it to time a fresh training and export")
    train_s, _ = timed([PY, "-m", "radiance", "train", "--data", str(scan), "--downscale", "4", "--minutes",
                        str(args.minutes), "--threads", str(args.threads), "--progress", "none", "--out", str(run)],
                       args.work / "train.log")
    export_s, out = timed([PY, "-m", "radiance", "export", str(run), "--threads", str(args.threads), "--json"],
                          args.work / "export.log")
    phases = json.loads(out.strip().splitlines()[-1]).get("timings", {})
    rows = [("training (radiance train, incl. start-up)", train_s)]
    rows += [(f"  export: {k[:-2]}", v) for k, v in phases.items() if k != "total_s"]
    rows += [("export (radiance export, incl. start-up)", export_s), ("scan -> three ONNX files", train_s + export_s)]
    print(f"scan {scan}, {args.minutes:g} min of training, {args.threads} threads")
    print("| stage | seconds |\n| --- | --- |")
    for name, sec in rows:
        print(f"| {name} | {sec:.0f} |")
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
