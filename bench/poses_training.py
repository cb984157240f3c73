"""What pose errors cost a trained field: held-out PSNR on the imperfect simulated rig when trained
on the true poses, the rig's kinematic poses, the refined ones (rig+colmap) and the kinematics of
the self-calibrated rig, as a table.

Usage: .venv/bin/python bench/poses_training.py [--views 96] [--holdout 8] [--size 640x480]
       [--minutes 2 | --steps N] [--downscale 4] [--threads 2] [--model fast] [--out DIR]
       [--refine-args "ARGS"] [--refine-out NAME] [--board] [--train-seed N] [--json FILE]
Synthesises the scan into DIR (reused when it is there) with `arcscan synth --true-geometry
hobby`, refines it (`arcscan poses refine` with --refine-args, kept as DIR/scan/NAME, default
transforms_refined.json; with --board the refine is given the lens `arcscan camera calibrate` finds
from ChArUco board photos rendered through the true lens, as calibrate_second_scan.py makes them,
`poses refine --camera DIR/camera.toml`), fits the rig to that refine (`arcscan rig calibrate --poses NAME`) and
writes the calibrated rig's poses with the true intrinsics (what
`arcscan camera calibrate` gives, README Poses) as DIR/scan/transforms_calibrated.json, and the
truth as DIR/scan/transforms_truth.json (transforms.json with the true poses and lens). Each pose
set trains one field (`radiance train`, same seed and budget; a run already there is reused) and
is scored on the held-out views with its own poses (`radiance eval`), as a user would have them.
X is true minus rig.
"""

from __future__ import annotations

import argparse
import json
import os
import shlex
import subprocess
import sys
import tempfile
import time
from pathlib import Path

import numpy as np

from hostd.cli import main as arcscan
from hostd.commands.poses import pose_error

PY = sys.executable


def _variant(scan: Path, name: str, poses: dict[str, np.ndarray], true_intrinsics: bool) -> Path:
    """transforms.json with other poses (and the true intrinsics), as SCAN/name: the scene box and
    background in its arcscan block stay, so only the poses (and lens) differ between the runs."""
    from hostd.dataset import load_truth

    doc = json.loads((scan / "transforms.json").read_text())
    if true_intrinsics:
        cam = load_truth(scan, check_images=False).intrinsics
        doc.update(fl_x=cam.fl_x, fl_y=cam.fl_y, cx=cam.cx, cy=cam.cy, k1=cam.k1, k2=cam.k2, p1=cam.p1, p2=cam.p2)
    for frame in doc["frames"]:
        frame["transform_matrix"] = np.asarray(poses[frame["file_path"]]).tolist()
    out = scan / name
    out.write_text(json.dumps(doc, indent=1))
    return out


def _calibrated_poses(scan: Path, geometry_file: Path) -> dict[str, np.ndarray]:
    from hostd.dataset import load_dataset
    from hostd.geometry import camera_to_world, load_geometry

    g = load_geometry(geometry_file)
    return {f.file_path: camera_to_world(f.arcscan["arc"], f.arcscan["table"], g, check_limits=False)
            for f in load_dataset(scan, check_images=False).frames}


def _poses(path: Path) -> dict[str, np.ndarray]:
    doc = json.loads(path.read_text())
    return {f["file_path"]: np.asarray(f["transform_matrix"]) for f in doc["frames"]}


def _train_eval(data: Path, run: Path, args: argparse.Namespace) -> dict:
    scored = run / "bench_eval.json"
    if not scored.is_file():
        # A fixed step count (`args.steps`, where a bench has it) is the same work whatever the load.
        budget = ["--steps", str(args.steps)] if getattr(args, "steps", 0) else ["--minutes", f"{args.minutes:g}"]
        subprocess.run([PY, "-m", "radiance", "train", "--data", str(data), "--out", str(run), "--model", args.model,
                        *budget, "--downscale", str(args.downscale), "--threads",
                        str(args.threads), "--seed", str(getattr(args, "train_seed", 0)), "--progress", "none"],
                       check=True, capture_output=True)
        out = subprocess.run([PY, "-m", "radiance", "eval", str(run), "--json", "--no-renders", "--threads",
                              str(args.threads)], check=True, capture_output=True, text=True)
        scored.write_text(out.stdout.strip().splitlines()[-1])
    return json.loads(scored.read_text())


