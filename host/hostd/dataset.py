"""Scan datasets on disk: nerfstudio / instant-ngp `transforms.json` with PNG images, written
frame by frame (resumable) and read back with a validator that names the file and the problem.

Every file goes through hostd.atomic (images first, transforms.json last), so a crash leaves
the previous consistent dataset; it never overwrites a folder that is not a partial dataset.

Layout of a dataset folder::

    transforms.json      intrinsics, frames, split lists, the `arcscan` block
    images/frame_00000.png ...
    masks/frame_00000.png ...    alpha (255 = object), when the camera provides one
    transforms_true.json the true intrinsics and poses of a simulated imperfect rig
                         (evaluation only; trainers read transforms.json)

`transform_matrix` is camera-to-world in the OpenGL convention, in metres, world origin at the
turntable centre (see hostd.geometry). Held-out views are marked `"holdout": true` in their
frame's `arcscan` block and listed in `test_filenames` (and `val_filenames`, which nerfstudio
evaluates during training); the others are in `train_filenames`. The alpha is recorded as
`arcscan.alpha_path`, not nerfstudio's `mask_path`, because nerfstudio would then drop every
background pixel from its loss, which is not what a white-room scan wants.
"""

from __future__ import annotations

import contextlib
import hashlib
import json
import logging
import math
import time
import warnings
from dataclasses import dataclass, field
from datetime import datetime, timezone
from pathlib import Path
from typing import Any, Iterator

import numpy as np

from hostd.atomic import atomic_write_bytes, atomic_write_json
from hostd.errors import HostdError
from hostd.geometry import GeometryError, Intrinsics

log = logging.getLogger(__name__)

TRANSFORMS = "transforms.json"
TRUE_TRANSFORMS = "transforms_true.json"  # a simulated rig's truth, for evaluation only
FORMAT_VERSION = 1
CAMERA_MODELS = ("OPENCV", "PINHOLE")
IMAGE_DIR, MASK_DIR = "images", "masks"
RIGID_TOL = 1e-4
# Bounds on what a dataset on disk may make a reader allocate (a hostile or damaged folder must
# fail with a message, not exhaust memory). 5000 views (the planner's maximum) take about 6 MB
# of transforms.json; 100 megapixels cover the largest full-frame sensors (61 Mpx) and decode
# to 300 MB of RGB, which is the most one image may cost.
MAX_JSON_BYTES = 32 * 1024 * 1024
MAX_IMAGE_PIXELS = 100_000_000
# Keys of a frame's arcscan block that the writer sets itself; callers' extras may not replace them.
RECORDED_KEYS = frozenset({"index", "arc", "table", "arc_cmd", "table_cmd", "captured_at", "holdout", "sha256",
                           "alpha_path", "alpha_sha256"})


class DatasetError(HostdError):
    """A dataset that cannot be read or written; the message starts with the file at fault."""


@dataclass
class FrameRecord:
    """One frame as stored: its JSON entry (`entry`) and the parsed pose."""

    file_path: str
    transform_matrix: np.ndarray
    holdout: bool
    entry: dict[str, Any]

    @property
    def arcscan(self) -> dict[str, Any]:
        return self.entry.get("arcscan", {})


@dataclass
class Dataset:
    """A dataset read back and checked: intrinsics, frames in file order, the `arcscan` block."""

    folder: Path
    intrinsics: Intrinsics
    camera_model: str
    frames: list[FrameRecord]
    meta: dict[str, Any] = field(default_factory=dict)

    @property
    def complete(self) -> bool:
        return bool(self.meta.get("complete", False))

    def summary(self) -> str:
        """A few lines for people: counts, camera, pose extent."""
        cam = self.intrinsics
        held = sum(f.holdout for f in self.frames)
        dist = [float(np.linalg.norm(f.transform_matrix[:3, 3])) for f in self.frames]
        lines = [
            f"{self.folder}: {len(self.frames)} frames ({len(self.frames) - held} train, {held} held out), "
            f"{'complete' if self.complete else 'partial'}",
            f"camera {self.camera_model} {cam.width}x{cam.height}, fl {cam.fl_x:.2f}/{cam.fl_y:.2f} px, "
            f"c ({cam.cx:.1f}, {cam.cy:.1f}), hfov {cam.hfov_deg:.1f} deg, "
            f"k {cam.k1:g} {cam.k2:g} p {cam.p1:g} {cam.p2:g}",
        ]
        if dist:
            lines.append(f"cameras {min(dist):.3f}-{max(dist):.3f} {self.meta.get('units', 'units')} from the origin")
        return "\n".join(lines)


def encode_png(image: np.ndarray) -> bytes:
    """PNG bytes of an HxW (grey) or HxWx3 (RGB) uint8 array."""
    import cv2

    img = image if image.ndim == 2 else cv2.cvtColor(image, cv2.COLOR_RGB2BGR)
    ok, buf = cv2.imencode(".png", img, [cv2.IMWRITE_PNG_COMPRESSION, 3])
    if not ok:
        raise DatasetError("could not encode a PNG image")
    return buf.tobytes()


def sha256_file(path: Path) -> str:
    """Hex sha256 of a file, read a megabyte at a time (an ONNX graph need not sit in memory)."""
    h = hashlib.sha256()
    with open(path, "rb") as f:
        while chunk := f.read(1 << 20):
            h.update(chunk)
    return h.hexdigest()


def _utc_now() -> str:
    return datetime.now(timezone.utc).isoformat(timespec="milliseconds").replace("+00:00", "Z")


