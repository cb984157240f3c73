"""Rig self-calibration: the rig's geometry fitted to a scan's refined poses (least squares), with
each value's uncertainty, written as a new geometry config for the next scans.

It never changes a scan or replaces a file, and it refuses (writing nothing) a scan whose views
cannot tell the parameters apart: too few views, or coverage that leaves one undetermined.

The model is the simulator's own (`geometry.TrueRig`): the configured geometry plus the errors
being fitted, replayed over the frames in capture order so backlash sees each axis's direction.
The refined poses live in a frame of their own (aligned onto the rig's by a similarity), so a
similarity is fitted with the parameters; what such a similarity can absorb cannot be seen in
images and is kept as configured: the table zero (a turn of the whole scene), the arc pivot's
height (a lift of it) and the arc radius (its scale; images set no length). A turn of the camera
on its mount is fitted too: the rig cannot make it, and a refine that solved with a principal
point a few pixels off turns every camera by as much, so it moves that principal point to the one
the rig's poses need (`calibrate_lens`, the lens written with the rig).
"""

from __future__ import annotations

import logging
import math
from dataclasses import dataclass, field, replace
from pathlib import Path
from typing import Any

import numpy as np

from hostd.errors import HostdError
from hostd.geometry import RigErrors, RigGeometry, TrueRig

log = logging.getLogger(__name__)

CALIBRATED = "geometry_calibrated.toml"
MIN_VIEWS = 12
# The fitted parameters: (name, unit, what it is). Deltas against the configured geometry.
PARAMETERS = (
    ("arc_zero_deg", "deg", "arc angle at a reported 0, added to the configured zero"),
    ("arc_centre_x_mm", "mm", "arc pivot off the turntable axis, x (table axis error included)"),
    ("arc_centre_y_mm", "mm", "arc pivot off the turntable axis, y (table axis error included)"),
    ("arc_backlash_deg", "deg", "arc lost motion (the arc stops half of it short)"),
    ("servo_gain", "", "turntable servo travel error, fraction"),
    ("servo_curve_deg", "deg", "turntable servo bow across the travel"),
    ("servo_backlash_deg", "deg", "turntable servo lost motion"),
)
NOT_OBSERVABLE = {
    "table_zero_deg": "a turn of the whole scene about the table axis: images cannot see it",
    "arc_centre_z_mm": "a lift of the whole scene: images cannot see it",
    "arc_radius_mm": "the scene's scale: images set no length (a board of known size would)",
}
_GAUGE = 7  # rotation vector (3), translation in mm (3), log scale (1)
_MOUNT = 3  # the camera's turn on its mount, a rotation vector in the camera's frame (the poses' axes)
_BACKLASH = {"arc_backlash_deg": 0, "servo_backlash_deg": 1}


class CalibrationError(HostdError):
    """A calibration that could not be done; nothing was written."""


@dataclass
class RigCalibration:
    """The fit: each parameter's value and 1-sigma uncertainty (deltas against `believed`), the
    parameters held and why, the residuals, and the calibrated geometry."""

    believed: RigGeometry
    values: dict[str, float]
    sigma: dict[str, float]
    held: dict[str, str]
    report: dict[str, Any] = field(default_factory=dict)
    rig: str | None = None  # the rig id the scan was taken on (the calibration file records it)
    # The geometry the rig was built to, that its errors are against (the simulator holds it).
    base: dict[str, Any] | None = None
    source: dict[str, Any] | None = None  # the calibration the scan was taken with (path, sha256), if any
    # The fitted model's pose of every frame (camera-to-world, the mount turn included), in the
    # frame of the fit's targets: where the rig, as fitted, puts each view (fit_rig).
    poses: dict[str, np.ndarray] = field(default_factory=dict)

    @property
    def errors(self) -> RigErrors:
        v = self.values
        return RigErrors(arc_centre_mm=(v["arc_centre_x_mm"], v["arc_centre_y_mm"], 0.0), arc_zero_deg=v["arc_zero_deg"],
                         arc_backlash_deg=max(v["arc_backlash_deg"], 0.0), servo_gain=v["servo_gain"],
                         servo_curve_deg=v["servo_curve_deg"], servo_backlash_deg=max(v["servo_backlash_deg"], 0.0))

    @property
    def geometry(self) -> RigGeometry:
        """The configured geometry with the fit applied. The servo response and the backlash are
        the whole of them (the model replays the scan without the believed geometry's own), so
        they replace the believed ones; the arc zero and pivot are deltas on the believed. A pose
        applies the backlash with the direction its axis came from (`camera_to_world`'s approach)."""
        g, v = self.believed, self.values
        x, y, z = g.arc_centre_mm
        return replace(g, arc_zero_deg=g.arc_zero_deg + v["arc_zero_deg"],
                       arc_centre_mm=(x + v["arc_centre_x_mm"], y + v["arc_centre_y_mm"], z),
                       servo_gain=v["servo_gain"], servo_curve_deg=v["servo_curve_deg"],
                       arc_backlash_deg=max(v["arc_backlash_deg"], 0.0),
                       servo_backlash_deg=max(v["servo_backlash_deg"], 0.0), calibration=None)


