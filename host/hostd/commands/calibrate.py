"""`arcscan rig calibrate SCAN`: the rig's geometry fitted to a scan's refined poses;
`arcscan camera calibrate PHOTOS...`: the camera's intrinsics from photos of a ChArUco board.

Both print what they fitted with its uncertainty and write a new geometry config (never replacing
a file); the next scans read its `[geometry]`. Nothing is written when a fit is refused.
"""

from __future__ import annotations

import argparse
import json
from dataclasses import replace
from datetime import datetime, timezone
from pathlib import Path

from hostd.errors import HostdError


def register_rig(rig_sub: argparse._SubParsersAction) -> None:
    """`rig calibrate`, added to the `rig` group by hostd.commands.rig."""
    p = rig_sub.add_parser(
        "calibrate", help="fit the rig's geometry to a scan's refined poses and write a new geometry config",
        description="Fit the rig's geometry (arc zero, the arc pivot's offset from the table axis, arc backlash, "
                    "the turntable servo's gain, curve and backlash) to the poses of arcscan poses refine, by least "
                    "squares with a similarity for the refined poses' own frame. Prints each value with its "
                    "1-sigma uncertainty and writes a new TOML file whose [geometry] the next scans use (hostd's "
                    "[geometry], arcscan synth --geometry FILE). The table zero, the pivot's height and the arc "
                    "radius cannot be seen in images and stay as configured. Refuses, writing nothing, too few "
                    "registered views or coverage that leaves a parameter undetermined.")
    p.add_argument("folder", help="scan (dataset) folder with transforms.json and refined poses")
    p.add_argument("--poses", default=None, metavar="NAME",
                   help="refined poses file in the folder (default transforms_refined_principal.json where there is one, else transforms_refined.json)")
    p.add_argument("--out", default=None, metavar="FILE",
                   help="geometry config to write, a new .toml file (default FOLDER/geometry_calibrated.toml)")
    p.add_argument("--rig", default=None, metavar="ID",
                   help="the rig id the scan was taken on, where the scan records none (a synthesised scan); "
                        "hostd refuses a calibration of another rig")
    p.add_argument("--camera", default=None, metavar="FILE",
                   help="a camera calibration (arcscan camera calibrate output) whose lens the written [geometry.camera] "
                        "starts from (default: the scan's configured camera)")
    p.add_argument("--intrinsics-from", choices=("refine", "camera-file", "none"), default=None,
                   help="the lens to write: refine (the principal point, and the focal length where it was fitted with "
                        "the same distortion, of a refine that fitted them: the poses file's or "
                        "FOLDER/transforms_refined_principal.json), camera-file (--camera's lens as it is), none (the "
                        "scan's configured camera); default: refine when a refine there fitted the principal point, "
                        "else camera-file with --camera, else none. Implausible refined intrinsics are refused")
    p.add_argument("--json", action="store_true", help="print the fit as one JSON object")
    p.set_defaults(func=run_rig_calibrate)


def register(subparsers: argparse._SubParsersAction) -> None:
    camera = subparsers.add_parser("camera", help="the camera's calibration")
    sub = camera.add_subparsers(dest="camera_command", metavar="ACTION", required=True)
    p = sub.add_parser(
        "calibrate", help="intrinsics and distortion from photos of a ChArUco board",
        description="Detect a ChArUco board (OpenCV) in each photo and fit the camera's focal lengths, principal "
                    "point and distortion (k1 k2 p1 p2). Prints them with their uncertainty and the reprojection "
                    "error, and writes a new TOML file: the --geometry config (default: the default geometry) with "
                    "its [geometry.camera] replaced by the calibration. Photos without the board are refused by name.")
    p.add_argument("photos", nargs="+", help="photos of the board (PNG/JPEG), from several angles")
    p.add_argument("--squares", default="7x5", metavar="XxY", help="the board's squares across x down (default 7x5)")
    p.add_argument("--square-mm", type=float, default=30.0, help="square side in mm (default 30)")
    p.add_argument("--marker-mm", type=float, default=22.0, help="marker side in mm (default 22)")
    p.add_argument("--dictionary", default="DICT_5X5_100", help="ArUco dictionary (default DICT_5X5_100)")
    p.add_argument("--geometry", default=None, metavar="FILE",
                   help="geometry config whose [geometry] the result keeps (e.g. a rig calibrate output)")
    p.add_argument("--out", required=True, metavar="FILE", help="geometry config to write, a new .toml file")
    p.add_argument("--rig", default=None, metavar="ID",
                   help="the rig id the camera is on (default: the --geometry file's [calibration] rig); "
                        "hostd's [geometry] calibration = FILE needs it")
    p.add_argument("--json", action="store_true", help="print the fit as one JSON object")
    p.set_defaults(func=run_camera_calibrate)


def _header(what: str, source: str) -> str:
    now = datetime.now(timezone.utc).strftime("%Y-%m-%dT%H:%M:%SZ")
    return (f"arcscan {what} from {source}, {now}\n"
            "[geometry] is what the next scans read: hostd's [geometry] calibration = \"THIS FILE\", or\n"
            "arcscan synth --geometry THIS FILE; [calibration] records the fit.")


