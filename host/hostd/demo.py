"""`make demo`: one hostd job from the simulated turntable to a previewable model (capture, train
the fast field, evaluate it, export its ONNX previews), then an orbit with each renderer and the
preview table from the job's run folder, and where everything is.

It uses only what a user would: the `hostd run` process and its MQTT job API (one start request,
watched with the CLI's bars; hostd runs radiance as its own child processes), then `arcscan
preview` and bench/previews.py, each as its own process. It never writes into the user's own data
dir (everything lives under the demo folder) and leaves no process behind. `--no-train` stops after
the scan.
"""

from __future__ import annotations

import argparse
import logging
import os
import re
import subprocess
import sys
import threading
import time
from pathlib import Path
from typing import BinaryIO, Sequence

import hostd
from hostd.atomic import atomic_write_bytes
from hostd.commands.dataset import _size
from hostd.api import ApiClient, wait_for_job
from hostd.config import hostd_id_problem, read_runtime
from hostd.dataset import contact_sheet, encode_png, load_dataset
from hostd.errors import HostdError

log = logging.getLogger(__name__)

# Orbits render the fast renderers first, so their GIFs are there while the slow baseline renders.
ORBIT_RENDERERS = ("raymarcher", "avr", "volume")
ONNX_RENDERERS = ("volume", "raymarcher", "avr")
# Lines of a step's output that only the full log keeps: the ONNX exporter's rewriter logs hundreds
# of INFO lines and torch warns about torchvision ops it cannot register.
_NOISE = (re.compile(rb" onnxscript\.\S*: "), re.compile(rb"torchvision is not installed"))


class StepFailed(Exception):
    def __init__(self, step: str, code: int) -> None:
        super().__init__(f"{step} failed (exit {code})")


def write_pipeline_config(data_dir: Path, args: argparse.Namespace) -> Path:
    """<data-dir>/hostd.toml: the demo's [pipeline] (training budget, threads, export options)."""
    export_args: list[str] = []
    for flag, value in (("--fit-iterations", args.fit_iterations), ("--fit-pool", args.fit_pool),
                        ("--colour-iterations", args.colour_iterations)):
        if value is not None:
            export_args += [flag, str(value)]
    lines = ["[pipeline]", f"minutes = {float(args.train_minutes)!r}", f"downscale = {args.downscale}",
             "threads = 2", f"evaluate = {'true' if args.eval_views != 0 else 'false'}",
             f"eval_views = {max(args.eval_views, 0)}",
             "export_args = [" + ", ".join(f'"{a}"' for a in export_args) + "]"]
    data_dir.mkdir(parents=True, exist_ok=True)
    return atomic_write_bytes(data_dir / "hostd.toml", ("\n".join(lines) + "\n").encode())


def start_hostd(data_dir: Path, time_scale: float, size: str, timeout: float = 60.0,
                hostd_id: str | None = None, http: str | None = None) -> tuple[subprocess.Popen, ApiClient]:
    """`hostd run` on `data_dir` (embedded broker, rig-sim, sim camera), once its API answers;
    `hostd_id` puts its job API under arcscan/v1/hostd/<id>/ (the client finds it in hostd.json);
    `http` is hostd's `--http` (HOST:PORT or 'off'; None: its default)."""
    data_dir.mkdir(parents=True, exist_ok=True)
    log_path = data_dir / "hostd.log"
    with open(log_path, "ab") as out:
        proc = subprocess.Popen([sys.executable, "-m", "hostd.service", "run", "--data-dir",
                                 str(data_dir), "--time-scale", f"{time_scale:g}", "--size", size,
                                 *(["--hostd-id", hostd_id] if hostd_id else []),
                                 *(["--http", http] if http else [])],
                                stdout=out, stderr=subprocess.STDOUT)
    deadline = time.monotonic() + timeout
    while time.monotonic() < deadline:
        if proc.poll() is not None:
            tail = log_path.read_text(errors="replace").splitlines()[-5:]
            raise HostdError(f"hostd exited with {proc.returncode}: " + " | ".join(tail))
        info = read_runtime(data_dir)
        if info and info.get("pid") == proc.pid:
            host, port = str(info["broker"]).rsplit(":", 1)
            api = ApiClient(host, int(port), source=str(data_dir),
                            hostd_id=info.get("hostd_id")).connect()
            try:
                api.request("status", timeout=5)
                if info.get("http"):
                    print(f"demo: hostd's web page at {info['http']}", flush=True)
                return proc, api
            except HostdError:
                api.close()
        time.sleep(0.2)
    proc.terminate()
    raise HostdError(f"hostd did not come up in {timeout:g}s; see {log_path}")


