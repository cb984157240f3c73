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
import os
import resource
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


# The targets of the family's previews (issue 11); verdicts() checks the table against them.
TARGETS = ("Raymarcher within 0.5 dB at >= 50x on the median object, no object worse than 1.0 dB; "
           "AVR within 0.2 dB at >= 8x median, none worse than 0.5 dB; Raymarcher >= 10 fps at the "
           "smallest size on every object; export <= 240 s")


def step(name: str, cmd: list[str], log_path: Path, cpu: dict | None = None) -> float:
    """Run one step, its output to log_path; seconds taken. A failure names the step and the log.
    With cpu, its user + sys seconds go in cpu["s"] (what the step costs, whatever else runs)."""
    log_path.parent.mkdir(parents=True, exist_ok=True)
    t = time.monotonic()
    before = resource.getrusage(resource.RUSAGE_CHILDREN)
    with log_path.open("w") as log:
        rc = subprocess.call(cmd, stdout=log, stderr=subprocess.STDOUT, cwd=ROOT)
    after = resource.getrusage(resource.RUSAGE_CHILDREN)
    if cpu is not None:
        cpu["s"] = (after.ru_utime - before.ru_utime) + (after.ru_stime - before.ru_stime)
    if rc != 0:
        tail = log_path.read_text().strip().splitlines()[-1:] or ["(no output)"]
        raise SystemExit(f"bench/preview_family.py: {name} failed (exit {rc}): {tail[0]}  (log: {log_path})")
    return time.monotonic() - t


def code_commit() -> str:
    """The commit of the code measured, the packages under models/ and host/ (with '+changes' where
    they differ from it), or 'unknown'."""
    try:
        head = subprocess.run(["git", "-C", str(ROOT), "rev-parse", "--short", "HEAD"], capture_output=True,
                              text=True, check=True).stdout.strip()
        dirty = subprocess.run(["git", "-C", str(ROOT), "status", "--porcelain", "--untracked-files=no", "--",
                                "models", "host"], capture_output=True, text=True, check=True).stdout.strip()
    except (OSError, subprocess.CalledProcessError):
        return "unknown"
    return head + ("+changes" if dirty else "")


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
    load: dict[str, float] = {}
    if args.refit or not (run / "onnx" / "avr.onnx").is_file():
        cpu: dict[str, float] = {}
        load["export_start"] = os.getloadavg()[0]
        times["export"] = step("export", [PY, "-m", "radiance", "export", str(run), "--refit",
                                          "--threads", str(args.threads)], export_log, cpu)
        load["export_end"] = os.getloadavg()[0]
        (base / "export_s.txt").write_text(f"{times['export']:.1f}\n")
        (base / "export_cpu_s.txt").write_text(f"{cpu['s']:.1f}\n")
    export_s = float((base / "export_s.txt").read_text()) if (base / "export_s.txt").is_file() else float("nan")
    cpu_path = base / "export_cpu_s.txt"
    export_cpu_s = float(cpu_path.read_text()) if cpu_path.is_file() else float("nan")
    load["previews_start"] = os.getloadavg()[0]
    step("previews", [PY, str(ROOT / "bench" / "previews.py"), str(run), "--sizes", args.sizes, "--views",
                      str(args.views), "--repeats", str(args.repeats), "--threads", str(args.threads),
                      "--no-reference"], logs / "previews.log")
    load["previews_end"] = os.getloadavg()[0]
    bench = json.loads((run / "bench" / "previews.json").read_text())
    field_psnr = json.loads((run / "eval.json").read_text())["psnr"]
    depth = depth_figures(run, args.views, args.threads)
    rows = {(r["size"], r["renderer"]): r for r in bench["results"]}
    record = {"object": name, "commit": code_commit(), "load": load, "field_psnr": field_psnr,
              "export_s": export_s, "export_cpu_s": export_cpu_s, "depth": depth,
            "results": bench["results"], "sizes": sorted({r["size"] for r in bench["results"]},
                                                         key=lambda s: int(s.split("x")[0])),
            "rows": {f"{k[0]} {k[1]}": v for k, v in rows.items()}}
    (base / "record.json").write_text(json.dumps(record, indent=1))
    return record


def _nan(x) -> float:
    return float("nan") if x is None else float(x)


def _cell(fmt: str, value: float) -> str:
    return fmt.format(value) if value == value else "-"


