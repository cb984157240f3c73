"""Pose refinement on the imperfect simulated rig: each method's registered views, reprojection
error, time and error against the truth (median camera centre and rotation, raw and aligned)
before and after, as a table.

Usage: .venv/bin/python bench/poses_refine.py [--views 96] [--size 640x480] [--object gear]
       [--errors hobby] [--methods rig,colmap,rig+colmap] [--threads 2] [--out DIR] [--json FILE]
       [--scan DIR] [--backdrop] [--masks alpha,background,none] [--intrinsics focal,principal,rig]
       [--rig-prior fitted,kinematic] [--seeds 0,1,2]
Synthesises the scan into DIR (default a temporary folder; a partial synth of the same options
is resumed, a complete one refused: give it as --scan) with `arcscan synth --true-geometry`, or
takes `--scan DIR` (e.g. one the sim camera took through hostd), then runs hostd.poses_refine.refine on it
per method, mask source and (rig+colmap) camera fit: `--intrinsics focal` (the default),
`principal`, `rig` (the focal length, then the principal point from the rig:
`--principal-from-rig`). It writes no refined file into the scan unless `--write` (each accepted
result of the scan itself as transforms_refined.json, transforms_refined_principal.json,
transforms_refined_rig.json or transforms_refined_colmap.json, what `arcscan rig calibrate`
reads). A refused method is a row saying why. Besides the median errors, each row gives the
aligned rotation error less the turn every camera shares in its own axes (`less turn`) and that
turn (`turn deg`; hostd.commands.poses.camera_turn), and each row the worst arc ring's median
aligned centre error (`worst ring mm`: the edge-on rings were the worst). `--rig-prior` picks
rig+colmap's last priors (`poses refine --rig-prior`: the fitted rig, or the kinematic centres only).

`--backdrop` puts the scan in front of a textured room, as a real camera would see it: a copy of
the scan where the white room (not the object, not the table, which turn together) is replaced
by a still picture, the same for every view of an arc ring (the camera stands still while the
table turns) and scrolled with the arc angle between rings. Rows with masks "alpha" run on the
copy with its alpha images, "background" and "none" on a copy without them (a USB camera's), and
a background row also says how its masks compare with the true alpha (IoU, the share of the
object covered, the share of the rest let in).
"""

from __future__ import annotations

import argparse
import json
import shutil
import sys
import tempfile
import time
from pathlib import Path

import numpy as np

from hostd.cli import main as arcscan
from hostd.calibration import REFINED_PRINCIPAL
from hostd.poses_refine import (DISTORTIONS, INTRINSICS, MASKS, METHODS, REFINED, RIG_PRIORS, RefineError, refine, rings,
                                write_refined)

ROOM_LEVEL = 238  # the simulated room is 245 (0.96); the table at most ~227, the object is in alpha


