"""`arcscan poses refine`: on a scan of the imperfect simulated rig (hobby error set) rig+colmap
brings the poses closer to the truth, writes them beside the old ones and nothing else; too few
views, garbage images or a solution past a bound are refused with the reason and nothing written.
"""

from __future__ import annotations

import hashlib
import json
import shutil
from pathlib import Path

import numpy as np
import pytest
from PIL import Image

from hostd.cli import main as arcscan
from hostd.dataset import load_dataset
from hostd.poses_refine import RefineBounds, RefineError, refine

pytest.importorskip("pycolmap")


def _synth(folder: Path, views: int, size: str) -> Path:
    assert arcscan(["synth", "--views", str(views), "--holdout", "0", "--size", size, "--out", str(folder),
                    "--true-geometry", "hobby"]) == 0
    return folder


def _digest(folder: Path) -> dict[str, str]:
    return {p.name: hashlib.sha256(p.read_bytes()).hexdigest() for p in sorted(folder.glob("*.json"))}


@pytest.fixture(scope="module")
def scan(tmp_path_factory) -> Path:
    # 48 views at 320x240: the smallest hobby scan where over half the views register (the
    # arc +-85 deg ring, edge-on to the gear, does not; see README, Poses).
    return _synth(tmp_path_factory.mktemp("refine") / "scan", 48, "320x240")


@pytest.fixture(scope="module")
def refined(scan) -> dict:
    before = _digest(scan)
    assert arcscan(["poses", "refine", str(scan), "--json"]) == 0
    after = _digest(scan)
    assert {k: v for k, v in after.items() if k != "transforms_refined.json"} == before
    return json.loads((scan / "transforms_refined.json").read_text())


def test_rig_colmap_brings_the_hobby_rigs_poses_closer_to_the_truth(refined):
    report = refined["arcscan"]["refine"]
    assert report["method"] == "rig+colmap" and report["views"] == 48
    assert report["masks"] == "alpha"  # the simulated camera gives alpha
    prior = report["rig_prior"]  # the last adjustment's priors: the rig fitted to the adjusted poses
    assert prior["used"] is True and prior["sigma_mm"] == max(0.1, prior["fit_residual"]["centre_mm_median"]), prior
    assert report["registered"] >= 24
    assert report["reprojection_px"] < 1.0
    for where in ("truth", "truth_registered"):
        before, after = report[where]["before"]["aligned"], report[where]["after"]["aligned"]
        # Measured 1.37 -> 0.84-0.91 deg (all views), 1.25 -> 0.73-0.78 (registered).
        assert after["rotation_deg"]["median"] < 0.8 * before["rotation_deg"]["median"], where
    before, after = report["truth_registered"]["before"]["aligned"], report["truth_registered"]["after"]["aligned"]
    # Centres: measured 8.6 -> 7.0-7.6 mm, and 8.58 -> 8.34 in one clean-clone run; COLMAP's
    # result varies from run to run, so only that they get no worse than 0.25 mm (the rotations above are
    # what this small scan's refinement must improve).
    assert after["centre_mm"]["median"] < before["centre_mm"]["median"] + 0.25
    # Back on the rig's frame at its metric scale.
    assert abs(report["alignment"]["scale"] - 1.0) < 0.02
    assert report["alignment"]["residual_mm"]["median"] < 30.0


def test_the_refined_file_is_a_dataset_with_each_frames_change(scan, refined):
    ds = load_dataset(scan, name="transforms_refined.json")
    old = {f.file_path: f for f in load_dataset(scan).frames}
    assert [f.file_path for f in ds.frames] == list(old)
    moved = 0
    for frame in ds.frames:
        change = frame.arcscan["refine"]
        rotation = np.degrees(np.arccos(np.clip(
            (np.trace(old[frame.file_path].transform_matrix[:3, :3].T @ frame.transform_matrix[:3, :3]) - 1) / 2, -1, 1)))
        assert change["rotation_change_deg"] == pytest.approx(rotation, abs=1e-4)
        centre = 1000 * np.linalg.norm(old[frame.file_path].transform_matrix[:3, 3] - frame.transform_matrix[:3, 3])
        assert change["centre_change_mm"] == pytest.approx(centre, abs=1e-4)
        if not change["registered"]:
            assert np.array_equal(frame.transform_matrix, old[frame.file_path].transform_matrix)
        moved += change["registered"]
    assert moved == refined["arcscan"]["refine"]["registered"]


