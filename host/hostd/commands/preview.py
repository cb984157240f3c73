"""`arcscan preview RUN|JOB`: a view, an orbit (GIF/MP4) or a contact sheet from a run's exported
ONNX renderers, or the three side by side with their fps. A job id is looked up in the running
hostd (its job API) for the job's run folder.

Thin glue over radiance.preview, which runs on onnxruntime alone: nothing here may import torch,
and the output file is written atomically or not at all.
"""

from __future__ import annotations

import argparse
import logging
import sys
import time
from pathlib import Path

import numpy as np

from hostd.atomic import atomic_write_bytes
from hostd.commands.dataset import _size
from hostd.commands.rig import add_connection_args
from hostd.errors import HostdError

log = logging.getLogger(__name__)

RENDERERS = ("raymarcher", "avr", "volume")


def register(subparsers: argparse._SubParsersAction) -> None:
    p = subparsers.add_parser(
        "preview", help="render a run's ONNX previews (view, orbit GIF/MP4, contact sheet, comparison)",
        description="Render with onnxruntime from RUN/onnx (written by `python -m radiance export RUN`). "
                    "--out's suffix picks the kind: .png is a view (or a contact sheet with --orbit), "
                    ".gif / .mp4 an orbit.")
    p.add_argument("run", help="run directory with onnx/{volume,raymarcher,avr}.onnx, or a hostd job id")
    p.add_argument("--renderer", choices=RENDERERS, default="raymarcher", help="default raymarcher")
    p.add_argument("--orbit", type=int, default=0, metavar="N", help="N views around the object (default: one)")
    p.add_argument("--size", type=_size, default=None, help="WxH (default: the scan's image size)")
    p.add_argument("--compare", action="store_true", help="volume, raymarcher and AVR side by side with fps")
    p.add_argument("--fps", type=float, default=12.0, help="frame rate of a GIF/MP4 (default 12)")
    p.add_argument("--threads", type=int, default=None, help="onnxruntime threads (default: all cores)")
    p.add_argument("--out", type=Path, required=True, help="output file: .png, .gif or .mp4")
    p.set_defaults(func=run_preview)
    add_connection_args(p)


def resolve_run(args: argparse.Namespace) -> Path:
    """The run folder: RUN itself when it is a folder, else the run of hostd's job RUN."""
    path = Path(args.run)
    if path.is_dir():
        return path
    if "/" in args.run or not args.run:
        raise HostdError(f"{args.run}: no such run folder")
    from hostd.commands.scan import _api

    with _api(args) as api:
        record = api.request("status", job=args.run)["job"]
    if not record.get("run_dir"):
        raise HostdError(f"job {args.run} has no run folder (it was a capture only)")
    export = next((s for s in record.get("stages", []) if s["name"] == "export"), None)
    if export is not None and export["state"] != "done":
        raise HostdError(f"job {args.run}'s export is {export['state']}; its previews are not there yet")
    return Path(record["run_dir"])


def run_preview(args: argparse.Namespace) -> int:
    from radiance.errors import RadianceError

    try:
        return _run(args)
    except RadianceError as exc:
        raise HostdError(str(exc)) from None


def _run(args: argparse.Namespace) -> int:
    from radiance import preview as pv

    suffix = args.out.suffix.lower()
    if suffix not in (".png", ".jpg", ".gif", ".mp4"):
        raise HostdError(f"--out {args.out}: unsupported type {suffix or '(none)'}; use .png, .gif or .mp4")
    if args.orbit < 0:
        raise HostdError(f"--orbit must be >= 0, got {args.orbit}")
    if suffix in (".gif", ".mp4") and args.orbit < 2:
        raise HostdError(f"--out {args.out}: an animation needs --orbit N with N >= 2")
    names = ["volume", "raymarcher", "avr"] if args.compare else [args.renderer]
    models = pv.load_previews(resolve_run(args), names, threads=args.threads)
    camera = models[names[0]].meta["camera"]
    width, height = args.size or (int(camera["width"]), int(camera["height"]))
    cams = pv.orbit_cameras(camera, max(args.orbit, 1), width, height)

    frames: list[np.ndarray] = []
    seconds = {n: [] for n in names}
    t_start = time.monotonic()
    for k, cam in enumerate(cams):
        panels = []
        for n in names:
            out = models[n].render(cam)
            seconds[n].append(out["seconds"])
            img = pv.to_uint8(out["rgb"])
            if args.compare:
                img = pv.label(img, f"{n} {1.0 / max(out['seconds'], 1e-9):.1f} fps")
            panels.append(img)
        frames.append(np.concatenate(panels, axis=1))
        if len(cams) > 1:
            done = k + 1
            eta = (time.monotonic() - t_start) / done * (len(cams) - done)
            print(f"\rpreview: {done}/{len(cams)} frames, eta {eta:.0f} s", end="", file=sys.stderr, flush=True)
    if len(cams) > 1:
        print(file=sys.stderr)

    if suffix in (".png", ".jpg") and len(frames) > 1:
        data = pv.encode([pv.contact_sheet(frames, columns=1 if args.compare else None)], suffix)
    else:
        data = pv.encode(frames, suffix, fps=args.fps)
    atomic_write_bytes(args.out, data)
    for n in names:
        med = float(np.median(seconds[n]))
        print(f"{n}: {width}x{height}, median {med * 1000:.1f} ms/frame = {1.0 / max(med, 1e-9):.1f} fps")
    print(f"wrote {args.out}")
    return 0
