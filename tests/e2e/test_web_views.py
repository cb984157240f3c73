"""The web page's new-scan, photos, scans and camera views in a real headless chromium, against a
real `hostd run` (embedded broker, rig-sim, simulated camera): the planned poses on the sphere
with their ETA, a 12-view scan started from the form filling the gallery, the contact sheet, the
camera's live view, and refusals of bad requests that change nothing.

Set ARCSCAN_SCREENSHOTS=DIR to also write each view's screenshot there (docs/ for the README)."""

from __future__ import annotations

import json
import urllib.error
import urllib.request

import pytest

from hostd_proc import HostdProc, wait_job
from test_web_common import WAIT_MS, browser, expect, live_page, needs_chromium, shot, url_of  # noqa: F401

pytestmark = needs_chromium
SIZE = ["--size", "64x48"]


@pytest.fixture(scope="module")
def hostd(tmp_path_factory):
    h = HostdProc(tmp_path_factory.mktemp("webviews") / "data",
                  ["--http", "127.0.0.1:0", "--time-scale", "8", *SIZE]).start()
    yield h
    h.stop()


@pytest.fixture
def page(browser, hostd):
    with live_page(browser, hostd) as pg:
        yield pg


def jobs_listed(hostd: HostdProc) -> int:
    api = hostd.api()
    try:
        return len(api.request("list")["jobs"])
    finally:
        api.close()


def sphere_colours(page) -> dict[str, int]:
    """Pixels of the sphere canvas in the training-view blue and the held-out red."""
    return page.evaluate("""() => {
        const c = document.getElementById('sphere');
        const d = c.getContext('2d').getImageData(0, 0, c.width, c.height).data;
        let blue = 0, red = 0;
        for (let i = 0; i < d.length; i += 4) {
            if (d[i] < 60 && d[i + 1] > 70 && d[i + 1] < 120 && d[i + 2] > 180) blue++;
            if (d[i] > 190 && d[i + 1] < 40 && d[i + 2] < 40) red++;
        }
        return {blue, red};
    }""")


def test_new_scan_view_draws_the_plan_and_a_bad_value_is_refused_without_queueing(page, hostd, tmp_path):
    page.click("#nav-new")
    expect()(page.locator("#view-new")).to_be_visible()
    page.wait_for_selector("#plan-form[data-ready]", timeout=90000)  # radiance's model list
    page.fill("#plan-views", "10")
    page.fill("#plan-holdout", "2")
    expect()(page.locator("#plan-total")).to_have_text("12", timeout=WAIT_MS)
    expect()(page.locator("#plan-held")).to_have_text("2")
    expect()(page.locator("#plan-eta")).to_contain_text("about")
    colours = sphere_colours(page)
    assert colours["blue"] > 50 and colours["red"] > 10, colours
    # Turning the sphere moves the poses on it.
    before = page.evaluate("document.getElementById('sphere').toDataURL()")
    page.locator("#sphere").focus()
    page.keyboard.press("ArrowRight")
    assert page.evaluate("document.getElementById('sphere').toDataURL()") != before
    # A grid plan out of the rig's limits: the planner's own error, the start button off.
    page.select_option("#plan-kind", "grid")
    page.fill("#grid-arc-max", "500")
    expect()(page.locator("#plan-eta")).to_contain_text("E_PLAN", timeout=WAIT_MS)
    expect()(page.locator("#plan-eta")).to_contain_text("outside the rig's limits")
    expect()(page.locator("#plan-start")).to_be_disabled()
    page.fill("#grid-arc-max", "60")
    expect()(page.locator("#plan-total")).not_to_have_text("–", timeout=WAIT_MS)
    # Training settings are checked by the job API too.
    page.select_option("#plan-kind", "even")
    page.check("#plan-train")
    page.fill("#plan-downscale", "0")
    expect()(page.locator("#plan-eta")).to_contain_text("train.downscale must be at least 1", timeout=WAIT_MS)
    page.fill("#plan-downscale", "4")
    expect()(page.locator("#plan-train-eta")).to_contain_text("fast", timeout=WAIT_MS)
    shot(page, tmp_path, "new-scan")
    assert jobs_listed(hostd) == 0


