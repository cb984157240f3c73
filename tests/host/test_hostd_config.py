"""hostd's config: defaults that work bare, TOML overrides, clear errors naming the key, and how
the CLI finds a local hostd's broker."""

from __future__ import annotations

import pytest

from hostd.config import BrokerConfig, ConfigError, load, resolve_endpoint, write_runtime


def test_defaults_are_embedded_broker_sim_rig_sim_camera_in_the_xdg_data_dir(tmp_path, monkeypatch):
    monkeypatch.setenv("XDG_DATA_HOME", str(tmp_path / "xdg"))
    monkeypatch.setenv("XDG_CONFIG_HOME", str(tmp_path / "cfg"))
    cfg = load()
    assert cfg.broker.embedded and cfg.rig.kind == "sim" and cfg.camera.kind == "sim"
    assert cfg.data_dir == tmp_path / "xdg" / "arcscan"
    assert cfg.jobs_db == tmp_path / "xdg" / "arcscan" / "jobs.sqlite"


def test_toml_file_and_overrides_apply_in_order(tmp_path):
    path = tmp_path / "hostd.toml"
    path.write_text('[broker]\nurl = "10.0.0.5:1884"\nusername = "hostd"\n'
                    '[rig]\nkind = "mqtt"\nid = "bench-2"\n[camera]\nwidth = 320\nheight = 240\n')
    cfg = load(path, tmp_path / "data", {"camera": {"width": 160, "height": 120}})
    assert cfg.broker.host_port() == ("10.0.0.5", 1884)
    assert cfg.rig.id == "bench-2" and cfg.rig.kind == "mqtt"
    assert (cfg.camera.width, cfg.camera.height) == (160, 120)
    assert cfg.data_dir == tmp_path / "data"


@pytest.mark.parametrize("text, words", [
    ('[rig]\nspeed = 3\n', "rig.speed: unknown setting"),
    ('[camera]\nwidth = "big"\n', "camera.width: must be a number"),
    ('[rig]\nid = "Rig One"\n', "rig.id 'Rig One' must be 1-32 chars"),
    ('[broker]\nurl = "host:99999"\n', "port '99999' is not 1-65535"),
    ('[rig\n', "hostd.toml"),
    ('[camera.retry]\ntries = 0\n', "camera.retry.tries 0 must be an integer 1-100"),
    ('[camera.retry]\ntries = 2.5\n', "camera.retry.tries: must be an integer"),
    ('[camera.retry]\nfirst_wait = -1\n', "camera.retry.first_wait -1.0 must be a number 0-3600"),
    ('[camera.retry]\nfactor = 0.5\n', "camera.retry.factor 0.5 must be a number 1-3600"),
    ('[camera.retry]\nmax_wait = inf\n', "camera.retry.max_wait inf must be a number 0-3600"),
    ('[camera.retry]\nmax_wait = nan\n', "camera.retry.max_wait nan must be a number 0-3600"),
    ('[camera.retry]\npatience = 3\n', "camera.retry.patience: unknown setting (known: tries, first_wait, factor, max_wait)"),
    ('[camera]\nretry = 3\n', "camera.retry: must be a table [retry]"),
])
def test_bad_config_names_the_key_and_the_problem(tmp_path, text, words):
    path = tmp_path / "hostd.toml"
    path.write_text(text)
    with pytest.raises(ConfigError) as err:
        load(path, tmp_path)
    assert words in str(err.value)


def test_camera_retry_settings_are_read_from_camera_retry(tmp_path):
    path = tmp_path / "hostd.toml"
    path.write_text("")
    assert load(path, tmp_path).camera.retry.waits() == pytest.approx([0.1, 0.3, 0.9, 2.0])
    path.write_text('[camera.retry]\ntries = 4\nfirst_wait = 0.5\nfactor = 2\nmax_wait = 1.5\n')
    retry = load(path, tmp_path).camera.retry
    assert (retry.tries, retry.first_wait, retry.factor, retry.max_wait) == (4, 0.5, 2.0, 1.5)
    assert retry.waits() == [0.5, 1.0, 1.5]


def test_missing_config_file_and_password_file_are_clear_errors(tmp_path):
    with pytest.raises(ConfigError, match="does not exist"):
        load(tmp_path / "nope.toml")
    path = tmp_path / "hostd.toml"
    path.write_text(f'[broker]\nurl = "h:1883"\npassword_file = "{tmp_path}/missing"\n')
    with pytest.raises(ConfigError, match="broker.password_file .*missing"):
        load(path).broker.password()