def main() -> int:
    p = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    p.add_argument("--views", type=int, default=96)
    p.add_argument("--holdout", type=int, default=8)
    p.add_argument("--size", default="640x480")
    p.add_argument("--minutes", type=float, default=2.0)
    p.add_argument("--steps", type=int, default=0,
                   help="train each field this many steps instead of --minutes (the same work whatever the load)")
    p.add_argument("--downscale", type=int, default=4)
    p.add_argument("--threads", type=int, default=2)
    p.add_argument("--model", default="fast")
    p.add_argument("--out", type=Path, default=None)
    p.add_argument("--refine-args", default="", metavar="ARGS",
                   help='more options for arcscan poses refine, one string (e.g. "--intrinsics principal-from-rig")')
    p.add_argument("--refine-out", default="transforms_refined.json", metavar="NAME",
                   help="the refine's file in the scan folder (default transforms_refined.json); rig calibrate fits it")
    p.add_argument("--train-seed", type=int, default=0,
                   help="radiance train --seed of every field (default 0; another keeps its runs in runs_seedN)")
    p.add_argument("--board", action="store_true",
                   help="give the refine the board's lens (camera calibrate on board photos through the true lens, "
                        "poses refine --camera)")
    p.add_argument("--json", type=Path, default=None)
    args = p.parse_args()
    refine_args = shlex.split(args.refine_args)
    if args.steps < 0:
        p.error(f"--steps must be 0 (use --minutes) or more, got {args.steps}")
    load0 = os.getloadavg()[0]
    work = args.out or Path(tempfile.mkdtemp(prefix="poses_training_"))
    scan = work / "scan"
    timings: dict[str, float] = {}
    if not (scan / "transforms_true.json").is_file():
        t = time.monotonic()
        assert arcscan(["synth", "--views", str(args.views), "--holdout", str(args.holdout), "--size", args.size,
                        "--out", str(scan), "--true-geometry", "hobby"]) == 0
        timings["synth_s"] = time.monotonic() - t
    if args.board:
        camera_file = work / "camera.toml"
        if not camera_file.is_file():
            from calibrate_second_scan import _board_photos  # the second-scan bench's board, same lens

            photos = [str(path) for path in _board_photos(work / "board")]
            assert arcscan(["camera", "calibrate", *photos, "--rig", "sim", "--out", str(camera_file)]) == 0
        refine_args += ["--camera", str(camera_file)]
    if not (scan / args.refine_out).is_file():
        t = time.monotonic()
        assert arcscan(["poses", "refine", str(scan), "--threads", str(args.threads), *refine_args,
                        "--out", args.refine_out]) == 0
        timings["refine_s"] = time.monotonic() - t
    geometry = work / "geometry_calibrated.toml"
    if not geometry.is_file():
        assert arcscan(["rig", "calibrate", str(scan), "--poses", args.refine_out, "--out", str(geometry)]) == 0
    truth = _poses(scan / "transforms_true.json")
    # transforms_true.json's arcscan block has no scene box: the truth goes into a copy of transforms.json.
    _variant(scan, "transforms_truth.json", truth, true_intrinsics=True)
    _variant(scan, "transforms_calibrated.json", _calibrated_poses(scan, geometry), true_intrinsics=True)
    rows = []
    for name, file in (("true", "transforms_truth.json"), ("rig", "transforms.json"),
                       ("rig+colmap", args.refine_out), ("calibrated rig", "transforms_calibrated.json")):
        t = time.monotonic()
        runs = work / ("runs" if not args.train_seed else f"runs_seed{args.train_seed}")
        ev = _train_eval(scan / file, runs / name.replace(" ", "_").replace("+", "_"), args)
        err = pose_error(_poses(scan / file), truth)["aligned"]
        rows.append({"poses": name, "file": file, "psnr": ev["psnr"], "ssim": ev["ssim"], "n_views": ev.get("n_views"),
                     "aligned_centre_mm": err["centre_mm"]["median"], "aligned_rotation_deg": err["rotation_deg"]["median"],
                     "step": ev.get("step"), "seconds": time.monotonic() - t, "load": os.getloadavg()[0]})
        print(f"{name}: {ev['psnr']:.2f} dB", file=sys.stderr, flush=True)
    true_psnr, rig_psnr = rows[0]["psnr"], rows[1]["psnr"]
    x = true_psnr - rig_psnr
    budget = f"{args.steps} steps" if args.steps else f"{args.minutes:g} min"
    print(f"held-out PSNR, {args.views} views + {args.holdout} held out at {args.size}, trained {budget} "
          f"at 1/{args.downscale} ({args.model}, {args.threads} threads, seed {args.train_seed}); refine: arcscan poses refine "
          f"{shlex.join(refine_args + ['--out', args.refine_out])}; load {load0:.1f} at the start")
    print(f"{'poses':<16}{'al. mm':>9}{'al. deg':>9}{'PSNR dB':>9}{'SSIM':>8}{'vs true':>9}{'of X':>8}{'steps':>7}"
          f"{'load':>6}")
    for r in rows:
        share = "" if r["poses"] in ("true", "rig") or x <= 0 else f"{100 * (r['psnr'] - rig_psnr) / x:.0f} %"
        print(f"{r['poses']:<16}{r['aligned_centre_mm']:>9.2f}{r['aligned_rotation_deg']:>9.3f}{r['psnr']:>9.2f}"
              f"{r['ssim']:>8.3f}{r['psnr'] - true_psnr:>+9.2f}{share:>8}{r['step'] or 0:>7}{r['load']:>6.1f}")
    refined_doc = json.loads((scan / args.refine_out).read_text())
    true_doc = json.loads((scan / "transforms_true.json").read_text())
    lens = {k: (float(refined_doc.get(k, 0.0)), float(true_doc.get(k, 0.0))) for k in ("fl_x", "cx", "cy", "k1", "k2")}
    print("the refine's lens (true): " + ", ".join(f"{k} {a:.4g} ({b:.4g})" for k, (a, b) in lens.items()))
    print(f"X (true - rig) = {x:.2f} dB; work folder {work}")
    if args.json:
        args.json.write_text(json.dumps({"rows": rows, "x_db": x, "timings": timings, "load_start": load0,
                                         "refined_lens": {k: a for k, (a, _) in lens.items()}, "args": {
            k: (str(v) if isinstance(v, Path) else v) for k, v in vars(args).items()}}, indent=1))
    return 0


if __name__ == "__main__":
    sys.exit(main())
