"""Training: the loss goes down, runs are reproducible, a SIGKILLed run resumes to the same result,
and the CLI rejects bad input with a one-line reason. Small models on tiny datasets, one thread."""

import json
import os
import signal
import subprocess
import sys
import time
from pathlib import Path

import pytest
import torch

from radiance.evaluation import evaluate
from radiance.training import CHECKPOINT_FILE, CHECKPOINT_INFO, METRICS_FILE, TrainConfig, train

from radiance_scenes import write_transforms

SMALL = {"width": 32, "depth": 2, "bottleneck": 16, "n_samples": 16, "n_freqs": 4}


def _metrics(run: Path) -> list[dict]:
    return [json.loads(line) for line in (run / METRICS_FILE).read_text().splitlines()]


@pytest.fixture
def scan(tmp_path) -> Path:
    return write_transforms(tmp_path / "scan", n=8, size=(24, 18), holdout_every=4).parent


def _cfg(scan: Path, steps: int, **kw) -> TrainConfig:
    return TrainConfig(data=str(scan), model="tinynerf", model_options=dict(SMALL), steps=steps, lr=5e-3,
                       batch_rays=256, threads=1, log_every=5, checkpoint_every_s=1e9, **kw)


def test_tiny_training_run_lowers_the_loss_and_writes_the_run(scan, tmp_path) -> None:
    run = tmp_path / "run"
    result = train(_cfg(scan, 150), run, progress="none")
    recs = _metrics(run)
    assert result.step == 150 and recs[-1]["step"] == 150
    first = sum(r["loss"] for r in recs[:3]) / 3
    last = sum(r["loss"] for r in recs[-3:]) / 3
    assert last < 0.7 * first
    for name in ("config.json", "dataset.json", CHECKPOINT_FILE, "train_psnr.png"):
        assert (run / name).is_file(), name
    assert (run / "train_psnr.png").read_bytes()[:8] == b"\x89PNG\r\n\x1a\n"

    result = evaluate(run)
    saved = json.loads((run / "eval.json").read_text())
    assert saved["psnr"] == pytest.approx(sum(v["psnr"] for v in saved["views"]) / 2)
    assert [v["index"] for v in saved["views"]] == [0, 4]  # exactly the held-out views
    assert 0 < saved["ssim"] <= 1 and saved["psnr"] > 10
    assert len(list((run / "renders").glob("*.png"))) == 2


def test_same_seed_same_run_other_seed_other_run(scan, tmp_path) -> None:
    a = train(_cfg(scan, 20), tmp_path / "a", progress="none")
    b = train(_cfg(scan, 20), tmp_path / "b", progress="none")
    c = train(_cfg(scan, 20, seed=1), tmp_path / "c", progress="none")
    assert a.loss == b.loss
    assert a.loss != c.loss


def _cli(*args: str, **kw) -> subprocess.Popen:
    env = {**os.environ, "OMP_NUM_THREADS": "1"}
    return subprocess.Popen([sys.executable, "-m", "radiance", *args], env=env, stdout=subprocess.PIPE,
                            stderr=subprocess.PIPE, text=True, **kw)


