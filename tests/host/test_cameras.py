"""Cameras: the USB camera's V4L2 handling and settings against a device double (the hardware
edge), the sim camera rendering the real simulated world at the pose it is given (and its
exposure setting), a lost USB device opened again, and the lock a scan holds the camera by."""

from __future__ import annotations

import time

import cv2
import numpy as np
import pytest

from hostd.cameras import make_camera
from hostd.cameras.base import CameraBusy, CameraError, CameraReadError, CameraSettingError
from hostd.cameras.sim import SimCamera
from hostd.cameras.usb import V4L2_EXPOSURE_MANUAL, UsbCamera
from hostd.config import CameraConfig
from hostd.geometry import camera_to_world


class FakeV4L2:
    """cv2.VideoCapture as a UVC driver behaves: a queue of frames numbered in pixel (0, 0)."""

    def __init__(self, sizes=(640, 480), manual_exposure=True, fail_after=None, opened=True):
        self.size = list(sizes)
        self.manual_exposure = manual_exposure
        self.fail_after = fail_after
        self.opened = opened
        self.counter = 0
        self.reads = 0
        self.props = {}

    def isOpened(self):
        return self.opened

    def set(self, prop, value):
        if prop in (cv2.CAP_PROP_AUTO_EXPOSURE, cv2.CAP_PROP_EXPOSURE) and not self.manual_exposure:
            return False
        self.props[prop] = value
        if prop == cv2.CAP_PROP_FRAME_WIDTH and value in (640, 320):
            self.size[0] = int(value)
        if prop == cv2.CAP_PROP_FRAME_HEIGHT and value in (480, 240):
            self.size[1] = int(value)
        return True

    def get(self, prop):
        return {cv2.CAP_PROP_FRAME_WIDTH: self.size[0], cv2.CAP_PROP_FRAME_HEIGHT: self.size[1]}.get(prop, 0)

    def _next(self):
        self.counter += 1
        if self.fail_after is not None and self.counter > self.fail_after:
            return False, None
        frame = np.zeros((self.size[1], self.size[0], 3), np.uint8)
        frame[0, 0] = (self.counter % 256, 0, 200)  # BGR: blue = counter, red = 200
        return True, frame

    def grab(self):
        return self._next()[0]

    def read(self):
        self.reads += 1
        return self._next()

    def release(self):
        self.opened = False


def test_usb_camera_warms_up_drains_buffered_frames_and_returns_rgb():
    dev = FakeV4L2()
    cam = UsbCamera(0, 640, 480, warmup_frames=5, drain_frames=4, opener=lambda d: dev).open()
    assert dev.counter == 5
    cap = cam.capture(10, 20)
    # Four frames exposed during the motion were dropped; the fifth is the one returned.
    assert dev.counter == 10
    assert cap.rgb.shape == (480, 640, 3)
    assert tuple(cap.rgb[0, 0]) == (200, 0, 10)  # RGB order
    assert dev.props[cv2.CAP_PROP_BUFFERSIZE] == 1
    cam.close()
    assert not dev.opened


def test_usb_camera_locks_exposure_where_the_driver_allows():
    dev = FakeV4L2()
    cam = UsbCamera(0, exposure=150, opener=lambda d: dev).open()
    assert cam.exposure_locked
    assert dev.props[cv2.CAP_PROP_AUTO_EXPOSURE] == V4L2_EXPOSURE_MANUAL
    assert dev.props[cv2.CAP_PROP_EXPOSURE] == 150


def test_usb_camera_without_manual_exposure_stays_automatic_and_still_captures(caplog):
    dev = FakeV4L2(manual_exposure=False)
    cam = UsbCamera(0, exposure=150, opener=lambda d: dev).open()
    assert not cam.exposure_locked
    assert "does not allow a manual exposure" in caplog.text
    assert cam.capture(0, 0).info["exposure_locked"] is False


def test_usb_camera_refuses_a_resolution_it_cannot_deliver():
    dev = FakeV4L2()
    with pytest.raises(CameraError, match="cannot deliver 1920x1080 .*offers 640x480"):
        UsbCamera("/dev/video0", 1920, 1080, opener=lambda d: dev).open()
    assert not dev.opened


def test_usb_camera_that_cannot_open_or_stops_giving_frames_says_so():
    with pytest.raises(CameraReadError, match="cannot be opened"):
        UsbCamera(3, opener=lambda d: FakeV4L2(opened=False)).open()
    dev = FakeV4L2(fail_after=6)
    cam = UsbCamera(0, warmup_frames=5, drain_frames=4, opener=lambda d: dev).open()
    with pytest.raises(CameraReadError, match="stopped delivering frames"):
        cam.capture(0, 0)


