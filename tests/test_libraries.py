"""Where panocal uses a library instead of hand-written code (issue 16 item 5): the rig layout's TOML
written by tomli-w, the point clouds by plyfile, the report pages by Jinja2 (one base template,
autoescape on) and one progress setup."""

import re
import subprocess
import sys
import tomllib
from pathlib import Path

import numpy as np
import pytest

from panocal.rigs.layout import builtin_layouts, layout_from_dict, layout_from_toml, load_layout

REPO = Path(__file__).resolve().parents[1]


# =============================================================================================
# TOML: the rig layout writer
# =============================================================================================
def _same_layout(a, b) -> bool:
    return (a.to_dict() == b.to_dict() and a.names == b.names and np.array_equal(a.centres, b.centres)
            and a.description == b.description and a.dimensions == b.dimensions and a.tolerances == b.tolerances
            and [(c.tilt_deg, c.offset_mm, c.expr) for c in a.cameras]
            == [(c.tilt_deg, c.offset_mm, c.expr) for c in b.cameras])


@pytest.mark.parametrize("name", sorted(builtin_layouts()))
def test_every_shipped_layout_round_trips_through_toml(name):
    lay = load_layout(name)
    text = lay.to_toml()
    tomllib.loads(text)  # valid TOML
    assert _same_layout(layout_from_toml(text, "round-trip"), lay)


@pytest.mark.parametrize("desc", ["two lines\nof description", 'with "quotes" and \\backslashes\\ \\n',
                                  "unicode: Ω ü 測 🚀", "tab\tand\rcarriage return and \x01 control",
                                  "'''triple''' \"\"\"quotes\"\"\"", "ends with a backslash \\"])
def test_layout_description_round_trips_through_toml(desc):
    lay = load_layout("vertical-square")
    lay = layout_from_dict(lay.to_dict() | {"description": desc}, "test")
    text = lay.to_toml()
    back = layout_from_toml(text, "round-trip")  # raised RigLayoutError (invalid TOML) on a newline before
    assert back.description == desc and _same_layout(back, lay)


def test_layout_with_numbers_and_expressions_round_trips(tmp_path):
    doc = {"format": "panocal.rig-layout", "version": 1, "name": "mixed", "dimensions": {"d": 0.125},
           "tolerances": {"tilt_deg": 0.25, "offset_mm": 3.0, "max_derotation_deg": 1.5},
           "cameras": [{"name": "a", "position": [0, 1e-9, "-2*d"], "tilt_deg": 1.0},
                       {"name": "b.c", "position": [0.1, -0.2, "d"], "offset_mm": 0.5}]}
    lay = layout_from_dict(doc, "test")
    assert _same_layout(layout_from_toml(lay.to_toml(), "round-trip"), lay)


# =============================================================================================
# PLY: point clouds through plyfile
# =============================================================================================
def _cloud(n=5, seed=0):
    rng = np.random.default_rng(seed)
    return rng.normal(size=(n, 3)), rng.integers(0, 256, (n, 3)), rng.uniform(1e-3, 1e-2, n), rng.integers(0, 9, n)


def test_ply_keeps_todays_layout_and_other_readers_read_it(tmp_path):
    from plyfile import PlyData

    from panocal.reconstruct.export import PLY_DTYPE, read_ply, write_ply

    X, col, sig, views = _cloud()
    p = write_ply(tmp_path / "p.ply", X, col, sig, views)
    data = p.read_bytes()
    head, body = data.split(b"end_header\n", 1)
    lines = head.decode("ascii").splitlines()
    assert lines[:2] == ["ply", "format binary_little_endian 1.0"]
    assert lines[2].startswith("comment panocal point cloud, rig frame, metres")
    assert lines[3:] == ["element vertex 5", "property double x", "property double y", "property double z",
                         "property uchar red", "property uchar green", "property uchar blue", "property float sigma",
                         "property uchar views"]
    assert len(body) == 5 * PLY_DTYPE.itemsize
    v = PlyData.read(str(p))["vertex"].data
    assert np.array_equal(np.stack([v["x"], v["y"], v["z"]], 1), X)
    r = read_ply(p)
    assert r.dtype == PLY_DTYPE and np.array_equal(r["red"], col[:, 0]) and np.array_equal(r["views"], views)


def test_ply_resaved_by_another_tool_reads_back(tmp_path):
    """A cloud another tool saved again (ASCII, single-precision coordinates, extra comments) keeps
    its points: the old reader took any PLY not byte-for-byte like ours as truncated or not a PLY."""
    from plyfile import PlyData, PlyElement

    from panocal.reconstruct.export import read_ply, write_ply

    X, col, sig, views = _cloud(4)
    p = write_ply(tmp_path / "p.ply", X, col, sig, views)
    v = PlyData.read(str(p))["vertex"].data
    f4 = np.dtype([(n, "<f4" if n in "xyz" else v.dtype[n]) for n in v.dtype.names])
    for text in (True, False):
        out = tmp_path / f"resaved-{text}.ply"
        PlyData([PlyElement.describe(v.astype(f4), "vertex")], text=text, byte_order="<",
                comments=["saved by MeshLab"]).write(str(out))
        r = read_ply(out)
        assert np.allclose(np.stack([r["x"], r["y"], r["z"]], 1), X, atol=1e-6)
        assert np.array_equal(r["views"], views) and np.allclose(r["sigma"], sig)


