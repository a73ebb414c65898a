"""The pages and plots people look at (issue 14, items 11 and 12): the demo's mirror images say what
their red circles are, its point-cloud plot uses its colours and shows every camera, the reprocess
report's failed set has a bar, the feasibility maps keep their legend and zoom off the maps, every
image of a page has a caption, and the wizard's page fits 800 px and drives a whole rig in Chromium.

The figure tests catch the matplotlib Figure a plot function draws (``panocal.report.agg_figure`` is
where every plot is made) and check where things are on it; the page tests load the pages in
Debian's Chromium through Playwright, check them in the DOM and keep screenshots in the test's tmp
folder.
"""

import json
import os
import shutil
import types
from pathlib import Path

import cv2
import numpy as np
import pytest

import panocal.report
from panocal.io import Calibration
from panocal.rigs.layout import layout_from_toml, load_layout
from panocal.testing import PAIR_LAYOUT as PAIR  # two cameras 0.5 m apart

SIZE = 480


@pytest.fixture
def figures(monkeypatch):
    """Every Figure made through ``panocal.report.agg_figure`` while the test runs."""
    made = []
    real = panocal.report.agg_figure

    def catching(*a, **kw):
        fig = real(*a, **kw)
        made.append(fig)
        return fig

    import importlib

    mods = [importlib.import_module(m) for m in ("panocal.report", "panocal.demo", "panocal.reprocess.report",
                                                 "panocal.rigs.report", "panocal.rigs.feasibility",
                                                 "panocal.calibration.halves", "panocal.calibration.uncertainty",
                                                 "panocal.calibration.compare")]
    for mod in mods:
        monkeypatch.setattr(mod, "agg_figure", catching)   # the modules that imported it by name, too
    return made


def _overlaps(a, b) -> bool:
    return a.x0 < b.x1 and b.x0 < a.x1 and a.y0 < b.y1 and b.y0 < a.y1


# =============================================================================================
# the demo page
# =============================================================================================
def test_demo_mirror_images_say_what_the_red_circles_are():
    from panocal.demo import _overlay

    q = np.array([[10.0, 20.0], [np.nan, np.nan], [30.0, 40.0]])
    html = _overlay("images/a.png", q, 64, "a")
    caption = html.split("<figcaption>")[1].split("</figcaption>")[0]
    assert "red circles" in caption and "ground-truth points" in caption and " 2 " in caption, caption
    assert html.count("<circle ") == 2


def test_demo_point_cloud_plot_uses_its_colours_and_shows_every_camera(tmp_path, figures):
    """Errors of 5-500 mm: the colour scale spans them (few points saturate, it was capped at 100 mm),
    and all four cameras of the vertical square are marked and named (two pairs one above the other:
    only 2 of 4 showed)."""
    from panocal.demo import _plot_cloud

    rng = np.random.default_rng(0)
    X = rng.uniform(-5, 5, (2000, 3))
    err_m = np.exp(rng.normal(np.log(0.05), 1.0, len(X)))       # median 50 mm, many above 100 mm
    lay = load_layout("vertical-square")
    _plot_cloud(X, lay.centres, err_m, tmp_path / "cloud.png", names=lay.names)
    assert (tmp_path / "cloud.png").is_file()
    fig = figures[-1]
    scatters = [c for ax in fig.axes for c in ax.collections if c.get_array() is not None]
    assert scatters
    for sc in scatters:
        vmin, vmax = sc.norm.vmin, sc.norm.vmax
        mm = 1e3 * err_m
        saturated = np.mean((mm >= vmax) | (mm <= vmin))
        assert saturated < 0.05, f"{100 * saturated:.0f} % of the points at the ends of the colour scale"
    texts = " ".join(t.get_text() for ax in fig.axes for t in ax.texts)
    for n in lay.names:
        assert n in texts, texts
    # in some view every camera has its own marker
    fig.canvas.draw()
    distinct = 0
    for ax in fig.axes:
        for line in ax.get_lines():
            if line.get_marker() == "^":
                xy = ax.transData.transform(np.c_[line.get_xdata(), line.get_ydata()])
                d = np.linalg.norm(xy[:, None] - xy[None], axis=-1) + 1e9 * np.eye(len(xy))
                if len(xy) == len(lay.names) and d.min() > 8:   # px apart on the figure
                    distinct += 1
    assert distinct >= 1, "no view shows the four cameras apart"


