"""Rig kinematics: the rig's geometry (arc, turntable, camera intrinsics, limits) and the
camera-to-world pose for any (arc, table) pair, in the conventions of ARCHITECTURE.md.

Pure arithmetic: it never talks to the rig and never clamps an angle silently (out-of-range
angles are refused with the limit they break, so a wrong pose can never reach a dataset).

Conventions
-----------
* Rig geometry is in millimetres and degrees; poses come out in **metres** (the dataset unit),
  so the object sits within ~0.1 of the origin and the camera ~0.6 away, where NeRF tools'
  defaults work.
* World frame: origin at the turntable centre on its top surface, z up, fixed to the object.
  The *front* of the rig is -y: an operator in front looks along +y with +x to the right.
* Arc angle 0: camera straight above the arc centre looking down; positive arc swings the
  camera toward the front (arc 90 = camera at the front, horizontal, looking along +y).
  The camera is rigidly mounted on the arc, so the arc is a rotation about the x axis through
  the arc centre: image right is always world +x at table 0, and past the top the image is
  upside down (arc -90 shows the back of the object with the image rotated by 180 degrees).
* Turntable angle phi: positive counter-clockwise seen from above. Turning the object by
  +phi is the same as turning the camera by -phi about the z axis (the turntable axis).
* Camera-to-world matrices use the OpenGL camera (x right, y up, looking down -z).

Default camera: the research rig's 640x480 camera with a ~30 degree horizontal field of view,
``fl_x = fl_y = (640 / 2) / tan(15 deg) = 1194.26 px``, principal point at the image centre, no
distortion (vertical FOV 22.7 deg). At the default 600 mm this frame is 322 x 241 mm at the arc
centre, i.e. 0.50 mm per pixel.
"""

from __future__ import annotations

import math
import tomllib
from dataclasses import asdict, dataclass, field, replace
from pathlib import Path
from typing import Any, Mapping

import numpy as np

from hostd.errors import HostdError

MM_PER_M = 1000.0


class GeometryError(HostdError):
    """A geometry config or an angle that cannot be used; the message names the value."""


def _finite(name: str, value: Any, positive: bool = False) -> float:
    try:
        out = float(value)
    except (TypeError, ValueError):
        raise GeometryError(f"geometry: {name} must be a number, got {value!r}") from None
    if not math.isfinite(out) or (positive and out <= 0):
        raise GeometryError(f"geometry: {name} must be a {'positive ' if positive else ''}finite number, got {value!r}")
    return out


@dataclass(frozen=True)
class Intrinsics:
    """A pinhole camera with OpenCV radial/tangential distortion (k1, k2, p1, p2), in pixels."""

    width: int = 640
    height: int = 480
    fl_x: float = 320.0 / math.tan(math.radians(15.0))
    fl_y: float = 320.0 / math.tan(math.radians(15.0))
    cx: float = 320.0
    cy: float = 240.0
    k1: float = 0.0
    k2: float = 0.0
    p1: float = 0.0
    p2: float = 0.0

    def __post_init__(self) -> None:
        for name in ("width", "height"):
            v = getattr(self, name)
            if not isinstance(v, (int, np.integer)) or isinstance(v, bool) or v < 1:
                raise GeometryError(f"geometry: camera {name} must be a positive integer, got {v!r}")
        # Stored as floats whatever the config gave, so equality and JSON do not depend on it.
        for name in ("fl_x", "fl_y"):
            object.__setattr__(self, name, _finite(f"camera {name}", getattr(self, name), positive=True))
        for name in ("cx", "cy", "k1", "k2", "p1", "p2"):
            object.__setattr__(self, name, _finite(f"camera {name}", getattr(self, name)))

    @classmethod
    def from_fov(cls, width: int = 640, height: int = 480, hfov_deg: float = 30.0) -> "Intrinsics":
        """Square pixels, centred principal point, focal length from the horizontal FOV."""
        hfov = _finite("camera hfov_deg", hfov_deg, positive=True)
        if hfov >= 180.0:
            raise GeometryError(f"geometry: camera hfov_deg must be below 180, got {hfov_deg!r}")
        f = 0.5 * width / math.tan(math.radians(0.5 * hfov))
        return cls(width, height, f, f, 0.5 * width, 0.5 * height)

    @classmethod
    def from_sensor(cls, width: int, height: int, focal_mm: float, sensor_width_mm: float,
                    sensor_height_mm: float | None = None) -> "Intrinsics":
        """Focal length from the lens focal length and the sensor size (pixels need not be square)."""
        focal = _finite("camera focal_mm", focal_mm, positive=True)
        sw = _finite("camera sensor_width_mm", sensor_width_mm, positive=True)
        sh = sw * height / width if sensor_height_mm is None else _finite(
            "camera sensor_height_mm", sensor_height_mm, positive=True)
        return cls(width, height, focal / sw * width, focal / sh * height, 0.5 * width, 0.5 * height)

    @property
    def hfov_deg(self) -> float:
        return math.degrees(2.0 * math.atan(0.5 * self.width / self.fl_x))

    @property
    def K(self) -> np.ndarray:
        return np.array([[self.fl_x, 0.0, self.cx], [0.0, self.fl_y, self.cy], [0.0, 0.0, 1.0]])

    @property
    def distortion(self) -> np.ndarray:
        """OpenCV order (k1, k2, p1, p2)."""
        return np.array([self.k1, self.k2, self.p1, self.p2])

    def scaled(self, width: int, height: int) -> "Intrinsics":
        """The same camera read out at another resolution (a binned or resized image)."""
        sx, sy = width / self.width, height / self.height
        return replace(self, width=width, height=height, fl_x=self.fl_x * sx, fl_y=self.fl_y * sy,
                       cx=self.cx * sx, cy=self.cy * sy)


