"""`poses refine --background FILE`: masks against photos of the empty rig (the object is where a
view differs from the photo), one photo for every view or one per arc ring in ascending arc
order. Synthetic turntable sequences in front of a cluttered room, each ring seeing another part
of it; no COLMAP here, except the CLI's refusals, which come before it."""

from __future__ import annotations

import json
from pathlib import Path
from types import SimpleNamespace

import cv2
import numpy as np
import pytest
from PIL import Image

from hostd.cli import main as arcscan
from hostd.poses_refine import RefineError, _write_masks, object_mask

H, W = 120, 160
CENTRE = (80, 64)


def _wall(seed: int = 11) -> np.ndarray:
    """A cluttered room three frames tall: shading plus boxes of many colours."""
    rng = np.random.default_rng(seed)
    wall = np.clip(cv2.resize(rng.uniform(60, 200, (36, 16, 3)), (W, 3 * H), interpolation=cv2.INTER_CUBIC), 0, 255)
    wall = wall.astype(np.uint8)
    for _ in range(120):
        x, y, s = int(rng.integers(0, W)), int(rng.integers(0, 3 * H)), int(rng.integers(3, 12))
        cv2.rectangle(wall, (x, y), (x + s, y + s), tuple(int(c) for c in rng.integers(0, 256, 3)), -1)
    return wall


def _room(ring: int) -> np.ndarray:
    """What the camera sees of the room on arc ring `ring` (0, 1, 2): another band of the wall."""
    return _wall()[ring * H:(ring + 1) * H]


def _shot(scene: np.ndarray, rng: np.random.Generator) -> np.ndarray:
    """A camera's picture of `scene`: its own exposure and read noise."""
    frame = scene.astype(np.float32) * rng.uniform(0.93, 1.07) + rng.normal(0, 1.5, scene.shape)
    return np.clip(np.rint(frame), 0, 255).astype(np.uint8)


def _view(room: np.ndarray, angle: float, rng: np.random.Generator) -> tuple[np.ndarray, np.ndarray]:
    """A textured disc turned by `angle` in front of `room` (a bump on its rim, a plain middle),
    and its true mask."""
    texture = cv2.resize(np.random.default_rng(0).uniform(0, 255, (24, 24, 3)), (2 * W, 2 * W),
                         interpolation=cv2.INTER_NEAREST)
    turn = cv2.getRotationMatrix2D((W, W), angle, 1.0)
    turn[:, 2] += np.array(CENTRE) - W
    skin = cv2.warpAffine(texture, turn, (W, H))
    obj = np.zeros((H, W), np.uint8)
    cv2.circle(obj, CENTRE, 30, 1, -1)
    cv2.circle(obj, (int(CENTRE[0] + 33 * np.cos(np.radians(angle))), int(CENTRE[1] + 33 * np.sin(np.radians(angle)))),
               7, 1, -1)
    scene = room.astype(np.float32)
    scene[obj > 0] = skin[obj > 0]
    middle = np.zeros((H, W), np.uint8)
    cv2.circle(middle, CENTRE, 12, 1, -1)
    scene[middle > 0] = (128, 128, 128)
    return _shot(scene, rng), obj > 0


def _scan(folder: Path, per_ring: list[int], loose: int = 0) -> tuple[SimpleNamespace, list[np.ndarray], list[Path]]:
    """A stand-in dataset: rings at arc -30, 0, 30 with `per_ring` views each (then `loose` views
    with no arc angle), their true masks, and one photo of the empty rig per ring."""
    rng = np.random.default_rng(4)
    (folder / "images").mkdir(parents=True)
    frames, truths, photos = [], [], []
    arcs = (-30.0, 0.0, 30.0)
    for ring, count in enumerate(per_ring):
        photo = folder / f"empty_{ring}.png"
        Image.fromarray(_shot(_room(ring), rng)).save(photo)
        photos.append(photo)
        for k in range(count + (loose if ring == len(per_ring) - 1 else 0)):
            view, truth = _view(_room(ring), 360.0 * k / max(count, 1), rng)
            name = f"images/frame_{len(frames):05d}.png"
            Image.fromarray(view).save(folder / name)
            info = {"arc": arcs[ring] + 0.01, "arc_cmd": arcs[ring]} if k < count else {}
            frames.append(SimpleNamespace(file_path=name, arcscan=info))
            truths.append(truth)
    intrinsics = SimpleNamespace(width=W, height=H)
    return SimpleNamespace(folder=folder, frames=frames, intrinsics=intrinsics), truths, photos


def _masks(folder: Path, ds: SimpleNamespace) -> list[np.ndarray]:
    return [np.asarray(Image.open(folder / f"{f.file_path}.png")) > 0 for f in ds.frames]


def _covered_and_let_in(mask: np.ndarray, truth: np.ndarray) -> tuple[float, float]:
    room = ~(cv2.dilate(truth.astype(np.uint8), np.ones((7, 7), np.uint8)) > 0)  # grown by 3 px on purpose
    return (mask & truth).sum() / truth.sum(), (mask & room).sum() / room.sum()


