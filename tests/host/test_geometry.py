"""Rig kinematics: known poses, look-at, turntable equivalence, config loading and its errors."""

from __future__ import annotations

import math

import numpy as np
import pytest

from hostd.geometry import (
    GeometryError,
    Intrinsics,
    Limits,
    RigGeometry,
    camera_to_world,
    load_geometry,
    rig_angles_for_view,
    rot_z,
    view_direction,
)

G = RigGeometry()
CENTRE = np.array([0.0, 0.0, 0.015])


def test_arc_0_puts_the_camera_above_the_axis_looking_straight_down():
    c2w = camera_to_world(0, 0)
    np.testing.assert_allclose(c2w[:3, 3], [0, 0, 0.615], atol=1e-12)
    np.testing.assert_allclose(view_direction(c2w), [0, 0, -1], atol=1e-12)


def test_arc_90_table_0_puts_the_camera_at_the_front_horizontal_and_upright():
    c2w = camera_to_world(90, 0)
    np.testing.assert_allclose(c2w[:3, 3], [0, -0.6, 0.015], atol=1e-12)
    np.testing.assert_allclose(view_direction(c2w), [0, 1, 0], atol=1e-12)
    np.testing.assert_allclose(c2w[:3, 1], [0, 0, 1], atol=1e-12)  # image up is world up
    np.testing.assert_allclose(c2w[:3, 0], [1, 0, 0], atol=1e-12)  # image right is world +x


def test_arc_minus_90_is_at_the_back():
    c2w = camera_to_world(-90, 0)
    np.testing.assert_allclose(c2w[:3, 3], [0, 0.6, 0.015], atol=1e-12)
    np.testing.assert_allclose(view_direction(c2w), [0, -1, 0], atol=1e-12)


@pytest.mark.parametrize("arc", [-95, -60, -10, 0, 25, 70, 95])
@pytest.mark.parametrize("table", [0, 33, 90, 180])
def test_the_camera_always_looks_at_the_arc_centre_from_the_arc_radius(arc, table):
    c2w = camera_to_world(arc, table)
    centre = rot_z(-table) @ CENTRE
    to_centre = centre - c2w[:3, 3]
    assert np.linalg.norm(to_centre) == pytest.approx(0.6, abs=1e-12)
    np.testing.assert_allclose(view_direction(c2w), to_centre / 0.6, atol=1e-12)
    np.testing.assert_allclose(c2w[:3, :3] @ c2w[:3, :3].T, np.eye(3), atol=1e-12)
    assert np.linalg.det(c2w[:3, :3]) == pytest.approx(1.0)
    np.testing.assert_allclose(c2w[3], [0, 0, 0, 1])


@pytest.mark.parametrize("phi", [10.0, 45.0, 137.5])
def test_turning_the_table_by_phi_turns_the_camera_by_minus_phi_about_z(phi):
    geom = RigGeometry(arc_centre_mm=(7.0, -3.0, 22.0))  # off-axis arc: the turn is still about z
    for arc in (-80.0, 0.0, 40.0):
        base, turned = camera_to_world(arc, 0, geom), camera_to_world(arc, phi, geom)
        rz = np.eye(4)
        rz[:3, :3] = rot_z(-phi)
        np.testing.assert_allclose(turned, rz @ base, atol=1e-12)
    # seen from above, the camera's azimuth around the axis decreases by phi
    p0, p1 = camera_to_world(60, 0)[:3, 3], camera_to_world(60, phi)[:3, 3]
    d = math.degrees(math.atan2(p1[1], p1[0]) - math.atan2(p0[1], p0[0]))
    assert (d + 180) % 360 - 180 == pytest.approx(-phi)


def test_angles_outside_the_limits_are_refused_with_the_limit():
    with pytest.raises(GeometryError, match=r"arc 100 outside \[-95, 95\]"):
        camera_to_world(100, 0)
    with pytest.raises(GeometryError, match=r"table -5 outside \[0, 180\]"):
        camera_to_world(0, -5)
    with pytest.raises(GeometryError, match="arc must be a finite number"):
        camera_to_world(float("nan"), 0)
    assert np.isfinite(camera_to_world(100, 0, check_limits=False)).all()


def test_default_camera_is_640x480_with_a_30_degree_horizontal_fov():
    cam = G.camera
    assert (cam.width, cam.height) == (640, 480)
    assert cam.hfov_deg == pytest.approx(30.0)
    assert cam.fl_x == pytest.approx(1194.26, abs=0.01) and cam.fl_x == cam.fl_y
    assert (cam.cx, cam.cy) == (320.0, 240.0)
    half = cam.scaled(320, 240)
    assert half.fl_x == pytest.approx(cam.fl_x / 2) and half.cx == 160.0 and half.hfov_deg == pytest.approx(30.0)