def run_job(out: Path, args: argparse.Namespace) -> tuple[dict, Path]:
    """Part one: the whole job in a fresh hostd (capture, then train, evaluate, export unless
    --no-train); its record and the scan's contact sheet."""
    data_dir = out / "data"
    name = time.strftime("gear-%Y%m%d-%H%M%S", time.gmtime())
    t0 = time.monotonic()
    write_pipeline_config(data_dir, args)
    print(f"demo: starting hostd (embedded broker, rig-sim at time scale {args.time_scale:g}, "
          f"sim camera {args.size}) in {data_dir}", flush=True)
    proc, api = start_hostd(data_dir, args.time_scale, args.size, hostd_id=args.hostd_id, http=args.http)
    try:
        train: object = False if args.no_train else True
        ack = api.request("start", views=args.views, holdout=args.holdout, name=name, train=train,
                          timeout=120)
        width, height = _size(args.size)
        what = "" if args.no_train else (
            f", then the fast field at {width // args.downscale}x{height // args.downscale} for "
            f"{args.train_minutes:g} min, its evaluation and the ONNX export (about 6 minutes on 2 cores)")
        print(f"demo: job {ack['job']}: {ack['total']} views ({ack['holdout']} held out), "
              f"estimated {ack['estimate_s']:.0f}s of rig time{what}", flush=True)
        record = wait_for_job(api, ack["job"], ack["total"])
    finally:
        api.close()
        proc.terminate()
        try:
            proc.wait(30)
        except subprocess.TimeoutExpired:
            proc.kill()
    for stage in record.get("stages", []):
        if stage["state"] == "done" and stage.get("started") and stage.get("ended"):
            print(f"demo: {stage['name']} done in {stage['ended'] - stage['started']:.0f}s", flush=True)
    if record["state"] != "done":
        raise HostdError(f"job {record['job']} ended {record['state']}: {record.get('error')}"
                         + (f"; logs in {data_dir / 'logs' / record['job']}" if record.get("run_dir") else ""))
    scan_dir = Path(record["scan_dir"])
    dataset = load_dataset(scan_dir)  # a missing or incomplete scan stops here, before the previews
    if not dataset.complete:
        raise HostdError(f"scan {scan_dir} is incomplete")
    sheet = atomic_write_bytes(
        out / f"{name}-contact-sheet.png",
        encode_png(contact_sheet(dataset, columns=12, thumb_width=96, limit=len(dataset.frames))),
    )
    print(dataset.summary())
    print(f"demo: job done in {time.monotonic() - t0:.0f}s", flush=True)
    return record, sheet


def _pump(src: BinaryIO, dst, log_file: BinaryIO, lock: threading.Lock, dropped: list[int]) -> None:
    """Copy a child's output to `dst` as it comes (progress lines ending in \\r included) and all of
    it to the step's log; noise lines go to the log only."""
    sink = getattr(dst, "buffer", None)
    pending = b""
    while True:
        chunk = os.read(src.fileno(), 65536)
        pending += chunk
        cut = max(pending.rfind(b"\n"), pending.rfind(b"\r")) + 1 if chunk else len(pending)
        ready, pending = pending[:cut], pending[cut:]
        if ready:
            with lock:
                log_file.write(ready)
                for seg in re.split(rb"(?<=[\r\n])", ready):
                    if not seg:
                        continue
                    if any(p.search(seg) for p in _NOISE):
                        dropped[0] += 1
                        continue
                    if sink is not None:
                        dst.flush()
                        sink.write(seg)
                    else:
                        dst.write(seg.decode(errors="replace"))
                dst.flush()
        if not chunk:
            return


