"""`broker init`'s ACL for several hostds (hostd.broker.acl_text) and its refusals of bad --hostd
values: each a one-line error naming the value."""

from __future__ import annotations

import json
import os
import pwd

import pytest

from hostd.broker import acl_text, hostd_map
from hostd.cli import main

# mosquitto runs as the caller: a root caller would hand it to the mosquitto user, which cannot
# enter pytest's 0700 tmp folders.
ME = ["--run-as", pwd.getpwuid(os.geteuid()).pw_name]


def _sections(text: str) -> dict[str, set[str]]:
    """user -> its `topic ...` lines."""
    out: dict[str, set[str]] = {}
    user = None
    for line in text.splitlines():
        if line.startswith("user "):
            user = line.split()[1]
            out[user] = set()
        elif line.startswith("topic ") and user:
            out[user].add(" ".join(line.split()))
    return out


def test_single_root_hostd_gets_its_five_topics_not_every_hostd_root():
    acl = _sections(acl_text(["rig1"]))
    assert "topic readwrite arcscan/v1/hostd/#" not in acl["hostd"]
    assert {f"topic readwrite arcscan/v1/hostd/{n}" for n in
            ("cmd", "ack", "progress", "job/+", "status")} <= acl["hostd"]
    assert "topic write arcscan/v1/rig1/cmd" in acl["hostd"]
    assert "topic write arcscan/v1/hostd/cmd" in acl["operator"]


def test_each_hostd_id_gets_its_root_and_its_rigs_only():
    acl = _sections(acl_text(["rig1", "rig2"], hostds=hostd_map(["a:rig1", "b"])))
    assert "hostd" not in acl  # no single-root hostd beside the ids
    assert {l for l in acl["hostd-a"] if "hostd" in l} == {"topic readwrite arcscan/v1/hostd/a/#"}
    assert {l for l in acl["hostd-a"] if "/cmd" in l} == {"topic write arcscan/v1/rig1/cmd"}
    assert "topic read arcscan/v1/rig2/state" not in acl["hostd-a"]
    # b named no rig: it drives every one.
    assert {l for l in acl["hostd-b"] if "/cmd" in l} == {"topic write arcscan/v1/rig1/cmd",
                                                          "topic write arcscan/v1/rig2/cmd"}
    op = acl["operator"]
    assert {l for l in op if l.startswith("topic write")} == {
        "topic write arcscan/v1/hostd/a/cmd", "topic write arcscan/v1/hostd/b/cmd"}
    assert "topic read arcscan/v1/hostd/#" in op


def test_the_single_root_hostd_beside_ids_gets_its_five_topics_and_its_rigs_only():
    acl = _sections(acl_text(["rig1", "rig2"], hostds=hostd_map(["a:rig1"], "rig2")))
    assert {l for l in acl["hostd"] if "hostd" in l} == {
        f"topic readwrite arcscan/v1/hostd/{n}" for n in ("cmd", "ack", "progress", "job/+", "status")}
    assert {l for l in acl["hostd"] if "/cmd" in l and "hostd" not in l} == {
        "topic write arcscan/v1/rig2/cmd"}
    assert {l for l in acl["hostd-a"] if "hostd" in l} == {"topic readwrite arcscan/v1/hostd/a/#"}
    assert {l for l in acl["operator"] if l.startswith("topic write")} == {
        "topic write arcscan/v1/hostd/cmd", "topic write arcscan/v1/hostd/a/cmd"}
    # Named with no rig: it drives every one; alone, it is the default's ACL.
    every = _sections(acl_text(["rig1", "rig2"], hostds=hostd_map(["a"], "")))
    assert {l for l in every["hostd"] if "/cmd" in l and "hostd" not in l} == {
        "topic write arcscan/v1/rig1/cmd", "topic write arcscan/v1/rig2/cmd"}
    assert acl_text(["rig1"], hostds=hostd_map([], "")) == acl_text(["rig1"])


@pytest.mark.parametrize("args, said", [
    (["--single-root-hostd", "rig9"], "--single-root-hostd rig9: 'rig9' is not one of the --rig "
                                      "ids (rig1)"),
    (["--single-root-hostd", ","], "--single-root-hostd ',': no rig named"),
    (["--single-root-hostd", "rig1,rig1"], "--single-root-hostd: a rig is listed twice"),
    (["--hostd", "cmd"], "--hostd 'cmd': the id 'cmd' is one of the job API's topic names"),
    (["--hostd", "Lab"], "--hostd 'Lab': the id 'Lab' must be 1-32 chars of [a-z0-9-]"),
    (["--hostd", "a/b"], "must be 1-32 chars of [a-z0-9-]"),
    (["--hostd", "a:"], "--hostd 'a:': no rig after the colon"),
    (["--hostd", "a:rig9"], "--hostd a:rig9: 'rig9' is not one of the --rig ids (rig1)"),
    (["--hostd", "a:rig1,rig1"], "a rig is listed twice"),
    (["--hostd", "a", "--hostd", "a:rig1"], "--hostd 'a' is given twice"),
    (["--rig", "hostd-a", "--hostd", "a"], "--rig 'hostd-a': that name is taken by the user of "
                                           "--hostd a"),
    (["--operator", "hostd-a", "--hostd", "a"], "--operator 'hostd-a'"),
])
def test_bad_hostd_values_are_one_line_errors_naming_them(tmp_path, capsys, args, said):
    rc = main(["broker", "init", str(tmp_path / "b"), "--rig", "rig1", *args,
               "--listen", "127.0.0.1:1883", *ME])
    err = capsys.readouterr().err
    assert rc == 1 and said in err, err
    assert len(err.strip().splitlines()) == 1
    assert not (tmp_path / "b" / "mosquitto.conf").exists()


def test_hostd_before_the_command_names_a_hostd_too_and_init_prints_its_toml(tmp_path, capsys):
    assert main(["--hostd", "a", "broker", "init", str(tmp_path / "j"), "--rig", "rig1",
                 "--hostd", "b:rig1", "--listen", "127.0.0.1:1883", "--json", *ME]) == 0
    info = json.loads(capsys.readouterr().out)
    assert [h["user"] for h in info["hostds"]] == ["hostd-a", "hostd-b"]
    assert "hostd" not in info["secrets"] and "hostd-a" in info["secrets"]
    assert main(["broker", "init", str(tmp_path / "t"), "--rig", "rig1", "--rig", "rig2",
                 "--hostd", "a:rig2", "--listen", "127.0.0.1:1883", *ME]) == 0
    text = capsys.readouterr().out
    pw = tmp_path / "t" / "secrets" / "hostd-a.pw"
    assert (f'  [hostd]\n  id = "a"\n  [broker]\n  url = "127.0.0.1:1883"\n'
            f'  username = "hostd-a"\n  password_file = "{pw}"\n  [rig]\n  id = "rig2"\n') in text
    assert "arcscan --hostd a scan list --broker 127.0.0.1:1883 --username operator" in text
    assert oct(pw.stat().st_mode & 0o777) == "0o600"