def _timestamp(value: datetime | float | str | None) -> str:
    if value is None:
        return _utc_now()
    if isinstance(value, str):
        return value
    if isinstance(value, (int, float)):
        value = datetime.fromtimestamp(float(value), timezone.utc)
    return value.astimezone(timezone.utc).isoformat(timespec="milliseconds").replace("+00:00", "Z")


def _intrinsics_json(cam: Intrinsics) -> dict[str, Any]:
    return {"camera_model": "OPENCV", "fl_x": cam.fl_x, "fl_y": cam.fl_y, "cx": cam.cx, "cy": cam.cy,
            "w": cam.width, "h": cam.height, "k1": cam.k1, "k2": cam.k2, "p1": cam.p1, "p2": cam.p2}


def _check_pose(c2w: Any, where: str) -> np.ndarray:
    try:
        m = np.asarray(c2w, dtype=np.float64)
    except (TypeError, ValueError):
        raise DatasetError(f"{where}: transform_matrix is not a numeric matrix") from None
    if m.shape != (4, 4):
        raise DatasetError(f"{where}: transform_matrix must be 4x4, got shape {m.shape}")
    if not np.isfinite(m).all():
        raise DatasetError(f"{where}: transform_matrix has a non-finite value (NaN or infinity)")
    if np.abs(m[3] - [0, 0, 0, 1]).max() > RIGID_TOL or np.abs(m[:3, :3] @ m[:3, :3].T - np.eye(3)).max() > RIGID_TOL \
            or np.linalg.det(m[:3, :3]) < 0:
        raise DatasetError(f"{where}: transform_matrix is not a rigid camera-to-world transform")
    return m