@dataclass(frozen=True)
class Limits:
    """The rig's motion limits: the one type the protocol checks commands against, the planner
    keeps plans inside and estimates durations with, and `[geometry.limits]` configures.

    Angles in degrees (the firmware enforces its own; these keep plans inside them), speeds in
    degrees per second, the settle time in seconds; every default is the firmware's.
    `from_config` reads a rig config (get_config's ``config``).
    """

    arc_min: float = -95.0
    arc_max: float = 95.0
    table_min: float = 0.0  # MG90S servo: half a turn; arc -95..95 with it covers every azimuth
    table_max: float = 180.0
    arc_max_speed: float = 30.0  # deg/s
    arc_accel: float = 60.0  # deg/s^2
    table_max_speed: float = 60.0  # deg/s, the servo's slew-rate limit
    settle_time: float = 0.3  # s

    def __post_init__(self) -> None:
        for name in self.__dataclass_fields__:
            object.__setattr__(self, name, _finite(f"limits {name}", getattr(self, name)))
        if self.arc_min >= self.arc_max or self.table_min >= self.table_max:
            raise GeometryError(f"geometry: limits must be increasing ranges, got {self}")

    @classmethod
    def from_config(cls, config: Mapping[str, Any]) -> "Limits":
        """Limits from a rig config (get_config's ``config``); missing keys keep the defaults."""
        return cls(**{k: float(config[k]) for k in cls.__dataclass_fields__ if k in config})

    def angles(self) -> dict[str, float]:
        """The angle ranges alone, as `[geometry.limits]` and a dataset's geometry record them."""
        return {k: getattr(self, k) for k in ANGLE_LIMITS}

    def check(self, arc_deg: float, table_deg: float) -> None:
        if not self.arc_min <= arc_deg <= self.arc_max:
            raise GeometryError(f"arc {arc_deg:g} outside [{self.arc_min:g}, {self.arc_max:g}] degrees")
        if not self.table_min <= table_deg <= self.table_max:
            raise GeometryError(f"table {table_deg:g} outside [{self.table_min:g}, {self.table_max:g}] degrees")


# What `[geometry.limits]` may set: the speeds and the settle time come from the rig's own config.
ANGLE_LIMITS = ("arc_min", "arc_max", "table_min", "table_max")