def test_a_12_view_scan_from_the_form_fills_the_gallery_with_held_out_views_marked(page, hostd, tmp_path):
    page.click("#nav-new")
    page.wait_for_selector("#plan-form[data-ready]", timeout=90000)
    page.fill("#plan-views", "10")
    page.fill("#plan-holdout", "2")
    page.uncheck("#plan-train")
    page.fill("#plan-name", "web-gallery")
    expect()(page.locator("#plan-total")).to_have_text("12", timeout=WAIT_MS)
    page.click("#plan-start")
    expect()(page.locator("#view-photos")).to_be_visible(timeout=WAIT_MS)
    job = page.evaluate("decodeURIComponent(location.hash.split('/')[1])")
    expect()(page.locator("#photos-job")).to_have_value(job)
    tiles = page.locator("#gallery li")
    # The gallery fills while the capture runs, not only at its end.
    expect()(tiles.first).to_be_visible(timeout=WAIT_MS)
    api = hostd.api()
    try:
        seen_while_running = api.request("status", job=job)["job"]["state"]
    finally:
        api.close()
    expect()(tiles).to_have_count(12, timeout=60000)
    expect()(page.locator("#photos-count")).to_have_text("12 of 12 frames")
    expect()(page.locator("#gallery li.holdout")).to_have_count(2)
    expect()(page.locator("#gallery li.holdout").first).to_contain_text("held out")
    assert seen_while_running in ("queued", "running", "done")
    page.wait_for_function("[...document.querySelectorAll('#gallery img')].every(i => i.complete && i.naturalWidth > 0)")
    shot(page, tmp_path, "photos")
    page.locator("#gallery li button").first.click()
    expect()(page.locator("#photo-dialog")).to_be_visible()
    page.wait_for_function("document.getElementById('photo-full').naturalWidth > 0")
    assert page.evaluate("document.getElementById('photo-full').naturalWidth") == 64  # full size
    expect()(page.locator("#photo-caption")).to_contain_text("arc")
    page.keyboard.press("Escape")
    expect()(page.locator("#photo-dialog")).to_be_hidden()

    # The scans view: the job's folder, and its contact sheet once the capture is done.
    page.click("#nav-scans")
    row = page.locator(f"#jobs tbody tr[data-job='{job}']")
    expect()(row.locator("td.state")).to_have_text("done", timeout=60000)
    expect()(row.locator("td.folder")).to_contain_text("web-gallery")
    page.select_option("#sheet-job", job)
    page.wait_for_function("document.getElementById('sheet').naturalWidth > 0", timeout=WAIT_MS)
    assert page.evaluate("document.getElementById('sheet').naturalWidth") == 6 * 160  # six columns
    shot(page, tmp_path, "scans")


def test_camera_view_streams_the_simulated_camera_at_a_few_fps(page, tmp_path):
    page.click("#nav-camera")
    page.wait_for_function("Number(document.getElementById('camera-img').dataset.frames || 0) >= 4",
                           timeout=WAIT_MS)
    assert page.evaluate("document.getElementById('camera-img').naturalWidth") == 64
    expect()(page.locator("#camera-fps")).to_contain_text("fps")
    shot(page, tmp_path, "camera")
    page.uncheck("#camera-live")
    page.wait_for_timeout(600)
    frames = page.evaluate("Number(document.getElementById('camera-img').dataset.frames)")
    page.wait_for_timeout(1000)
    assert page.evaluate("Number(document.getElementById('camera-img').dataset.frames)") == frames


def _brightness(page) -> float:
    """The camera image's mean level (0-255), read back through a canvas."""
    return page.evaluate("""() => { const img = document.getElementById('camera-img');
        const c = document.createElement('canvas'); c.width = img.naturalWidth; c.height = img.naturalHeight;
        const g = c.getContext('2d'); g.drawImage(img, 0, 0);
        const d = g.getImageData(0, 0, c.width, c.height).data; let sum = 0;
        for (let i = 0; i < d.length; i += 4) sum += d[i] + d[i + 1] + d[i + 2];
        return sum / (d.length / 4 * 3); }""")


def _frames_after(page, n: int) -> None:
    page.wait_for_function(f"Number(document.getElementById('camera-img').dataset.frames || 0) >= {n}",
                           timeout=WAIT_MS)


