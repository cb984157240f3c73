"""Train a registered model on a dataset into a run directory, resumable after a kill.

Writes config.json, metrics.jsonl, checkpoint.pt (atomic, with RNG states), train_psnr.png; it must
never leave a half-written file behind or train on data that failed its checks.
"""

from __future__ import annotations

import json
import logging
import math
import os
import sys
import time
from dataclasses import asdict, dataclass, field, fields
from pathlib import Path
from typing import Any, Callable

import torch

from radiance.atomic import atomic_torch_save, atomic_write_json, atomic_write_text
from radiance.data import LoadOptions, RayBatcher, load_dataset
from radiance.data.dataset import Dataset
from radiance.errors import RadianceError
from radiance.metrics import mse_to_psnr
from radiance.model import RadianceModel, build_model, make_config
from radiance.rundir import CHECKPOINT_FILE, CHECKPOINT_INFO, CONFIG_FILE, METRICS_FILE, PLOT_FILE, RunDir
from radiance.views import ray_bounds, render_view

log = logging.getLogger(__name__)

# The run folder's names live in radiance.rundir; these stay importable from here.
__all__ = ["CHECKPOINT_FILE", "CHECKPOINT_INFO", "CONFIG_FILE", "METRICS_FILE", "PLOT_FILE",
           "PROGRESS_MODES", "TrainConfig", "TrainResult", "ray_bounds", "read_config", "train"]


@dataclass
class TrainConfig:
    """Everything a run needs to be repeated; stored as config.json in the run directory.

    Exactly one of steps / minutes bounds the run (minutes counts training time only: probes and
    checkpoint writes are off the clock). None for lr / batch_rays means the model's default.
    """

    data: str = ""
    model: str = "fast"
    model_options: dict[str, Any] = field(default_factory=dict)
    steps: int | None = None
    minutes: float | None = None
    seed: int = 0
    lr: float | None = None
    lr_final: float | None = None  # fraction of lr reached at the end of the budget
    batch_rays: int | None = None
    downscale: int = 1
    holdout_every: int = 0
    background: tuple[float, float, float] | None = None  # None: the dataset's own, else white
    threads: int | None = None
    bf16: bool = False
    log_every: int = 10
    checkpoint_every_s: float = 60.0
    checkpoint_every_steps: int = 0
    probe_every_s: float = 0.0  # held-out PSNR on one view every so often (0 = off)
    snapshot_at_s: list[float] = field(default_factory=list)  # keep checkpoint copies at these times

    def budget_fraction(self, step: int, train_s: float) -> float:
        if self.steps is not None:
            return min(1.0, step / max(self.steps, 1))
        return min(1.0, train_s / max(60.0 * (self.minutes or 0.0), 1e-9))

    def validate(self) -> None:
        if (self.steps is None) == (self.minutes is None):
            raise RadianceError("give exactly one of --steps N or --minutes M")
        if self.steps is not None and self.steps <= 0:
            raise RadianceError(f"--steps must be positive, got {self.steps}")
        if self.minutes is not None and not self.minutes > 0:
            raise RadianceError(f"--minutes must be positive, got {self.minutes}")
        if self.batch_rays is not None and self.batch_rays <= 0:
            raise RadianceError(f"--batch-rays must be positive, got {self.batch_rays}")

    def to_json(self) -> dict[str, Any]:
        return asdict(self)

    @classmethod
    def from_json(cls, d: dict[str, Any]) -> "TrainConfig":
        known = {f.name for f in fields(cls)}
        cfg = cls(**{k: v for k, v in d.items() if k in known})
        cfg.background = tuple(cfg.background) if cfg.background is not None else None  # type: ignore[assignment]
        return cfg


@dataclass
class TrainResult:
    run_dir: Path
    step: int
    train_s: float
    loss: float
    psnr: float


def load_options(cfg: TrainConfig) -> LoadOptions:
    return LoadOptions(downscale=cfg.downscale, background=tuple(cfg.background) if cfg.background else None,
                       holdout_every=cfg.holdout_every)


