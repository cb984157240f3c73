"""The demo from nothing: it starts hostd with everything embedded and submits one job, which
scans, and (part two) trains the fast field, evaluates and exports the ONNX previews as hostd's
radiance children; it prints where the dataset is, writes a contact sheet, renders an orbit with
each renderer and prints the preview table from the job's run folder, and leaves no process
behind."""

from __future__ import annotations

import json
import re
import subprocess
import sys
from pathlib import Path

import cv2
from PIL import Image

from hostd import demo
from hostd.dataset import load_dataset


ORBIT = 4  # frames of each orbit GIF


def _paths(stdout: str) -> dict[str, str]:
    """The `demo: <label> <path>` lines."""
    return {line.split()[1]: line.split()[-1] for line in stdout.splitlines()
            if line.startswith("demo: ") and len(line.split()) == 3}


def test_demo_scans_the_simulated_gear_and_prints_the_dataset(tmp_path):
    out = subprocess.run([sys.executable, "-m", "hostd.demo", "--out", str(tmp_path / "demo"),
                          "--views", "10", "--holdout", "2", "--size", "160x120", "--no-train",
                          "--http", "127.0.0.1:0"],  # a free port: 8080 may be taken
                         capture_output=True, text=True, timeout=180)
    assert out.returncode == 0, out.stdout + out.stderr
    assert re.search(r"demo: hostd's web page at http://127\.0\.0\.1:[1-9]\d*", out.stdout), out.stdout
    lines = _paths(out.stdout)
    dataset = load_dataset(Path(lines["dataset"]).parent)
    assert dataset.complete and len(dataset.frames) == 12
    assert sum(f.holdout for f in dataset.frames) == 2
    sheet = cv2.imread(lines["overview"])
    assert sheet is not None and sheet.shape[1] == 12 * 96
    assert "(10 train, 2 held out)" in out.stdout
    assert not (tmp_path / "demo" / "data" / "hostd.json").exists()  # hostd stopped cleanly
    assert set(lines) == {"dataset", "overview"} and not (tmp_path / "demo" / "run").exists()


def test_demo_trains_exports_and_renders_the_previews(tmp_path):
    # Small everywhere, the Raymarcher's fit pool included: 6 s of training (the bar still
    # shows PSNR and ETA), one held-out view scored, 4-frame orbits; the timeout is generous for busy cores.
    root = tmp_path / "demo"
    out = subprocess.run([sys.executable, "-m", "hostd.demo", "--out", str(root), "--views", "24",
                          "--holdout", "2", "--size", "160x120", "--downscale", "2", "--preview-size", "80x60",
                          "--train-minutes", "0.1", "--orbit", str(ORBIT), "--eval-views", "1",
                          "--fit-iterations", "50", "--fit-pool", "8192", "--colour-iterations", "20",
                          "--http", "off"],
                         capture_output=True, text=True, timeout=1200)
    assert out.returncode == 0, out.stdout[-4000:] + out.stderr[-4000:]
    steps = [line.split(":")[1].strip() for line in out.stdout.splitlines()
             if line.startswith("demo: ") and line.endswith(" ...")]
    assert steps == ["orbit-raymarcher", "orbit-avr", "orbit-volume", "table"]
    for stage in ("capture", "train", "evaluate", "export"):
        assert f"demo: {stage} done in " in out.stdout, stage
    # One hostd job, watched with the CLI's bar per stage, the training's with PSNR and ETA.
    assert "train gear-" not in out.stderr and "psnr" in out.stderr and "eta" in out.stderr
    assert " onnxscript." not in out.stderr  # the exporter's log noise stays in the stage's log

    lines = _paths(out.stdout)
    assert set(lines) >= {"dataset", "overview", "run", "train-plot", "train-log", "eval", "onnx-volume",
                          "onnx-raymarcher", "onnx-avr", "orbit-volume", "orbit-raymarcher", "orbit-avr", "table"}
    for label, path in lines.items():
        assert Path(path).exists(), f"{label}: {path}"
    run = Path(lines["run"])
    assert run.parent == root.resolve() / "data" / "runs"  # the job's run folder
    assert load_dataset(Path(lines["dataset"]).parent).complete

    for r in ("volume", "raymarcher", "avr"):
        onnx = Path(lines[f"onnx-{r}"])
        assert onnx == run / "onnx" / f"{r}.onnx" and onnx.stat().st_size > 10_000
        with Image.open(lines[f"orbit-{r}"]) as gif:
            assert gif.format == "GIF" and gif.n_frames == ORBIT
            # the slow volume baseline orbits at half size (see hostd.demo)
            assert gif.size == ((40, 30) if r == "volume" else (80, 60))

    assert json.loads(Path(lines["eval"]).read_text())
    table = json.loads((run / "bench" / "previews.json").read_text())
    assert {"volume", "raymarcher", "avr"} <= {rec["renderer"] for rec in table["results"]}
    assert all(rec["size"] == "80x60" for rec in table["results"])
    png = cv2.imread(lines["table"])
    assert png is not None and png.shape[0] == 60
    assert cv2.imread(lines["train-plot"]) is not None
    assert not (root / "data" / "hostd.json").exists()


class _FakeProc:
    def terminate(self):
        pass

    def wait(self, timeout=None):
        return 0


class _FakeApi:
    def request(self, action, **kw):
        return {"job": "j1", "total": 3, "holdout": 1, "estimate_s": 0}

    def close(self):
        pass


def test_demo_missing_scan_never_reaches_the_previews(tmp_path, monkeypatch, capsys):
    monkeypatch.setattr(demo, "start_hostd", lambda *a, **k: (_FakeProc(), _FakeApi()))
    monkeypatch.setattr(demo, "wait_for_job",
                        lambda *a, **k: {"job": "j1", "state": "done", "scan_dir": str(tmp_path / "gone")})
    ran = []
    monkeypatch.setattr(demo, "run_step", lambda *a, **k: ran.append(a))
    assert demo.main(["--out", str(tmp_path / "demo")]) == 1
    err = capsys.readouterr().err
    assert "demo: error:" in err and "gone" in err
    assert ran == []


def test_demo_stops_when_a_stage_of_the_job_fails_and_says_which(tmp_path, monkeypatch, capsys):
    failed = {"job": "j1", "state": "failed", "scan_dir": str(tmp_path), "run_dir": str(tmp_path / "run"),
              "error": "train: radiance train: error: scan: no images", "stages": [
                  {"name": "capture", "state": "done", "started": 1.0, "ended": 3.0},
                  {"name": "train", "state": "failed", "started": 3.0, "ended": 4.0}]}
    monkeypatch.setattr(demo, "start_hostd", lambda *a, **k: (_FakeProc(), _FakeApi()))
    monkeypatch.setattr(demo, "wait_for_job", lambda *a, **k: failed)
    ran = []
    monkeypatch.setattr(demo, "run_step", lambda *a, **k: ran.append(a))
    assert demo.main(["--out", str(tmp_path / "demo"), "--train-minutes", "0.1"]) == 1
    captured = capsys.readouterr()
    assert "demo: capture done in 2s" in captured.out
    assert "demo: error: job j1 ended failed: train: radiance train: error: scan: no images" in captured.err
    assert ran == []  # no orbit, no table
    toml = (tmp_path / "demo" / "data" / "hostd.toml").read_text()
    assert "minutes = 0.1" in toml and "threads = 2" in toml
