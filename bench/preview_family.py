"""The previews over the family of simulated objects: for each object, scan it (`arcscan synth
--object`), train the fast field with the demo's settings, score the field on its held-out views,
export the three previews with the defaults (timed), run bench/previews.py, and measure the march's
depth against the volume baseline's. Prints one table, with the median and the worst object.

Usage: .venv/bin/python bench/preview_family.py [--objects gear,spokes,...] [--work DIR]
           [--sizes 160x120,320x240] [--views 3] [--repeats 3] [--threads 2] [--steps 1700] [--refit]
           [--report]
Each step runs as a subprocess with its log in WORK/OBJECT/logs/; a step whose output is already
there is reused (delete the folder, or pass --refit for the export, to redo it). Each object's
figures go to WORK/OBJECT/record.json as soon as it is done; --report measures nothing and prints
the table of the objects that have one (runs of several sessions, or of a run cut short). Writes
WORK/family.json and WORK/family_<WxH>.png (every object's bench strip, one under the other).

The demo trains for 3 minutes; on an idle 2-core machine that is ~1700 steps, so the family trains
--steps 1700: the same field whatever else the machine is doing.
"""

from __future__ import annotations

import argparse
import json
import statistics
import subprocess
import sys
import time
from pathlib import Path

import cv2
import numpy as np
import torch

ROOT = Path(__file__).resolve().parents[1]
PY = sys.executable
FAMILY = ("gear", "spokes", "lattice", "chair", "cup", "bowl", "assembly", "texture", "glossy")


def step(name: str, cmd: list[str], log_path: Path) -> float:
    """Run one step, its output to log_path; seconds taken. A failure names the step and the log."""
    log_path.parent.mkdir(parents=True, exist_ok=True)
    t = time.monotonic()
    with log_path.open("w") as log:
        rc = subprocess.call(cmd, stdout=log, stderr=subprocess.STDOUT, cwd=ROOT)
    if rc != 0:
        tail = log_path.read_text().strip().splitlines()[-1:] or ["(no output)"]
        raise SystemExit(f"bench/preview_family.py: {name} failed (exit {rc}): {tail[0]}  (log: {log_path})")
    return time.monotonic() - t


def trained_steps(run: Path) -> int:
    path = run / "checkpoint.json"
    return int(json.loads(path.read_text()).get("step", 0)) if path.is_file() else 0


def depth_figures(run: Path, views: int, threads: int) -> dict:
    """The march's depth against the baseline's on the first held-out views (DepthAgreement)."""
    from radiance.distill import as_point_field, load_raymarcher
    from radiance.rundir import RunDir
    from radiance.data.rays import image_rays
    from radiance.evaluation import load_run
    from radiance.preview_depth import depth_agreement
    from radiance.renderers.avr import AVRConfig

    torch.set_num_threads(threads)
    model, dataset, _ = load_run(run)
    field = as_point_field(model.eval())
    marcher, _ = load_raymarcher(RunDir(run).raymarcher_fit, field)
    meta = json.loads((run / "bench" / "previews.json").read_text())
    samples = int(meta.get("baseline", {}).get("samples") or 96)
    rays = [image_rays(dataset, int(i)) for i in list(dataset.test_indices)[:views]]
    o, d = torch.cat([r[0] for r in rays]), torch.cat([r[1] for r in rays])
    avr_delta = AVRConfig().delta
    return depth_agreement(field, marcher.eval(), o, d, samples, avr_delta).to_dict()