def read_config(run_dir: Path) -> TrainConfig:
    return TrainConfig.from_json(RunDir(run_dir).config_json())


def build_for_run(cfg: TrainConfig, dataset: Dataset) -> RadianceModel:
    return build_model(cfg.model, dataset.scene, make_config(cfg.model, cfg.model_options))


def load_checkpoint(path: Path) -> dict[str, Any]:
    try:
        return torch.load(path, map_location="cpu", weights_only=False)
    except (OSError, RuntimeError, EOFError) as exc:
        raise RadianceError(f"{path}: unreadable checkpoint ({exc})") from None


PROGRESS_MODES = ("auto", "bar", "log", "json", "none")


class _Progress:
    """A tqdm bar (for people at a terminal), periodic log lines with ETA (for log files), or JSON
    lines on stdout (for hostd, which republishes them on MQTT)."""

    def __init__(self, mode: str, cfg: TrainConfig, start_step: int, start_s: float) -> None:
        if mode == "auto":
            mode = "bar" if sys.stderr.isatty() else "log"
        self.mode = mode
        self.by_steps = cfg.steps is not None
        self.total = float(cfg.steps) if self.by_steps else 60.0 * float(cfg.minutes or 0)
        self.bar = None
        self.last_json = 0.0
        if mode == "json":
            # Where the run starts: 0, or the checkpoint's step when resumed (hostd records it).
            print(json.dumps({"event": "start", "step": start_step, "train_s": round(start_s, 2),
                              "steps": cfg.steps, "minutes": cfg.minutes}), flush=True)
        if mode == "bar":
            from tqdm import tqdm

            unit = "step" if self.by_steps else "s"
            self.bar = tqdm(total=self.total, initial=start_step if self.by_steps else start_s, unit=unit,
                            dynamic_ncols=True, file=sys.stderr, desc=cfg.model,
                            bar_format="{desc}: {percentage:3.0f}%|{bar}| {n:.0f}/{total:.0f} {unit} "
                                       "[{elapsed}<{remaining}] {postfix}")

    def update(self, step: int, train_s: float, psnr: float, loss: float, done: bool = False) -> None:
        pos = step if self.by_steps else train_s
        if self.bar is not None:
            if not done and time.monotonic() - self.last_json < 0.2:
                return  # redrawing every step would cost more than a fast step
            self.last_json = time.monotonic()
            self.bar.n = min(pos, self.total)
            self.bar.set_postfix_str(f"step {step} psnr {psnr:.2f} dB loss {loss:.5f}", refresh=False)
            self.bar.refresh()
            return
        interval = 1.0 if self.mode == "json" else 10.0
        if self.mode not in ("json", "log") or not (done or time.monotonic() - self.last_json >= interval):
            return
        self.last_json = time.monotonic()
        frac = min(1.0, pos / self.total) if self.total else 1.0
        eta = 0.0 if done else max(0.0, train_s / max(frac, 1e-9) - train_s)
        if self.mode == "json":
            print(json.dumps({"event": "done" if done else "progress", "step": step, "fraction": round(frac, 4),
                              "train_s": round(train_s, 2), "eta_s": round(eta, 1), "psnr": round(psnr, 3),
                              "loss": loss}), flush=True)
        else:
            log.info("step %d  %.0f%%  psnr %.2f dB  loss %.5f  trained %.0f s  eta %.0f s",
                     step, 100 * frac, psnr, loss, train_s, eta)

    def close(self) -> None:
        if self.bar is not None:
            self.bar.close()


def _rng_state(generator: torch.Generator) -> dict[str, Any]:
    return {"torch": torch.get_rng_state(), "batcher": generator.get_state()}


def _restore_rng(state: dict[str, Any], generator: torch.Generator) -> None:
    torch.set_rng_state(state["torch"])
    generator.set_state(state["batcher"])


def _truncate_metrics(path: Path, step: int) -> None:
    """Drop metric lines written after the checkpoint we resume from, so no step appears twice."""
    if not path.is_file():
        return
    kept = []
    for line in path.read_text().splitlines():
        try:
            rec = json.loads(line)
        except json.JSONDecodeError:
            continue  # a line cut by the kill
        if rec.get("step", 0) <= step:
            kept.append(line)
    atomic_write_text(path, "".join(k + "\n" for k in kept))


