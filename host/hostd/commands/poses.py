"""`arcscan poses error`: how far a dataset's poses are from the truth of the simulated imperfect
rig (transforms_true.json), raw and after the best similarity alignment, per frame and overall.
`arcscan poses refine`: better poses from the images (hostd.poses_refine), written beside the old.

`error` reads datasets and prints; it never writes a file. The alignment (Umeyama) is what a pose
refinement's output must be compared after, since its frame and scale are its own. `refine` writes
only a new file, and nothing when it refuses a solution.
"""

from __future__ import annotations

import argparse
import json
import math
from pathlib import Path
from typing import Any

import numpy as np

from hostd.errors import HostdError


def register(subparsers: argparse._SubParsersAction) -> None:
    poses = subparsers.add_parser("poses", help="check a dataset's camera poses")
    sub = poses.add_subparsers(dest="poses_command", metavar="ACTION", required=True)
    error = sub.add_parser(
        "error", help="a dataset's pose error against the simulated rig's truth",
        description="Compare the poses of a dataset (its transforms.json, or --poses FILE) with its "
                    "transforms_true.json (arcscan synth --true-geometry, or a scan with [sim] true_geometry): "
                    "camera centre (mm) and rotation (deg) error per frame, median / p90 / max, raw and after "
                    "the best similarity alignment (Umeyama).")
    error.add_argument("folder", help="dataset folder with a transforms_true.json")
    error.add_argument("--poses", default=None, metavar="FILE",
                       help="a transforms.json-style file of poses to check (default: the folder's transforms.json)")
    error.add_argument("--json", action="store_true", help="one JSON object instead of the table")
    error.set_defaults(func=run_error)
    refine = sub.add_parser(
        "refine", help="refine a dataset's poses with the images (pycolmap), beside the old ones",
        description="Refine the kinematic poses of a dataset with pycolmap: rig+colmap (SIFT on the object, points "
                    "triangulated from the rig poses, bundle adjustment with the rig's camera centres as priors, "
                    "aligned back onto the rig's frame and scale), colmap (COLMAP's own mapping, aligned the same "
                    "way) or rig (the kinematic poses). Writes transforms_refined.json beside transforms.json (never "
                    "replaces a file) with each frame's change, and prints a report; with a transforms_true.json the "
                    "error against the truth before and after. A solution that disagrees with the kinematics beyond "
                    "the bounds is refused, nothing written, exit status 1.")
    refine.add_argument("folder", help="dataset folder (a scan or synth dataset)")
    refine.add_argument("--method", choices=("rig", "colmap", "rig+colmap"), default="rig+colmap",
                        help="how to refine (default rig+colmap)")
    refine.add_argument("--out", default="transforms_refined.json", metavar="NAME",
                        help="file name to write in the dataset folder (default transforms_refined.json)")
    refine.add_argument("--threads", type=int, default=1, help="CPU threads for pycolmap (default 1)")
    refine.add_argument("--workdir", default=None, metavar="DIR",
                        help="keep COLMAP's database and model here (default: SCAN/.poses_work, removed when the "
                             "refine ends; one a killed refine left is cleared by the next)")
    refine.add_argument("--min-registered", type=float, default=0.5, metavar="SHARE",
                        help="refuse unless this share of the views registers (default 0.5)")
    refine.add_argument("--max-rotation-change", type=float, default=10.0, metavar="DEG",
                        help="refuse if any view turns more than this from its kinematic rotation (default 10)")
    refine.add_argument("--max-alignment", type=float, default=30.0, metavar="MM",
                        help="refuse if the aligned centres are further than this from the rig's, median (default 30)")
    refine.add_argument("--max-reprojection", type=float, default=2.0, metavar="PX",
                        help="refuse above this mean reprojection error (default 2)")
    refine.add_argument("--intrinsics", choices=("focal", "principal", "principal-from-rig"),
                        default="principal-from-rig",
                        help="rig+colmap: the focal length and the principal point from the rig's model (default; "
                             "as --principal-from-rig), the focal length alone, or the principal point too")
    refine.add_argument("--masks", choices=("auto", "alpha", "background", "none"), default="auto",
                        help="where features may be: the dataset's alpha images, a background model (per arc ring, "
                             "what stays the same while the table turns is the room), or the whole image; auto "
                             "(default): alpha when every frame has one, else the background model")
    refine.add_argument("--principal-from-rig", action="store_true",
                        help="rig+colmap: take the turn every refined camera shares against the rig's model (fitted "
                             "as rig calibrate does) out of the poses and into the principal point, which the images "
                             "barely tell from it; a camera turned on its mount is then taken for a principal point")
    refine.add_argument("--background", action="append", default=[], metavar="FILE",
                        help="a photo of the empty rig, taken with the scan's camera and size: the object is where a "
                             "view differs from it (background masks); one photo for every view, or the option again "
                             "for each arc ring, in ascending arc order")
    refine.add_argument("--rig-prior", choices=("fitted", "kinematic"), default="fitted",
                        help="rig+colmap: the priors of the last adjustment: fitted (default: the rig's model, "
                             "fitted to the adjusted poses as rig calibrate fits it, holds each camera where the "
                             "fitted rig puts it, sigma the fit's residual; the kinematic priors where the fit is "
                             "refused) or kinematic (the configured rig's centres, 30 mm, only)")
    refine.add_argument("--camera", default=None, metavar="FILE",
                        help="rig+colmap: the lens of this camera calibration (arcscan camera calibrate's file) in "
                             "place of the scan's, its distortion held; the refined file has the whole lens")
    refine.add_argument("--distortion", choices=("held", "k1"), default="held",
                        help="rig+colmap: the lens's distortion: held (default: the dataset's k1 k2 p1 p2, e.g. from "
                             "camera calibrate) or k1 (the first radial term fitted with the focal length, k2 p1 p2 "
                             "at 0; refused, and held, beyond |k1| 0.3 or a 1-sigma of 0.01)")
    refine.add_argument("--seed", type=int, default=0,
                        help="seed of COLMAP's random sampling (default 0): the same scan and seed give the same "
                             "poses, whatever --threads")
    refine.add_argument("--json", action="store_true", help="print the report as one JSON object")
    refine.set_defaults(func=run_refine)


