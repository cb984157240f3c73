"""The job API's request checks, alone: every training field is checked before anything is
queued, with a message naming the field; defaults come from [pipeline]."""

from __future__ import annotations

import pytest

from hostd.api import ApiError, check_envelope, resolve_training, stages_for, validate_message
from hostd.config import PipelineConfig
from hostd.protocol import ProtocolError

CATALOGUE = {"fast": {"options": {"levels": 8, "density_bias": 2.0, "occupancy_dilate": True}},
             "tinynerf": {"options": {"n_samples": 64}}}


def test_absent_or_true_train_takes_the_pipeline_defaults_and_false_means_capture_only():
    defaults = PipelineConfig()
    expected = {"model": "fast", "minutes": 3.0, "downscale": 4, "set": {}, "evaluate": True, "export": True}
    assert resolve_training(None, defaults, CATALOGUE) == expected
    assert resolve_training(True, defaults, CATALOGUE) == expected
    assert resolve_training(False, defaults, CATALOGUE) is None
    assert stages_for(None) == {"capture": "pending", "train": "skipped", "evaluate": "skipped",
                                "export": "skipped"}


def test_a_train_object_overrides_the_defaults():
    got = resolve_training({"model": "tinynerf", "steps": 40, "set": {"n_samples": 32}, "export": False},
                           PipelineConfig(downscale=2), CATALOGUE)
    assert got == {"model": "tinynerf", "steps": 40, "downscale": 2, "set": {"n_samples": 32},
                   "evaluate": True, "export": False}
    assert stages_for(got, capture=False) == {"capture": "skipped", "train": "pending",
                                              "evaluate": "pending", "export": "skipped"}
    # an integer where the option's default is a float is fine
    assert resolve_training({"set": {"density_bias": 1}}, PipelineConfig(), CATALOGUE)["set"] == {"density_bias": 1}


@pytest.mark.parametrize("value, words", [
    ({"model": "warp"}, "train.model 'warp' is not a model; one of fast, tinynerf"),
    ({"minutes": -1}, "train.minutes must be positive, got -1"),
    ({"minutes": 0}, "train.minutes must be positive"),
    ({"minutes": "3"}, "train.minutes must be a number"),
    ({"minutes": float("nan")}, "train.minutes must be a number"),
    ({"steps": 0}, "train.steps must be at least 1"),
    ({"steps": 2.5}, "train.steps must be a whole number"),
    ({"steps": True}, "train.steps must be a whole number"),
    ({"minutes": 1, "steps": 5}, "give minutes or steps, not both"),
    ({"downscale": 0}, "train.downscale must be at least 1"),
    ({"set": {"warp": 1}}, "model 'fast' has no option 'warp'; known: density_bias, levels"),
    ({"set": {"levels": 2.5}}, "train.set.levels must be like its default 8, got 2.5"),
    ({"set": {"occupancy_dilate": 1}}, "train.set.occupancy_dilate must be like its default True"),
    ({"model": "tinynerf", "set": {"levels": 8}}, "model 'tinynerf' has no option 'levels'"),
    ({"set": [1]}, "train.set must be an object"),
    ({"export": "yes"}, "train.export must be true or false"),
    ({"speed": 1}, "unknown field 'speed' in train"),
    ("fast", "train must be true, false or an object"),
])
def test_every_bad_training_field_is_refused_with_e_field_naming_it(value, words):
    with pytest.raises(ApiError) as info:
        resolve_training(value, PipelineConfig(), CATALOGUE)
    assert info.value.code == "E_FIELD" and words in info.value.msg


@pytest.mark.parametrize("request_, code, words", [
    ([], "E_PARSE", "must be a JSON object"),
    ({"id": True, "op": "list"}, "E_ID", "id must be a string of 1-64 characters, got True"),
    ({"id": 7, "op": "list"}, "E_ID", "id must be a string of 1-64 characters, got 7"),
    ({"id": "a"}, "E_FIELD", "op missing"),
    ({"op": "fly"}, "E_OP", "unknown op 'fly'"),
    ({"op": "train", "scan": "j", "views": 3}, "E_FIELD", "unknown field 'views' for train"),
])
def test_the_envelope_is_checked_first(request_, code, words):
    with pytest.raises(ApiError) as info:
        check_envelope(request_)
    assert info.value.code == code and words in info.value.msg


