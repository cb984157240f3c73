"""`make demo`: start hostd with everything embedded, scan the simulated gear, then train the fast
field on the scan, export its ONNX previews, render an orbit with each renderer and print the
preview table, and say where everything is.

It uses only what a user would: the `hostd run` process and its MQTT job API for the scan, then
`python -m radiance train / eval / export`, `arcscan preview` and bench/previews.py, each as its own
process (hostd never imports the radiance package itself). It never writes into the user's own data
dir (everything lives under the demo folder) and leaves no process behind. `--no-train` stops after
the scan.
"""

from __future__ import annotations

import argparse
import logging
import os
import re
import shutil
import subprocess
import sys
import threading
import time
from pathlib import Path
from typing import BinaryIO, Sequence

import hostd
from hostd.atomic import atomic_write_bytes
from hostd.commands.dataset import _size
from hostd.commands.scan import ApiClient, wait_for_job
from hostd.config import read_runtime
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


def start_hostd(data_dir: Path, time_scale: float, size: str, timeout: float = 60.0
                ) -> tuple[subprocess.Popen, ApiClient]:
    """`hostd run` on `data_dir` (embedded broker, rig-sim, sim camera), once its API answers."""
    data_dir.mkdir(parents=True, exist_ok=True)
    log_path = data_dir / "hostd.log"
    with open(log_path, "ab") as out:
        proc = subprocess.Popen([sys.executable, "-m", "hostd.service", "run", "--data-dir",
                                 str(data_dir), "--time-scale", f"{time_scale:g}", "--size", size],
                                stdout=out, stderr=subprocess.STDOUT)
    deadline = time.monotonic() + timeout
    while time.monotonic() < deadline:
        if proc.poll() is not None:
            tail = log_path.read_text(errors="replace").splitlines()[-5:]
            raise HostdError(f"hostd exited with {proc.returncode}: " + " | ".join(tail))
        info = read_runtime(data_dir)
        if info and info.get("pid") == proc.pid:
            host, port = str(info["broker"]).rsplit(":", 1)
            api = ApiClient(host, int(port), source=str(data_dir)).connect()
            try:
                api.request("status", timeout=5)
                return proc, api
            except HostdError:
                api.close()
        time.sleep(0.2)
    proc.terminate()
    raise HostdError(f"hostd did not come up in {timeout:g}s; see {log_path}")


def scan(out: Path, views: int, holdout: int, time_scale: float, size: str) -> tuple[Path, Path]:
    """Part one: scan with a fresh hostd; the scan folder and its contact sheet."""
    data_dir = out / "data"
    name = time.strftime("gear-%Y%m%d-%H%M%S", time.gmtime())
    t0 = time.monotonic()
    print(f"demo: starting hostd (embedded broker, rig-sim at time scale {time_scale:g}, "
          f"sim camera {size}) in {data_dir}", flush=True)
    proc, api = start_hostd(data_dir, time_scale, size)
    try:
        ack = api.request("start", views=views, holdout=holdout, name=name)
        print(f"demo: scanning {ack['total']} views ({ack['holdout']} held out), "
              f"estimated {ack['estimate_s']:.0f}s of rig time", flush=True)
        record = wait_for_job(api, ack["job"], ack["total"])
    finally:
        api.close()
        proc.terminate()
        try:
            proc.wait(30)
        except subprocess.TimeoutExpired:
            proc.kill()
    if record["state"] != "done":
        raise HostdError(f"scan ended {record['state']}: {record.get('error')}")
    scan_dir = Path(record["scan_dir"])
    dataset = load_dataset(scan_dir)  # a missing or incomplete scan stops here, before training
    if not dataset.complete:
        raise HostdError(f"scan {scan_dir} is incomplete")
    sheet = atomic_write_bytes(
        out / f"{name}-contact-sheet.png",
        encode_png(contact_sheet(dataset, columns=12, thumb_width=96, limit=len(dataset.frames))),
    )
    print(dataset.summary())
    print(f"demo: scan done in {time.monotonic() - t0:.0f}s", flush=True)
    return scan_dir, sheet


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


def fresh_run_dir(run: Path) -> Path:
    """`run`, emptied of an earlier demo's run (`radiance train` will not overwrite one)."""
    if run.exists():
        if not run.is_dir() or (any(run.iterdir()) and not (run / "config.json").is_file()):
            raise HostdError(f"{run} exists and is not a radiance run; move it away or pick another --out")
        print(f"demo: replacing the previous demo run in {run}", flush=True)
        shutil.rmtree(run)
    return run


def train_and_preview(args: argparse.Namespace, out: Path, scan_dir: Path, width: int, height: int
                      ) -> list[tuple[str, Path]]:
    """Part two, each step a subprocess; the paths it wrote, as (label, path)."""
    py = sys.executable
    run = fresh_run_dir(out / "run")
    logs = out / "logs"
    pw, ph = args.preview_size
    paths: list[tuple[str, Path]] = [("run", run), ("train-plot", run / "train_psnr.png")]

    tw, th = width // args.downscale, height // args.downscale
    run_step("train", f"the fast field on {scan_dir.name} at {tw}x{th} (downscale {args.downscale}), "
                      f"{args.train_minutes:g} min budget, 2 threads",
             [py, "-m", "radiance", "train", "--data", str(scan_dir), "--out", str(run),
              "--downscale", str(args.downscale), "--minutes", f"{args.train_minutes:g}",
              "--threads", "2", "--progress", "log"], logs)

    if args.eval_views != 0:
        # The field's own renderer takes seconds a view: score the first few held-out views, a quick
        # look (well under half a minute at the default 2) rather than the full score.
        which = f"the first {args.eval_views} held-out views" if args.eval_views > 0 else "all held-out views"
        cmd = [py, "-m", "radiance", "eval", str(run), "--threads", "2"]
        if args.eval_views > 0:
            cmd += ["--max-views", str(args.eval_views)]
        run_step("eval", f"PSNR/SSIM of the field on {which} (eval.json, renders/)", cmd, logs)
        paths += [("eval", run / "eval.json"), ("eval-renders", run / "renders")]

    cmd = [py, "-m", "radiance", "export", str(run)]
    if args.fit_iterations is not None:
        cmd += ["--fit-iterations", str(args.fit_iterations)]
    if args.fit_pool is not None:
        cmd += ["--fit-pool", str(args.fit_pool)]
    if args.colour_iterations is not None:
        cmd += ["--colour-iterations", str(args.colour_iterations)]
    run_step("export", "fit the Raymarcher and its colour on the frozen field (about 6 minutes on 2 cores), "
                       "write onnx/{volume,raymarcher,avr}.onnx", cmd, logs)
    paths += [(f"onnx-{r}", run / "onnx" / f"{r}.onnx") for r in ONNX_RENDERERS]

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
    logging.basicConfig(level=logging.INFO, format="%(message)s")
    out = args.out.resolve()
    t0 = time.monotonic()
    try:
        scan_dir, sheet = scan(out, args.views, args.holdout, args.time_scale, args.size)
    except HostdError as exc:
        print(f"demo: error: {exc}", file=sys.stderr)
        return 1
    paths: list[tuple[str, Path]] = [("dataset", scan_dir / "transforms.json"), ("overview", sheet)]
    if not args.no_train:
        try:
            paths += train_and_preview(args, out, scan_dir, width, height)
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
