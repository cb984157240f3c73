"""hostd's configuration: a TOML file with defaults that work on a bare machine, and the data dir.

It only reads and checks settings; it never starts anything, and it never writes the config file.

Defaults (ARCHITECTURE.md): broker ``embedded`` (hostd starts a private mosquitto on loopback),
rig ``sim`` (hostd starts rig-sim), camera ``sim`` (renders the simulated gear).
"""

from __future__ import annotations

import ipaddress
import json
import logging
import os
import re
import tomllib
from dataclasses import asdict, dataclass, field, fields, is_dataclass
from pathlib import Path
from typing import Any

from hostd.errors import HostdError

_log = logging.getLogger("hostd")

RUNTIME_FILE = "hostd.json"
# What `radiance mesh` writes and the grid sizes it takes; a job's mesh settings are checked
# against these at the request.
MESH_FORMATS = ("stl", "ply", "glb")
MESH_RESOLUTIONS = (8, 1024)
# What a poses stage may fit of the camera (hostd.poses_refine.INTRINSICS; here, so that reading a
# config imports no refinement).
POSES_INTRINSICS = ("focal", "principal", "principal-from-rig")
CONFIG_FILE = "hostd.toml"
_RIG_ID_RE = re.compile(r"[a-z0-9-]{1,32}")
# The job API's topic names under its root: no hostd id may be one, or a client of the root
# without an id would read another hostd's topics as its own (`job/+` would match `job/cmd`).
API_TOPIC_NAMES = ("cmd", "ack", "progress", "job", "status")


def hostd_id_problem(value: object) -> str | None:
    """What is wrong with a hostd id (the rig id's rule: 1-32 chars of [a-z0-9-], and not one of
    the job API's topic names); None for a good one."""
    if not isinstance(value, str) or not _RIG_ID_RE.fullmatch(value):
        return f"{value!r} must be 1-32 chars of [a-z0-9-]"
    if value in API_TOPIC_NAMES:
        return f"{value!r} is one of the job API's topic names ({', '.join(API_TOPIC_NAMES)})"
    return None


class ConfigError(HostdError):
    """A config file or value that cannot be used; the message names the key and the problem."""


def default_data_dir() -> Path:
    """``$XDG_DATA_HOME/arcscan`` (``~/.local/share/arcscan`` when unset)."""
    base = os.environ.get("XDG_DATA_HOME") or str(Path.home() / ".local" / "share")
    return Path(base) / "arcscan"


def default_config_path() -> Path:
    base = os.environ.get("XDG_CONFIG_HOME") or str(Path.home() / ".config")
    return Path(base) / "arcscan" / CONFIG_FILE


@dataclass
class BrokerConfig:
    """``url = "embedded"`` or ``"host:port"`` of a broker someone else runs."""

    url: str = "embedded"
    username: str | None = None
    # Kept out of the config file itself: a file holding only the password (mode 0600).
    password_file: str | None = None
    # PEM file of the CA (or the self-signed certificate) of a TLS listener: set, hostd and
    # the CLI speak TLS to the broker and check its certificate; unset, plain MQTT.
    tls_ca: str | None = None
    keepalive: int = 10
    # Embedded broker only: fixed port (0 = a free one at every start).
    port: int = 0

    @property
    def embedded(self) -> bool:
        return self.url == "embedded"

    def host_port(self) -> tuple[str, int]:
        return parse_host_port(self.url)

    def password(self) -> str | None:
        if not self.password_file:
            return None
        path = Path(self.password_file).expanduser()
        try:
            mode = path.stat().st_mode
            text = path.read_text().strip()
        except OSError as exc:
            raise ConfigError(f"broker.password_file {path}: {exc.strerror}") from None
        if mode & 0o077:
            _log.warning("password file %s can be read by other users (mode %o); "
                         "`chmod 600 %s`", path, mode & 0o777, path)
        return text


@dataclass
class RigConfig:
    """``kind = "sim"`` makes hostd start rig-sim itself; ``"mqtt"`` talks to a rig on the broker."""

    kind: str = "sim"
    id: str = "sim"
    sim_binary: str = ""  # empty: build/firmware/sim/rig-sim in the repo, then PATH
    time_scale: float = 1.0
    sim_config: str = ""
    # rig-sim's own login on a locked broker (`broker init`'s user for this rig, never hostd's:
    # the ACL lets only the rig write its topics); its TLS is broker.tls_ca.
    sim_username: str = ""
    sim_password_file: str = ""
    ack_timeout: float = 1.0  # seconds before a command is resent with the same id
    retries: int = 5
    move_timeout: float = 120.0  # seconds (real time) for a move to report `arrived`
    home_timeout: float = 120.0
    offline_wait: float = 600.0  # how long a scan waits for an offline rig before failing


