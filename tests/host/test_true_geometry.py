"""The imperfect simulated rig: a true geometry given as errors against the configured one, the
kinematics it implies, and `arcscan synth --true-geometry`, whose datasets keep the believed
poses in transforms.json and the truth beside them. Every amount is measured from the files."""

from __future__ import annotations

import json
import math
from pathlib import Path

import numpy as np
import pytest

from hostd.cli import main as arcscan
from hostd.config import ConfigError
from hostd.config import load as load_config
from hostd.dataset import TRUE_TRANSFORMS, DatasetError, DatasetWriter, Truth, load_dataset, load_truth, read_image
from hostd.geometry import (ERROR_SETS, GeometryError, Intrinsics, RigErrors, RigGeometry, TrueRig,
                            camera_to_world, load_rig_errors)
from hostd.simworld import RenderOptions, SimWorld

G = RigGeometry()


def _write(tmp_path: Path, text: str, name: str = "errors.toml") -> Path:
    path = tmp_path / name
    path.write_text(text)
    return path


def _synth(tmp_path: Path, errors: str | Path, views: int = 8, holdout: int = 2, out: str = "ds") -> Path:
    folder = tmp_path / out
    assert arcscan(["synth", "--views", str(views), "--holdout", str(holdout), "--size", "80x60", "--noise", "0",
                    "--out", str(folder), "--true-geometry", str(errors)]) == 0
    return folder


def _pairs(folder: Path):
    """(believed, true) camera-to-world of every frame, read from the two files."""
    believed = {f.file_path: f for f in load_dataset(folder).frames}
    truth = load_truth(folder).frames
    assert [f.file_path for f in truth] == list(believed)
    return [(believed[f.file_path], f) for f in truth]


def _angle_deg(a: np.ndarray, b: np.ndarray) -> float:
    c = float(np.dot(a, b) / (np.linalg.norm(a) * np.linalg.norm(b)))
    return math.degrees(math.acos(min(1.0, max(-1.0, c))))


def _rotation_deg(ra: np.ndarray, rb: np.ndarray) -> float:
    return math.degrees(math.acos(float(np.clip((np.trace(ra.T @ rb) - 1.0) / 2.0, -1.0, 1.0))))


def _azimuth_deg(v: np.ndarray) -> float:
    return math.degrees(math.atan2(v[1], v[0]))


# --- the error file ---------------------------------------------------------------------------


def test_the_default_error_set_is_a_documented_file_of_hobby_rig_sized_errors():
    path = ERROR_SETS["hobby"]
    text = path.read_text()
    errors = load_rig_errors("hobby")
    assert errors == load_rig_errors(path)
    # Every value in it is set and commented with why it is that size.
    for key, value in errors.to_dict().items():
        if isinstance(value, dict):
            continue
        assert f"{key} =" in text
    assert all(line.count("#") for line in text.splitlines() if "=" in line)
    assert 0 < errors.arc_radius_mm <= 5 and 0 < abs(errors.table_zero_deg) <= 3 and 0 < errors.servo_backlash_deg <= 2
    assert errors.k1 != 0 and errors.focal_error != 0 and errors.servo_gain != 0 and errors.servo_curve_deg != 0


def test_errors_round_trip_through_their_toml_table(tmp_path):
    errors = load_rig_errors("hobby")
    assert RigErrors.from_dict(errors.to_dict()) == errors
    lines = ["[true_geometry]"]
    table = errors.to_dict()
    for key, value in table.items():
        if not isinstance(value, dict):
            lines.append(f"{key} = {json.dumps(value)}")
    for sub in ("servo", "camera"):
        lines.append(f"[true_geometry.{sub}]")
        lines += [f"{k} = {json.dumps(v)}" for k, v in table[sub].items()]
    assert load_rig_errors(_write(tmp_path, "\n".join(lines))) == errors