def test_cli_finds_the_broker_of_a_running_hostd_then_flags_win(tmp_path, monkeypatch):
    monkeypatch.delenv("ARCSCAN_MQTT_PASSWORD", raising=False)
    write_runtime(tmp_path, {"pid": 1, "broker": "127.0.0.1:41234", "rig_id": "sim"})
    ep = resolve_endpoint(data_dir=tmp_path)
    assert (ep.host, ep.port, ep.rig_id) == ("127.0.0.1", 41234, "sim")
    assert "running hostd" in ep.source
    secret = tmp_path / "pw"
    secret.write_text("s3cret\n")
    ep = resolve_endpoint("broker.lan:8883", tmp_path, username="u", password_file=str(secret))
    assert (ep.host, ep.port, ep.username, ep.password) == ("broker.lan", 8883, "u", "s3cret")


REPO = __import__("pathlib").Path(__file__).resolve().parents[2]


def test_example_config_for_a_networked_broker_loads(tmp_path):
    cfg = load(REPO / "deploy" / "hostd.toml.example", tmp_path)
    assert cfg.broker.host_port() == ("broker.lan", 1883)
    assert cfg.broker.username == "hostd" and cfg.rig.kind == "mqtt" and cfg.camera.kind == "usb"


def test_systemd_unit_runs_hostd_with_flags_it_accepts():
    import shlex

    from hostd.service import build_parser

    unit = (REPO / "deploy" / "hostd.service").read_text()
    exec_start = next(line for line in unit.splitlines() if line.startswith("ExecStart="))
    argv = shlex.split(exec_start.split("=", 1)[1])
    assert argv[0].endswith("/hostd")
    args = build_parser().parse_args(argv[1:])
    assert args.command == "run" and args.log_format == "json"


def test_geometry_table_reaches_the_rig_geometry_and_a_bad_one_is_named(tmp_path):
    from hostd.geometry import RigGeometry

    path = tmp_path / "hostd.toml"
    path.write_text("[geometry]\narc_radius_mm = 550.0\n[geometry.camera]\nhfov_deg = 40.0\n")
    cfg = load(path, tmp_path)
    geometry = RigGeometry.from_dict(cfg.geometry)
    assert geometry.arc_radius_mm == 550.0 and round(geometry.camera.hfov_deg, 6) == 40.0
    path.write_text("[geometry]\narc_radius_mm = -1\n")
    with pytest.raises(ConfigError, match=r"\[geometry\]: .*arc_radius_mm"):
        load(path, tmp_path)


def test_json_logs_are_one_object_per_line_with_extra_fields():
    import json
    import logging

    from hostd.service import JsonFormatter

    record = logging.LogRecord("hostd", logging.INFO, __file__, 1, "job %s done", ("j1",), None)
    record.frames = 24
    line = json.loads(JsonFormatter().format(record))
    assert line["msg"] == "job j1 done" and line["level"] == "info" and line["frames"] == 24


def test_pipeline_defaults_train_everything_and_bad_values_name_the_key(tmp_path):
    cfg = load(None, tmp_path / "data")
    p = cfg.pipeline
    assert (p.train, p.model, p.minutes, p.downscale, p.evaluate, p.export, p.max_trainings) == (
        True, "fast", 3.0, 4, True, True, 1)
    assert cfg.runs_dir == tmp_path / "data" / "runs"
    path = tmp_path / "hostd.toml"
    path.write_text('[pipeline]\nmodel = "tinynerf"\nminutes = 8\nexport_args = ["--fit-iterations", "50"]\n')
    cfg = load(path, tmp_path / "data")
    assert (cfg.pipeline.model, cfg.pipeline.minutes, cfg.pipeline.export_args) == (
        "tinynerf", 8.0, ["--fit-iterations", "50"])
    for text, words in (("minutes = -1", "pipeline.minutes -1.0 must be > 0"),
                        ("max_trainings = 0", "pipeline.max_trainings 0 must be at least 1"),
                        ("nice = 40", "pipeline.nice 40 must be 0-19"),
                        ("export_args = [1]", "export_args: must be a list of strings"),
                        ("warp = 1", "pipeline.warp: unknown setting")):
        path.write_text(f"[pipeline]\n{text}\n")
        with pytest.raises(ConfigError, match=words.replace(".", r"\.").replace("[", r"\[")):
            load(path, tmp_path / "data")


