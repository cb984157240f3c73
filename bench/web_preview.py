"""Frame rate of the web page's preview: what hostd does for each dragged view (rays, the ONNX
graph on onnxruntime, the JPEG), per renderer and size, on a run's exported previews.

    python bench/web_preview.py --run RUN [--threads 2] [--frames 20] [--sizes 160x120,320x240]
    python bench/web_preview.py --run RUN --serve [--screenshots docs]
    python bench/web_preview.py --url http://127.0.0.1:8080/ --job JOB

The first form runs hostd.web.preview in this process (the work alone). The others drive a
hostd's /ws/preview like the page does, one view in flight at a time, and count the frames that
come back (the work plus the socket): --serve starts a hostd on a scratch data dir whose job
store records RUN as a finished training job, with its mesh when RUN/mesh/part.<stl|ply|glb>
exists (and --screenshots writes its training, preview and mesh views with chromium, on a desktop
and a 390 x 844 phone); --url uses a running hostd. Prints a table; exits 1 when the Raymarcher at
160x120 is under --target fps.
"""

from __future__ import annotations

import argparse
import asyncio
import json
import shutil
import signal
import statistics
import subprocess
import sys
import tempfile
import time
from pathlib import Path

from hostd.web.preview import RENDERERS, Renderer, encode_jpeg


def views(n: int, el: float) -> list[tuple[float, float]]:
    """A drag: azimuth in 3-degree steps, the elevation swaying a little."""
    return [(3.0 * k, el + 5.0 * ((k // 10) % 2)) for k in range(n)]


def local(run: Path, renderer: str, size: tuple[int, int], threads: int, frames: int) -> dict:
    r = Renderer(run / "onnx" / f"{renderer}.onnx", threads)
    el = float(r.camera["elevation_deg"])
    w, h = size
    r.frame(0.0, el, w, h)  # the session's first run allocates
    graph, total = [], []
    for az, e in views(frames, el):
        t = time.perf_counter()
        img, graph_s = r.frame(az, e, w, h)
        encode_jpeg(img)
        total.append(time.perf_counter() - t)
        graph.append(graph_s)
    return {"graph_ms": 1000 * statistics.median(graph), "frame_ms": 1000 * statistics.median(total),
            "p90_ms": 1000 * sorted(total)[int(0.9 * (len(total) - 1))], "fps": frames / sum(total)}


async def remote(url: str, job: str, renderer: str, size: tuple[int, int], frames: int) -> dict:
    import websockets

    ws_url = url.replace("http", "ws", 1).rstrip("/") + f"/ws/preview?job={job}"
    w, h = size
    async with websockets.connect(ws_url, max_size=None) as ws:
        async def one(az: float, el: float) -> dict:
            await ws.send(json.dumps({"az": az, "el": el, "w": w, "h": h, "renderer": renderer}))
            meta = json.loads(await ws.recv())
            if meta.get("type") == "error":
                raise SystemExit(f"hostd refused the preview: {meta['err']}: {meta['msg']}")
            await ws.recv()
            return meta

        await one(0.0, 30.0)
        graph, total = [], []
        start = time.perf_counter()
        for az, el in views(frames, 30.0):
            t = time.perf_counter()
            meta = await one(az, el)
            total.append(time.perf_counter() - t)
            graph.append(meta["render_ms"] / 1000)
        wall = time.perf_counter() - start
    return {"graph_ms": 1000 * statistics.median(graph), "frame_ms": 1000 * statistics.median(total),
            "p90_ms": 1000 * sorted(total)[int(0.9 * (len(total) - 1))], "fps": frames / wall}


def serve(run: Path, data: Path) -> tuple[subprocess.Popen, str, str]:
    """`hostd run` on `data`, whose job store holds RUN as a finished training job; returns
    the process, its page's address and the job's id."""
    from hostd.config import read_runtime
    from hostd.jobs import JobStore

    run = run.resolve()
    config = json.loads((run / "config.json").read_text())
    evaluation = json.loads((run / "eval.json").read_text()) if (run / "eval.json").is_file() else {}
    data.mkdir(parents=True)
    (data / "hostd.toml").write_text("[pipeline]\ntrain = false\n")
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
    p.add_argument("--screenshots", type=Path, help="with --serve: write the training, preview and mesh views "
                   "(desktop and phone) here")
    p.add_argument("--renderers", default=",".join(RENDERERS))
    p.add_argument("--sizes", default="160x120,320x240")
    p.add_argument("--threads", type=int, default=2, help="onnxruntime threads (local only)")
    p.add_argument("--frames", type=int, default=20)
    p.add_argument("--target", type=float, default=10.0, help="fps the Raymarcher must reach at 160x120")
    args = p.parse_args()
    if args.url and not args.job:
        p.error("--url needs --job")
    if args.screenshots and not args.serve:
        p.error("--screenshots needs --serve")
    proc, scratch = None, None
    if args.serve:
        scratch = Path(tempfile.mkdtemp(prefix="web-preview-"))
        proc, args.url, args.job = serve(args.run, scratch / "data")
    try:
        return measure(args)
    finally:
        if proc is not None:
            if args.screenshots:
                screenshots(args.url, args.job, args.screenshots)
            proc.send_signal(signal.SIGTERM)
            proc.wait(30)
            shutil.rmtree(scratch, ignore_errors=True)


def measure(args: argparse.Namespace) -> int:
    sizes = [tuple(int(v) for v in s.split("x")) for s in args.sizes.split(",")]
    renderers = args.renderers.split(",")
    rows = []
    where = f"hostd at {args.url}" if args.url else f"in process, {args.threads} threads"
    print(f"web preview, {args.frames} dragged views each, {where}")
    print("| renderer | size | graph ms (median) | frame ms (median) | frame ms (p90) | fps |")
    print("| --- | --- | --- | --- | --- | --- |", flush=True)
    for renderer in renderers:
        for size in sizes:
            if args.url:
                row = asyncio.run(remote(args.url, args.job, renderer, size, args.frames))
            else:
                row = local(args.run, renderer, size, args.threads, args.frames)
            rows.append((renderer, size, row))
            print(f"| {renderer} | {size[0]}x{size[1]} | {row['graph_ms']:.1f} | {row['frame_ms']:.1f} | "
                  f"{row['p90_ms']:.1f} | {row['fps']:.1f} |", flush=True)
    target = next((r for n, s, r in rows if n == "raymarcher" and s == (160, 120)), None)
    if target is not None:
        ok = target["fps"] >= args.target
        print(f"raymarcher 160x120: {target['fps']:.1f} fps, target {args.target:g}: {'met' if ok else 'MISSED'}")
        return 0 if ok else 1
    return 0


if __name__ == "__main__":
    sys.exit(main())
