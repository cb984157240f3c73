"""A run's mesh against the simulated object's own ground-truth mesh: Chamfer distance (mm, mean and
95th percentile), normal consistency, F-score at 0.5 and 1 mm, volume and bounding-box error,
watertightness and extraction time; writes a rendering of the mesh next to a photo of the scan.

Usage: .venv/bin/python bench/mesh.py RUN [--resolution 256] [--thresholds 150] [--hidden 0.3]
       [--carve 0,0.15] [--silhouettes 0,32] [--min-piece 1,0.02] [--flat-tops 0,1] [--smooth 0] [--threads 2]
       [--samples 200000]
       [--report-dir DIR]
RUN must be trained on an `arcscan synth` scan (or a sim-camera scan): its transforms.json names
the gear (`arcscan.source.gear`) or another simulated object (`arcscan.source.object` and
`seed`). Distances are from surface samples of one mesh to the other mesh's surface (exact
point-to-triangle, Open3D), both ways. Prints the wall and CPU seconds of each phase of each
extraction with the load average around it. Writes mesh.json and mesh.png (photo | mesh, the lowest
held-out view) to RUN/bench, or to --report-dir.
"""

from __future__ import annotations

import argparse
import json
import logging
import os
import resource
import sys
from dataclasses import replace
from pathlib import Path

import cv2
import numpy as np
import torch

from radiance.atomic import atomic_write_bytes, atomic_write_json
from radiance.errors import RadianceError
from radiance.mesh import Mesh, MeshOptions, extract_mesh, write_mesh
from radiance.training import read_config

log = logging.getLogger("bench.mesh")


def ground_truth(data: Path) -> tuple[np.ndarray, np.ndarray]:
    """The scanned object (vertices in metres, faces; all its parts) as the simulated world built
    it: the gear from the parameters the scan records, any other object from its name and seed."""
    from hostd.simworld.gear import GearParams, gear_mesh

    path = data / "transforms.json" if data.is_dir() else data
    source = json.loads(path.read_text()).get("arcscan", {}).get("source", {})
    gear = source.get("gear")
    if isinstance(gear, dict):
        params = GearParams(**{k: tuple(v) if isinstance(v, list) else v for k, v in gear.items()})
        return gear_mesh(params)
    name, seed = source.get("object"), source.get("seed", 0)
    if not isinstance(name, str):
        raise RadianceError(f"{path}: no arcscan.source.gear or .object; the bench needs a scan of a simulated object")
    from hostd.simworld.objects import make_object

    parts = make_object(name, int(seed)).parts
    offsets = np.cumsum([0] + [len(p.vertices) for p in parts])
    return (np.concatenate([p.vertices for p in parts]),
            np.concatenate([p.faces.astype(np.int64) + o for p, o in zip(parts, offsets)]))


def surface_samples(vertices: np.ndarray, faces: np.ndarray, n: int, seed: int) -> tuple[np.ndarray, np.ndarray]:
    """n area-uniform points on the surface and the normal of the triangle each lies on."""
    rng = np.random.default_rng(seed)
    tri = vertices[faces]
    cross = np.cross(tri[:, 1] - tri[:, 0], tri[:, 2] - tri[:, 0])
    area = 0.5 * np.linalg.norm(cross, axis=1)
    idx = rng.choice(len(faces), size=n, p=area / area.sum())
    u, v = rng.random(n), rng.random(n)
    flip = u + v > 1
    u[flip], v[flip] = 1 - u[flip], 1 - v[flip]
    t = tri[idx]
    pts = t[:, 0] + u[:, None] * (t[:, 1] - t[:, 0]) + v[:, None] * (t[:, 2] - t[:, 0])
    normals = cross[idx] / np.maximum(np.linalg.norm(cross[idx], axis=1, keepdims=True), 1e-30)
    return pts, normals


