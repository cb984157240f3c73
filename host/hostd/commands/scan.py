"""`arcscan scan ...`: start (capture, then train, evaluate, export, mesh), train again, watch, list,
pause, resume and cancel jobs of a running hostd.

Talks to hostd's job API over MQTT (arcscan/v1/hostd/[ID/]...) exactly as a script would; it never
opens the job store or the rig itself.
"""

from __future__ import annotations

import argparse
import json
from typing import Any

from hostd.api import POSES_METHODS, ApiClient, END_STATES, fmt_eta, wait_for_job
from hostd.commands.rig import add_connection_args, endpoint
from hostd.config import POSES_INTRINSICS
from hostd.errors import HostdError

__all__ = ["ApiClient", "END_STATES", "register", "wait_for_job"]

REQUEST_TIMEOUT_S = 90.0  # start and train: longer than hostd waits for radiance's model list


def _api(args: argparse.Namespace) -> ApiClient:
    ep = endpoint(args)
    return ApiClient(ep.host, ep.port, ep.username, ep.password, ep.source, ep.tls_ca,
                     ep.hostd_id)  # `with` connects


def _range(text: str) -> list[float]:
    try:
        values = [float(v) for v in text.split(",")]
    except ValueError:
        values = []
    if len(values) not in (2, 3):
        raise argparse.ArgumentTypeError(f"{text!r} is not MIN,MAX[,STEP] in degrees")
    return values


def training_fields(args: argparse.Namespace) -> dict[str, Any]:
    """The training settings given on the command line (hostd's [pipeline] fills in the rest)."""
    out: dict[str, Any] = {}
    for key in ("model", "minutes", "steps", "downscale"):
        if getattr(args, key, None) is not None:
            out[key] = getattr(args, key)
    if getattr(args, "set", None):
        options = {}
        for item in args.set:
            key, sep, value = item.partition("=")
            if not sep or not key:
                raise HostdError(f"--set expects KEY=VALUE, got {item!r}")
            try:
                options[key.strip()] = json.loads(value)
            except ValueError:
                options[key.strip()] = value
        out["set"] = options
    if getattr(args, "no_eval", False):
        out["evaluate"] = False
    if getattr(args, "no_export", False):
        out["export"] = False
    mesh: dict[str, Any] = {}
    if isinstance(getattr(args, "mesh", None), str):
        mesh["format"] = args.mesh
    if getattr(args, "mesh_resolution", None) is not None:
        mesh["resolution"] = args.mesh_resolution
    if mesh or getattr(args, "mesh", None):
        out["mesh"] = mesh or True
    if getattr(args, "no_mesh", False):
        if "mesh" in out:
            raise HostdError("give --mesh or --no-mesh, not both")
        out["mesh"] = False
    # The request's train.poses and train.poses_intrinsics ([pipeline] poses, poses_intrinsics).
    if getattr(args, "poses", None) is not None:
        out["poses"] = args.poses
    if getattr(args, "poses_intrinsics", None) is not None:
        if args.poses == "rig" or (args.poses == "colmap" and args.poses_intrinsics != "focal"):
            # only rig+colmap fits the camera as told; COLMAP alone solves it its own way
            raise HostdError("--poses-intrinsics needs a poses stage that fits the camera as told (--poses "
                             f"rig+colmap), not --poses {args.poses}")
        out["poses_intrinsics"] = args.poses_intrinsics
    return out


def print_job_end(rec: dict[str, Any]) -> None:
    print(f"job {rec['job']}: {rec['state']}, {rec['done']}/{rec['total']} frames"
          + (f": {rec['error']}" if rec.get("error") else "") + f" -> {rec['scan_dir']}")
    if rec.get("run_dir"):
        figures = [f"{name} {rec[name]:.4g}" for name in ("psnr", "ssim") if rec.get(name) is not None]
        print(f"job {rec['job']}: run {rec['run_dir']}" + (f", held-out {', '.join(figures)}" if figures else ""))
    for name, path in (rec.get("onnx") or {}).items():
        print(f"job {rec['job']}: {name} {path}")
    if rec.get("mesh"):
        print(f"job {rec['job']}: mesh {mesh_summary(rec['mesh'])}")


