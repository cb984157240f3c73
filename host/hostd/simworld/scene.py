"""The simulated world as a camera sees it: the gear on its turntable in a bright white room,
ray cast with Open3D and shaded (ambient + Lambert + a little specular), with an alpha mask.

Build a SimWorld once and call `render` per frame; it never writes files and never changes
after construction, so one world can serve a simulated camera and a dataset writer alike.
Lights are fixed to the world (object) frame, so every view of a scan sees the same radiance.
"""

from __future__ import annotations

import logging
from dataclasses import dataclass, field

import numpy as np

from hostd.geometry import Intrinsics
from hostd.simworld.gear import GearParams, WorldError, gear_mesh, table_mesh
from hostd.simworld.texture import SolidNoise

log = logging.getLogger(__name__)

BACKGROUND = 0.96  # the white room, linear in [0, 1]
TABLE_ALBEDO = 0.90
GEAR_ID, TABLE_ID = 0, 1
# (direction toward the light, intensity): a key light above the front, a fill from the back.
LIGHTS = (
    (np.array([0.35, -0.55, 0.76]), 0.65),
    (np.array([-0.55, 0.60, 0.58]), 0.30),
)
AMBIENT = 0.32
SPECULAR = 0.22
SHININESS = 40.0


@dataclass(frozen=True)
class RenderOptions:
    """Sensor effects. `noise_sigma` is Gaussian read noise in 8-bit levels; `exposure` scales
    the light (1.0 = nominal); `exposure_jitter_stops` draws a per-frame exposure of
    exposure * 2 ** N(0, jitter) from the frame's seed; `supersample` casts s x s rays per pixel.
    """

    noise_sigma: float = 0.0
    exposure: float = 1.0
    exposure_jitter_stops: float = 0.0
    supersample: int = 1

    def __post_init__(self) -> None:
        if not (self.noise_sigma >= 0 and self.exposure > 0 and self.exposure_jitter_stops >= 0):
            raise WorldError(f"render options must be non-negative (exposure positive), got {self}")
        if not isinstance(self.supersample, int) or not 1 <= self.supersample <= 4:
            raise WorldError(f"supersample must be an integer in [1, 4], got {self.supersample!r}")


@dataclass
class SimFrame:
    """One rendered view: `rgb` uint8 HxWx3, `alpha` uint8 HxW (255 = gear, 0 = table/room),
    `depth` float32 HxW in metres along each ray (inf where it hits the room), and the exposure
    actually used."""

    rgb: np.ndarray
    alpha: np.ndarray
    depth: np.ndarray
    exposure: float = 1.0


@dataclass
class _RayCache:
    key: tuple = ()
    dirs: np.ndarray = field(default_factory=lambda: np.zeros((0, 3), np.float32))


def camera_rays(intrinsics: Intrinsics, supersample: int = 1) -> np.ndarray:
    """(H*s*W*s, 3) unit ray directions in the OpenGL camera frame (x right, y up, -z forward).

    Pixel (u, v) spans [u, u+1) x [v, v+1) with its centre at u + 0.5, as nerfstudio casts
    rays; with distortion the pixel is undistorted first (OpenCV k1, k2, p1, p2 model).
    """
    s = supersample
    w, h = intrinsics.width * s, intrinsics.height * s
    u, v = np.meshgrid((np.arange(w) + 0.5) / s, (np.arange(h) + 0.5) / s)
    pts = np.stack([u.ravel(), v.ravel()], axis=1)
    if np.any(intrinsics.distortion != 0):
        import cv2

        xy = cv2.undistortPoints(pts.reshape(-1, 1, 2).astype(np.float64), intrinsics.K,
                                 intrinsics.distortion).reshape(-1, 2)
    else:
        xy = np.stack([(pts[:, 0] - intrinsics.cx) / intrinsics.fl_x, (pts[:, 1] - intrinsics.cy) / intrinsics.fl_y], 1)
    d = np.stack([xy[:, 0], -xy[:, 1], -np.ones(len(xy))], axis=1)
    return (d / np.linalg.norm(d, axis=1, keepdims=True)).astype(np.float32)