@pytest.mark.parametrize("text, named", [
    ("[true_geometry]\narc_radius = 3", "'arc_radius'"),
    ("[true_geometry]\narc_radius_mm = 'three'", "true_geometry.arc_radius_mm must be a number"),
    ("[true_geometry]\narc_centre_mm = [1, 2]", "true_geometry.arc_centre_mm must be a list of 3 numbers"),
    ("[true_geometry]\ntable_axis_mm = 1.0", "true_geometry.table_axis_mm must be a list of 2 numbers"),
    ("[true_geometry.servo]\nbacklash_deg = -1", "true_geometry.servo.backlash_deg must be >= 0"),
    ("[true_geometry.servo]\ngain = 3", "true_geometry.servo.gain is a fraction"),
    ("[true_geometry.servo]\nslop = 1", "true_geometry.servo: unknown key 'slop'"),
    ("[true_geometry.camera]\nk1 = nan", "true_geometry.camera.k1 must be a finite number"),
    ("[true_geometry]\nservo = 1", "true_geometry.servo must be a table"),
    ("[geometry]\narc_radius_mm = 600", "no [true_geometry] table"),
    ("[true_geometry\n", "not valid TOML"),
])
def test_a_bad_error_file_is_an_error_naming_the_file_and_the_field(tmp_path, text, named):
    path = _write(tmp_path, text)
    with pytest.raises(GeometryError) as info:
        load_rig_errors(path)
    assert str(path) in str(info.value) and named in str(info.value)


def test_a_missing_error_file_names_the_sets_there_are(tmp_path):
    with pytest.raises(GeometryError, match="true geometry file is missing.*hobby"):
        load_rig_errors(tmp_path / "nope.toml")


def test_synth_with_a_bad_true_geometry_fails_in_one_line_before_writing(tmp_path, capsys):
    path = _write(tmp_path, "[true_geometry]\narc_zero_deg = true")
    assert arcscan(["synth", "--views", "4", "--size", "80x60", "--out", str(tmp_path / "ds"),
                    "--true-geometry", str(path)]) != 0
    err = capsys.readouterr().err
    assert "true_geometry.arc_zero_deg must be a number" in err and str(path) in err
    assert not (tmp_path / "ds").exists()


def test_hostd_config_sim_true_geometry_is_checked_at_load(tmp_path):
    bad = _write(tmp_path, "[true_geometry]\nwobble = 1", "bad.toml")
    cfg = _write(tmp_path, f"[sim]\ntrue_geometry = {json.dumps(str(bad))}\n", "hostd.toml")
    with pytest.raises(ConfigError, match=r"sim.true_geometry: .*unknown key 'wobble'"):
        load_config(cfg)
    usb = _write(tmp_path, '[sim]\ntrue_geometry = "hobby"\n[camera]\nkind = "usb"\n', "usb.toml")
    with pytest.raises(ConfigError, match="sim.true_geometry needs camera.kind 'sim'"):
        load_config(usb)
    assert load_config(_write(tmp_path, '[sim]\ntrue_geometry = "hobby"\n', "ok.toml")).sim.true_geometry == "hobby"


# --- the kinematics ---------------------------------------------------------------------------


def test_a_perfect_true_rig_is_the_configured_rig():
    rig = TrueRig(G, RigErrors())
    for arc, table in ((0.0, 0.0), (45.0, 90.0), (-80.0, 170.0), (30.0, 10.0)):
        c2w, angles = rig.pose(arc, table)
        np.testing.assert_allclose(c2w, camera_to_world(arc, table, G), atol=1e-12)
        assert angles == pytest.approx({"arc": arc, "table": table})