def mesh_summary(mesh: dict[str, Any]) -> str:
    """`PATH (N faces, watertight, mm)` of a job record's mesh."""
    tight = "watertight" if mesh.get("watertight") else "not watertight"
    return f"{mesh['path']} ({mesh.get('faces')} faces, {tight}, {mesh.get('unit')})"


def _start(args: argparse.Namespace) -> int:
    fields: dict[str, Any] = {}
    if args.views is not None:
        fields["views"] = args.views
    if args.arc is not None:
        fields["arc"] = args.arc
    if args.table is not None:
        fields["table"] = args.table
    if not fields:
        fields["plan"] = "grid"
    if args.holdout:
        fields["holdout"] = args.holdout
    if args.name:
        fields["name"] = args.name
    if args.no_train:
        if args.poses is not None or args.poses_intrinsics is not None:
            raise HostdError("--poses and --poses-intrinsics choose how a training gets its poses; not with --no-train")
        fields["train"] = False
    elif training_fields(args):
        fields["train"] = training_fields(args)
    with _api(args) as api:
        # A hostd just started may still be reading radiance's model list (a few seconds).
        ack = api.request("start", timeout=REQUEST_TIMEOUT_S, **fields)
        stages = " -> ".join(ack.get("stages") or ["capture"])
        print(f"job {ack['job']}: {ack['total']} views ({ack.get('holdout', 0)} held out), "
              f"about {fmt_eta(ack.get('estimate_s'))} of capture, into {ack['scan_dir']}; {stages}")
        if not args.wait:
            return 0
        rec = wait_for_job(api, ack["job"], ack["total"], args.wait_timeout, not args.quiet)
    print_job_end(rec)
    return 0 if rec["state"] == "done" else 1


def _train(args: argparse.Namespace) -> int:
    with _api(args) as api:
        ack = api.request("train", timeout=REQUEST_TIMEOUT_S, scan=args.job, **training_fields(args))
        t = ack.get("train") or {}
        budget = f"{t['steps']} steps" if "steps" in t else f"{t.get('minutes', 0):g} min"
        print(f"job {ack['job']}: {t.get('model')} for {budget} on {ack['scan_dir']} -> {ack['run_dir']}; "
              + " -> ".join(ack.get("stages") or []))
        if not args.wait:
            return 0
        rec = wait_for_job(api, ack["job"], 0, args.wait_timeout, not args.quiet)
    print_job_end(rec)
    return 0 if rec["state"] == "done" else 1


def add_training_args(p: argparse.ArgumentParser) -> None:
    p.add_argument("--model", help="radiance model (default: hostd's [pipeline] model, fast)")
    budget = p.add_mutually_exclusive_group()
    budget.add_argument("--minutes", type=float, help="training budget in minutes")
    budget.add_argument("--steps", type=int, help="training budget in optimiser steps")
    p.add_argument("--downscale", type=int, help="training image downscale")
    p.add_argument("--set", action="append", default=[], metavar="KEY=VALUE", help="model option (repeatable)")
    p.add_argument("--no-eval", action="store_true", help="skip the held-out evaluation")
    p.add_argument("--no-export", action="store_true", help="skip the ONNX export")
    p.add_argument("--mesh", nargs="?", const=True, metavar="FORMAT",
                   help="after the export, mesh the object: stl, ply or glb (default: [pipeline] mesh_format)")
    p.add_argument("--mesh-resolution", type=int, metavar="N",
                   help="mesh grid points along the object's longest side (implies --mesh)")
    p.add_argument("--no-mesh", action="store_true", help="no mesh, though [pipeline] mesh is on")
    p.add_argument("--poses", choices=POSES_METHODS, metavar="METHOD",
                   help=f"poses to train on: {', '.join(POSES_METHODS)} (rig: the kinematic ones; the others add a "
                        "poses stage that refines them first, arcscan poses refine; default: [pipeline] poses)")
    p.add_argument("--poses-intrinsics", choices=POSES_INTRINSICS, metavar="FIT",
                   help=f"what the poses stage fits of the camera: {', '.join(POSES_INTRINSICS)} "
                        "(default: [pipeline] poses_intrinsics)")


def current_stage(job: dict[str, Any]) -> str:
    """The stage running or next (else the last that ran), for one-line listings."""
    stages = job.get("stages") or []
    live = next((st for st in stages if st["state"] in ("running", "pending")), None)
    ran = [st for st in stages if st["state"] != "skipped"]
    chosen = live or (ran[-1] if ran else None)
    return f"{chosen['name']}:{chosen['state']}" if chosen else "-"


