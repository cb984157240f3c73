"""`arcscan synth` (a dataset of a simulated object, no rig needed) and `arcscan dataset verify`.

Thin glue over hostd.simworld and hostd.dataset: it parses arguments and shows progress; it
never writes outside --out and never overwrites a folder that is not a partial synth dataset.
"""

from __future__ import annotations

import argparse
import logging
import re
import sys
import time

from hostd.errors import HostdError

log = logging.getLogger(__name__)

SHEET = "contact_sheet.png"  # next to transforms.json; NeRF tools ignore files they are not told about


def _size(text: str) -> tuple[int, int]:
    m = re.fullmatch(r"(\d+)[xX](\d+)", text.strip())
    if not m or int(m.group(1)) < 8 or int(m.group(2)) < 8:
        raise argparse.ArgumentTypeError(f"size must be WIDTHxHEIGHT with both at least 8, e.g. 640x480; got {text!r}")
    return int(m.group(1)), int(m.group(2))


def _positive(text: str) -> int:
    try:
        value = int(text)
    except ValueError:
        raise argparse.ArgumentTypeError(f"expected an integer, got {text!r}") from None
    if value < 0:
        raise argparse.ArgumentTypeError(f"expected a non-negative integer, got {text!r}")
    return value


def register(subparsers: argparse._SubParsersAction) -> None:
    from hostd.simworld.catalogue import OBJECT_INFO, OBJECT_NAMES

    synth = subparsers.add_parser(
        "synth", help="write a scan dataset of a simulated object (no rig needed)",
        description="Render a simulated object from the poses a scan would use and write a "
                    "nerfstudio/instant-ngp dataset. A partial dataset made with the same options is resumed. "
                    "Objects: " + "; ".join(f"{k}: {v}" for k, v in OBJECT_INFO.items()) + ".")
    synth.add_argument("--views", type=_positive, required=True, help="number of training views (>= 3)")
    synth.add_argument("--out", required=True, help="dataset folder (new, empty, or a partial synth dataset)")
    synth.add_argument("--size", type=_size, default=(640, 480), help="image size WxH (default 640x480)")
    synth.add_argument("--object", default="gear", choices=OBJECT_NAMES, metavar="NAME",
                       help=f"simulated object, one of {', '.join(OBJECT_NAMES)} (default gear)")
    synth.add_argument("--seed", type=_positive, default=0,
                       help="member of the object's family (0: its reference member)")
    synth.add_argument("--holdout", type=_positive, default=0, help="extra held-out views for evaluation")
    synth.add_argument("--noise", type=float, default=1.0, help="sensor read noise, 8-bit levels (default 1)")
    synth.add_argument("--geometry", default=None, help="TOML file with a [geometry] section (default: the research rig)")
    synth.add_argument("--true-geometry", default=None, metavar="FILE",
                       help="an imperfect rig: a TOML file with a [true_geometry] table of its errors, or 'hobby' "
                            "(the default error set); images come from the true poses, transforms.json keeps the "
                            "configured ones and transforms_true.json the truth (for evaluation only)")
    synth.set_defaults(func=run_synth)

    dataset = subparsers.add_parser("dataset", help="inspect datasets on disk")
    sub = dataset.add_subparsers(dest="dataset_command", metavar="ACTION", required=True)
    verify = sub.add_parser("verify", help="check a dataset folder and print a summary",
                            description="Check transforms.json, every image and its recorded sha256; "
                                        "print a summary, or one line naming the file and the problem.")
    verify.add_argument("folder", help="dataset folder (or its transforms.json)")
    verify.add_argument("--colmap", action="store_true",
                        help="also run COLMAP on the images and report how well its rotations agree with the poses")
    verify.set_defaults(func=run_verify)


