"""Pose refinement: the rig's kinematic poses made better by the images (pycolmap), or refused.

It refines a copy of a dataset's poses and never changes transforms.json; a solution that
disagrees with the kinematics beyond stated bounds is refused with the reason, nothing written.

rig+colmap: SIFT on the object (the dataset's masks when it has them, else a background model:
per arc ring the camera stands still while the table turns, so what stays the same over the ring is
the room, and features there would contradict the turn; or against photos of the empty rig),
matching (exhaustive on a small scan, else each view with its nearest views by the rig's camera
centres), points
triangulated from the rig poses, then bundle adjustment of poses, points and focal length with
the rig's camera centres as priors, once more with the rig's model fitted to those poses as the
priors (each camera where the fitted rig puts it: the edge-on views, whose few points on a thin
band let a camera swing about the object, are held by the rest of the scan), and a similarity
(Umeyama) back onto the rig's centres so the frame and the metric scale are the rig's. colmap: COLMAP's own incremental mapping, aligned
the same way. rig: the kinematic poses as they are (the baseline, and a pipeline's no-op).
"""

from __future__ import annotations

import contextlib
import logging
import math
import os
import shutil
from dataclasses import asdict, dataclass, field
from pathlib import Path
from typing import Any

import numpy as np

from hostd.commands.poses import _rotation_deg as _angle_deg, _stats
from hostd.errors import HostdError

log = logging.getLogger(__name__)

METHODS = ("rig", "colmap", "rig+colmap")
# Where features may be: "alpha" (the dataset's masks), "background" (the ring model), "none" (the
# whole image); "auto" is alpha when every frame has one, else the background model.
MASKS = ("auto", "alpha", "background", "none")
MIN_RING = 3  # views an arc ring needs for its background model; a smaller ring's views get no features
# What rig+colmap fits of the camera (see _rig_colmap); "principal-from-rig" is "focal" with
# principal_from_rig (the principal point from the rig's model, `_turn_into_principal`).
INTRINSICS = ("focal", "principal", "principal-from-rig")
REFINED = "transforms_refined.json"
EXHAUSTIVE_UP_TO = 64  # views; above it each view is matched with its nearest neighbours only
NEIGHBOURS = 16
MIN_OBSERVATIONS = 15  # triangulated points a view needs to count as registered
# rig+colmap's priors in the last adjustment: "fitted" (the rig's model fitted to the adjusted
# poses, _fitted_rig_prior) or "kinematic" (the configured rig's centres only, prior_mm).
RIG_PRIORS = ("fitted", "kinematic")
RIG_PRIOR_MIN_MM = 0.1  # the fitted prior's sigma is never tighter than this
# --principal-from-rig moves the principal point only when the rig's model fits the refined poses
# this well (median over the registered views, the fit's residual, `_principal_from_rig`). The turn
# it moves is some 0.3 deg, found from the model's camera looking along the arc's radius, so a
# model that misses the poses by a good part of that cannot tell the turn from its own misfit: the
# cup (82 of 96 views on 19-154 points each, every ring bent 2-3 mm) fitted with 2.38 mm and 0.50
# deg, found a 0.84 deg turn at 14 sigma and put the principal point 11 px from the truth, so the
# turn's sigma does not tell a poor fit (the fit's sigma takes the model as right). tg96 fitted
# with 0.058 mm / 0.023 deg (0.58 mm / 0.059 deg with the kinematic prior) and the gear with the
# second error set with 0.118 mm / 0.031 deg, each principal point within 0.1 px of the truth
# (326.05, 235.97 for 326, 236; 315.03, 242.93 for 315, 243). The bounds sit between: 0.1 deg is
# the rotation target itself, 1 mm twice the centres' target.
PRINCIPAL_MAX_FIT_DEG = 0.1
PRINCIPAL_MAX_FIT_MM = 1.0
# What rig+colmap fits of the lens's distortion: "held" (the dataset's k1, k2, p1, p2 as they are:
# a lens from `arcscan camera calibrate` is held so) or "k1" (the first radial term alone, freed
# with the focal length, k2 and the tangential terms at 0; COLMAP's SIMPLE_RADIAL). Freeing k1 and
# k2 together diverged on tg96 (k2 -9.6 for a true 0.02): an object in mid-frame puts no features
# far enough out for the second term, which moves a point r^5 against the first's r^3.
DISTORTIONS = ("held", "k1")
# The fitted k1 is refused, and the last adjustment run again with the dataset's, where it leaves
# +-K1_MAX (a lens that bends a 640x480 frame's corner by 0.3 r^2 = 3 % of its radius is a
# wide-angle lens, to calibrate with the board) or its 1-sigma is above K1_MAX_SIGMA. The sigma
# says less than it seems: on tg96 (96 views at 640x480, features within about a third of the
# frame's half-diagonal) k1 came out -0.242 +- 0.019 for a true -0.080, the focal length 1234.7 for
# 1230.1 (the two trade: over the object's radii they give the same image), and the field trained
# on that refine scored 27.07 dB against 28.89 with the lens held (bench/poses_training.py, 1200
# steps). 0.01 refuses that; the 48-view scan at 320x240 found +0.021 +- 0.158.
K1_MAX = 0.3
K1_MAX_SIGMA = 0.01
_GL_TO_CV = np.diag([1.0, -1.0, -1.0])


class RefineError(HostdError):
    """A refinement that could not be done or was refused; the kinematic poses stay."""


@dataclass(frozen=True)
class RefineBounds:
    """When a solution is refused. The hobby rig's own errors (README, Poses) are well inside them:
    aligned centre error up to 36 mm, rotation up to 4.4 deg."""

    min_registered_share: float = 0.5  # of the views
    min_registered: int = 8
    max_reprojection_px: float = 2.0  # mean, after adjustment
    max_alignment_mm: float = 30.0  # median distance of the aligned centres from the rig's
    max_rotation_change_deg: float = 10.0  # any view, against its kinematic rotation

    def __post_init__(self) -> None:
        for name, value in asdict(self).items():
            if not isinstance(value, (int, float)) or isinstance(value, bool) or not math.isfinite(value) or value < 0:
                raise RefineError(f"poses refine: bound {name} must be a number >= 0, got {value!r}")
        if self.min_registered_share > 1:
            raise RefineError(f"poses refine: min_registered_share must be at most 1, got {self.min_registered_share}")


@dataclass
class RefineResult:
    method: str
    poses: dict[str, np.ndarray]  # camera-to-world, OpenGL camera, metres, rig frame
    registered: list[str]
    report: dict[str, Any]
    intrinsics: dict[str, float] = field(default_factory=dict)  # changed intrinsics (fl_x, fl_y; cx, cy)