class DatasetWriter:
    """Writes a dataset frame by frame; `transforms.json` is rewritten after every frame.

    `DatasetWriter.open(folder, intrinsics)` starts a new dataset in a missing or empty folder,
    or resumes a partial one (kept: the frames whose image still matches its recorded sha256;
    the next frame number continues after the highest one ever recorded). It refuses a complete
    dataset, a dataset with other intrinsics and any folder that holds something else.
    """

    def __init__(self, folder: Path, intrinsics: Intrinsics, frames: list[dict[str, Any]],
                 meta: dict[str, Any], next_index: int, truth: "Truth | None" = None) -> None:
        self.folder = folder
        self.intrinsics = intrinsics
        self._frames = frames
        self.meta = meta
        self._next = next_index
        self.truth = truth

    @classmethod
    def open(cls, folder: Path | str, intrinsics: Intrinsics, meta: dict[str, Any] | None = None,
             truth: "Truth | None" = None) -> "DatasetWriter":
        """`truth` (a simulated imperfect rig's true intrinsics and record, no frames yet) makes
        the dataset keep transforms_true.json beside transforms.json."""
        folder = Path(folder)
        if folder.exists() and not folder.is_dir():
            raise DatasetError(f"{folder}: exists and is not a folder; nothing was written")
        if (folder / TRANSFORMS).exists():
            return cls._resume(folder, intrinsics, meta or {}, truth)
        # Leftover temp files of an interrupted first write (hostd.atomic's ".name.*.tmp") are not content.
        if folder.exists() and any(not (p.name.startswith(".") and p.name.endswith(".tmp")) for p in folder.iterdir()):
            raise DatasetError(f"{folder}: folder is not empty and holds no dataset; choose an empty or new folder "
                               f"(nothing was overwritten)")
        now = _utc_now()
        writer = cls(folder, intrinsics, [], {"format": FORMAT_VERSION, "units": "metres", "complete": False,
                                              "created_at": now, **(meta or {})}, 0,
                     None if truth is None else Truth(truth.intrinsics, dict(truth.meta), []))
        writer.flush()  # the folder is a (partial) dataset from its first moment
        return writer

    @classmethod
    def _resume(cls, folder: Path, intrinsics: Intrinsics, meta: dict[str, Any],
                truth: "Truth | None") -> "DatasetWriter":
        path = folder / TRANSFORMS
        data = _read_json(path)
        block = data.get("arcscan")
        if not isinstance(block, dict) or block.get("format") != FORMAT_VERSION:
            raise DatasetError(f"{path}: not an ArcScan dataset (no arcscan block of format {FORMAT_VERSION}); "
                               f"nothing was overwritten")
        if block.get("complete"):
            raise DatasetError(f"{path}: the dataset is already complete; choose a new folder (nothing was overwritten)")
        stored = _parse_intrinsics(path, data)
        if stored != intrinsics:
            raise DatasetError(f"{path}: the partial dataset has other intrinsics ({stored.width}x{stored.height}, "
                               f"fl_x {stored.fl_x:.2f}); resume with the same camera or choose a new folder")
        meta = json.loads(json.dumps(meta))  # compare as stored: tuples become lists
        for key, value in meta.items():
            diff = _first_difference(block[key], value, key) if key in block else None
            if diff:
                raise DatasetError(f"{path}: the partial dataset was made with {diff}; "
                                   f"choose a new folder (nothing was overwritten)")
        kept, highest = [], -1
        for i, entry in enumerate(data.get("frames", [])):
            highest = max(highest, int((entry.get("arcscan") or {}).get("index", i)) if isinstance(entry, dict) else i)
            try:
                _check_frame(folder, path, i, entry, stored, check_image=True)
                kept.append(entry)
            except DatasetError as exc:
                log.warning("dropping a frame that failed its check on resume: %s", exc)
        stored_truth = _resume_truth(folder, truth, kept)
        if stored_truth is not None:
            known = {e["file_path"] for e in stored_truth.frames}
            kept = [e for e in kept if e["file_path"] in known]
        log.info("resuming %s with %d of %d frames", folder, len(kept), len(data.get("frames", [])))
        return cls(folder, stored, kept, {**block, **meta}, highest + 1, stored_truth)

    @property
    def frames(self) -> list[dict[str, Any]]:
        """The recorded frames' JSON entries (read them; do not change them)."""
        return list(self._frames)

    def add_frame(self, rgb: np.ndarray, c2w: np.ndarray, *, arc: float | None = None, table: float | None = None,
                  arc_cmd: float | None = None, table_cmd: float | None = None,
                  captured_at: datetime | float | str | None = None, holdout: bool = False,
                  alpha: np.ndarray | None = None, extra: dict[str, Any] | None = None,
                  true_c2w: np.ndarray | None = None, true_angles: dict[str, float] | None = None,
                  flush: bool = True) -> dict[str, Any]:
        """Write one frame (alpha, then image, then transforms.json when `flush`) and return its entry.

        `arc`/`table` are the angles the rig reported (the pose was computed from them);
        `arc_cmd`/`table_cmd` what was commanded (default: the same). `true_c2w` is where the
        camera really was (a simulated imperfect rig): required when the dataset records the
        truth (opened with `truth`), refused otherwise; it goes to transforms_true.json only,
        with `true_angles` (the true `arc`/`table`).
        """
        if self.meta.get("complete"):
            raise DatasetError(f"{self.folder}: the dataset is complete; frames cannot be added to it")
        index = self._next
        where = f"{self.folder / IMAGE_DIR / _frame_name(index)}"
        pose = _check_pose(c2w, where)
        truth = self._true_pose(true_c2w, where)
        clash = sorted(set(extra or {}) & RECORDED_KEYS)
        if clash:
            raise DatasetError(f"{where}: extra key {clash[0]!r} would replace a recorded field")
        files = self.write_images(index, rgb, alpha)
        entry = frame_entry(files, pose, index=index, arc=arc, table=table, arc_cmd=arc_cmd, table_cmd=table_cmd,
                            captured_at=captured_at, holdout=holdout, extra=extra)
        self._frames.append(entry)
        if self.truth is not None:
            self.truth.frames.append(true_entry(entry, truth, true_angles))
        self._next = index + 1
        if flush:
            self.flush()
        return entry

    def write_images(self, index: int, rgb: np.ndarray, alpha: np.ndarray | None = None) -> dict[str, Any]:
        """Write frame `index`'s image (and alpha) atomically, alpha first: once the image is
        there the frame's files are complete. Returns `file_path`, `sha256` (+ `alpha_path`,
        `alpha_sha256`), the fields `frame_entry` records."""
        cam = self.intrinsics
        name = _frame_name(index)
        where = f"{self.folder / IMAGE_DIR / name}"
        rgb = np.asarray(rgb)
        if rgb.dtype != np.uint8 or rgb.shape != (cam.height, cam.width, 3):
            raise DatasetError(f"{where}: image must be uint8 {cam.height}x{cam.width}x3, got {rgb.dtype} {rgb.shape}")
        if alpha is not None:
            alpha = np.asarray(alpha)
            if alpha.dtype != np.uint8 or alpha.shape != (cam.height, cam.width):
                raise DatasetError(f"{where}: alpha must be uint8 {cam.height}x{cam.width}, got {alpha.dtype} {alpha.shape}")
        files: dict[str, Any] = {}
        png = encode_png(rgb)
        if alpha is not None:
            mask_png = encode_png(alpha)
            atomic_write_bytes(self.folder / MASK_DIR / name, mask_png)
            files["alpha_path"] = f"{MASK_DIR}/{name}"
            files["alpha_sha256"] = hashlib.sha256(mask_png).hexdigest()
        atomic_write_bytes(self.folder / IMAGE_DIR / name, png)
        return {"file_path": f"{IMAGE_DIR}/{name}", "sha256": hashlib.sha256(png).hexdigest(), **files}

    def _true_pose(self, true_c2w: Any, where: str) -> np.ndarray | None:
        if self.truth is None:
            if true_c2w is not None:
                raise DatasetError(f"{where}: a true pose was given but the dataset was opened without a truth")
            return None
        if true_c2w is None:
            raise DatasetError(f"{where}: the dataset records true poses (transforms_true.json); give true_c2w")
        return _check_pose(true_c2w, f"{where} (true pose)")

    def to_json(self) -> dict[str, Any]:
        return _transforms_doc(self.intrinsics, self._frames, {**self.meta, "updated_at": _utc_now()})

    def flush(self) -> Path:
        """Rewrite transforms.json atomically with every frame recorded so far (the truth file
        first, so a frame in transforms.json always has its true pose)."""
        if self.truth is not None:
            atomic_write_json(self.folder / TRUE_TRANSFORMS, _transforms_doc(
                self.truth.intrinsics, self.truth.frames,
                {**self.truth.meta, "truth": True, "complete": bool(self.meta.get("complete")),
                 "updated_at": _utc_now()}))
        return atomic_write_json(self.folder / TRANSFORMS, self.to_json())

    def finish(self) -> Path:
        """Mark the dataset complete (no more frames) and write it out."""
        self.meta["complete"] = True
        return self.flush()