def _rot(rotvec: np.ndarray) -> np.ndarray:
    from scipy.spatial.transform import Rotation

    return Rotation.from_rotvec(rotvec).as_matrix()


def unturned_principal_point(rotvec: Any, camera: Any) -> tuple[float, float]:
    """The principal point with which a camera posed without the mount turn `rotvec` (a rotation
    in the poses' camera axes: x right, y up, z back) images as `camera` posed with it: the
    turned camera's optical axis lands at its principal point, so the unturned camera's principal
    point is that less where it sees the axis (exact for the axis, first order across a narrow lens)."""
    axis = _rot(np.asarray(rotvec, dtype=np.float64)) @ np.array([0.0, 0.0, -1.0])
    x, y, z = axis[0], -axis[1], -axis[2]  # OpenCV axes: x right, y down, z forward
    return float(camera.cx - camera.fl_x * x / z), float(camera.cy - camera.fl_y * y / z)


# What a calibration replaces as a whole (the rest of PARAMETERS are deltas on the scan's geometry).
WHOLE = ("servo_gain", "servo_curve_deg", "arc_backlash_deg", "servo_backlash_deg")


def _unresponsive(believed: RigGeometry) -> RigGeometry:
    """`believed` without its servo response and backlash: what the fit's errors are applied to."""
    return replace(believed, servo_gain=0.0, servo_curve_deg=0.0, arc_backlash_deg=0.0, servo_backlash_deg=0.0,
                   calibration=None)


def previous_calibration(believed: RigGeometry) -> dict[str, float]:
    """What a scan's geometry already has of the fitted parameters (a scan taken with a calibrated
    geometry): its servo response and backlash; empty for an uncalibrated geometry. The arc zero
    and pivot of a calibration are already in the geometry, so they start at 0."""
    prev = {name: float(getattr(believed, name)) for name in WHOLE}
    return prev if any(prev.values()) else {}


def _model(believed: RigGeometry, p: np.ndarray, angles: list[tuple[float, float]]) -> np.ndarray:
    errors = RigErrors(arc_centre_mm=(p[1], p[2], 0.0), arc_zero_deg=p[0], arc_backlash_deg=max(p[3], 0.0),
                       servo_gain=p[4], servo_curve_deg=p[5], servo_backlash_deg=max(p[6], 0.0))
    rig = TrueRig(believed, errors)
    return np.stack([rig.pose(arc, table)[0] for arc, table in angles])


def _gauge(q: np.ndarray) -> tuple[float, np.ndarray, np.ndarray]:
    from scipy.spatial.transform import Rotation

    return math.exp(q[6]), Rotation.from_rotvec(q[:3]).as_matrix(), q[3:6] / 1000.0


def _capture_order(frames: list[Any]) -> list[Any]:
    if not all(isinstance(f.arcscan.get("index"), int) for f in frames):
        raise CalibrationError("rig calibrate: every frame needs its arcscan.index (the capture order backlash "
                               "depends on); this dataset was not written by arcscan")
    return sorted(frames, key=lambda f: f.arcscan["index"])


def _coverage(angles: list[tuple[float, float]]) -> None:
    arcs = {round(a, 3) for a, _ in angles}
    tables = {round(t, 3) for _, t in angles}
    if len(arcs) < 2 or len(tables) < 3:
        raise CalibrationError(
            f"rig calibrate: degenerate coverage: {len(arcs)} arc angle(s) and {len(tables)} table angle(s) among "
            f"the registered views; the fit needs at least 2 arc and 3 table angles (a scan over the sphere)")


def _reverses(values: list[float]) -> bool:
    """Whether an axis ever moves both ways (backlash shows only then), the first move counting as up."""
    seen = {1.0}
    for a, b in zip(values, values[1:]):
        if abs(b - a) > 1e-9:
            seen.add(1.0 if b > a else -1.0)
    return len(seen) == 2