def test_usb_camera_that_loses_its_device_raises_a_read_error_and_opens_it_again_next_time():
    devices = [FakeV4L2(fail_after=6), FakeV4L2(opened=False), FakeV4L2()]
    opened = []

    def opener(device):
        opened.append(devices[len(opened)])
        return opened[-1]

    cam = UsbCamera(0, warmup_frames=5, drain_frames=0, opener=opener).open()
    cam.capture(0, 0)  # read 6
    with pytest.raises(CameraReadError, match=r"USB camera 0 gave no frame \(capture\)"):
        cam.capture(0, 0)
    assert not devices[0].opened  # the dead handle is let go
    with pytest.raises(CameraReadError, match="USB camera 0 cannot be opened"):
        cam.capture(0, 0)  # the cable still out
    frame = cam.capture(0, 0)  # plugged back in: opened again, warmed up, a frame
    assert len(opened) == 3 and devices[2].reads == 6 and frame.rgb.shape == (480, 640, 3)
    assert cam.name == "usb 0"


def test_usb_camera_never_opened_is_not_opened_by_a_capture():
    with pytest.raises(CameraError, match="USB camera 0 is not open") as err:
        UsbCamera(0, opener=lambda d: FakeV4L2()).capture(0, 0)
    assert not isinstance(err.value, CameraReadError)


def test_sim_camera_renders_the_world_at_the_reported_pose():
    cam = SimCamera(64, 48, noise=False).open()
    a = cam.capture(30.0, 45.0)
    again = cam.capture(30.0, 45.0)
    moved = cam.capture(32.0, 45.0)
    assert a.rgb.shape == (48, 64, 3) and a.rgb.dtype == np.uint8
    assert a.alpha is not None and 0 < (a.alpha > 0).mean() < 1  # the gear fills part of the view
    assert np.array_equal(a.rgb, again.rgb)
    assert np.abs(a.rgb.astype(int) - moved.rgb.astype(int)).mean() > 1.0
    direct = cam._world.render(camera_to_world(30.0, 45.0, cam.geometry), cam.intrinsics).rgb
    assert np.array_equal(a.rgb, direct)


def test_make_camera_builds_the_configured_kind():
    assert isinstance(make_camera(CameraConfig(kind="sim", width=32, height=24)), SimCamera)
    usb = make_camera(CameraConfig(kind="usb", device="2", width=320, height=240))
    assert isinstance(usb, UsbCamera) and usb.device == 2
    assert usb.intrinsics.width == 320
    with pytest.raises(CameraError, match="must be 'sim' or 'usb'"):
        make_camera(CameraConfig(kind="ip"))


class FakeUvc(FakeV4L2):
    """A driver with V4L2 controls: those in `has` read their value, the rest -1 (OpenCV's
    answer for a control the device lacks); `refuse` names properties whose set fails."""

    def __init__(self, has=None, refuse=(), **kw):
        super().__init__(**kw)
        self.controls = dict(has if has is not None else {
            cv2.CAP_PROP_AUTO_EXPOSURE: 3, cv2.CAP_PROP_EXPOSURE: 156.0, cv2.CAP_PROP_GAIN: 0.0,
            cv2.CAP_PROP_AUTOFOCUS: 1, cv2.CAP_PROP_FOCUS: 0.0})
        self.refuse = set(refuse)
        self.sets = []

    def set(self, prop, value):
        if prop in self.controls:
            if prop in self.refuse:
                return False
            self.sets.append((prop, value))
            self.controls[prop] = value
            return True
        return super().set(prop, value)

    def get(self, prop):
        if prop in (cv2.CAP_PROP_FRAME_WIDTH, cv2.CAP_PROP_FRAME_HEIGHT):
            return super().get(prop)
        return self.controls.get(prop, -1)


def test_usb_camera_offers_the_controls_its_driver_has_and_sets_them():
    dev = FakeUvc()
    cam = UsbCamera(0, opener=lambda d: dev).open()
    names = [s["name"] for s in cam.settings()]
    assert names == ["auto_exposure", "exposure", "gain", "autofocus", "focus"]  # no white balance
    values = {s["name"]: s["value"] for s in cam.settings()}
    assert values == {"auto_exposure": True, "exposure": 156.0, "gain": 0.0, "autofocus": True, "focus": 0.0}
    out = {s["name"]: s for s in cam.set_controls({"exposure": 300, "auto_exposure": False, "focus": 40})}
    # The automatic mode goes off before the manual value is written.
    assert dev.sets[0] == (cv2.CAP_PROP_AUTO_EXPOSURE, V4L2_EXPOSURE_MANUAL)
    assert dev.controls[cv2.CAP_PROP_EXPOSURE] == 300.0 and dev.controls[cv2.CAP_PROP_FOCUS] == 40.0
    assert out["exposure"]["value"] == 300.0 and out["auto_exposure"]["value"] is False
    assert out["exposure"]["min"] == 1 and out["exposure"]["auto"] == "auto_exposure"
    assert cam.exposure_locked