def test_camera_settings_change_the_live_view_and_a_bad_value_changes_nothing(page, hostd, tmp_path):
    base = url_of(hostd)
    page.click("#nav-camera")
    expect()(page.locator("#cam-exposure")).to_be_enabled(timeout=WAIT_MS)
    expect()(page.locator("#camera-controls")).to_contain_text("Exposure (stops)")
    _frames_after(page, 2)
    normal = _brightness(page)
    page.fill("#cam-exposure", "-2")
    page.click("#camera-apply")
    page.wait_for_function("document.getElementById('camera-img').dataset.frames", timeout=WAIT_MS)
    frames = int(page.evaluate("document.getElementById('camera-img').dataset.frames"))
    _frames_after(page, frames + 2)  # frames taken after the change
    darker = _brightness(page)
    assert darker < normal * 0.4, (normal, darker)  # a quarter of the light, less read noise
    # Out of range: the camera's own check, shown, and nothing changed.
    page.fill("#cam-exposure", "9")
    page.click("#camera-apply")
    expect()(page.locator("#error")).to_contain_text("E_FIELD: camera setting exposure must be in [-3, 3] stops, got 9")
    expect()(page.locator("#cam-exposure")).to_have_value("-2", timeout=WAIT_MS)
    code, body = _get_json(base + "api/camera")
    assert code == 200 and body["settings"][0]["value"] == -2.0 and body["kind"] == "sim"
    for bad, message in (({"focus": 3}, "no setting 'focus' (it has: exposure)"),
                         ({"exposure": "dark"}, "exposure must be a number")):
        code, out = _post(base + "api/camera", json.dumps(bad).encode())
        assert code == 400 and out["err"] == "E_FIELD" and message in out["msg"], out
    code, out = _post(base + "api/camera", b"[1]")
    assert code == 400 and out["err"] == "E_PARSE"
    assert _get_json(base + "api/camera")[1]["settings"][0]["value"] == -2.0
    shot(page, tmp_path, "camera-settings")
    code, out = _post(base + "api/camera", json.dumps({"exposure": 0}).encode())
    assert code == 200 and out["settings"][0]["value"] == 0.0


def test_during_a_scan_the_camera_view_shows_the_scans_last_frame_and_settings_wait(page, hostd, tmp_path):
    base = url_of(hostd)
    page.click("#nav-camera")
    _frames_after(page, 1)
    api = hostd.api()
    try:
        job = api.request("start", views=60, holdout=0, train=False)["job"]  # long enough to look at
        expect()(page.locator("#camera-note")).to_contain_text(f"Job {job} is capturing", timeout=WAIT_MS)
        expect()(page.locator("#camera-note")).to_contain_text("its last frame", timeout=WAIT_MS)
        page.wait_for_function("document.getElementById('camera-img').dataset.live === 'false' && "
                               "document.getElementById('camera-img').naturalWidth === 64")
        expect()(page.locator("#camera-apply")).to_be_disabled()
        expect()(page.locator("#camera-fps")).to_have_text("paused (scan)")
        code, out = _post(base + "api/camera", json.dumps({"exposure": 1}).encode())
        assert code == 409 and out["err"] == "E_BUSY" and job in out["msg"], out
        code, out = _get_json(base + "api/camera.jpg")
        assert code == 409 and out["job"] == job and out["last"]["url"].endswith(".png"), out
        assert api.request("status", job=job)["job"]["state"] == "running"
        shot(page, tmp_path, "camera-scan")
        api.request("cancel", job=job)
        assert wait_job(api, job, timeout=60)["state"] == "cancelled"
    finally:
        api.close()
    # The capture over, the live view goes on by itself, settings usable again.
    expect()(page.locator("#camera-note")).to_be_hidden(timeout=WAIT_MS)
    page.wait_for_function("document.getElementById('camera-img').dataset.live === 'true'", timeout=WAIT_MS)
    expect()(page.locator("#camera-apply")).to_be_enabled()
    assert _get_json(base + "api/camera")[1]["settings"][0]["value"] == 0.0  # nothing changed


def _get_json(url: str) -> tuple[int, dict]:
    try:
        with urllib.request.urlopen(url, timeout=10) as res:
            return res.status, json.loads(res.read()) if "json" in res.headers.get("Content-Type", "") else {}
    except urllib.error.HTTPError as err:
        return err.code, json.loads(err.read())


def _get(url: str) -> tuple[int, dict]:
    try:
        with urllib.request.urlopen(url, timeout=10) as res:
            return res.status, {}
    except urllib.error.HTTPError as err:
        return err.code, json.loads(err.read())


def _post(url: str, data: bytes) -> tuple[int, dict]:
    req = urllib.request.Request(url, data=data, method="POST", headers={"Content-Type": "application/json"})
    try:
        with urllib.request.urlopen(req, timeout=10) as res:
            return res.status, json.loads(res.read())
    except urllib.error.HTTPError as err:
        return err.code, json.loads(err.read())


