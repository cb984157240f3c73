"""CPU time of one training step of the fast field as the previews' fit runs it, with the hash
grid's gather and scatter as they are (corner-major rows, two features as one complex element)
and as they were (point-major rows, a 2-float row gather and a scatter_add of rows). Prints a table.

Two steps are timed on a trained run's exported Raymarcher: the colour polish's (8192 of the fit
rays' final points through the Raymarcher's colour copy of the field: grid + MLPs forward and
backward, fused Adam on all of it) and the march fit's (march, colour copy at the final point, the
fit's losses, backward, clip, Adam). Each formulation has its own copy and optimiser; their steps
alternate, on the same batches, so both see the same load. Figures are medians over --steps of the
process's CPU time (all threads) and wall time. Last, each copy's colour loss over all the polish
points after the polish steps: the two agree to float rounding, which Adam amplifies in rows
whose gradient is nearly zero, so the tables themselves drift apart (as far as they do from a copy
whose table was nudged by one ulp).

--threads 1,2 times every step at each thread count in turn (the export fits the march on one
thread, export.MARCH_THREADS, and polishes on the caller's).

Usage: .venv/bin/python bench/field_step.py RUN [--steps 60] [--threads 1[,2]] [--warmup 10]
RUN: a trained fast-field run exported once (RUN/previews/raymarcher.pt, `python -m radiance export RUN`).
"""

from __future__ import annotations

import argparse
import copy
import statistics
import time
import types
from pathlib import Path
from typing import Any, Callable

import torch
from torch import Tensor

from radiance.data.rays import RayBatcher
from radiance.distill import (
    FitConfig, as_point_field, denormals_flushed, load_raymarcher, preview_loss, teacher_targets,
)
from radiance.errors import RadianceError
from radiance.evaluation import load_run
from radiance.field_components.grid_encoding import HashGridEncoding, _interpolate
from radiance.renderers.raymarcher import rays_to_render, render_raymarcher


class _PointMajorGather(torch.autograd.Function):
    """The formulation the encoding had before (for comparison only): (N, L, 8) rows, a gather of
    2-float rows, and a backward that scatters (N * L * 8, F) rows with int64 indices."""

    @staticmethod
    def forward(ctx: Any, table: Tensor, idx: Tensor, w: Tensor) -> Tensor:
        ctx.save_for_backward(idx, w)
        ctx.table_shape = table.shape
        return _interpolate(table, idx, w)

    @staticmethod
    def backward(ctx: Any, grad_out: Tensor) -> tuple[Tensor, None, None]:
        idx, w = ctx.saved_tensors
        n, n_levels, _ = idx.shape
        f = ctx.table_shape[1]
        contrib = w.unsqueeze(-1) * grad_out.view(n, n_levels, 1, f)
        grad = torch.zeros(ctx.table_shape, dtype=grad_out.dtype)
        grad.index_add_(0, idx.reshape(-1).to(torch.int64), contrib.reshape(-1, f))
        return grad, None, None


def _point_major_forward(self: HashGridEncoding, x: Tensor) -> Tensor:
    with torch.no_grad():
        idx, w = self.corner_indices_and_weights(x.detach())
    if torch.is_grad_enabled() and self.table.requires_grad:
        return _PointMajorGather.apply(self.table, idx, w)
    return _interpolate(self.table, idx, w)


def as_point_major(field: torch.nn.Module) -> torch.nn.Module:
    """`field` with every hash grid in it switched to the old formulation (in place)."""
    for m in field.modules():
        if isinstance(m, HashGridEncoding):
            m.forward = types.MethodType(_point_major_forward, m)
    return field


def _timed(fn: Callable[[], None]) -> tuple[float, float]:
    c, w = time.process_time(), time.perf_counter()
    fn()
    return time.process_time() - c, time.perf_counter() - w