def test_poses_error_reads_the_refined_file_and_agrees_with_the_report(scan, refined, capsys):
    capsys.readouterr()
    assert arcscan(["poses", "error", str(scan), "--poses", str(scan / "transforms_refined.json"), "--json"]) == 0
    measured = json.loads(capsys.readouterr().out)
    after = refined["arcscan"]["refine"]["truth"]["after"]
    assert measured["aligned"]["rotation_deg"]["median"] == pytest.approx(after["aligned"]["rotation_deg"]["median"])
    assert measured["raw"]["centre_mm"]["median"] == pytest.approx(after["raw"]["centre_mm"]["median"])


def test_a_scan_without_alpha_is_refined_with_the_background_models_masks(scan, refined, tmp_path, capsys):
    bare = tmp_path / "bare"
    shutil.copytree(scan, bare, ignore=shutil.ignore_patterns("masks", "transforms_refined*.json"))
    doc = json.loads((bare / "transforms.json").read_text())
    for frame in doc["frames"]:  # what a USB camera's scan looks like
        del frame["arcscan"]["alpha_path"], frame["arcscan"]["alpha_sha256"]
    (bare / "transforms.json").write_text(json.dumps(doc))
    work = tmp_path / "work"
    capsys.readouterr()
    assert arcscan(["poses", "refine", str(bare), "--workdir", str(work)]) == 0
    report = json.loads((bare / "transforms_refined.json").read_text())["arcscan"]["refine"]
    model = report["mask_model"]
    assert report["masks"] == "background" and model["rings"] >= 6
    assert f"features on: background masks ({model['rings']} rings" in capsys.readouterr().out
    covered = []
    for frame in load_dataset(scan).frames:
        mask = np.asarray(Image.open(work / "masks" / f"{frame.file_path}.png")) > 0
        if mask.any():  # a view on a ring too short for a model has none
            alpha = np.asarray(Image.open(scan / frame.arcscan["alpha_path"])) > 0
            covered.append((mask & alpha).sum() / alpha.sum())
    assert len(covered) == report["views"] - model["views_without_model"]
    assert np.median(covered) > 0.97
    # In the white room there is nothing to lose: about as many views as with the alpha masks.
    assert report["registered"] >= refined["arcscan"]["refine"]["registered"] - 4


def test_the_same_scan_and_seed_give_the_same_poses_whatever_the_threads(scan, refined):
    # Unseeded, with the images numbered in the order their features came out and Ceres on two
    # threads, two refines of this scan differed by up to 0.009 in the poses' entries.
    assert arcscan(["poses", "refine", str(scan), "--threads", "2", "--seed", "0", "--out", "again.json"]) == 0
    again = json.loads((scan / "again.json").read_text())
    (scan / "again.json").unlink()
    assert [f["transform_matrix"] for f in again["frames"]] == [f["transform_matrix"] for f in refined["frames"]]
    assert again["fl_x"] == refined["fl_x"]


def test_colmap_alone_gives_the_same_poses_for_the_same_seed_whatever_the_threads(tmp_path):
    # COLMAP's own mapping, as rig+colmap: one extraction thread, seeded RANSAC and mapper, the
    # mapper on one thread. Before, its images were numbered in the order their features came out.
    folder = _synth(tmp_path / "scan", 24, "240x180")
    # It registers 6 of these 24 views, some 16 deg off: the bounds let that through, since what is
    # checked here is that two runs agree, not how good COLMAP alone is on so small a scan.
    bounds = RefineBounds(min_registered_share=0.2, min_registered=5, max_rotation_change_deg=180.0,
                          max_alignment_mm=1000.0)
    first = refine(folder, "colmap", workdir=tmp_path / "w1", threads=1, bounds=bounds, seed=5)
    second = refine(folder, "colmap", workdir=tmp_path / "w2", threads=2, bounds=bounds, seed=5)
    assert first.registered == second.registered and len(first.registered) >= 5
    assert all(np.array_equal(first.poses[k], second.poses[k]) for k in first.poses)
    assert first.intrinsics == second.intrinsics


def test_a_second_refine_never_replaces_the_file(scan, refined, capsys):
    before = _digest(scan)
    assert arcscan(["poses", "refine", str(scan)]) == 1
    assert "already exists; refinement never replaces a file" in capsys.readouterr().err
    assert arcscan(["poses", "refine", str(scan), "--out", "transforms.json"]) == 1
    assert "other than transforms.json" in capsys.readouterr().err
    assert _digest(scan) == before