def test_one_photo_per_ring_masks_every_view_even_a_ring_too_short_for_the_ring_model(tmp_path: Path) -> None:
    ds, truths, photos = _scan(tmp_path / "scan", [5, 2, 4])
    folder, info = _write_masks(ds, tmp_path / "masks", "auto", photos)
    assert folder == tmp_path / "masks" and info["masks"] == "background"
    model = info["mask_model"]
    assert (model["from"], model["photos"], model["rings"], model["views_without_model"]) == ("photos", 3, 3, 0)
    for mask, truth in zip(_masks(folder, ds), truths):  # the ring of 2 too: the ring model leaves it blank
        covered, let_in = _covered_and_let_in(mask, truth)
        assert covered > 0.99, covered  # the plain middle differs from the room behind it
        assert let_in < 0.01, let_in
    assert json.dumps(info)
    # Without the photos the ring of 2 has no model and gets no features.
    _, ring_info = _write_masks(ds, tmp_path / "ring", "background")
    assert ring_info["mask_model"]["from"] == "rings" and ring_info["mask_model"]["views_without_model"] == 2


def test_one_photo_for_every_view_and_a_view_without_arc_angle(tmp_path: Path) -> None:
    ds, truths, photos = _scan(tmp_path / "scan", [6], loose=1)
    folder, info = _write_masks(ds, tmp_path / "masks", "background", photos[:1])
    assert info["mask_model"]["photos"] == 1 and info["mask_model"]["views_without_model"] == 0
    masks = _masks(folder, ds)
    assert len(masks) == 7 and (masks[6] & truths[6]).sum() / truths[6].sum() > 0.99  # one photo: every view
    # A photo of the wrong ring lets that ring's room in: the photos must be in ascending arc order.
    two, _, two_photos = _scan(tmp_path / "two", [4, 4])
    _write_masks(two, tmp_path / "swapped", "auto", two_photos[::-1])
    wrong = _masks(tmp_path / "swapped", two)
    assert min(m.mean() for m in wrong) > 0.5


def test_the_mask_against_a_photo_follows_the_exposure_of_the_view() -> None:
    rng = np.random.default_rng(9)
    photo = _shot(_room(0), rng)
    view, truth = _view(_room(0), 40.0, rng)
    darker = np.clip(view.astype(np.float32) * 0.8, 0, 255).astype(np.uint8)  # auto exposure
    covered, let_in = _covered_and_let_in(object_mask(darker, photo), truth)
    assert covered > 0.99 and let_in < 0.01, (covered, let_in)


def test_wrong_photos_are_refused_by_name(tmp_path: Path) -> None:
    ds, _, photos = _scan(tmp_path / "scan", [3, 3])
    with pytest.raises(RefineError, match=r"3 background photos for 2 arc rings \(arc -30, 0 deg\)"):
        _write_masks(ds, tmp_path / "m", "auto", [*photos, photos[0]])
    small = tmp_path / "small.png"
    Image.fromarray(np.zeros((60, 80, 3), np.uint8)).save(small)
    with pytest.raises(RefineError, match=r"small.png: the background photo is 80x60, the scan's views are 160x120"):
        _write_masks(ds, tmp_path / "m", "auto", [small])
    garbage = tmp_path / "garbage.png"
    garbage.write_text("not an image")
    with pytest.raises(RefineError, match=r"garbage.png: cannot read the background photo"):
        _write_masks(ds, tmp_path / "m", "auto", [garbage])
    with pytest.raises(RefineError, match=r"masks 'alpha' cannot use them"):
        _write_masks(ds, tmp_path / "m", "alpha", photos)


@pytest.fixture(scope="module")
def tiny_scan(tmp_path_factory: pytest.TempPathFactory) -> Path:
    folder = tmp_path_factory.mktemp("photo") / "scan"
    assert arcscan(["synth", "--views", "8", "--holdout", "0", "--size", "80x60", "--out", str(folder)]) == 0
    return folder


def test_the_cli_refuses_bad_photos_before_any_work_and_writes_nothing(tiny_scan: Path, tmp_path: Path,
                                                                       capsys: pytest.CaptureFixture) -> None:
    missing = tmp_path / "nope.png"
    assert arcscan(["poses", "refine", str(tiny_scan), "--background", str(missing)]) != 0
    assert "nope.png: no such background photo" in capsys.readouterr().err
    photo = tmp_path / "empty.png"
    Image.fromarray(np.full((60, 80, 3), 200, np.uint8)).save(photo)
    assert arcscan(["poses", "refine", str(tiny_scan), "--background", str(photo), "--masks", "none"]) != 0
    assert "masks 'none' cannot use them" in capsys.readouterr().err
    wrong = tmp_path / "wrong.png"
    Image.fromarray(np.full((48, 64, 3), 200, np.uint8)).save(wrong)
    assert arcscan(["poses", "refine", str(tiny_scan), "--background", str(wrong)]) != 0
    assert "wrong.png: the background photo is 64x48, the scan's views are 80x60" in capsys.readouterr().err
    assert sorted(p.name for p in tiny_scan.glob("*.json")) == ["transforms.json"]
    assert not (tiny_scan / ".poses_work").exists()