@denormals_flushed()
def main(argv: list[str] | None = None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("run", type=Path)
    ap.add_argument("--steps", type=int, default=60)
    ap.add_argument("--warmup", type=int, default=10)
    ap.add_argument("--threads", default="1", help="torch thread counts, comma-separated (default 1)")
    args = ap.parse_args(argv)
    if args.steps < 1 or args.warmup < 0:
        raise SystemExit(f"bench/field_step.py: need --steps >= 1 and --warmup >= 0, got {args.steps}, {args.warmup}")
    try:
        thread_counts = [int(t) for t in args.threads.split(",")]
    except ValueError:
        thread_counts = [0]
    if not thread_counts or min(thread_counts) < 1:
        raise SystemExit(f"bench/field_step.py: --threads wants positive counts like 1,2, got {args.threads!r}")
    torch.set_num_threads(thread_counts[0])
    try:
        model, dataset, _ = load_run(args.run)
        for p in model.parameters():
            p.requires_grad_(False)
        field = as_point_field(model)
        marcher, _ = load_raymarcher(args.run / "previews" / "raymarcher.pt", field)
    except RadianceError as exc:
        raise SystemExit(f"bench/field_step.py: {exc}") from None
    if marcher.colour is None:
        raise SystemExit(f"bench/field_step.py: {args.run}: the Raymarcher has no colour copy of the field to train")
    marcher.eval()
    fit = FitConfig()
    bg = torch.tensor(dataset.background, dtype=torch.float32)
    rays = RayBatcher(dataset).distinct(65536, torch.Generator().manual_seed(fit.seed))
    with torch.no_grad():
        m = marcher.march(rays.origins, rays.directions)
        _, index = rays_to_render(m, marcher.config.skip_below)
        points = (rays.origins + m["t"].unsqueeze(-1) * rays.directions)[index]
        opacity, dirs, target = m["opacity"][index], rays.directions[index], rays.rgb[index]
        k = min(16384, rays.origins.shape[0])
        seen = teacher_targets(field, dataset.scene, rays.origins[:k], rays.directions[:k], fit.teacher_samples, bg)

    new, old = marcher.colour, as_point_major(copy.deepcopy(marcher.colour))
    marchers = {"new": marcher, "old": copy.deepcopy(marcher)}
    marchers["old"].colour = old
    for c in (new, old):
        for p in c.parameters():
            p.requires_grad_(True)
    polish_opt = {n: torch.optim.Adam(c.parameters(), lr=fit.colour_lr, fused=True)
                  for n, c in (("new", new), ("old", old))}
    fit_opt = {}
    for name, mr in marchers.items():
        mp = [p for n, p in mr.named_parameters() if not n.startswith(("volume.", "colour."))]
        groups = [{"params": [mr.volume.learned], "lr": fit.lr * 2.0}, {"params": mp, "lr": fit.lr},
                  {"params": list(mr.colour.parameters()), "lr": fit.colour_lr}]
        fit_opt[name] = (torch.optim.Adam(groups, fused=True), [mr.volume.learned, *mp])

    def polish_step(name: str, idx: Tensor) -> None:
        colour, opt = (new if name == "new" else old), polish_opt[name]
        _, c = colour.query(points[idx], dirs[idx])
        op = opacity[idx].unsqueeze(-1)
        loss = torch.mean((op * c + (1.0 - op) * bg - target[idx]) ** 2)
        opt.zero_grad(set_to_none=True)
        loss.backward()
        opt.step()

    def fit_step(name: str, idx: Tensor) -> None:
        mr, (opt, clipped) = marchers[name], fit_opt[name]
        out = render_raymarcher(field, mr, rays.origins[idx], rays.directions[idx], bg, detach_point=True)
        loss, _ = preview_loss(out, rays.rgb[idx], seen[idx], dataset.scene, mr.unit, fit)
        opt.zero_grad(set_to_none=True)
        loss.backward()
        torch.nn.utils.clip_grad_norm_(clipped, fit.clip_norm)
        opt.step()

    gen = torch.Generator().manual_seed(1)
    rows, mse = [], {}
    for threads, (label, step, pool, batch) in ((t, job) for t in thread_counts for job in (
            ("colour polish", polish_step, points.shape[0], fit.colour_batch), ("march fit", fit_step, k, fit.batch))):
        torch.set_num_threads(threads)
        times: dict[str, list[tuple[float, float]]] = {"old": [], "new": []}
        for i in range(args.warmup + args.steps):
            idx = torch.randint(0, pool, (min(batch, pool),), generator=gen)
            for name in ("old", "new") if i % 2 else ("new", "old"):
                t = _timed(lambda: step(name, idx))
                if i >= args.warmup:
                    times[name].append(t)
        med = {n: (statistics.median(c for c, _ in v) * 1e3, statistics.median(w for _, w in v) * 1e3)
               for n, v in times.items()}
        rows.append((f"{label} step ({min(batch, pool)} rays, {threads} thread{'s' if threads > 1 else ''})",
                     med["old"], med["new"]))
        if step is polish_step:
            with torch.no_grad():
                for name, colour in (("old", old), ("new", new)):
                    _, c = colour.query(points, dirs)
                    op = opacity.unsqueeze(-1)
                    mse[name] = float(torch.mean((op * c + (1.0 - op) * bg - target) ** 2))
    print(f"run {args.run}, {args.threads} thread(s), {args.steps} steps each after {args.warmup} warm-up "
          f"({points.shape[0]} polish points)")
    print("| step | before: CPU ms | before: wall ms | now: CPU ms | now: wall ms | CPU saved |")
    print("| --- | --- | --- | --- | --- | --- |")
    for label, (oc, ow), (nc, nw) in rows:
        print(f"| {label} | {oc:.1f} | {ow:.1f} | {nc:.1f} | {nw:.1f} | {100 * (1 - nc / oc):.0f} % |")
    print(f"colour loss over all {points.shape[0]} polish points after the polish steps: before {mse['old']:.6f}, "
          f"now {mse['new']:.6f}")
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