@dataclass
class CameraRetry:
    """How a grab that gave no frame (a USB hiccup, a cable pulled) is retried where the rig
    stands, ``[camera.retry]``: `tries` grabs in all, the first wait `first_wait` s, each next one
    `factor` times longer, at most `max_wait`. The defaults give a USB camera ~3 s to come back
    (each try after a failed read opens the device again), well under what a person checking the
    cable would take; then the capture stage fails naming the camera."""

    tries: int = 5
    first_wait: float = 0.1
    factor: float = 3.0
    max_wait: float = 2.0

    def __post_init__(self) -> None:
        problem = self.problem()
        if problem:
            raise ValueError(f"camera retry needs {problem}")

    def problem(self) -> str | None:
        """What is wrong with these values, naming the key ("tries 0 must be 1-100"), or None."""
        if isinstance(self.tries, bool) or not isinstance(self.tries, int) or not 1 <= self.tries <= 100:
            return f"tries {self.tries!r} must be an integer 1-100"
        for key, low in (("first_wait", 0.0), ("factor", 1.0), ("max_wait", 0.0)):
            value = getattr(self, key)
            if isinstance(value, bool) or not isinstance(value, (int, float)) or not low <= value <= 3600:
                return f"{key} {value!r} must be a number {low:g}-3600"
        return None

    def waits(self) -> list[float]:
        """The seconds slept before each try after the first."""
        return [min(self.max_wait, self.first_wait * self.factor ** k) for k in range(self.tries - 1)]


@dataclass
class CameraConfig:
    """``kind = "sim"`` renders the simulated world; ``"usb"`` reads a V4L2 camera; ``retry``:
    how a grab that gave no frame is retried (CameraRetry)."""

    kind: str = "sim"
    width: int = 640
    height: int = 480
    device: str = "0"  # V4L2 index or /dev/videoN
    warmup_frames: int = 5
    drain_frames: int = 4
    exposure: float | None = None  # None: leave auto exposure; a number locks it
    seed: int = 0
    object: str = "gear"  # the simulated object (hostd.simworld.catalogue names them)
    noise: bool = True
    retry: CameraRetry = field(default_factory=CameraRetry)


@dataclass
class SimConfig:
    """The simulated rig: ``true_geometry`` (an error-set name such as ``"hobby"`` or a TOML
    file with a ``[true_geometry]`` table, hostd.geometry.RigErrors) makes the sim camera see an
    imperfect rig; scans then keep its truth in transforms_true.json. Empty: a perfect rig.
    ``camera_fault_file``: while that file exists the sim camera's reads fail as a USB camera's
    do with its cable pulled (``unplugged``) or hiccuping (``glitch N``: the next N reads)."""

    true_geometry: str = ""
    camera_fault_file: str = ""


@dataclass
class HostdConfig:
    """``[hostd] id``: where this hostd's job API lives, ``arcscan/v1/hostd/<id>/...``, so that
    several hostds share one broker; empty: the single root ``arcscan/v1/hostd/...``."""

    id: str = ""


@dataclass
class ScanConfig:
    arc_step: float = 30.0
    table_step: float = 30.0
    holdout: int = 0