def run_step(step: str, what: str, cmd: list[str], logs: Path) -> None:
    """Say what `step` does, run `cmd` with its output streaming through (and kept in
    logs/<step>.log); raise StepFailed if it exits non-zero."""
    print(f"demo: {step}: {what} ...", flush=True)
    logs.mkdir(parents=True, exist_ok=True)
    log_path = logs / f"{step}.log"
    env = dict(os.environ, PYTHONUNBUFFERED="1")
    t0 = time.monotonic()
    dropped = [0]
    lock = threading.Lock()
    with open(log_path, "wb") as log_file:
        log_file.write(("$ " + " ".join(cmd) + "\n").encode())
        proc = subprocess.Popen(cmd, stdout=subprocess.PIPE, stderr=subprocess.PIPE, env=env)
        pumps = [threading.Thread(target=_pump, args=(pipe, dst, log_file, lock, dropped), daemon=True)
                 for pipe, dst in ((proc.stdout, sys.stdout), (proc.stderr, sys.stderr))]
        for t in pumps:
            t.start()
        try:
            code = proc.wait()
        except BaseException:
            proc.terminate()
            proc.wait()
            raise
        finally:
            for t in pumps:
                t.join()
            proc.stdout.close()
            proc.stderr.close()
    note = f"; {dropped[0]} exporter log lines only in {log_path}" if dropped[0] else ""
    if code != 0:
        print(f"demo: {step}: full output in {log_path}", file=sys.stderr, flush=True)
        raise StepFailed(step, code)
    print(f"demo: {step} done in {time.monotonic() - t0:.0f}s{note}", flush=True)


def repo_bench_script() -> Path | None:
    """bench/previews.py of the checkout hostd runs from (hostd is installed editable from host/);
    None for an installed hostd outside a checkout."""
    script = Path(hostd.__file__).resolve().parents[2] / "bench" / "previews.py"
    return script if script.is_file() else None


