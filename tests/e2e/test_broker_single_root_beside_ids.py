"""`arcscan broker init --hostd a:rig1 --single-root-hostd rig2` against a real mosquitto run on
the config it wrote: the single root's hostd (user hostd, no id) and hostd-a share the broker,
and neither may publish on, or read the requests of, the other's job API root or drive the
other's rig; the operator commands both."""

from __future__ import annotations

from broker_fixtures import broker_fixture, dropped, login_fixture


# A broker from `broker init` with hostd id a on rig1 and the single root's hostd on rig2.
locked_mixed = broker_fixture("locked_mixed", "arcscan-locked-mixed-", "--rig", "rig1",
                              "--rig", "rig2", "--hostd", "a:rig1", "--single-root-hostd", "rig2")
as_user = login_fixture("locked_mixed")


def test_init_writes_the_single_root_hostd_beside_the_ids(locked_mixed):
    assert sorted(locked_mixed["secrets"]) == ["hostd", "hostd-a", "operator", "rig1", "rig2"]
    assert locked_mixed["hostds"] == [{"id": None, "user": "hostd", "rigs": ["rig2"]},
                                      {"id": "a", "user": "hostd-a", "rigs": ["rig1"]}]


def test_the_single_root_hostd_and_an_id_hostd_keep_out_of_each_others_roots(as_user):
    plain, a, op = as_user("hostd"), as_user("hostd-a"), as_user("operator")
    rig1, rig2 = as_user("rig1"), as_user("rig2")
    op.subscribe("arcscan/v1/hostd/#")
    plain.subscribe("arcscan/v1/hostd/cmd", "arcscan/v1/rig2/state", "arcscan/v1/rig1/state")
    a.subscribe("arcscan/v1/hostd/a/cmd", "arcscan/v1/hostd/cmd", "arcscan/v1/rig1/state",
                "arcscan/v1/rig2/state")
    rig1.subscribe("arcscan/v1/rig1/cmd")
    rig2.subscribe("arcscan/v1/rig2/cmd")
    # Each its own root's topics and its own rig: through.
    for client, root in ((plain, "arcscan/v1/hostd"), (a, "arcscan/v1/hostd/a")):
        for name in ("ack", "status", "progress", "job/j1"):
            client.publish(f"{root}/{name}", b"own")
            op.wait_for(f"{root}/{name}", b"own")
    plain.publish("arcscan/v1/rig2/cmd", b"go")
    rig2.wait_for("arcscan/v1/rig2/cmd", b"go")
    rig2.publish("arcscan/v1/rig2/state", b"rig2 state")
    plain.wait_for("arcscan/v1/rig2/state", b"rig2 state")
    # The single root's hostd on a's root, or on a's rig: dropped.
    for topic in ("arcscan/v1/hostd/a/ack", "arcscan/v1/hostd/a/status", "arcscan/v1/hostd/a/job/x",
                  "arcscan/v1/hostd/a/progress"):
        assert dropped(plain, topic, op, plain, "arcscan/v1/hostd/ack"), topic
    assert dropped(plain, "arcscan/v1/hostd/a/cmd", a, op, "arcscan/v1/hostd/a/cmd")
    assert dropped(plain, "arcscan/v1/rig1/cmd", rig1, a, "arcscan/v1/rig1/cmd")
    # hostd-a on the single root, or on rig2: dropped.
    for topic in ("arcscan/v1/hostd/ack", "arcscan/v1/hostd/status", "arcscan/v1/hostd/job/x",
                  "arcscan/v1/hostd/progress"):
        assert dropped(a, topic, op, a, "arcscan/v1/hostd/a/ack"), topic
    assert dropped(a, "arcscan/v1/hostd/cmd", plain, op, "arcscan/v1/hostd/cmd")
    assert dropped(a, "arcscan/v1/rig2/cmd", rig2, plain, "arcscan/v1/rig2/cmd")
    # Nor does either read the other's requests or the other's rig.
    rig1.publish("arcscan/v1/rig1/state", b"rig1 state")
    op.publish("arcscan/v1/hostd/a/cmd", b"for a only")
    op.publish("arcscan/v1/hostd/cmd", b"for the single root only")
    op.publish("arcscan/v1/hostd/cmd", b"barrier")
    op.publish("arcscan/v1/hostd/a/cmd", b"barrier")
    plain.wait_for("arcscan/v1/hostd/cmd", b"barrier")
    a.wait_for("arcscan/v1/hostd/a/cmd", b"barrier")
    a.wait_for("arcscan/v1/rig1/state", b"rig1 state")
    assert ("arcscan/v1/hostd/a/cmd", b"for a only") not in plain.messages
    assert ("arcscan/v1/rig1/state", b"rig1 state") not in plain.messages
    assert ("arcscan/v1/hostd/cmd", b"for the single root only") not in a.messages
    assert ("arcscan/v1/rig2/state", b"rig2 state") not in a.messages