@dataclass
class PipelineConfig:
    """What a job does after its capture: train, evaluate and export (each a `python -m radiance`
    child process). A request's ``train`` object overrides model, minutes/steps, downscale, set."""

    train: bool = True  # a start request without "train" trains too
    model: str = "fast"
    minutes: float = 3.0
    downscale: int = 4
    evaluate: bool = True
    eval_views: int = 2  # held-out views `radiance eval` scores (0: all of them)
    export: bool = True
    max_trainings: int = 1  # CPU stages (train, evaluate, export) running at once
    threads: int = 0  # torch threads of each child (0: all cores)
    nice: int = 10  # the children's niceness: a capture alongside keeps the CPU it needs
    checkpoint_every: float = 60.0  # seconds between training checkpoints (what a kill -9 loses)
    python: str = ""  # interpreter for the children (empty: the one running hostd)
    # Extra `radiance export` options, e.g. ["--fit-iterations", "300"] (small fits for tests).
    export_args: list[str] = field(default_factory=list)
    mesh: bool = False  # after the export, the object as a mesh (`radiance mesh`): RUN/mesh/part.<format>
    mesh_format: str = "stl"  # stl, ply (millimetres) or glb (metres)
    mesh_resolution: int = 256  # grid points along the object box's longest side
    mesh_threshold: float = 0.0  # surface density, 1 / world unit (0: radiance's default)
    # Poses the training uses: "rig" (the kinematic ones) or a `poses` stage before it that refines
    # them ("rig+colmap", "colmap"; arcscan poses refine); a refused refinement keeps the rig's.
    poses: str = "rig"
    # What the poses stage fits of the camera (arcscan poses refine --intrinsics): "focal",
    # "principal" (the principal point too), or "principal-from-rig" (the default: the focal
    # length, and the principal point from the rig's model fitted to the refined poses); rig+colmap
    # only. A job record without the key was written when "focal" was the default and reads so.
    poses_intrinsics: str = "principal-from-rig"


# onnxruntime intra-op threads a preview session may have (config key and web.preview alike).
PREVIEW_THREADS = (1, 64)


@dataclass
class HttpConfig:
    """The web page (hostd.web): ``listen = "host:port"``, ``""`` for none. Any address but
    loopback needs ``token_file`` (a file holding only the token, mode 0600)."""

    listen: str = "127.0.0.1:8080"
    token_file: str | None = None
    # onnxruntime threads of the preview's session (never spinning): on a loaded 2-core host
    # 2 take the same CPU a frame as 1 and less wall time (README, Web page).
    preview_threads: int = 2

    @property
    def enabled(self) -> bool:
        return bool(self.listen) and self.listen != "off"

    def host_port(self) -> tuple[str, int]:
        host, port = parse_host_port(self.listen, default_port=8080, what="http.listen", zero=True)
        return host.strip("[]"), port

    def token(self) -> str | None:
        if not self.token_file:
            return None
        path = Path(self.token_file).expanduser()
        try:
            mode = path.stat().st_mode
            text = path.read_text().strip()
        except OSError as exc:
            raise ConfigError(f"http.token_file {path}: {exc.strerror}") from None
        if not text:
            raise ConfigError(f"http.token_file {path} is empty; put the token in it")
        if mode & 0o077:
            _log.warning("token file %s can be read by other users (mode %o); `chmod 600 %s`",
                         path, mode & 0o777, path)
        return text


def is_loopback(host: str) -> bool:
    if host == "localhost":
        return True
    try:
        return ipaddress.ip_address(host).is_loopback
    except ValueError:
        return False


@dataclass
class Config:
    data_dir: Path = field(default_factory=default_data_dir)
    broker: BrokerConfig = field(default_factory=BrokerConfig)
    hostd: HostdConfig = field(default_factory=HostdConfig)
    rig: RigConfig = field(default_factory=RigConfig)
    camera: CameraConfig = field(default_factory=CameraConfig)
    scan: ScanConfig = field(default_factory=ScanConfig)
    pipeline: PipelineConfig = field(default_factory=PipelineConfig)
    http: HttpConfig = field(default_factory=HttpConfig)
    sim: SimConfig = field(default_factory=SimConfig)
    # Rig geometry and camera calibration, as hostd.geometry.RigGeometry.from_dict reads it.
    geometry: dict[str, Any] = field(default_factory=dict)
    log_format: str = "text"  # "text" or "json"

    def to_dict(self) -> dict[str, Any]:
        out = asdict(self)
        out["data_dir"] = str(self.data_dir)
        return out

    @property
    def runtime_path(self) -> Path:
        return self.data_dir / RUNTIME_FILE

    @property
    def scans_dir(self) -> Path:
        return self.data_dir / "scans"

    @property
    def runs_dir(self) -> Path:
        return self.data_dir / "runs"

    @property
    def jobs_db(self) -> Path:
        return self.data_dir / "jobs.sqlite"


