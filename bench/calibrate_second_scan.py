"""The calibrated rig on a second scan: held-out PSNR of a field trained on scan B's poses when
hostd is pointed at the calibration fitted to scan A, against B's true poses and B's nominal poses.

Usage: .venv/bin/python bench/calibrate_second_scan.py [--views 96] [--holdout 8] [--size 640x480]
       [--minutes 3 | --steps N] [--downscale 4] [--threads 2] [--model fast] [--out DIR] [--scan-a DIR]
       [--poses NAME] [--intrinsics-from refine|camera-file] [--only ROWS] [--train-seed N] [--json FILE]
The simulated truth is the hobby error set against the nominal geometry, held fixed throughout:
1. scan A: `arcscan synth --true-geometry hobby` with the nominal geometry, `arcscan poses refine`
   (`--intrinsics principal --out transforms_refined_principal.json`);
2. the lens: 18 photos of the ChArUco board rendered through the true lens (the board tests'
   renderer), `arcscan camera calibrate --rig sim` (DIR/camera.toml); then `arcscan rig calibrate
   --rig sim --camera DIR/camera.toml` (DIR/calibration.toml): the rig fitted to A's refined poses,
   the board's focal length and distortion, the refine's principal point moved by the camera turn
   the rig fit finds (`--intrinsics-from refine`, the default; `camera-file`: the board's alone);
   `--poses NAME`: the refine of A to fit (`rig calibrate --poses NAME`, e.g. one A already has from
   `poses refine --intrinsics principal-from-rig`), then no refine of A is run;
3. scan B: the real `hostd run` (rig-sim, sim camera, `[sim] true_geometry = "hobby"`) with
   `[geometry] calibration = DIR/calibration.toml`, its own plan (hostd's planner, not synth's
   rings), so B's transforms.json holds the calibrated poses (backlash from each move's direction);
4. three fields on B (`radiance train`, same seed and budget; each run already there is reused):
   its true poses and lens, its calibrated poses (transforms.json), its nominal poses (the
   nominal kinematics of the reported angles and the nominal lens); each scored on B's held-out
   views with its own poses (`radiance eval`). Target: calibrated within 0.3 dB of true. A fourth,
   the calibrated poses with the true lens, tells the rig's calibration from the lens's.
   `--only true,calibrated` trains and prints those rows alone ("vs true" is against the first).
"""

from __future__ import annotations

import argparse
import itertools
import json
import os
import subprocess
import sys
import tempfile
import time
from pathlib import Path

import cv2
import numpy as np

from hostd.cli import main as arcscan
from hostd.calibration import REFINED_PRINCIPAL
from hostd.commands.poses import pose_error

REPO = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(REPO / "tests" / "host"))
from test_calibrate_camera import render_photo  # noqa: E402  the board tests' renderer

from poses_training import _poses, _train_eval  # noqa: E402  (--steps, else --minutes)

VENV_BIN = Path(sys.executable).parent


def _board_poses() -> list[tuple[tuple[float, float, float], tuple[float, float, float]]]:
    """18 OpenCV board poses for the hobby lens (about twice the tests' focal length, so twice
    as far): tilts of 0 and +-0.6 rad about x and y, each with the board toward two opposite
    corners of the frame. The tests' 8 milder poses left its principal point 6 px off."""
    poses = []
    for rx, ry in itertools.product((-0.6, 0.0, 0.6), repeat=2):
        for side in (-1.0, 1.0):
            poses.append(((rx, ry, 0.2 * side), (-105.0 + 60.0 * side, -75.0 + 45.0 * side, 850.0)))
    return poses


def _board_photos(folder: Path) -> list[Path]:
    """The board photographed through the hobby rig's true lens (`_board_poses`)."""
    from hostd.geometry import RigGeometry, load_rig_errors

    lens = load_rig_errors("hobby").apply(RigGeometry()).camera
    folder.mkdir(parents=True, exist_ok=True)
    out = []
    for i, (rvec, tvec) in enumerate(_board_poses()):
        path = folder / f"board_{i}.png"
        if not path.is_file():
            cv2.imwrite(str(path), render_photo(lens, rvec, tvec))
        out.append(path)
    return out