def one_object(name: str, args: argparse.Namespace) -> dict:
    base = args.work / name
    logs = base / "logs"
    scan, run = base / "scan", base / "run"
    times: dict[str, float] = {}
    if not (scan / "transforms.json").is_file():
        times["scan"] = step("synth", [str(Path(PY).with_name("arcscan")), "synth", "--object", name, "--views", "96",
                                       "--holdout", "8", "--size", "640x480", "--out", str(scan)], logs / "synth.log")
    if trained_steps(run) < args.steps:
        times["train"] = step("train", [PY, "-m", "radiance", "train", "--data", str(scan), "--downscale", "4",
                                        "--steps", str(args.steps), "--threads", str(args.threads),
                                        "--progress", "log", "--out", str(run)] +
                              (["--resume"] if (run / "checkpoint.pt").is_file() else []), logs / "train.log")
    if not (run / "eval.json").is_file():
        step("eval", [PY, "-m", "radiance", "eval", str(run), "--threads", str(args.threads)], logs / "eval.log")
    export_log = logs / "export.log"
    if args.refit or not (run / "onnx" / "avr.onnx").is_file():
        times["export"] = step("export", [PY, "-m", "radiance", "export", str(run), "--refit",
                                          "--threads", str(args.threads)], export_log)
        (base / "export_s.txt").write_text(f"{times['export']:.1f}\n")
    export_s = float((base / "export_s.txt").read_text()) if (base / "export_s.txt").is_file() else float("nan")
    step("previews", [PY, str(ROOT / "bench" / "previews.py"), str(run), "--sizes", args.sizes, "--views",
                      str(args.views), "--repeats", str(args.repeats), "--threads", str(args.threads),
                      "--no-reference"], logs / "previews.log")
    bench = json.loads((run / "bench" / "previews.json").read_text())
    field_psnr = json.loads((run / "eval.json").read_text())["psnr"]
    depth = depth_figures(run, args.views, args.threads)
    rows = {(r["size"], r["renderer"]): r for r in bench["results"]}
    record = {"object": name, "field_psnr": field_psnr, "export_s": export_s, "depth": depth,
            "results": bench["results"], "sizes": sorted({r["size"] for r in bench["results"]},
                                                         key=lambda s: int(s.split("x")[0])),
            "rows": {f"{k[0]} {k[1]}": v for k, v in rows.items()}}
    (base / "record.json").write_text(json.dumps(record, indent=1))
    return record


def table(records: list[dict], sizes: list[str]) -> list[str]:
    head = ["object", "field dB"]
    for s in sizes:
        head += [f"{s} volume dB", "RM dPSNR", "RM x", "RM fps", "AVR dPSNR", "AVR x"]
    head += ["depth err med", "p90", "1st surface outside AVR", "export s"]
    lines = ["| " + " | ".join(head) + " |", "|" + " --- |" * len(head)]

    def cells(rec: dict) -> list[str]:
        c = [rec["object"], f"{rec['field_psnr']:.2f}"]
        for s in sizes:
            vol, rm, avr = (rec["rows"][f"{s} {r}"] for r in ("volume", "raymarcher", "avr"))
            c += [f"{vol['psnr']:.2f}", f"{rm['dpsnr']:+.2f}", f"{rm['speedup']:.1f}", f"{rm['fps']:.1f}",
                  f"{avr['dpsnr']:+.2f}", f"{avr['speedup']:.1f}"]
        d = rec["depth"]
        c += [f"{d['median']:.4f}", f"{d['p90']:.4f}", f"{100 * d['first_surface_outside_window']:.1f} %",
              f"{rec['export_s']:.0f}"]
        return c

    for rec in records:
        lines.append("| " + " | ".join(cells(rec)) + " |")
    if len(records) > 1:
        for label, pick in (("median", statistics.median), ("worst", None)):
            c = [label, f"{(pick or min)(r['field_psnr'] for r in records):.2f}"]
            for s in sizes:
                get = lambda r, k, s=s: r["rows"][f"{s} {k[0]}"][k[1]]
                vals = {
                    "vol": [get(r, ("volume", "psnr")) for r in records],
                    "rm_d": [get(r, ("raymarcher", "dpsnr")) for r in records],
                    "rm_x": [get(r, ("raymarcher", "speedup")) for r in records],
                    "rm_f": [get(r, ("raymarcher", "fps")) for r in records],
                    "avr_d": [get(r, ("avr", "dpsnr")) for r in records],
                    "avr_x": [get(r, ("avr", "speedup")) for r in records],
                }
                f = pick or min
                c += [f"{f(vals['vol']):.2f}", f"{f(vals['rm_d']):+.2f}", f"{f(vals['rm_x']):.1f}",
                      f"{f(vals['rm_f']):.1f}", f"{f(vals['avr_d']):+.2f}", f"{f(vals['avr_x']):.1f}"]
            worst = pick is None
            dm = [r["depth"]["median"] for r in records]
            d9 = [r["depth"]["p90"] for r in records]
            dw = [r["depth"]["first_surface_outside_window"] for r in records]
            ex = [r["export_s"] for r in records if r["export_s"] == r["export_s"]] or [float("nan")]  # not NaN
            c += [f"{(max if worst else statistics.median)(dm):.4f}", f"{(max if worst else statistics.median)(d9):.4f}",
                  f"{100 * (max if worst else statistics.median)(dw):.1f} %",
                  f"{(max if worst else statistics.median)(ex):.0f}"]
            lines.append("| " + " | ".join(c) + " |")
    return lines


