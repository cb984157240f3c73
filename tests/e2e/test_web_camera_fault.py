"""The web page during a camera fault, in a real headless chromium against the real hostd (its
embedded broker and rig-sim, the sim camera's cable its fault file): while the cable is out the
scans view shows the job failed with its error naming the camera and what to do, and the camera
view says why it has no frame; with the cable back, `resume` clicked on the page ends the job
done with every frame."""

from __future__ import annotations

import json

from hostd.atomic import atomic_write_text

from hostd_proc import HostdProc, wait_job
from test_web_common import WAIT_MS, browser, expect, live_page, needs_chromium, shot  # noqa: F401

pytestmark = needs_chromium
VIEWS = 5


def test_the_page_names_the_camera_while_it_is_unplugged_and_resume_finishes(browser, tmp_path):  # noqa: F811
    fault, config = tmp_path / "camera.fault", tmp_path / "hostd.toml"
    config.write_text(f"[pipeline]\ntrain = false\n[sim]\ncamera_fault_file = {json.dumps(str(fault))}\n"
                      "[camera.retry]\ntries = 2\nfirst_wait = 0.05\n")
    hostd = HostdProc(tmp_path / "data", ["--config", str(config), "--http", "127.0.0.1:0",
                                          "--time-scale", "50", "--size", "64x48"]).start()
    try:
        with live_page(browser, hostd) as page:
            api = hostd.api()
            job = api.request("start", views=VIEWS, name="cable")["job"]
            wait_job(api, job, min_done=2, timeout=30)
            atomic_write_text(fault, "unplugged")
            rec = wait_job(api, job, timeout=30)
            assert rec["state"] == "failed", rec

            page.click("#nav-scans")
            row = page.locator(f'#jobs tbody tr[data-job="{job}"]')
            expect()(row.locator("td.state")).to_have_text("failed", timeout=WAIT_MS)
            stages = row.locator("td.stages")
            expect()(stages).to_contain_text("capture failed")
            expect()(stages).to_contain_text(
                f"capture: camera sim not answering (sim camera gave no frame (unplugged: {fault}); 2 tries")
            expect()(stages).to_contain_text(f"check the cable, then resume the job; frame {rec['done']} is taken next")
            expect()(row.locator("td").nth(2)).to_have_text(f"{rec['done']}/{VIEWS}")
            shot(page, tmp_path, "camera-unplugged")

            page.click("#nav-camera")
            expect()(page.locator("#camera-fps")).to_have_text(
                f"E_CAMERA: sim camera gave no frame (unplugged: {fault})", timeout=WAIT_MS)

            fault.unlink()
            expect()(page.locator("#camera-fps")).to_contain_text("fps", timeout=WAIT_MS)
            page.click("#nav-scans")
            row.get_by_role("button", name=f"resume {job}").click()
            expect()(row.locator("td.state")).to_have_text("done", timeout=WAIT_MS)
            expect()(row.locator("td").nth(2)).to_have_text(f"{VIEWS}/{VIEWS}")
            expect()(stages).not_to_contain_text("camera sim not answering")
            api.close()
        assert "Traceback" not in hostd.log_text()
    finally:
        hostd.stop()
