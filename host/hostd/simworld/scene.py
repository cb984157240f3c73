"""The simulated world as a camera sees it: an object of the family (the gear by default) on its
turntable in a bright white room, ray cast with Open3D and shaded (ambient + Lambert + each
material's Blinn-Phong highlight), with an alpha mask.

Build a SimWorld once and call `render` per frame; it never writes files and never changes
after construction, so one world can serve a simulated camera and a dataset writer alike.
Lights are fixed to the world (object) frame, so every view of a scan sees the same radiance.
"""

from __future__ import annotations

import logging
from dataclasses import dataclass, field

import numpy as np

from hostd.geometry import Intrinsics
from hostd.simworld.gear import GearParams, WorldError, table_mesh
from hostd.simworld.meshes import vertex_normals
from hostd.simworld.objects import SimObject, make_object
from hostd.simworld.surface import Albedo

log = logging.getLogger(__name__)

BACKGROUND = 0.96  # the white room, linear in [0, 1]
TABLE_ALBEDO = 0.90
# (direction toward the light, intensity): a key light above the front, a fill from the back.
LIGHTS = (
    (np.array([0.35, -0.55, 0.76]), 0.65),
    (np.array([-0.55, 0.60, 0.58]), 0.30),
)
AMBIENT = 0.32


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
    """One rendered view: `rgb` uint8 HxWx3, `alpha` uint8 HxW (255 = object, 0 = table/room),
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


def _as_object(target: "SimObject | GearParams | None") -> SimObject:
    if target is None:
        return make_object("gear", 0)
    if isinstance(target, SimObject):
        return target
    if isinstance(target, GearParams):  # a gear given by its parameters: the gear object around them
        from hostd.simworld.objects import gear_object

        return gear_object(target)
    raise WorldError(f"a simulated world needs a SimObject or GearParams, got {type(target).__name__}")


class SimWorld:
    """An object of the family on the turntable, ready to render from any camera pose."""

    # The room's colour in [0, 1] at exposure 1, for a dataset's `arcscan.background`.
    background: tuple[float, float, float] = (BACKGROUND, BACKGROUND, BACKGROUND)

    @classmethod
    def dataset_info(cls, target: "SimObject | GearParams | None" = None) -> dict[str, object]:
        """What a dataset of this world records in its `arcscan` block: the object's box
        (`scene_aabb`, metres), the room's colour (`background`) and which object it is
        (`object`: name and seed)."""
        obj = _as_object(target)
        lo, hi = obj.bounds_m()
        return {"scene_aabb": [list(lo), list(hi)], "background": list(cls.background),
                "object": {"name": obj.name, "seed": obj.seed}}

    def __init__(self, target: "SimObject | GearParams | None" = None, threads: int = 0) -> None:
        """`threads`: Open3D's ray-casting threads (0: all cores)."""
        import open3d as o3d

        self.object = _as_object(target)
        # The gear's parameters where the object is a gear (bench/render.py rebuilds its mesh).
        self.params = GearParams(**self.object.params) if self.object.name == "gear" else None
        self._o3d = o3d
        self.scene = o3d.t.geometry.RaycastingScene(nthreads=threads)
        parts = self.object.parts
        meshes = [(p.vertices, p.faces) for p in parts] + [table_mesh(self.object)]
        for expected, (verts, faces) in enumerate(meshes):
            gid = self.scene.add_triangles(o3d.core.Tensor(verts.astype(np.float32)),
                                           o3d.core.Tensor(faces.astype(np.uint32)))
            if gid != expected:  # the renderer tells the parts and the table apart by these ids
                raise WorldError(f"Open3D gave geometry id {gid} where {expected} was expected")
        self.table_id = len(parts)
        self._albedos = [Albedo(p.material) for p in parts]
        # Smooth parts: per-vertex normals and faces, interpolated at each hit's barycentrics.
        self._smooth = [(vertex_normals((p.vertices, p.faces)).astype(np.float32), p.faces) if p.smooth else None
                        for p in parts]
        self._lights = [(d / np.linalg.norm(d)).astype(np.float32) for d, _ in LIGHTS]
        self._cache = _RayCache()
        log.debug("simworld ready", extra={"object": self.object.to_dict()})

    @classmethod
    def from_seed(cls, seed: int, name: str = "gear") -> "SimWorld":
        return cls(make_object(name, seed))

    @classmethod
    def from_name(cls, name: str, seed: int = 0) -> "SimWorld":
        return cls(make_object(name, seed))

    def _dirs(self, intrinsics: Intrinsics, supersample: int) -> np.ndarray:
        key = (intrinsics, supersample)
        if self._cache.key != key:  # a camera renders at one size; keep only the latest
            self._cache = _RayCache(key, camera_rays(intrinsics, supersample))
        return self._cache.dirs

    def albedo(self, points_m: np.ndarray, part: int = 0) -> np.ndarray:
        """Surface colour (N, 3) of part `part` at world points (the gear's: two colours mixed by
        low-frequency patches, modulated by a fine multi-octave noise)."""
        return self._albedos[part](points_m)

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
        for which in range(self.table_id + 1):
            sel = np.nonzero(gid == which)[0]
            if len(sel) == 0:
                continue
            d = dirs[sel]
            n = normals[sel]
            if which < self.table_id and self._smooth[which] is not None:
                n = self._interpolated_normals(which, hit, sel, n)
            n = np.where((np.einsum("ij,ij->i", n, d) > 0)[:, None], -n, n)  # face the viewer
            pts = origin + d * t[sel, None]
            if which < self.table_id:
                material = self.object.parts[which].material
                albedo, spec, shininess = self._albedos[which](pts), material.specular, material.shininess
            else:  # plain white: the table turns with the object, its shading alone is enough
                albedo, spec, shininess = np.float32(TABLE_ALBEDO), 0.0, 1.0
            colour[sel] = self._shade(albedo, n, -d, spec, shininess)

        s = opts.supersample
        h, w = intrinsics.height, intrinsics.width
        mask = (gid < self.table_id).astype(np.float32)  # a miss has the invalid id, 2**32 - 1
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

    def _interpolated_normals(self, part: int, hit: dict, sel: np.ndarray, flat: np.ndarray) -> np.ndarray:
        """Vertex normals blended at the hit's barycentrics (Open3D: p = (1-u-v) v0 + u v1 + v v2)."""
        vn, faces = self._smooth[part]
        tri = faces[hit["primitive_ids"].numpy()[sel]]
        uv = hit["primitive_uvs"].numpy()[sel]
        w0 = 1.0 - uv[:, :1] - uv[:, 1:]
        n = w0 * vn[tri[:, 0]] + uv[:, :1] * vn[tri[:, 1]] + uv[:, 1:] * vn[tri[:, 2]]
        length = np.linalg.norm(n, axis=1, keepdims=True)
        # Opposite vertex normals (a paper-thin edge) can cancel: keep the face's own normal there.
        return np.where(length > 1e-3, n / np.maximum(length, 1e-12), flat).astype(np.float32)

    def _shade(self, albedo: np.ndarray, n: np.ndarray, to_eye: np.ndarray, spec: float,
               shininess: float) -> np.ndarray:
        diffuse = np.full(len(n), AMBIENT, dtype=np.float32)
        highlight = np.zeros(len(n), dtype=np.float32)
        for light, (_, intensity) in zip(self._lights, LIGHTS):
            diffuse += intensity * np.clip(np.einsum("ij,j->i", n, light), 0.0, None)
            if spec == 0:
                continue
            half = to_eye + light
            half /= np.linalg.norm(half, axis=1, keepdims=True) + 1e-12
            highlight += intensity * np.clip(np.einsum("ij,ij->i", n, half), 0.0, None) ** shininess
        return albedo * diffuse[:, None] + spec * highlight[:, None]
