"""The background model of `poses refine` for cameras that give no alpha: per arc ring the camera
stands still while the table turns, so what stays the same is the room; the object's mask is what
differs from each pixel's median over the ring. Synthetic turntable sequences, no COLMAP here.
"""

from __future__ import annotations

import json
from pathlib import Path
from types import SimpleNamespace

import cv2
import numpy as np
import pytest

from hostd.poses_refine import RefineError, _write_masks, ring_object_masks, rings

H, W = 120, 160
CENTRE = (80, 64)


def _room(rng: np.random.Generator) -> np.ndarray:
    """A cluttered still background: shading plus boxes and discs of many colours."""
    room = np.clip(cv2.resize(rng.uniform(60, 200, (12, 16, 3)), (W, H), interpolation=cv2.INTER_CUBIC), 0, 255)
    room = room.astype(np.uint8)
    for _ in range(40):
        x, y, s = int(rng.integers(0, W)), int(rng.integers(0, H)), int(rng.integers(3, 12))
        cv2.rectangle(room, (x, y), (x + s, y + s), tuple(int(c) for c in rng.integers(0, 256, 3)), -1)
    return room


def _turntable(views: int, seed: int = 3) -> tuple[list[np.ndarray], list[np.ndarray]]:
    """`views` frames of a textured disc turning on the spot in front of the room (with a bump on
    its rim, so the outline changes too, and a plain middle that looks the same at every turn),
    each with read noise and its own exposure; and the true object masks."""
    rng = np.random.default_rng(seed)
    room = _room(rng)
    texture = cv2.resize(rng.uniform(0, 255, (24, 24, 3)), (2 * W, 2 * W), interpolation=cv2.INTER_NEAREST)
    frames, truths = [], []
    for k in range(views):
        angle = 360.0 * k / views
        turn = cv2.getRotationMatrix2D((W, W), angle, 1.0)
        turn[:, 2] += np.array(CENTRE) - W  # the texture's centre onto the disc's
        skin = cv2.warpAffine(texture, turn, (W, H))
        obj = np.zeros((H, W), np.uint8)
        cv2.circle(obj, CENTRE, 30, 1, -1)
        bump = (int(CENTRE[0] + 33 * np.cos(np.radians(angle))), int(CENTRE[1] + 33 * np.sin(np.radians(angle))))
        cv2.circle(obj, bump, 7, 1, -1)
        frame = room.astype(np.float32)
        frame[obj > 0] = skin[obj > 0]
        middle = np.zeros((H, W), np.uint8)
        cv2.circle(middle, CENTRE, 12, 1, -1)
        frame[middle > 0] = (128, 128, 128)
        frame = frame * rng.uniform(0.93, 1.07) + rng.normal(0, 1.5, frame.shape)
        frames.append(np.clip(np.rint(frame), 0, 255).astype(np.uint8))
        truths.append(obj > 0)
    return frames, truths


def test_the_mask_of_a_turntable_sequence_covers_the_object_and_not_the_room():
    frames, truths = _turntable(8)
    masks = ring_object_masks(frames)
    assert len(masks) == 8
    grow = np.ones((7, 7), np.uint8)
    for mask, truth in zip(masks, truths):
        assert mask.shape == (H, W) and mask.dtype == bool
        covered = (mask & truth).sum() / truth.sum()
        room = ~(cv2.dilate(truth.astype(np.uint8), grow) > 0)  # the mask is grown by 3 px on purpose
        let_in = (mask & room).sum() / room.sum()
        assert covered > 0.99, covered  # the plain middle too: a hole in the outline is filled
        assert let_in < 0.01, let_in


def test_gray_views_and_the_fewest_views_give_masks_too():
    frames, truths = _turntable(3, seed=5)
    masks = ring_object_masks([cv2.cvtColor(f, cv2.COLOR_RGB2GRAY) for f in frames])
    for mask, truth in zip(masks, truths):
        assert (mask & truth).sum() / truth.sum() > 0.9


