"""Rig self-calibration: the rig's geometry fitted to a scan's refined poses (least squares), with
each value's uncertainty, written as a new geometry config for the next scans.

It never changes a scan or replaces a file, and it refuses (writing nothing) a scan whose views
cannot tell the parameters apart: too few views, or coverage that leaves one undetermined.

The model is the simulator's own (`geometry.TrueRig`): the configured geometry plus the errors
being fitted, replayed over the frames in capture order so backlash sees each axis's direction.
The refined poses live in a frame of their own (aligned onto the rig's by a similarity), so a
similarity is fitted with the parameters; what such a similarity can absorb cannot be seen in
images and is kept as configured: the table zero (a turn of the whole scene), the arc pivot's
height (a lift of it) and the arc radius (its scale; images set no length).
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

    @property
    def errors(self) -> RigErrors:
        v = self.values
        return RigErrors(arc_centre_mm=(v["arc_centre_x_mm"], v["arc_centre_y_mm"], 0.0), arc_zero_deg=v["arc_zero_deg"],
                         arc_backlash_deg=max(v["arc_backlash_deg"], 0.0), servo_gain=v["servo_gain"],
                         servo_curve_deg=v["servo_curve_deg"], servo_backlash_deg=max(v["servo_backlash_deg"], 0.0))

    @property
    def geometry(self) -> RigGeometry:
        """The configured geometry with the fit applied. The backlash is the whole lost motion
        (the model replays the scan without the believed geometry's own), so it replaces it; a
        pose applies it with the direction its axis came from (`camera_to_world`'s approach)."""
        g, v = self.believed, self.values
        if g.servo_gain or g.servo_curve_deg:
            raise CalibrationError("rig calibrate: the scan's geometry already has a servo response; "
                                   "fit from a scan taken with servo_gain = servo_curve_deg = 0")
        x, y, z = g.arc_centre_mm
        return replace(g, arc_zero_deg=g.arc_zero_deg + v["arc_zero_deg"],
                       arc_centre_mm=(x + v["arc_centre_x_mm"], y + v["arc_centre_y_mm"], z),
                       servo_gain=v["servo_gain"], servo_curve_deg=v["servo_curve_deg"],
                       arc_backlash_deg=max(v["arc_backlash_deg"], 0.0),
                       servo_backlash_deg=max(v["servo_backlash_deg"], 0.0), calibration=None)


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
    (default: each kind scaled by its own spread after a first pass)."""
    from scipy.optimize import least_squares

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
        s, rot, shift = _gauge(x[n_free:])
        model = _model(believed, p, angles)[used]
        centres = s * model[:, :3, 3] @ rot.T + shift
        d_pos = 1000.0 * (centres - target[:, :3, 3])
        rel = np.einsum("nji,jk,nkl->nil", target[:, :3, :3], rot, model[:, :3, :3])
        d_rot = _rotations(rel) * weight
        return np.concatenate([d_pos.ravel(), d_rot.ravel()])

    x0 = np.zeros(n_free + _GAUGE)
    x0[[k for k, n in enumerate(free_names) if n in _BACKLASH]] = 0.1  # off the bound, so it can move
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
        name = free_names[worst] if worst < n_free else "the frame's alignment"
        raise CalibrationError(f"rig calibrate: degenerate coverage: the views cannot tell {name} apart from the "
                               f"other parameters (condition {sv[0] / sv[-1]:.3g}); scan more arc and table angles")
    cov = np.linalg.inv(jn.T @ jn) / np.outer(scale_cols, scale_cols) * chi2
    values = {p[0]: 0.0 for p in PARAMETERS}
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
        "frame_scale": float(math.exp(fit.x[-1])),
    }
    log.info("rig calibrate: %d views, residual %.3f mm / %.3f deg", len(used),
             report["residual"]["centre_mm_median"], report["residual"]["rotation_deg_median"])
    return RigCalibration(believed, values, sigma, held, report)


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
        "note": "fitted: deltas against the scan's geometry, except the backlash (the whole lost motion, applied "
                "with each move's direction); base_geometry: what the rig was built to",
        "fitted": {k: v for k, v in cal.values.items() if k not in cal.held},
        "sigma": {k: v for k, v in cal.sigma.items() if k not in cal.held},
        "held": dict(cal.held),
        "base_geometry": cal.base or cal.believed.to_dict(),
    }


def calibrate_scan(folder: Path | str, poses: str | None = None, rig: str | None = None) -> tuple[RigCalibration, Path]:
    """Fit the rig to a scan's refined poses (`poses`, default transforms_refined.json; only
    the views it marks registered count). `rig`: the rig id, where the scan records none (a
    synthesised one); refused when it records another. Returns the fit and the poses file it used."""
    from hostd.dataset import DatasetError, load_dataset
    from hostd.geometry import GeometryError
    from hostd.poses_refine import REFINED

    folder = Path(folder)
    path = folder / (poses or REFINED)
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
    return cal, path
