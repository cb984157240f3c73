"""Benchmark of the simulated world as a camera: milliseconds per rendered frame at several
sizes, over the poses a 24-view scan visits. A script, not a test: it prints a table and
asserts nothing.

    .venv/bin/python bench/render.py [--repeats 3] [--sizes 640x480,320x240,160x120] [--threads 0]
                                     [--objects gear,cup | all]

Columns: the median and 90th percentile wall time of a full render (rays, Open3D cast, texture,
shading, sensor noise), its median CPU time (all threads; steadier than wall time on a shared
machine), the median of the ray cast alone, and the full render's median relative to the first
size (of the same object). `--threads` is Open3D's ray-casting thread count (0: all cores);
`--objects` the simulated objects to time (`all`: the whole family).
"""

from __future__ import annotations

import argparse
import math
import os
import statistics
import sys
import time

import numpy as np


def percentile(values: list[float], q: float) -> float:
    ordered = sorted(values)
    return ordered[min(len(ordered) - 1, math.ceil(q * len(ordered)) - 1)]


def main(argv: list[str] | None = None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--repeats", type=int, default=3, help="passes over the 24 poses per size")
    ap.add_argument("--sizes", default="640x480,320x240,160x120")
    ap.add_argument("--threads", type=int, default=0, help="Open3D ray-casting threads (0: all)")
    ap.add_argument("--noise", type=float, default=1.5, help="sensor noise sigma, as the sim camera uses")
    ap.add_argument("--objects", default="gear", help="comma-separated object names, or all")
    args = ap.parse_args(argv)

    import open3d as o3d

    from hostd.geometry import RigGeometry, camera_to_world
    from hostd.simworld import RenderOptions, SimWorld
    from hostd.simworld.catalogue import OBJECT_NAMES
    from hostd.simworld.objects import make_object
    from hostd.planner import ring_poses

    names = OBJECT_NAMES if args.objects == "all" else tuple(args.objects.split(","))
    geometry = RigGeometry()
    worlds, build_ms = {}, {}
    for name in names:
        t0 = time.perf_counter()
        worlds[name] = SimWorld(make_object(name), threads=args.threads)
        build_ms[name] = 1000 * (time.perf_counter() - t0)
    poses = [camera_to_world(a, t, geometry) for a, t in ring_poses(24, geometry)]
    options = RenderOptions(noise_sigma=args.noise)
    sizes = [tuple(int(v) for v in s.lower().split("x")) for s in args.sizes.split(",")]
    total = len(names) * len(sizes) * args.repeats * len(poses)
    rows, done, start = [], 0, time.perf_counter()
    for (name, world), (w, h) in ((item, size) for item in worlds.items() for size in sizes):
        cam = geometry.camera.scaled(w, h)
        world.render(poses[0], cam, options)  # warm the ray cache for this size
        full, cast, cpu = [], [], []
        for _ in range(args.repeats):
            for i, c2w in enumerate(poses):
                t, c = time.perf_counter(), time.process_time()
                world.render(c2w, cam, options, seed=i)
                full.append(1000 * (time.perf_counter() - t))
                cpu.append(1000 * (time.process_time() - c))
                dirs = world._dirs(cam, 1) @ c2w[:3, :3].T.astype(np.float32)
                rays = np.concatenate([np.broadcast_to(c2w[:3, 3].astype(np.float32), dirs.shape), dirs], axis=1)
                tensor = o3d.core.Tensor(np.ascontiguousarray(rays))
                t = time.perf_counter()
                world.scene.cast_rays(tensor)
                cast.append(1000 * (time.perf_counter() - t))
                done += 1
                if done % 24 == 0:
                    elapsed = time.perf_counter() - start
                    print(f"  {done}/{total} frames, {elapsed:.0f} s, eta {elapsed / done * (total - done):.0f} s",
                          file=sys.stderr, flush=True)
        rows.append((name, f"{w}x{h}", statistics.median(full), percentile(full, 0.9), statistics.median(cast),
                     statistics.median(cpu)))

    builds = ", ".join(f"{name} {ms:.0f}" for name, ms in build_ms.items())
    print(f"scene build (meshes, textures, Open3D scene), ms: {builds}; "
          f"{len(poses)} poses x {args.repeats} repeats per size; noise sigma {args.noise}")
    print(f"{'object':>8} | {'size':>9} | {'median ms':>9} | {'p90 ms':>7} | {'cpu ms':>7} | {'cast ms':>7} | "
          f"{'fps':>5} | {'vs first':>8}")
    print("-" * 82)
    first = {}
    for name, size, med, p90, cast_med, cpu_med in rows:
        first.setdefault(name, med)
        print(f"{name:>8} | {size:>9} | {med:9.1f} | {p90:7.1f} | {cpu_med:7.1f} | {cast_med:7.1f} | {1000 / med:5.1f} | "
              f"{med / first[name]:8.3f}")
    load = os.getloadavg()[0]
    print(f"load average {load:.1f} on {os.cpu_count()} cores while measuring (wall times stretch with load; "
          f"cpu ms is this process's CPU time per frame, all threads)")
    return 0


if __name__ == "__main__":
    sys.exit(main())