def test_sensor_size_gives_the_focal_length_in_pixels():
    cam = Intrinsics.from_sensor(640, 480, focal_mm=3.6, sensor_width_mm=3.6)
    assert cam.fl_x == pytest.approx(640.0) and cam.fl_y == pytest.approx(640.0)
    assert cam.hfov_deg == pytest.approx(2 * math.degrees(math.atan(0.5)))


def test_every_azimuth_is_reached_with_the_half_turn_table():
    for az in range(0, 360, 15):
        for polar in (20.0, 60.0, 90.0):
            arc, table = rig_angles_for_view(az, polar)
            assert G.limits.arc_min <= arc <= G.limits.arc_max and 0 <= table <= 180
            pos = camera_to_world(arc, table)[:3, 3] - CENTRE
            got_az = math.degrees(math.atan2(pos[1], pos[0])) % 360
            assert (got_az - az + 180) % 360 - 180 == pytest.approx(0, abs=1e-9)
            assert math.degrees(math.acos(pos[2] / 0.6)) == pytest.approx(polar)


def _toml(tmp_path, text: str):
    path = tmp_path / "extra.toml"
    path.write_text(text)
    return path


def test_geometry_loads_from_a_toml_section_with_defaults_for_missing_keys(tmp_path):
    path = tmp_path / "rig.toml"
    path.write_text(
        "[geometry]\narc_radius_mm = 450\n[geometry.camera]\nwidth = 320\nheight = 240\n"
        "fl_x = 400.0\nfl_y = 402.0\ncx = 161.5\ncy = 119.0\nk1 = -0.05\n"
        "[geometry.limits]\ntable_max = 170\n"
    )
    g = load_geometry(path)
    assert g.arc_radius_mm == 450 and g.arc_centre_mm == G.arc_centre_mm
    assert (g.camera.fl_y, g.camera.cx, g.camera.k1, g.camera.k2) == (402.0, 161.5, -0.05, 0.0)
    assert isinstance(load_geometry(_toml(tmp_path, "[geometry.camera]\nfl_x = 500\n")).camera.fl_y, float)
    assert g.limits == Limits(table_max=170)
    assert RigGeometry.from_dict(g.to_dict()) == g
    (tmp_path / "empty.toml").write_text("[broker]\nhost = 'x'\n")
    assert load_geometry(tmp_path / "empty.toml") == RigGeometry()
    assert load_geometry(None) == RigGeometry()


@pytest.mark.parametrize("text, message", [
    ("[geometry]\narc_radius = 5\n", "unknown key 'arc_radius'"),
    ("[geometry]\narc_radius_mm = -5\n", "arc_radius_mm must be a positive finite number"),
    ("[geometry]\narc_centre_mm = [0, 1]\n", r"arc_centre_mm must be \[x, y, z\]"),
    ("[geometry.camera]\nhfov_deg = 30\nfl_x = 500\n", "not several"),
    ("[geometry.camera]\nfocal_mm = 4\n", "focal_mm needs sensor_width_mm"),
    ("[geometry.camera]\nk1 = 0.1\n", "'k1' needs fl_x"),
    ("[geometry.limits]\narc_min = 10\narc_max = 0\n", "increasing ranges"),
    ("[geometry\n", "not valid TOML"),
    ("[geometry.camera]\nfl_x = 'long'\n", "camera fl_x must be a number, got 'long'"),
    ("[geometry.limits]\ntable_max = 'half'\n", "limits table_max must be a number"),
    ("[geometry.camera]\nwidth = 64.5\n", "width and height must be integers"),
])
def test_bad_geometry_config_names_the_file_and_the_key(tmp_path, text, message):
    path = tmp_path / "rig.toml"
    path.write_text(text)
    with pytest.raises(GeometryError, match=message) as info:
        load_geometry(path)
    assert str(path) in str(info.value)


def test_the_zeros_are_offsets_of_the_true_angles_and_the_inverse_takes_them_off():
    g = RigGeometry(arc_zero_deg=1.5, table_zero_deg=-2.0)
    np.testing.assert_allclose(camera_to_world(30.0, 40.0, g), camera_to_world(31.5, 38.0), atol=1e-15)
    assert RigGeometry.from_dict({"arc_zero_deg": 1.5, "table_zero_deg": -2.0}) == g
    assert RigGeometry.from_dict(g.to_dict()) == g
    arc, table = rig_angles_for_view(200.0, 50.0, g)
    np.testing.assert_allclose(camera_to_world(arc, table, g), camera_to_world(*rig_angles_for_view(200.0, 50.0)),
                               atol=1e-12)
    with pytest.raises(GeometryError, match="arc_zero_deg"):
        RigGeometry(arc_zero_deg=float("nan"))
