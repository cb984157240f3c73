"""Frame rate of the web page's preview: what hostd does for each dragged view (rays, the ONNX
graph on onnxruntime, the JPEG), per renderer and size, on a run's exported previews.

    python bench/web_preview.py --run RUN [--threads 2] [--frames 20] [--sizes 160x120,320x240]
    python bench/web_preview.py --url http://127.0.0.1:8080/ --job JOB   # through hostd's socket

The first form runs hostd.web.preview in this process (the work alone); the second drives a
running hostd's /ws/preview like the page does, one view in flight at a time, and counts the
frames that come back (the work plus the socket). Prints a table; exits 1 when the Raymarcher at
160x120 is under --target fps.
"""

from __future__ import annotations

import argparse
import asyncio
import json
import statistics
import sys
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


def main() -> int:
    p = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    where = p.add_mutually_exclusive_group(required=True)
    where.add_argument("--run", type=Path, help="run folder with onnx/<renderer>.onnx")
    where.add_argument("--url", help="a running hostd's web page, e.g. http://127.0.0.1:8080/")
    p.add_argument("--job", help="with --url: the job whose previews to drive")
    p.add_argument("--renderers", default=",".join(RENDERERS))
    p.add_argument("--sizes", default="160x120,320x240")
    p.add_argument("--threads", type=int, default=2, help="onnxruntime threads (local only)")
    p.add_argument("--frames", type=int, default=20)
    p.add_argument("--target", type=float, default=10.0, help="fps the Raymarcher must reach at 160x120")
    args = p.parse_args()
    if args.url and not args.job:
        p.error("--url needs --job")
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