def _rotations(rel: np.ndarray) -> np.ndarray:
    from scipy.spatial.transform import Rotation

    return Rotation.from_matrix(rel).as_rotvec()


def fit_rig(frames: list[Any], targets: dict[str, np.ndarray], believed: RigGeometry,
            rot_weight_mm: float | None = None) -> RigCalibration:
    """Fit the rig's parameters so that its poses for the frames' reported (arc, table), in capture
    order, match `targets` (camera-to-world, metres, by file path) up to a similarity.

    `frames` are a dataset's FrameRecords (all of them: backlash depends on every move), `targets`
    the refined poses of the registered ones. Rotation residuals count `rot_weight_mm` mm a radian
    (default: each kind scaled by its own spread after a first pass).

    A scan taken with a calibrated geometry (a servo response or backlash in `believed`) is fitted
    on top of it: the arc zero and pivot as what is left of their error, the servo response and
    backlash as a whole, starting from the calibration's; the report's `recalibration` gives the
    previous values and what the fit changed."""
    from scipy.optimize import least_squares

    previous = previous_calibration(believed)
    model_geometry = _unresponsive(believed)
    frames = _capture_order(frames)
    angles = [(float(f.arcscan["arc"]), float(f.arcscan["table"])) for f in frames]
    used = [i for i, f in enumerate(frames) if f.file_path in targets]
    _coverage([angles[i] for i in used])
    if len(used) < MIN_VIEWS:
        raise CalibrationError(f"rig calibrate: {len(used)} registered views; at least {MIN_VIEWS} are needed")
    held: dict[str, str] = dict(NOT_OBSERVABLE)
    free = np.ones(len(PARAMETERS), dtype=bool)
    for name, axis in _BACKLASH.items():
        if not _reverses([a[axis] for a in angles]):
            free[[p[0] for p in PARAMETERS].index(name)] = False
            held[name] = "the axis never reverses in this scan, so its backlash is a constant offset"
    target = np.stack([np.asarray(targets[frames[i].file_path], dtype=np.float64) for i in used])
    full = np.zeros(len(PARAMETERS))
    n_free = int(free.sum())
    lower = np.full(n_free + _GAUGE, -np.inf)
    upper = np.full(n_free + _GAUGE, np.inf)
    free_names = [p[0] for p, f in zip(PARAMETERS, free) if f]
    for k, name in enumerate(free_names):
        if name in _BACKLASH:
            lower[k] = 0.0
        if name == "servo_gain":
            lower[k], upper[k] = -0.4, 0.4

    # The model replays every frame (backlash needs each move); the residuals compare the registered.
    def fun(x: np.ndarray) -> np.ndarray:
        p = full.copy()
        p[free] = x[:n_free]
        s, rot, shift = _gauge(x[n_free:n_free + _GAUGE])
        model = _model(model_geometry, p, angles)[used]
        centres = s * model[:, :3, 3] @ rot.T + shift
        d_pos = 1000.0 * (centres - target[:, :3, 3])
        mount = _rot(x[n_free + _GAUGE:])
        rel = np.einsum("nji,jk,nkl,lm->nim", target[:, :3, :3], rot, model[:, :3, :3], mount)
        d_rot = _rotations(rel) * weight
        return np.concatenate([d_pos.ravel(), d_rot.ravel()])

    lower, upper = np.append(lower, [-np.inf] * _MOUNT), np.append(upper, [np.inf] * _MOUNT)
    x0 = np.zeros(n_free + _GAUGE + _MOUNT)
    x0[[k for k, n in enumerate(free_names) if n in _BACKLASH]] = 0.1  # off the bound, so it can move
    for k, name in enumerate(free_names):  # a recalibration starts where the calibration left the rig
        if previous.get(name):
            x0[k] = previous[name]
    for name in WHOLE:  # an axis that never reverses keeps the backlash it had
        if name not in free_names:
            full[[p[0] for p in PARAMETERS].index(name)] = previous.get(name, 0.0)
    weight = 100.0 if rot_weight_mm is None else float(rot_weight_mm)
    fit = least_squares(fun, x0, bounds=(lower, upper), x_scale="jac", method="trf")
    m = len(used) * 3
    if rot_weight_mm is None:
        # Weight each kind by its own spread, so the uncertainties mean what they say.
        pos_rms = float(np.sqrt(np.mean(fit.fun[:m] ** 2)))
        rot_rms = float(np.sqrt(np.mean((fit.fun[m:] / weight) ** 2)))
        weight = pos_rms / max(rot_rms, 1e-9) if pos_rms > 1e-9 else 100.0
        fit = least_squares(fun, fit.x, bounds=(lower, upper), x_scale="jac", method="trf")
    jac = fit.jac
    dof = max(len(fit.fun) - len(fit.x), 1)
    chi2 = float(fit.fun @ fit.fun) / dof
    scale_cols = np.linalg.norm(jac, axis=0)
    if np.any(scale_cols == 0):
        bad = [free_names[k] if k < n_free else "the frame" for k in np.flatnonzero(scale_cols == 0)]
        raise CalibrationError(f"rig calibrate: degenerate coverage: the views do not constrain {bad[0]}")
    jn = jac / scale_cols
    _, sv, vt = np.linalg.svd(jn, full_matrices=False)
    if sv[-1] < 1e-6 * sv[0]:
        worst = int(np.argmax(np.abs(vt[-1])))
        name = free_names[worst] if worst < n_free else "the frame's alignment" if worst < n_free + _GAUGE \
            else "the camera's mount"
        raise CalibrationError(f"rig calibrate: degenerate coverage: the views cannot tell {name} apart from the "
                               f"other parameters (condition {sv[0] / sv[-1]:.3g}); scan more arc and table angles")
    cov = np.linalg.inv(jn.T @ jn) / np.outer(scale_cols, scale_cols) * chi2
    values = {p[0]: float(full[k]) for k, p in enumerate(PARAMETERS)}
    sigma = {p[0]: 0.0 for p in PARAMETERS}
    for k, name in enumerate(free_names):
        values[name] = float(fit.x[k])
        sigma[name] = float(math.sqrt(max(cov[k, k], 0.0)))
    m_res = fit.fun[:m].reshape(-1, 3)
    r_res = (fit.fun[m:] / weight).reshape(-1, 3)
    report = {
        "views": len(frames), "used": len(used), "cost": float(fit.cost), "status": fit.message,
        "residual": {"centre_mm_median": float(np.median(np.linalg.norm(m_res, axis=1))),
                     "rotation_deg_median": float(np.degrees(np.median(np.linalg.norm(r_res, axis=1))))},
        "rotation_weight_mm_per_rad": weight,
        "frame_scale": float(math.exp(fit.x[n_free + _GAUGE - 1])),
        # The refined rotations' turn in the camera's own frame that the rig cannot make: a tilted
        # mount, or the principal point the refine solved with being off (`unturned_principal_point`).
        "camera_mount_rotvec": [float(v) for v in fit.x[n_free + _GAUGE:]],
        "camera_mount_sigma": [float(math.sqrt(max(cov[k, k], 0.0))) for k in range(n_free + _GAUGE, len(fit.x))],
    }
    if previous:
        report["recalibration"] = {
            "previous": previous,
            # What the fit changed: the arc zero and pivot's remaining error, the servo's and the
            # backlash's change against the calibration's.
            "change": {name: values[name] - previous.get(name, 0.0) for name in free_names},
        }
    log.info("rig calibrate: %d views, residual %.3f mm / %.3f deg", len(used),
             report["residual"]["centre_mm_median"], report["residual"]["rotation_deg_median"])
    p = full.copy()
    p[free] = fit.x[:n_free]
    s, rot, shift = _gauge(fit.x[n_free:n_free + _GAUGE])
    mount = _rot(fit.x[n_free + _GAUGE:])
    poses = {}
    for frame, pose in zip(frames, _model(model_geometry, p, angles)):
        c2w = np.eye(4)
        c2w[:3, :3] = rot @ pose[:3, :3] @ mount
        c2w[:3, 3] = s * rot @ pose[:3, 3] + shift
        poses[frame.file_path] = c2w
    return RigCalibration(believed, values, sigma, held, report, poses=poses)