def _transforms_doc(intrinsics: Intrinsics, frames: list[dict[str, Any]], block: dict[str, Any]) -> dict[str, Any]:
    doc: dict[str, Any] = {**_intrinsics_json(intrinsics), "frames": frames}
    held = [f["file_path"] for f in frames if f["arcscan"].get("holdout")]
    if held:  # nerfstudio wants every split listed once any is; without holdouts it splits itself
        doc["train_filenames"] = [f["file_path"] for f in frames if not f["arcscan"].get("holdout")]
        doc["val_filenames"] = held
        doc["test_filenames"] = held
    doc["arcscan"] = block
    return doc


@dataclass
class Truth:
    """Where a simulated imperfect rig's camera really was, kept beside the dataset for
    evaluation only (transforms_true.json, same layout and file paths as transforms.json): the
    true intrinsics (with their distortion), the record of the errors (`meta`), and per frame
    the true camera-to-world and the true angles. Trainers read transforms.json, never this."""

    intrinsics: Intrinsics
    meta: dict[str, Any] = field(default_factory=dict)
    frames: list[dict[str, Any]] = field(default_factory=list)


def _frame_name(index: int) -> str:
    return f"frame_{index:05d}.png"


def frame_entry(files: dict[str, Any], c2w: np.ndarray, *, index: int, arc: float | None = None,
                table: float | None = None, arc_cmd: float | None = None, table_cmd: float | None = None,
                captured_at: datetime | float | str | None = None, holdout: bool = False,
                extra: dict[str, Any] | None = None) -> dict[str, Any]:
    """One frame's transforms.json entry: `files` as `DatasetWriter.write_images` returns them,
    the pose, and the arcscan block (rig angles, capture time, split, checksums, then `extra`)."""
    block: dict[str, Any] = {
        "index": int(index),
        "arc": None if arc is None else float(arc),
        "table": None if table is None else float(table),
        "arc_cmd": None if arc_cmd is None and arc is None else float(arc if arc_cmd is None else arc_cmd),
        "table_cmd": None if table_cmd is None and table is None else float(table if table_cmd is None else table_cmd),
        "captured_at": _timestamp(captured_at),
        "holdout": bool(holdout),
        "sha256": files["sha256"],
    }
    for key in ("alpha_path", "alpha_sha256"):
        if key in files:
            block[key] = files[key]
    block.update(extra or {})
    return {"file_path": files["file_path"], "transform_matrix": np.asarray(c2w, dtype=np.float64).tolist(),
            "arcscan": block}


def true_entry(entry: dict[str, Any], true_c2w: np.ndarray, angles: dict[str, float] | None = None) -> dict[str, Any]:
    """The transforms_true.json entry of a frame: its file, its true pose, and (`angles`) the
    true arc/table the simulated rig stood at."""
    block = {k: entry["arcscan"][k] for k in ("index", "holdout", "sha256") if k in entry["arcscan"]}
    block.update({k: float(v) for k, v in (angles or {}).items()})
    return {"file_path": entry["file_path"], "transform_matrix": np.asarray(true_c2w, dtype=np.float64).tolist(),
            "arcscan": block}


def _resume_truth(folder: Path, truth: Truth | None, kept: list[dict[str, Any]]) -> Truth | None:
    path = folder / TRUE_TRANSFORMS
    if truth is None:
        if path.exists():
            raise DatasetError(f"{path}: the partial dataset records true poses; resume it with the same true "
                               f"geometry or choose a new folder (nothing was overwritten)")
        return None
    if not path.exists():
        if kept:
            raise DatasetError(f"{folder}: the partial dataset has no {TRUE_TRANSFORMS}; resume it without a true "
                               f"geometry or choose a new folder (nothing was overwritten)")
        return Truth(truth.intrinsics, dict(truth.meta), [])
    data = _read_json(path)
    stored = _parse_intrinsics(path, data)
    wanted = json.loads(json.dumps(truth.meta))
    diff = None if stored == truth.intrinsics else "other true intrinsics"
    diff = diff or _first_difference({k: (data.get("arcscan") or {}).get(k) for k in wanted}, wanted, "truth")
    if diff:
        raise DatasetError(f"{path}: the partial dataset was made with another true geometry ({diff}); "
                           f"choose a new folder (nothing was overwritten)")
    by_file = {e.get("file_path"): e for e in data.get("frames", []) if isinstance(e, dict)}
    frames = [by_file[e["file_path"]] for e in kept if e["file_path"] in by_file]
    return Truth(stored, dict(truth.meta), frames)