def previews(args: argparse.Namespace, out: Path, record: dict) -> list[tuple[str, Path]]:
    """Part two, from the job's run folder, each step a subprocess; the paths, as (label, path)."""
    py = sys.executable
    run = Path(record["run_dir"])
    logs = out / "logs"
    pw, ph = args.preview_size
    job_logs = out / "data" / "logs" / record["job"]
    paths: list[tuple[str, Path]] = [("run", run), ("train-plot", run / "train_psnr.png"),
                                     ("train-log", job_logs / "train.log")]
    if record.get("psnr") is not None:
        print(f"demo: held-out PSNR {record['psnr']:.2f} dB, SSIM {record['ssim']:.4f} "
              f"(the field's own renderer)", flush=True)
        paths += [("eval", run / "eval.json"), ("eval-renders", run / "renders")]
    onnx = record.get("onnx") or {}
    paths += [(f"onnx-{r}", Path(onnx.get(r, run / "onnx" / f"{r}.onnx"))) for r in ONNX_RENDERERS]

    for r in ORBIT_RENDERERS:
        gif = out / f"orbit-{r}.gif"
        w, h = pw, ph
        note = ""
        if r == "volume":
            # The volume baseline marches every uniform sample (64 to 256 of them) of every ray
            # through the field: 5 to 10 s a frame at 160x120 on 2 busy cores, so 24 frames would take
            # 2 to 4 minutes, as long as the training. Half the width and height (a quarter of the
            # pixels) keeps the same 24 orbit cameras, frame for frame with the other two GIFs, in
            # well under a minute; fewer frames would make a jerky GIF that no longer lines up. The
            # preview table below times it at full size.
            w, h = max(pw // 2, 8), max(ph // 2, 8)
            note = f", at half size (the slow baseline; the table times it at {pw}x{ph})"
        run_step(f"orbit-{r}", f"{args.orbit} views around the gear with the {r} renderer at {w}x{h}{note}",
                 [py, "-m", "hostd.cli", "preview", str(run), "--renderer", r, "--orbit", str(args.orbit),
                  "--size", f"{w}x{h}", "--out", str(gif)], logs)
        paths.append((f"orbit-{r}", gif))

    script = repo_bench_script()
    if script is None:
        print("demo: table: skipped, bench/previews.py is not next to this hostd "
              "(it ships with the repository, not the installed package)", flush=True)
    else:
        # Without the torch occupancy-grid reference row: it alone takes two minutes on 2 cores;
        # `bench/previews.py RUN` prints it.
        run_step("table", f"PSNR/SSIM/fps of each renderer on 2 held-out views at {pw}x{ph}",
                 [py, str(script), str(run), "--sizes", f"{pw}x{ph}", "--views", "2", "--repeats", "1",
                  "--no-reference"], logs)
        paths += [("table", run / "bench" / f"previews_{pw}x{ph}.png"),
                  ("table-json", run / "bench" / "previews.json")]
    return paths


def main(argv: Sequence[str] | None = None) -> int:
    parser = argparse.ArgumentParser(prog="python -m hostd.demo", description=__doc__,
                                     formatter_class=argparse.RawDescriptionHelpFormatter)
    parser.add_argument("--out", type=Path, default=Path("build/demo"), help="demo folder")
    parser.add_argument("--views", type=int, default=96)
    parser.add_argument("--holdout", type=int, default=8)
    parser.add_argument("--time-scale", type=float, default=50.0)
    parser.add_argument("--size", default="640x480", help="sim camera WxH (default 640x480)")
    parser.add_argument("--no-train", action="store_true", help="scan only")
    parser.add_argument("--hostd-id", default=None, metavar="ID",
                        help="the demo hostd's id: its job API under arcscan/v1/hostd/ID/")
    parser.add_argument("--http", default=None, metavar="HOST:PORT",
                        help="where hostd's web page listens while the demo runs (default hostd's, "
                             "127.0.0.1:8080; port 0 for a free one; 'off' for none)")
    parser.add_argument("--train-minutes", type=float, default=3.0, help="training budget (default 3)")
    parser.add_argument("--downscale", type=int, default=4, help="training image downscale (default 4)")
    parser.add_argument("--preview-size", type=_size, default=(160, 120),
                        help="WxH of the orbits and the preview table (default 160x120)")
    parser.add_argument("--orbit", type=int, default=24, metavar="N", help="frames of each orbit GIF (default 24)")
    parser.add_argument("--eval-views", type=int, default=2, metavar="K",
                        help="held-out views `radiance eval` scores (default 2; -1: all; 0: skip)")
    parser.add_argument("--fit-iterations", type=int, default=None,
                        help="Raymarcher fit iterations for `radiance export` (default: its own)")
    parser.add_argument("--colour-iterations", type=int, default=None,
                        help="steps of the Raymarcher colour copy's polish (default: `radiance export`'s own)")
    parser.add_argument("--fit-pool", type=int, default=None,
                        help="training rays the Raymarcher fit draws from (default: `radiance export`'s own)")
    args = parser.parse_args(argv)
    try:
        width, height = _size(args.size)
    except argparse.ArgumentTypeError as exc:
        parser.error(f"--size: {exc}")
    if args.downscale < 1:
        parser.error("--downscale must be at least 1")
    if args.orbit < 2:
        parser.error("--orbit must be at least 2")
    if args.train_minutes <= 0:
        parser.error("--train-minutes must be positive")
    if args.hostd_id is not None and hostd_id_problem(args.hostd_id):
        parser.error(f"--hostd-id {hostd_id_problem(args.hostd_id)}")
    logging.basicConfig(level=logging.INFO, format="%(message)s")
    out = args.out.resolve()
    t0 = time.monotonic()
    try:
        record, sheet = run_job(out, args)
    except HostdError as exc:
        print(f"demo: error: {exc}", file=sys.stderr)
        return 1
    scan_dir = Path(record["scan_dir"])
    paths: list[tuple[str, Path]] = [("dataset", scan_dir / "transforms.json"), ("overview", sheet)]
    if not args.no_train:
        try:
            paths += previews(args, out, record)
        except (StepFailed, HostdError, OSError) as exc:
            print(f"demo: error: {exc}", file=sys.stderr)
            return 1
        print(f"demo: all done in {time.monotonic() - t0:.0f}s")
    missing = [p for _, p in paths if not p.exists()]
    width_label = max(len(label) for label, _ in paths)
    for label, p in paths:
        print(f"demo: {label:<{width_label}} {p}")
    if missing:
        print("demo: error: missing " + ", ".join(map(str, missing)), file=sys.stderr)
        return 1
    return 0


if __name__ == "__main__":
    sys.exit(main())
