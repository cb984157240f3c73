"""What the web page's browser tests share (no tests here): Debian's chromium under Playwright,
the page's address from hostd's runtime file, a page opened and live, and screenshots (also
into $ARCSCAN_SCREENSHOTS, docs/ for the README, when set)."""

from __future__ import annotations

import os
import shutil
import time
from contextlib import contextmanager
from pathlib import Path

import pytest

from hostd.config import read_runtime
from hostd_proc import HostdProc

playwright_api = pytest.importorskip("playwright.sync_api")
CHROMIUM = shutil.which("chromium")
needs_chromium = pytest.mark.skipif(CHROMIUM is None, reason="Debian's chromium is not installed (make setup)")
WAIT_MS = 20000


@pytest.fixture(scope="module")
def browser():
    if CHROMIUM is None:
        pytest.skip("Debian's chromium is not installed (make setup)")
    with playwright_api.sync_playwright() as p:
        b = p.chromium.launch(executable_path=CHROMIUM, headless=True, args=["--no-sandbox"])
        yield b
        b.close()


def url_of(hostd: HostdProc, timeout: float = 30.0) -> str:
    """The page's address; hostd writes it just after its job API answers, so it may come later."""
    deadline = time.monotonic() + timeout
    while True:
        info = read_runtime(hostd.data_dir)
        if info and info.get("http"):
            return info["http"]
        assert time.monotonic() < deadline, f"hostd wrote no web address in {timeout:g}s: {info}"
        time.sleep(0.1)


def expect():
    return playwright_api.expect


@contextmanager
def live_page(browser, hostd: HostdProc, path: str = "", wait_ms: int = WAIT_MS, **context_args):
    """A page of hostd's web page at `path` once its WebSocket is live; a script error on the
    page fails the test."""
    context = browser.new_context(**({"viewport": {"width": 1000, "height": 900}} | context_args))
    errors: list[str] = []
    try:
        pg = context.new_page()
        pg.on("pageerror", lambda exc: errors.append(str(exc)))
        pg.goto(url_of(hostd) + path)
        pg.locator("#link").get_by_text("live").wait_for(timeout=wait_ms)
        yield pg
    finally:
        context.close()
    assert not errors, f"the page threw: {errors}"


def shot(page, tmp_path: Path, name: str, full_page: bool = True) -> None:
    page.screenshot(path=str(tmp_path / f"{name}.png"), full_page=full_page)
    out = os.environ.get("ARCSCAN_SCREENSHOTS")
    if out:
        Path(out).mkdir(parents=True, exist_ok=True)
        shutil.copy(tmp_path / f"{name}.png", Path(out) / f"web-{name}.png")