def write_scan_index(folder: Path | str, intrinsics: Intrinsics, geometry: Any, rows: Any,
                     meta: dict[str, Any] | None = None, truth: Truth | None = None) -> Path:
    """transforms.json for frames already on disk, as a scan's job store records them.

    Each row needs `index`, `holdout`, `file` (path relative to `folder`), `sha256`, and `info`
    with the reported `arc`/`table` (else the row's commanded `arc`/`table`), `arc_cmd`,
    `table_cmd`, `captured_at`, `alpha_path`/`alpha_sha256` when there is an alpha; further
    `info` keys go into the frame's arcscan block, except `truth` (the true pose and angles
    `ScanSink` keeps), which goes to transforms_true.json when `truth` is given. The pose
    comes from the reported angles; with a geometry that has backlash, also from the direction
    each axis approached them from, replayed over the frames in index (capture) order (recorded
    as the frame's `approach`). Every image is checked against its sha256 first, so the index is
    written last and only over intact frames.
    """
    from hostd.geometry import RigGeometry, approach_directions, camera_to_world

    folder = Path(folder)
    geometry = geometry or RigGeometry()
    rows = sorted(rows, key=lambda r: r.index)
    for row in rows:
        if not row.file or not row.sha256:
            raise DatasetError(f"{folder}: frame {row.index} was never written; resume the scan first")
    reported = [(float((row.info or {}).get("arc", row.arc)), float((row.info or {}).get("table", row.table)))
                for row in rows]
    lash = bool(geometry.arc_backlash_deg or geometry.servo_backlash_deg)
    approaches = approach_directions(reported) if lash else [None] * len(rows)
    entries, true_frames, highest = [], [], -1
    for row, (arc, table), approach in zip(rows, reported, approaches):
        info = dict(row.info or {})
        info.pop("arc", None), info.pop("table", None)
        if approach is not None:
            info["approach"] = list(approach)
        c2w = camera_to_world(arc, table, geometry, check_limits=False, approach=approach)
        _check_image(folder / row.file, f"frame {row.index}", intrinsics, row.sha256)
        files = {"file_path": str(row.file), "sha256": row.sha256}
        for key in ("alpha_path", "alpha_sha256"):
            if key in info:
                files[key] = info.pop(key)
        true = info.pop("truth", None)
        info.pop("index", None), info.pop("holdout", None), info.pop("sha256", None)
        entry = frame_entry(files, c2w, index=row.index, arc=arc, table=table,
                            arc_cmd=float(info.pop("arc_cmd", row.arc)), table_cmd=float(info.pop("table_cmd", row.table)),
                            captured_at=info.pop("captured_at", None), holdout=row.holdout, extra=info)
        entries.append(entry)
        if truth is not None:
            if not isinstance(true, dict) or "transform_matrix" not in true:
                raise DatasetError(f"{folder}: frame {row.index} has no true pose, but the scan records the truth")
            angles = {k: v for k, v in true.items() if k in ("arc", "table")}
            true_frames.append(true_entry(entry, _check_pose(true["transform_matrix"], f"frame {row.index} (true pose)"),
                                          angles))
        highest = max(highest, int(row.index))
    if not entries:
        raise DatasetError(f"{folder}: a scan with no frames cannot be written as a dataset")
    full_meta = {"format": FORMAT_VERSION, "units": "metres", "complete": True, "created_at": _utc_now(),
                 "geometry": geometry.to_dict(), **(meta or {})}
    kept_truth = None if truth is None else Truth(truth.intrinsics, dict(truth.meta), true_frames)
    return DatasetWriter(folder, intrinsics, entries, full_meta, highest + 1, kept_truth).flush()


class ScanSink:
    """A scan's frames into its folder through the dataset writer: each frame's files as soon
    as it is captured (their sha256 and alpha go to the job store), transforms.json (and, on a
    simulated imperfect rig, transforms_true.json) at `finish`, from the job store's rows, so a
    folder without an index is an unfinished scan."""

    def __init__(self, scan_dir: Path | str, camera: Any, geometry: Any = None, rig_id: str | None = None) -> None:
        from hostd.geometry import RigGeometry

        self.scan_dir = Path(scan_dir)
        self.camera = camera
        self.geometry = geometry or RigGeometry()
        self.rig_id = rig_id  # recorded as arcscan.rig, so a calibration from this scan knows its rig
        self.truth: Truth | None = camera.truth()
        self._writer = DatasetWriter(self.scan_dir, camera.intrinsics, [], {}, 0)

    def add(self, pose: Any, capture: Any, reported: tuple[float, float]) -> tuple[str, str, dict[str, Any]]:
        """Write the frame of `pose` (a planner Pose); returns (file, sha256, info) for the store."""
        files = self._writer.write_images(pose.index, capture.rgb, capture.alpha)
        info: dict[str, Any] = {
            "index": pose.index, "holdout": pose.holdout,
            "arc_cmd": pose.arc, "table_cmd": pose.table,
            "arc": reported[0], "table": reported[1],
            "captured_at": capture.info.get("time", time.time()),
            "camera": capture.info.get("camera", getattr(self.camera, "kind", "camera")),
        }
        info.update({k: v for k, v in files.items() if k.startswith("alpha")})
        if self.truth is not None:
            true = capture.info.get("truth")
            if not isinstance(true, dict):
                raise DatasetError(f"{self.scan_dir}: the camera records the truth but frame {pose.index} has none")
            info["truth"] = true
        return files["file_path"], files["sha256"], info

    def finish(self, rows: list[Any]) -> Path:
        """transforms.json, written last, with poses from the *reported* angles (and, where the
        geometry has backlash, the direction of each move); `calibration` names the calibration
        file the geometry came from (path, sha256, rig)."""
        meta: dict[str, Any] = {"camera": self.camera.kind, "source": "hostd", **self.camera.scene_info()}
        if self.rig_id:
            meta["rig"] = self.rig_id
        if self.geometry.calibration:
            meta["calibration"] = dict(self.geometry.calibration)
        return write_scan_index(self.scan_dir, self.camera.intrinsics, self.geometry, rows, meta=meta,
                                truth=self.truth)


def _first_difference(stored: Any, wanted: Any, where: str) -> str | None:
    """'source.seed=4, not 5' for the first place two JSON values differ, None when equal."""
    if isinstance(stored, dict) and isinstance(wanted, dict):
        for key in [*wanted, *(k for k in stored if k not in wanted)]:
            diff = _first_difference(stored.get(key), wanted.get(key), f"{where}.{key}")
            if diff:
                return diff
        return None
    return None if stored == wanted else f"{where}={stored!r}, not {wanted!r}"