def test_servo_response_and_backlash_follow_the_commanded_angle_and_the_last_move():
    rig = TrueRig(G, RigErrors(servo_gain=0.03, servo_curve_deg=1.5, servo_backlash_deg=1.0, arc_backlash_deg=0.2))
    assert rig.angles(10.0, 0.0) == pytest.approx((10.0 - 0.1, -0.5))  # first moves count as upward
    assert rig.angles(10.0, 90.0)[1] == pytest.approx(90 * 1.03 + 1.5 - 0.5)
    assert rig.angles(5.0, 45.0) == pytest.approx((5.0 + 0.1, 45 * 1.03 + 1.5 * math.sin(math.pi / 4) + 0.5))
    # The same reported angle from the other side: the whole backlash apart.
    up = TrueRig(G, rig.errors)
    up.angles(0.0, 30.0)
    down = TrueRig(G, rig.errors)
    down.angles(0.0, 120.0)
    assert down.angles(0.0, 60.0)[1] - up.angles(0.0, 60.0)[1] == pytest.approx(1.0)
    # Staying put keeps the side it came from (a retaken frame sees the same pose).
    assert down.angles(0.0, 60.0)[1] == down.angles(0.0, 60.0)[1]


def test_the_true_geometry_adds_each_error_to_the_configured_one():
    believed = RigGeometry(arc_radius_mm=500.0, arc_centre_mm=(1.0, 2.0, 20.0), arc_zero_deg=0.5,
                           camera=Intrinsics(640, 480, 1000.0, 1000.0, 320.0, 240.0, k1=0.01))
    true = load_rig_errors("hobby").apply(believed)
    assert true.arc_radius_mm == 503.0
    assert true.arc_centre_mm == pytest.approx((1.0 + 0.0 - 1.2, 2.0 + 1.5 + 0.8, 20.0 - 2.0))
    assert true.arc_zero_deg == pytest.approx(1.3) and true.table_zero_deg == pytest.approx(-1.5)
    cam = true.camera
    assert (cam.fl_x, cam.fl_y, cam.cx, cam.cy) == pytest.approx((1030.0, 1030.0, 326.0, 236.0))
    assert (cam.k1, cam.k2) == pytest.approx((-0.07, 0.02))
    assert true.limits == believed.limits


# --- synth datasets: the believed poses, the truth beside them, by the set amounts ------------


def test_synth_keeps_the_believed_poses_and_writes_the_truth_beside_them(tmp_path):
    folder = _synth(tmp_path, "hobby")
    believed = load_dataset(folder)
    # transforms.json is the configured rig's: its camera, its kinematics, no trace of the truth.
    assert believed.intrinsics == G.camera.scaled(80, 60)
    for frame in believed.frames:
        a = frame.arcscan
        np.testing.assert_allclose(frame.transform_matrix, camera_to_world(a["arc"], a["table"], G), atol=1e-12)
        assert "truth" not in a
    doc = json.loads((folder / "transforms.json").read_text())
    assert "errors" not in doc["arcscan"] and "true_geometry" not in doc["arcscan"]
    truth = load_truth(folder)
    assert truth.meta["truth"] is True and truth.complete
    assert RigErrors.from_dict(truth.meta["errors"]) == load_rig_errors("hobby")
    assert RigGeometry.from_dict(truth.meta["true_geometry"]) == load_rig_errors("hobby").apply(G)
    assert truth.intrinsics == load_rig_errors("hobby").apply(G).camera.scaled(80, 60)
    assert [f.holdout for f in truth.frames] == [f.holdout for f in believed.frames]
    assert [f.arcscan["sha256"] for f in truth.frames] == [f.arcscan["sha256"] for f in believed.frames]
    # The poses differ by every frame; the median camera-centre error is millimetres.
    shifts = [np.linalg.norm(b.transform_matrix[:3, 3] - t.transform_matrix[:3, 3]) * 1000 for b, t in _pairs(folder)]
    assert 3.0 < float(np.median(shifts)) < 40.0


def test_the_images_are_the_true_rigs_views(tmp_path):
    folder = _synth(tmp_path, "hobby", views=4, holdout=0)
    truth, believed = load_truth(folder), load_dataset(folder)
    world = SimWorld.from_name("gear")
    for t, b in zip(truth.frames, believed.frames):
        stored = read_image(believed, b)
        index = b.arcscan["index"]
        from_truth = world.render(t.transform_matrix, truth.intrinsics, RenderOptions(), seed=index).rgb
        from_belief = world.render(b.transform_matrix, believed.intrinsics, RenderOptions(), seed=index).rgb
        np.testing.assert_array_equal(stored, from_truth)
        assert np.abs(stored.astype(int) - from_belief).mean() > 1.0


