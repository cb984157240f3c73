"""`arcscan poses error`: how far a dataset's poses are from the truth of the simulated imperfect
rig (transforms_true.json), raw and after the best similarity alignment, per frame and overall.

It reads datasets and prints; it never writes a file. The alignment (Umeyama) is what a pose
refinement's output must be compared after, since its frame and scale are its own.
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
    out["per_frame"] = per_frame
    return out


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
    print(f"alignment scale {report['aligned']['scale']:.5f}")
    return 0