def test_sigkill_after_a_checkpoint_then_resume_matches_an_uninterrupted_run(scan, tmp_path) -> None:
    steps = 200
    reference = train(_cfg(scan, steps), tmp_path / "ref", progress="none")

    run = tmp_path / "killed"
    args = ["train", "--data", str(scan), "--model", "tinynerf", "--steps", str(steps), "--out", str(run),
            "--lr", "5e-3", "--batch-rays", "256", "--threads", "1", "--checkpoint-every-steps", "20",
            "--checkpoint-every", "1e9", "--probe-every", "0", "--progress", "none"]
    for key, value in SMALL.items():
        args += ["--set", f"{key}={value}"]
    proc = _cli(*args)
    info = run / CHECKPOINT_INFO
    deadline = time.monotonic() + 120
    while time.monotonic() < deadline and proc.poll() is None:
        if info.is_file() and json.loads(info.read_text())["step"] >= 40:
            break
        time.sleep(0.005)
    proc.send_signal(signal.SIGKILL)
    proc.communicate(timeout=30)
    assert proc.returncode == -signal.SIGKILL, "the run finished before it could be killed"
    killed_at = json.loads(info.read_text())["step"]
    assert 40 <= killed_at < steps

    proc = _cli("train", "--out", str(run), "--resume", "--progress", "none")
    out, err = proc.communicate(timeout=300)
    assert proc.returncode == 0, err
    recs = _metrics(run)
    steps_logged = [r["step"] for r in recs]
    assert steps_logged == sorted(set(steps_logged)) and steps_logged[-1] == steps  # no step twice
    assert recs[-1]["loss"] <= reference.loss * (1 + 1e-6)
    resumed = torch.load(run / CHECKPOINT_FILE, weights_only=False)
    ref = torch.load(tmp_path / "ref" / CHECKPOINT_FILE, weights_only=False)
    assert resumed["step"] == ref["step"] == steps
    for key, value in ref["model"].items():
        assert torch.allclose(resumed["model"][key], value, atol=1e-6), key


def test_cli_reports_bad_data_in_one_line_and_refuses_to_overwrite_a_run(scan, tmp_path, capsys) -> None:
    from radiance.cli import main

    (scan / "images" / "frame_003.png").unlink()
    rc = main(["train", "--data", str(scan), "--model", "tinynerf", "--steps", "5", "--out", str(tmp_path / "r")])
    err = capsys.readouterr().err
    assert rc == 2
    last = err.strip().splitlines()[-1]
    assert last.startswith("radiance train: error: ") and "frame_003.png: image file is missing" in last
    assert not (tmp_path / "r" / CHECKPOINT_FILE).exists()

    rc = main(["train", "--data", str(scan), "--model", "warp", "--steps", "5", "--out", str(tmp_path / "r")])
    assert rc == 2 and "unknown model 'warp'" in capsys.readouterr().err
    rc = main(["train", "--data", str(scan), "--model", "tinynerf", "--set", "widht=3", "--steps", "5",
               "--out", str(tmp_path / "r")])
    assert rc == 2 and "no option(s) widht" in capsys.readouterr().err


def test_existing_run_is_not_overwritten_without_resume(scan, tmp_path) -> None:
    run = tmp_path / "run"
    train(_cfg(scan, 5), run, progress="none")
    before = (run / CHECKPOINT_FILE).read_bytes()
    from radiance.errors import RadianceError

    with pytest.raises(RadianceError, match="already holds a run; pass --resume"):
        train(_cfg(scan, 5), run, progress="none")
    assert (run / CHECKPOINT_FILE).read_bytes() == before


def test_json_progress_lines_and_bf16_autocast(scan, tmp_path, capsys) -> None:
    result = train(_cfg(scan, 12, bf16=True), tmp_path / "bf16", progress="json")
    lines = [json.loads(line) for line in capsys.readouterr().out.splitlines() if line.startswith("{")]
    assert lines and lines[0]["event"] == "start" and lines[0]["step"] == 0  # where it starts (or resumes)
    assert lines[-1]["event"] == "done" and lines[-1]["step"] == 12
    assert all({"step", "fraction", "eta_s", "psnr"} <= set(rec) for rec in lines[1:])
    ckpt = torch.load(tmp_path / "bf16" / CHECKPOINT_FILE, weights_only=False)
    assert all(v.dtype == torch.float32 for v in ckpt["model"].values())  # autocast keeps fp32 weights
    assert result.loss == result.loss  # finite, not NaN


def test_config_json_pins_every_model_option(scan, tmp_path) -> None:
    run = tmp_path / "run"
    train(_cfg(scan, 2), run, progress="none")
    saved = json.loads((run / "config.json").read_text())["model_options"]
    assert saved["width"] == 32 and saved["stratified"] is True  # a default, written out too
    from radiance.fields.tinynerf import TinyNerfConfig
    import dataclasses

    assert set(saved) == {f.name for f in dataclasses.fields(TinyNerfConfig)}
