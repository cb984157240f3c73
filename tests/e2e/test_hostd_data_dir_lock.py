"""One hostd per data dir, from the outside: two started in the same instant on one data dir
leave exactly one serving (the other exits 1 with one line naming the data dir and the pid that
holds it, and touches neither hostd.json nor the job store), and the data dir's lock goes with
its holder: a restart right after kill -9, or after a SIGTERM, starts."""

from __future__ import annotations

import sqlite3
import threading
from pathlib import Path

from hostd.config import read_runtime

from hostd_proc import HostdProc, wait_job

ARGS = ["--time-scale", "50", "--size", "32x24"]


def _errors(hostd: HostdProc) -> list[str]:
    return [line for line in hostd.log_text().splitlines() if " ERROR " in line]


def _start_together(hostds: list[HostdProc]) -> list[BaseException | None]:
    """Each one's start() on its own thread, let go at once; what each raised (None: it serves)."""
    outcome: list[BaseException | None] = [None] * len(hostds)
    gate = threading.Barrier(len(hostds))

    def run(n: int) -> None:
        gate.wait()
        try:
            hostds[n].start(timeout=60)
        except BaseException as exc:  # noqa: BLE001 - reported by the test
            outcome[n] = exc

    threads = [threading.Thread(target=run, args=(n,)) for n in range(len(hostds))]
    for thread in threads:
        thread.start()
    for thread in threads:
        thread.join(90)
    return outcome


def _jobs_in_store(data_dir: Path) -> list[str]:
    with sqlite3.connect(data_dir / "jobs.sqlite") as db:
        return [row[0] for row in db.execute("SELECT id FROM jobs")]


def test_two_hostds_started_together_on_one_data_dir_leave_one_serving(tmp_path):
    data = tmp_path / "data"
    pair = [HostdProc(data, ARGS), HostdProc(data, ARGS)]
    for n, hostd in enumerate(pair):
        hostd.log_path = tmp_path / f"hostd-{n}.log"  # one log each, beside the shared dir
    try:
        outcome = _start_together(pair)
        assert sum(o is None for o in outcome) == 1, [str(o) for o in outcome]
        winner = pair[outcome.index(None)]
        loser = pair[1 - outcome.index(None)]
        assert loser.proc.wait(10) == 1, loser.log_tail()
        errors = _errors(loser)
        assert len(errors) == 1, errors
        assert f"another hostd (pid {winner.proc.pid}) holds data dir {data}" in errors[0], errors
        assert "Traceback" not in loser.log_text()
        # The data dir is the winner's alone: its runtime file, its store, its broker.
        assert read_runtime(data)["pid"] == winner.proc.pid
        with winner.api() as api:
            job = api.request("start", views=2, name="after")["job"]
            rec = wait_job(api, job, timeout=60)
        assert rec["state"] == "done" and rec["done"] == 2, rec
        assert _jobs_in_store(data) == [job]
        assert winner.proc.poll() is None
    finally:
        for hostd in pair:
            hostd.stop()


def test_the_data_dir_lock_goes_with_its_holder_on_kill9_and_on_sigterm(tmp_path):
    hostd = HostdProc(tmp_path / "data", ARGS).start()
    try:
        first = hostd.proc.pid
        hostd.kill9()
        # At once: the kernel dropped the dead one's lock; its hostd.json is still there.
        assert read_runtime(hostd.data_dir)["pid"] == first
        hostd.start(timeout=60)
        assert _errors(hostd) == [], _errors(hostd)
        assert (hostd.data_dir / "hostd.lock").read_text().strip() == str(hostd.proc.pid)
        assert hostd.stop() == 0, hostd.log_tail()
        assert read_runtime(hostd.data_dir) is None
        hostd.start(timeout=60)
        with hostd.api() as api:
            assert api.request("status", timeout=5)["rig"]["id"]
        assert _errors(hostd) == [], _errors(hostd)
    finally:
        assert hostd.stop() == 0, hostd.log_tail()