# =============================================================================================
# HTML: one base template, autoescape on
# =============================================================================================
TEMPLATES = REPO / "panocal" / "templates"
PAGE_MODULES = ["panocal/report.py", "panocal/reprocess/report.py", "calibration/report.py", "calibration/compare.py",
                "rigs/report.py", "rigs/feasibility.py", "panocal/demo.py"]
HOSTILE = '<script>alert("x")</script>'


def _no_raw_script(page: str) -> None:
    assert "<script" not in page and "&lt;script&gt;" in page


def test_every_page_extends_the_one_base_template():
    pages = [p for p in TEMPLATES.glob("*.html.j2") if p.name not in ("base.html.j2", "macros.html.j2")]
    assert len(pages) >= 5
    for p in pages:
        assert '{% extends "base.html.j2" %}' in p.read_text(), p.name
    for mod in PAGE_MODULES:  # no page writes its own head, CSS or body any more
        text = (REPO / mod).read_text().lower()
        for tag in ("<!doctype", "<html", "<head", "<style", "<body"):
            assert tag not in text, f"{mod} writes {tag}"
    import panocal

    assert (Path(panocal.__file__).parent / "templates" / "base.html.j2").is_file()  # shipped in the package


def _same_frame(page: str, title: str) -> None:
    """The base template's frame: head with the shared CSS, header with the title, footer."""
    assert page.startswith("<!doctype html>") and page.rstrip().endswith("</body></html>")
    assert 'header class="page"' in page and "figcaption { text-align: center" in page
    assert re.search(r"<title>(.*?)</title>", page).group(1) == title


def test_rig_check_page_escapes_a_hostile_layout_file_name(tmp_path):
    from panocal.io import Calibration
    from panocal.rigs.check import check_rig_calibrations
    from panocal.rigs.report import write_check_report
    from panocal.synth.camera import default_camera
    from panocal.synth.scene import SyntheticRig

    lay = load_layout("vertical-square")
    rig = SyntheticRig.from_layout(lay, default_camera(240, 240))
    cals = {n: Calibration(m, camera_name=n, image_size=(240, 240), T_rig_cam=T, rig={"layout": lay.name})
            for n, m, T in zip(rig.names, rig.models, rig.T_rig_cam)}
    from dataclasses import replace

    check = check_rig_calibrations(replace(lay, source=f"rigs/{HOSTILE}.toml"), cals)
    page = write_check_report(check, tmp_path / "check").read_text()
    _no_raw_script(page)
    _same_frame(page, "rig check: vertical-square")
    assert "passed" in page and "rig.png" in page


def test_compare_page_escapes_hostile_calibration_names(tmp_path):
    from panocal.calibration.compare import ProjectionDiff, write_compare_report

    q = np.stack(np.meshgrid(np.arange(4.0), np.arange(4.0)), -1).reshape(-1, 2) * 8
    d = ProjectionDiff(q=q, diff_px=np.linspace(0.01, 0.2, 16), R=np.eye(3), rotation_deg=0.5, step=8.0,
                       image_size=(32, 32))
    _, page = write_compare_report(d, tmp_path, HOSTILE + ".json", "b.json")
    page = page.read_text()
    _no_raw_script(page)
    _same_frame(page, "panocal compare")


def test_calibration_report_shows_a_script_file_name_as_text(tmp_path):
    from panocal.calibration.report import write_report
    from panocal.calibration.result import CalibResult, ViewResult

    v = ViewResult(file=HOSTILE + ".png", used=False, rms_px=None, corners_px=np.zeros((0, 2)), ids=np.zeros(0, int),
                   reason="board not found")
    page = write_report(CalibResult(ok=False, message=f"nothing from {HOSTILE}", views=[v], image_size=(64, 64)),
                        tmp_path / "rep").read_text()
    _no_raw_script(page)
    assert page.count("&lt;script&gt;") >= 2
    _same_frame(page, re.search(r"<title>(.*?)</title>", page).group(1))


# =============================================================================================
# progress: one setup
# =============================================================================================
def test_every_progress_display_comes_from_panocal_progress():
    """rich's Progress and its columns are set up in panocal/progress.py alone; commands ask it."""
    own = REPO / "panocal" / "progress.py"
    offenders = []
    for folder in ("panocal", "capture", "calibration", "rigs", "bench"):
        for p in (REPO / folder).rglob("*.py"):
            if p == own or ".venv" in p.parts:
                continue
            text = p.read_text()
            if re.search(r"\brich\.progress\b|\bProgress\(|\b(BarColumn|TextColumn|MofNCompleteColumn)\(", text):
                offenders.append(str(p.relative_to(REPO)))
    assert offenders == []


def test_progress_columns_of_the_one_setup():
    from rich.progress import BarColumn, TimeElapsedColumn, TimeRemainingColumn

    from panocal.progress import bar_columns

    cols = bar_columns()
    assert isinstance(cols[1], BarColumn) and isinstance(cols[-1], TimeElapsedColumn)
    cols = bar_columns("unwarp", remaining=True, field="name")
    assert isinstance(cols[3], TimeRemainingColumn) and cols[-1].text_format == "{task.fields[name]}"