def _print_jobs(jobs: list[dict[str, Any]]) -> None:
    if not jobs:
        print("no jobs")
        return
    print(f"{'job':24} {'state':10} {'stage':18} {'frames':>9}  scan dir")
    for j in jobs:
        print(f"{j['job']:24} {j['state']:10} {current_stage(j):18} {j['done']:>4}/{j['total']:<4}  "
              f"{j['scan_dir']}" + (f"  ({j['error']})" if j.get("error") else ""))


def _status(args: argparse.Namespace) -> int:
    with _api(args) as api:
        if args.job:
            ack = api.request("status", job=args.job)
            if args.json:
                print(json.dumps(ack["job"], indent=2))
            else:
                _print_jobs([ack["job"]])
            return 0
        ack = api.request("status")
    if args.json:
        print(json.dumps(ack, indent=2))
        return 0
    rig = ack.get("rig") or {}
    state = rig.get("state") or {}
    print(f"hostd: running job {ack.get('running') or '-'}; rig {rig.get('id')} "
          f"{rig.get('status') or 'unknown'}" + (f", {state.get('mode')}" if state else ""))
    _print_jobs(ack.get("jobs", []))
    return 0


def _list(args: argparse.Namespace) -> int:
    with _api(args) as api:
        ack = api.request("list", limit=args.limit)
    if args.json:
        print(json.dumps(ack["jobs"], indent=2))
    else:
        _print_jobs(ack["jobs"])
    return 0


def _job_op(op: str):
    def run(args: argparse.Namespace) -> int:
        with _api(args) as api:
            ack = api.request(op, job=args.job)
        print(f"job {ack['job']}: {ack['state']}")
        return 0
    return run


def register(subparsers: argparse._SubParsersAction) -> None:
    scan = subparsers.add_parser("scan", help="scan jobs of the running hostd")
    sub = scan.add_subparsers(dest="scan_command", metavar="SCANCMD", required=True)

    start = sub.add_parser("start", help="start a scan (default: the 30-degree grid)")
    start.add_argument("--views", type=int, help="N views spread evenly over the reachable sphere")
    start.add_argument("--arc", type=_range, help="grid arc range MIN,MAX[,STEP] degrees")
    start.add_argument("--table", type=_range, help="grid table range MIN,MAX[,STEP] degrees")
    start.add_argument("--holdout", type=int, default=0, help="extra held-out views for evaluation")
    start.add_argument("--name", help="scan folder name under <data-dir>/scans (default: job id)")
    start.add_argument("--no-train", action="store_true", help="capture only (no train, evaluate, export)")
    add_training_args(start)
    start.add_argument("--wait", action="store_true", help="block with a progress bar per stage until it ends")
    start.add_argument("--wait-timeout", type=float, default=None)
    start.add_argument("--quiet", action="store_true", help="no progress bars")
    start.set_defaults(func=_start)

    train = sub.add_parser("train", help="train (evaluate, export) the scan of an earlier job again")
    train.add_argument("job", help="the job whose scan to train on")
    add_training_args(train)
    train.add_argument("--wait", action="store_true", help="block with a progress bar per stage until it ends")
    train.add_argument("--wait-timeout", type=float, default=None)
    train.add_argument("--quiet", action="store_true", help="no progress bars")
    train.set_defaults(func=_train)

    status = sub.add_parser("status", help="hostd, rig and recent jobs, or one job")
    status.add_argument("job", nargs="?")
    status.add_argument("--json", action="store_true")
    status.set_defaults(func=_status)

    lst = sub.add_parser("list", help="list jobs, newest first")
    lst.add_argument("--limit", type=int, default=50)
    lst.add_argument("--json", action="store_true")
    lst.set_defaults(func=_list)

    for op, help_ in (("cancel", "cancel a job (its frames are kept)"),
                      ("pause", "pause a job after the current view"),
                      ("resume", "resume a paused or stopped job")):
        p = sub.add_parser(op, help=help_)
        p.add_argument("job")
        p.set_defaults(func=_job_op(op))

    for p in (start, train, status, lst, *[sub.choices[o] for o in ("cancel", "pause", "resume")]):
        add_connection_args(p)