def _toml_value(value: Any) -> str:
    if isinstance(value, bool):
        return "true" if value else "false"
    if isinstance(value, (int, np.integer)):
        return str(int(value))
    if isinstance(value, (float, np.floating)):
        if not math.isfinite(value):
            raise CalibrationError(f"rig calibrate: cannot write a non-finite value {value!r}")
        return repr(float(value))
    if isinstance(value, str):
        return '"' + value.replace("\\", "\\\\").replace('"', '\\"') + '"'
    if isinstance(value, (list, tuple)):
        return "[" + ", ".join(_toml_value(v) for v in value) + "]"
    raise CalibrationError(f"rig calibrate: cannot write {value!r} to TOML")


def _toml_key(key: str) -> str:
    return key if key and all(c.isalnum() or c in "_-" for c in key) and key.isascii() else _toml_value(key)


def to_toml(tables: dict[str, dict[str, Any]], header: str = "") -> str:
    """TOML for nested tables of scalars and lists (what a geometry config holds)."""
    out = [f"# {line}" if line else "#" for line in header.splitlines()]

    def emit(name: str, table: dict[str, Any]) -> None:
        out.append(f"\n[{name}]")
        subs = {k: v for k, v in table.items() if isinstance(v, dict)}
        out.extend(f"{_toml_key(k)} = {_toml_value(v)}" for k, v in table.items() if k not in subs)
        for k, v in subs.items():
            emit(f"{name}.{_toml_key(k)}", v)

    for name, table in tables.items():
        emit(name, table)
    return "\n".join(out).lstrip("\n") + "\n"


