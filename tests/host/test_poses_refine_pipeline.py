"""`principal-from-rig` as a camera fit of the pipeline's poses stage: `[pipeline] poses_intrinsics`,
a request's train.poses_intrinsics and `arcscan scan start --poses-intrinsics` take it, and it
reaches `arcscan poses refine --intrinsics principal-from-rig` with its own file. No COLMAP runs here."""

from __future__ import annotations

from pathlib import Path

import pytest

from hostd.api import ApiError, resolve_training, stages_for
from hostd.cli import build_parser
from hostd.commands.scan import training_fields
from hostd.config import POSES_INTRINSICS, ConfigError, PipelineConfig, load
from hostd.jobs import JobStore
from hostd.pipeline import StageRunner, refined_name

CATALOGUE = {"fast": {"options": {}}}
FIT = "principal-from-rig"


def _command(tmp_path: Path, training: dict) -> list[str]:
    store = JobStore(tmp_path / "jobs.sqlite")
    job = store.create("scan", {"train": training}, tmp_path / "scan", [], stages=stages_for(training),
                       run_dir=tmp_path / "run")
    return StageRunner(PipelineConfig(threads=1), store, tmp_path / "logs").command(job, "poses")


def test_the_config_and_the_request_take_principal_from_rig_and_it_reaches_the_refine(tmp_path: Path) -> None:
    assert FIT in POSES_INTRINSICS
    path = tmp_path / "hostd.toml"
    path.write_text(f'[pipeline]\nposes = "rig+colmap"\nposes_intrinsics = "{FIT}"\n')
    defaults = load(path, tmp_path).pipeline
    assert defaults.poses_intrinsics == FIT
    training = resolve_training({}, defaults, CATALOGUE)
    assert training["poses"] == "rig+colmap" and training["poses_intrinsics"] == FIT
    # The request's own field wins over the config's.
    assert resolve_training({"poses_intrinsics": FIT}, PipelineConfig(poses="rig+colmap"), CATALOGUE)[
        "poses_intrinsics"] == FIT
    assert "poses_intrinsics" not in resolve_training({"poses_intrinsics": "focal"}, defaults, CATALOGUE)
    cmd = _command(tmp_path, training)
    assert cmd[cmd.index("--intrinsics") + 1] == FIT
    out = cmd[cmd.index("--out") + 1]
    assert out == refined_name("rig+colmap", FIT) == "transforms_refined_principal-from-rig.json"
    # The refine's own parser takes what the stage gives it.
    args = build_parser().parse_args(cmd[cmd.index("poses"):])
    assert args.intrinsics == FIT and args.out == out


def test_a_misspelt_fit_is_named_with_the_choices(tmp_path: Path) -> None:
    with pytest.raises(ApiError, match="train.poses_intrinsics must be one of focal, principal, principal-from-rig, "
                                       "got 'principal_from_rig'"):
        resolve_training({"poses": "rig+colmap", "poses_intrinsics": "principal_from_rig"}, PipelineConfig(),
                         CATALOGUE)
    with pytest.raises(ApiError, match="train.poses_intrinsics needs a poses stage"):
        resolve_training({"poses_intrinsics": FIT}, PipelineConfig(), CATALOGUE)
    path = tmp_path / "hostd.toml"
    path.write_text('[pipeline]\nposes = "rig+colmap"\nposes_intrinsics = "rig"\n')
    with pytest.raises(ConfigError, match="pipeline.poses_intrinsics 'rig' must be one of focal, principal, "
                                          "principal-from-rig"):
        load(path, tmp_path)


def test_scan_start_takes_poses_intrinsics_principal_from_rig(capsys) -> None:
    args = build_parser().parse_args(["scan", "start", "--poses", "rig+colmap", "--poses-intrinsics", FIT])
    assert training_fields(args) == {"poses": "rig+colmap", "poses_intrinsics": FIT}
    with pytest.raises(SystemExit):
        build_parser().parse_args(["scan", "start", "--poses", "rig+colmap", "--poses-intrinsics", "rig"])
    assert "invalid choice: 'rig'" in capsys.readouterr().err
    args = build_parser().parse_args(["poses", "refine", "scan", "--intrinsics", FIT, "--seed", "3"])
    assert (args.intrinsics, args.seed) == (FIT, 3)


def test_principal_from_rig_is_the_default_and_a_record_without_the_key_is_a_focal_fits(tmp_path: Path) -> None:
    assert PipelineConfig().poses_intrinsics == FIT
    training = resolve_training({"poses": "rig+colmap"}, PipelineConfig(), CATALOGUE)
    assert training["poses_intrinsics"] == FIT  # in the record, so the record says which fit it was
    cmd = _command(tmp_path / "new", training)
    assert cmd[cmd.index("--intrinsics") + 1] == FIT and cmd[cmd.index("--out") + 1] == refined_name("rig+colmap", FIT)
    # A job recorded before (no key) is the focal fit's, with its file, and says so to the refine,
    # whose own default is now principal-from-rig.
    old = _command(tmp_path / "old", {k: v for k, v in training.items() if k != "poses_intrinsics"})
    assert old[old.index("--intrinsics") + 1] == "focal" and old[old.index("--out") + 1] == "transforms_refined.json"
    assert build_parser().parse_args(["poses", "refine", "scan"]).intrinsics == FIT
    assert build_parser().parse_args(old[old.index("poses"):]).intrinsics == "focal"