class SimWorld:
    """A gear of the family on the turntable, ready to render from any camera pose."""

    # The room's colour in [0, 1] at exposure 1, for a dataset's `arcscan.background`.
    background: tuple[float, float, float] = (BACKGROUND, BACKGROUND, BACKGROUND)

    @classmethod
    def dataset_info(cls, params: GearParams) -> dict[str, object]:
        """What a dataset of this world records in its `arcscan` block: the gear's box
        (`scene_aabb`, metres) and the room's colour (`background`)."""
        lo, hi = params.bounds_m()
        return {"scene_aabb": [list(lo), list(hi)], "background": list(cls.background)}

    def __init__(self, params: GearParams | None = None) -> None:
        import open3d as o3d

        self.params = params or GearParams()
        self._o3d = o3d
        self.scene = o3d.t.geometry.RaycastingScene()
        for make, expected in ((gear_mesh, GEAR_ID), (table_mesh, TABLE_ID)):
            verts, faces = make(self.params)
            gid = self.scene.add_triangles(o3d.core.Tensor(verts.astype(np.float32)),
                                           o3d.core.Tensor(faces.astype(np.uint32)))
            if gid != expected:  # the renderer tells gear from table by these ids
                raise WorldError(f"Open3D gave geometry id {gid} where {expected} was expected")
        p = self.params
        self.texture = SolidNoise(p.texture_seed)
        self.patches = SolidNoise(p.texture_seed + 7919, cells_mm=(30.0, 12.0))
        self._colour_a = np.asarray(p.colour_a, dtype=np.float32)
        self._colour_b = np.asarray(p.colour_b, dtype=np.float32)
        self._lights = [(d / np.linalg.norm(d)).astype(np.float32) for d, _ in LIGHTS]
        self._cache = _RayCache()
        log.debug("simworld ready", extra={"gear": p.to_dict()})

    @classmethod
    def from_seed(cls, seed: int) -> "SimWorld":
        return cls(GearParams.from_seed(seed))

    def _dirs(self, intrinsics: Intrinsics, supersample: int) -> np.ndarray:
        key = (intrinsics, supersample)
        if self._cache.key != key:  # a camera renders at one size; keep only the latest
            self._cache = _RayCache(key, camera_rays(intrinsics, supersample))
        return self._cache.dirs

    def albedo(self, points_m: np.ndarray) -> np.ndarray:
        """Gear surface colour (N, 3) at world points: two colours mixed by low-frequency patches,
        modulated by a fine multi-octave noise (machining marks, oxide, wear)."""
        mm = points_m * 1000.0
        mix = np.clip((self.patches(mm) - 0.5) * 3.0 + 0.5, 0.0, 1.0)[:, None]
        fine = np.clip((self.texture(mm) - 0.5) * 2.6 + 0.5, 0.0, 1.0)[:, None]
        base = self._colour_a * (1.0 - mix) + self._colour_b * mix
        return base * (0.45 + 1.1 * fine)

    def render(self, pose_c2w: np.ndarray, intrinsics: Intrinsics, options: RenderOptions | None = None,
               seed: int = 0) -> SimFrame:
        """The view from camera-to-world `pose_c2w` (4x4, OpenGL camera, metres).

        Deterministic: the same pose, intrinsics, options and seed give the same pixels; the
        seed only drives sensor noise and exposure jitter.
        """
        opts = options or RenderOptions()
        c2w = np.asarray(pose_c2w, dtype=np.float64)
        if c2w.shape != (4, 4) or not np.isfinite(c2w).all():
            raise WorldError(f"render pose must be a finite 4x4 matrix, got shape {c2w.shape}")
        rng = np.random.default_rng(seed)
        exposure = opts.exposure
        if opts.exposure_jitter_stops > 0:
            exposure *= float(2.0 ** rng.normal(0.0, opts.exposure_jitter_stops))

        # einsum, not @: numpy hands (N, 3) @ (3, 3) to BLAS, whose threads spin on a busy machine.
        dirs = np.einsum("ij,kj->ik", self._dirs(intrinsics, opts.supersample), c2w[:3, :3].astype(np.float32))
        origin = c2w[:3, 3].astype(np.float32)
        rays = np.empty((len(dirs), 6), dtype=np.float32)
        rays[:, :3] = origin
        rays[:, 3:] = dirs
        hit = self.scene.cast_rays(self._o3d.core.Tensor(rays))
        t = hit["t_hit"].numpy()
        gid = hit["geometry_ids"].numpy()
        normals = hit["primitive_normals"].numpy()

        colour = np.full((len(dirs), 3), BACKGROUND, dtype=np.float32)
        for which in (GEAR_ID, TABLE_ID):
            sel = np.nonzero(gid == which)[0]
            if len(sel) == 0:
                continue
            d = dirs[sel]
            n = normals[sel]
            n = np.where((np.einsum("ij,ij->i", n, d) > 0)[:, None], -n, n)  # face the viewer
            pts = origin + d * t[sel, None]
            if which == GEAR_ID:
                albedo, spec = self.albedo(pts), SPECULAR
            else:  # plain white: the table turns with the object, its shading alone is enough
                albedo, spec = np.float32(TABLE_ALBEDO), 0.0
            colour[sel] = self._shade(albedo, n, -d, spec)

        s = opts.supersample
        h, w = intrinsics.height, intrinsics.width
        mask = (gid == GEAR_ID).astype(np.float32)
        depth = t  # Open3D reports inf for rays that miss every mesh
        if s > 1:
            colour = colour.reshape(h, s, w, s, 3).mean(axis=(1, 3))
            mask = mask.reshape(h, s, w, s).mean(axis=(1, 3))
            depth = depth.reshape(h, s, w, s).min(axis=(1, 3))
        colour = colour.reshape(h, w, 3) * exposure * 255.0
        if opts.noise_sigma > 0:
            colour += np.float32(opts.noise_sigma) * rng.standard_normal(colour.shape, dtype=np.float32)
        rgb = np.clip(np.rint(colour), 0, 255).astype(np.uint8)
        alpha = np.clip(np.rint(mask.reshape(h, w) * 255.0), 0, 255).astype(np.uint8)
        return SimFrame(rgb, alpha, depth.reshape(h, w), exposure)

    def _shade(self, albedo: np.ndarray, n: np.ndarray, to_eye: np.ndarray, spec: float) -> np.ndarray:
        diffuse = np.full(len(n), AMBIENT, dtype=np.float32)
        highlight = np.zeros(len(n), dtype=np.float32)
        for light, (_, intensity) in zip(self._lights, LIGHTS):
            diffuse += intensity * np.clip(np.einsum("ij,j->i", n, light), 0.0, None)
            if spec == 0:
                continue
            half = to_eye + light
            half /= np.linalg.norm(half, axis=1, keepdims=True) + 1e-12
            highlight += intensity * np.clip(np.einsum("ij,ij->i", n, half), 0.0, None) ** SHININESS
        return albedo * diffuse[:, None] + spec * highlight[:, None]