def umeyama(src: np.ndarray, dst: np.ndarray) -> tuple[float, np.ndarray, np.ndarray]:
    """(scale s, rotation R, translation t) minimising sum |s R src_i + t - dst_i|^2 (Umeyama 1991).

    Raises HostdError for fewer than 3 points or points on one line (no unique rotation)."""
    src, dst = np.asarray(src, dtype=np.float64), np.asarray(dst, dtype=np.float64)
    if src.shape != dst.shape or src.ndim != 2 or src.shape[1] != 3 or len(src) < 3:
        raise HostdError(f"alignment needs two matching lists of at least 3 points, got {src.shape} and {dst.shape}")
    mu_s, mu_d = src.mean(0), dst.mean(0)
    a, b = src - mu_s, dst - mu_d
    var = float((a * a).sum()) / len(src)
    cov = b.T @ a / len(src)
    u, d, vt = np.linalg.svd(cov)
    if var <= 0 or d[1] <= 1e-12 * max(d[0], 1e-300):
        raise HostdError("alignment needs camera centres that are not all on one line")
    sign = np.eye(3)
    if np.linalg.det(u) * np.linalg.det(vt) < 0:
        sign[2, 2] = -1.0
    rot = u @ sign @ vt
    scale = float(np.trace(np.diag(d) @ sign)) / var
    return scale, rot, mu_d - scale * rot @ mu_s


def _rotation_deg(ra: np.ndarray, rb: np.ndarray) -> float:
    return math.degrees(math.acos(float(np.clip((np.trace(ra.T @ rb) - 1.0) / 2.0, -1.0, 1.0))))


def _stats(values: list[float]) -> dict[str, float]:
    v = np.asarray(values, dtype=np.float64)
    return {"median": float(np.median(v)), "p90": float(np.percentile(v, 90)), "max": float(v.max())}


