"""Pose refinement on the imperfect simulated rig: each method's registered views, reprojection
error, time and error against the truth (median camera centre and rotation, raw and aligned)
before and after, as a table.

Usage: .venv/bin/python bench/poses_refine.py [--views 96] [--size 640x480] [--object gear]
       [--errors hobby] [--methods rig,colmap,rig+colmap] [--threads 2] [--out DIR] [--json FILE]
Synthesises the scan into DIR (default a temporary folder; an existing synth of the same options
is reused) with `arcscan synth --true-geometry`, then runs hostd.poses_refine.refine on it per
method. It writes no refined file into the scan. A refused method is a row saying why.
"""

from __future__ import annotations

import argparse
import json
import sys
import tempfile
import time
from pathlib import Path

from hostd.cli import main as arcscan
from hostd.poses_refine import METHODS, RefineError, refine


def _row(method: str, seconds: float, report: dict | None, why: str | None) -> dict:
    row = {"method": method, "seconds": seconds}
    if report is None:
        row["refused"] = why
        return row
    row.update(views=report["views"], registered=report["registered"], reprojection_px=report.get("reprojection_px"))
    for where in ("truth", "truth_registered"):
        for key in ("before", "after"):
            e = report.get(where, {}).get(key)
            if e is None:
                continue
            for frame in ("raw", "aligned"):
                for what in ("centre_mm", "rotation_deg"):
                    row[f"{where}.{key}.{frame}.{what}"] = e[frame][what]["median"]
    return row


def main(argv: list[str] | None = None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("--views", type=int, default=96)
    ap.add_argument("--size", default="640x480")
    ap.add_argument("--object", default="gear")
    ap.add_argument("--errors", default="hobby", help="the --true-geometry of the synth (default hobby)")
    ap.add_argument("--methods", default=",".join(METHODS))
    ap.add_argument("--threads", type=int, default=2)
    ap.add_argument("--out", default=None, help="folder for the synth scan (default: a temporary one)")
    ap.add_argument("--json", default=None, help="also write the rows to this JSON file")
    args = ap.parse_args(argv)
    methods = args.methods.split(",")
    for m in methods:
        if m not in METHODS:
            ap.error(f"--methods: {m!r} is not one of {', '.join(METHODS)}")
    with tempfile.TemporaryDirectory(prefix="bench-refine-") as tmp:
        folder = Path(args.out) if args.out else Path(tmp) / "scan"
        t0 = time.perf_counter()
        if arcscan(["synth", "--views", str(args.views), "--holdout", "0", "--size", args.size, "--object", args.object,
                    "--out", str(folder), "--true-geometry", args.errors]) != 0:
            return 1
        print(f"scan: {args.views} views at {args.size} of {args.object}, errors {args.errors}, "
              f"in {time.perf_counter() - t0:.1f} s; {args.threads} threads", file=sys.stderr)
        rows = []
        for method in methods:
            t = time.perf_counter()
            try:
                report, why = refine(folder, method, threads=args.threads).report, None
            except RefineError as exc:
                report, why = None, str(exc)
            rows.append(_row(method, time.perf_counter() - t, report, why))
    head = f"{'method':<12}{'reg.':>9}{'reproj px':>11}{'s':>7}"
    cols = [("raw", "centre_mm", "raw mm"), ("raw", "rotation_deg", "raw deg"),
            ("aligned", "centre_mm", "al. mm"), ("aligned", "rotation_deg", "al. deg")]
    for where, label in (("truth", "error against the truth, median, all views"),
                         ("truth_registered", "error against the truth, median, registered views")):
        print(f"\n{label} (before -> after)")
        print(head + "".join(f"{c[2]:>16}" for c in cols))
        for r in rows:
            if "refused" in r:
                print(f"{r['method']:<12}refused in {r['seconds']:.1f} s: {r['refused']}")
                continue
            rp = "-" if r["reprojection_px"] is None else f"{r['reprojection_px']:.3f}"
            cells = "".join(f"{r[f'{where}.before.{f}.{w}']:>7.2f} ->{r[f'{where}.after.{f}.{w}']:>6.2f}"
                            for f, w, _ in cols)
            print(f"{r['method']:<12}{r['registered']:>4}/{r['views']:<4}{rp:>11}{r['seconds']:>7.1f}{cells}")
    if args.json:
        Path(args.json).write_text(json.dumps(rows, indent=2))
    return 0


if __name__ == "__main__":
    sys.exit(main())