# =============================================================================================
# the reprocess report
# =============================================================================================
def test_reprocess_report_failed_set_has_a_bar(tmp_path):
    from panocal.reprocess.report import _plot_points_per_set

    results = [types.SimpleNamespace(index=i, points=p, status=s)
               for i, (p, s) in enumerate([(5200, "done"), (0, "failed"), (4800, "done"), (5100, "skipped")])]
    _plot_points_per_set(results, tmp_path / "pps.png")
    img = cv2.imread(str(tmp_path / "pps.png"))
    red = np.all(np.abs(img.astype(int) - np.array([0x20, 0x00, 0xb0])) <= 40, axis=-1)   # #b00020, BGR
    blue = np.all(np.abs(img.astype(int) - np.array([0xd8, 0x7d, 0x3b])) <= 30, axis=-1)  # #3b7dd8
    cols = np.flatnonzero(blue.any(axis=0))
    assert red.sum() > 300, f"the failed set has no bar ({red.sum()} red pixels)"
    # the red bar sits between the first and the third blue bars, and is about as tall as a full one
    rc = np.flatnonzero(red.sum(axis=0) > 20)
    assert len(rc) and cols.min() < rc.mean() < cols.max()
    assert np.ptp(np.flatnonzero(red.any(axis=1))) > 0.6 * np.ptp(np.flatnonzero(blue.any(axis=1)))


# =============================================================================================
# the feasibility maps
# =============================================================================================
@pytest.fixture(scope="module")
def vsquare():
    from panocal.rigs.feasibility import feasibility_maps

    # one horizontal slice through two cameras, one vertical one in the critical plane
    return feasibility_maps("vertical-square", extent_m=5.0, step_m=0.25, n_azimuths=24, heights=[0.3],
                            vertical_azimuths_deg=[45.0])


def test_feasibility_legend_and_zoom_stay_off_the_maps(vsquare, figures):
    from panocal.rigs.feasibility import _plot_slice

    rng = {r.label: r for r in vsquare.ranges}
    for sl in vsquare.slices:
        figures.clear()
        png = _plot_slice(vsquare, sl, rng.get(sl.label))
        assert png[:4] == b"\x89PNG"
        fig = figures[-1]
        fig.canvas.draw()
        r = fig.canvas.get_renderer()
        maps = [ax for ax in fig.axes if ax.images]
        assert len(maps) >= 2
        for ax in maps:
            assert not ax.child_axes, f"{sl.label}: an inset covers a map"
        boxes = [ax.get_window_extent(r) for ax in maps]
        legends = list(fig.legends) + [ax.get_legend() for ax in fig.axes if ax.get_legend() is not None]
        assert legends, f"{sl.label}: no legend"
        for leg in legends:
            lb = leg.get_window_extent(r)
            for b in boxes:
                assert not _overlaps(lb, b), f"{sl.label}: the legend covers a map"
        for ax in maps:   # no note box drawn on a map either
            for t in ax.texts:
                if t.get_bbox_patch() is not None and t.get_transform() == ax.transAxes:
                    raise AssertionError(f"{sl.label}: a note on the map: {t.get_text()!r}")
        # the zoom, when there is one, is a map of its own
        titles = [ax.get_title() for ax in maps]
        if any("zoom" in t for t in titles):
            assert sum("zoom" in t for t in titles) == 2


# =============================================================================================
# pages in Chromium
# =============================================================================================
try:
    from playwright import sync_api