def main(argv: list[str] | None = None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--objects", default=",".join(FAMILY))
    ap.add_argument("--work", type=Path, default=ROOT / "build" / "family")
    ap.add_argument("--sizes", default="160x120,320x240")
    ap.add_argument("--views", type=int, default=3)
    ap.add_argument("--repeats", type=int, default=3)
    ap.add_argument("--threads", type=int, default=2)
    ap.add_argument("--steps", type=int, default=1700, help="fast-field training steps (default 1700, the demo's 3 min)")
    ap.add_argument("--refit", action="store_true", help="export again even where the ONNX files exist")
    ap.add_argument("--report", action="store_true",
                    help="measure nothing: the table of the objects whose WORK/OBJECT/record.json exists")
    args = ap.parse_args(argv)
    names = [n.strip() for n in args.objects.split(",") if n.strip()]
    unknown = [n for n in names if n not in FAMILY]
    if unknown:
        raise SystemExit(f"unknown object(s) {', '.join(unknown)}; the family is {', '.join(FAMILY)}")
    records = []
    if args.report:
        records = [json.loads((args.work / n / "record.json").read_text()) for n in names
                   if (args.work / n / "record.json").is_file()]
        if not records:
            raise SystemExit(f"no WORK/OBJECT/record.json under {args.work} for {', '.join(names)}")
        names = []
    t_start = time.monotonic()
    for k, name in enumerate(names):
        rec = one_object(name, args)
        records.append(rec)
        done = k + 1
        eta = (time.monotonic() - t_start) / done * (len(names) - done)
        print(f"[{done}/{len(names)}] {name}: field {rec['field_psnr']:.2f} dB, " + ", ".join(
            f"{r['size']} {r['renderer']} {r['dpsnr']:+.2f} dB {r['speedup']:.1f}x"
            for r in rec["results"] if r["renderer"] != "volume") + f"  (eta {eta / 60:.0f} min)", flush=True)
    sizes = records[0]["sizes"]
    print(f"\nfamily of {len(records)} objects ({', '.join(r['object'] for r in records)}); {args.steps} training steps, {args.views} held-out views, "
          f"median of {args.repeats} renders, {args.threads} threads; depth in box sides")
    for line in table(records, sizes):
        print(line)
    args.work.mkdir(parents=True, exist_ok=True)
    (args.work / "family.json").write_text(json.dumps(records, indent=1))
    for s in sizes:
        strips = [cv2.imread(str(args.work / r["object"] / "run" / "bench" / f"previews_{s}.png")) for r in records]
        strips = [im for im in strips if im is not None]
        if strips:
            width = max(im.shape[1] for im in strips)
            strips = [np.pad(im, ((0, 0), (0, width - im.shape[1]), (0, 0)), constant_values=255) for im in strips]
            cv2.imwrite(str(args.work / f"family_{s}.png"), np.concatenate(strips, axis=0))
    print(f"wrote {args.work / 'family.json'} and family_<size>.png")
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