@dataclass(frozen=True)
class RigGeometry:
    """Where the arc is and what the camera sees. Lengths in millimetres, angles in degrees.

    Every parameter a calibration can fit is here (the defaults are the ideal rig):

    * `arc_radius_mm`: pivot to camera centre.
    * `arc_centre_mm`: the point the camera looks at (the arc's pivot), in the world frame at
      table 0. The world origin is on the turntable axis, so its x/y is the table axis offset
      (an arc that is not centred on the turntable axis) and its z the pivot's height.
    * `arc_zero_deg`: the true arc angle at a reported arc of 0 (true = reported + zero).
    * `table_zero_deg`: the same for the turntable (the home mark's error).
    * `servo_gain`, `servo_curve_deg`: the turntable servo's response, as `arcscan rig calibrate`
      fits it: the true table angle is t (1 + gain) + curve sin(pi (t - min) / (max - min)) + the
      zero, for a reported t (`servo_angle`); both 0 on an ideal servo.
    * `arc_backlash_deg`, `servo_backlash_deg`: each axis's lost motion; the axis stops half of
      it short of the target in the direction it came from, so a pose knows it only with that
      direction (`camera_to_world`'s `approach`, `approach_directions`); >= 0, 0 on an ideal rig.
    * `camera`: the intrinsics; `limits`: the motion limits (not a calibration).
    * `calibration`: where the values came from when hostd's `[geometry] calibration = FILE`
      named a file (`path`, `sha256`, `rig`); not a parameter (not compared, not in `to_dict`).
    """

    arc_radius_mm: float = 600.0
    arc_centre_mm: tuple[float, float, float] = (0.0, 0.0, 15.0)
    camera: Intrinsics = field(default_factory=Intrinsics)
    limits: Limits = field(default_factory=Limits)
    arc_zero_deg: float = 0.0
    table_zero_deg: float = 0.0
    servo_gain: float = 0.0
    servo_curve_deg: float = 0.0
    arc_backlash_deg: float = 0.0
    servo_backlash_deg: float = 0.0
    calibration: Mapping[str, Any] | None = field(default=None, compare=False, repr=False)

    def __post_init__(self) -> None:
        c = tuple(self.arc_centre_mm)
        if len(c) != 3:
            raise GeometryError(f"geometry: arc_centre_mm must be [x, y, z], got {self.arc_centre_mm!r}")
        object.__setattr__(self, "arc_centre_mm", tuple(_finite("arc_centre_mm", v) for v in c))
        object.__setattr__(self, "arc_radius_mm", _finite("arc_radius_mm", self.arc_radius_mm, positive=True))
        for name in ("arc_zero_deg", "table_zero_deg", "servo_gain", "servo_curve_deg", *_BACKLASH_KEYS):
            object.__setattr__(self, name, _finite(name, getattr(self, name)))
        for name in _BACKLASH_KEYS:
            if getattr(self, name) < 0:
                raise GeometryError(f"geometry: {name} is lost motion and must be >= 0, got {getattr(self, name)!r}")
        if not -0.5 < self.servo_gain < 0.5:
            raise GeometryError(f"geometry: servo_gain is a fraction and must be within (-0.5, 0.5), got {self.servo_gain!r}")
        # The response must keep rising across the travel, or a table angle has two readings.
        span = self.limits.table_max - self.limits.table_min
        if abs(self.servo_curve_deg) * math.pi / span >= 1.0 + self.servo_gain:
            raise GeometryError(f"geometry: servo_curve_deg {self.servo_curve_deg!r} folds the servo's response over "
                                f"a {span:g}-degree travel (it must stay below {(1 + self.servo_gain) * span / math.pi:.3g})")

    def servo_angle(self, table_deg: float) -> float:
        """The table angle the servo really turns to (zero not added) for a reported `table_deg`."""
        if not (self.servo_gain or self.servo_curve_deg):
            return table_deg
        lim = self.limits
        return table_deg * (1.0 + self.servo_gain) + self.servo_curve_deg * math.sin(
            math.pi * (table_deg - lim.table_min) / (lim.table_max - lim.table_min))

    def servo_reported(self, angle_deg: float) -> float:
        """The inverse of `servo_angle` (Newton; the response is monotonic by construction)."""
        if not (self.servo_gain or self.servo_curve_deg):
            return angle_deg
        lim = self.limits
        k = math.pi / (lim.table_max - lim.table_min)
        t = angle_deg / (1.0 + self.servo_gain)
        for _ in range(50):
            step = (self.servo_angle(t) - angle_deg) / (
                1.0 + self.servo_gain + self.servo_curve_deg * k * math.cos(k * (t - lim.table_min)))
            t -= step
            if abs(step) < 1e-12:
                break
        return t

    @property
    def arc_centre_m(self) -> np.ndarray:
        return np.asarray(self.arc_centre_mm, dtype=np.float64) / MM_PER_M

    def to_dict(self) -> dict[str, Any]:
        """Plain values for a dataset's metadata or a TOML file ([geometry] section)."""
        d = asdict(self)
        d.pop("calibration")
        d["arc_centre_mm"] = list(self.arc_centre_mm)
        d["limits"] = self.limits.angles()
        return d

    @classmethod
    def from_dict(cls, table: Mapping[str, Any]) -> "RigGeometry":
        """From a `[geometry]` table; every key is optional and unknown keys are refused.

        The camera is given by one of: `hfov_deg` (default 30), `focal_mm` + `sensor_width_mm`
        (+ `sensor_height_mm`), or a calibration `fl_x`, `fl_y`, `cx`, `cy` (+ `k1 k2 p1 p2`).
        `calibration = FILE` alone instead: the `[geometry]` of a file `arcscan rig calibrate`
        wrote (`load_calibration`), with where it came from in `calibration`.
        """
        table = dict(table)
        if "calibration" in table:
            others = sorted(set(table) - {"calibration"})
            if others:
                raise GeometryError(f"geometry: calibration names a file whose [geometry] is the whole geometry; "
                                    f"remove {others[0]!r} (or edit the file) rather than giving both")
            return load_calibration(table["calibration"])
        known = {"arc_radius_mm", "arc_centre_mm", "arc_zero_deg", "table_zero_deg", "servo_gain", "servo_curve_deg",
                 *_BACKLASH_KEYS, "camera", "limits"}
        _refuse_unknown("geometry", table, known)
        camera = _camera_from_dict(dict(table.get("camera", {})))
        lim_t = dict(table.get("limits", {}))
        _refuse_unknown("geometry.limits", lim_t, set(ANGLE_LIMITS))
        kwargs: dict[str, Any] = {"camera": camera, "limits": Limits(**lim_t)}
        if "arc_radius_mm" in table:
            kwargs["arc_radius_mm"] = table["arc_radius_mm"]
        if "arc_centre_mm" in table:
            kwargs["arc_centre_mm"] = tuple(table["arc_centre_mm"])
        for name in ("arc_zero_deg", "table_zero_deg", "servo_gain", "servo_curve_deg", *_BACKLASH_KEYS):
            if name in table:
                kwargs[name] = table[name]
        return cls(**kwargs)