def _read_json(path: Path) -> dict[str, Any]:
    try:
        with path.open("rb") as f:
            raw = f.read(MAX_JSON_BYTES + 1)  # never more than the limit, even if the file grows meanwhile
    except FileNotFoundError:
        raise DatasetError(f"{path}: file is missing (not a dataset folder)") from None
    if len(raw) > MAX_JSON_BYTES:
        size = max(len(raw), path.stat().st_size)
        raise DatasetError(f"{path}: file is {size} bytes, over the limit of {MAX_JSON_BYTES} bytes "
                           f"({MAX_JSON_BYTES // 2**20} MiB) for a dataset's JSON; not read")
    try:
        text = raw.decode("utf-8")
    except UnicodeDecodeError:
        raise DatasetError(f"{path}: malformed JSON (not UTF-8 text)") from None
    try:
        data = json.loads(text)
    except json.JSONDecodeError as exc:
        raise DatasetError(f"{path}: malformed JSON at line {exc.lineno} column {exc.colno}: {exc.msg}") from None
    except RecursionError:
        raise DatasetError(f"{path}: malformed JSON: nested too deeply") from None
    if not isinstance(data, dict):
        raise DatasetError(f"{path}: malformed dataset: the top level must be a JSON object")
    return data


def _parse_intrinsics(path: Path, data: dict[str, Any]) -> Intrinsics:
    model = data.get("camera_model", "OPENCV")  # nerfstudio's default when the key is absent
    if model not in CAMERA_MODELS:
        raise DatasetError(f"{path}: unknown camera_model {model!r} (supported: {', '.join(CAMERA_MODELS)})")
    for key in ("fl_x", "fl_y", "cx", "cy", "w", "h"):
        if key not in data:
            raise DatasetError(f"{path}: missing {key!r} (intrinsics fl_x, fl_y, cx, cy, w, h are required)")
    for key in ("w", "h"):
        if not isinstance(data[key], int) or isinstance(data[key], bool) or data[key] < 1:
            raise DatasetError(f"{path}: {key!r} must be a positive integer, got {data[key]!r}")
    values = {}
    for key in ("fl_x", "fl_y", "cx", "cy", "k1", "k2", "p1", "p2"):
        v = data.get(key, 0.0)
        if isinstance(v, bool) or not isinstance(v, (int, float)) or not math.isfinite(v):
            raise DatasetError(f"{path}: {key!r} must be a finite number, got {v!r}")
        values[key] = float(v)
    if model == "PINHOLE" and any(values[k] for k in ("k1", "k2", "p1", "p2")):
        raise DatasetError(f"{path}: camera_model PINHOLE cannot have distortion; use OPENCV")
    if data["w"] * data["h"] > MAX_IMAGE_PIXELS:
        raise DatasetError(f"{path}: 'w' x 'h' is {data['w']}x{data['h']} = {data['w'] * data['h']} pixels, over the "
                           f"limit of {MAX_IMAGE_PIXELS} for one image")
    try:
        return Intrinsics(data["w"], data["h"], **values)
    except GeometryError as exc:
        raise DatasetError(f"{path}: {exc}") from None


@contextlib.contextmanager
def _open_image(img_path: Path, cam: Intrinsics) -> Iterator[Any]:
    """The image opened lazily (header only), refused unless its size is the dataset's: a small
    file may declare a huge image (a decompression bomb), so the size is checked before any pixel
    is decoded. Pillow's own bomb warning is moot after this check; its error (over twice its
    MAX_IMAGE_PIXELS) is reported the same way."""
    from PIL import Image

    with warnings.catch_warnings():
        warnings.simplefilter("ignore", Image.DecompressionBombWarning)
        try:
            im = Image.open(img_path)
        except Image.DecompressionBombError as exc:
            raise DatasetError(f"{img_path}: image declares too many pixels ({exc}); {TRANSFORMS} says "
                               f"{cam.width}x{cam.height} (refused before decoding it)") from None
    with im:
        if im.size != (cam.width, cam.height):
            raise DatasetError(f"{img_path}: image is {im.size[0]}x{im.size[1]} but {TRANSFORMS} says "
                               f"{cam.width}x{cam.height} (refused before decoding it)")
        yield im


def _check_image(img_path: Path, where: str, cam: Intrinsics, sha: str | None) -> None:
    if not img_path.is_file():
        raise DatasetError(f"{img_path}: image file is missing ({where})")
    try:
        with _open_image(img_path, cam) as im:
            im.verify()  # chunk structure and CRCs
        with _open_image(img_path, cam) as im:
            im.load()  # every pixel decodes: catches truncation
    except DatasetError:
        raise
    except Exception as exc:  # PIL raises several unrelated types for damaged files
        reason = " ".join(str(exc).split()) or type(exc).__name__
        raise DatasetError(f"{img_path}: truncated or corrupt image ({reason})") from None
    # Last: a damaged file is better reported as damaged than as merely different.
    if sha is not None and sha256_file(img_path) != sha:
        raise DatasetError(f"{img_path}: sha256 does not match the one recorded in {TRANSFORMS} (file changed or damaged)")


