"""Frame rate of the web page's preview: what hostd does for each dragged view (rays, the ONNX
graph on onnxruntime, the JPEG), per renderer and size, on a run's exported previews.

    python bench/web_preview.py --run RUN [--threads 1,2] [--coarse 1,4] [--frames 20] [--sizes 160x120,320x240]
    python bench/web_preview.py --run RUN --serve [--socket-only] [--in-flight 1,2] [--busy] [--screenshots docs]
    python bench/web_preview.py --url http://127.0.0.1:8080/ --job JOB

The first form runs hostd.web.preview in this process (the work alone): a row for each
onnxruntime thread count and coarse-pass stride (1: every pixel in one pass), their frames
interleaved view by view so that a load that changes meanwhile weighs on all alike, and each
session's open time. --serve does that too,
then starts a hostd on a scratch data dir whose job store records RUN as a finished training
job (with its mesh when RUN/mesh/part.<stl|ply|glb> exists) and drives its /ws/preview like the
page does: --in-flight views asked for ahead (the page keeps 2), each answered frame counted.
--busy adds a row with the page's status WebSocket open and the rig's table moving meanwhile
(what else hostd's event loop has to do during a drag).
--screenshots also writes its training, preview and mesh views with chromium, on a desktop and
a 390 x 844 phone; --url drives a running hostd instead.

Prints a table of fps, CPU ms a frame (this process's for the work alone; hostd's, all its
threads, read from /proc, through the socket), rays the graph ran on and, in process, how many
pixels differ from the one-pass row's frame of the same view (with --coarse 1 among the
strides), and one of each step's median wall and CPU ms:
the steps hostd's frame metadata reports, plus the request's way in (client send to hostd's
reader) and the frame's way out (JPEG ready to the client holding it), both on the one
monotonic clock of this machine. Exits 1 when the Raymarcher at 160x120 is under --target fps
(the last row measured: through the socket when --serve, else in process).
"""

from __future__ import annotations

import argparse
import asyncio
import functools
import json
import os
import shutil
import signal
import statistics
import subprocess
import sys
import tempfile
import time
from pathlib import Path

from hostd.web.preview import RENDERERS, Renderer, Stages, encode_jpeg


RECV_S = 120  # no frame for this long: hostd is stuck
STEPS = ("request in", "queued", "open", "rays", "cull", "graph", "compose", "encode", "frame out")


