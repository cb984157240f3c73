"""`arcscan job show JOB`: one job's stages (state, times, figures), its folders and files;
`arcscan job mesh JOB --out FILE`: a copy of the job's mesh.

Asks the running hostd over its job API, as a script would; it never opens the job store.
"""

from __future__ import annotations

import argparse
import json
import time
from pathlib import Path
from typing import Any

from hostd.atomic import atomic_write_bytes
from hostd.commands.rig import add_connection_args
from hostd.commands.scan import _api, mesh_summary
from hostd.errors import HostdError


def _when(t: Any) -> str:
    return time.strftime("%H:%M:%S", time.localtime(t)) if isinstance(t, (int, float)) else "-"


def _took(stage: dict[str, Any]) -> str:
    start, end = stage.get("started"), stage.get("ended")
    if isinstance(start, (int, float)) and isinstance(end, (int, float)):
        return f"{end - start:.1f} s"
    return "-"


def _figures(name: str, result: dict[str, Any]) -> str:
    if name == "capture":
        return f"{result['frames']} frames" if "frames" in result else ""
    if name == "poses" and result.get("poses"):
        reg = f"{result['registered']} of {result['views']} views registered, " if "registered" in result else ""
        return f"{reg}trains on {result['poses']}" + (" (reused)" if result.get("reused") else "")
    if name == "train":
        parts = [f"step {result['step']}" if result.get("step") is not None else "",
                 f"train PSNR {result['train_psnr']:.2f} dB" if result.get("train_psnr") is not None else "",
                 f"resumed at step {result['resumed_from']}" if result.get("resumed_from") else ""]
        return ", ".join(p for p in parts if p)
    if name == "evaluate" and result.get("psnr") is not None:
        return f"PSNR {result['psnr']:.2f} dB, SSIM {result['ssim']:.4f} over {result.get('n_views')} views"
    if name == "export" and result.get("onnx"):
        return ", ".join(sorted(result["onnx"]))
    if name == "mesh" and result.get("faces") is not None:
        size = " x ".join(f"{e:.4g}" for e in result.get("size") or [])
        return (f"{result['faces']} faces, {'watertight' if result.get('watertight') else 'not watertight'}"
                + (f", {size} {result.get('unit')}" if size else ""))
    return ""


def print_job(rec: dict[str, Any]) -> None:
    print(f"job {rec['job']} ({rec['kind']}): {rec['state']}" + (f": {rec['error']}" if rec.get("error") else ""))
    print(f"  scan  {rec['scan_dir']} ({rec['done']}/{rec['total']} frames)")
    if rec.get("run_dir"):
        print(f"  run   {rec['run_dir']}")
    print(f"  {'stage':9} {'state':8} {'started':>8} {'took':>9}  result")
    for st in rec.get("stages", []):
        detail = st.get("error") or _figures(st["name"], st.get("result") or {})
        print(f"  {st['name']:9} {st['state']:8} {_when(st.get('started')):>8} {_took(st):>9}  {detail}")
    for key, label in (("psnr", "held-out PSNR"), ("ssim", "held-out SSIM")):
        if rec.get(key) is not None:
            print(f"  {label}: {rec[key]:.4f}")
    for name, path in (rec.get("onnx") or {}).items():
        print(f"  onnx {name}: {path}")
    if rec.get("mesh"):
        print(f"  mesh: {mesh_summary(rec['mesh'])}")


def _show(args: argparse.Namespace) -> int:
    with _api(args) as api:
        rec = api.request("status", job=args.job)["job"]
    if args.json:
        print(json.dumps(rec, indent=2))
    else:
        print_job(rec)
    return 0


def job_mesh(rec: dict[str, Any]) -> Path:
    """The mesh file of a job record; HostdError saying why there is none."""
    mesh = rec.get("mesh")
    stage = next((s for s in rec.get("stages", []) if s["name"] == "mesh"), None)
    if not mesh:
        if stage is None:
            raise HostdError(f"job {rec['job']} makes no mesh; mesh its scan with "
                             f"`arcscan scan train {rec['job']} --mesh`")
        why = f": {stage['error']}" if stage.get("error") else ""
        raise HostdError(f"job {rec['job']} has no mesh yet: its mesh stage is {stage['state']}{why}")
    path = Path(mesh["path"])
    if not path.is_file():
        raise HostdError(f"job {rec['job']}'s mesh {path} is not on this machine; run this where hostd "
                         "keeps its data dir")
    return path


def _mesh(args: argparse.Namespace) -> int:
    with _api(args) as api:
        rec = api.request("status", job=args.job)["job"]
    source = job_mesh(rec)
    out = args.out / f"{rec['job']}{source.suffix}" if args.out.is_dir() else args.out
    if out.suffix.lower() != source.suffix:
        raise HostdError(f"{out}: the job's mesh is {source.suffix[1:]} ({source}); name the copy "
                         f"*{source.suffix}, or mesh again with `arcscan scan train {rec['job']} "
                         f"--mesh {out.suffix[1:] or 'FORMAT'}`")
    atomic_write_bytes(out, source.read_bytes())
    print(f"{mesh_summary(rec['mesh'] | {'path': str(out)})} <- job {rec['job']}")
    return 0


def register(subparsers: argparse._SubParsersAction) -> None:
    job = subparsers.add_parser("job", help="one job of the running hostd: stages, figures, paths")
    sub = job.add_subparsers(dest="job_command", metavar="JOBCMD", required=True)
    show = sub.add_parser("show", help="a job's stages, held-out PSNR/SSIM, run folder and ONNX files")
    show.add_argument("job")
    show.add_argument("--json", action="store_true", help="the job record as JSON")
    show.set_defaults(func=_show)
    add_connection_args(show)
    mesh = sub.add_parser("mesh", help="copy a job's mesh (its mesh stage's STL/PLY/glTF) to a file")
    mesh.add_argument("job")
    mesh.add_argument("--out", type=Path, required=True,
                      help="file to write (its suffix the mesh's format), or a folder for JOB.<format>")
    mesh.set_defaults(func=_mesh)
    add_connection_args(mesh)
