"""The web page's training and preview views in a real headless chromium, on a small job that a
real `hostd run` captures, trains, evaluates and exports (radiance children, tiny settings): the
train-PSNR curve grows while the training runs, the held-out figures and evaluation renders come
after, the preview's frames (rendered by hostd with onnxruntime) change when dragged, and the
job's mesh (its mesh stage's PLY) shows in the scans view's WebGL viewer, turning when dragged.

ARCSCAN_SCREENSHOTS=DIR also writes each view's screenshot there (docs/ for the README)."""

from __future__ import annotations

import json
import time
import urllib.error
import urllib.request
from pathlib import Path

import numpy as np
import pytest

from hostd.web.mesh import decode_header
from hostd_proc import TEST_PIPELINE, HostdProc, wait_job
from test_web_common import WAIT_MS, browser, expect, live_page, needs_chromium, shot, url_of  # noqa: F401

pytestmark = needs_chromium
SCAN = ["--time-scale", "50", "--size", "96x72"]
PIPELINE = {**TEST_PIPELINE, "downscale": 1}
STEPS = 80  # a few seconds of training: still several progress points for the curve


@pytest.fixture(scope="module")
def hostd(tmp_path_factory):
    h = HostdProc(tmp_path_factory.mktemp("webtrain") / "data", ["--http", "127.0.0.1:0", *SCAN],
                  pipeline=PIPELINE).start()
    yield h
    h.stop()


@pytest.fixture(scope="module")
def job(hostd):
    api = hostd.api()
    try:
        # A coloured mesh after the export, for the scans view's viewer (a coarse grid; a low
        # threshold, since a few steps' field is faint).
        return api.request("start", timeout=90, views=8, holdout=1, train={
            "steps": STEPS, "mesh": {"format": "ply", "resolution": 48, "threshold": 1}})["job"]
    finally:
        api.close()


@pytest.fixture
def page(browser, hostd):
    with live_page(browser, hostd, wait_ms=30000) as pg:
        yield pg


def _record(hostd: HostdProc, job: str) -> dict:
    api = hostd.api()
    try:
        return api.request("status", job=job)["job"]
    finally:
        api.close()


def _wait_done(hostd: HostdProc, job: str) -> dict:
    api = hostd.api()
    try:
        return wait_job(api, job, timeout=600)
    finally:
        api.close()


def _stage(record: dict, name: str) -> dict:
    return next(s for s in record["stages"] if s["name"] == name)


def _wait_stage(hostd: HostdProc, job: str, name: str, timeout: float = 300) -> dict:
    """The job's record once its stage `name` has ended (the export goes on after the evaluation)."""
    deadline = time.monotonic() + timeout
    while True:
        record = _record(hostd, job)
        if _stage(record, name)["state"] not in ("pending", "running") or record["state"] in ("failed", "cancelled"):
            return record
        assert time.monotonic() < deadline, f"stage {name} of {job} did not end in {timeout:g}s: {record}"
        time.sleep(0.3)


def _points(page) -> int:
    return int(page.evaluate("Number(document.getElementById('curve').dataset.points || 0)"))


def test_training_view_draws_the_curve_live_then_the_held_out_figures_and_renders(page, hostd, job, tmp_path):
    page.goto(url_of(hostd) + f"#training/{job}")
    page.locator("#link").get_by_text("live").wait_for(timeout=WAIT_MS)
    expect()(page.locator("#training-job")).to_have_value(job)
    # Points arrive while the training runs, with no reload of the page.
    deadline = time.monotonic() + 300
    seen: list[int] = []
    while time.monotonic() < deadline:
        points = _points(page)
        train = _stage(_record(hostd, job), "train")
        if train["state"] == "running" and points and (not seen or points > seen[-1]):
            seen.append(points)
        if len(seen) >= 2 or train["state"] not in ("pending", "running"):
            break
        time.sleep(0.3)
    assert len(seen) >= 2, f"the curve did not grow during the training: {seen}"
    expect()(page.locator("#train-psnr")).to_contain_text("dB")
    shot(page, tmp_path, "training-live")

    # The held-out figures and renders come with the evaluation; the previews' export goes on
    # meanwhile (the preview test waits for it).
    record = _wait_stage(hostd, job, "evaluate")
    assert _stage(record, "evaluate")["state"] == "done", json.dumps(record)[:2000]
    expect()(page.locator("#eval-psnr")).to_have_text(f"{record['psnr']:.2f} dB", timeout=WAIT_MS)
    expect()(page.locator("#eval-ssim")).to_have_text(f"{record['ssim']:.3f}")
    renders = page.locator("#renders li img")
    expect()(renders).to_have_count(len(list((Path(record["run_dir"]) / "renders").glob("*.png"))),
                                    timeout=WAIT_MS)
    assert renders.count() >= 1
    page.wait_for_function("[...document.querySelectorAll('#renders img')].every(i => i.complete && i.naturalWidth > 0)")
    expect()(page.locator("#renders li").first).to_contain_text("dB")
    # The whole run's curve (from its metrics) once it is done: the last step is there.
    assert _points(page) >= 2
    shot(page, tmp_path, "training")