@pytest.mark.parametrize("bounds, words", [
    (RefineBounds(max_rotation_change_deg=0.5), "from its kinematic rotation, above the bound 0.5 deg"),
    (RefineBounds(max_alignment_mm=1.0), "from the rig's after the best similarity, above the bound 1.0 mm"),
])
def test_a_solution_past_a_bound_is_refused_with_the_reason(scan, refined, bounds, words):
    with pytest.raises(RefineError, match="kinematic poses kept") as err:
        refine(scan, bounds=bounds)
    assert words in str(err.value)


def test_too_few_views_are_refused_and_nothing_written(tmp_path, capsys):
    folder = _synth(tmp_path / "few", 6, "160x120")
    before = _digest(folder)
    capsys.readouterr()
    assert arcscan(["poses", "refine", str(folder)]) == 1
    assert "6 views, 8 needed to refine" in capsys.readouterr().err
    assert _digest(folder) == before


def test_garbage_images_are_refused_and_nothing_written(tmp_path, capsys):
    folder = _synth(tmp_path / "garbage", 12, "160x120")
    doc = json.loads((folder / "transforms.json").read_text())
    rng = np.random.default_rng(0)
    for frame in doc["frames"]:  # noise in place of each photo, recorded as the photo so the dataset checks pass
        path = folder / frame["file_path"]
        Image.fromarray(rng.integers(0, 256, (120, 160, 3), dtype=np.uint8)).save(path)
        frame["arcscan"]["sha256"] = hashlib.sha256(path.read_bytes()).hexdigest()
        frame["arcscan"].pop("alpha_path")
        frame["arcscan"].pop("alpha_sha256")
    (folder / "transforms.json").write_text(json.dumps(doc))
    before = _digest(folder)
    capsys.readouterr()
    assert arcscan(["poses", "refine", str(folder)]) == 1
    err = capsys.readouterr().err
    assert "views registered" in err and "too few views or matches" in err and "kinematic poses kept" in err
    assert _digest(folder) == before


def test_bad_bounds_and_methods_are_named():
    with pytest.raises(RefineError, match="min_registered_share must be at most 1"):
        RefineBounds(min_registered_share=2)
    with pytest.raises(RefineError, match="max_rotation_change_deg must be a number >= 0"):
        RefineBounds(max_rotation_change_deg=float("nan"))
    with pytest.raises(RefineError, match="method must be one of rig, colmap, rig\\+colmap"):
        refine("/nonexistent", method="sfm")
    with pytest.raises(RefineError, match="intrinsics must be one of focal, principal, principal-from-rig, got 'fisheye'"):
        refine("/nonexistent", intrinsics="fisheye")
    with pytest.raises(RefineError, match="masks must be one of auto, alpha, background, none, got 'room'"):
        refine("/nonexistent", masks="room")
    with pytest.raises(RefineError, match="seed must be a whole number from 0 to 2147483647, got -1"):
        refine("/nonexistent", seed=-1)


def test_a_scan_of_over_64_views_is_matched_with_each_views_nearest_and_refined(tmp_path):
    folder = _synth(tmp_path / "wide", 72, "240x180")
    # Measured: 36 of 72 registered, aligned rotation error of those 1.36 -> 0.90 deg. Asked for
    # the principal point from the rig too: on a refine this poor the rig's model fits the poses
    # with 1.97 mm and 0.28 deg, past the bounds, so the principal point stays where it was.
    result = refine(folder, bounds=RefineBounds(min_registered_share=0.4), principal_from_rig=True)
    report = result.report
    assert report["matching"] == "16 nearest views"
    assert report["registered"] >= 29
    before, after = report["truth_registered"]["before"]["aligned"], report["truth_registered"]["after"]["aligned"]
    assert after["rotation_deg"]["median"] < 0.8 * before["rotation_deg"]["median"]
    turn = report["principal_from_rig"]
    assert turn["used"] is False and "too poorly" in turn["why"], turn
    fit = turn["rig_residual"]
    assert fit["centre_mm_median"] > turn["bound"]["centre_mm_median"] or \
        fit["rotation_deg_median"] > turn["bound"]["rotation_deg_median"], turn
    assert set(result.intrinsics) == {"fl_x", "fl_y"}  # the focal refine's camera, its principal point held
    assert not (folder / "transforms_refined.json").exists()  # refine() itself writes nothing