def parse_host_port(text: str, default_port: int = 1883, what: str = "broker address",
                    zero: bool = False) -> tuple[str, int]:
    """``"host:port"`` (or ``"host"``, or ``"mqtt://host:port"``) -> (host, port); ``zero``
    allows port 0 (a free one)."""
    rest = text.split("://", 1)[1] if "://" in text else text
    host, _, port = rest.rpartition(":") if ":" in rest else (rest, "", "")
    if not host:
        raise ConfigError(f"{what} {text!r} is not host:port")
    if not port:
        return host, default_port
    if not port.isdigit() or not (0 if zero else 1) <= int(port) < 65536:
        raise ConfigError(f"{what} {text!r}: port {port!r} is not 1-65535")
    return host, int(port)


def _apply(target: Any, table: dict[str, Any], where: str) -> None:
    known = {f.name: f for f in fields(target)}
    for key, value in table.items():
        if key not in known:
            raise ConfigError(f"{where}{key}: unknown setting (known: {', '.join(known)})")
        current = getattr(target, key)
        if is_dataclass(current):
            if not isinstance(value, dict):
                raise ConfigError(f"{where}{key}: must be a table [{key}]")
            _apply(current, value, f"{where}{key}.")
            continue
        if isinstance(current, dict):
            if not isinstance(value, dict):
                raise ConfigError(f"{where}{key}: must be a table [{key}]")
            setattr(target, key, value)
            continue
        if isinstance(current, list):
            if not isinstance(value, list) or not all(isinstance(v, str) for v in value):
                raise ConfigError(f"{where}{key}: must be a list of strings, got {value!r}")
            setattr(target, key, list(value))
            continue
        if isinstance(current, bool) and not isinstance(value, bool):
            raise ConfigError(f"{where}{key}: must be true or false, got {value!r}")
        if isinstance(current, (int, float)) and not isinstance(current, bool):
            if isinstance(value, bool) or not isinstance(value, (int, float)):
                raise ConfigError(f"{where}{key}: must be a number, got {value!r}")
            if isinstance(current, int) and not isinstance(value, int):
                raise ConfigError(f"{where}{key}: must be an integer, got {value!r}")
            value = type(current)(value)
        elif isinstance(current, Path):
            value = Path(str(value)).expanduser()
        elif isinstance(current, str) and not isinstance(value, str):
            raise ConfigError(f"{where}{key}: must be a string, got {value!r}")
        setattr(target, key, value)


