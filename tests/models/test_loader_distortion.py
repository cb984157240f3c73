"""A transforms.json lens with distortion (k1, k2 as OpenCV and nerfstudio define them): the
loader undistorts the photo so that a point OpenCV's model projects through the lens lands on
the pixel whose pinhole ray (radiance.data.pixel_rays) passes through it."""

import json
import math

import cv2
import numpy as np
import torch

from radiance.data import load_dataset, pixel_rays

W, H = 320, 240
FX, FY, CX, CY = 300.0, 300.0, 163.0, 117.0  # the principal point off-centre: its convention counts
K1, K2 = -0.30, 0.08  # a strong barrel, so that a lens left out moves the outer points by pixels
SIGMA_PX = 1.6


def _points() -> np.ndarray:
    """3D points in OpenCV's camera frame (x right, y down, z forward), spread to the frame's edges."""
    xs, ys = np.meshgrid(np.linspace(-0.4, 0.4, 7), np.linspace(-0.28, 0.28, 5))
    z = 2.0
    return np.stack([xs.ravel() * z, ys.ravel() * z, np.full(xs.size, z)], axis=1)


def _photo(pixels: np.ndarray) -> np.ndarray:
    """A dark photo with a blob centred at each continuous pixel position (pixel (u, v) spans
    [u, u+1) x [v, v+1), its centre at u + 0.5, as nerfstudio and the sim camera count)."""
    v, u = np.mgrid[0:H, 0:W].astype(np.float64) + 0.5
    img = np.zeros((H, W), np.float64)
    for px, py in pixels:
        img += np.exp(-((u - px) ** 2 + (v - py) ** 2) / (2 * SIGMA_PX**2))
    out = np.clip(10 + 240 * img, 0, 255).astype(np.uint8)
    return np.repeat(out[:, :, None], 3, axis=2)


def _write(folder, image: np.ndarray, lens: dict[str, float]) -> None:
    cv2.imwrite(str(folder / "view.png"), image[:, :, ::-1])
    doc = {"camera_model": "OPENCV", "fl_x": FX, "fl_y": FY, "cx": CX, "cy": CY, "w": W, "h": H, **lens,
           "frames": [{"file_path": "view.png", "transform_matrix": np.eye(4).tolist()}]}
    (folder / "transforms.json").write_text(json.dumps(doc))


def _blob_centres(img: np.ndarray, near: np.ndarray) -> np.ndarray:
    """Each blob's intensity-weighted centre (continuous pixel coordinates) in a 15 px window
    centred where it should be (a window off-centre would cut one side of the blob)."""
    grey = img[:, :, 0].astype(np.float64) - 10.0
    out = []
    for px, py in near:
        u0, v0 = round(px - 0.5), round(py - 0.5)
        win = grey[v0 - 7:v0 + 8, u0 - 7:u0 + 8].clip(0, None)
        v, u = np.mgrid[v0 - 7:v0 + 8, u0 - 7:u0 + 8].astype(np.float64) + 0.5
        out.append(((win * u).sum() / win.sum(), (win * v).sum() / win.sum()))
    return np.asarray(out)


def test_a_point_projected_through_the_lens_lands_on_the_pixel_of_its_pinhole_ray(tmp_path) -> None:
    pts = _points()
    k = np.array([[FX, 0, CX], [0, FY, CY], [0, 0, 1]])
    distorted, _ = cv2.projectPoints(pts, np.zeros(3), np.zeros(3), k, np.array([K1, K2, 0.0, 0.0]))
    distorted = distorted.reshape(-1, 2)
    pinhole = np.stack([FX * pts[:, 0] / pts[:, 2] + CX, FY * pts[:, 1] / pts[:, 2] + CY], axis=1)
    moved = np.linalg.norm(distorted - pinhole, axis=1)
    assert moved.max() > 5.0  # the lens matters: without it the outer points would be pixels off
    _write(tmp_path, _photo(distorted), {"k1": K1, "k2": K2, "p1": 0.0, "p2": 0.0})
    ds = load_dataset(tmp_path)
    assert np.allclose(ds.intrinsics[0], [FX, FY, CX, CY])
    found = _blob_centres(ds.images[0], pinhole)
    err = np.linalg.norm(found - pinhole, axis=1)
    assert err.max() < 0.08, f"undistorted blobs {err.max():.3f} px from the pinhole projection (median {np.median(err):.3f})"
    # The ray the loader makes for the pixel each blob landed on passes through its point.
    px, py = torch.from_numpy(np.floor(found[:, 0])).long(), torch.from_numpy(np.floor(found[:, 1])).long()
    n = len(pts)
    origins, dirs = pixel_rays(torch.from_numpy(ds.c2w).expand(n, 3, 4), torch.from_numpy(ds.intrinsics).expand(n, 4),
                               px, py)
    world = pts * np.array([1.0, -1.0, -1.0])  # OpenCV's camera frame into the OpenGL one (c2w is the identity)
    to_point = world - origins.numpy()
    to_point /= np.linalg.norm(to_point, axis=1, keepdims=True)
    angle = np.degrees(np.arccos(np.clip((to_point * dirs.numpy()).sum(axis=1), -1.0, 1.0)))
    pixel_deg = math.degrees(1.0 / FX)
    assert angle.max() < 0.75 * pixel_deg, (angle.max(), pixel_deg)  # within the pixel (its half-diagonal 0.71)


def test_without_distortion_in_the_file_the_photo_is_left_as_it_is(tmp_path) -> None:
    image = _photo(np.array([[100.3, 80.7], [250.0, 200.2]]))
    _write(tmp_path, image, {})
    assert np.array_equal(load_dataset(tmp_path).images[0], image)