def _hostd_scan(work: Path, calibration: Path, args: argparse.Namespace) -> Path:
    """Scan B by the real hostd pointed at the calibration; returns its scan folder."""
    from hostd.api import ApiClient
    from hostd.config import read_runtime

    data = work / "hostd"
    done = data / "scan_b.txt"
    if done.is_file():
        return Path(done.read_text().strip())
    data.mkdir(parents=True, exist_ok=True)
    config = data / "hostd.toml"
    config.write_text(f'[pipeline]\ntrain = false\n[geometry]\ncalibration = "{calibration}"\n'
                      '[sim]\ntrue_geometry = "hobby"\n')
    log = (data / "hostd.log").open("ab")
    proc = subprocess.Popen([str(VENV_BIN / "hostd"), "run", "--config", str(config), "--data-dir", str(data),
                             "--http", "off", "--time-scale", "50", "--size", args.size],
                            stdout=log, stderr=subprocess.STDOUT, start_new_session=True)
    try:
        deadline = time.monotonic() + 60
        while not ((info := read_runtime(data)) and info.get("pid") == proc.pid):
            if proc.poll() is not None or time.monotonic() > deadline:
                raise SystemExit(f"hostd did not start: see {data / 'hostd.log'}")
            time.sleep(0.2)
        host, port = info["broker"].rsplit(":", 1)
        api = ApiClient(host, int(port)).connect()
        while True:  # the runtime file comes before the API answers
            try:
                api.request("status", timeout=5)
                break
            except Exception:
                if proc.poll() is not None or time.monotonic() > deadline:
                    raise
                time.sleep(0.2)
        job = api.request("start", timeout=60, views=args.views, holdout=args.holdout)["job"]
        while (rec := api.request("status", timeout=10, job=job)["job"])["state"] not in ("done", "failed", "paused",
                                                                                              "cancelled"):
            time.sleep(1.0)
        api.close()
        if rec["state"] != "done":
            raise SystemExit(f"scan B {rec['state']}: {rec.get('error')}")
    finally:
        proc.terminate()
        proc.wait(30)
    done.write_text(rec["scan_dir"])
    return Path(rec["scan_dir"])


def _variant(scan: Path, name: str, poses: dict[str, np.ndarray], camera) -> Path:
    """B's transforms.json with other poses and lens, as SCAN/name (scene box and split kept)."""
    doc = json.loads((scan / "transforms.json").read_text())
    doc.update(fl_x=camera.fl_x, fl_y=camera.fl_y, cx=camera.cx, cy=camera.cy, k1=camera.k1, k2=camera.k2,
               p1=camera.p1, p2=camera.p2)
    for frame in doc["frames"]:
        frame["transform_matrix"] = np.asarray(poses[frame["file_path"]]).tolist()
    out = scan / name
    out.write_text(json.dumps(doc, indent=1))
    return out


