"""The web page's training and preview views in a real headless chromium, on a small job that a
real `hostd run` captures, trains, evaluates and exports (radiance children, tiny settings): the
train-PSNR curve grows while the training runs, the held-out figures and evaluation renders come
after, and the preview's frames (rendered by hostd with onnxruntime) change when dragged.

ARCSCAN_SCREENSHOTS=DIR also writes each view's screenshot there (docs/ for the README)."""

from __future__ import annotations

import json
import time
from pathlib import Path

import pytest

from hostd_proc import TEST_PIPELINE, HostdProc, wait_job
from test_web_common import WAIT_MS, browser, expect, live_page, needs_chromium, shot, url_of  # noqa: F401

pytestmark = needs_chromium
SCAN = ["--time-scale", "50", "--size", "96x72"]
PIPELINE = {**TEST_PIPELINE, "downscale": 1}
STEPS = 300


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
        return api.request("start", timeout=90, views=8, holdout=1, train={"steps": STEPS})["job"]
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

    record = _wait_done(hostd, job)
    assert record["state"] == "done", json.dumps(record)[:2000]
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


def _frame(page) -> dict:
    return page.evaluate("""() => { const c = document.getElementById('preview');
        return {frames: Number(c.dataset.frames || 0), az: Number(c.dataset.az), renderer: c.dataset.renderer,
                png: c.toDataURL()}; }""")


def test_preview_image_changes_when_dragged_and_the_renderer_can_be_switched(page, hostd, job, tmp_path):
    record = _wait_done(hostd, job)
    assert _stage(record, "export")["state"] == "done"
    page.goto(url_of(hostd) + f"#preview/{job}")
    page.locator("#link").get_by_text("live").wait_for(timeout=WAIT_MS)
    page.wait_for_function("Number(document.getElementById('preview').dataset.frames || 0) >= 1", timeout=WAIT_MS)
    first = _frame(page)
    assert first["renderer"] == "raymarcher"
    expect()(page.locator("#preview-fps")).to_contain_text("fps")
    box = page.locator("#preview").bounding_box()
    x, y = box["x"] + box["width"] / 2, box["y"] + box["height"] / 2
    page.mouse.move(x, y)
    page.mouse.down()
    for k in range(1, 11):
        page.mouse.move(x + 12 * k, y + 2 * k)
    page.mouse.up()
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
            ws.send(JSON.stringify({az: 10, w: 32, h: 24}));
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
    assert replies[6]["bytes"] > 0