except ImportError:
    sync_api = None
CHROMIUM = "/usr/bin/chromium" if os.path.exists("/usr/bin/chromium") else shutil.which("chromium")
needs_chromium = pytest.mark.skipif(sync_api is None or not CHROMIUM,
                                    reason="needs playwright (pip install playwright) and Debian's chromium "
                                           "(apt-get install chromium)")
ARGS = ["--headless", "--no-sandbox", "--disable-gpu", "--disable-quic", "--no-first-run",
        "--disable-background-networking", "--disable-component-update", "--disable-sync",
        "--allow-file-access-from-files"]


@pytest.fixture
def browser(tmp_path):
    if sync_api is None or not CHROMIUM:
        pytest.skip("needs playwright (pip install playwright) and Debian's chromium (apt-get install chromium)")
    with sync_api.sync_playwright() as p:
        ctx = p.chromium.launch_persistent_context(str(tmp_path / "chromium-profile"), executable_path=CHROMIUM,
                                                   args=ARGS, headless=True, viewport={"width": 800, "height": 900})
        try:
            yield ctx
        finally:
            ctx.close()


def _page_checks(page, shot: Path, width: int = 800) -> None:
    """No sideways overflow at ``width`` px; every image loaded and captioned (in a figure with a
    figcaption); the wizard's live view and coverage plot, which change all the time, are named by
    their headings instead."""
    page.screenshot(path=str(shot), full_page=True)
    sw = page.evaluate("document.scrollingElement.scrollWidth")
    assert sw <= width, f"{shot.name}: the page is {sw} px wide at {width} px"
    imgs = page.evaluate("""Array.from(document.images).filter(i => !i.closest('[hidden]') &&
        !['live', 'coverage'].includes(i.id)).map(i => ({
        src: i.getAttribute('src'), ok: i.complete && i.naturalWidth > 0,
        caption: (i.closest('figure') && i.closest('figure').querySelector('figcaption')
                  ? i.closest('figure').querySelector('figcaption').textContent.trim() : ''),
        right: i.getBoundingClientRect().right}))""")
    assert imgs, f"{shot.name}: no image"
    for i in imgs:
        assert i["ok"], f"{shot.name}: {i['src']} did not load"
        assert len(i["caption"]) > 20, f"{shot.name}: {i['src']} has no caption"
        assert i["right"] <= width + 1, f"{shot.name}: {i['src']} sticks out of the page"


@needs_chromium
def test_rig_check_and_feasibility_pages_fit_and_caption_their_images(vsquare, browser, tmp_path):
    from panocal.rigs.check import check_rig_calibrations
    from panocal.rigs.feasibility import write_feasibility
    from panocal.rigs.report import write_check_report
    from panocal.synth.camera import default_camera
    from panocal.synth.scene import SyntheticRig

    lay = load_layout("vertical-square")
    rig = SyntheticRig.from_layout(lay, default_camera(SIZE, SIZE))
    cals = {n: Calibration(m, camera_name=n, image_size=(SIZE, SIZE), T_rig_cam=T, rig={"layout": lay.name})
            for n, m, T in zip(rig.names, rig.models, rig.T_rig_cam)}
    check_page = write_check_report(check_rig_calibrations(lay, cals), tmp_path / "check")
    write_feasibility(vsquare, tmp_path / "feas")
    page = browser.new_page()
    for url, shot in ((check_page.as_uri(), "rig-check.png"), ((tmp_path / "feas" / "index.html").as_uri(),
                                                               "feasibility.png")):
        page.goto(url)
        page.wait_for_load_state("load")
        _page_checks(page, tmp_path / shot)