def _w2c(c2w: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    rot = (np.asarray(c2w)[:3, :3] @ _GL_TO_CV).T
    return rot, -rot @ np.asarray(c2w)[:3, 3]


def _c2w(rot: np.ndarray, t: np.ndarray) -> np.ndarray:
    out = np.eye(4)
    out[:3, :3] = rot.T @ _GL_TO_CV
    out[:3, 3] = -rot.T @ t
    return out


def _alpha_masks(dataset: Any, folder: Path) -> None:
    """COLMAP masks from the dataset's alpha images (object only, grown by 3 px so features on its
    outline survive)."""
    import cv2
    from PIL import Image

    missing = [f.file_path for f in dataset.frames if "alpha_path" not in f.arcscan]
    if missing:
        raise RefineError(f"{dataset.folder}: masks 'alpha' needs an alpha image for every frame; {len(missing)} have "
                          f"none (first {missing[0]}); use masks 'background' or 'none'")
    kernel = np.ones((7, 7), np.uint8)
    for frame in dataset.frames:
        with Image.open(dataset.folder / frame.arcscan["alpha_path"]) as im:
            alpha = np.asarray(im.convert("L"))
        _save_mask(folder, frame.file_path, cv2.dilate((alpha > 0).astype(np.uint8) * 255, kernel))


def _save_mask(folder: Path, file_path: str, mask: np.ndarray) -> None:
    from PIL import Image

    out = folder / f"{file_path}.png"
    out.parent.mkdir(parents=True, exist_ok=True)
    Image.fromarray(mask).save(out)


def _others_median(stack: np.ndarray) -> np.ndarray:
    """For each view of `stack` (N, H, W, C uint8), each pixel's median over the other views
    (uint8, same shape): the room's still pixels are the same either way, but a view whose object
    pixel would be the median of all (one view in three on a ring of three) is not compared with
    itself."""
    n = len(stack)
    m = n - 1
    k1, k2 = (m - 1) // 2, m // 2
    out = np.empty_like(stack)
    for row in range(0, stack.shape[1], 32):  # in bands: the sort's indices are 8 bytes a value
        band = stack[:, row:row + 32]
        order = np.argsort(band, axis=0, kind="stable")
        ranked = np.take_along_axis(band, order, axis=0)
        rank = np.empty_like(order)
        np.put_along_axis(rank, order, np.arange(n).reshape(n, 1, 1, 1), axis=0)
        for i in range(n):
            # Among the others the k-th smallest is ranked[k] below view i's rank, ranked[k + 1] above it.
            lo = np.where(k1 < rank[i], ranked[k1], ranked[k1 + 1]).astype(np.uint16)
            hi = np.where(k2 < rank[i], ranked[k2], ranked[k2 + 1]).astype(np.uint16)
            out[i, row:row + 32] = ((lo + hi + 1) // 2).astype(np.uint8)
    return out


def ring_object_masks(images: list[np.ndarray], threshold: float = 12.0) -> list[np.ndarray]:
    """Object masks (bool HxW) of the views of one arc ring, where the camera stood still and the
    table turned: the background of a view is each pixel's median over the ring's other views, a
    pixel is the object's where the view differs from it (object_mask). Views: HxW or HxWx3 uint8,
    one size."""
    if len(images) < MIN_RING:
        raise RefineError(f"a background model needs at least {MIN_RING} views of a ring, got {len(images)}")
    stack = _stack(images, "the views of a ring")
    return [object_mask(view, background, threshold) for view, background in zip(stack, _others_median(stack))]


def _stack(images: list[np.ndarray], what: str) -> np.ndarray:
    shapes = {np.shape(im) for im in images}
    if len(shapes) != 1 or len(next(iter(shapes))) not in (2, 3):
        raise RefineError(f"{what} must be images of one size, got shapes {sorted(shapes)}")
    return np.stack([np.asarray(im, dtype=np.uint8).reshape(im.shape[0], im.shape[1], -1) for im in images])


def object_mask(view: np.ndarray, background: np.ndarray, threshold: float = 12.0) -> np.ndarray:
    """The object's mask (bool HxW) in `view` against a `background` of the same size (HxWxC uint8):
    where the view differs from it by more than `threshold` 8-bit levels plus 4 % in any channel
    (after matching the view's brightness to it, for a camera's auto exposure); then specks are
    opened away, gaps closed, holes filled (the middle of an object that looks the same at every
    turn) and the mask grown by 3 px like an alpha mask."""
    import cv2

    h, w = view.shape[:2]
    side = max(3, round(min(h, w) / 24)) | 1  # 21 px at 640x480
    close = cv2.getStructuringElement(cv2.MORPH_ELLIPSE, (side, side))
    bridge = cv2.getStructuringElement(cv2.MORPH_ELLIPSE, (2 * side + 1, 2 * side + 1))
    speck, grow = np.ones((3, 3), np.uint8), np.ones((7, 7), np.uint8)
    view, background = view.astype(np.float32), background.astype(np.float32)
    lit = (view > 16) & (view < 250) & (background > 16)
    gain = float(np.clip(np.median(background[lit] / view[lit]), 0.5, 2.0)) if lit.any() else 1.0
    # An exposure error grows with the level (and a clipped bright pixel cannot be brought
    # back), so the threshold does too: 4 % of the background's level on top.
    changed = (np.abs(view * gain - background) > threshold + 0.04 * background).any(axis=2).astype(np.uint8)
    changed = cv2.morphologyEx(changed, cv2.MORPH_OPEN, speck)
    changed = cv2.morphologyEx(changed, cv2.MORPH_CLOSE, close)
    count, labels, stats, _ = cv2.connectedComponentsWithStats(changed, connectivity=8)
    keep = np.zeros(count, bool)
    keep[1:] = stats[1:, cv2.CC_STAT_AREA] >= 0.001 * h * w
    solid = keep[labels].astype(np.uint8)
    # Holes: what of the rest does not reach the border once small gaps in the outline are
    # bridged (near the turn's axis the object barely changes, so its ring can have gaps).
    outside = np.pad(1 - cv2.morphologyEx(solid, cv2.MORPH_CLOSE, bridge), 1, constant_values=1)
    cv2.floodFill(outside, None, (0, 0), 2)
    solid[outside[1:-1, 1:-1] == 1] = 1
    return cv2.dilate(solid, grow) > 0


def rings(dataset: Any, tolerance_deg: float = 0.5) -> tuple[list[list[Any]], list[Any]]:
    """The dataset's frames grouped by arc angle (commanded, else reported; within `tolerance_deg`
    of the ring's first): ([ring, ...], frames with no arc angle)."""
    angled, loose = [], []
    for frame in dataset.frames:
        arc = frame.arcscan.get("arc_cmd", frame.arcscan.get("arc"))
        (loose if arc is None else angled).append((float(arc) if arc is not None else 0.0, frame))
    groups: list[list[Any]] = []
    start = None
    for arc, frame in sorted(angled, key=lambda af: af[0]):
        if start is None or arc - start > tolerance_deg:
            groups.append([])
            start = arc
        groups[-1].append(frame)
    return groups, [f for _, f in loose]


def _background_masks(dataset: Any, folder: Path, threshold: float = 12.0) -> dict[str, Any]:
    """COLMAP masks from the ring background model (ring_object_masks). A view on a ring of fewer
    than MIN_RING views, or with no arc angle, gets an empty mask: no features, so it keeps its
    kinematic pose rather than let the room in. Returns what the report says of the model."""
    from PIL import Image

    groups, loose = rings(dataset)
    modelled, share = 0, []
    blank: list[str] = [f.file_path for f in loose]
    for ring in groups:
        if len(ring) < MIN_RING:
            blank.extend(f.file_path for f in ring)
            continue
        images = []
        for frame in ring:
            with Image.open(dataset.folder / frame.file_path) as im:
                images.append(np.asarray(im.convert("RGB")))
        for frame, mask in zip(ring, ring_object_masks(images, threshold)):
            _save_mask(folder, frame.file_path, mask.astype(np.uint8) * 255)
            share.append(float(mask.mean()))
        modelled += 1
    if not share:
        raise RefineError(f"{dataset.folder}: no arc ring has {MIN_RING} views or more, so there is no background "
                          f"model; use masks 'none' (or a scan whose cameras give alpha masks)")
    for name in blank:
        _save_mask(folder, name, np.zeros(images[0].shape[:2], np.uint8))
    return {"from": "rings", "rings": modelled, "views_without_model": len(blank),
            "object_share_median": float(np.median(share))}


def _read_photo(path: Path, width: int, height: int) -> np.ndarray:
    from PIL import Image, UnidentifiedImageError

    try:
        with Image.open(path) as im:
            photo = np.asarray(im.convert("RGB"))
    except (OSError, UnidentifiedImageError) as exc:
        raise RefineError(f"{path}: cannot read the background photo ({exc})") from None
    if photo.shape[:2] != (height, width):
        raise RefineError(f"{path}: the background photo is {photo.shape[1]}x{photo.shape[0]}, the scan's views are "
                          f"{width}x{height}; take it with the scan's camera and size")
    return photo


def _photo_masks(dataset: Any, folder: Path, photos: list[Path], threshold: float = 12.0) -> dict[str, Any]:
    """COLMAP masks from photos of the empty rig (object_mask against them): one photo for every
    view, or one per arc ring in ascending arc order (the camera sees another part of the room on
    each ring); a view with no arc angle then gets an empty mask. Returns the report's words."""
    from PIL import Image

    cam = dataset.intrinsics
    backgrounds = [_read_photo(Path(p), cam.width, cam.height) for p in photos]
    groups, loose = rings(dataset)
    if len(backgrounds) == 1:
        pairs = [(f, backgrounds[0]) for f in dataset.frames]
        blank = []
    elif len(backgrounds) == len(groups):
        pairs = [(f, photo) for ring, photo in zip(groups, backgrounds) for f in ring]
        blank = [f.file_path for f in loose]
    else:
        arcs = ", ".join(f"{float(r[0].arcscan.get('arc_cmd', r[0].arcscan.get('arc'))):g}" for r in groups)
        raise RefineError(f"{dataset.folder}: {len(backgrounds)} background photos for {len(groups)} arc rings "
                          f"(arc {arcs} deg): give one photo for every view, or one per ring in ascending arc order")
    share = []
    for frame, photo in pairs:
        with Image.open(dataset.folder / frame.file_path) as im:
            view = np.asarray(im.convert("RGB"))
        if view.shape != photo.shape:
            raise RefineError(f"{dataset.folder / frame.file_path}: {view.shape[1]}x{view.shape[0]}, the background "
                              f"photos are {photo.shape[1]}x{photo.shape[0]}")
        mask = object_mask(view, photo, threshold)
        _save_mask(folder, frame.file_path, mask.astype(np.uint8) * 255)
        share.append(float(mask.mean()))
    for name in blank:
        _save_mask(folder, name, np.zeros((cam.height, cam.width), np.uint8))
    return {"from": "photos", "photos": len(backgrounds), "rings": len(groups), "views_without_model": len(blank),
            "object_share_median": float(np.median(share))}


def _write_masks(dataset: Any, folder: Path, masks: str,
                 background: list[Path] | tuple[Path, ...] = ()) -> tuple[Path | None, dict[str, Any]]:
    """COLMAP's mask folder for `masks` (MASKS) and the report's word on them: {"masks": which was
    used, "mask_model": the background model's counts, when it was used}. With `background`
    photos of the empty rig the masks are against them (masks "auto" or "background")."""
    if masks not in MASKS:
        raise RefineError(f"poses refine: masks must be one of {', '.join(MASKS)}, got {masks!r}")
    if background:
        if masks not in ("auto", "background"):
            raise RefineError(f"poses refine: background photos make background masks; masks {masks!r} cannot "
                              f"use them (give masks 'background' or 'auto')")
        return folder, {"masks": "background", "mask_model": _photo_masks(dataset, folder, list(background))}
    if masks == "auto":
        if all("alpha_path" in f.arcscan for f in dataset.frames):
            masks = "alpha"
        elif any(len(ring) >= MIN_RING for ring in rings(dataset)[0]):
            masks = "background"
        else:
            return None, {"masks": "none", "mask_model": f"no alpha images and no arc ring of {MIN_RING} views"}
    if masks == "none":
        return None, {"masks": "none"}
    if masks == "alpha":
        _alpha_masks(dataset, folder)
        return folder, {"masks": "alpha"}
    return folder, {"masks": "background", "mask_model": _background_masks(dataset, folder)}


def _match(db: Path, dataset: Any, threads: int, seed: int = 0) -> str:
    """Exhaustive on a small scan; above it, each view with its nearest views by the rig's centres
    (written to the database as position priors, which COLMAP's spatial matcher reads)."""
    import pycolmap

    from hostd.dataset import colmap_matching_options

    matching, verification = colmap_matching_options(threads, seed)
    if len(dataset.frames) <= EXHAUSTIVE_UP_TO:
        pycolmap.match_exhaustive(db, matching_options=matching, verification_options=verification,
                                  device=pycolmap.Device.cpu)
        return "exhaustive"
    centres = {f.file_path: f.transform_matrix[:3, 3] for f in dataset.frames}
    database = pycolmap.Database.open(db)
    try:
        for image in database.read_all_images():
            prior = pycolmap.PosePrior()
            prior.corr_data_id = image.data_id
            prior.position = centres[image.name]
            prior.coordinate_system = pycolmap.PosePriorCoordinateSystem.CARTESIAN
            database.write_pose_prior(prior)
    finally:
        database.close()
    pairing = pycolmap.SpatialPairingOptions()
    pairing.ignore_z, pairing.max_num_neighbors, pairing.num_threads = False, NEIGHBOURS, threads
    pairing.max_distance = 1e9
    pycolmap.match_spatial(db, matching_options=matching, pairing_options=pairing,
                           verification_options=verification, device=pycolmap.Device.cpu)
    return f"{NEIGHBOURS} nearest views"


def _rig_reconstruction(db: Path, rig: dict[str, np.ndarray]) -> Any:
    import pycolmap

    rec = pycolmap.Reconstruction()
    database = pycolmap.Database.open(db)
    try:
        for camera in database.read_all_cameras():
            rec.add_camera_with_trivial_rig(camera)
        for image in database.read_all_images():
            rot, t = _w2c(rig[image.name])
            rec.add_image_with_trivial_frame(
                pycolmap.Image(name=image.name, camera_id=image.camera_id, image_id=image.image_id),
                pycolmap.Rigid3d(pycolmap.Rotation3d(rot), t))
    finally:
        database.close()
    return rec


def _observations(image: Any) -> int:
    return sum(1 for p in image.points2D if p.has_point3D())


def _rig_colmap(dataset: Any, work: Path, rig: dict[str, np.ndarray], threads: int, prior_mm: float,
                intrinsics: str = "focal", masks: str = "auto",
                background: tuple[Path, ...] = (), principal_from_rig: bool = False,
                seed: int = 0, rig_prior: str = "fitted", distortion: str = "held") -> tuple[Any, dict[str, Any]]:
    """Triangulate from the rig poses, adjust with the rig centres as priors (twice: the second
    triangulation uses the adjusted poses and focal length, with COLMAP's usual 4 px bounds; with
    `intrinsics` "principal" a third adjustment frees the principal point too), then with
    `rig_prior` "fitted" once more with the fitted rig's centres as the priors (_fitted_rig_prior).

    Why the last one: on the 96-view hobby scan the edge-on rings (|arc| >= 60 deg) ended 0.67-1.34
    mm off (ring medians) against 0.26 mm for the rest, almost all of it across the view (a camera
    moved up or sideways and turned by 0.10 deg a mm, about a point near the object: correlation
    -1.00), not along it. Their views have 80-200 points (1300 on the others) on tracks of 6-15
    views (26), on a band 50-125 px tall: a camera can swing about them at little cost, and the 30
    mm kinematic priors do not hold it. The rig fitted to the same poses puts those views within
    0.15 mm of the truth, since it is fitted to all of them together."""
    import pycolmap

    from hostd.dataset import colmap_features

    mask_path, mask_info = _write_masks(dataset, work / "masks", masks, background)
    # One extraction thread: with more, COLMAP numbers the images in the order their features come
    # out, which changes from run to run, and so does everything after (the pairs, the tracks).
    db = colmap_features(dataset, work, 1, mask_path=mask_path, match=False, camera_model="RADIAL")
    if distortion == "k1":
        _simple_radial(db)
    pycolmap.set_random_seed(seed)
    matching = _match(db, dataset, threads, seed)
    rec = _rig_reconstruction(db, rig)
    tri = pycolmap.IncrementalPipelineOptions()
    # The triangulation's and the adjustments' solver on one thread: Ceres on two sums its parts
    # in whichever order they finish, and the poses came out up to 0.01 apart from run to run.
    tri.num_threads = 1
    tri.random_seed = tri.triangulation.random_seed = seed
    tri.ba_refine_focal_length = tri.ba_refine_principal_point = tri.ba_refine_extra_params = False
    # The rig poses are off by a few pixels' worth (about 4.5 px at 320x240 on the hobby rig), so
    # the first triangulation accepts twice COLMAP's usual reprojection error.
    tri.triangulation.merge_max_reproj_error = tri.triangulation.complete_max_reproj_error = 8.0
    tri.triangulation.create_max_angle_error = 4.0
    (work / "model").mkdir(exist_ok=True)
    rec = pycolmap.triangulate_points(rec, db, dataset.folder, work / "model", options=tri)
    first = {"points": rec.num_points3D(), "reprojection_px": float(rec.compute_mean_reprojection_error())}
    sigma: dict[str, float] = {}
    adjuster, last = None, (rig, prior_mm, False)
    for round_ in range(2 if intrinsics == "focal" else 3):
        # The focal length from the second round: a focal length fitted to wrong poses is wrong.
        # The principal point is held by default: fitted on a 48-view hobby scan it came out 5 px
        # off (cy 113, true 118); "principal" frees it last, on the settled poses (on 96 views at
        # 640x480: 328.3, 235.5 for a true 326, 236). The distortion stays held: freed, k2 came out
        # -9.6 for a true 0.02, with no features far enough out on an object in mid-frame.
        adjuster = _adjust(rec, rig, prior_mm, focal=round_ > 0, principal=round_ == 2,
                           k1=distortion == "k1" and round_ > 0)
        last = (rig, prior_mm, round_ == 2)
        if adjuster is None:
            break
        if round_ == 2:
            sigma = _intrinsics_sigma(rec, adjuster)
        if round_ == 0:
            tri.triangulation.merge_max_reproj_error = tri.triangulation.complete_max_reproj_error = 4.0
            tri.triangulation.create_max_angle_error = 2.0
            rec = pycolmap.triangulate_points(rec, db, dataset.folder, work / "model", clear_points=True, options=tri)
    info = {"matching": matching, **mask_info, "first_triangulation": first}
    if rig_prior == "fitted":
        model, info["rig_prior"] = _fitted_rig_prior(dataset, rec)
        if model is not None:
            adjuster = _adjust(rec, model, info["rig_prior"]["sigma_mm"], focal=True, principal=intrinsics == "principal",
                               k1=distortion == "k1")
            last = (model, info["rig_prior"]["sigma_mm"], intrinsics == "principal")
            if adjuster is not None and intrinsics == "principal":
                sigma = _intrinsics_sigma(rec, adjuster)
    else:
        info["rig_prior"] = {"used": False, "why": "rig_prior 'kinematic': the configured rig's centres only"}
    if distortion == "k1":
        info["distortion"] = _fit_k1(rec, adjuster, last, dataset.intrinsics.k1)
    if sigma:
        info["intrinsics_sigma"] = sigma
    if principal_from_rig:
        info["principal_from_rig"] = _turn_into_principal(dataset, rec)
    return rec, info


def _adjust(rec: Any, rig: dict[str, np.ndarray], prior_mm: float, focal: bool,
            principal: bool, k1: bool = False) -> Any:
    """One bundle adjustment of the registered views' poses and the points (and the focal length,
    principal point, the distortion's one term of a SIMPLE_RADIAL camera when asked) with the
    rig's camera centres as priors; the adjuster, or None with fewer than 3 views to adjust."""
    import pycolmap

    options = pycolmap.BundleAdjustmentOptions()
    options.refine_focal_length = focal
    options.refine_principal_point = principal
    options.refine_extra_params = k1
    options.print_summary = False
    options.ceres.loss_function_type = pycolmap.LossFunctionType.CAUCHY
    options.ceres.solver_options.max_num_iterations = 300
    options.ceres.solver_options.num_threads = 1  # see _rig_colmap: more threads, other poses
    config = pycolmap.BundleAdjustmentConfig()
    priors = []
    for image_id, image in rec.images.items():
        if _observations(image) < MIN_OBSERVATIONS:
            continue
        config.add_image(image_id)
        prior = pycolmap.PosePrior()
        prior.corr_data_id = image.data_id
        prior.position = rig[image.name][:3, 3]
        prior.position_covariance = np.eye(3) * (prior_mm / 1000.0) ** 2
        prior.coordinate_system = pycolmap.PosePriorCoordinateSystem.CARTESIAN
        priors.append(prior)
    if len(priors) < 3:
        return None
    adjuster = pycolmap.create_pose_prior_ceres_bundle_adjuster(
        options, pycolmap.PosePriorBundleAdjustmentOptions(), config, priors, rec)
    summary = adjuster.solve()
    if not summary.is_solution_usable():
        raise RefineError(f"bundle adjustment failed ({summary.termination_type}); kinematic poses kept")
    return adjuster


_LENS = ("fl_x", "fl_y", "cx", "cy", "k1", "k2", "p1", "p2")


def _given_lens(dataset: Any, camera: Path | str) -> dict[str, Any]:
    """refine's `camera`: the calibrated camera of the geometry config `camera`, at the dataset's
    image size, made the dataset's intrinsics (what features, triangulation and adjustments start
    from; the distortion is then held unless distortion "k1"; the adjustment's camera is RADIAL,
    so the file's p1, p2 are written with the lens but take no part in it); the report's words.
    Refused by name where the file has no calibrated camera or one of another shape of image."""
    import tomllib

    from hostd.geometry import GeometryError, load_geometry

    path = Path(camera)
    try:
        table = tomllib.loads(path.read_text()).get("geometry", {}).get("camera", {})
        own = load_geometry(path).camera
    except FileNotFoundError:
        raise RefineError(f"{path}: no such camera file") from None
    except (OSError, tomllib.TOMLDecodeError, GeometryError, AttributeError) as exc:
        raise RefineError(f"{path}: not a camera file ({exc})") from None
    if not isinstance(table, dict) or "fl_x" not in table:
        raise RefineError(f"{path}: no calibrated camera ([geometry.camera] fl_x ...: what arcscan camera calibrate "
                          f"writes)")
    cam = dataset.intrinsics
    if abs(own.width * cam.height - own.height * cam.width) > 0.01 * own.width * cam.height:
        raise RefineError(f"{path}: the camera was calibrated at {own.width}x{own.height}, the scan's images are "
                          f"{cam.width}x{cam.height}, another shape: not this camera's lens")
    dataset.intrinsics = own.scaled(cam.width, cam.height)
    return {"from": str(path), **{k: float(getattr(dataset.intrinsics, k)) for k in _LENS}}


def _check_k1_lens(dataset: Any) -> None:
    """distortion "k1" fits k1 with the other terms at 0: refused by name on a lens that has them
    (one from `arcscan camera calibrate`, to be held as it is)."""
    cam = dataset.intrinsics
    others = {k: getattr(cam, k) for k in ("k2", "p1", "p2") if getattr(cam, k) != 0.0}
    if others:
        listed = ", ".join(f"{k} {v:g}" for k, v in others.items())
        raise RefineError(f"{dataset.folder}: distortion 'k1' fits k1 alone with k2, p1 and p2 at 0, but the dataset's "
                          f"lens has {listed} (a calibrated lens?); hold it with distortion 'held'")


def _simple_radial(db: Path) -> None:
    """The database's one camera as COLMAP's SIMPLE_RADIAL (f, cx, cy, k1) from the RADIAL one
    colmap_features wrote (f, cx, cy, k1, k2 with k2 0, _check_k1_lens): extra params then means k1
    alone."""
    import pycolmap

    database = pycolmap.Database.open(db)
    try:
        for camera in database.read_all_cameras():
            f, cx, cy, k1 = (float(v) for v in camera.params[:4])
            simple = pycolmap.Camera(model="SIMPLE_RADIAL", width=camera.width, height=camera.height,
                                     params=[f, cx, cy, k1], camera_id=camera.camera_id)
            simple.has_prior_focal_length = camera.has_prior_focal_length
            database.update_camera(simple)
    finally:
        database.close()


def _fit_k1(rec: Any, adjuster: Any, last: tuple[dict[str, np.ndarray], float, bool],
            held: float) -> dict[str, Any]:
    """distortion "k1": the k1 the adjustments found (the camera's last parameter), kept within
    K1_MAX and K1_MAX_SIGMA; else set back to the dataset's (`held`) and the last adjustment
    (`last`: its priors, their sigma, whether it freed the principal point) run again with it
    held. The report's words."""
    camera = next(iter(rec.cameras.values()))
    k1 = float(camera.params[3])
    sd = None if adjuster is None else _camera_sigma(rec, adjuster)
    sigma = None if sd is None else float(sd[-1])  # the freed parameters in order: k1 the last
    found = {"fitted": "k1", "k1": k1, "k1_sigma": sigma, "bound": {"k1_abs": K1_MAX, "k1_sigma": K1_MAX_SIGMA}}
    why = None
    if adjuster is None:
        why = "no adjustment ran (fewer than 3 views)"
    elif not abs(k1) <= K1_MAX:
        why = f"k1 {k1:+.4f} is beyond the bound +-{K1_MAX}"
    elif sigma is None:
        why = "COLMAP gave no covariance to tell k1's uncertainty"
    elif not sigma <= K1_MAX_SIGMA:
        why = f"k1 {k1:+.4f} has a 1-sigma of {sigma:.4f}, above the bound {K1_MAX_SIGMA}"
    if why is None:
        return {"used": True, **found}
    params = np.array(camera.params, dtype=np.float64)
    params[3] = held
    camera.params = params
    if adjuster is not None:
        priors, prior_mm, principal = last
        _adjust(rec, priors, prior_mm, focal=True, principal=principal)
    return {"used": False, "why": f"{why}; the lens's distortion stays the dataset's, the poses adjusted again "
                                  f"with it", **found}


def _registered_poses(rec: Any) -> tuple[dict[str, Any], dict[str, np.ndarray]]:
    """The model's registered images and their camera-to-world poses (the model's frame), by name."""
    images = {im.name: im for im in rec.images.values() if im.has_pose and _observations(im) >= MIN_OBSERVATIONS}
    poses = {}
    for name, image in images.items():
        m = np.asarray(image.cam_from_world().matrix())
        poses[name] = _c2w(m[:, :3], m[:, 3])
    return images, poses


def _fitted_rig_prior(dataset: Any, rec: Any) -> tuple[dict[str, np.ndarray] | None, dict[str, Any]]:
    """The rig's model fitted to the adjusted poses (hostd.calibration.fit_rig, as rig calibrate
    fits it, in the model's frame): each view's pose as the fitted rig puts it, and the report's
    words; (None, why) where the fit is refused. The fit's centre residual (median, at least
    RIG_PRIOR_MIN_MM) is the prior's sigma, so a rig its model fits badly holds the views loosely."""
    from hostd.calibration import CalibrationError, fit_rig
    from hostd.geometry import GeometryError, RigGeometry

    _, poses = _registered_poses(rec)
    try:
        believed = RigGeometry.from_dict(dataset.meta["geometry"])
        cal = fit_rig(dataset.frames, poses, believed)
    except KeyError:
        return None, {"used": False, "why": "the dataset records no rig geometry (arcscan.geometry)"}
    except (CalibrationError, GeometryError) as exc:
        return None, {"used": False, "why": str(exc)}
    residual = cal.report["residual"]
    sigma = max(RIG_PRIOR_MIN_MM, float(residual["centre_mm_median"]))
    moved = [1000.0 * float(np.linalg.norm(cal.poses[k][:3, 3] - poses[k][:3, 3])) for k in poses]
    return cal.poses, {"used": True, "sigma_mm": sigma, "fit_residual": residual,
                       "model_to_adjusted_mm": _stats(moved)}


def _turn_into_principal(dataset: Any, rec: Any) -> dict[str, Any]:
    """--principal-from-rig on the adjusted model: the shared turn of the cameras against the rig's
    model (`_principal_from_rig`) moved into the camera's principal point and out of every
    registered view's pose. No adjustment follows: one more with the principal point held there
    gave 0.042 and 0.060 deg, 0.483 and 0.61 mm in two runs on tg96, no better than without it
    (0.043-0.061 deg, and centres from 0.436 to 0.675 mm from run to run)."""
    import pycolmap

    camera = next(iter(rec.cameras.values()))
    images, poses = _registered_poses(rec)
    f, cx, cy = (float(v) for v in camera.params[:3])
    fitted = {"fl_x": f, "fl_y": f, "cx": cx, "cy": cy}
    info = _principal_from_rig(dataset, poses, sorted(poses), fitted)
    if not info["used"]:
        return info
    params = np.array(camera.params, dtype=np.float64)
    params[1], params[2] = fitted["cx"], fitted["cy"]
    camera.params = params
    for name, image in images.items():
        rot, t = _w2c(poses[name])
        rec.frames[image.frame_id].rig_from_world = pycolmap.Rigid3d(pycolmap.Rotation3d(rot), t)
    return info


def _principal_from_rig(dataset: Any, poses: dict[str, np.ndarray], registered: list[str],
                        fitted: dict[str, float]) -> dict[str, Any]:
    """Take the camera's shared turn out of the refined poses and into the principal point.

    A principal point off by a few pixels and a turn of every camera by as much are nearly the
    same to the images (on an object in mid-frame, a 6 px shift differs from the turn by under
    0.1 px at the object's edge), so with the principal point held the adjustment turns every
    camera instead (0.35 deg on the hobby rig's 6, -4 px), and freed, it lands 2 px off. The rig
    tells them apart: its model (hostd.calibration.fit_rig: the arc zero, pivot, servo and
    backlash fitted to these poses, with a similarity) has the camera looking along the arc's
    radius, so the turn the fit finds on top of the model is taken as the principal point's.
    `poses` (registered views) and `fitted` (the principal point) are changed in place; returns
    the report's words. A camera really turned on its mount is then taken for a principal point
    (the images cannot tell, and a field trained on either sees the same rays). Where the rig fit
    is refused (no capture order, too few views, degenerate coverage) nothing changes and the
    report says why; so it is where the model fits the poses worse than PRINCIPAL_MAX_FIT_MM or
    PRINCIPAL_MAX_FIT_DEG (the report then gives the turn found, its sigma and the fit's residual)."""
    from dataclasses import replace

    from hostd.calibration import CalibrationError, _rot, fit_rig, unturned_principal_point
    from hostd.geometry import GeometryError, RigGeometry

    try:
        believed = RigGeometry.from_dict(dataset.meta["geometry"])
        cal = fit_rig(dataset.frames, {k: poses[k] for k in registered}, believed)
    except KeyError:
        return {"used": False, "why": "the dataset records no rig geometry (arcscan.geometry)"}
    except (CalibrationError, GeometryError) as exc:
        return {"used": False, "why": str(exc)}
    turn = np.asarray(cal.report["camera_mount_rotvec"], dtype=np.float64)
    residual = cal.report["residual"]
    found = {"turn_deg": [float(v) for v in np.degrees(turn)],
             "turn_sigma_deg": [float(v) for v in np.degrees(cal.report["camera_mount_sigma"])],
             "rig_residual": residual,
             "bound": {"centre_mm_median": PRINCIPAL_MAX_FIT_MM, "rotation_deg_median": PRINCIPAL_MAX_FIT_DEG}}
    over = [f"{mm:.2f} mm (bound {PRINCIPAL_MAX_FIT_MM} mm)" for mm in [residual["centre_mm_median"]]
            if not mm <= PRINCIPAL_MAX_FIT_MM]
    over += [f"{deg:.3f} deg (bound {PRINCIPAL_MAX_FIT_DEG} deg)" for deg in [residual["rotation_deg_median"]]
             if not deg <= PRINCIPAL_MAX_FIT_DEG]
    if over:
        return {"used": False, "why": f"the rig's model fits the refined poses with {' and '.join(over)}, "
                                      "too poorly to tell the cameras' shared turn from its own misfit; "
                                      "the principal point stays", **found}
    camera = replace(dataset.intrinsics, **fitted)
    cx, cy = unturned_principal_point(turn, camera)
    back = _rot(turn).T
    for k in registered:
        poses[k] = poses[k].copy()
        poses[k][:3, :3] = poses[k][:3, :3] @ back
    before = {"cx": float(camera.cx), "cy": float(camera.cy)}
    fitted.update(cx=cx, cy=cy)
    return {"used": True, **found, "principal_before": before}


def _camera_sigma(rec: Any, adjuster: Any) -> np.ndarray | None:
    """1-sigma of the camera's freed parameters, in their order (f, cx, cy, k1 as freed), from the
    last adjustment's covariance, scaled by the residuals' own spread (COLMAP's covariance takes a
    1 px error a point); None when COLMAP cannot estimate it."""
    import pycolmap

    try:
        cov = pycolmap.estimate_ba_covariance(pycolmap.BACovarianceOptions(), rec, adjuster)
        camera = next(iter(rec.cameras.values()))
        block = None if cov is None else cov.get_other_params_cov(camera.params)
    except (RuntimeError, TypeError, ValueError) as exc:
        log.info("poses refine: no covariance of the intrinsics (%s)", exc)
        return None
    if block is None or np.ndim(block) != 2 or len(block) < 1:
        return None
    rms = float(rec.compute_mean_reprojection_error())
    return np.sqrt(np.clip(np.diag(np.asarray(block)), 0.0, None)) * max(rms, 1e-6)


def _intrinsics_sigma(rec: Any, adjuster: Any) -> dict[str, float]:
    """1-sigma of the focal length and principal point (px) of an adjustment that freed them
    (`_camera_sigma`); empty when COLMAP cannot estimate it."""
    sd = _camera_sigma(rec, adjuster)
    if sd is None or len(sd) not in (3, 4):  # f, cx, cy (and a freed k1 last)
        return {}
    return {"fl_x": float(sd[0]), "fl_y": float(sd[0]), "cx": float(sd[1]), "cy": float(sd[2])}


def _colmap_alone(dataset: Any, work: Path, threads: int, masks: str = "auto",
                  background: tuple[Path, ...] = (), seed: int = 0) -> tuple[Any, dict[str, Any]]:
    """COLMAP's own incremental mapping (hostd.dataset.colmap_model: the dataset's intrinsics, the
    focal length refined), repeatable as rig+colmap is (seeded with `seed`)."""
    from hostd.dataset import colmap_model

    mask_path, mask_info = _write_masks(dataset, work / "masks", masks, background)
    rec = colmap_model(dataset, work, threads, mask_path=mask_path, refine_focal_length=True, seed=seed)
    if rec is None:
        raise RefineError("COLMAP made no model from the images (too few views or matches); kinematic poses kept")
    return rec, {"matching": "exhaustive", **mask_info}


WORK = ".poses_work"  # in the scan's folder, where a refine without a workdir keeps COLMAP's files


@contextlib.contextmanager
def _work_folder(scan: Path, workdir: Path | str | None) -> Any:
    """The folder COLMAP works in: `workdir` as given (the caller's to clear), else SCAN/.poses_work,
    locked while in use, emptied first (what a refine killed mid-way left) and removed however it
    ends; beside the scan rather than in /tmp, so a kill -9 leaves nothing there, and the next
    refine of the scan cleans it."""
    import fcntl

    if workdir is not None:
        work = Path(workdir)
        work.mkdir(parents=True, exist_ok=True)
        yield work
        return
    work = scan / WORK
    try:
        work.mkdir(exist_ok=True)
        fd = os.open(work, os.O_RDONLY)
    except OSError as exc:
        raise RefineError(f"{work}: cannot make the refine's work folder in the scan ({exc.strerror}); "
                          f"give --workdir DIR") from exc
    try:
        try:
            fcntl.flock(fd, fcntl.LOCK_EX | fcntl.LOCK_NB)
        except BlockingIOError:
            raise RefineError(f"{work}: another poses refine of this scan is working in it; wait for it to end "
                              f"(or give --workdir DIR)") from None
        for stale in work.iterdir():
            if stale.is_dir() and not stale.is_symlink():
                shutil.rmtree(stale)
            else:
                stale.unlink()
        try:
            yield work
        finally:
            shutil.rmtree(work, ignore_errors=True)
    finally:
        os.close(fd)


def refine(folder: Path | str, method: str = "rig+colmap", workdir: Path | str | None = None, threads: int = 1,
           bounds: RefineBounds = RefineBounds(), prior_mm: float = 30.0, intrinsics: str = "focal",
           masks: str = "auto", background: list[Path | str] | tuple[Path | str, ...] = (),
           principal_from_rig: bool = False, seed: int = 0, rig_prior: str = "fitted",
           distortion: str = "held", camera: Path | str | None = None) -> RefineResult:
    """Refined poses of the dataset in `folder` (nothing written), or RefineError naming the bound
    a solution broke. The report has the registered views, reprojection error, change against the
    kinematics and, when the dataset has a transforms_true.json, the error against the truth
    before and after (hostd.commands.poses.pose_error).

    `principal_from_rig` (rig+colmap): after the adjustment, fit the rig's model to the refined
    poses (as rig calibrate does, hostd.calibration.fit_rig) and move the one turn every camera
    shares against it into the principal point (`_principal_from_rig`, `_turn_into_principal`).

    `rig_prior` (rig+colmap): "fitted" ends with an adjustment whose priors are the rig's model
    fitted to the adjusted poses (`_fitted_rig_prior`; the report's `rig_prior` block says with
    what sigma, or why the fit was refused and the kinematic priors stayed); "kinematic" leaves
    the configured rig's centres (`prior_mm`) the only priors.

    `seed` seeds COLMAP's random sampling (the two-view checks' and the triangulation's RANSAC):
    the same input and seed give the same poses, whatever the threads (`threads` is the matcher's;
    the features are extracted and the solver runs on one, since more reorder their results).

    `distortion` (rig+colmap, DISTORTIONS): "k1" fits the lens's first radial term with the focal
    length (`_fit_k1`), written as the refined file's k1; refused beyond K1_MAX or K1_MAX_SIGMA,
    the report's `intrinsics.distortion` says why and k1 stays the dataset's.

    `camera`: a geometry config with a calibrated camera (`arcscan camera calibrate`'s file, or a
    rig calibration): its lens (focal length, principal point and distortion, at the images' size)
    in place of the dataset's, the distortion held (`_given_lens`), as a scan taken with that
    camera configured would have it; the written file has the whole lens, the refine's fit on it."""
    from hostd.commands.poses import pose_error, umeyama
    from hostd.dataset import TRUE_TRANSFORMS, load_dataset, load_truth

    if method not in METHODS:
        raise RefineError(f"poses refine: method must be one of {', '.join(METHODS)}, got {method!r}")
    if intrinsics not in INTRINSICS:
        raise RefineError(f"poses refine: intrinsics must be one of {', '.join(INTRINSICS)}, got {intrinsics!r}")
    if masks not in MASKS:
        raise RefineError(f"poses refine: masks must be one of {', '.join(MASKS)}, got {masks!r}")
    if rig_prior not in RIG_PRIORS:
        raise RefineError(f"poses refine: rig_prior must be one of {', '.join(RIG_PRIORS)}, got {rig_prior!r}")
    if distortion not in DISTORTIONS:
        raise RefineError(f"poses refine: distortion must be one of {', '.join(DISTORTIONS)}, got {distortion!r}")
    if distortion != "held" and method != "rig+colmap":
        raise RefineError(f"poses refine: distortion {distortion!r} is fitted by rig+colmap only, not {method}")
    if intrinsics == "principal-from-rig":
        intrinsics, principal_from_rig = "focal", True
    if isinstance(seed, bool) or not isinstance(seed, int) or not 0 <= seed < 2**31:
        raise RefineError(f"poses refine: seed must be a whole number from 0 to 2147483647, got {seed!r}")
    if not math.isfinite(prior_mm) or prior_mm <= 0:
        raise RefineError(f"poses refine: prior_mm must be a positive number, got {prior_mm!r}")
    photos = tuple(Path(p) for p in background)
    if photos and masks not in ("auto", "background"):
        raise RefineError(f"poses refine: background photos make background masks; masks {masks!r} cannot use "
                          f"them (give masks 'background' or 'auto')")
    for photo in photos:
        if not photo.is_file():
            raise RefineError(f"{photo}: no such background photo")
    dataset = load_dataset(folder)
    lens = _given_lens(dataset, camera) if camera is not None else None
    if distortion == "k1":
        _check_k1_lens(dataset)
    rig = {f.file_path: f.transform_matrix for f in dataset.frames}
    n = len(rig)
    need = max(bounds.min_registered, math.ceil(bounds.min_registered_share * n))
    report: dict[str, Any] = {"method": method, "views": n, "bounds": asdict(bounds)}
    if lens is not None:
        report["lens"] = lens
    fitted: dict[str, float] = {}
    if method == "rig":
        poses, registered = dict(rig), list(rig)
        report.update(registered=n, reprojection_px=None)
    else:
        if n < need:
            raise RefineError(f"{dataset.folder}: {n} views, {need} needed to refine (min_registered "
                              f"{bounds.min_registered}, share {bounds.min_registered_share}); kinematic poses kept")
        with _work_folder(dataset.folder, workdir) as work:
            if method == "rig+colmap":
                rec, info = _rig_colmap(dataset, work, rig, threads, prior_mm, intrinsics, masks, photos,
                                        principal_from_rig, seed, rig_prior, distortion)
            else:
                rec, info = _colmap_alone(dataset, work, threads, masks, photos, seed)
            report.update(info)
            found = {im.name: im for im in rec.images.values()
                     if im.has_pose and _observations(im) >= MIN_OBSERVATIONS and im.name in rig}
            registered = sorted(found)
            report["registered"] = len(registered)
            report["points"] = rec.num_points3D()
            if len(registered) < need:
                raise RefineError(f"{dataset.folder}: only {len(registered)} of {n} views registered "
                                  f"(at least {MIN_OBSERVATIONS} points each), {need} needed: too few views or "
                                  f"matches (textureless object, garbage images?); kinematic poses kept")
            err = float(rec.compute_mean_reprojection_error())
            report["reprojection_px"] = err
            if not err <= bounds.max_reprojection_px:
                raise RefineError(f"{dataset.folder}: mean reprojection error {err:.2f} px is above the bound "
                                  f"{bounds.max_reprojection_px} px; kinematic poses kept")
            solved = {}
            for name, image in found.items():
                m = np.asarray(image.cam_from_world().matrix())
                solved[name] = _c2w(m[:, :3], m[:, 3])
            camera = next(iter(rec.cameras.values()))
            focal = float(camera.params[0])
            if abs(focal - dataset.intrinsics.fl_x) > 1e-9:
                scale_f = focal / ((dataset.intrinsics.fl_x + dataset.intrinsics.fl_y) / 2.0)
                fitted = {"fl_x": dataset.intrinsics.fl_x * scale_f, "fl_y": dataset.intrinsics.fl_y * scale_f}
            moved = info.get("principal_from_rig", {}).get("used", False)
            if (intrinsics == "principal" or moved) and method == "rig+colmap":  # RADIAL: f, cx, cy, k1, k2
                fitted.update(cx=float(camera.params[1]), cy=float(camera.params[2]))
            if info.get("distortion", {}).get("used"):  # SIMPLE_RADIAL: f, cx, cy, k1
                fitted["k1"] = float(camera.params[3])
        # Back onto the rig: the similarity that best puts the solved centres on the kinematic ones.
        src = np.stack([solved[k][:3, 3] for k in registered])
        dst = np.stack([rig[k][:3, 3] for k in registered])
        s, rot, shift = umeyama(src, dst)
        poses = dict(rig)
        for k in registered:
            c2w = np.eye(4)
            c2w[:3, :3] = rot @ solved[k][:3, :3]
            c2w[:3, 3] = s * rot @ solved[k][:3, 3] + shift
            poses[k] = c2w
        residual = [1000.0 * float(np.linalg.norm(poses[k][:3, 3] - rig[k][:3, 3])) for k in registered]
        report["alignment"] = {"scale": s, "residual_mm": _stats(residual)}
        if not report["alignment"]["residual_mm"]["median"] <= bounds.max_alignment_mm:
            raise RefineError(f"{dataset.folder}: the refined camera centres are {np.median(residual):.1f} mm (median) "
                              f"from the rig's after the best similarity, above the bound {bounds.max_alignment_mm} mm: "
                              f"the solution disagrees with the kinematics; kinematic poses kept")
    change = {k: (_angle_deg(rig[k][:3, :3], poses[k][:3, :3]), 1000.0 * float(np.linalg.norm(poses[k][:3, 3] - rig[k][:3, 3])))
              for k in rig}
    worst = max(change, key=lambda k: change[k][0])
    if change[worst][0] > bounds.max_rotation_change_deg:
        raise RefineError(f"{dataset.folder}: {worst} would turn {change[worst][0]:.1f} deg from its kinematic rotation, "
                          f"above the bound {bounds.max_rotation_change_deg} deg: the solution disagrees with the "
                          f"kinematics; kinematic poses kept")
    report["change"] = {"rotation_deg": _stats([change[k][0] for k in registered]),
                        "centre_mm": _stats([change[k][1] for k in registered])}
    done = set(registered)
    report["per_frame"] = {k: {"registered": k in done, "rotation_change_deg": change[k][0],
                               "centre_change_mm": change[k][1]} for k in rig}
    sigma = report.pop("intrinsics_sigma", {})
    k1_fit = report.pop("distortion", None)
    given = report.pop("lens", None)
    if fitted or k1_fit or given:
        report["intrinsics"] = {"before": {k: getattr(dataset.intrinsics, k) for k in fitted}, "after": fitted}
        if sigma:  # the adjustment's own 1-sigma: noise only, not the bias of the held distortion
            report["intrinsics"]["sigma"] = {k: v for k, v in sigma.items() if k in fitted}
        if k1_fit:
            report["intrinsics"]["distortion"] = k1_fit
        if given:
            report["intrinsics"]["lens"] = given
    if (dataset.folder / TRUE_TRANSFORMS).is_file():
        truth = {f.file_path: f.transform_matrix for f in load_truth(dataset.folder, check_images=False).frames}
        # Over every view (the unregistered keep their kinematic pose) and over the registered alone.
        report["truth"], report["truth_registered"] = {}, {}
        for key, p in (("before", rig), ("after", poses)):
            for where, names in (("truth", list(rig)), ("truth_registered", registered)):
                if len(names) >= 3:
                    e = pose_error({k: p[k] for k in names}, truth)
                    e.pop("per_frame")
                    report[where][key] = e
    log.info("poses refine %s: %s, %d of %d views registered", dataset.folder, method, len(registered), n)
    if given:  # the whole lens goes into the written file, the fit on top of it
        fitted = {**{k: v for k, v in given.items() if k in _LENS}, **fitted}
    return RefineResult(method, poses, registered, report, fitted)


def output_path(folder: Path | str, name: str = REFINED) -> Path:
    """Where `write_refined` would write, or RefineError when that is not a new file's name."""
    from hostd.dataset import TRANSFORMS, TRUE_TRANSFORMS

    if name in (TRANSFORMS, TRUE_TRANSFORMS) or Path(name).name != name or not name.endswith(".json"):
        raise RefineError(f"poses refine: output name must be a new .json file name in the dataset folder other than "
                          f"{TRANSFORMS} and {TRUE_TRANSFORMS}, got {name!r}")
    out = Path(folder) / name
    if out.exists():
        raise RefineError(f"{out}: already exists; refinement never replaces a file (remove it or give another --out)")
    return out


def write_refined(folder: Path | str, result: RefineResult, name: str = REFINED) -> Path:
    """transforms.json with the refined poses (and focal length) as `name` beside it, each frame's
    change in its arcscan.refine block and the report in the file's. Refuses to replace a file."""
    import json

    from hostd.atomic import atomic_write_json
    from hostd.dataset import TRANSFORMS

    folder = Path(folder)
    out = output_path(folder, name)
    doc = json.loads((folder / TRANSFORMS).read_text())
    doc.update(result.intrinsics)
    if "k1" in result.intrinsics and doc.get("camera_model") == "PINHOLE":
        doc["camera_model"] = "OPENCV"  # a pinhole has no distortion (hostd.dataset refuses one with it)
    for frame in doc["frames"]:
        key = frame["file_path"]
        frame["transform_matrix"] = result.poses[key].tolist()
        frame.setdefault("arcscan", {})["refine"] = result.report["per_frame"][key]
    summary = {k: v for k, v in result.report.items() if k != "per_frame"}
    doc.setdefault("arcscan", {})["refine"] = summary
    return atomic_write_json(out, doc)


__all__ = ["DISTORTIONS", "INTRINSICS", "MASKS", "METHODS", "REFINED", "WORK", "RefineBounds", "RefineError", "RefineResult", "object_mask", "output_path", "refine", "rings",
           "ring_object_masks",
           "write_refined"]