def output_path(out: Path | str) -> Path:
    """Where a calibration goes: a new .toml file (never replaced), or CalibrationError."""
    out = Path(out)
    if out.suffix != ".toml":
        raise CalibrationError(f"{out}: a calibration is written as a .toml file")
    if out.exists():
        raise CalibrationError(f"{out}: already exists; calibration never replaces a file (remove it or give another --out)")
    if not out.parent.is_dir():
        raise CalibrationError(f"{out.parent}: no such folder for the calibration")
    return out


def write_config(out: Path | str, geometry: RigGeometry, calibration: dict[str, Any], header: str) -> Path:
    """A new geometry config: `[geometry]` as the next scans read it (hostd's `[geometry]`,
    `arcscan synth --geometry FILE`) and `[calibration]` with what was fitted and how well."""
    from hostd.atomic import atomic_write_text
    from hostd.geometry import GeometryError, load_geometry

    out = output_path(out)
    text = to_toml({"geometry": geometry.to_dict(), "calibration": calibration}, header)
    atomic_write_text(out, text)
    try:
        if load_geometry(out) != geometry:
            raise CalibrationError(f"{out}: the written geometry does not read back equal")
    except (GeometryError, CalibrationError):
        out.unlink()
        raise
    return out


def calibration_table(cal: RigCalibration, scan: str, poses: str) -> dict[str, Any]:
    """The `[calibration]` table: source, fitted deltas and their 1-sigma, what was held, backlash."""
    if not cal.rig:
        raise CalibrationError(f"rig calibrate: {scan} records no rig id (arcscan.rig); give the rig it was "
                               f"taken on with --rig ID (hostd refuses a calibration of another rig)")
    return {
        "rig": cal.rig, "scan": scan, "poses": poses, "views": cal.report["views"], "views_used": cal.report["used"],
        "residual_centre_mm": cal.report["residual"]["centre_mm_median"],
        "residual_rotation_deg": cal.report["residual"]["rotation_deg_median"],
        "note": "fitted: deltas against the scan's geometry, except the servo response and the backlash (the whole "
                "of them; the backlash is applied with each move's direction); base_geometry: what the rig was "
                "built to",
        "fitted": {k: v for k, v in cal.values.items() if k not in cal.held},
        "sigma": {k: v for k, v in cal.sigma.items() if k not in cal.held},
        "held": dict(cal.held),
        "base_geometry": cal.base or cal.believed.to_dict(),
        **({"recalibration": {**cal.report["recalibration"], **({"calibration": cal.source} if cal.source else {})}}
           if "recalibration" in cal.report else {}),
    }