_BACKLASH_KEYS = ("arc_backlash_deg", "servo_backlash_deg")


def _refuse_unknown(where: str, table: Mapping[str, Any], known: set[str]) -> None:
    unknown = sorted(set(table) - known)
    if unknown:
        raise GeometryError(f"{where}: unknown key {unknown[0]!r} (known: {', '.join(sorted(known))})")


def _camera_from_dict(cam: dict[str, Any]) -> Intrinsics:
    calib = ("fl_x", "fl_y", "cx", "cy", "k1", "k2", "p1", "p2")
    _refuse_unknown("geometry.camera", cam, {"width", "height", "hfov_deg", "focal_mm", "sensor_width_mm",
                                             "sensor_height_mm", *calib})
    width, height = cam.pop("width", 640), cam.pop("height", 480)
    if not isinstance(width, int) or not isinstance(height, int):
        raise GeometryError(f"geometry.camera: width and height must be integers, got {width!r}x{height!r}")
    if "fl_x" in cam:
        if "hfov_deg" in cam or "focal_mm" in cam:
            raise GeometryError("geometry.camera: give a calibration (fl_x...) or hfov_deg or focal_mm, not several")
        return Intrinsics(width, height, cam["fl_x"], cam.get("fl_y", cam["fl_x"]), cam.get("cx", 0.5 * width),
                          cam.get("cy", 0.5 * height), *(cam.get(k, 0.0) for k in ("k1", "k2", "p1", "p2")))
    stray = sorted(set(cam) & set(calib))
    if stray:
        raise GeometryError(f"geometry.camera: {stray[0]!r} needs fl_x (a full calibration)")
    if "focal_mm" in cam:
        if "hfov_deg" in cam:
            raise GeometryError("geometry.camera: give hfov_deg or focal_mm + sensor_width_mm, not both")
        if "sensor_width_mm" not in cam:
            raise GeometryError("geometry.camera: focal_mm needs sensor_width_mm")
        return Intrinsics.from_sensor(width, height, cam["focal_mm"], cam["sensor_width_mm"],
                                      cam.get("sensor_height_mm"))
    return Intrinsics.from_fov(width, height, cam.get("hfov_deg", 30.0))


def load_geometry(path: Path | str | None = None, section: str = "geometry") -> RigGeometry:
    """The `[geometry]` section of a TOML file; the defaults when `path` is None or it has none."""
    if path is None:
        return RigGeometry()
    path = Path(path)
    try:
        data = tomllib.loads(path.read_text())
    except FileNotFoundError:
        raise GeometryError(f"{path}: geometry config file is missing") from None
    except tomllib.TOMLDecodeError as exc:
        raise GeometryError(f"{path}: not valid TOML ({exc})") from None
    try:
        return RigGeometry.from_dict(data.get(section, {}))
    except GeometryError as exc:
        raise GeometryError(f"{path}: {exc}") from None