def _drag(page, selector: str, dx: float, dy: float) -> tuple[float, float]:
    """Drag from the middle of `selector` by ten steps of (dx, dy) pixels; returns the middle."""
    box = page.locator(selector).bounding_box()
    x, y = box["x"] + box["width"] / 2, box["y"] + box["height"] / 2
    page.mouse.move(x, y)
    page.mouse.down()
    for k in range(1, 11):
        page.mouse.move(x + dx * k, y + dy * k)
    page.mouse.up()
    return x, y


def _frame(page) -> dict:
    return page.evaluate("""() => { const c = document.getElementById('preview');
        return {frames: Number(c.dataset.frames || 0), az: Number(c.dataset.az), renderer: c.dataset.renderer,
                png: c.toDataURL()}; }""")


def test_preview_image_changes_when_dragged_and_the_renderer_can_be_switched(page, hostd, job, tmp_path):
    record = _wait_stage(hostd, job, "export")  # the mesh stage may still run
    assert _stage(record, "export")["state"] == "done", json.dumps(record)[:2000]
    page.goto(url_of(hostd) + f"#preview/{job}")
    page.locator("#link").get_by_text("live").wait_for(timeout=WAIT_MS)
    page.wait_for_function("Number(document.getElementById('preview').dataset.frames || 0) >= 1", timeout=WAIT_MS)
    first = _frame(page)
    assert first["renderer"] == "raymarcher"
    expect()(page.locator("#preview-fps")).to_contain_text("fps")
    _drag(page, "#preview", 12, 2)
    page.wait_for_function(f"Number(document.getElementById('preview').dataset.az) !== {first['az']}",
                           timeout=WAIT_MS)
    page.wait_for_timeout(500)  # the last view asked for lands
    dragged = _frame(page)
    assert dragged["frames"] > first["frames"]
    assert dragged["png"] != first["png"], "the view did not change when dragged"
    shot(page, tmp_path, "preview")
    # The keyboard orbits too (focus the canvas, arrow keys).
    page.locator("#preview").focus()
    page.keyboard.press("ArrowLeft")
    page.wait_for_function(f"Number(document.getElementById('preview').dataset.az) !== {dragged['az']}",
                           timeout=WAIT_MS)
    for renderer in ("volume", "avr"):
        page.select_option("#preview-renderer", renderer)
        page.wait_for_function(f"document.getElementById('preview').dataset.renderer === '{renderer}'",
                               timeout=60000)
        expect()(page.locator("#preview-fps")).to_contain_text(renderer)
    assert not page.locator("#error").is_visible()
    # Bad view requests are named and the socket goes on with the next good one.
    replies = page.evaluate("""(job) => new Promise((done) => {
        const ws = new WebSocket(`ws://${location.host}/ws/preview?job=${job}`);
        const got = [];
        ws.onopen = () => {
            for (const bad of ['{"w": 5000}', '{"renderer": "nerf"}', '{"el": 120}', '{"az": 1, "zoom": 2}', 'nope'])
                ws.send(bad);
            ws.send(JSON.stringify({az: 10, w: 32, h: 24, seq: 41}));
        };
        ws.onmessage = (m) => {
            got.push(typeof m.data === 'string' ? JSON.parse(m.data) : {bytes: m.data.size});
            if (got.length === 7) { ws.close(); done(got); }
        };
    })""", job)
    errors = [r.get("msg", "") for r in replies[:5]]
    assert [r.get("err") for r in replies[:5]] == ["E_FIELD"] * 4 + ["E_PARSE"], replies
    assert "w must be 16-640 pixels" in errors[0] and "renderer must be one of" in errors[1]
    assert "el must be degrees in [-89, 89]" in errors[2] and "'zoom'" in errors[3]
    assert replies[5]["type"] == "frame" and (replies[5]["w"], replies[5]["h"]) == (32, 24)
    assert replies[5]["seq"] == 41  # which view a frame answers (the page keeps two in flight)
    assert {"rays", "cull", "graph", "compose", "encode"} <= set(replies[5]["stages"])
    assert replies[6]["bytes"] > 0


def _mesh_pixels(page) -> dict:
    """The mesh canvas: how many pixels differ from the background, the mean colour of those
    well inside the part (not blended with the background at its edges), and the image."""
    return page.evaluate("""() => { const c = document.getElementById('mesh');
        const t = document.createElement('canvas'); t.width = c.width; t.height = c.height;
        const g = t.getContext('2d'); g.drawImage(c, 0, 0);
        const d = g.getImageData(0, 0, t.width, t.height).data; let ink = 0, core = 0; const sum = [0, 0, 0];
        for (let i = 0; i < d.length; i += 4) {
            const diff = Math.abs(d[i] - 247) + Math.abs(d[i + 1] - 247) + Math.abs(d[i + 2] - 247);
            if (diff > 24) ink++;
            if (diff > 240) { core++; for (let k = 0; k < 3; k++) sum[k] += d[i + k]; }
        }
        return {ink, total: d.length / 4, mean: sum.map((v) => v / Math.max(core, 1)), png: c.toDataURL(),
                draws: Number(c.dataset.draws || 0)}; }""")