def _room_picture(h: int, w: int, seed: int = 7) -> np.ndarray:
    """A cluttered wall 4 frames tall (uint8 RGB): low-frequency shading, boxes and discs of many
    colours, lines; slightly blurred like a lens would."""
    import cv2

    rng = np.random.default_rng(seed)
    tall = 4 * h
    out = np.zeros((tall, w, 3), np.float32)
    for cells in (4, 16, 64):
        out += cv2.resize(rng.uniform(-1, 1, (cells * 4, cells, 3)).astype(np.float32), (w, tall),
                          interpolation=cv2.INTER_CUBIC) * (40.0 / cells ** 0.5)
    out = np.clip(out + 128.0, 0, 255).astype(np.uint8)
    scale = w / 640.0
    for _ in range(int(600 * tall * w / (4 * 480 * 640))):
        colour = tuple(int(c) for c in rng.integers(0, 256, 3))
        x, y = int(rng.integers(0, w)), int(rng.integers(0, tall))
        size = int(rng.integers(4, 40) * scale) + 2
        kind = rng.integers(0, 3)
        if kind == 0:
            cv2.rectangle(out, (x, y), (x + size, y + int(size * rng.uniform(0.3, 2))), colour, -1)
        elif kind == 1:
            cv2.circle(out, (x, y), size // 2, colour, -1)
        else:
            cv2.line(out, (x, y), (x + int(rng.integers(-60, 60) * scale), y + int(rng.integers(-60, 60) * scale)),
                     colour, max(1, int(2 * scale)))
    return cv2.GaussianBlur(out, (0, 0), 0.8)


def with_backdrop(src: Path, dst: Path, keep_alpha: bool) -> Path:
    """A copy of dataset `src` in `dst` with the room replaced by `_room_picture`, the same crop for
    every view of an arc ring, scrolled with the arc angle; without the alpha images unless
    `keep_alpha` (a camera that gives none)."""
    from PIL import Image

    from hostd.dataset import TRANSFORMS, TRUE_TRANSFORMS, load_dataset

    ds = load_dataset(src)
    doc = json.loads((src / TRANSFORMS).read_text())
    h, w = ds.intrinsics.height, ds.intrinsics.width
    room = _room_picture(h, w)
    dst.mkdir(parents=True)
    for frame, entry in zip(ds.frames, doc["frames"]):
        with Image.open(src / frame.file_path) as im:
            rgb = np.asarray(im.convert("RGB")).copy()
        with Image.open(src / frame.arcscan["alpha_path"]) as im:
            alpha = np.asarray(im.convert("L"))
        arc = float(frame.arcscan.get("arc_cmd", frame.arcscan["arc"]))
        top = round((np.clip(arc, -90, 90) + 90.0) / 180.0 * (room.shape[0] - h))
        behind = (alpha == 0) & (rgb.min(axis=2) >= ROOM_LEVEL)
        rgb[behind] = room[top:top + h][behind]
        out = dst / frame.file_path
        out.parent.mkdir(parents=True, exist_ok=True)
        Image.fromarray(rgb).save(out)
        entry["arcscan"].pop("sha256", None)  # the pixels changed
        if keep_alpha:
            (dst / frame.arcscan["alpha_path"]).parent.mkdir(parents=True, exist_ok=True)
            shutil.copyfile(src / frame.arcscan["alpha_path"], dst / frame.arcscan["alpha_path"])
        else:
            entry["arcscan"].pop("alpha_path", None)
            entry["arcscan"].pop("alpha_sha256", None)
    (dst / TRANSFORMS).write_text(json.dumps(doc, indent=2))
    if (src / TRUE_TRANSFORMS).is_file():
        shutil.copyfile(src / TRUE_TRANSFORMS, dst / TRUE_TRANSFORMS)
    return dst


def mask_quality(truth: Path, masks: Path) -> dict:
    """Medians over the views of the background model's masks (in `masks`, COLMAP's layout) against
    the true alpha of dataset `truth`, grown by 3 px as refine grows it: IoU, the share of the
    object covered and the share of the rest let in (worst view too); views without a model skipped."""
    import cv2
    from PIL import Image

    from hostd.dataset import load_dataset

    rows = []
    grow = np.ones((7, 7), np.uint8)
    for frame in load_dataset(truth).frames:
        with Image.open(masks / f"{frame.file_path}.png") as im:
            got = np.asarray(im) > 0
        if not got.any():
            continue
        with Image.open(truth / frame.arcscan["alpha_path"]) as im:
            true = cv2.dilate((np.asarray(im.convert("L")) > 0).astype(np.uint8), grow) > 0
        rows.append(((got & true).sum() / (got | true).sum(), (got & true).sum() / true.sum(),
                     (got & ~true).sum() / (~true).sum()))
    a = np.asarray(rows)
    return {"views": len(rows), "iou": float(np.median(a[:, 0])), "iou_worst": float(a[:, 0].min()),
            "covered": float(np.median(a[:, 1])), "covered_worst": float(a[:, 1].min()),
            "let_in": float(np.median(a[:, 2])), "let_in_worst": float(a[:, 2].max())}


def worst_ring(folder: Path, poses: dict) -> dict:
    """Each arc ring's median aligned centre error (mm) against the truth, and the worst ring's."""
    from hostd.commands.poses import pose_error
    from hostd.dataset import load_dataset, load_truth

    truth = {f.file_path: f.transform_matrix for f in load_truth(folder, check_images=False).frames}
    per = {r["file_path"]: r["aligned_centre_mm"] for r in pose_error(poses, truth)["per_frame"]}
    groups, _ = rings(load_dataset(folder, check_images=False))
    medians = {float(g[0].arcscan.get("arc_cmd", g[0].arcscan.get("arc"))):
               float(np.median([per[f.file_path] for f in g])) for g in groups}
    worst = max(medians, key=medians.get)
    return {"ring_mm": medians, "worst_ring_arc": worst, "worst_ring_mm": medians[worst]}


def _row(method: str, seconds: float, report: dict | None, why: str | None, masks: str = "alpha",
         intrinsics: str = "focal", prior: str = "-") -> dict:
    row = {"method": method, "masks": masks, "intrinsics": intrinsics, "prior": prior, "seconds": seconds}
    if report is None:
        row["refused"] = why
        return row
    row.update(views=report["views"], registered=report["registered"], reprojection_px=report.get("reprojection_px"),
               masks_used=report.get("masks"))
    for where in ("truth", "truth_registered"):
        for key in ("before", "after"):
            e = report.get(where, {}).get(key)
            if e is None:
                continue
            for frame in ("raw", "aligned"):
                for what in ("centre_mm", "rotation_deg"):
                    row[f"{where}.{key}.{frame}.{what}"] = e[frame][what]["median"]
            row[f"{where}.{key}.aligned.rotation_deg_less_turn"] = e["aligned"]["rotation_deg_less_turn"]["median"]
            row[f"{where}.{key}.aligned.camera_turn_deg"] = e["aligned"]["camera_turn_deg"]
    if "intrinsics" in report:
        row["intrinsics_after"] = report["intrinsics"]["after"]
        if "distortion" in report["intrinsics"]:
            row["distortion"] = report["intrinsics"]["distortion"]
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
    ap.add_argument("--scan", default=None, help="refine this scan (with a transforms_true.json) instead of a synth")
    ap.add_argument("--backdrop", action="store_true", help="put the scan in front of a textured room (a copy)")
    ap.add_argument("--masks", default="alpha", help="mask sources, comma-separated: alpha, background, none")
    ap.add_argument("--seeds", default="0", help="refine seeds, comma-separated (one row each; default 0)")
    ap.add_argument("--write", action="store_true", help="write the scan's refined files (for rig calibrate)")
    ap.add_argument("--intrinsics", default="focal",
                    help="rig+colmap's camera fits, comma-separated: focal, principal, rig (focal, then the principal "
                         "point from the rig: poses refine --principal-from-rig)")
    ap.add_argument("--rig-prior", default="fitted",
                    help="rig+colmap's priors, comma-separated: fitted (the default), kinematic (poses refine --rig-prior)")
    ap.add_argument("--distortion", default="held", choices=DISTORTIONS,
                    help="rig+colmap's lens distortion: held (the default) or k1 (poses refine --distortion)")
    ap.add_argument("--camera", default=None, metavar="FILE",
                    help="rig+colmap given this camera calibration's lens (poses refine --camera)")
    args = ap.parse_args(argv)
    methods = args.methods.split(",")
    priors = args.rig_prior.split(",")
    for p in priors:
        if p not in RIG_PRIORS:
            ap.error(f"--rig-prior: {p!r} is not one of {', '.join(RIG_PRIORS)}")
    for m in methods:
        if m not in METHODS:
            ap.error(f"--methods: {m!r} is not one of {', '.join(METHODS)}")
    fits = args.intrinsics.split(",")
    for f in fits:
        if f not in (*INTRINSICS, "rig"):
            ap.error(f"--intrinsics: {f!r} is not one of {', '.join(INTRINSICS)}, rig")
    mask_sets = args.masks.split(",")
    for m in mask_sets:
        if m not in MASKS or m == "auto":
            ap.error(f"--masks: {m!r} is not one of alpha, background, none")
    with tempfile.TemporaryDirectory(prefix="bench-refine-") as tmp:
        t0 = time.perf_counter()
        if args.scan:
            folder = Path(args.scan)
        else:
            folder = Path(args.out) if args.out else Path(tmp) / "scan"
            if arcscan(["synth", "--views", str(args.views), "--holdout", "0", "--size", args.size, "--object",
                        args.object, "--out", str(folder), "--true-geometry", args.errors]) != 0:
                return 1
        scans = {m: folder for m in mask_sets}
        if args.backdrop:
            room, bare = Path(tmp) / "backdrop", Path(tmp) / "backdrop-no-alpha"
            if "alpha" in mask_sets:
                with_backdrop(folder, room, keep_alpha=True)
            if {"background", "none"} & set(mask_sets):
                with_backdrop(folder, bare, keep_alpha=False)
            scans = {m: room if m == "alpha" else bare for m in mask_sets}
        print(f"scan: {folder}{' in front of a textured room' if args.backdrop else ''}, "
              f"in {time.perf_counter() - t0:.1f} s; {args.threads} threads", file=sys.stderr)
        rows, quality = [], None
        seeds = [int(v) for v in args.seeds.split(",")]
        runs = [(m, k, f, p, seed) for m in methods for k in (mask_sets if m != "rig" else mask_sets[:1])
                for f in (fits if m == "rig+colmap" else fits[:1]) for p in (priors if m == "rig+colmap" else priors[:1])
                for seed in (seeds if m != "rig" else seeds[:1])]
        for method, masks, fit, prior, seed in runs:
            work = Path(tmp) / f"work-{method}-{masks}-{fit}-{prior}-{seed}"
            t = time.perf_counter()
            try:
                result = refine(scans[masks], method, threads=args.threads, workdir=work, masks=masks,
                                intrinsics=fit if method == "rig+colmap" and fit != "rig" else "focal",
                                principal_from_rig=fit == "rig", seed=seed, rig_prior=prior,
                                distortion=args.distortion if method == "rig+colmap" else "held",
                                camera=args.camera if method == "rig+colmap" else None)
                report, why = result.report, None
                if args.write and method != "rig" and scans[masks] == folder:
                    name = ("transforms_refined_colmap.json" if method == "colmap"
                            else REFINED_PRINCIPAL if fit == "principal"
                            else "transforms_refined_rig.json" if fit == "rig" else REFINED)
                    write_refined(folder, result, name)
            except RefineError as exc:
                report, why = None, str(exc)
            label = fit if method == "rig+colmap" else "-"
            rows.append(_row(method, time.perf_counter() - t, report, why, masks if method != "rig" else "-", label,
                             prior if method == "rig+colmap" else "-"))
            rows[-1]["seed"] = seed
            if report is not None:
                rows[-1].update(worst_ring(scans[masks], result.poses))
            lens = rows[-1].get("intrinsics_after", {})
            lens = "".join(f", {k} {lens[k]:.4g}" for k in ("fl_x", "cx", "cy", "k1") if k in lens)
            print(f"{method} ({masks}, {label}, {rows[-1]['prior']} prior, seed {seed}): "
                  f"{'refused' if why else 'done'} in {rows[-1]['seconds']:.0f} s{lens}", file=sys.stderr)
            if args.json:  # as it goes: a long run cut short keeps its rows
                Path(args.json).write_text(json.dumps(rows, indent=2))
            if masks == "background" and quality is None and (work / "masks").is_dir():
                quality = mask_quality(folder, work / "masks")
            shutil.rmtree(work, ignore_errors=True)
    if quality:
        print(f"\nbackground-model masks against the true alpha, {quality['views']} views (median, worst): IoU "
              f"{quality['iou']:.3f} ({quality['iou_worst']:.3f}), object covered {quality['covered']:.3f} "
              f"({quality['covered_worst']:.3f}), rest let in {quality['let_in']:.3f} ({quality['let_in_worst']:.3f})")
        rows.append({"mask_quality": quality})
    head = f"{'method':<12}{'masks':<12}{'fit':<11}{'prior':<10}{'seed':>5}{'reg.':>9}{'reproj px':>11}{'s':>7}"
    cols = [("raw", "centre_mm", "raw mm"), ("raw", "rotation_deg", "raw deg"),
            ("aligned", "centre_mm", "al. mm"), ("aligned", "rotation_deg", "al. deg")]
    for where, label in (("truth", "error against the truth, median, all views"),
                         ("truth_registered", "error against the truth, median, registered views")):
        print(f"\n{label} (before -> after)")
        print(head + "".join(f"{c[2]:>16}" for c in cols) + f"{'less turn':>11}{'turn deg':>10}"
              + (f"{'worst ring mm':>20}" if where == "truth" else ""))
        for r in rows:
            if "method" not in r:
                continue
            if "refused" in r:
                print(f"{r['method']:<12}{r['masks']:<12}{r['intrinsics']:<11}{r['prior']:<10}refused in {r['seconds']:.1f} s: "
                      f"{r['refused']}")
                continue
            rp = "-" if r["reprojection_px"] is None else f"{r['reprojection_px']:.3f}"
            cells = "".join(f"{r[f'{where}.before.{f}.{w}']:>7.2f} ->{r[f'{where}.after.{f}.{w}']:>6.2f}"
                            for f, w, _ in cols)
            turn = float(np.linalg.norm(r[f"{where}.after.aligned.camera_turn_deg"]))
            ring = f"{r['worst_ring_mm']:>9.2f} (arc {r['worst_ring_arc']:.0f})" if where == "truth" else ""
            print(f"{r['method']:<12}{r['masks']:<12}{r['intrinsics']:<11}{r['prior']:<10}{r['seed']:>5}"
                  f"{r['registered']:>4}/{r['views']:<4}{rp:>11}"
                  f"{r['seconds']:>7.1f}{cells}{r[f'{where}.after.aligned.rotation_deg_less_turn']:>11.3f}{turn:>10.3f}{ring}")
    if args.json:
        Path(args.json).write_text(json.dumps(rows, indent=2))
    return 0


if __name__ == "__main__":
    sys.exit(main())