# Per column: its figure from a record, its format, and whether the worst is the smallest (True) or
# the largest (False).
def _columns(sizes: list[str]) -> list[tuple[str, object, str, bool]]:
    cols: list[tuple[str, object, str, bool]] = [("field dB", lambda r: r["field_psnr"], "{:.2f}", True)]
    for s in sizes:
        def get(r, renderer, key, s=s):
            return r["rows"][f"{s} {renderer}"][key]
        cols += [
            (f"{s} volume dB", lambda r, g=get: g(r, "volume", "psnr"), "{:.2f}", True),
            ("RM dPSNR", lambda r, g=get: g(r, "raymarcher", "dpsnr"), "{:+.2f}", True),
            ("RM x", lambda r, g=get: g(r, "raymarcher", "speedup"), "{:.1f}", True),
            ("RM fps", lambda r, g=get: g(r, "raymarcher", "fps"), "{:.1f}", True),
            ("AVR dPSNR", lambda r, g=get: g(r, "avr", "dpsnr"), "{:+.2f}", True),
            ("AVR x", lambda r, g=get: g(r, "avr", "speedup"), "{:.1f}", True),
        ]
    cols += [
        ("depth err med", lambda r: r["depth"]["median"], "{:.4f}", False),
        ("p90", lambda r: r["depth"]["p90"], "{:.4f}", False),
        ("1st surface outside AVR", lambda r: 100 * r["depth"]["first_surface_outside_window"], "{:.1f} %", False),
        ("export s", lambda r: _nan(r.get("export_s")), "{:.0f}", False),
        ("export CPU s", lambda r: _nan(r.get("export_cpu_s")), "{:.0f}", False),
    ]
    return cols


def _worst(records: list[dict], get, smallest: bool) -> tuple[float, str]:
    """The worst figure of a column and its object (NaN, '' where no record has it)."""
    known = [(get(r), r["object"]) for r in records if get(r) == get(r)]
    if not known:
        return float("nan"), ""
    return (min if smallest else max)(known, key=lambda vo: vo[0])


def _median(records: list[dict], get) -> float:
    known = [get(r) for r in records if get(r) == get(r)]
    return statistics.median(known) if known else float("nan")


def table(records: list[dict], sizes: list[str]) -> list[str]:
    """The family's markdown table: a row per object, then the median and the worst object (the
    worst cell of each column names its object)."""
    cols = _columns(sizes)
    head = ["object"] + [c[0] for c in cols]
    lines = ["| " + " | ".join(head) + " |", "|" + " --- |" * len(head)]
    for rec in records:
        lines.append("| " + " | ".join([rec["object"]] + [_cell(fmt, get(rec)) for _, get, fmt, _ in cols]) + " |")
    if len(records) > 1:
        lines.append("| " + " | ".join(["median"] + [_cell(fmt, _median(records, get))
                                                    for _, get, fmt, _ in cols]) + " |")
        cells = ["worst"]
        for _, get, fmt, smallest in cols:
            v, obj = _worst(records, get, smallest)
            cells.append(_cell(fmt, v) + (f" ({obj})" if obj else ""))
        lines.append("| " + " | ".join(cells) + " |")
    return lines


def verdicts(records: list[dict], sizes: list[str]) -> list[str]:
    """Each target of the family's previews against the table: the figure, the bound, met or not."""
    def line(label: str, value: float, obj: str, bound: float, at_least: bool, fmt: str) -> str:
        ok = value >= bound if at_least else value <= bound
        who = f" ({obj})" if obj else ""
        state = "met" if ok else ("NOT met" if value == value else "not measured")
        return f"{label}: {fmt.format(value)}{who}, target {'>=' if at_least else '<='} {fmt.format(bound)}: {state}"

    out = []
    for s in sizes:
        for renderer, name, median_db, worst_db, speed in (("raymarcher", "Raymarcher", 0.5, 1.0, 50.0),
                                                             ("avr", "AVR", 0.2, 0.5, 8.0)):
            def get(r, key, s=s, renderer=renderer):
                return r["rows"][f"{s} {renderer}"][key]
            out.append(line(f"{s} {name} median dPSNR", _median(records, lambda r: get(r, "dpsnr")), "",
                            -median_db, True, "{:+.2f} dB"))
            out.append(line(f"{s} {name} median speed-up", _median(records, lambda r: get(r, "speedup")), "",
                            speed, True, "{:.1f}x"))
            out.append(line(f"{s} {name} worst dPSNR", *_worst(records, lambda r: get(r, "dpsnr"), True),
                            -worst_db, True, "{:+.2f} dB"))
    small = sizes[0]
    out.append(line(f"{small} Raymarcher slowest fps",
                    *_worst(records, lambda r: r["rows"][f"{small} raymarcher"]["fps"], True), 10.0, True, "{:.1f}"))
    out.append(line("export, longest (wall s)", *_worst(records, lambda r: _nan(r.get("export_s")), False),
                    240.0, False, "{:.0f}"))
    return out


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
    commits = sorted({r.get("commit", "unknown") for r in records})
    print(f"code: {', '.join(commits)}" + ("  (records of several code versions)" if len(commits) > 1 else ""))
    for line in table(records, sizes):
        print(line)
    print(f"\ntargets ({TARGETS}):")
    for line in verdicts(records, sizes):
        print("  " + line)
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