def calibrate_scan(folder: Path | str, poses: str | None = None, rig: str | None = None) -> tuple[RigCalibration, Path]:
    """Fit the rig to a scan's refined poses (`poses`, default transforms_refined_principal.json
    where there is one, else transforms_refined.json; only
    the views it marks registered count). `rig`: the rig id, where the scan records none (a
    synthesised one); refused when it records another. Returns the fit and the poses file it used."""
    from hostd.dataset import DatasetError, load_dataset
    from hostd.geometry import GeometryError
    from hostd.poses_refine import REFINED

    folder = Path(folder)
    if poses is None:  # a refine that fitted the principal point is the better one
        poses = REFINED_PRINCIPAL if (folder / REFINED_PRINCIPAL).is_file() else REFINED
    path = folder / poses
    if path.parent != folder:
        raise CalibrationError(f"{path}: give a poses file name inside the dataset folder {folder}")
    if folder.is_dir() and not path.is_file():
        raise CalibrationError(f"{path}: no refined poses (run arcscan poses refine first)")
    try:
        dataset = load_dataset(folder, check_images=False)
        refined = load_dataset(folder, check_images=False, name=path.name)
    except DatasetError as exc:
        raise CalibrationError(str(exc)) from None
    method = refined.meta.get("refine", {}).get("method")
    if method == "rig":
        raise CalibrationError(f"{path}: these are the kinematic poses (poses refine --method rig); "
                               f"calibration needs poses refined from the images")
    if "geometry" not in dataset.meta:
        raise CalibrationError(f"{folder}: transforms.json records no rig geometry (arcscan.geometry)")
    try:
        believed = RigGeometry.from_dict(dataset.meta["geometry"])
    except GeometryError as exc:
        raise CalibrationError(f"{folder}: arcscan.geometry: {exc}") from None
    recorded = dataset.meta.get("rig")
    source_kind = dataset.meta.get("source")
    if recorded is None and isinstance(source_kind, dict) and source_kind.get("kind") == "synth":
        recorded = "sim"  # `arcscan synth` renders the simulated rig, hostd's default rig id
    if rig and recorded and rig != recorded:
        raise CalibrationError(f"{folder}: the scan was taken on rig {recorded!r}, not {rig!r} (--rig)")
    source = dataset.meta.get("calibration")
    base = source.get("base") if isinstance(source, dict) else None
    targets = {f.file_path: f.transform_matrix for f in refined.frames
               if f.arcscan.get("refine", {}).get("registered", True)}
    cal = fit_rig(dataset.frames, targets, believed)
    cal.rig, cal.base = rig or recorded, base if isinstance(base, dict) else None
    if isinstance(source, dict):
        cal.source = {k: source[k] for k in ("path", "sha256") if k in source}
    return cal, path


# The camera's lens in a rig calibration: where the written [geometry.camera] comes from.
INTRINSICS_FROM = ("refine", "camera-file", "none")
# `arcscan poses refine --intrinsics principal --out` this: a refine that fitted the principal point.
REFINED_PRINCIPAL = "transforms_refined_principal.json"
PLAUSIBLE_PRINCIPAL = 0.10  # a fitted principal point further off the image centre (share of its size) is refused
PLAUSIBLE_FOCAL = 0.10  # a fitted focal length further off the configured (share) is refused
_LENS_KEYS = ("fl_x", "fl_y", "cx", "cy", "k1", "k2", "p1", "p2")
_DISTORTION = ("k1", "k2", "p1", "p2")


@dataclass
class LensCalibration:
    """The lens a rig calibration writes: `camera` (at the configured camera's size), where it came
    from (`source` one of INTRINSICS_FROM, `files`), the values taken from a refine and every
    value's 1-sigma where its source gave one, and a note saying what was kept and why."""

    camera: Any
    source: str
    files: list[str]
    from_refine: dict[str, float]
    sigma: dict[str, float]
    note: str

    def table(self) -> dict[str, Any]:
        """The `[calibration.camera]` table."""
        out: dict[str, Any] = {"source": self.source, "files": list(self.files), "note": self.note}
        out.update({k: float(getattr(self.camera, k)) for k in _LENS_KEYS})
        out["from_refine"] = sorted(self.from_refine)
        out["sigma"] = dict(self.sigma)
        return out


def refined_intrinsics(folder: Path | str, poses: Path | str) -> tuple[Path, dict[str, Any]] | None:
    """The intrinsics a refine fitted, as (file, its JSON document): the poses file's (the refine
    whose rotations the rig fit used, so that its camera turn moves them), else the folder's
    REFINED_PRINCIPAL's; None when neither fitted any."""
    import json

    for path in dict.fromkeys((Path(poses), Path(folder) / REFINED_PRINCIPAL)):
        if not path.is_file():
            continue
        try:
            doc = json.loads(path.read_text())
        except (OSError, ValueError) as exc:
            raise CalibrationError(f"{path}: cannot read the refine's intrinsics ({exc})") from None
        block = doc.get("arcscan", {}).get("refine", {}).get("intrinsics") if isinstance(doc, dict) else None
        after = block.get("after") if isinstance(block, dict) else None
        if isinstance(after, dict) and after:
            return path, doc
    return None