def test_messages_are_checked_against_the_hostd_schemas():
    validate_message("cmd", {"id": "a", "op": "start", "views": 4, "train": {"model": "fast", "steps": 9}})
    validate_message("status", "online")
    with pytest.raises(ProtocolError, match="hostd-cmd-start"):
        validate_message("cmd", {"id": "a", "op": "start", "views": 4, "train": {"minutes": 1, "steps": 2}})
    with pytest.raises(ProtocolError, match="hostd-progress"):
        validate_message("progress", {"job": "j", "stage": "train", "phase": "train", "state": "flying"})
    with pytest.raises(ProtocolError, match="record of job 'k'"):
        validate_message("job/j", {"job": "k"})
    with pytest.raises(ProtocolError, match="hostd-ack"):
        validate_message("ack", {"id": "a", "ok": False, "err": "E_FIELD"})  # no msg


def test_a_mesh_is_off_by_default_and_comes_from_the_request_or_the_pipeline_config():
    plain = resolve_training(None, PipelineConfig(), CATALOGUE)
    assert "mesh" not in plain and "mesh" not in stages_for(plain)  # the stage only where asked
    asked = resolve_training({"mesh": True}, PipelineConfig(), CATALOGUE)
    assert asked["mesh"] == {"format": "stl", "resolution": 256}
    assert list(stages_for(asked).items())[-1] == ("mesh", "pending")  # after the export
    configured = PipelineConfig(mesh=True, mesh_format="ply", mesh_resolution=64, mesh_threshold=20.0)
    assert resolve_training(None, configured, CATALOGUE)["mesh"] == {"format": "ply", "resolution": 64,
                                                                     "threshold": 20.0}
    assert resolve_training({"mesh": {"format": "glb", "resolution": 32}}, configured, CATALOGUE)["mesh"] == {
        "format": "glb", "resolution": 32, "threshold": 20.0}
    assert "mesh" not in resolve_training({"mesh": False}, configured, CATALOGUE)


@pytest.mark.parametrize("mesh, words", [
    ({"format": "obj"}, "train.mesh.format 'obj' is not a mesh format; one of stl, ply, glb"),
    ({"format": "STL"}, "train.mesh.format 'STL' is not a mesh format"),
    ({"resolution": 4}, "train.mesh.resolution must be 8-1024 grid points, got 4"),
    ({"resolution": 4096}, "train.mesh.resolution must be 8-1024 grid points, got 4096"),
    ({"resolution": 64.5}, "train.mesh.resolution must be a whole number"),
    ({"resolution": "64"}, "train.mesh.resolution must be a whole number"),
    ({"threshold": 0}, "train.mesh.threshold must be a positive density, got 0"),
    ({"faces": 1000}, "unknown field 'faces' in train.mesh (allowed: format, resolution, threshold)"),
    ("stl", "train.mesh must be true, false or an object of format, resolution, threshold"),
])
def test_every_bad_mesh_field_is_refused_with_e_field_naming_it(mesh, words):
    with pytest.raises(ApiError) as info:
        resolve_training({"mesh": mesh}, PipelineConfig(), CATALOGUE)
    assert info.value.code == "E_FIELD" and words in info.value.msg


def test_mesh_records_and_progress_match_the_schemas():
    validate_message("cmd", {"id": "s", "op": "start", "views": 8, "mesh": {"format": "ply", "resolution": 64}})
    validate_message("cmd", {"id": "t", "op": "train", "scan": "j", "mesh": True})
    validate_message("progress", {"job": "j", "stage": "mesh", "phase": "mesh", "state": "done",
                                  "faces": 1200, "watertight": True})
    with pytest.raises(ProtocolError, match="hostd-cmd-start"):
        validate_message("cmd", {"id": "s", "op": "start", "views": 8, "mesh": {"resolution": 2}})