def closest(vertices: np.ndarray, faces: np.ndarray, points: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """Distance from each point to the mesh's surface and the normal of the nearest triangle."""
    import open3d as o3d

    scene = o3d.t.geometry.RaycastingScene()
    scene.add_triangles(o3d.core.Tensor(vertices.astype(np.float32)), o3d.core.Tensor(faces.astype(np.uint32)))
    ans = scene.compute_closest_points(o3d.core.Tensor(points.astype(np.float32)))
    near = ans["points"].numpy().astype(np.float64)
    prim = ans["primitive_ids"].numpy().astype(np.int64)
    tri = vertices[faces[prim]]
    n = np.cross(tri[:, 1] - tri[:, 0], tri[:, 2] - tri[:, 0])
    n /= np.maximum(np.linalg.norm(n, axis=1, keepdims=True), 1e-30)
    return np.linalg.norm(points - near, axis=1), n


def score(mesh: Mesh, gt_v: np.ndarray, gt_f: np.ndarray, samples: int) -> dict[str, float]:
    """Every figure of the table, lengths in mm."""
    import trimesh

    pv, pn = surface_samples(mesh.vertices, mesh.faces, samples, seed=1)
    gv, gn = surface_samples(gt_v, gt_f, samples, seed=2)
    d_pg, n_pg = closest(gt_v, gt_f, pv)  # accuracy: mesh -> truth
    d_gp, n_gp = closest(mesh.vertices, mesh.faces, gv)  # completeness: truth -> mesh
    d_pg, d_gp = 1000 * d_pg, 1000 * d_gp
    out: dict[str, float] = {
        "chamfer_mean_mm": 0.5 * (d_pg.mean() + d_gp.mean()),
        "chamfer_p95_mm": float(np.percentile(np.concatenate([d_pg, d_gp]), 95)),
        "accuracy_mean_mm": float(d_pg.mean()),
        "completeness_mean_mm": float(d_gp.mean()),
        "normal_consistency": 0.5 * (np.abs((pn * n_pg).sum(1)).mean() + np.abs((gn * n_gp).sum(1)).mean()),
    }
    for tau in (0.5, 1.0):
        p, r = float((d_pg < tau).mean()), float((d_gp < tau).mean())
        out[f"fscore_{tau:g}mm"] = 2 * p * r / (p + r) if p + r else 0.0
    pred, gt = mesh.trimesh(), trimesh.Trimesh(gt_v, gt_f, process=False)
    out["watertight"] = bool(pred.is_watertight)
    out["volume_cm3"] = float(pred.volume) * 1e6 if pred.is_watertight else float("nan")
    out["volume_gt_cm3"] = float(gt.volume) * 1e6
    out["volume_error_pct"] = 100 * (out["volume_cm3"] / out["volume_gt_cm3"] - 1)
    ext, ext_gt = 1000 * pred.extents, 1000 * gt.extents
    out["extents_mm"] = [round(float(e), 2) for e in ext]
    out["extents_gt_mm"] = [round(float(e), 2) for e in ext_gt]
    out["bbox_error_pct"] = float(np.max(np.abs(ext / ext_gt - 1)) * 100)
    return {k: (float(v) if isinstance(v, (np.floating, float)) else v) for k, v in out.items()}


def render_mesh(mesh: Mesh, c2w: np.ndarray, fx: float, fy: float, cx: float, cy: float, w: int, h: int) -> np.ndarray:
    """uint8 (h, w, 3): the mesh from this camera, its vertex colours shaded by the view angle, on
    white."""
    import open3d as o3d

    from radiance.data.rays import pixel_rays

    py, px = torch.meshgrid(torch.arange(h), torch.arange(w), indexing="ij")
    n = h * w
    o, d = pixel_rays(torch.from_numpy(c2w[:3, :4]).float().expand(n, 3, 4),
                      torch.tensor([fx, fy, cx, cy]).float().expand(n, 4), px.reshape(-1), py.reshape(-1))
    scene = o3d.t.geometry.RaycastingScene()
    scene.add_triangles(o3d.core.Tensor(mesh.vertices.astype(np.float32)), o3d.core.Tensor(mesh.faces.astype(np.uint32)))
    hit = scene.cast_rays(o3d.core.Tensor(torch.cat([o, d], 1).numpy()))
    t = hit["t_hit"].numpy()
    prim = hit["primitive_ids"].numpy().astype(np.int64)
    ok = np.isfinite(t)
    img = np.full((n, 3), 255.0)
    normals = hit["primitive_normals"].numpy()
    lambert = np.abs((normals * d.numpy()).sum(1))
    colour = (mesh.colours[mesh.faces[prim[ok]]].mean(1) if mesh.colours is not None
              else np.full((int(ok.sum()), 3), 200.0))
    img[ok] = colour * (0.35 + 0.65 * lambert[ok, None])
    return np.clip(img, 0, 255).astype(np.uint8).reshape(h, w, 3)


def photo_and_camera(data: Path, width: int) -> tuple[np.ndarray, tuple]:
    """The held-out photo taken from lowest above the table (the teeth's flanks show there; RGB,
    resized to `width`) and its camera at that size."""
    path = data / "transforms.json" if data.is_dir() else data
    meta = json.loads(path.read_text())
    frames = meta["frames"]
    held = [f for f in frames if f.get("arcscan", {}).get("holdout")] or frames

    def elevation(f: dict) -> float:
        eye = np.asarray(f["transform_matrix"], dtype=np.float64)[:3, 3]
        return float(eye[2] / np.linalg.norm(eye))

    frame = min(held, key=elevation)
    img = cv2.cvtColor(cv2.imread(str(path.parent / frame["file_path"])), cv2.COLOR_BGR2RGB)
    s = width / img.shape[1]
    h = round(img.shape[0] * s)
    img = cv2.resize(img, (width, h), interpolation=cv2.INTER_AREA)
    cam = (np.asarray(frame["transform_matrix"], dtype=np.float64), meta["fl_x"] * s, meta["fl_y"] * s,
           meta["cx"] * s, meta["cy"] * s, width, h)
    return img, cam


def main(argv: list[str] | None = None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("run", type=Path)
    ap.add_argument("--resolution", type=int, default=MeshOptions.resolution)
    ap.add_argument("--thresholds", default="", help="comma-separated densities; default the command's default")
    ap.add_argument("--hidden", default="", help="comma-separated optical depths; default the command's default")
    ap.add_argument("--carve", default="", help="comma-separated carving optical depths, 0 = no carving; "
                    "default the command's default")
    ap.add_argument("--carve-agree", type=int, default=MeshOptions.carve_agree)
    ap.add_argument("--carve-views", type=int, default=MeshOptions.carve_views)
    ap.add_argument("--silhouettes", default="", help="comma-separated numbers of mask views that carve, "
                    "0 = off; default the command's default")
    ap.add_argument("--min-piece", default="", help="comma-separated fractions of the largest piece's area a "
                    "piece needs to be kept; default the command's default")
    ap.add_argument("--flat-tops", default="", help="comma-separated 0 (off) / 1 (on) for flat tops; default the "
                    "command's default")
    ap.add_argument("--flat-depth", type=float, default=MeshOptions.flat_depth)
    ap.add_argument("--smooth", type=int, default=0)
    ap.add_argument("--faces", type=int)
    ap.add_argument("--samples", type=int, default=200_000, help="surface samples on each mesh")
    ap.add_argument("--threads", type=int, default=2)
    ap.add_argument("--image-width", type=int, default=320)
    ap.add_argument("--out", type=Path, help="also write the (first) mesh here (.stl/.ply/.glb)")
    ap.add_argument("--report-dir", type=Path, help="write mesh.json and mesh.png here (default RUN/bench)")
    args = ap.parse_args(argv)
    logging.basicConfig(level=logging.WARNING, format="%(levelname)s %(name)s: %(message)s")
    torch.set_num_threads(args.threads)
    try:
        data = Path(read_config(args.run).data)
        gt_v, gt_f = ground_truth(data)
        thresholds = [float(t) for t in args.thresholds.split(",") if t] or [None]
        rows = []
        first: Mesh | None = None
        hiddens = [float(h) for h in args.hidden.split(",") if h] or [MeshOptions.hidden]
        carves = [float(c) or None for c in args.carve.split(",") if c] or [MeshOptions.carve]
        pieces = [float(p) for p in args.min_piece.split(",") if p] or [MeshOptions.min_piece]
        masks = [int(m) for m in args.silhouettes.split(",") if m] or [MeshOptions.silhouettes]
        flats = [bool(int(f)) for f in args.flat_tops.split(",") if f] or [MeshOptions.flat_tops]
        for t, hid, cv, mp, sil, flat in ((t, h, c, p, m, f) for t in thresholds for h in hiddens for c in carves
                                          for p in pieces for m in masks for f in flats):
            opts = replace(MeshOptions(), resolution=args.resolution, threshold=t, hidden=hid, carve=cv,
                           carve_agree=args.carve_agree, carve_views=args.carve_views, smooth=args.smooth,
                           faces=args.faces, min_piece=mp, silhouettes=sil, flat_tops=flat,
                           flat_depth=args.flat_depth)
            load_before = os.getloadavg()[0]
            mesh = extract_mesh(args.run, opts)
            first = first or mesh
            row = {"threshold": mesh.info["threshold"], "hidden": hid, "carve": mesh.info["carve"],
                   "min_piece": mp, "flat_tops": len((mesh.info["flat_tops"] or {}).get("planes", [])) if flat else None,
                   "silhouettes": (mesh.info["silhouettes"] or {}).get("views", 0), "pieces": [mesh.info["pieces_kept"], mesh.info["pieces"]],
                   "faces": len(mesh.faces), "extract_s": mesh.info["timing_s"]["total"],
                   "timing_s": mesh.info["timing_s"], "cpu_s": mesh.info["cpu_s"],
                   "load_average": [round(load_before, 2), round(os.getloadavg()[0], 2)],
                   **score(mesh, gt_v, gt_f, args.samples)}
            rows.append(row)
        photo, cam = photo_and_camera(data, args.image_width)
    except RadianceError as exc:
        print(f"bench/mesh.py: error: {exc}", file=sys.stderr)
        return 2
    assert first is not None
    head = ("threshold", "hidden", "carve", "masks", "flat tops", "pieces kept", "faces", "Chamfer mean mm", "Chamfer p95 mm", "acc / comp mm", "normal cons.",
            "F@0.5mm", "F@1mm", "volume err %", "bbox err %", "watertight", "extract s")
    print(f"mesh of {args.run} at {args.resolution} (box {first.info['box_source']}, voxel "
          f"{1000 * first.info['voxel']:.3f} mm, grid {'x'.join(map(str, first.info['grid_shape']))})")
    print("| " + " | ".join(head) + " |")
    print("| " + " | ".join("---" for _ in head) + " |")
    for r in rows:
        carve = "off" if r["carve"] is None else f"{r['carve']:g}"
        flat = "off" if r["flat_tops"] is None else f"{r['flat_tops']} planes"
        print(f"| {r['threshold']:g} | {r['hidden']:g} | {carve} | {r['silhouettes'] or 'off'} | {flat} | {r['pieces'][0]} of {r['pieces'][1]} "
              f"(min {r['min_piece']:g}) | {r['faces']} | {r['chamfer_mean_mm']:.3f} | {r['chamfer_p95_mm']:.3f} | "
              f"{r['accuracy_mean_mm']:.3f} / {r['completeness_mean_mm']:.3f} | {r['normal_consistency']:.4f} | "
              f"{r['fscore_0.5mm']:.3f} | {r['fscore_1mm']:.3f} | {r['volume_error_pct']:+.2f} | "
              f"{r['bbox_error_pct']:.2f} | {'yes' if r['watertight'] else 'no'} | {r['extract_s']:.1f} |")
    for i, r in enumerate(rows):
        print(f"row {i + 1}: extents {r['extents_mm']} mm (truth {r['extents_gt_mm']}), per axis "
              f"{', '.join(f'{100 * (e / g - 1):+.2f}' for e, g in zip(r['extents_mm'], r['extents_gt_mm']))} %; "
              f"volume {r['volume_cm3']:.2f} cm3 (truth {r['volume_gt_cm3']:.2f})")
    print(f"peak RSS {resource.getrusage(resource.RUSAGE_SELF).ru_maxrss / 1024:.0f} MiB")
    print(f"time per phase, {args.threads} threads (wall s / CPU s, all threads; load average at start and end "
          "of each extraction: other work on the machine slows the wall clock):")
    longest = max((list(r["timing_s"]) for r in rows), key=len)
    phases = list(dict.fromkeys(longest + [p for r in rows for p in r["timing_s"]]))
    phases = [p for p in phases if p != "total"] + ["total"]
    print("| row | " + " | ".join("read run" if p == "load" else p for p in phases) + " | load average |")
    print("| " + " | ".join("---" for _ in range(len(phases) + 2)) + " |")
    for i, r in enumerate(rows):
        cells = [f"{r['timing_s'][p]:.1f} / {r['cpu_s'][p]:.1f}" if p in r["timing_s"] else "-" for p in phases]
        print(f"| {i + 1} | " + " | ".join(cells) + f" | {r['load_average'][0]:.1f} - {r['load_average'][1]:.1f} |")
    out_dir = args.report_dir or args.run / "bench"
    picture = np.concatenate([photo, render_mesh(first, *cam)], axis=1)
    atomic_write_bytes(out_dir / "mesh.png", cv2.imencode(".png", cv2.cvtColor(picture, cv2.COLOR_RGB2BGR))[1].tobytes())
    atomic_write_json(out_dir / "mesh.json", {"resolution": args.resolution, "info": first.info, "rows": rows})
    if args.out:
        unit = write_mesh(first, args.out)
        print(f"mesh -> {args.out} ({unit})")
    print(f"picture -> {out_dir / 'mesh.png'}")
    return 0


if __name__ == "__main__":
    sys.exit(main())
