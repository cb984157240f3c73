"""`arcscan job show JOB`: one job's stages (state, times, figures), its folders and files.

Asks the running hostd over its job API, as a script would; it never opens the job store.
"""

from __future__ import annotations

import argparse
import json
import time
from typing import Any

from hostd.commands.rig import add_connection_args
from hostd.commands.scan import _api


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
    if name == "train":
        parts = [f"step {result['step']}" if result.get("step") is not None else "",
                 f"train PSNR {result['train_psnr']:.2f} dB" if result.get("train_psnr") is not None else "",
                 f"resumed at step {result['resumed_from']}" if result.get("resumed_from") else ""]
        return ", ".join(p for p in parts if p)
    if name == "evaluate" and result.get("psnr") is not None:
        return f"PSNR {result['psnr']:.2f} dB, SSIM {result['ssim']:.4f} over {result.get('n_views')} views"
    if name == "export" and result.get("onnx"):
        return ", ".join(sorted(result["onnx"]))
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


def _show(args: argparse.Namespace) -> int:
    with _api(args) as api:
        rec = api.request("status", job=args.job)["job"]
    if args.json:
        print(json.dumps(rec, indent=2))
    else:
        print_job(rec)
    return 0


def register(subparsers: argparse._SubParsersAction) -> None:
    job = subparsers.add_parser("job", help="one job of the running hostd: stages, figures, paths")
    sub = job.add_subparsers(dest="job_command", metavar="JOBCMD", required=True)
    show = sub.add_parser("show", help="a job's stages, held-out PSNR/SSIM, run folder and ONNX files")
    show.add_argument("job")
    show.add_argument("--json", action="store_true", help="the job record as JSON")
    show.set_defaults(func=_show)
    add_connection_args(show)