def pose_error(poses: dict[str, np.ndarray], truth: dict[str, np.ndarray]) -> dict[str, Any]:
    """Camera-centre (mm) and rotation (deg) errors of camera-to-world `poses` (metres) against
    `truth`, over the file paths both have: per frame and as median / p90 / max, raw and after
    aligning the poses' centres to the truth's by a similarity (its scale in `aligned.scale`)."""
    names = [n for n in truth if n in poses]
    if len(names) < 3:
        raise HostdError(f"only {len(names)} frames are in both pose sets; at least 3 are needed")
    p = np.stack([np.asarray(poses[n], dtype=np.float64) for n in names])
    t = np.stack([np.asarray(truth[n], dtype=np.float64) for n in names])
    scale, rot, shift = umeyama(p[:, :3, 3], t[:, :3, 3])
    out: dict[str, Any] = {"frames": len(names)}
    per_frame: list[dict[str, Any]] = [{"file_path": n} for n in names]
    for key, centres, rotations in (
            ("raw", p[:, :3, 3], p[:, :3, :3]),
            ("aligned", scale * p[:, :3, 3] @ rot.T + shift, np.einsum("ij,njk->nik", rot, p[:, :3, :3]))):
        mm = [1000.0 * float(np.linalg.norm(c - tc)) for c, tc in zip(centres, t[:, :3, 3])]
        deg = [_rotation_deg(r, tr) for r, tr in zip(rotations, t[:, :3, :3])]
        out[key] = {"centre_mm": _stats(mm), "rotation_deg": _stats(deg)}
        for row, m, d in zip(per_frame, mm, deg):
            row[f"{key}_centre_mm"], row[f"{key}_rotation_deg"] = m, d
    out["aligned"]["scale"] = scale
    # The aligned rotations split: one turn of every camera in its own axes (what a principal
    # point off by a few pixels, or a camera turned on its mount, gives; images barely tell the
    # two apart) and what is left of each frame's error after it.
    turn, left = camera_turn(np.einsum("ij,njk->nik", rot, p[:, :3, :3]), t[:, :3, :3])
    out["aligned"]["camera_turn_deg"] = [float(v) for v in np.degrees(turn)]
    out["aligned"]["rotation_deg_less_turn"] = _stats(left)
    for row, d in zip(per_frame, left):
        row["aligned_rotation_deg_less_turn"] = d
    out["per_frame"] = per_frame
    return out


def camera_turn(rotations: np.ndarray, truth: np.ndarray) -> tuple[np.ndarray, list[float]]:
    """The one rotation Q (a rotation vector in the cameras' own axes: x right, y up, z back) that
    best turns camera-to-world `rotations` (N, 3, 3) onto `truth` as R_i Q^T (the chordal mean of
    the errors R_true_i^T R_i), and each frame's rotation error (deg) once it is taken out."""
    from scipy.spatial.transform import Rotation

    errors = np.einsum("nji,njk->nik", truth, rotations)  # R_true^T R, in the camera's axes
    q = Rotation.from_matrix(errors).mean()
    left = [_rotation_deg(r @ q.as_matrix().T, tr) for r, tr in zip(rotations, truth)]
    return q.as_rotvec(), left


def _poses_of(path: Path) -> dict[str, np.ndarray]:
    from hostd.dataset import load_dataset

    return {f.file_path: f.transform_matrix for f in load_dataset(path.parent, check_images=False, name=path.name).frames}


def run_error(args: argparse.Namespace) -> int:
    from hostd.dataset import TRANSFORMS, load_truth

    folder = Path(args.folder)
    truth = load_truth(folder, check_images=False)
    path = Path(args.poses) if args.poses else folder / TRANSFORMS
    report = pose_error(_poses_of(path), {f.file_path: f.transform_matrix for f in truth.frames})
    report["poses"], report["truth"] = str(path), str(truth.folder / "transforms_true.json")
    if args.json:
        print(json.dumps(report))
        return 0
    print(f"{path}: {report['frames']} frames against {report['truth']}")
    print(f"{'error':<30}{'median':>10}{'p90':>10}{'max':>10}")
    for key in ("raw", "aligned"):
        for what, unit in (("centre_mm", "camera centre, mm"), ("rotation_deg", "rotation, deg")):
            s = report[key][what]
            print(f"{key + ' ' + unit:<30}{s['median']:>10.3f}{s['p90']:>10.3f}{s['max']:>10.3f}")
    a = report["aligned"]
    s = a["rotation_deg_less_turn"]
    print(f"{'aligned rotation less the turn':<30}{s['median']:>10.3f}{s['p90']:>10.3f}{s['max']:>10.3f}")
    turn = a["camera_turn_deg"]
    print(f"alignment scale {a['scale']:.5f}; every camera turned by {np.linalg.norm(turn):.3f} deg in its own axes "
          f"(x {turn[0]:+.3f}, y {turn[1]:+.3f}, z {turn[2]:+.3f}: a principal point or mount off)")
    return 0