@pytest.mark.parametrize("values, message", [
    ({"exposure": 0}, r"exposure must be in \[1, 10000\]"),
    ({"focus": 5000}, r"focus must be in \[0, 1023\]"),
    ({"gain": "high"}, "gain must be a number"),
    ({"autofocus": 1}, "autofocus must be true or false"),
    ({"wb_temperature": 4000}, r"no setting 'wb_temperature' \(it has: auto_exposure, exposure"),
    ({"focus": 10, "exposure": float("nan")}, "exposure must be a number"),
    ({}, "give the camera settings"),
])
def test_usb_camera_refuses_a_bad_setting_and_changes_nothing(values, message):
    dev = FakeUvc()
    cam = UsbCamera(0, opener=lambda d: dev).open()
    before = dict(dev.controls)
    with pytest.raises(CameraSettingError, match=message):
        cam.set_controls(values)
    assert dev.controls == before and dev.sets == []


def test_usb_camera_undoes_the_settings_it_made_when_the_driver_refuses_one():
    dev = FakeUvc(refuse={cv2.CAP_PROP_FOCUS})
    cam = UsbCamera(0, opener=lambda d: dev).open()
    before = dict(dev.controls)
    with pytest.raises(CameraSettingError, match="refused focus = 40.0; nothing was changed"):
        cam.set_controls({"autofocus": False, "focus": 40})
    assert dev.controls[cv2.CAP_PROP_AUTOFOCUS] == before[cv2.CAP_PROP_AUTOFOCUS]
    assert [p for p, _ in dev.sets] == [cv2.CAP_PROP_AUTOFOCUS, cv2.CAP_PROP_AUTOFOCUS]


def test_sim_camera_exposure_setting_changes_its_frames_and_the_datasets_background():
    cam = SimCamera(64, 48, noise=False).open()
    assert [s["name"] for s in cam.settings()] == ["exposure"]
    normal = cam.capture(30.0, 45.0).rgb.astype(float)
    bg = cam.scene_info()["background"]
    cam.set_controls({"exposure": -1.0})
    darker = cam.capture(30.0, 45.0)
    assert darker.info["exposure_stops"] == -1.0
    # Half the light (to rounding) everywhere, the room's colour in the dataset with it.
    assert abs(darker.rgb.astype(float).mean() / normal.mean() - 0.5) < 0.02
    assert cam.scene_info()["background"] == pytest.approx([c / 2 for c in bg])
    with pytest.raises(CameraSettingError, match=r"exposure must be in \[-3, 3\] stops, got 4"):
        cam.set_controls({"exposure": 4})
    assert cam.control_values() == {"exposure": -1.0}


def test_a_scan_holds_the_camera_a_live_view_and_settings_are_refused_until_it_ends():
    import threading

    cam = SimCamera(32, 24, noise=False).open()
    assert cam.holder is None and cam.live(0.0, 0.0).rgb.shape == (24, 32, 3)
    with cam.scan("job-1"):
        assert cam.holder == "job-1"
        with pytest.raises(CameraBusy, match="job job-1 is capturing") as busy:
            cam.live(0.0, 0.0)
        assert busy.value.owner == "job-1"
        with pytest.raises(CameraBusy):
            cam.set_controls({"exposure": 1.0})
        assert cam.control_values() == {"exposure": 0.0}
        cam.capture(0.0, 0.0)  # the scan's own captures go on
    assert cam.holder is None and cam.live(0.0, 0.0) is not None
    # A scan starting while a live frame is being taken waits for that frame, then holds the
    # camera: the two never capture at once.
    inside, started, order = threading.Event(), threading.Event(), []
    slow = SimCamera(32, 24, noise=False).open()
    original = slow.capture

    def capture(arc, table):
        order.append("live in")
        inside.set()
        started.wait(5)
        time.sleep(0.2)
        order.append("live out")
        return original(arc, table)

    slow.capture = capture
    live = threading.Thread(target=slow.live, args=(0.0, 0.0))
    live.start()
    inside.wait(5)

    def scan():
        with slow.scan("job-2"):
            order.append("scan")

    scanner = threading.Thread(target=scan)
    scanner.start()
    started.set()
    live.join(5)
    scanner.join(5)
    assert order == ["live in", "live out", "scan"]


def test_usb_camera_settings_read_during_a_scan_come_from_the_last_read_not_the_device():
    dev = FakeUvc()
    cam = UsbCamera(0, opener=lambda d: dev).open()
    assert cam.control_values()["gain"] == 0.0
    dev.controls[cv2.CAP_PROP_GAIN] = 7.0  # the device changes on its own
    with cam.scan("job-1"):
        reads = []
        dev.get = lambda prop, real=dev.get: reads.append(prop) or real(prop)
        assert cam.control_values()["gain"] == 0.0 and reads == []  # the scan has the handle
    assert cam.control_values()["gain"] == 7.0