def check_refined_intrinsics(path: Path, doc: dict[str, Any], configured: Any) -> dict[str, float]:
    """The refine's fitted intrinsics (`arcscan.refine.intrinsics.after`), at its images' size, or
    CalibrationError naming the file and field when one is not a plausible lens for the configured
    camera: a principal point more than PLAUSIBLE_PRINCIPAL of the image off its centre, a focal
    length more than PLAUSIBLE_FOCAL off the configured one."""
    field_ = "arcscan.refine.intrinsics.after"
    after = doc["arcscan"]["refine"]["intrinsics"]["after"]
    try:
        w, h = int(doc["w"]), int(doc["h"])
    except (KeyError, TypeError, ValueError):
        raise CalibrationError(f"{path}: no image size (w, h) for the refine's intrinsics") from None
    values: dict[str, float] = {}
    for key, v in after.items():
        if key not in ("fl_x", "fl_y", "cx", "cy", "k1"):
            raise CalibrationError(f"{path}: {field_}.{key}: not an intrinsic a refine fits (fl_x fl_y cx cy k1)")
        if isinstance(v, bool) or not isinstance(v, (int, float)) or not math.isfinite(v):
            raise CalibrationError(f"{path}: {field_}.{key} must be a finite number, got {v!r}")
        values[key] = float(v)
    for key, extent in (("cx", w), ("cy", h)):
        if key in values:
            _check_principal(path, f"{field_}.{key}", values[key], extent)
    expected = configured.scaled(w, h)
    for key in ("fl_x", "fl_y"):
        if key in values and abs(values[key] / getattr(expected, key) - 1.0) > PLAUSIBLE_FOCAL:
            raise CalibrationError(
                f"{path}: {field_}.{key} = {values[key]:.2f} px is {values[key] / getattr(expected, key) - 1.0:+.1%} "
                f"off the configured {getattr(expected, key):.2f} px, more than {PLAUSIBLE_FOCAL:.0%}: not this "
                f"camera's focal length; refusing (--intrinsics-from camera-file or none to keep another)")
    return values


def _check_principal(path: Path, what: str, value: float, extent: int) -> None:
    """CalibrationError unless `value` (px) lies within PLAUSIBLE_PRINCIPAL of an image side of
    `extent` px from its centre: a principal point further off is not this camera's."""
    off = abs(value - 0.5 * extent)
    if off > PLAUSIBLE_PRINCIPAL * extent:
        raise CalibrationError(
            f"{path}: {what} = {value:.2f} px is {off:.1f} px off the image centre {0.5 * extent:g}, more than "
            f"{PLAUSIBLE_PRINCIPAL:.0%} of the image ({extent} px): not this camera's principal point; refusing "
            f"(--intrinsics-from camera-file or none to keep another)")


def _camera_file_sigma(path: Path) -> dict[str, float]:
    import tomllib

    try:
        table = tomllib.loads(path.read_text()).get("calibration", {})
    except (OSError, tomllib.TOMLDecodeError):
        return {}
    sigma = table.get("sigma", {}) if isinstance(table, dict) else {}
    return {k: float(v) for k, v in sigma.items() if k in _LENS_KEYS and isinstance(v, (int, float))} \
        if isinstance(sigma, dict) else {}