def _check_frame(folder: Path, path: Path, i: int, entry: Any, cam: Intrinsics, check_image: bool) -> FrameRecord:
    if not isinstance(entry, dict):
        raise DatasetError(f"{path}: frame {i} must be a JSON object")
    file_path = entry.get("file_path")
    if not isinstance(file_path, str) or not file_path:
        raise DatasetError(f"{path}: frame {i} has no 'file_path'")
    where = f"{path}: frame {i} ({file_path})"
    if "transform_matrix" not in entry:
        raise DatasetError(f"{where}: missing transform_matrix")
    pose = _check_pose(entry["transform_matrix"], where)
    block = entry.get("arcscan", {})
    if not isinstance(block, dict):
        raise DatasetError(f"{where}: the arcscan block must be a JSON object")
    if check_image:
        _check_image(folder / file_path, f"frame {i} of {path}", cam, block.get("sha256"))
        if "alpha_path" in block:
            _check_image(folder / block["alpha_path"], f"alpha of frame {i} of {path}", cam, block.get("alpha_sha256"))
    return FrameRecord(file_path, pose, bool(block.get("holdout", False)), entry)


def load_truth(folder: Path | str, check_images: bool = True) -> Dataset:
    """A dataset's transforms_true.json (a simulated imperfect rig's true intrinsics and poses,
    same frames), checked like `load_dataset`; its `meta` holds the `errors` and `true_geometry`.
    For evaluation: trainers read transforms.json only."""
    folder = Path(folder)
    if not (folder / TRUE_TRANSFORMS).is_file():
        raise DatasetError(f"{folder / TRUE_TRANSFORMS}: file is missing (the dataset was not made on a simulated "
                           f"rig with a true geometry)")
    return load_dataset(folder, check_images, name=TRUE_TRANSFORMS)


def load_dataset(folder: Path | str, check_images: bool = True, name: str = TRANSFORMS) -> Dataset:
    """Read and check a dataset folder (or its transforms.json); raise DatasetError at the first
    problem, naming the file and what is wrong."""
    folder = Path(folder)
    if folder.name == name:
        folder = folder.parent
    path = folder / name
    if not folder.is_dir():
        raise DatasetError(f"{folder}: no such dataset folder")
    data = _read_json(path)
    cam = _parse_intrinsics(path, data)
    raw = data.get("frames")
    if not isinstance(raw, list) or not raw:
        raise DatasetError(f"{path}: 'frames' must be a non-empty list")
    frames, seen = [], set()
    for i, entry in enumerate(raw):
        rec = _check_frame(folder, path, i, entry, cam, check_images)
        if rec.file_path in seen:
            raise DatasetError(f"{path}: frame {i} repeats file_path {rec.file_path!r}")
        seen.add(rec.file_path)
        frames.append(rec)
    for key in ("train_filenames", "val_filenames", "test_filenames"):
        listed = data.get(key)
        if listed is None:
            continue
        if not isinstance(listed, list) or not all(isinstance(n, str) for n in listed):
            raise DatasetError(f"{path}: {key!r} must be a list of file paths")
        for name in listed:
            if name not in seen:
                raise DatasetError(f"{path}: {key} lists {name!r}, which is no frame's file_path")
    if "test_filenames" in data:
        tests = set(data["test_filenames"])
        for i, rec in enumerate(frames):
            if "holdout" in rec.arcscan and rec.holdout != (rec.file_path in tests):
                raise DatasetError(f"{path}: frame {i} ({rec.file_path}) has holdout {rec.holdout} but is "
                                   f"{'' if rec.file_path in tests else 'not '}in test_filenames")
    meta = data.get("arcscan") if isinstance(data.get("arcscan"), dict) else {}
    return Dataset(folder, cam, data.get("camera_model", "OPENCV"), frames, meta)


def colmap_features(dataset: Dataset, workdir: Path | str, threads: int = 1, mask_path: Path | None = None,
                    match: bool = True, camera_model: str = "OPENCV") -> Path:
    """A COLMAP database of the dataset's images in `workdir` (made afresh): pycolmap SIFT with the
    dataset's intrinsics as one camera (OPENCV, or RADIAL: one focal length, k1, k2), features only
    where the masks in `mask_path` (COLMAP's layout: `<file_path>.png`, black = ignore) allow, and
    exhaustive matching unless `match` is False."""
    import pycolmap

    workdir = Path(workdir)
    workdir.mkdir(parents=True, exist_ok=True)
    cam = dataset.intrinsics
    pycolmap.logging.minloglevel = 2  # its per-image INFO lines would bury the caller's output
    pycolmap.set_random_seed(0)
    db = workdir / "database.db"
    db.unlink(missing_ok=True)
    reader = pycolmap.ImageReaderOptions()
    params = {"OPENCV": (cam.fl_x, cam.fl_y, cam.cx, cam.cy, cam.k1, cam.k2, cam.p1, cam.p2),
              "RADIAL": ((cam.fl_x + cam.fl_y) / 2.0, cam.cx, cam.cy, cam.k1, cam.k2)}[camera_model]
    reader.camera_model = camera_model
    reader.camera_params = ",".join(f"{v!r}" for v in params)
    if mask_path is not None:
        reader.mask_path = str(mask_path)
    extract = pycolmap.FeatureExtractionOptions()
    extract.num_threads = threads
    names = [f.file_path for f in dataset.frames]
    pycolmap.extract_features(db, dataset.folder, image_names=names, camera_mode=pycolmap.CameraMode.SINGLE,
                              reader_options=reader, extraction_options=extract, device=pycolmap.Device.cpu)
    if match:
        pycolmap.match_exhaustive(db, device=pycolmap.Device.cpu)
    return db


def colmap_matching_options(threads: int, seed: int) -> tuple[Any, Any]:
    """The matcher's and the two-view check's options: `threads` workers, each pair's RANSAC
    seeded with `seed` (unseeded, COLMAP seeds each worker thread's sampler from the clock, and
    the inlier matches, so the points and the adjusted poses, change from run to run)."""
    import pycolmap

    matching = pycolmap.FeatureMatchingOptions()
    matching.num_threads = threads
    verification = pycolmap.TwoViewGeometryOptions()
    verification.ransac.random_seed = seed
    return matching, verification


