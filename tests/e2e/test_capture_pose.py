"""A frame is only kept when the rig stood at its pose through the capture: the real rig-sim
and rig link, and another client (a script, a second operator) that moves the rig or changes
its config at the moment of a capture; the camera is the hardware edge where that is timed."""

from __future__ import annotations

import pytest

from hostd.cameras.sim import SimCamera
from hostd.config import RigConfig
from hostd.jobs import JobStore
from hostd.planner import plan_scan
from hostd.rig import RigClient
from hostd.sequencer import ScanSink, Sequencer

RIG = "rig-pose"


class MeddledCamera(SimCamera):
    """At capture number `at`, `meddle()` runs first, as if another client acted just then."""

    def __init__(self, at, meddle):
        super().__init__(48, 36, noise=False)
        self.at, self.meddle, self.n, self.seen = at, meddle, 0, []

    def capture(self, arc, table):
        self.n += 1
        if self.n == self.at:
            self.meddle()
        self.seen.append((arc, table))
        return super().capture(arc, table)


@pytest.fixture
def scan(mosquitto_broker, rig_sim_factory, tmp_path):
    rig_sim_factory(rig_id=RIG, time_scale=50)
    rig = RigClient(mosquitto_broker.host, mosquitto_broker.port, RIG).start(timeout=5)
    other = RigClient(mosquitto_broker.host, mosquitto_broker.port, RIG).start(timeout=5)
    rig.wait_online(5)

    def run(at, meddle, views=4):
        camera = MeddledCamera(at, lambda: meddle(other)).open()
        store = JobStore(tmp_path / "jobs.sqlite")
        job = store.create("scan", {"views": views}, tmp_path / "scan", plan_scan({"views": views}).poses)
        seq = Sequencer(store, rig, camera, lambda j, cam: ScanSink(j.scan_dir, cam),
                        RigConfig(time_scale=50, offline_wait=5))
        return seq.run(job.id), store, camera

    yield run
    other.close()
    rig.close()


def test_a_move_by_another_client_at_the_capture_takes_that_frame_again(scan, caplog):
    # The other client sends the rig elsewhere right as frame 2 is taken.
    job, store, camera = scan(2, lambda other: other.request("move", arc=40.0, table=100.0))
    assert job.state == "done", job
    assert camera.n == job.total + 1  # one frame taken twice
    assert "around the capture; taking the frame again" in caplog.text
    for row in store.frames(job.id):
        assert row.written
        assert abs(row.info["arc"] - row.arc) < 0.06 and abs(row.info["table"] - row.table) < 0.06


def test_a_config_change_during_the_scan_pauses_it_and_keeps_no_frame_of_it(scan):
    job, store, camera = scan(3, lambda other: other.set_config({"table_trim": 2.0}))
    assert job.state == "paused" and "table_trim 0" in job.error and "-> 2" in job.error, job.error
    rows = store.frames(job.id)
    assert [r.written for r in rows] == [True, True, False, False]
