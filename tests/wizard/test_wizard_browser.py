"""The calibration wizard in a real headless browser: a full synthetic calibration through the page.

Debian's Chromium driven by Playwright (``apt-get install chromium``, ``pip install playwright``;
no ``playwright install``: the machine is offline). Skipped, with the reason, when either is missing.
Screenshots of every step are written to the test's tmp folder and checked for what matters: the
live view is an image with corners drawn in the overlay colours, the coverage plot has filled cells,
the parameter table with uncertainties is visible, and the saved file loads.
"""

import os
import shutil

import cv2
import numpy as np
import pytest

sync_api = pytest.importorskip("playwright.sync_api", reason="playwright is not installed (pip install playwright)")

CHROMIUM = "/usr/bin/chromium" if os.path.exists("/usr/bin/chromium") else shutil.which("chromium")
if not CHROMIUM:
    pytest.skip("Debian's chromium is not installed (apt-get install chromium)", allow_module_level=True)

from panocal.io import load_calibration  # noqa: E402
from panocal.wizard import draw  # noqa: E402
from panocal.wizard.session import synthetic_session  # noqa: E402
from panocal.wizard.synthetic_board import Walk  # noqa: E402
from tests.wizard.wizard_client import serving  # noqa: E402

ARGS = ["--headless", "--no-sandbox", "--disable-gpu", "--disable-quic", "--no-first-run",
        "--disable-background-networking", "--disable-component-update", "--disable-sync"]
SIZE = 480


def _rgb(bgr):
    return np.array(bgr[::-1], dtype=int)


def _count(img_bgr: np.ndarray, colour_bgr, tol: int) -> int:
    """Pixels within ``tol`` of a colour (screenshots are PNG; the live view went through JPEG)."""
    return int(np.all(np.abs(img_bgr.astype(int) - np.array(colour_bgr, int)) <= tol, axis=-1).sum())


def _shot(element, path) -> np.ndarray:
    png = element.screenshot(path=str(path))
    return cv2.imdecode(np.frombuffer(png, np.uint8), cv2.IMREAD_COLOR)


@pytest.fixture
def wizard(tmp_path):
    session = synthetic_session(tmp_path / "out", size=SIZE, fps=20, walk=Walk(hold=8, settle=2, move=0), seed=0)
    with serving(session) as server:
        yield session, server.page_url


@pytest.fixture
def page(tmp_path):
    with sync_api.sync_playwright() as p:
        ctx = p.chromium.launch_persistent_context(str(tmp_path / "chromium-profile"), executable_path=CHROMIUM,
                                                   args=ARGS, headless=True, viewport={"width": 1400, "height": 1000})
        try:
            yield ctx.new_page()
        finally:
            ctx.close()


def test_full_synthetic_calibration_through_the_page(wizard, page, tmp_path):
    session, url = wizard
    shots = tmp_path / "screenshots"
    shots.mkdir()
    page.goto(url)
    page.wait_for_selector("#detection:has-text('board found')", timeout=30_000)
    page.screenshot(path=str(shots / "0-open.png"), full_page=True)
    assert page.is_disabled("#calibrate") and page.is_disabled("#save")
    assert "missing:" in page.inner_text("#missing")

    # an action that cannot be done shows its one-line error on the page (post(): the page's own, with the token)
    page.evaluate("post('/api/save')")
    page.wait_for_selector("#error:has-text('nothing to save')", timeout=5_000)
    assert "\n" not in page.inner_text("#error")

    page.click("#auto")
    page.wait_for_selector("#auto:has-text('Stop auto-capture')", timeout=5_000)
    assert page.is_hidden("#error")  # a successful action clears it
    page.wait_for_function("Number(document.getElementById('n-views').textContent) >= 3", timeout=30_000)

    # the live view: a real image with the detected corners drawn in the overlay colours
    for k in range(20):
        live = _shot(page.locator("#live"), shots / "1-live.png")
        overlay = _count(live, draw.STEADY, 60) + _count(live, draw.MOVING, 60)
        if overlay > 80:
            break
        page.wait_for_timeout(250)
    assert live.shape[0] > 300 and live.std() > 20, "the live view is blank"
    assert overlay > 80, f"no corners drawn on the live view ({overlay} overlay pixels)"
    assert _count(live, draw.TARGET, 60) > 50, "no target cell on the live view"
    # the coverage plot: filled cells
    cov = _shot(page.locator("#coverage"), shots / "2-coverage.png")
    assert _count(cov, draw.FULL, 16) + _count(cov, draw.FILLED, 16) > 1500, "no filled cells in the coverage plot"
    page.screenshot(path=str(shots / "3-capturing.png"), full_page=True)

    page.wait_for_function("!document.getElementById('calibrate').disabled", timeout=60_000)
    assert "coverage suffices" in page.inner_text("#missing")
    page.click("#calibrate")
    page.wait_for_selector("#params tbody tr", state="visible", timeout=60_000)
    page.wait_for_function("!document.getElementById('save').disabled", timeout=30_000)
    rows = {r.split("\t")[0]: r.split("\t") for r in page.inner_text("#params tbody").splitlines()}
    for name in ("xi", "b_over_a", "f", "cx", "cy"):
        assert name in rows and rows[name][2].startswith("\u00b1"), rows
    truth = session.synthetic.truth("cam")
    assert abs(float(rows["f"][1]) - truth.f) < 4 * float(rows["f"][2].lstrip("\u00b1 "))
    assert "calibrated:" in page.inner_text("#result-message")
    page.wait_for_function("Array.from(document.querySelectorAll('#plots img')).length === 3 && "
                           "Array.from(document.querySelectorAll('#plots img')).every(i => i.complete && "
                           "i.naturalWidth > 0)", timeout=20_000)
    table = _shot(page.locator("#params"), shots / "4-params.png")
    assert table.shape[0] > 200 and table.std() > 20
    page.screenshot(path=str(shots / "5-results.png"), full_page=True)

    page.click("#save")
    page.wait_for_selector("#saved:has-text('saved to')", timeout=10_000)
    path = tmp_path / "out" / "cam.json"
    assert path.is_file() and str(path) in page.inner_text("#saved")
    cal = load_calibration(path)
    assert abs(cal.model.f - truth.f) < 4 * cal.sigma["f"]
    page.screenshot(path=str(shots / "6-saved.png"), full_page=True)
    assert page.is_hidden("#error")
    assert len(list(shots.glob("*.png"))) == 7