def _chroma(rgb) -> list[float]:
    return [v / sum(rgb) for v in rgb]


def test_scans_view_shows_the_jobs_mesh_in_a_3d_viewer_that_orbits_and_zooms(page, hostd, job, tmp_path):
    record = _wait_done(hostd, job)
    assert record["state"] == "done" and record["mesh"], json.dumps(record)[:2000]
    page.goto(url_of(hostd) + f"#scans/{job}")
    page.locator("#link").get_by_text("live").wait_for(timeout=WAIT_MS)
    expect()(page.locator("#mesh-job")).to_have_value(job, timeout=WAIT_MS)
    expect()(page.locator("#mesh-note")).to_contain_text("mm, vertex colours", timeout=WAIT_MS)
    expect()(page.locator("#mesh-note")).to_contain_text(f"{record['mesh']['faces']} faces")
    expect()(page.locator("#mesh-file")).to_have_text(record["mesh"]["path"])
    page.locator("#mesh").scroll_into_view_if_needed()
    first = _mesh_pixels(page)
    assert first["draws"] >= 1
    assert 0.02 * first["total"] < first["ink"] < 0.95 * first["total"], first["ink"]  # the part, on the background
    assert page.evaluate("document.getElementById('mesh').dataset.colours") == "true"
    x, y = _drag(page, "#mesh", 15, 4)
    page.wait_for_function("Number(document.getElementById('mesh').dataset.az) !== 30")
    dragged = _mesh_pixels(page)
    assert dragged["png"] != first["png"], "the mesh did not turn when dragged"
    assert dragged["ink"] > 0.02 * dragged["total"]
    page.mouse.move(x, y)
    page.mouse.wheel(0, -600)
    page.wait_for_function("Number(document.getElementById('mesh').dataset.zoom) > 1")
    zoomed = _mesh_pixels(page)
    assert zoomed["ink"] > dragged["ink"], (dragged["ink"], zoomed["ink"])  # nearer: bigger
    page.locator("#mesh").focus()
    page.keyboard.press("ArrowLeft")
    az = float(page.evaluate("document.getElementById('mesh').dataset.az"))
    page.keyboard.press("ArrowRight")
    assert float(page.evaluate("document.getElementById('mesh').dataset.az")) == az + 10
    shot(page, tmp_path, "mesh")
    # The served mesh is the stage's own file, in mm; a job without one is refused by name.
    with urllib.request.urlopen(url_of(hostd) + f"api/jobs/{job}/mesh.bin", timeout=30) as res:
        data = res.read()
    head = decode_header(data)
    assert head["faces"] == record["mesh"]["faces"] and head["colours"] and head["unit"] == "mm"
    # The part is drawn in the file's vertex colours (light scales them and keeps their hue),
    # not the viewer's plain grey (0.72, 0.74, 0.78): the drawn mean has the file's hue and a
    # brightness the lights can give it.
    rgba = np.frombuffer(data[-head["vertices"] * 4:], np.uint8).reshape(-1, 4)
    file_chroma = _chroma(rgba[:, :3].astype(float).mean(axis=0))
    drawn = _chroma(first["mean"])
    assert max(abs(a - b) for a, b in zip(drawn, file_chroma)) < 0.02, (drawn, file_chroma)
    light = sum(first["mean"]) / float(rgba[:, :3].astype(float).mean(axis=0).sum())
    assert 0.3 < light < 1.15, light  # the lights' range (ambient 0.35 to 1.1 at most)
    try:
        urllib.request.urlopen(url_of(hostd) + "api/jobs/nope/mesh.bin", timeout=10)
        raise AssertionError("a mesh of an unknown job was served")
    except urllib.error.HTTPError as err:
        assert err.code == 404 and json.loads(err.read())["err"] == "E_JOB"


def test_phone_screenshots_of_the_training_preview_and_mesh_views(browser, hostd, job, tmp_path):
    """The trained job's views on a 390 x 844 phone (ARCSCAN_SCREENSHOTS=docs writes
    docs/web-phone-*.png), the e-stop in view and nothing wider than the screen."""
    record = _wait_done(hostd, job)
    assert record["state"] == "done", json.dumps(record)[:2000]
    with live_page(browser, hostd, viewport={"width": 390, "height": 844}, is_mobile=True,
                   device_scale_factor=1) as pg:
        for view, ready in (("training", "#renders li img"), ("preview", "#preview[data-frames]"),
                            ("scans", "#mesh[data-draws]")):
            pg.goto(url_of(hostd) + f"#{view}/{job}")
            pg.wait_for_selector(ready, timeout=WAIT_MS, state="attached")
            if view == "scans":
                pg.evaluate("document.getElementById('mesh-file').scrollIntoView({block: 'end'})")
            expect()(pg.locator("#estop")).to_be_in_viewport()
            assert pg.evaluate("document.documentElement.scrollWidth") <= 390, view
            pg.wait_for_timeout(300)
            shot(pg, tmp_path, f"phone-{'mesh' if view == 'scans' else view}", full_page=False)