def calibrate_lens(folder: Path | str, poses: Path | str, believed: RigGeometry, source: str | None = None,
                   camera_file: Path | str | None = None, fit: dict[str, Any] | None = None) -> LensCalibration:
    """The lens for a rig calibration of the scan in `folder` (refined poses `poses`).

    `camera_file`: a geometry config with a camera calibration (`arcscan camera calibrate`), the
    lens the refine's values go onto (else the scan's configured camera). `source`: "refine" the
    refine's principal point (and focal length, where it fitted it with the same distortion),
    "camera-file" the camera file's lens as it is, "none" the scan's configured camera; None (the
    default) the refine's when it fitted a principal point, else the camera file's, else none.

    `fit`: the rig fit's report; its camera mount turn (`fit_rig`) moves the refine's principal
    point to the one the rig's unturned poses need (`unturned_principal_point`): a refine trades
    its principal point against a turn of every camera, which the rig cannot make."""
    from hostd.geometry import GeometryError, load_geometry

    if source is not None and source not in INTRINSICS_FROM:
        raise CalibrationError(f"rig calibrate: --intrinsics-from must be one of {', '.join(INTRINSICS_FROM)}, "
                               f"got {source!r}")
    configured = believed.camera
    base, base_sigma, files = configured, {}, []
    if camera_file is not None:
        camera_file = Path(camera_file)
        try:
            own = load_geometry(camera_file).camera
        except GeometryError as exc:
            raise CalibrationError(f"{camera_file}: {exc}") from None
        base = own.scaled(configured.width, configured.height)
        per = {"fl_x": base.width / own.width, "cx": base.width / own.width, "fl_y": base.height / own.height,
               "cy": base.height / own.height}
        base_sigma = {k: v * per.get(k, 1.0) for k, v in _camera_file_sigma(camera_file).items()}
        files.append(str(camera_file))
    refined = refined_intrinsics(folder, poses)
    if source is None:
        has_pp = refined is not None and {"cx", "cy"} <= set(refined[1]["arcscan"]["refine"]["intrinsics"]["after"])
        source = "refine" if has_pp else "camera-file" if camera_file is not None else "none"
    if source == "none":
        return LensCalibration(configured, "none", [], {}, {}, "the scan's configured camera, unchanged")
    if source == "camera-file":
        if camera_file is None:
            raise CalibrationError("rig calibrate: --intrinsics-from camera-file needs --camera FILE "
                                   "(an arcscan camera calibrate output)")
        return LensCalibration(base, "camera-file", files, {}, base_sigma, f"the lens of {camera_file} as it is")
    if refined is None:
        raise CalibrationError(f"{poses}: the refine fitted no intrinsics (arcscan.refine.intrinsics), nor is there a "
                               f"{Path(folder) / REFINED_PRINCIPAL}; run arcscan poses refine --intrinsics principal "
                               f"--out {REFINED_PRINCIPAL}")
    path, doc = refined
    values = check_refined_intrinsics(path, doc, configured)
    sx, sy = configured.width / int(doc["w"]), configured.height / int(doc["h"])
    raw_sigma = doc["arcscan"]["refine"]["intrinsics"].get("sigma", {})
    scale = {"fl_x": sx, "cx": sx, "fl_y": sy, "cy": sy, "k1": 1.0}
    taken = {k: v * scale[k] for k, v in values.items()}
    # The refine fitted its focal length with the distortion its images' transforms.json gave (and
    # k1 where it fitted that too, poses refine --distortion k1); on another lens's distortion that
    # focal length is not this lens's, so the base's stays, and so does the base's k1.
    same_distortion = all(abs(float(doc.get(k, 0.0)) - getattr(base, k)) <= 1e-9 for k in _DISTORTION
                          if k not in taken)
    kept = []
    if not same_distortion:
        kept = [k for k in ("fl_x", "fl_y", "k1") if k in taken]
        for k in kept:
            taken.pop(k)
    sigma = {k: v for k, v in base_sigma.items() if k not in taken}
    sigma.update({k: float(raw_sigma[k]) * scale[k] for k in taken if isinstance(raw_sigma.get(k), (int, float))})
    note = f"{', '.join(sorted(taken)) or 'the principal point it solved with'} from the refine {path}"
    if fit and "camera_mount_rotvec" in fit and path == Path(poses):
        # The pose file's principal point is what its rotations were solved with.
        solved = replace(configured, **{k: v * scale[k] for k, v in values.items()})
        cx, cy = unturned_principal_point(fit["camera_mount_rotvec"], solved)
        for key, v, extent in (("cx", cx, configured.width), ("cy", cy, configured.height)):
            _check_principal(path, f"{key} with the rig fit's camera mount turn", v, extent)
        mount_sigma = fit.get("camera_mount_sigma", [0.0, 0.0, 0.0])
        note += (f", moved by the rig fit's camera mount turn ({', '.join(f'{math.degrees(v):+.4f}' for v in fit['camera_mount_rotvec'])} "
                 f"deg) from {taken.get('cx', configured.cx):.2f}, {taken.get('cy', configured.cy):.2f}")
        taken.update(cx=cx, cy=cy)
        # The turn's uncertainty is the moved point's: the refine's own point and turn trade.
        sigma.update(cx=solved.fl_x * float(mount_sigma[1]), cy=solved.fl_y * float(mount_sigma[0]))
    elif fit and "camera_mount_rotvec" in fit:
        note += f" (not moved by the rig fit's camera mount turn: the fit used other poses, {Path(poses).name})"
    camera = replace(base, **taken)
    if kept:
        note += (f"; the focal length kept from {camera_file or 'the configured camera'}: the refine fitted it with "
                 f"other distortion "
                 f"({', '.join(f'{k} {float(doc.get(k, 0.0)):g}' for k in _DISTORTION)})")
    files.insert(0, str(path))
    return LensCalibration(camera, "refine", files, taken, sigma, note)