def _rig_session(tmp_path, n_views=17):
    """A pair whose camera a has ``n_views`` kept moments and both cameras true calibrations."""
    from panocal.wizard.coverage import ViewCoverage
    from panocal.wizard.session import KeptView, synthetic_session
    from panocal.wizard.synthetic_board import Walk

    session = synthetic_session(tmp_path / "rig", layout=layout_from_toml(PAIR), size=SIZE, fps=10,
                                walk=Walk(hold=8, settle=2, move=0), seed=3)
    boards = session.synthetic
    shared = [p for p in boards.order["a"] if p in boards.order["b"]]
    for k in range(n_views):
        p = shared[k % len(shared)]
        images = {n: boards.image(n, p) for n in ("a", "b")}
        session.cameras["a"].views.append(KeptView(k, images["a"], np.zeros((0, 2)), np.zeros(0, int),
                                                   ViewCoverage(np.zeros((3, 8), bool)), images,
                                                   azimuth_deg=20.0 * k))
    for n in ("a", "b"):
        session.cameras[n].calibration = Calibration(boards.truth(n), camera_name=n, image_size=(SIZE, SIZE))
    return session


@needs_chromium
def test_wizard_rig_page_at_800px_lists_every_view_and_shows_the_rig(tmp_path, browser):
    """The wizard's page at 800 px: no sideways overflow; the view list has as many entries as the
    counter, none hidden in a scroll box, each with a delete button; after the rig step the rig's
    plot (captioned) and its calibration files are on the page."""
    from panocal.wizard.server import WizardServer

    from panocal.io import save_calibration
    from panocal.rigs.check import check_rig_calibrations
    from panocal.rigs.report import write_check_report

    session = _rig_session(tmp_path)
    # the rig step's outputs, as _rig_job leaves them (its fit is tested in tests/wizard/test_wizard_rig.py)
    rig_dir = tmp_path / "rig" / "rig"
    truth = session.synthetic.rig
    placed = {n: Calibration(session.cameras[n].calibration.model, camera_name=n, image_size=(SIZE, SIZE),
                             T_rig_cam=T, rig={"layout": "pair"}) for n, T in zip(truth.names, truth.T_rig_cam)}
    files = [str(save_calibration(rig_dir / f"{n}.json", c)) for n, c in placed.items()]
    check = check_rig_calibrations(session.layout, placed)
    write_check_report(check, rig_dir / "check")
    session.rig_result = {"ok": True, "message": "rig calibrated", "shared_sets": 17, "n_sets": 17,
                          "calibrated": ["a", "b"], "files": files, "plot": "/rig/rig.png", "report": "/rig/index.html",
                          "cameras": [{"camera": n, "placed": True, "sets": 17, "rms_px": 0.1,
                                       "sigma_rotation_deg": [0.01] * 3, "sigma_position_mm": [0.1] * 3,
                                       "position_m": list(T[:3, 3])} for n, T in zip(truth.names, truth.T_rig_cam)],
                          "check": {"ok": check.ok, "summary": check.summary(), "rows": check.rows(), "notes": []}}
    session.rig_version += 1
    server = WizardServer(session, "127.0.0.1", 0).start()
    try:
        page = browser.new_page()
        page.goto(server.page_url)
        page.wait_for_selector("#rig-plot", state="visible", timeout=90_000)
        page.wait_for_function("document.getElementById('rig-plot').complete && "
                               "document.getElementById('rig-plot').naturalWidth > 0", timeout=20_000)
        n = int(page.inner_text("#n-views"))
        assert n == 17
        assert page.locator("#views li").count() == n
        assert page.locator("#views li button.delete-view").count() == n
        assert page.evaluate("(() => { const v = document.getElementById('views');"
                             " return v.scrollHeight <= v.clientHeight + 1; })()"), "the view list is cut off"
        files = page.inner_text("#rig-files")
        assert str(tmp_path / "rig" / "rig" / "a.json") in files and str(tmp_path / "rig" / "rig" / "b.json") in files
        assert page.is_visible("#controls-box")
        _page_checks(page, tmp_path / "wizard-rig-800.png")
        width = page.evaluate("document.getElementById('rig-plot').getBoundingClientRect().width")
        assert width >= 700, f"the rig plot is drawn {width:.0f} px wide"
        # the detection line names the camera it is about
        page.wait_for_function("document.getElementById('detection').textContent.length > 0")
        assert "camera a" in page.inner_text("#detection") or page.inner_text("#detection").startswith("a:")
    finally:
        server.stop()
        session.close()


