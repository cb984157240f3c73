"""`radiance train` on SIGTERM: in the loop it stops after a checkpoint at the next step, as
before; while it is still starting (data loading, the model built: seconds on a busy host) it
ends at once with the same exit status, since no step since the last checkpoint is lost. A
service shutting down then does not wait for a child that has not begun to train."""

from __future__ import annotations

import json
import os
import signal
import time
from pathlib import Path

import pytest

from radiance.cli import main
from radiance.commands import train as train_command
from radiance.training import TrainResult


@pytest.fixture
def args(tmp_path) -> list[str]:
    data = tmp_path / "scan"
    data.mkdir()
    return ["train", "--data", str(data), "--out", str(tmp_path / "run"), "--model", "tinynerf",
            "--progress", "json"]


def _events(out: str) -> list[dict]:
    return [json.loads(line) for line in out.splitlines() if line.startswith("{")]


def _result(tmp_path: Path, step: int) -> TrainResult:
    fields = {name: 0.0 for name in TrainResult.__dataclass_fields__}
    fields.update(run_dir=tmp_path / "run", step=step)
    return TrainResult(**fields)


def test_a_sigterm_while_it_starts_ends_it_at_once(args, tmp_path, monkeypatch, capsys) -> None:
    reached: list[str] = []

    def starting(cfg, out, resume, progress, stop):
        os.kill(os.getpid(), signal.SIGTERM)  # while the data loads
        time.sleep(0.5)  # the handler runs at the next bytecode: here, not after the loading
        reached.append("loop")  # the old handler let the loading and a first step go on
        while not stop():
            pass
        return _result(tmp_path, 1)

    monkeypatch.setattr(train_command, "train", starting)
    before = signal.getsignal(signal.SIGTERM)
    assert main(args) == train_command.EXIT_STOPPED
    assert reached == []
    assert _events(capsys.readouterr().out) == [{"event": "stopped", "step": None, "before_first_step": True}]
    assert signal.getsignal(signal.SIGTERM) is before  # put back


def test_a_sigterm_in_the_loop_still_stops_after_the_next_checkpoint(args, tmp_path, monkeypatch,
                                                                      capsys) -> None:
    steps: list[int] = []

    def stepping(cfg, out, resume, progress, stop):
        for step in range(1, 100):
            steps.append(step)
            if step == 3:
                os.kill(os.getpid(), signal.SIGTERM)
                time.sleep(0.05)
            if stop():  # the loop's checkpoint comes with the stop
                return _result(tmp_path, step)
        return _result(tmp_path, 99)

    monkeypatch.setattr(train_command, "train", stepping)
    assert main(args) == train_command.EXIT_STOPPED
    assert steps == [1, 2, 3]
    assert _events(capsys.readouterr().out) == [{"event": "stopped", "step": 3, "train_s": 0.0}]