def colmap_model(dataset: Dataset, workdir: Path | str, threads: int = 1, mask_path: Path | None = None,
                 refine_focal_length: bool = False, seed: int = 0) -> Any:
    """COLMAP's own reconstruction (pycolmap.Reconstruction) of the dataset's images, or None when
    it makes none: `colmap_features`, then incremental mapping with the dataset's intrinsics held
    fixed (but the focal length where asked); the model with most registered views wins.
    Repeatable: features extracted on one thread (image ids in file order), each pair's RANSAC,
    the mapper and its triangulation seeded with `seed`, the mapper on one thread (`threads` is
    the matcher's)."""
    import pycolmap

    workdir = Path(workdir)
    db = colmap_features(dataset, workdir, 1, mask_path=mask_path, match=False)
    pycolmap.set_random_seed(seed)
    matching, verification = colmap_matching_options(threads, seed)
    pycolmap.match_exhaustive(db, matching_options=matching, verification_options=verification,
                              device=pycolmap.Device.cpu)
    mapper = pycolmap.IncrementalPipelineOptions()
    mapper.num_threads = mapper.mapper.num_threads = 1
    mapper.random_seed = mapper.mapper.random_seed = mapper.triangulation.random_seed = seed
    mapper.ba_refine_principal_point = mapper.ba_refine_extra_params = False
    mapper.ba_refine_focal_length = refine_focal_length
    models = pycolmap.incremental_mapping(db, dataset.folder, workdir, options=mapper)
    if not models:
        return None
    return max(models.values(), key=lambda m: m.num_reg_images())


def colmap_rotations(dataset: Dataset, workdir: Path | str, threads: int = 1) -> dict[str, np.ndarray]:
    """World-to-camera rotations (OpenCV camera) that COLMAP finds for the dataset's images, by
    file_path (`colmap_model`). Views it could not register are absent."""
    best = colmap_model(dataset, workdir, threads)
    if best is None:
        return {}
    return {im.name: np.asarray(im.cam_from_world().rotation.matrix()) for im in best.images.values()}


def rotation_disagreement_deg(poses_c2w: dict[str, np.ndarray], rotations: dict[str, np.ndarray]) -> float:
    """Median angle between the relative rotations of camera-to-world poses (OpenGL camera) and
    those of world-to-camera rotations (OpenCV camera, e.g. COLMAP's) over every pair of views
    both know. Relative rotations do not depend on the world frame or scale, so a wrong camera
    convention or a mirrored image shows up as tens of degrees."""
    gl_to_cv = np.diag([1.0, -1.0, -1.0])
    names = sorted(set(poses_c2w) & set(rotations))
    ours = [(np.asarray(poses_c2w[n])[:3, :3] @ gl_to_cv).T for n in names]
    theirs = [rotations[n] for n in names]
    errors = []
    for a in range(len(names)):
        for b in range(a + 1, len(names)):
            diff = (ours[b] @ ours[a].T).T @ (theirs[b] @ theirs[a].T)
            errors.append(math.degrees(math.acos(float(np.clip((np.trace(diff) - 1.0) / 2.0, -1.0, 1.0)))))
    return float(np.median(errors)) if errors else float("nan")


def contact_sheet(dataset: Dataset, columns: int = 6, thumb_width: int = 160, limit: int = 48) -> np.ndarray:
    """RGB uint8 grid of the first `limit` frames in file order, each labelled by its rig angles;
    held-out views get a red frame, so a person sees at a glance what the scan covers."""
    import cv2

    frames = dataset.frames[:limit]
    cam = dataset.intrinsics
    tw, th = thumb_width, max(1, round(thumb_width * cam.height / cam.width))
    rows = math.ceil(len(frames) / columns)
    sheet = np.full((rows * (th + 18), columns * tw, 3), 255, np.uint8)
    for k, frame in enumerate(frames):
        thumb = cv2.resize(read_image(dataset, frame), (tw, th), interpolation=cv2.INTER_AREA)
        if frame.holdout:
            cv2.rectangle(thumb, (0, 0), (tw - 1, th - 1), (220, 30, 30), 3)
        y, x = (k // columns) * (th + 18), (k % columns) * tw
        sheet[y:y + th, x:x + tw] = thumb
        arc, table = frame.arcscan.get("arc"), frame.arcscan.get("table")
        label = f"{k}" if arc is None else f"{k}: arc {arc:.0f} table {table:.0f}"
        cv2.putText(sheet, label, (x + 3, y + th + 13), cv2.FONT_HERSHEY_SIMPLEX, 0.38, (40, 40, 40), 1, cv2.LINE_AA)
    return sheet


def read_image(dataset: Dataset, frame: FrameRecord) -> np.ndarray:
    """The frame's image as RGB uint8 HxWx3 (refused, before decoding, unless it has the dataset's size)."""
    with _open_image(dataset.folder / frame.file_path, dataset.intrinsics) as im:
        return np.asarray(im.convert("RGB"))


__all__ = ["CAMERA_MODELS", "Dataset", "DatasetError", "DatasetWriter", "FrameRecord", "ScanSink", "TRANSFORMS",
           "TRUE_TRANSFORMS", "Truth", "encode_png", "frame_entry", "load_dataset", "load_truth", "read_image", "true_entry",
           "write_scan_index"]