def load_calibration(path: Path | str) -> RigGeometry:
    """The geometry of a calibration file (what `arcscan rig calibrate` writes: `[geometry]` and
    a `[calibration]` record naming the `rig` it calibrates and the `base_geometry` the rig was
    built to), with `calibration` set to its path, sha256, rig id and base. Every problem names
    the file and the field."""
    import hashlib

    if not isinstance(path, (str, Path)) or not str(path):
        raise GeometryError(f"geometry.calibration must be the path of a calibration file, got {path!r}")
    path = Path(path).expanduser()
    try:
        raw = path.read_bytes()
    except FileNotFoundError:
        raise GeometryError(f"geometry.calibration: {path}: calibration file is missing") from None
    except OSError as exc:
        raise GeometryError(f"geometry.calibration: {path}: cannot read it ({exc.strerror})") from None
    try:
        data = tomllib.loads(raw.decode("utf-8"))
    except (UnicodeDecodeError, tomllib.TOMLDecodeError) as exc:
        raise GeometryError(f"geometry.calibration: {path}: corrupt, not valid TOML ({exc})") from None
    for section in ("geometry", "calibration"):
        if not isinstance(data.get(section), dict):
            raise GeometryError(f"geometry.calibration: {path}: no [{section}] table (not a file arcscan rig "
                                f"calibrate wrote)")
    rig = data["calibration"].get("rig")
    if not isinstance(rig, str) or not rig:
        raise GeometryError(f"geometry.calibration: {path}: [calibration] rig is missing (the rig id it calibrates; "
                            f"arcscan rig calibrate --rig ID writes it)")
    if "calibration" in data["geometry"]:
        raise GeometryError(f"geometry.calibration: {path}: [geometry] calibration: a calibration file cannot "
                            f"name another one")
    try:
        geometry = RigGeometry.from_dict(data["geometry"])
    except GeometryError as exc:
        raise GeometryError(f"geometry.calibration: {path}: [geometry] {str(exc).removeprefix('geometry: ')}") from None
    record: dict[str, Any] = {"path": str(path.resolve()), "sha256": hashlib.sha256(raw).hexdigest(), "rig": rig}
    base = data["calibration"].get("base_geometry")
    if base is not None:
        try:
            RigGeometry.from_dict(base)
        except (GeometryError, TypeError, ValueError) as exc:
            raise GeometryError(f"geometry.calibration: {path}: [calibration.base_geometry] "
                                f"{str(exc).removeprefix('geometry: ')}") from None
        record["base"] = base
    return replace(geometry, calibration=record)


_IDEAL = RigGeometry()


def rot_x(deg: float) -> np.ndarray:
    c, s = math.cos(math.radians(deg)), math.sin(math.radians(deg))
    return np.array([[1.0, 0.0, 0.0], [0.0, c, -s], [0.0, s, c]])


def rot_z(deg: float) -> np.ndarray:
    c, s = math.cos(math.radians(deg)), math.sin(math.radians(deg))
    return np.array([[c, -s, 0.0], [s, c, 0.0], [0.0, 0.0, 1.0]])


def arc_direction(arc_deg: float, table_deg: float, geometry: RigGeometry | None = None) -> tuple[float, float, float]:
    """Unit vector from the arc's pivot to the camera centre in the world (object) frame.

    The one statement of the sign convention (ARCHITECTURE.md): arc 0 is straight above, positive
    arc toward the front (-y); a table turn by phi turns the camera by -phi about z. Pure
    arithmetic on floats, so the planner can call it for every candidate of a large plan.
    """
    g = geometry or _IDEAL
    a = math.radians(arc_deg + g.arc_zero_deg)
    t = math.radians(g.servo_angle(table_deg) + g.table_zero_deg)
    # Rz(-t) @ Rx(a) @ (0, 0, 1)
    return (-math.sin(a) * math.sin(t), -math.sin(a) * math.cos(t), math.cos(a))


def backlash_shift(geometry: RigGeometry, approach: tuple[float, float] | None) -> tuple[float, float]:
    """(arc, table) degrees each axis stops short by when it came from `approach` (+1 up, -1
    down, per axis): half its lost motion against the direction moved; (0, 0) without `approach`."""
    if approach is None:
        return 0.0, 0.0
    return -0.5 * geometry.arc_backlash_deg * approach[0], -0.5 * geometry.servo_backlash_deg * approach[1]


class Approach:
    """The direction (+1 / -1 per axis) the rig's (arc, table) stops are approached from, called
    with each stop in the order the rig visits them: an axis that does not move keeps the
    direction it last moved in, and the first stop counts as approached upward. One rule for the
    simulated rig (`TrueRig`) and the poses a dataset records (`approach_directions`)."""

    def __init__(self) -> None:
        self._last: list[float | None] = [None, None]
        self._direction = [1.0, 1.0]

    def __call__(self, arc_deg: float, table_deg: float) -> tuple[float, float]:
        for axis, value in ((0, float(arc_deg)), (1, float(table_deg))):
            last = self._last[axis]
            if last is not None and abs(value - last) > 1e-9:
                self._direction[axis] = 1.0 if value > last else -1.0
            self._last[axis] = value
        return self._direction[0], self._direction[1]


def approach_directions(angles: list[tuple[float, float]]) -> list[tuple[float, float]]:
    """The direction (+1 / -1 per axis) each of the rig's (arc, table) stops was approached from,
    visited in this order (`Approach`)."""
    approach = Approach()
    return [approach(arc, table) for arc, table in angles]