def check(config: Config) -> Config:
    """Refuse values that would fail later, naming the key."""
    if not _RIG_ID_RE.fullmatch(config.rig.id):
        raise ConfigError(f"rig.id {config.rig.id!r} must be 1-32 chars of [a-z0-9-]")
    if config.hostd.id:
        problem = hostd_id_problem(config.hostd.id)
        if problem:
            raise ConfigError(f"hostd.id {problem}")
    if config.rig.kind not in ("sim", "mqtt"):
        raise ConfigError(f"rig.kind {config.rig.kind!r} must be 'sim' or 'mqtt'")
    if (config.rig.sim_username or config.rig.sim_password_file) and config.rig.kind != "sim":
        raise ConfigError("rig.sim_username and rig.sim_password_file are the login of the rig-sim "
                          f"hostd starts: they need rig.kind 'sim', not {config.rig.kind!r}")
    if config.rig.sim_password_file and not config.rig.sim_username:
        raise ConfigError("rig.sim_password_file needs rig.sim_username")
    if config.camera.kind not in ("sim", "usb"):
        raise ConfigError(f"camera.kind {config.camera.kind!r} must be 'sim' or 'usb'")
    from hostd.simworld.catalogue import OBJECT_NAMES

    if config.camera.object not in OBJECT_NAMES:
        raise ConfigError(f"camera.object {config.camera.object!r} is not a simulated object; "
                          f"choose one of: {', '.join(OBJECT_NAMES)}")
    if config.camera.seed < 0:
        raise ConfigError(f"camera.seed {config.camera.seed} must be >= 0")
    retry_problem = config.camera.retry.problem()
    if retry_problem:
        raise ConfigError(f"camera.retry.{retry_problem}")
    if config.rig.time_scale <= 0:
        raise ConfigError(f"rig.time_scale {config.rig.time_scale} must be > 0")
    if config.camera.width < 16 or config.camera.height < 16:
        raise ConfigError(f"camera size {config.camera.width}x{config.camera.height} is too small")
    if config.sim.true_geometry:
        if config.camera.kind != "sim":
            raise ConfigError(f"sim.true_geometry needs camera.kind 'sim', not {config.camera.kind!r}")
        from hostd.geometry import GeometryError, load_rig_errors

        try:
            load_rig_errors(config.sim.true_geometry)
        except GeometryError as exc:
            raise ConfigError(f"sim.true_geometry: {exc}") from None
    if config.sim.camera_fault_file and config.camera.kind != "sim":
        raise ConfigError(f"sim.camera_fault_file needs camera.kind 'sim', not {config.camera.kind!r}")
    if config.log_format not in ("text", "json"):
        raise ConfigError(f"log_format {config.log_format!r} must be 'text' or 'json'")
    if not config.broker.embedded:
        config.broker.host_port()
    elif config.broker.tls_ca:
        raise ConfigError("broker.tls_ca is for a broker someone else runs (broker.url = \"host:port\"); "
                          "the embedded broker listens on loopback without TLS")
    lo, hi = PREVIEW_THREADS
    if not lo <= config.http.preview_threads <= hi:
        raise ConfigError(f"http.preview_threads {config.http.preview_threads} must be {lo}-{hi}")
    if config.http.enabled:
        host, _ = config.http.host_port()
        if not is_loopback(host) and not config.http.token_file:
            raise ConfigError(f"http.listen {config.http.listen!r} is reachable from other machines; "
                              "set http.token_file (a file holding a secret token) or listen on "
                              "127.0.0.1")
        config.http.token()
    pipe = config.pipeline
    if pipe.poses not in ("rig", "colmap", "rig+colmap"):
        raise ConfigError(f"pipeline.poses {pipe.poses!r} must be one of rig, colmap, rig+colmap")
    if pipe.poses_intrinsics not in POSES_INTRINSICS:
        raise ConfigError(f"pipeline.poses_intrinsics {pipe.poses_intrinsics!r} must be one of "
                          f"{', '.join(POSES_INTRINSICS)}")
    if not pipe.minutes > 0:
        raise ConfigError(f"pipeline.minutes {pipe.minutes} must be > 0")
    if pipe.downscale < 1:
        raise ConfigError(f"pipeline.downscale {pipe.downscale} must be at least 1")
    for key in ("max_trainings", "eval_views", "threads"):
        minimum = 1 if key == "max_trainings" else 0
        if getattr(pipe, key) < minimum:
            raise ConfigError(f"pipeline.{key} {getattr(pipe, key)} must be at least {minimum}")
    if not pipe.checkpoint_every > 0:
        raise ConfigError(f"pipeline.checkpoint_every {pipe.checkpoint_every} must be > 0")
    if not 0 <= pipe.nice <= 19:
        raise ConfigError(f"pipeline.nice {pipe.nice} must be 0-19")
    if pipe.mesh_format not in MESH_FORMATS:
        raise ConfigError(f"pipeline.mesh_format {pipe.mesh_format!r} must be one of {', '.join(MESH_FORMATS)}")
    if not MESH_RESOLUTIONS[0] <= pipe.mesh_resolution <= MESH_RESOLUTIONS[1]:
        raise ConfigError(f"pipeline.mesh_resolution {pipe.mesh_resolution} must be "
                          f"{MESH_RESOLUTIONS[0]}-{MESH_RESOLUTIONS[1]}")
    if not pipe.mesh_threshold >= 0:
        raise ConfigError(f"pipeline.mesh_threshold {pipe.mesh_threshold} must be >= 0 (0: radiance's default)")
    if config.geometry:
        from hostd.geometry import RigGeometry

        try:
            geometry = RigGeometry.from_dict(config.geometry)
        except HostdError as exc:
            raise ConfigError(f"[geometry]: {exc}") from None
        source = geometry.calibration
        if source and source["rig"] != config.rig.id:
            raise ConfigError(f"[geometry]: geometry.calibration: {source['path']}: [calibration] rig is "
                              f"{source['rig']!r}, but this hostd drives rig {config.rig.id!r} (rig.id); "
                              f"calibrate this rig, or point at its own calibration")
    return config


