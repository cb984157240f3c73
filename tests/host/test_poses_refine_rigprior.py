"""rig+colmap's fitted rig prior: the rig's model fitted to the adjusted poses (hostd.calibration.fit_rig)
puts every view where the fitted rig has it, in the adjusted poses' own frame, and those poses are the
last adjustment's priors. The stand-in refinement is the hobby scan's true poses in a frame of their
own with a real refinement's noise, and the edge-on rings (|arc| >= 60 deg) swung about the object
as a refine leaves them (the camera moved across its view by 1.5 mm and turned to keep the object
where it was): the fitted rig must put those views back near the truth, in the stand-in's frame."""

from __future__ import annotations

import json
from pathlib import Path
from types import SimpleNamespace

import numpy as np
import pytest
from scipy.spatial.transform import Rotation

from hostd.calibration import fit_rig
from hostd.cli import main as arcscan
from hostd.commands.poses import pose_error
from hostd.dataset import load_dataset, load_truth
from hostd.geometry import RigGeometry
from hostd.poses_refine import RefineError, _fitted_rig_prior, refine

from test_calibrate_rig import _fake_refinement

SWING_MM = 1.5


def _swing(c2w: np.ndarray, mm: float, rng: np.random.Generator) -> np.ndarray:
    """The camera moved `mm` across its view (a random direction in its x-y plane) and turned about
    the point it looks at (at its distance from the origin), so that point stays where it was."""
    out = c2w.copy()
    angle = rng.uniform(0, 2 * np.pi)
    side = c2w[:3, :3] @ np.array([np.cos(angle), np.sin(angle), 0.0])
    dist = float(np.linalg.norm(c2w[:3, 3]))
    axis = np.cross(c2w[:3, :3] @ np.array([0.0, 0.0, 1.0]), side)  # the turn that swings the camera along `side`
    turn = Rotation.from_rotvec(axis / np.linalg.norm(axis) * (mm / 1000.0) / dist).as_matrix()
    target = c2w[:3, 3] - dist * c2w[:3, 2]  # the point on the optical axis at the origin's distance
    out[:3, :3] = turn @ c2w[:3, :3]
    out[:3, 3] = target + turn @ (c2w[:3, 3] - target)
    return out


@pytest.fixture(scope="module")
def scan(tmp_path_factory: pytest.TempPathFactory) -> Path:
    folder = tmp_path_factory.mktemp("rigprior") / "scan"
    assert arcscan(["synth", "--views", "48", "--holdout", "0", "--size", "80x60", "--out", str(folder),
                    "--true-geometry", "hobby"]) == 0
    path = _fake_refinement(folder, noise_deg=0.02)
    doc = json.loads(path.read_text())
    rng = np.random.default_rng(3)
    for frame in doc["frames"]:
        if abs(frame["arcscan"]["arc"]) >= 60:
            frame["transform_matrix"] = _swing(np.asarray(frame["transform_matrix"]), SWING_MM, rng).tolist()
    path.write_text(json.dumps(doc))
    return folder


def test_the_fitted_rig_puts_the_swung_views_back_in_the_refines_frame(scan: Path) -> None:
    ds = load_dataset(scan, check_images=False)
    refined = {f.file_path: f.transform_matrix for f in load_dataset(scan, check_images=False,
                                                                     name="transforms_refined.json").frames}
    truth = {f.file_path: f.transform_matrix for f in load_truth(scan, check_images=False).frames}
    outer = [f.file_path for f in ds.frames if abs(f.arcscan["arc"]) >= 60]
    assert len(outer) >= 8
    cal = fit_rig(ds.frames, refined, RigGeometry.from_dict(ds.meta["geometry"]))
    assert set(cal.poses) == set(refined)
    before = {r["file_path"]: r["aligned_centre_mm"] for r in pose_error(refined, truth)["per_frame"]}
    after = {r["file_path"]: r["aligned_centre_mm"] for r in pose_error(cal.poses, truth)["per_frame"]}
    assert np.median([before[k] for k in outer]) > 1.2  # the swing, and the stand-in's 0.5 mm noise
    assert np.median([after[k] for k in outer]) < 0.4, np.median([after[k] for k in outer])
    # In the refine's own frame (its 5 mm shift, 2 deg turn, scale 0.995), not the rig's or the truth's:
    # each fitted pose is where the refine has the view, less its errors.
    apart = {k: 1000 * np.linalg.norm(cal.poses[k][:3, 3] - refined[k][:3, 3]) for k in refined}
    inner = [apart[k] for k in refined if k not in outer]
    assert np.median(inner) < 0.6 and max(inner) < 2.0, (np.median(inner), max(inner))
    assert np.median([apart[k] for k in outer]) == pytest.approx(SWING_MM, abs=0.4)
    assert min(1000 * np.linalg.norm(cal.poses[k][:3, 3] - truth[k][:3, 3]) for k in refined) > 2.0
    turned = [np.degrees(Rotation.from_matrix(cal.poses[k][:3, :3].T @ refined[k][:3, :3]).magnitude())
              for k in refined]
    assert np.median(turned) < 0.3, np.median(turned)


def test_without_a_rig_fit_the_prior_is_not_used_and_the_report_says_why(scan: Path) -> None:
    ds = load_dataset(scan, check_images=False)
    no_model = SimpleNamespace(images={})
    bare = SimpleNamespace(meta={}, frames=ds.frames, intrinsics=ds.intrinsics)
    assert _fitted_rig_prior(bare, no_model) == (
        None, {"used": False, "why": "the dataset records no rig geometry (arcscan.geometry)"})
    model, info = _fitted_rig_prior(ds, no_model)  # no registered view
    assert model is None and info["used"] is False and "degenerate coverage" in info["why"], info
    with pytest.raises(RefineError, match="rig_prior must be one of fitted, kinematic"):
        refine(scan, rig_prior="calibrated")