def camera_to_world(arc_deg: float, table_deg: float, geometry: RigGeometry | None = None,
                    check_limits: bool = True, approach: tuple[float, float] | None = None) -> np.ndarray:
    """4x4 camera-to-world (OpenGL camera, metres) with the rig at (arc, table) degrees.

    `approach` (each axis's direction of arrival, `approach_directions`) applies the geometry's
    backlash; without it the pose is the one of an axis without lost motion.

    The limits apply to the angles given (the rig's); the pose to the true angles (plus the
    zeros). At table 0 the camera sits at arc_centre + Rx(arc) @ (0, 0, R), axes Rx(arc); the
    turntable turn is applied as the inverse rotation of the camera about the world z axis, so
    the camera centre is Rz(-table) @ arc_centre + R * arc_direction(arc, table).
    """
    g = geometry or _IDEAL
    arc, table = _finite("arc", arc_deg), _finite("table", table_deg)
    if check_limits:
        g.limits.check(arc, table)
    lash_arc, lash_table = backlash_shift(g, approach)
    r_arc = rot_x(arc + lash_arc + g.arc_zero_deg)
    centre = g.arc_centre_m
    position = centre + r_arc @ np.array([0.0, 0.0, g.arc_radius_mm / MM_PER_M])
    r_table = rot_z(-(g.servo_angle(table) + lash_table + g.table_zero_deg))
    c2w = np.eye(4)
    c2w[:3, :3] = r_table @ r_arc
    c2w[:3, 3] = r_table @ position
    return c2w


def view_direction(c2w: np.ndarray) -> np.ndarray:
    """Unit vector the camera looks along (world frame): minus its z axis."""
    return -np.asarray(c2w)[:3, 2]


def reach(azimuth_deg: float, polar_deg: float, limits: Limits) -> tuple[float, float] | None:
    """The (arc, table) of an ideal rig (zeros 0) with the camera at world azimuth `azimuth_deg`
    (CCW from +x) and `polar_deg` from vertical inside `limits`, or None when out of reach.

    The inverse of `arc_direction`: a camera at +arc sits at azimuth -90 - table, at -arc at
    +90 - table, so with the turntable's half turn the front (arc > 0) or the back (arc < 0) of
    the arc reaches any azimuth; the front is tried first.
    """
    for arc, base in ((polar_deg, -90.0), (-polar_deg, 90.0)):
        table = (base - azimuth_deg) % 360.0
        for cand in (table, table - 360.0, table + 360.0):
            if limits.arc_min - 1e-9 <= arc <= limits.arc_max + 1e-9 \
                    and limits.table_min - 1e-9 <= cand <= limits.table_max + 1e-9:
                return arc, min(max(cand, limits.table_min), limits.table_max)
    return None


def rig_angles_for_view(azimuth_deg: float, polar_deg: float, geometry: RigGeometry | None = None) -> tuple[float, float]:
    """(arc, table) that put the camera at `polar_deg` from vertical and world azimuth `azimuth_deg`.

    Azimuth is measured CCW from +x in the world (object) frame; `reach` picks the side of the
    arc, and the geometry's zeros are taken off (the angles returned are the rig's). Raises
    GeometryError when no pose inside the limits reaches the view.
    """
    g = geometry or _IDEAL
    polar = _finite("polar", polar_deg)
    az = _finite("azimuth", azimuth_deg)
    lim = g.limits
    shifted = replace(lim, arc_min=lim.arc_min + g.arc_zero_deg, arc_max=lim.arc_max + g.arc_zero_deg,
                      table_min=g.servo_angle(lim.table_min) + g.table_zero_deg,
                      table_max=g.servo_angle(lim.table_max) + g.table_zero_deg)
    found = reach(az, polar, shifted)
    if found is None:
        raise GeometryError(f"no (arc, table) inside the limits reaches azimuth {az:g}, polar {polar:g} degrees")
    table = g.servo_reported(found[1] - g.table_zero_deg)
    return found[0] - g.arc_zero_deg, min(max(table, lim.table_min), lim.table_max)


# ---------------------------------------------------------------------------------------------
# The imperfect rig: how a real rig differs from its configured geometry (a simulated rig's truth)
# ---------------------------------------------------------------------------------------------

_ERROR_KEYS = {
    "": ("arc_radius_mm", "arc_centre_mm", "table_axis_mm", "arc_zero_deg", "table_zero_deg", "arc_backlash_deg"),
    "servo": ("gain", "curve_deg", "backlash_deg"),
    "camera": ("focal_error", "cx_px", "cy_px", "k1", "k2", "p1", "p2"),
}