def test_a_ring_of_too_few_or_mixed_views_is_refused_by_name():
    frames, _ = _turntable(3)
    with pytest.raises(RefineError, match="at least 3 views of a ring, got 2"):
        ring_object_masks(frames[:2])
    with pytest.raises(RefineError, match="images of one size"):
        ring_object_masks([frames[0], frames[1], frames[2][:60]])


def _dataset(folder: Path, arcs: list[float | None], alpha: bool = False) -> SimpleNamespace:
    """A stand-in for hostd.dataset.Dataset: frames with their arc angles and images on disk."""
    from PIL import Image

    frames_by_ring: dict[float | None, list[np.ndarray]] = {}
    out = []
    for i, arc in enumerate(arcs):
        ring = frames_by_ring.setdefault(arc, _turntable(8, seed=int(abs(arc or 0)))[0])
        name = f"images/frame_{i:05d}.png"
        (folder / "images").mkdir(parents=True, exist_ok=True)
        Image.fromarray(ring[i % 8]).save(folder / name)
        info = {} if arc is None else {"arc": arc + 0.01, "arc_cmd": arc}
        if alpha:
            info["alpha_path"] = name
        out.append(SimpleNamespace(file_path=name, arcscan=info))
    return SimpleNamespace(folder=folder, frames=out)


def test_frames_are_grouped_into_rings_by_their_commanded_arc_angle(tmp_path):
    ds = _dataset(tmp_path, [10.0, -20.0, 10.0, 10.2, -20.0, None])
    groups, loose = rings(ds)
    assert [[f.file_path[-9:-4] for f in g] for g in groups] == [["00001", "00004"], ["00000", "00002", "00003"]]
    assert [f.file_path for f in loose] == ["images/frame_00005.png"]


def test_a_scan_without_alpha_gets_background_masks_and_a_short_ring_none(tmp_path):
    ds = _dataset(tmp_path / "scan", [30.0] * 6 + [-30.0] * 2)
    folder, info = _write_masks(ds, tmp_path / "masks", "auto")
    assert folder == tmp_path / "masks"
    assert info["masks"] == "background"
    assert info["mask_model"]["rings"] == 1 and info["mask_model"]["views_without_model"] == 2
    _, truths = _turntable(8, seed=30)
    from PIL import Image

    for i, frame in enumerate(ds.frames):
        mask = np.asarray(Image.open(folder / f"{frame.file_path}.png")) > 0
        if i < 6:
            assert (mask & truths[i]).sum() / truths[i].sum() > 0.99
        else:  # a ring of 2: no model, so no features rather than the room's
            assert not mask.any()
    assert json.dumps(info)  # the report is JSON


def test_alpha_when_every_frame_has_one_and_none_without_rings(tmp_path):
    ds = _dataset(tmp_path / "a", [30.0] * 3, alpha=True)
    assert _write_masks(ds, tmp_path / "ma", "auto")[1] == {"masks": "alpha"}
    lone = _dataset(tmp_path / "b", [None, 5.0, 40.0])
    folder, info = _write_masks(lone, tmp_path / "mb", "auto")
    assert folder is None and info["masks"] == "none" and "no arc ring of 3 views" in info["mask_model"]
    with pytest.raises(RefineError, match="no arc ring has 3 views or more"):
        _write_masks(lone, tmp_path / "mb", "background")
    with pytest.raises(RefineError, match=r"masks 'alpha' needs an alpha image for every frame; 3 have none"):
        _write_masks(lone, tmp_path / "mb", "alpha")
    with pytest.raises(RefineError, match="masks must be one of auto, alpha, background, none, got 'room'"):
        _write_masks(lone, tmp_path / "mb", "room")


@pytest.mark.parametrize("views", [3, 4, 7])
def test_each_views_background_is_the_median_of_the_others(views):
    from hostd.poses_refine import _others_median

    stack = np.random.default_rng(views).integers(0, 256, (views, 70, 5, 3)).astype(np.uint8)
    got = _others_median(stack)
    for i in range(views):
        assert np.array_equal(got[i], np.floor(np.median(np.delete(stack, i, axis=0), axis=0) + 0.5).astype(np.uint8))