def test_a_wrong_data_dir_is_a_clear_error_not_a_guess_at_port_1883(tmp_path, monkeypatch):
    monkeypatch.delenv("ARCSCAN_MQTT_PASSWORD", raising=False)
    with pytest.raises(ConfigError) as err:
        resolve_endpoint(data_dir=tmp_path / "typo")
    assert "no hostd is running on data dir" in str(err.value) and "typo" in str(err.value)
    assert "--broker HOST:PORT" in str(err.value)


def test_a_password_file_other_users_can_read_is_warned_about(tmp_path, caplog):
    secret = tmp_path / "pw"
    secret.write_text("s3cret\n")
    secret.chmod(0o600)
    with caplog.at_level("WARNING", logger="hostd"):
        assert BrokerConfig(password_file=str(secret)).password() == "s3cret"
    assert caplog.records == []
    secret.chmod(0o644)
    with caplog.at_level("WARNING", logger="hostd"):
        assert BrokerConfig(password_file=str(secret)).password() == "s3cret"
    assert "can be read by other users (mode 644)" in caplog.text and "chmod 600" in caplog.text


def test_pipeline_mesh_settings_are_read_and_bad_ones_name_the_key(tmp_path):
    assert (load(None, tmp_path / "data").pipeline.mesh) is False  # off unless asked
    path = tmp_path / "hostd.toml"
    path.write_text('[pipeline]\nmesh = true\nmesh_format = "ply"\nmesh_resolution = 128\nmesh_threshold = 20\n')
    p = load(path, tmp_path / "data").pipeline
    assert (p.mesh, p.mesh_format, p.mesh_resolution, p.mesh_threshold) == (True, "ply", 128, 20.0)
    for text, words in (('mesh_format = "obj"', "pipeline.mesh_format 'obj' must be one of stl, ply, glb"),
                        ("mesh_resolution = 4", "pipeline.mesh_resolution 4 must be 8-1024"),
                        ("mesh_threshold = -1", "pipeline.mesh_threshold -1.0 must be >= 0"),
                        ('mesh = "yes"', "mesh: must be true or false")):
        path.write_text(f"[pipeline]\n{text}\n")
        with pytest.raises(ConfigError, match=words.replace(".", r"\.")):
            load(path, tmp_path / "data")


@pytest.mark.parametrize("value, words", [
    ('"Lab_A"', "hostd.id 'Lab_A' must be 1-32 chars of [a-z0-9-]"),
    ('"' + "a" * 33 + '"', "must be 1-32 chars"),
    ('"job"', "hostd.id 'job' is one of the job API's topic names"),
    ('"status"', "topic names (cmd, ack, progress, job, status)"),
    ("7", "hostd.id: must be a string, got 7"),
])
def test_a_bad_hostd_id_names_the_key(tmp_path, value, words):
    path = tmp_path / "hostd.toml"
    path.write_text(f"[hostd]\nid = {value}\n")
    with pytest.raises(ConfigError) as err:
        load(path, tmp_path)
    assert words in str(err.value)


def test_the_hostd_id_is_read_and_the_cli_takes_it_from_flag_running_hostd_then_config(tmp_path, monkeypatch):
    monkeypatch.delenv("ARCSCAN_MQTT_PASSWORD", raising=False)
    assert load(None, tmp_path).hostd.id == ""  # none: the single root, as before
    (tmp_path / "hostd.toml").write_text('[hostd]\nid = "lab-2"\n')
    assert load(None, tmp_path).hostd.id == "lab-2"
    write_runtime(tmp_path, {"pid": 1, "broker": "127.0.0.1:41234", "rig_id": "sim", "hostd_id": "run-1"})
    assert resolve_endpoint(data_dir=tmp_path).hostd_id == "run-1"
    assert resolve_endpoint(data_dir=tmp_path, hostd_id="b").hostd_id == "b"
    # Another broker than the running hostd's: its id is not that hostd's; the config's is.
    assert resolve_endpoint("127.0.0.1:1883", tmp_path).hostd_id == "lab-2"
    with pytest.raises(ConfigError, match=r"--hostd 'B!' must be 1-32 chars of \[a-z0-9-\]"):
        resolve_endpoint(data_dir=tmp_path, hostd_id="B!")
    write_runtime(tmp_path, {"pid": 1, "broker": "127.0.0.1:41234", "rig_id": "sim"})
    (tmp_path / "hostd.toml").unlink()
    assert resolve_endpoint(data_dir=tmp_path).hostd_id is None