@dataclass(frozen=True)
class RigErrors:
    """What the rig really is, as differences from its configured (believed) geometry; lengths in
    mm, angles in degrees. A `[true_geometry]` table of a TOML file sets them (every key optional,
    0 = as configured):

    * `arc_radius_mm`: true radius minus the configured one.
    * `arc_centre_mm`: [x, y, z] of the arc's true pivot minus the configured pivot.
    * `table_axis_mm`: [x, y] of the turntable's true axis against where the config puts it
      (world frame at table 0). The world origin is on the true axis, so it moves the arc centre
      by the opposite amount: physically one parameter with `arc_centre_mm`'s x/y.
    * `arc_zero_deg`, `table_zero_deg`: added to the configured zeros (endstop, servo horn).
    * `arc_backlash_deg`: the arc's lost motion; the arc stops half of it short of the target in
      the direction it last moved.
    * `[servo]` the turntable servo's response: `gain` (fractional travel error: 0.03 turns 180
      commanded degrees into 185.4), `curve_deg` (a bow across the travel: + curve_deg *
      sin(pi * (t - min) / (max - min))), `backlash_deg` (as the arc's).
    * `[camera]` the lens: `focal_error` (fractional: fl_x and fl_y times 1 + it), `cx_px`,
      `cy_px` (principal point shift in pixels at the configured size), `k1 k2 p1 p2` (OpenCV
      distortion, added to the configured).
    """

    arc_radius_mm: float = 0.0
    arc_centre_mm: tuple[float, float, float] = (0.0, 0.0, 0.0)
    table_axis_mm: tuple[float, float] = (0.0, 0.0)
    arc_zero_deg: float = 0.0
    table_zero_deg: float = 0.0
    arc_backlash_deg: float = 0.0
    servo_gain: float = 0.0
    servo_curve_deg: float = 0.0
    servo_backlash_deg: float = 0.0
    focal_error: float = 0.0
    cx_px: float = 0.0
    cy_px: float = 0.0
    k1: float = 0.0
    k2: float = 0.0
    p1: float = 0.0
    p2: float = 0.0

    def __post_init__(self) -> None:
        for name in self.__dataclass_fields__:  # float(True) is 1.0: a TOML `true` is a typo, not 1
            value = getattr(self, name)
            if isinstance(value, bool) or (isinstance(value, (list, tuple)) and any(isinstance(v, bool) for v in value)):
                raise GeometryError(f"true_geometry.{_error_key(name)} must be a number, got {value!r}")
        for name, size in (("arc_centre_mm", 3), ("table_axis_mm", 2)):
            where = f"true_geometry.{name}"
            value = getattr(self, name)
            if isinstance(value, (str, bytes)) or not hasattr(value, "__len__") or len(value) != size:
                raise GeometryError(f"{where} must be a list of {size} numbers, got {value!r}")
            object.__setattr__(self, name, tuple(_finite(where, v) for v in value))
        for name in self.__dataclass_fields__:
            if name in ("arc_centre_mm", "table_axis_mm"):
                continue
            object.__setattr__(self, name, _finite(f"true_geometry.{_error_key(name)}", getattr(self, name)))
        for name in ("arc_backlash_deg", "servo_backlash_deg"):
            if getattr(self, name) < 0:
                raise GeometryError(f"true_geometry.{_error_key(name)} must be >= 0, got {getattr(self, name)!r}")
        for name in ("servo_gain", "focal_error"):
            if not -0.5 < getattr(self, name) < 0.5:
                raise GeometryError(f"true_geometry.{_error_key(name)} is a fraction and must be within "
                                    f"(-0.5, 0.5), got {getattr(self, name)!r}")

    @classmethod
    def from_dict(cls, table: Mapping[str, Any]) -> "RigErrors":
        """From a `[true_geometry]` table; unknown keys are refused, naming the key."""
        table = dict(table)
        _refuse_unknown("true_geometry", table, {*_ERROR_KEYS[""], "servo", "camera"})
        kwargs: dict[str, Any] = {k: table[k] for k in _ERROR_KEYS[""] if k in table}
        for sub, prefix in (("servo", "servo_"), ("camera", "")):
            inner = table.get(sub, {})
            if not isinstance(inner, Mapping):
                raise GeometryError(f"true_geometry.{sub} must be a table [true_geometry.{sub}], got {inner!r}")
            _refuse_unknown(f"true_geometry.{sub}", inner, set(_ERROR_KEYS[sub]))
            kwargs.update({prefix + k: v for k, v in inner.items()})
        return cls(**kwargs)

    def to_dict(self) -> dict[str, Any]:
        """The `[true_geometry]` table that `from_dict` reads back to equal errors."""
        out: dict[str, Any] = {k: (list(v) if isinstance(v, tuple) else v)
                               for k, v in ((k, getattr(self, k)) for k in _ERROR_KEYS[""])}
        out["servo"] = {k: getattr(self, "servo_" + k) for k in _ERROR_KEYS["servo"]}
        out["camera"] = {k: getattr(self, k) for k in _ERROR_KEYS["camera"]}
        return out

    def apply(self, believed: RigGeometry) -> RigGeometry:
        """The true geometry (radius, pivot, zeros, intrinsics) of a rig configured as `believed`;
        the servo and backlash are angle effects, which `TrueRig` applies."""
        cam = believed.camera
        f = 1.0 + self.focal_error
        camera = replace(cam, fl_x=cam.fl_x * f, fl_y=cam.fl_y * f, cx=cam.cx + self.cx_px, cy=cam.cy + self.cy_px,
                         k1=cam.k1 + self.k1, k2=cam.k2 + self.k2, p1=cam.p1 + self.p1, p2=cam.p2 + self.p2)
        centre = tuple(c + d - a for c, d, a in zip(believed.arc_centre_mm, self.arc_centre_mm,
                                                     (*self.table_axis_mm, 0.0)))
        return replace(believed, arc_radius_mm=believed.arc_radius_mm + self.arc_radius_mm, arc_centre_mm=centre,
                       arc_zero_deg=believed.arc_zero_deg + self.arc_zero_deg,
                       table_zero_deg=believed.table_zero_deg + self.table_zero_deg, camera=camera)