@pytest.mark.slow
@needs_chromium
def test_whole_rig_flow_through_the_page(tmp_path, browser):
    """Both cameras of a pair calibrated through the page with auto-capture switched on once: it goes
    on for camera b by itself; a chosen view is deleted from the list; the result plots are large;
    the rig steps run, the rig plot and the rig's files show. (Each step is also tested on its own,
    faster, in tests/wizard/test_wizard_rig.py and above.)"""
    from panocal.wizard.coverage import Criteria
    from panocal.wizard.server import WizardServer
    from panocal.wizard.session import synthetic_session
    from panocal.wizard.synthetic_board import Walk

    session = synthetic_session(tmp_path / "rig", layout=layout_from_toml(PAIR), size=SIZE, fps=20,
                                walk=Walk(hold=8, settle=2, move=0), seed=0, criteria=Criteria(min_views=10))
    server = WizardServer(session, "127.0.0.1", 0)
    session.start()
    server.start()
    shots = tmp_path / "shots"
    shots.mkdir()
    try:
        page = browser.new_page()
        page.set_viewport_size({"width": 1400, "height": 1000})
        page.goto(server.page_url)
        page.wait_for_selector("#detection:has-text('board found')", timeout=60_000)
        page.click("#auto")
        for k, n in enumerate(("a", "b")):
            page.wait_for_function(f"document.getElementById('views-camera').textContent.includes('{n}')",
                                   timeout=30_000)
            # on for camera a by the click; for camera b by itself (no click after the save)
            page.wait_for_selector("#auto:has-text('Stop auto-capture')", timeout=10_000)
            page.wait_for_function("document.querySelectorAll('#views li').length >= 3", timeout=120_000)
            if n == "a":   # delete a chosen view (the first) from the list
                first = page.locator("#views li").first.get_attribute("data-number")
                page.locator("#views li button.delete-view").first.click()
                page.wait_for_function(f"!document.querySelector('#views li[data-number=\"{first}\"]')",
                                       timeout=10_000)
            page.wait_for_function("!document.getElementById('calibrate').disabled", timeout=240_000)
            assert page.locator("#views li").count() == int(page.inner_text("#n-views"))
            page.click("#calibrate")
            page.wait_for_function("!document.getElementById('save').disabled", timeout=120_000)
            page.wait_for_function("Array.from(document.querySelectorAll('#plots img')).length === 3 && "
                                   "Array.from(document.querySelectorAll('#plots img')).every(i => i.complete && "
                                   "i.naturalWidth > 0)", timeout=30_000)
            widths = page.evaluate("Array.from(document.querySelectorAll('#plots img'))"
                                   ".map(i => i.getBoundingClientRect().width)")
            assert min(widths) >= 560, f"result plots drawn {widths} px wide"
            assert page.locator("#plots figcaption").count() == 3
            page.screenshot(path=str(shots / f"{k}-{n}-calibrated.png"), full_page=True)
            page.click("#save")
        page.wait_for_selector("#rig-plot", state="visible", timeout=240_000)
        page.wait_for_function("document.getElementById('rig-plot').naturalWidth > 0", timeout=20_000)
        assert "rig/a.json" in page.inner_text("#rig-files") and "rig/b.json" in page.inner_text("#rig-files")
        page.screenshot(path=str(shots / "9-rig.png"), full_page=True)
        s = json.loads(page.evaluate("fetch('/api/state', {headers: {'X-Panocal-Token': TOKEN}})"
                                     ".then(r => r.text())"))
        assert s["rig"]["ok"], s["rig"]
    finally:
        server.stop()
        session.close()