def load(path: Path | str | None = None, data_dir: Path | str | None = None,
         overrides: dict[str, Any] | None = None) -> Config:
    """The config: defaults, then the TOML file (``path``, or the data dir's / XDG's
    ``hostd.toml`` when present), then ``overrides`` (nested dicts, as from the command line)."""
    config = Config()
    if data_dir is not None:
        config.data_dir = Path(data_dir).expanduser()
    candidates = [Path(path)] if path else [config.data_dir / CONFIG_FILE, default_config_path()]
    for candidate in candidates:
        if path is None and not candidate.is_file():
            continue
        try:
            table = tomllib.loads(candidate.read_text())
        except FileNotFoundError:
            raise ConfigError(f"config file {candidate} does not exist") from None
        except tomllib.TOMLDecodeError as exc:
            raise ConfigError(f"config file {candidate}: {exc}") from None
        if data_dir is not None:
            table.pop("data_dir", None)  # the command line wins
        _apply(config, table, f"{candidate.name}: ")
        calibration = config.geometry.get("calibration")
        if isinstance(calibration, str) and not Path(calibration).expanduser().is_absolute():
            # A calibration file beside the config is named relative to it, not to where hostd starts.
            config.geometry = {**config.geometry, "calibration": str(candidate.parent / calibration)}
        break
    if overrides:
        _apply(config, overrides, "")
    return check(config)


def write_runtime(data_dir: Path, info: dict[str, Any]) -> Path:
    """Where a running hostd can be reached (broker address, rig id, pid), for the CLI."""
    from hostd.atomic import atomic_write_json

    return atomic_write_json(data_dir / RUNTIME_FILE, info)


def read_runtime(data_dir: Path) -> dict[str, Any] | None:
    try:
        return json.loads((data_dir / RUNTIME_FILE).read_text())
    except (OSError, ValueError):
        return None


@dataclass(frozen=True)
class Endpoint:
    """Where a CLI command finds the broker and the rig: host, port, credentials, rig id."""

    host: str
    port: int
    rig_id: str
    username: str | None
    password: str | None
    source: str  # what told us: "--broker", "running hostd", "config", "default"
    tls_ca: str | None = None  # a TLS listener's CA file (--tls-ca, else broker.tls_ca)
    hostd_id: str | None = None  # the job API's hostd id (--hostd, else a running hostd's, else hostd.id)


def resolve_endpoint(broker: str | None = None, data_dir: Path | str | None = None,
                     config_path: Path | str | None = None, username: str | None = None,
                     password_file: str | None = None, rig_id: str | None = None,
                     tls_ca: str | None = None, hostd_id: str | None = None) -> Endpoint:
    """``--broker`` wins; else the address a running hostd wrote to its data dir; else the
    config's broker; else localhost:1883. Credentials: flags, then the config, then
    ``$ARCSCAN_MQTT_USERNAME`` / ``$ARCSCAN_MQTT_PASSWORD``. The job API's hostd id: ``--hostd``,
    else the running hostd's (when its broker is the one used), else the config's ``hostd.id``."""
    if hostd_id is not None:
        problem = hostd_id_problem(hostd_id)
        if problem:
            raise ConfigError(f"--hostd {problem}")
    config = load(config_path, data_dir)
    runtime = read_runtime(config.data_dir) or {}
    if broker:
        host, port = parse_host_port(broker)
        source = "--broker"
    elif runtime.get("broker"):
        host, port = parse_host_port(str(runtime["broker"]))
        source = f"running hostd ({config.data_dir / RUNTIME_FILE})"
    elif not config.broker.embedded:
        host, port = config.broker.host_port()
        source = "config"
    else:
        # An embedded broker's port is only known from a running hostd's file: guessing
        # 1883 would reach some other broker, or none, with a confusing error later.
        raise ConfigError(f"no hostd is running on data dir {config.data_dir} (no "
                          f"{config.data_dir / RUNTIME_FILE}): start `hostd run"
                          f"{'' if data_dir is None else f' --data-dir {config.data_dir}'}`, pass "
                          "the --data-dir it uses, or --broker HOST:PORT")
    user = username or config.broker.username or os.environ.get("ARCSCAN_MQTT_USERNAME")
    if password_file:
        password = BrokerConfig(password_file=password_file).password()
    else:
        password = config.broker.password() or os.environ.get("ARCSCAN_MQTT_PASSWORD")
    rid = rig_id or runtime.get("rig_id") or config.rig.id
    if hostd_id is None:
        hostd_id = (runtime.get("hostd_id") if source.startswith("running hostd") else None) \
            or config.hostd.id or None
    return Endpoint(host, port, rid, user, password, source, tls_ca or config.broker.tls_ca,
                    hostd_id)