def _error_key(field_name: str) -> str:
    """The `[true_geometry]` key of a RigErrors field (servo_gain -> servo.gain)."""
    if field_name.startswith("servo_"):
        return "servo." + field_name[len("servo_"):]
    if field_name in _ERROR_KEYS["camera"]:
        return "camera." + field_name
    return field_name


def load_rig_errors(path: Path | str) -> RigErrors:
    """The `[true_geometry]` table of a TOML file (ERROR_SETS names the files in the repo);
    every problem names the file and the key."""
    path = Path(ERROR_SETS.get(str(path), path))
    try:
        data = tomllib.loads(path.read_text())
    except FileNotFoundError:
        raise GeometryError(f"{path}: true geometry file is missing (or give one of: "
                            f"{', '.join(sorted(ERROR_SETS))})") from None
    except tomllib.TOMLDecodeError as exc:
        raise GeometryError(f"{path}: not valid TOML ({exc})") from None
    if "true_geometry" not in data:
        raise GeometryError(f"{path}: no [true_geometry] table (the errors of the simulated rig)")
    try:
        return RigErrors.from_dict(data["true_geometry"])
    except (GeometryError, TypeError) as exc:
        raise GeometryError(f"{path}: {exc}") from None


# Error sets kept in the repo, by name: `--true-geometry hobby` is the default hobby-rig set.
ERROR_SETS = {"hobby": Path(__file__).parent / "simworld" / "hobby_rig_errors.toml"}


class TrueRig:
    """A simulated imperfect rig: where its camera really is when the rig reports (arc, table).

    The rig reports what it commanded (its stepper counts and servo pulses), never where it
    got to, so the errors show only in the images. Backlash depends on the direction each axis
    last moved, so `pose` must see the rig's reported angles in the order it visits them (the
    first move counts as upward). Not thread-safe: one camera, one TrueRig.
    """

    def __init__(self, believed: RigGeometry, errors: RigErrors) -> None:
        self.believed = believed
        self.errors = errors
        # The errors are against the geometry the rig was built to. A believed geometry from a
        # calibration file names that one (its `base`), so calibrating changes what the rig is
        # believed to be, never what it is.
        base = (believed.calibration or {}).get("base")
        self.geometry = errors.apply(believed if not base else RigGeometry.from_dict(base))
        self._approach = Approach()

    def angles(self, arc_deg: float, table_deg: float) -> tuple[float, float]:
        """The angles the true geometry's kinematics take (its zeros not yet added) for the
        reported (arc, table): the servo's response and each axis's backlash applied."""
        e, lim = self.errors, self.believed.limits
        up_arc, up_table = self._approach(arc_deg, table_deg)
        arc = arc_deg - 0.5 * e.arc_backlash_deg * up_arc
        span = lim.table_max - lim.table_min
        table = table_deg * (1.0 + e.servo_gain) \
            + e.servo_curve_deg * math.sin(math.pi * (table_deg - lim.table_min) / span) \
            - 0.5 * e.servo_backlash_deg * up_table
        return arc, table

    def pose(self, arc_deg: float, table_deg: float) -> tuple[np.ndarray, dict[str, float]]:
        """(true camera-to-world, the true angles: `arc` from vertical and `table` from the true
        home, zeros included) with the rig at the reported (arc, table)."""
        arc, table = self.angles(arc_deg, table_deg)
        c2w = camera_to_world(arc, table, self.geometry, check_limits=False)
        return c2w, {"arc": arc + self.geometry.arc_zero_deg, "table": table + self.geometry.table_zero_deg}

    def record(self) -> dict[str, Any]:
        """What a dataset's truth file records of the rig: the errors and the true geometry."""
        return {"errors": self.errors.to_dict(), "true_geometry": self.geometry.to_dict()}