@pytest.mark.parametrize("errors, measure, amount", [
    # The distance from the arc's pivot (its configured centre, not moved here) grows by the radius error.
    ("arc_radius_mm = 3.0", lambda b, t: 1000 * (np.linalg.norm(t[:3, 3] - _pivot(t, 0.0))
                                                 - np.linalg.norm(b[:3, 3] - _pivot(b, 0.0))), 3.0),
    # The camera swings about the pivot by the arc zero error, on the arc's own circle.
    ("arc_zero_deg = 0.8", lambda b, t: _angle_deg(b[:3, 3] - _pivot(b, 0.0), t[:3, 3] - _pivot(t, 0.0)), 0.8),
    # A table zero error turns the camera about the turntable axis by minus the error.
    ("table_zero_deg = -1.5", lambda b, t: _azimuth_deg(t[:3, 3]) - _azimuth_deg(b[:3, 3]), 1.5),
    # An axis offset moves every camera by its length and turns none.
    ("table_axis_mm = [1.2, -0.8]", lambda b, t: 1000 * np.linalg.norm(t[:3, 3] - b[:3, 3]), math.hypot(1.2, 0.8)),
    ("arc_centre_mm = [0.0, 1.5, -2.0]", lambda b, t: 1000 * np.linalg.norm(t[:3, 3] - b[:3, 3]), 2.5),
    ("table_axis_mm = [1.2, -0.8]", lambda b, t: _rotation_deg(b[:3, :3], t[:3, :3]), 0.0),
    ("arc_zero_deg = 0.8", lambda b, t: _rotation_deg(b[:3, :3], t[:3, :3]), 0.8),
])
def test_each_error_moves_every_true_pose_by_its_set_amount(tmp_path, errors, measure, amount):
    folder = _synth(tmp_path, _write(tmp_path, "[true_geometry]\n" + errors))
    got = [float(measure(b.transform_matrix, t.transform_matrix)) for b, t in _pairs(folder)]
    assert got == pytest.approx([amount] * len(got), abs=1e-6)


def _pivot(c2w: np.ndarray, _: float) -> np.ndarray:
    """The configured pivot turned with the camera: Rz(-table) @ centre, read off the pose's
    rotation (the arc turns about x, so the camera's x axis is the table's turn)."""
    x = c2w[:3, 0]
    phi = math.atan2(x[1], x[0])  # camera x = Rz(phi) @ ex, phi = -table
    c, s = math.cos(phi), math.sin(phi)
    return np.array([[c, -s, 0], [s, c, 0], [0, 0, 1]]) @ (np.asarray(G.arc_centre_mm) / 1000)


def test_the_servo_response_and_backlash_show_in_the_true_table_angle(tmp_path):
    folder = _synth(tmp_path, _write(tmp_path, "[true_geometry.servo]\ngain = 0.03\ncurve_deg = 1.5\nbacklash_deg = 1.0"),
                    views=12, holdout=3)
    previous, direction = None, 1.0
    for b, t in _pairs(folder):
        table = b.arcscan["table"]
        if previous is not None and table != previous:
            direction = 1.0 if table > previous else -1.0
        previous = table
        # Measured from the poses: the camera's x axis turns with the table (by minus its angle).
        turned = _azimuth_deg(b.transform_matrix[:3, 0]) - _azimuth_deg(t.transform_matrix[:3, 0])
        expected = 0.03 * table + 1.5 * math.sin(math.pi * table / 180.0) - 0.5 * direction
        assert (turned + 180) % 360 - 180 == pytest.approx(expected, abs=1e-6)
        assert t.arcscan["table"] - table == pytest.approx(expected, abs=1e-9)


