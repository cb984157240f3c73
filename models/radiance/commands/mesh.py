"""`radiance mesh RUN --out part.stl|ply|glb`: the scanned object as a mesh at true scale.

Parses options only; the extraction is in radiance.mesh.
"""

from __future__ import annotations

import argparse
import json
from pathlib import Path

import torch

from radiance.errors import RadianceError
from radiance.mesh import (DEFAULT_CARVE, DEFAULT_FLAT_DEPTH, DEFAULT_HIDDEN, DEFAULT_THRESHOLD, FORMATS, MeshOptions,
                           extract_mesh, parse_box, write_mesh)


def _box(text: str):
    # argparse reports only its own error types as a usage line; anything else would be a traceback.
    try:
        return parse_box(text)
    except RadianceError as exc:
        raise argparse.ArgumentTypeError(str(exc)) from None


def add_arguments(p: argparse.ArgumentParser) -> None:
    p.add_argument("run", type=Path, help="run directory written by `radiance train`")
    p.add_argument("--out", type=Path, required=True,
                   help=f"mesh file: {', '.join(FORMATS)} (STL and PLY in millimetres, glTF in metres)")
    p.add_argument("--resolution", type=int, default=MeshOptions.resolution,
                   help=f"grid points along the box's longest side (default {MeshOptions.resolution})")
    p.add_argument("--threshold", type=float,
                   help=f"surface density, 1 / world unit (default {DEFAULT_THRESHOLD:g}, for the fast field)")
    p.add_argument("--hidden", type=float, default=DEFAULT_HIDDEN,
                   help=f"optical depth from outside past which a point is inside whatever its density "
                        f"(default {DEFAULT_HIDDEN:g})")
    p.add_argument("--carve", type=float, default=DEFAULT_CARVE,
                   help=f"outside is where a training camera's ray reaches before this optical depth "
                        f"(default {DEFAULT_CARVE:g}; 0 = no carving from the cameras)")
    p.add_argument("--carve-views", type=int, default=MeshOptions.carve_views,
                   help=f"training views that carve (default {MeshOptions.carve_views})")
    p.add_argument("--carve-agree", type=int, default=MeshOptions.carve_agree,
                   help=f"views that must see a point as outside (default {MeshOptions.carve_agree})")
    p.add_argument("--box", type=_box, metavar="X0,Y0,Z0,X1,Y1,Z1",
                   help="extract within this box (world units); default the object box the scan records, "
                        "cut at the turntable's top plane")
    p.add_argument("--silhouettes", type=int, default=MeshOptions.silhouettes,
                   help=f"training views whose object masks (when the scan records them) carve away what "
                        f"projects outside the object (default {MeshOptions.silhouettes}; 0 = off)")
    p.add_argument("--silhouette-agree", type=int, default=MeshOptions.silhouette_agree,
                   help=f"masks that must see a point as outside (default {MeshOptions.silhouette_agree})")
    p.add_argument("--min-piece", type=float, default=MeshOptions.min_piece,
                   help=f"keep every piece with at least this fraction of the largest piece's surface area "
                        f"(default {MeshOptions.min_piece:g}; 1 = the largest only)")
    p.add_argument("--flat-tops", action=argparse.BooleanOptionalAction, default=MeshOptions.flat_tops,
                   help="put each horizontal face (a plate's, a seat's, a gear's face) on one plane, at the height "
                        "where the training cameras see it (default on; --no-flat-tops: off)")
    p.add_argument("--flat-depth", type=float, default=DEFAULT_FLAT_DEPTH,
                   help=f"optical depth along the cameras' rays where a flat top's plane lies "
                        f"(default {DEFAULT_FLAT_DEPTH:g})")
    p.add_argument("--flat-band", type=float, default=MeshOptions.flat_band,
                   help=f"voxels from its plane a vertex may lie and be moved onto it (default {MeshOptions.flat_band:g})")
    p.add_argument("--flat-area", type=float, default=MeshOptions.flat_area,
                   help=f"least fraction of the surface a flat top needs (default {MeshOptions.flat_area:g})")
    p.add_argument("--smooth", type=int, default=0, help="Taubin smoothing iterations (default 0)")
    p.add_argument("--faces", type=int, help="decimate to about this many triangles")
    p.add_argument("--checkpoint", type=Path, help="mesh this checkpoint instead of the run's latest")
    p.add_argument("--threads", type=int, help="torch threads (default: all cores)")
    p.add_argument("--json", action="store_true",
                   help="print the mesh's path, format, unit, faces, watertightness and size as one JSON line "
                        "(for services)")


def run(args: argparse.Namespace) -> int:
    if args.threads:
        torch.set_num_threads(args.threads)
    options = MeshOptions(resolution=args.resolution, threshold=args.threshold, hidden=args.hidden, box=args.box,
                          carve=args.carve or None, carve_views=args.carve_views, carve_agree=args.carve_agree,
                          silhouettes=args.silhouettes, silhouette_agree=args.silhouette_agree,
                          min_piece=args.min_piece, flat_tops=args.flat_tops, flat_depth=args.flat_depth,
                          flat_band=args.flat_band, flat_area=args.flat_area, smooth=args.smooth, faces=args.faces)
    mesh = extract_mesh(args.run, options, checkpoint=args.checkpoint)
    unit = write_mesh(mesh, args.out)
    scale = 1000.0 if unit == "mm" else 1.0
    size = " x ".join(f"{scale * e:.4g}" for e in mesh.vertices.max(0) - mesh.vertices.min(0))
    info = mesh.info
    if args.json:
        print(json.dumps({"mesh": str(args.out), "format": args.out.suffix.lower()[1:], "unit": unit,
                          "faces": len(mesh.faces), "vertices": len(mesh.vertices),
                          "watertight": bool(info["watertight"]),
                          "size": [round(scale * float(e), 4) for e in mesh.vertices.max(0) - mesh.vertices.min(0)],
                          "threshold": info["threshold"], "resolution": info["resolution"],
                          "pieces": info["pieces"], "pieces_kept": info["pieces_kept"], "mesh_s": info["timing_s"]["total"]}))
        return 0
    print(f"{len(mesh.faces)} faces, {'watertight' if info['watertight'] else 'not watertight'}, {size} {unit} "
          f"(threshold {info['threshold']:g}, {info['resolution']} points across {info['box_source']}) "
          f"in {info['timing_s']['total']:.1f} s -> {args.out}")
    return 0
