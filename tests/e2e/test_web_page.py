"""The rig's web page in a real headless chromium (Playwright), against a real `hostd run` with
its embedded broker and rig-sim: rig view, scans view, e-stop, the token, a phone's width."""

from __future__ import annotations

import json
import urllib.error
import urllib.request

import pytest

from hostd_proc import HostdProc
from test_web_common import WAIT_MS, browser, expect, live_page, needs_chromium, url_of  # noqa: F401

pytestmark = needs_chromium
SIZE = ["--size", "64x48"]


@pytest.fixture(scope="module")
def hostd(tmp_path_factory):
    h = HostdProc(tmp_path_factory.mktemp("web") / "data",
                  ["--http", "127.0.0.1:0", "--time-scale", "4", *SIZE]).start()
    yield h
    h.stop()


@pytest.fixture
def page(browser, hostd):
    with live_page(browser, hostd, viewport={"width": 1000, "height": 800}) as pg:
        yield pg


def test_page_loads_with_the_rig_online(page, tmp_path):
    expect()(page.locator("#rig-status")).to_have_text("online", timeout=WAIT_MS)
    expect()(page.locator("#rig-fw")).not_to_have_text("–")
    expect()(page.locator("#estop")).to_be_visible()
    page.screenshot(path=str(tmp_path / "rig.png"), full_page=True)


def test_home_then_jog_from_the_buttons_moves_the_angles(page, tmp_path):
    page.click("#home")
    expect()(page.locator("#rig-homed")).to_have_text("yes", timeout=WAIT_MS)
    expect()(page.locator("#rig-mode")).to_have_text("idle", timeout=WAIT_MS)
    arc0 = float(page.locator("#rig-arc").inner_text())
    table0 = float(page.locator("#rig-table").inner_text())
    page.fill("#step", "10")
    page.click("#arc-plus")
    expect()(page.locator("#rig-arc")).to_have_text(f"{arc0 + 10:.2f}", timeout=WAIT_MS)
    page.click("#table-plus")
    expect()(page.locator("#rig-table")).to_have_text(f"{table0 + 10:.2f}", timeout=WAIT_MS)
    # Out of the rig's limits: refused with the rig's error, nothing moves.
    page.fill("#goto-arc", "500")
    page.click("#goto button[type=submit]")
    expect()(page.locator("#error")).to_contain_text("E_RANGE", timeout=WAIT_MS)
    expect()(page.locator("#rig-arc")).to_have_text(f"{arc0 + 10:.2f}")
    page.screenshot(path=str(tmp_path / "rig-jogged.png"), full_page=True)


def test_a_scan_started_from_the_form_shows_in_the_list_and_cancels(page, tmp_path):
    page.click("#nav-scans")
    expect()(page.locator("#view-scans")).to_be_visible()
    page.fill("#views", "12")
    page.fill("#holdout", "1")
    page.click("#new-scan button[type=submit]")
    row = page.locator("#jobs tbody tr").first
    expect()(row.locator("td").nth(2)).to_contain_text("/13", timeout=WAIT_MS)
    expect()(row).to_contain_text("capture", timeout=WAIT_MS)
    page.screenshot(path=str(tmp_path / "scans.png"), full_page=True)
    row.get_by_role("button", name="cancel").click()
    expect()(row.locator("td.state")).to_have_text("cancelled", timeout=WAIT_MS)
    expect()(page.locator("#error")).to_be_hidden()
    # A bad value is refused with the job API's error and queues nothing.
    count = page.locator("#jobs tbody tr").count()
    page.fill("#views", "0")
    page.evaluate("document.getElementById('views').removeAttribute('min')")
    page.click("#new-scan button[type=submit]")
    expect()(page.locator("#error")).to_contain_text("E_", timeout=WAIT_MS)
    assert page.locator("#jobs tbody tr").count() == count


def test_estop_from_the_page_stops_a_running_move(page, tmp_path):
    if page.locator("#rig-homed").inner_text() != "yes":  # on its own, without the homing test
        page.click("#home")
    expect()(page.locator("#rig-homed")).to_have_text("yes", timeout=WAIT_MS)
    expect()(page.locator("#rig-mode")).to_have_text("idle", timeout=WAIT_MS)
    page.fill("#goto-arc", "-80")
    page.fill("#goto-table", "170")
    page.click("#goto button[type=submit]")
    expect()(page.locator("#rig-mode")).to_have_text("moving", timeout=WAIT_MS)
    page.click("#estop")
    expect()(page.locator("#rig-mode")).to_have_text("estop", timeout=WAIT_MS)
    assert float(page.locator("#rig-table").inner_text()) < 169
    page.click("#reset")
    expect()(page.locator("#rig-mode")).not_to_have_text("estop", timeout=WAIT_MS)


def test_phone_viewport_shows_the_estop(browser, hostd, tmp_path):
    context = browser.new_context(viewport={"width": 375, "height": 667}, is_mobile=True)
    try:
        pg = context.new_page()
        pg.goto(url_of(hostd) + "#scans")
        expect()(pg.locator("#estop")).to_be_in_viewport()
        pg.mouse.wheel(0, 2000)
        expect()(pg.locator("#estop")).to_be_in_viewport()
        assert pg.evaluate("document.documentElement.scrollWidth") <= 375
        pg.screenshot(path=str(tmp_path / "phone.png"))
    finally:
        context.close()


def test_token_protected_listener_refuses_a_request_without_the_token(browser, tmp_path):
    token = tmp_path / "token"
    token.write_text("s3cret-token\n")
    token.chmod(0o600)
    config = tmp_path / "hostd.toml"
    config.write_text(f'[pipeline]\ntrain = false\n[http]\nlisten = "127.0.0.1:0"\n'
                      f'token_file = "{token}"\n')
    h = HostdProc(tmp_path / "data", ["--config", str(config), "--http", "127.0.0.1:0", *SIZE]).start()
    try:
        base = url_of(h)
        for path in ("", "api/state", "static/app.js", "api/camera.jpg", "api/camera", "api/new-scan",
                     "api/jobs/x/frames", "api/jobs/x/mesh.bin"):
            with pytest.raises(urllib.error.HTTPError) as err:
                urllib.request.urlopen(base + path, timeout=10)
            assert err.value.code == 401
            assert json.loads(err.value.read())["err"] == "E_AUTH"
        for path in ("api/rig/estop", "api/plan", "api/jobs", "api/camera"):
            req = urllib.request.Request(base + path, data=b'{"views": 4}', method="POST")
            with pytest.raises(urllib.error.HTTPError) as err:
                urllib.request.urlopen(req, timeout=10)
            assert err.value.code == 401
        from websockets.exceptions import InvalidStatus
        from websockets.sync.client import connect

        ws_base = base.replace("http", "ws", 1)
        for path in ("ws", "ws/preview?job=x", "ws/preview?job=x&token=wrong"):
            with pytest.raises(InvalidStatus):
                connect(ws_base + path, open_timeout=10).close()
        context = browser.new_context()
        pg = context.new_page()
        pg.goto(base + "?token=wrong")
        assert "E_AUTH" in pg.content()
        pg.goto(base + "?token=s3cret-token")
        pg.locator("#link").get_by_text("live").wait_for(timeout=WAIT_MS)
        expect()(pg.locator("#rig-status")).to_have_text("online", timeout=WAIT_MS)
        context.close()
    finally:
        h.stop()