def main() -> int:
    p = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    p.add_argument("--views", type=int, default=96)
    p.add_argument("--holdout", type=int, default=8)
    p.add_argument("--size", default="640x480")
    p.add_argument("--minutes", type=float, default=3.0)
    p.add_argument("--steps", type=int, default=0,
                   help="train each field this many steps instead of --minutes (the same work whatever the load)")
    p.add_argument("--downscale", type=int, default=4)
    p.add_argument("--threads", type=int, default=2)
    p.add_argument("--model", default="fast")
    p.add_argument("--out", type=Path, default=None)
    p.add_argument("--scan-a", type=Path, default=None,
                   help="a hobby synth scan already refined (transforms_refined.json) to calibrate from, read only")
    p.add_argument("--poses", default=None, metavar="NAME",
                   help="scan A's refine to calibrate from (rig calibrate --poses NAME), already in --scan-a; "
                        "default: run the two refines above and let rig calibrate pick")
    p.add_argument("--intrinsics-from", default="refine", choices=("refine", "camera-file"),
                   help="the calibration's lens: the refine's principal point on the board's lens (default), or the "
                        "board's lens alone")
    p.add_argument("--only", default=None, metavar="ROWS",
                   help="train and print only these rows, comma-separated (true, calibrated, nominal, cal.+true lens)")
    p.add_argument("--train-seed", type=int, default=0,
                   help="radiance train --seed of every field (default 0; another keeps its runs apart)")
    p.add_argument("--json", type=Path, default=None)
    args = p.parse_args()
    from hostd.dataset import load_dataset, load_truth
    from hostd.geometry import RigGeometry, camera_to_world

    work = (args.out or Path(tempfile.mkdtemp(prefix="calibrate_second_scan_"))).resolve()
    work.mkdir(parents=True, exist_ok=True)
    timings: dict[str, float] = {}
    load0 = os.getloadavg()[0]
    scan_a = args.scan_a.resolve() if args.scan_a else work / "a"
    t = time.monotonic()
    if not (scan_a / "transforms_true.json").is_file():
        assert arcscan(["synth", "--views", str(args.views), "--holdout", str(args.holdout), "--size", args.size,
                        "--out", str(scan_a), "--true-geometry", "hobby"]) == 0
    if args.poses is not None:
        if Path(args.poses).name != args.poses or not (scan_a / args.poses).is_file():
            raise SystemExit(f"--poses {args.poses}: no such refine in scan A {scan_a} (a file name in that folder)")
    elif not (scan_a / "transforms_refined.json").is_file():
        assert arcscan(["poses", "refine", str(scan_a), "--threads", str(args.threads)]) == 0
    if args.poses is None and not (scan_a / REFINED_PRINCIPAL).is_file():
        assert arcscan(["poses", "refine", str(scan_a), "--threads", str(args.threads), "--intrinsics", "principal",
                        "--out", REFINED_PRINCIPAL]) == 0
    camera_file, calibration = work / "camera.toml", work / "calibration.toml"
    if not camera_file.is_file():
        photos = [str(p) for p in _board_photos(work / "board")]
        assert arcscan(["camera", "calibrate", *photos, "--rig", "sim", "--out", str(camera_file)]) == 0
    if not calibration.is_file():
        poses = ["--poses", args.poses] if args.poses else []
        assert arcscan(["rig", "calibrate", str(scan_a), "--rig", "sim", "--camera", str(camera_file), *poses,
                        "--intrinsics-from", args.intrinsics_from, "--out", str(calibration)]) == 0
    timings["scan_a_and_calibration_s"] = time.monotonic() - t
    t = time.monotonic()
    scan_b = _hostd_scan(work, calibration, args)
    timings["scan_b_s"] = time.monotonic() - t

    believed = load_dataset(scan_b, check_images=False)
    truth = load_truth(scan_b, check_images=False)
    true_poses = {f.file_path: f.transform_matrix for f in truth.frames}
    nominal = RigGeometry()
    w, h = believed.intrinsics.width, believed.intrinsics.height
    nominal_poses = {f.file_path: camera_to_world(f.arcscan["arc"], f.arcscan["table"], nominal, check_limits=False)
                     for f in believed.frames}
    _variant(scan_b, "transforms_truth.json", true_poses, truth.intrinsics)
    _variant(scan_b, "transforms_nominal.json", nominal_poses, nominal.camera.scaled(w, h))
    # What the lens calibration costs: the calibrated poses with the true lens.
    _variant(scan_b, "transforms_calibrated_true_lens.json",
             {f.file_path: f.transform_matrix for f in believed.frames}, truth.intrinsics)
    rows = []
    for name, file in (("true", "transforms_truth.json"), ("calibrated", "transforms.json"),
                       ("nominal", "transforms_nominal.json"),
                       ("cal.+true lens", "transforms_calibrated_true_lens.json")):
        if args.only and name not in args.only.split(","):
            continue
        t = time.monotonic()
        runs = work / ((f"runs_{args.steps}steps" if args.steps else "runs")
                       + (f"_seed{args.train_seed}" if args.train_seed else ""))
        ev = _train_eval(scan_b / file, runs / name.replace(" ", "_").replace("+", "_"), args)
        err = pose_error(_poses(scan_b / file), true_poses)
        rows.append({"poses": name, "file": file, "psnr": ev["psnr"], "ssim": ev["ssim"], "n_views": ev.get("n_views"),
                     "raw_centre_mm": err["raw"]["centre_mm"]["median"],
                     "raw_rotation_deg": err["raw"]["rotation_deg"]["median"],
                     "aligned_centre_mm": err["aligned"]["centre_mm"]["median"],
                     "aligned_rotation_deg": err["aligned"]["rotation_deg"]["median"],
                     "step": ev.get("step"), "seconds": time.monotonic() - t, "load": os.getloadavg()[0]})
        print(f"{name}: {ev['psnr']:.2f} dB", file=sys.stderr, flush=True)
    cam = believed.intrinsics
    print(f"scan B: {len(believed.frames)} views by hostd pointed at {calibration} (fitted to scan A's "
          f"{args.poses or 'refine rig calibrate picked'}; lens fl_x {cam.fl_x:.1f} cx {cam.cx:.1f} cy {cam.cy:.1f}, "
          f"true {truth.intrinsics.fl_x:.1f} {truth.intrinsics.cx:.1f} {truth.intrinsics.cy:.1f}); trained "
          f"{f'{args.steps} steps' if args.steps else f'{args.minutes:g} min'} at 1/{args.downscale} ({args.model}, "
          f"{args.threads} threads); load {load0:.1f} at the start")
    print(f"{'poses':<16}{'raw mm':>8}{'raw deg':>9}{'al. mm':>8}{'al. deg':>9}{'PSNR dB':>9}{'SSIM':>8}{'vs true':>9}"
          f"{'steps':>7}{'load':>6}")
    for r in rows:
        print(f"{r['poses']:<16}{r['raw_centre_mm']:>8.2f}{r['raw_rotation_deg']:>9.3f}{r['aligned_centre_mm']:>8.2f}"
              f"{r['aligned_rotation_deg']:>9.3f}{r['psnr']:>9.2f}{r['ssim']:>8.3f}{r['psnr'] - rows[0]['psnr']:>+9.2f}"
              f"{r['step'] or 0:>7}{r['load']:>6.1f}")
    print(f"work folder {work}")
    if args.json:
        args.json.write_text(json.dumps({"rows": rows, "timings": timings, "load_start": load0, "args": {
            k: (str(v) if isinstance(v, Path) else v) for k, v in vars(args).items()}}, indent=1))
    return 0


if __name__ == "__main__":
    sys.exit(main())