def run_synth(args: argparse.Namespace) -> int:
    from tqdm import tqdm

    from hostd.dataset import DatasetWriter, Truth
    from hostd.geometry import TrueRig, camera_to_world, load_geometry, load_rig_errors
    from hostd.simworld import RenderOptions, SimWorld
    from hostd.simworld.objects import make_object
    from hostd.planner import ring_holdouts, ring_poses

    geometry = load_geometry(args.geometry)
    width, height = args.size
    intrinsics = geometry.camera.scaled(width, height)
    grid = ring_poses(args.views, geometry)
    held = ring_holdouts(args.holdout, geometry, n_grid=args.views)
    plan = [(a, t, False) for a, t in grid] + [(a, t, True) for a, t in held]
    obj = make_object(args.object, args.seed)
    true_rig = truth = None
    if args.true_geometry:
        true_rig = TrueRig(geometry, load_rig_errors(args.true_geometry))
        truth = Truth(true_rig.geometry.camera.scaled(width, height), true_rig.record())
    # The true poses of the whole plan, in the order the rig would visit it (backlash depends on
    # the last move), so a resumed synth gives every frame the pose the first run would have.
    true_poses = [true_rig.pose(a, t) if true_rig else None for a, t, _ in plan]
    source = {"kind": "synth", "seed": args.seed, "views": args.views, "holdout": args.holdout,
              "noise": args.noise}
    # The gear's datasets keep their `gear` block; every object records its name and dimensions.
    source.update({"gear": obj.params} if obj.name == "gear" else {"object": obj.name, "params": obj.params})
    writer = DatasetWriter.open(args.out, intrinsics, {
        "source": source, "geometry": geometry.to_dict(), **SimWorld.dataset_info(obj)}, truth=truth)
    done = {(f["arcscan"]["arc_cmd"], f["arcscan"]["table_cmd"], f["arcscan"]["holdout"]) for f in writer.frames}
    todo = [(i, *p) for i, p in enumerate(plan) if p not in done]
    if done:
        log.info("resuming %s: %d of %d frames already there", args.out, len(plan) - len(todo), len(plan))
    world = SimWorld(obj)  # after the folder check: a refusal should not wait for Open3D
    options = RenderOptions(noise_sigma=args.noise)
    t0 = time.monotonic()
    with tqdm(total=len(plan), initial=len(plan) - len(todo), desc="synth", unit="view", file=sys.stderr,
              dynamic_ncols=True, mininterval=0.5) as bar:
        for index, arc, table, holdout in todo:
            c2w = camera_to_world(arc, table, geometry)
            true_c2w, true_angles = true_poses[index] or (None, None)
            frame = world.render(c2w if truth is None else true_c2w, intrinsics if truth is None else truth.intrinsics,
                                 options, seed=args.seed * 100003 + index)
            writer.add_frame(frame.rgb, c2w, arc=arc, table=table, holdout=holdout, alpha=frame.alpha,
                             extra={"exposure": frame.exposure}, true_c2w=true_c2w, true_angles=true_angles)
            bar.update(1)
    writer.finish()
    from hostd.atomic import atomic_write_bytes
    from hostd.dataset import contact_sheet, encode_png, load_dataset

    sheet = atomic_write_bytes(writer.folder / SHEET, encode_png(contact_sheet(load_dataset(writer.folder))))
    print(f"wrote {len(plan)} views ({len(held)} held out) at {width}x{height} to {args.out} "
          f"in {time.monotonic() - t0:.1f} s; object {obj.name} seed {obj.seed}; contact sheet {sheet}"
          + ("" if truth is None else f"; true poses in {writer.folder / 'transforms_true.json'}"))
    return 0


def run_verify(args: argparse.Namespace) -> int:
    from hostd.dataset import load_dataset

    dataset = load_dataset(args.folder)
    print(dataset.summary())
    if args.colmap:
        import tempfile

        from hostd.dataset import colmap_rotations, rotation_disagreement_deg

        with tempfile.TemporaryDirectory(prefix="arcscan-colmap-") as work:
            t0 = time.monotonic()
            rotations = colmap_rotations(dataset, work)
            error = rotation_disagreement_deg({f.file_path: f.transform_matrix for f in dataset.frames}, rotations)
        print(f"COLMAP registered {len(rotations)}/{len(dataset.frames)} views in {time.monotonic() - t0:.0f} s; "
              f"median relative-rotation disagreement with the poses {error:.2f} deg")
    if not dataset.complete and dataset.meta:
        raise HostdError(f"{dataset.folder}: the dataset is partial (a scan or synth did not finish); resume it")
    return 0