def run_rig_calibrate(args: argparse.Namespace) -> int:
    from hostd.calibration import (CALIBRATED, PARAMETERS, calibrate_lens, calibrate_scan, calibration_table,
                                   output_path, write_config)

    folder = Path(args.folder)
    out = output_path(args.out or folder / CALIBRATED)  # refuse at once, not after the fit
    cal, poses = calibrate_scan(folder, args.poses, args.rig)
    lens = calibrate_lens(folder, poses, cal.believed, args.intrinsics_from, args.camera, cal.report)
    geometry = replace(cal.geometry, camera=lens.camera)
    table = calibration_table(cal, str(folder), poses.name)  # refuses a scan without a rig id
    table["camera"] = lens.table()
    path = write_config(out, geometry, table, _header("rig calibrate", str(folder)))
    if args.json:
        print(json.dumps({"written": str(path), "values": cal.values, "sigma": cal.sigma, "held": cal.held,
                          "report": cal.report, "geometry": geometry.to_dict(), "camera": lens.table()}))
        return 0
    r = cal.report
    print(f"{path}: rig geometry fitted to {r['used']} of {r['views']} views ({poses.name}); residual "
          f"{r['residual']['centre_mm_median']:.3f} mm / {r['residual']['rotation_deg_median']:.3f} deg (median)")
    recal = r.get("recalibration")
    if recal:
        source = (cal.source or {}).get("path", "its geometry's servo response and backlash")
        print(f"on top of the scan's calibration ({source}): the arc zero and pivot fitted as the error left, the "
              f"servo and backlash as a whole; change: what this fit changed")
    print(f"{'parameter':<22}{'fitted':>12}{'+-':>10}" + (f"{'change':>12}" if recal else "") + "  unit")
    for name, unit, _ in PARAMETERS:
        if name in cal.held:
            continue
        change = f"{recal['change'][name]:>+12.4f}" if recal else ""
        print(f"{name:<22}{cal.values[name]:>+12.4f}{cal.sigma[name]:>10.4f}{change}  {unit}")
    for name, why in cal.held.items():
        print(f"{name:<22}{'held':>12}{'':>10}  {why}")
    print(f"camera ({lens.source}): {lens.note}")
    for name in ("fl_x", "fl_y", "cx", "cy"):
        sigma = f"{lens.sigma[name]:>10.4f}" if name in lens.sigma else f"{'-':>10}"
        print(f"{name:<22}{getattr(lens.camera, name):>12.3f}{sigma}  px")
    print(f"rig {cal.rig}: point hostd at it with [geometry] calibration = \"{path}\"; the backlash is applied "
          f"with each move's direction")
    return 0


def run_camera_calibrate(args: argparse.Namespace) -> int:
    from hostd.calibration import output_path, write_config
    from hostd.camera_calibration import Board, calibrate_photos
    from hostd.geometry import load_geometry

    out = output_path(args.out)
    try:
        nx, ny = (int(v) for v in args.squares.lower().split("x"))
    except ValueError:
        raise HostdError(f"--squares must be XxY (e.g. 7x5), got {args.squares!r}") from None
    board = Board(nx, ny, args.square_mm, args.marker_mm, args.dictionary)
    believed = load_geometry(args.geometry)
    prior = _calibration_record(args.geometry)
    result = calibrate_photos([Path(p) for p in args.photos], board)
    geometry = replace(believed, camera=result.intrinsics)
    table = result.table()
    # A rig calibration's record goes on (its rig id, what the rig was built to), so the file
    # stays one hostd can point at.
    rig = args.rig or prior.get("rig")
    if rig:
        table["rig"] = rig
    table["base_geometry"] = prior.get("base_geometry") or believed.to_dict()
    if prior:
        table["rig_calibration"] = {k: v for k, v in prior.items() if k not in ("rig", "base_geometry")}
    path = write_config(out, geometry, table, _header("camera calibrate", f"{len(args.photos)} photos"))
    if args.json:
        print(json.dumps({"written": str(path), **result.table()}))
        return 0
    cam, s = result.intrinsics, result.sigma
    print(f"{path}: camera {cam.width}x{cam.height} from {result.used} photos, {result.corners} corners, "
          f"reprojection error {result.rms_px:.3f} px (rms)")
    for name in ("fl_x", "fl_y", "cx", "cy", "k1", "k2", "p1", "p2"):
        print(f"{name:<6}{getattr(cam, name):>14.5f} +- {s[name]:.5f}")
    return 0


def _calibration_record(path: str | None) -> dict:
    """The `[calibration]` table of a geometry file (empty when it has none or no file is given)."""
    import tomllib

    if path is None:
        return {}
    try:
        table = tomllib.loads(Path(path).read_text()).get("calibration", {})
    except (OSError, tomllib.TOMLDecodeError):
        return {}  # load_geometry has already read it or said what is wrong
    return table if isinstance(table, dict) else {}