def test_bad_requests_to_the_new_views_get_clear_errors_and_serve_nothing_else(hostd, browser):
    base = url_of(hostd)
    count = jobs_listed(hostd)
    code, body = _post(base + "api/plan", b"{not json")
    assert code == 400 and body["err"] == "E_PARSE"
    code, body = _post(base + "api/plan", json.dumps({"views": 5, "holdout": -1}).encode())
    assert code == 400 and body["err"] == "E_PLAN" and "holdout" in body["msg"]
    code, body = _post(base + "api/plan", json.dumps({"views": 5, "speed": 3}).encode())
    assert code == 400 and body["err"] == "E_FIELD" and "'speed'" in body["msg"]
    code, body = _post(base + "api/plan", json.dumps({"views": 5, "train": False}).encode())
    assert code == 200 and body["total"] == 5 and len(body["poses"][0]["xyz"]) == 3
    assert jobs_listed(hostd) == count  # a plan queues nothing
    code, body = _get(base + "api/jobs/nope/frames")
    assert code == 404 and body["err"] == "E_JOB"
    api = hostd.api()
    try:
        job = api.request("start", views=2, train=False)["job"]
    finally:
        api.close()
    # Only images inside the job's own folders: no other file of the host.
    (hostd.data_dir / "secret.png").write_bytes(b"x")
    for path, err in (("scan/..%2f..%2fsecret.png", "E_FIELD"), ("scan/transforms.json", "E_FIELD"),
                      ("scan/images/none.png", "E_FILE"), ("disk/x.png", "E_FIELD")):
        code, body = _get(f"{base}api/jobs/{job}/image/{path}")
        assert code in (400, 404) and body["err"] == err, (path, code, body)
    code, body = _get(f"{base}api/jobs/{job}/image/scan/images/frame_00000.png?w=99999")
    assert code in (400, 404) and body["err"] in ("E_FIELD", "E_FILE")
    code, body = _get(f"{base}api/jobs/{job}/training")
    assert code == 409 and body["err"] == "E_STATE"
    # The preview socket names a bad request and stays open for the next.
    with live_page(browser, hostd) as pg:
        messages = pg.evaluate("""(job) => new Promise((done) => {
            const ws = new WebSocket(`ws://${location.host}/ws/preview?job=${job}`);
            const got = [];
            ws.onmessage = (m) => { got.push(m.data); if (got.length === 1) done(got); };
            ws.onclose = () => done(got);
        })""", job)
    assert json.loads(messages[0])["err"] == "E_STATE"  # a capture-only job has no previews


def test_every_view_fits_a_phone_and_keeps_the_estop_in_view(browser, hostd):
    with live_page(browser, hostd, viewport={"width": 375, "height": 667}, is_mobile=True) as pg:
        for view in ("camera", "new", "scans", "photos", "training", "preview"):
            pg.goto(url_of(hostd) + f"#{view}")
            expect()(pg.locator(f"#view-{view}")).to_be_visible()
            pg.wait_for_timeout(300)
            expect()(pg.locator("#estop")).to_be_in_viewport()
            width = pg.evaluate("document.documentElement.scrollWidth")
            assert width <= 375, f"{view} is {width} px wide on a 375 px phone"
            pg.mouse.wheel(0, 3000)
            expect()(pg.locator("#estop")).to_be_in_viewport()
        pg.goto(url_of(hostd) + "#new")
        expect()(pg.locator("#plan-total")).not_to_have_text("–", timeout=WAIT_MS)


def test_phone_screenshots_of_the_rig_camera_new_scan_scans_and_photos_views(browser, hostd, tmp_path):
    """Each view on a 390 x 844 phone (ARCSCAN_SCREENSHOTS=docs writes docs/web-phone-*.png), with
    the e-stop in view and nothing wider than the screen."""
    with live_page(browser, hostd, viewport={"width": 390, "height": 844}, is_mobile=True,
                   device_scale_factor=1) as pg:
        for view, ready in (("rig", "#rig-status.online"), ("camera", "#camera-img[data-frames]"),
                            ("new", "#plan-form[data-ready]"), ("scans", "#jobs tbody tr"),
                            ("photos", "#gallery li img")):
            pg.goto(url_of(hostd) + f"#{view}")
            pg.wait_for_selector(ready, timeout=90000)
            expect()(pg.locator("#estop")).to_be_in_viewport()
            assert pg.evaluate("document.documentElement.scrollWidth") <= 390, view
            pg.wait_for_timeout(300)
            shot(pg, tmp_path, f"phone-{'new-scan' if view == 'new' else view}", full_page=False)