def _truth_rows(report: dict[str, Any]) -> list[tuple[str, str, float, float]]:
    rows = []
    for where, label in (("truth", "all views"), ("truth_registered", "registered")):
        if "before" not in report.get(where, {}):
            continue
        for key in ("raw", "aligned"):
            for what, unit in (("centre_mm", "centre, mm"), ("rotation_deg", "rotation, deg")):
                rows.append((f"{key} {unit} ({label})", what, report[where]["before"][key][what]["median"],
                             report[where]["after"][key][what]["median"]))
    return rows


def run_refine(args: argparse.Namespace) -> int:
    from hostd.poses_refine import RefineBounds, output_path, refine, write_refined

    if args.threads < 1:
        raise HostdError(f"--threads must be at least 1, got {args.threads}")
    output_path(args.folder, args.out)  # refuse at once, not after the work
    bounds = RefineBounds(min_registered_share=args.min_registered, max_reprojection_px=args.max_reprojection,
                          max_alignment_mm=args.max_alignment, max_rotation_change_deg=args.max_rotation_change)
    result = refine(args.folder, args.method, workdir=args.workdir, threads=args.threads, bounds=bounds,
                    intrinsics=args.intrinsics, masks=args.masks, background=args.background,
                    principal_from_rig=args.principal_from_rig, seed=args.seed, rig_prior=args.rig_prior,
                    distortion=args.distortion, camera=args.camera)
    path = write_refined(args.folder, result, args.out)
    report = dict(result.report, written=str(path))
    if args.json:
        print(json.dumps(report))
        return 0
    r = report
    reproj = "-" if r.get("reprojection_px") is None else f"{r['reprojection_px']:.3f} px"
    print(f"{path}: {r['method']}, {r['registered']} of {r['views']} views registered, reprojection error {reproj}")
    if "masks" in r:
        model = r.get("mask_model")
        if isinstance(model, dict) and model.get("from") == "photos":
            detail = f" (against {model['photos']} photo{'s' if model['photos'] > 1 else ''} of the empty rig)"
        elif isinstance(model, dict):
            detail = f" ({model['rings']} rings, {model['views_without_model']} views without a model)"
        else:
            detail = f" ({model})" if model else ""
        print(f"features on: {r['masks']} masks{detail}")
    if "alignment" in r:
        print(f"aligned onto the rig: scale {r['alignment']['scale']:.5f}")
    if "intrinsics" in r:
        i = r["intrinsics"]
        if "fl_x" in i["after"]:
            print(f"focal length {i['before']['fl_x']:.2f} -> {i['after']['fl_x']:.2f} px")
        if "cx" in i["after"]:
            print(f"principal point {i['before']['cx']:.2f}, {i['before']['cy']:.2f} -> {i['after']['cx']:.2f}, "
                  f"{i['after']['cy']:.2f} px")
        if "lens" in i:
            print(f"lens from {i['lens']['from']}: k1 {i['lens']['k1']:g} k2 {i['lens']['k2']:g} p1 {i['lens']['p1']:g} "
                  f"p2 {i['lens']['p2']:g} held")
        lens = i.get("distortion")
        if lens:
            sd = "" if lens["k1_sigma"] is None else f" +- {lens['k1_sigma']:.4f}"
            print(f"distortion k1 {i['before'].get('k1', 0.0):g} -> {i['after']['k1']:+.4f}{sd}" if lens["used"]
                  else f"distortion k1 not fitted (found {lens['k1']:+.4f}{sd}: {lens['why']})")
    prior = r.get("rig_prior")
    if prior:
        print(f"fitted rig as the prior: sigma {prior['sigma_mm']:.3f} mm (the fit's residual)" if prior["used"]
              else f"fitted rig as the prior: not used ({prior['why']})")
    turn = r.get("principal_from_rig")
    if turn:
        print(f"principal point from the rig: cameras turned back by {np.linalg.norm(turn['turn_deg']):.3f} deg"
              if turn["used"] else f"principal point from the rig: not done ({turn['why']})")
    print(f"{'change against the kinematics':<36}{'median':>10}{'p90':>10}{'max':>10}")
    for what, unit in (("centre_mm", "camera centre, mm"), ("rotation_deg", "rotation, deg")):
        s = r["change"][what]
        print(f"{unit:<36}{s['median']:>10.3f}{s['p90']:>10.3f}{s['max']:>10.3f}")
    rows = _truth_rows(r)
    if rows:
        print(f"{'error against the truth, median':<36}{'before':>10}{'after':>10}")
        for label, _, before, after in rows:
            print(f"{label:<36}{before:>10.3f}{after:>10.3f}")
    return 0