def _set_lr(optimizer: torch.optim.Optimizer, factor: float) -> float:
    for group in optimizer.param_groups:
        group["lr"] = group["initial_lr"] * factor
    return optimizer.param_groups[0]["lr"]


def _probe(model: RadianceModel, dataset: Dataset, index: int, bf16: bool) -> float:
    out = render_view(model, dataset, index, bf16=bf16)
    target = torch.from_numpy(dataset.images[index]).to(torch.float32) / 255.0
    return mse_to_psnr(float(torch.mean((out["rgb"] - target) ** 2)))


def train(cfg: TrainConfig, run_dir: Path, resume: bool = False, progress: str = "auto",
          stop: Callable[[], bool] | None = None) -> TrainResult:
    """Train `cfg` into `run_dir`. With `resume`, continue from its checkpoint (its config wins).

    `stop` is polled each step (tests, services); returning True ends the run after a checkpoint.
    """
    run_dir = Path(run_dir)
    rd = RunDir(run_dir)
    ckpt_path = rd.checkpoint
    if resume:
        if rd.is_run():
            cfg = read_config(run_dir)
        if not ckpt_path.is_file():
            log.info("no checkpoint in %s yet; starting from step 0", run_dir)
    elif ckpt_path.is_file():
        raise RadianceError(f"{run_dir} already holds a run; pass --resume to continue it or choose another --out")
    cfg.validate()
    # Pin every model option, defaults included, so eval and resume rebuild this exact model even
    # if the defaults in the code change later.
    cfg.model_options = json.loads(json.dumps(asdict(make_config(cfg.model, cfg.model_options))))
    threads = cfg.threads or os.cpu_count() or 1
    torch.set_num_threads(threads)

    dataset = load_dataset(cfg.data, load_options(cfg))
    if len(dataset.test_indices) == 0:
        log.warning("dataset has no held-out views; eval will have nothing to score")
    run_dir.mkdir(parents=True, exist_ok=True)
    atomic_write_json(rd.config, cfg.to_json())
    atomic_write_json(rd.dataset, {**dataset.summary(), "names": dataset.names,
                                                 "train_indices": dataset.train_indices.tolist(),
                                                 "test_indices": dataset.test_indices.tolist()})

    torch.manual_seed(cfg.seed)
    generator = torch.Generator().manual_seed(cfg.seed)
    model = build_for_run(cfg, dataset)
    lr = cfg.lr if cfg.lr is not None else model.default_lr
    lr_final = cfg.lr_final if cfg.lr_final is not None else model.default_lr_final
    batch_rays = cfg.batch_rays or model.default_batch_rays
    optimizer = torch.optim.Adam(model.param_groups(lr))
    for group in optimizer.param_groups:
        group["initial_lr"] = group["lr"]
    batcher = RayBatcher(dataset)
    background = torch.tensor(dataset.background, dtype=torch.float32)
    near, far = ray_bounds(batch_rays, dataset)

    step, train_s, snapshots_done = 0, 0.0, set()
    if resume and ckpt_path.is_file():
        ckpt = load_checkpoint(ckpt_path)
        model.load_state_dict(ckpt["model"])
        optimizer.load_state_dict(ckpt["optimizer"])
        _restore_rng(ckpt["rng"], generator)
        step, train_s = int(ckpt["step"]), float(ckpt["train_s"])
        snapshots_done = set(ckpt.get("snapshots_done", []))
        _truncate_metrics(rd.metrics, step)
        log.info("resumed %s at step %d (%.1f s trained)", run_dir, step, train_s)

    def save(path: Path) -> None:
        atomic_torch_save(path, {"model": model.state_dict(), "optimizer": optimizer.state_dict(),
                                 "rng": _rng_state(generator), "step": step, "train_s": train_s,
                                 "snapshots_done": sorted(snapshots_done), "config": cfg.to_json(),
                                 "scene": dataset.scene.to_dict()})

    def checkpoint() -> None:
        save(ckpt_path)
        atomic_write_json(rd.checkpoint_info, {"step": step, "train_s": train_s})

    if step == 0:
        # A run killed before its first checkpoint restarts from scratch: drop its stale metrics.
        rd.metrics.unlink(missing_ok=True)
    bar = _Progress(progress, cfg, step, train_s)
    model.train()
    last_ckpt_wall = time.monotonic()
    probe_at = cfg.probe_every_s if cfg.probe_every_s > 0 else math.inf
    probe_index = int(dataset.test_indices[0]) if len(dataset.test_indices) else None
    ema_mse, loss_value = None, float("nan")
    autocast = torch.autocast("cpu", dtype=torch.bfloat16, enabled=cfg.bf16)
    metrics_file = rd.metrics.open("a")
    try:
        while cfg.budget_fraction(step, train_s) < 1.0:
            t0 = time.perf_counter()
            lr_now = _set_lr(optimizer, lr_final ** cfg.budget_fraction(step, train_s))
            batch = batcher.sample(batch_rays, generator)
            with autocast:
                out = model.render_rays(batch.origins, batch.directions, near, far, background, training=True)
            out = {k: v.float() if torch.is_floating_point(v) else v for k, v in out.items()}
            loss = model.loss(out, batch.rgb)
            optimizer.zero_grad(set_to_none=True)
            loss.backward()
            optimizer.step()
            step += 1
            model.on_train_step(step)
            train_s += time.perf_counter() - t0

            loss_value = float(loss.detach())
            mse = float(torch.mean((out["rgb"].detach() - batch.rgb) ** 2))
            if not math.isfinite(loss_value):
                raise RadianceError(f"training diverged at step {step} (loss {loss_value}); lower --lr")
            ema_mse = mse if ema_mse is None else 0.9 * ema_mse + 0.1 * mse
            finished = cfg.budget_fraction(step, train_s) >= 1.0
            record: dict[str, Any] | None = None
            if step % cfg.log_every == 0 or finished:
                record = {"step": step, "time": round(train_s, 3), "loss": loss_value,
                          "psnr": round(mse_to_psnr(mse), 4), "lr": lr_now}
            if probe_index is not None and train_s >= probe_at:
                probe_at += cfg.probe_every_s
                record = record or {"step": step, "time": round(train_s, 3), "loss": loss_value,
                                    "psnr": round(mse_to_psnr(mse), 4), "lr": lr_now}
                record["test_psnr"] = round(_probe(model, dataset, probe_index, cfg.bf16), 4)
                model.train()
            if record is not None:
                metrics_file.write(json.dumps(record) + "\n")
                metrics_file.flush()
            bar.update(step, train_s, mse_to_psnr(ema_mse), loss_value)

            for t_snap in cfg.snapshot_at_s:
                if train_s >= t_snap and t_snap not in snapshots_done:
                    snapshots_done.add(t_snap)
                    save(rd.snapshots / f"t{int(round(t_snap)):05d}s.pt")
            due = (cfg.checkpoint_every_steps > 0 and step % cfg.checkpoint_every_steps == 0) or (
                time.monotonic() - last_ckpt_wall >= cfg.checkpoint_every_s)
            stopping = stop is not None and stop()
            if due or finished or stopping:
                metrics_file.flush()
                os.fsync(metrics_file.fileno())
                checkpoint()
                last_ckpt_wall = time.monotonic()
            if stopping:
                break
    finally:
        metrics_file.close()
        bar.close()
    bar.update(step, train_s, mse_to_psnr(ema_mse or float("nan")), loss_value, done=True)
    try:
        from radiance.plots import plot_training

        plot_training(rd.metrics, rd.plot, title=f"{cfg.model} on {Path(cfg.data).name}")
    except Exception as exc:  # a plot must never cost a finished run
        log.warning("could not draw %s: %s", PLOT_FILE, exc)
    log.info("trained %s for %d steps (%.1f s)", cfg.model, step, train_s)
    return TrainResult(run_dir, step, train_s, loss_value, mse_to_psnr(ema_mse or float("nan")))