def test_the_true_camera_is_the_configured_one_with_the_lens_errors(tmp_path):
    folder = _synth(tmp_path, _write(tmp_path, "[true_geometry.camera]\nfocal_error = 0.03\ncx_px = 6\ncy_px = -4\nk1 = -0.08"))
    believed, truth = load_dataset(folder).intrinsics, load_truth(folder).intrinsics
    assert truth.fl_x / believed.fl_x == pytest.approx(1.03) and truth.fl_y / believed.fl_y == pytest.approx(1.03)
    assert (truth.cx - believed.cx, truth.cy - believed.cy) == pytest.approx((6 * 80 / 640, -4 * 60 / 480))
    assert truth.k1 == -0.08 and believed.k1 == 0.0
    for b, t in _pairs(folder):
        np.testing.assert_allclose(b.transform_matrix, t.transform_matrix, atol=1e-12)


def test_a_resumed_synth_gives_each_frame_the_true_pose_of_an_uninterrupted_one(tmp_path):
    whole = _synth(tmp_path, "hobby", out="whole")
    part = tmp_path / "part"
    _synth(tmp_path, "hobby", out="part")
    # Cut the second dataset back to its first three frames, as if the synth had been killed there.
    for name in ("transforms.json", TRUE_TRANSFORMS):
        doc = json.loads((part / name).read_text())
        doc["frames"] = doc["frames"][:3]
        doc["arcscan"]["complete"] = False
        for key in ("train_filenames", "val_filenames", "test_filenames"):
            doc.pop(key, None)
        (part / name).write_text(json.dumps(doc))
    _synth(tmp_path, "hobby", out="part")
    a, b = load_truth(whole), load_truth(part)
    assert [f.file_path for f in a.frames] == [f.file_path for f in b.frames]
    for x, y in zip(a.frames, b.frames):
        np.testing.assert_allclose(x.transform_matrix, y.transform_matrix, atol=1e-12)


def test_a_partial_dataset_resumes_only_with_the_truth_it_was_started_with(tmp_path):
    cam = Intrinsics.from_fov(32, 24)
    truth = Truth(cam, {"errors": {"arc_radius_mm": 3.0}})
    writer = DatasetWriter.open(tmp_path / "ds", cam, {"source": "t"}, truth=truth)
    rgb = np.zeros((24, 32, 3), np.uint8)
    pose = camera_to_world(10.0, 20.0)
    with pytest.raises(DatasetError, match="give true_c2w"):
        writer.add_frame(rgb, pose, arc=10.0, table=20.0)
    writer.add_frame(rgb, pose, arc=10.0, table=20.0, true_c2w=camera_to_world(11.0, 20.0),
                     true_angles={"arc": 11.0, "table": 20.0})
    with pytest.raises(DatasetError, match="records true poses"):
        DatasetWriter.open(tmp_path / "ds", cam, {"source": "t"})
    with pytest.raises(DatasetError, match="another true geometry"):
        DatasetWriter.open(tmp_path / "ds", cam, {"source": "t"}, truth=Truth(cam, {"errors": {"arc_radius_mm": 4.0}}))
    again = DatasetWriter.open(tmp_path / "ds", cam, {"source": "t"}, truth=truth)
    assert len(again.truth.frames) == 1 and again.truth.frames[0]["arcscan"]["arc"] == 11.0
    plain = DatasetWriter.open(tmp_path / "plain", cam)
    with pytest.raises(DatasetError, match="opened without a truth"):
        plain.add_frame(rgb, pose, true_c2w=pose)
    with pytest.raises(DatasetError, match="not made on a simulated rig"):
        load_truth(tmp_path / "plain")


# --- arcscan poses error: the measure of a pose set against the truth ---------------------------