def views(n: int, el: float) -> list[tuple[float, float]]:
    """A drag: azimuth in 3-degree steps, the elevation swaying a little."""
    return [(3.0 * k, el + 5.0 * ((k // 10) % 2)) for k in range(n)]


def median(values: list[float]) -> float | None:
    return statistics.median(values) if values else None


def summary(totals: list[float], wall: float, cpu_s: float | None, steps: dict[str, list[list[float]]],
            asked: int) -> dict:
    """The row of one measurement: seconds per frame in `totals`, `wall` seconds for all of
    them, `cpu_s` CPU seconds spent (None: unknown), each step's [wall ms, cpu ms] per frame,
    of `asked` views asked for (the rest were dropped for newer ones)."""
    n = len(totals)
    return {"dropped": asked - n, "frame_ms": 1000 * statistics.median(totals), "p90_ms": 1000 * sorted(totals)[int(0.9 * (n - 1))],
            "fps": n / wall, "cpu_ms": None if cpu_s is None else 1000 * cpu_s / n,
            "steps": {k: (median([v[0] for v in vs]), median([v[1] for v in vs if v[1] is not None]))
                      for k, vs in steps.items()}}


def local(run: Path, renderer: str, size: tuple[int, int], settings: list[tuple[int, int]],
          frames: int) -> list[dict]:
    """In this process, one row per (threads, coarse stride) in `settings`, their frames
    interleaved (each view rendered by every setting in turn), so that a machine whose load
    changes meanwhile weighs on all alike. A row's fps is its frames over their own time."""
    path = run / "onnx" / f"{renderer}.onnx"
    rs = []
    for threads, coarse in settings:
        cpu0, t = time.process_time(), time.perf_counter()
        r = Renderer(path, threads, coarse=coarse)
        rs.append((r, 1000 * (time.perf_counter() - t), 1000 * (time.process_time() - cpu0)))
    el = float(rs[0][0].camera["elevation_deg"])
    w, h = size
    for r, _, _ in rs:
        r.frame(0.0, el, w, h)  # the session's first run allocates
    totals, cpus, steps, rays = [[] for _ in rs], [0.0] * len(rs), [{} for _ in rs], [[] for _ in rs]
    one_pass = next((i for i, (_, c) in enumerate(settings) if c == 1), None)
    differ = [0] * len(rs)
    for az, e in views(frames, el):
        imgs = []
        for i, (r, _, _) in enumerate(rs):
            cpu0, t = time.process_time(), time.perf_counter()
            st = Stages()
            img, _ = r.frame(az, e, w, h, st)
            with st("encode"):
                encode_jpeg(img)
            totals[i].append(time.perf_counter() - t)
            cpus[i] += time.process_time() - cpu0
            rays[i].append(st.rays)
            imgs.append(img)
            for k, v in st.as_dict().items():
                steps[i].setdefault(k, []).append(v)
        if one_pass is not None:
            for i, img in enumerate(imgs):
                differ[i] += int((img != imgs[one_pass]).any(-1).sum())
    rows = []
    for i, (r, open_ms, open_cpu) in enumerate(rs):
        row = summary(totals[i], sum(totals[i]), cpus[i], steps[i], frames)
        row.update(rays=median(rays[i]), open=(open_ms, open_cpu),
                   differ=None if one_pass is None else f"{differ[i]} of {frames * w * h}")
        rows.append(row)
    return rows


def process_cpu(pid: int | None) -> float | None:
    """CPU seconds process `pid` has used, all its threads (None where /proc has no answer)."""
    try:
        fields = Path(f"/proc/{pid}/stat").read_text().rsplit(")", 1)[1].split()
    except (OSError, TypeError):
        return None
    return (int(fields[11]) + int(fields[12])) / os.sysconf("SC_CLK_TCK")


def post(url: str, path: str, body: dict) -> dict:
    import urllib.error
    import urllib.request

    req = urllib.request.Request(url.rstrip("/") + path, json.dumps(body).encode(),
                                 {"Content-Type": "application/json"}, method="POST")
    try:
        with urllib.request.urlopen(req, timeout=30) as resp:
            return json.loads(resp.read())
    except urllib.error.HTTPError as exc:
        return json.loads(exc.read() or b"{}")


async def busy(url: str, stop: asyncio.Event, counts: dict) -> None:
    """What else a page open during a drag gives hostd's event loop: its status WebSocket read to
    the end, and the rig's table swinging 0 <-> 180 degrees (each move's states published)."""
    import websockets

    async def status() -> None:
        async with websockets.connect(url.replace("http", "ws", 1).rstrip("/") + "/ws", max_size=None) as ws:
            while True:
                await ws.recv()
                counts["status"] = counts.get("status", 0) + 1

    async def rig() -> None:
        await asyncio.to_thread(post, url, "/api/rig/home", {})
        target = 180.0
        while True:
            reply = await asyncio.to_thread(post, url, "/api/rig/move", {"table": target})
            if reply.get("ok"):
                counts["moves"] = counts.get("moves", 0) + 1
                target = 180.0 - target
            else:  # still moving (or homing): ask again shortly
                counts["refused"] = counts.get("refused", 0) + 1
            await asyncio.sleep(0.5)

    tasks = [asyncio.create_task(status()), asyncio.create_task(rig())]
    await stop.wait()
    for t in tasks:
        t.cancel()
    await asyncio.gather(*tasks, return_exceptions=True)


async def remote(url: str, job: str, renderer: str, size: tuple[int, int], frames: int, in_flight: int,
                 pid: int | None = None, loaded: bool = False) -> dict:
    """Drive /ws/preview with up to `in_flight` views asked for ahead until `frames` frames came;
    with `loaded`, `busy` runs meanwhile (the row says how many status messages came)."""
    stop, counts = asyncio.Event(), {}
    side = asyncio.create_task(busy(url, stop, counts)) if loaded else None
    try:
        row = await _drive(url, job, renderer, size, frames, in_flight, pid)
    finally:
        stop.set()
        if side is not None:
            await side
    row["busy"] = counts if loaded else None
    return row


async def _drive(url: str, job: str, renderer: str, size: tuple[int, int], frames: int, in_flight: int,
                 pid: int | None) -> dict:
    import websockets

    ws_url = url.replace("http", "ws", 1).rstrip("/") + f"/ws/preview?job={job}"
    w, h = size
    async with websockets.connect(ws_url, max_size=None) as ws:
        sent: dict[int, float] = {}

        async def ask(seq: int, az: float, el: float) -> None:
            sent[seq] = time.perf_counter()
            await ws.send(json.dumps({"seq": seq, "az": az, "el": el, "w": w, "h": h, "renderer": renderer}))

        async def frame() -> tuple[dict, float]:
            meta = json.loads(await asyncio.wait_for(ws.recv(), RECV_S))
            if meta.get("type") == "error":
                raise SystemExit(f"hostd refused the preview: {meta['err']}: {meta['msg']}")
            await asyncio.wait_for(ws.recv(), RECV_S)
            return meta, time.perf_counter()

        await ask(1, 0.0, 30.0)  # the renderer's session opens (~1 s) and allocates
        await frame()
        drag = views(frames, 30.0)
        last_seq = frames + 1
        totals, steps, rays = [], {}, []
        cpu0, start = process_cpu(pid), time.perf_counter()
        asked, answered, last = 1, 1, None
        while answered < last_seq:
            while asked < last_seq and asked - answered < in_flight:
                asked += 1
                await ask(asked, *drag[asked - 2])
            meta, got = await frame()
            answered = meta["seq"]  # hostd dropped any view before it that it had not started
            # A frame's time: since it was asked for, or since the one before came (pipelined).
            totals.append(got - max(sent[answered], last if last is not None else 0.0))
            last = got
            rays.append(meta.get("rays"))
            record = dict(meta["stages"])
            record["request in"] = [1000 * (meta["t_received"] - sent[answered]), None]
            record["queued"] = [meta["queued_ms"], None]
            record["frame out"] = [1000 * (got - meta["t_ready"]), None]
            for k, v in record.items():
                steps.setdefault(k, []).append(v)
        wall = time.perf_counter() - start
        cpu1 = process_cpu(pid)
    row = summary(totals, wall, None if cpu0 is None or cpu1 is None else cpu1 - cpu0, steps, frames)
    row["rays"] = median([r for r in rays if r is not None])
    return row


def serve(run: Path, data: Path, threads: int) -> tuple[subprocess.Popen, str, str]:
    """`hostd run` on `data` with `threads` preview threads, whose job store holds RUN as a
    finished training job; returns the process, its page's address and the job's id."""
    from hostd.config import read_runtime
    from hostd.jobs import JobStore

    run = run.resolve()
    config = json.loads((run / "config.json").read_text())
    evaluation = json.loads((run / "eval.json").read_text()) if (run / "eval.json").is_file() else {}
    data.mkdir(parents=True)
    (data / "hostd.toml").write_text(f"[pipeline]\ntrain = false\n[http]\npreview_threads = {threads}\n")
    meshes = sorted(p for p in (run / "mesh").glob("part.*") if p.suffix in (".stl", ".ply", ".glb"))
    stages = {"capture": "skipped", "train": "pending", "evaluate": "pending", "export": "pending"}
    done = [("train", {"step": evaluation.get("step")}),
            ("evaluate", {k: evaluation.get(k) for k in ("psnr", "ssim")}),
            ("export", {"onnx": str(run / "onnx")})]
    if meshes:
        import trimesh

        mesh = trimesh.load(str(meshes[0]), force="mesh", process=False)
        stages["mesh"] = "pending"
        done.append(("mesh", {"mesh": str(meshes[0]), "format": meshes[0].suffix[1:],
                              "unit": "m" if meshes[0].suffix == ".glb" else "mm",
                              "faces": len(mesh.faces), "watertight": bool(mesh.is_watertight)}))
    store = JobStore(data / "jobs.sqlite")
    job = store.create("train", {"scan": "bench", "train": {"model": config.get("model", "fast")}},
                       Path(config.get("data", run)), [], job_id="bench-preview", stages=stages, run_dir=run)
    for name, result in done:
        store.stage_start(job.id, name)
        store.stage_end(job.id, name, "done", None, result)
    store.close()
    hostd = Path(sys.executable).parent / "hostd"
    proc = subprocess.Popen([str(hostd), "run", "--data-dir", str(data), "--http", "127.0.0.1:0",
                             "--size", "64x48"], stdout=subprocess.DEVNULL, stderr=subprocess.DEVNULL,
                            start_new_session=True)
    deadline = time.monotonic() + 60
    while time.monotonic() < deadline:
        info = read_runtime(data)
        if info and info.get("pid") == proc.pid and info.get("http"):
            return proc, info["http"], job.id
        if proc.poll() is not None:
            break
        time.sleep(0.2)
    proc.kill()
    raise SystemExit(f"hostd on {data} did not serve its page in 60 s")


def screenshots(url: str, job: str, out: Path) -> None:
    """The training and preview views of `job`, after a short drag, as out/web-*.png."""
    from playwright.sync_api import sync_playwright

    out.mkdir(parents=True, exist_ok=True)
    with sync_playwright() as p:
        browser = p.chromium.launch(executable_path=shutil.which("chromium"), headless=True,
                                    args=["--no-sandbox"])
        page = browser.new_context(viewport={"width": 1000, "height": 900}).new_page()
        page.goto(f"{url}#training/{job}")
        page.wait_for_function("Number(document.getElementById('curve').dataset.points || 0) > 1",
                               timeout=60000)
        page.wait_for_function("[...document.querySelectorAll('#renders img')]"
                               ".every(i => i.complete && i.naturalWidth > 0)")
        page.screenshot(path=str(out / "web-training.png"))
        page.goto(f"{url}#preview/{job}")
        page.wait_for_function("Number(document.getElementById('preview').dataset.frames || 0) >= 1",
                               timeout=60000)
        box = page.locator("#preview").bounding_box()
        x, y = box["x"] + box["width"] / 2, box["y"] + box["height"] / 2
        page.mouse.move(x, y)
        page.mouse.down()
        for k in range(1, 11):
            page.mouse.move(x + 10 * k, y - 3 * k)
        page.mouse.up()
        page.wait_for_timeout(3000)
        page.screenshot(path=str(out / "web-preview.png"))
        mesh = page.evaluate(f"fetch('/api/jobs/{job}/mesh.bin').then(r => r.ok)")
        if mesh:
            page.goto(f"{url}#scans/{job}")
            page.wait_for_function("Number(document.getElementById('mesh').dataset.draws || 0) >= 1",
                                   timeout=60000)
            page.evaluate("document.getElementById('mesh-file').scrollIntoView({block: 'end'})")
            page.wait_for_timeout(500)
            page.screenshot(path=str(out / "web-mesh.png"))
        phone = browser.new_context(viewport={"width": 390, "height": 844}, is_mobile=True).new_page()
        for view, ready in (("training", "#renders li img"), ("preview", "#preview[data-frames]"),
                            ("scans", "#mesh[data-draws]" if mesh else None)):
            if ready is None:
                continue
            phone.goto(f"{url}#{view}/{job}")
            phone.wait_for_selector(ready, timeout=60000, state="attached")
            if view == "scans":
                phone.evaluate("document.getElementById('mesh-file').scrollIntoView({block: 'end'})")
            phone.wait_for_timeout(1500)
            phone.screenshot(path=str(out / f"web-phone-{'mesh' if view == 'scans' else view}.png"))
        browser.close()


def main() -> int:
    p = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    where = p.add_mutually_exclusive_group(required=True)
    where.add_argument("--run", type=Path, help="run folder with onnx/<renderer>.onnx")
    where.add_argument("--url", help="a running hostd's web page, e.g. http://127.0.0.1:8080/")
    p.add_argument("--job", help="with --url: the job whose previews to drive")
    p.add_argument("--serve", action="store_true", help="with --run: through a hostd started on RUN")
    p.add_argument("--socket-only", action="store_true", help="with --serve: no in-process rows")
    p.add_argument("--screenshots", type=Path, help="with --serve: write the training, preview and mesh views "
                   "(desktop and phone) here")
    p.add_argument("--renderers", default=",".join(RENDERERS))
    p.add_argument("--sizes", default="160x120,320x240")
    p.add_argument("--threads", default="2", help="onnxruntime threads, comma-separated: an in-process row "
                   "each; hostd (--serve) gets the first")
    p.add_argument("--coarse", default="4", help="coarse-pass strides, comma-separated (1: one pass): an "
                   "in-process row each (hostd always uses its default, 4)")
    p.add_argument("--frames", type=int, default=20)
    p.add_argument("--busy", action="store_true", help="through the socket: one more row with the page's "
                   "status socket open and the rig's table moving meanwhile")
    p.add_argument("--in-flight", default="1,2", help="through the socket: views asked for ahead, each "
                   "a row (the page keeps 2)")
    p.add_argument("--target", type=float, default=10.0, help="fps the Raymarcher must reach at 160x120")
    args = p.parse_args()
    if args.url and not args.job:
        p.error("--url needs --job")
    for name in ("threads", "coarse"):
        try:
            values = [int(v) for v in getattr(args, name).split(",")]
            if not values or min(values) < 1:
                raise ValueError
        except ValueError:
            p.error(f"--{name} must be whole numbers from 1, comma-separated, got {getattr(args, name)!r}")
        setattr(args, name, values)
    if args.socket_only and not args.serve:
        p.error("--socket-only needs --serve")
    if args.screenshots and not args.serve:
        p.error("--screenshots needs --serve")
    try:
        if not all(int(k) >= 1 for k in args.in_flight.split(",")):
            raise ValueError
    except ValueError:
        p.error(f"--in-flight must be whole numbers from 1, comma-separated, got {args.in_flight!r}")
    proc, scratch = None, None
    if args.serve:
        scratch = Path(tempfile.mkdtemp(prefix="web-preview-"))
        proc, args.url, args.job = serve(args.run, scratch / "data", args.threads[0])
    try:
        return measure(args, proc.pid if proc is not None else None)
    finally:
        if proc is not None:
            if args.screenshots:
                screenshots(args.url, args.job, args.screenshots)
            proc.send_signal(signal.SIGTERM)
            proc.wait(30)
            shutil.rmtree(scratch, ignore_errors=True)


def fmt(value: float | None, digits: int = 1) -> str:
    return "-" if value is None else f"{value:.{digits}f}"


def measure(args: argparse.Namespace, pid: int | None = None) -> int:
    sizes = [tuple(int(v) for v in s.split("x")) for s in args.sizes.split(",")]
    renderers = args.renderers.split(",")
    flights = [int(v) for v in args.in_flight.split(",")]
    load = os.getloadavg()
    print(f"web preview, {args.frames} dragged views each, load average {load[0]:.2f} {load[1]:.2f} {load[2]:.2f}")
    print("| renderer | size | where | frame ms (median) | frame ms (p90) | fps | CPU ms a frame | rays a frame "
          "| views dropped | pixels unlike one pass's |")
    print("| --- | --- | --- | --- | --- | --- | --- | --- | --- | --- |", flush=True)
    rows, opens = [], []
    settings = [(t, c) for t in args.threads for c in args.coarse]
    for renderer in renderers:
        for size in sizes:
            plan = []
            if args.run is not None and not args.socket_only:
                names = [f"in process, {t} thread{'s' if t > 1 else ''}, " + (f"coarse {c}" if c > 1 else "one pass")
                         for t, c in settings]
                local_rows = []

                def take(i: int, renderer=renderer, size=size, names=names, local_rows=local_rows) -> dict:
                    if not local_rows:
                        local_rows.extend(local(args.run, renderer, size, settings, args.frames))
                        opens.extend((renderer, n, r["open"]) for n, r in zip(names, local_rows))
                    return local_rows[i]

                plan += [(n, functools.partial(take, i)) for i, n in enumerate(names)]
            if args.url:
                for k in flights:
                    plan.append((f"hostd socket, {k} in flight", functools.partial(
                        lambda k: asyncio.run(remote(args.url, args.job, renderer, size, args.frames, k, pid)), k)))
                if args.busy:
                    k = flights[-1]
                    plan.append((f"hostd socket, {k} in flight, status socket + rig moving", functools.partial(
                        lambda k: asyncio.run(remote(args.url, args.job, renderer, size, args.frames, k, pid, True)), k)))
            for where, fn in plan:
                row = fn()
                rows.append((renderer, size, where, row))
                print(f"| {renderer} | {size[0]}x{size[1]} | {where} | {row['frame_ms']:.1f} | {row['p90_ms']:.1f} | "
                      f"{row['fps']:.1f} | {fmt(row['cpu_ms'])} | {fmt(row.get('rays'), 0)} | {row['dropped']} | "
                      f"{row.get('differ') or '-'} |",
                      flush=True)
                if row.get("busy") is not None:
                    print(f"  meanwhile: {row['busy'].get('status', 0)} status messages, {row['busy'].get('moves', 0)} "
                          f"rig moves ({row['busy'].get('refused', 0)} refused)", flush=True)
    print()
    print("median ms a frame per step, wall / CPU (CPU: the step's thread; graph: the whole process, "
          "onnxruntime's pool included)")
    print("| renderer | size | where | " + " | ".join(STEPS) + " |")
    print("| --- " * (3 + len(STEPS)) + "|")
    for renderer, size, where, row in rows:
        cells = []
        for step in STEPS:
            wall, cpu = row["steps"].get(step, (None, None))
            cells.append("" if wall is None else f"{wall:.1f}" + ("" if cpu is None else f" / {cpu:.1f}"))
        print(f"| {renderer} | {size[0]}x{size[1]} | {where} | " + " | ".join(cells) + " |")
    if opens:
        print()
        print("session open (from the ONNX file, optimised), ms wall / CPU: " + "; ".join(
            f"{r} {n.split(', ', 1)[1]} {o[0]:.0f} / {o[1]:.0f}" for r, n, o in opens))
    load = os.getloadavg()
    print(f"load average after: {load[0]:.2f} {load[1]:.2f} {load[2]:.2f}")
    targets = [r for n, s, where, r in rows if n == "raymarcher" and s == (160, 120)]
    if targets:
        fps = targets[-1]["fps"]
        ok = fps >= args.target
        print(f"raymarcher 160x120 ({[w for n, s, w, r in rows if n == 'raymarcher' and s == (160, 120)][-1]}): "
              f"{fps:.1f} fps, target {args.target:g}: {'met' if ok else 'MISSED'}")
        return 0 if ok else 1
    return 0


if __name__ == "__main__":
    sys.exit(main())