def test_umeyama_recovers_a_similarity_and_refuses_collinear_centres():
    from hostd.commands.poses import umeyama
    from hostd.errors import HostdError

    rng = np.random.default_rng(1)
    src = rng.normal(size=(20, 3))
    rot = camera_to_world(30.0, 70.0, check_limits=False)[:3, :3]
    dst = 1.7 * src @ rot.T + np.array([0.1, -2.0, 0.5])
    scale, r, t = umeyama(src, dst)
    assert scale == pytest.approx(1.7) and np.allclose(r, rot) and np.allclose(t, [0.1, -2.0, 0.5])
    with pytest.raises(HostdError, match="not all on one line"):
        umeyama(np.outer(np.arange(5.0), [1.0, 2.0, 3.0]), np.outer(np.arange(5.0), [1.0, 0.0, 0.0]))
    with pytest.raises(HostdError, match="at least 3 points"):
        umeyama(src[:2], dst[:2])


def test_poses_error_measures_the_set_amounts_raw_and_after_alignment(tmp_path, capsys):
    # A table zero error is one rotation of the whole rig about the turntable axis: the raw
    # error is that rotation, and a similarity alignment takes all of it away.
    zero = _synth(tmp_path, _write(tmp_path, "[true_geometry]\ntable_zero_deg = -1.5", "zero.toml"), out="zero")
    capsys.readouterr()
    assert arcscan(["poses", "error", str(zero), "--json"]) == 0
    report = json.loads(capsys.readouterr().out)
    assert report["frames"] == 10
    assert report["raw"]["rotation_deg"]["median"] == pytest.approx(1.5, abs=1e-6)
    assert report["aligned"]["rotation_deg"]["max"] < 1e-6 and report["aligned"]["centre_mm"]["max"] < 1e-6
    # A table axis offset moves each camera its own way: no alignment hides it.
    axis = _synth(tmp_path, _write(tmp_path, "[true_geometry]\ntable_axis_mm = [1.2, -0.8]", "axis.toml"), out="axis")
    capsys.readouterr()
    assert arcscan(["poses", "error", str(axis), "--json"]) == 0
    report = json.loads(capsys.readouterr().out)
    assert report["raw"]["centre_mm"]["max"] == pytest.approx(math.hypot(1.2, 0.8), abs=1e-6)
    assert report["aligned"]["centre_mm"]["median"] > 0.3
    # The truth against itself is no error; the table names both files.
    assert arcscan(["poses", "error", str(axis), "--poses", str(axis / TRUE_TRANSFORMS)]) == 0
    out = capsys.readouterr().out
    assert str(axis / TRUE_TRANSFORMS) in out.splitlines()[0]
    rows = {line[:30].strip(): line[30:].split() for line in out.splitlines()[2:6]}
    assert rows["raw camera centre, mm"] == rows["aligned rotation, deg"] == ["0.000", "0.000", "0.000"]


def test_poses_error_on_a_dataset_without_truth_is_one_line_naming_the_file(tmp_path, capsys):
    folder = tmp_path / "plain"
    assert arcscan(["synth", "--views", "4", "--size", "32x24", "--out", str(folder)]) == 0
    capsys.readouterr()
    assert arcscan(["poses", "error", str(folder)]) == 1
    err = capsys.readouterr().err.strip()
    assert len(err.splitlines()) == 1 and str(folder / TRUE_TRANSFORMS) in err and "file is missing" in err


def test_training_reads_the_believed_poses_never_the_truth(tmp_path):
    """radiance, given the dataset folder, trains on transforms.json: the configured rig's
    camera and poses, whatever transforms_true.json beside it says."""
    from radiance.data.loader import load_dataset as radiance_load

    folder = _synth(tmp_path, "hobby", views=6, holdout=1)
    believed = load_dataset(folder)
    data = radiance_load(folder)
    assert len(data.names) == len(believed.frames)
    by_name = {f.file_path: f.transform_matrix for f in believed.frames}
    truth = {f.file_path: f.transform_matrix for f in load_truth(folder).frames}
    for name, c2w in zip(data.names, data.c2w):
        np.testing.assert_allclose(c2w, by_name[name][:3], atol=1e-6)
        assert not np.allclose(c2w, truth[name][:3], atol=1e-4)
    assert data.intrinsics[0, 0] == pytest.approx(believed.intrinsics.fl_x)
