"""``panocal compare``: the difference in projection between two calibrations of one camera after the
best-fitting rotation (issue 15 item 6), as mrcal's ``mrcal-show-projection-diff``."""

from __future__ import annotations

import dataclasses
import json

import numpy as np
import pytest
from scipy.spatial.transform import Rotation

from panocal.calibration.compare import CompareError, compare_calibrations, projection_difference
from panocal.io import save_calibration
from panocal.io.calibfile import Calibration
from panocal.models import HyperbolicCamera, PanoramaCamera
from panocal.testing import assert_one_line, run_panocal

SIZE = (640, 480)
A = HyperbolicCamera(a=0.03, b=0.025, f=400.0, cx=319.5, cy=239.5, rim_radius=0.03, hole_radius=20.0)


class Rotated:
    """A's camera turned by ``R`` (B's frame = R @ A's frame): project_B(p) = project_A(R^T p)."""

    def __init__(self, model, R):
        self.model, self.R = model, np.asarray(R, float)

    def project(self, p, check=True):
        return self.model.project(np.asarray(p) @ self.R, check=check)

    def unproject(self, q):
        return self.model.unproject(q) @ self.R.T


def test_identical_calibrations_differ_by_zero():
    d = projection_difference(A, A, SIZE)
    s = d.stats()
    assert s["n"] > 300 and s["n_unseen"] == 0
    assert s["max_px"] < 1e-8 and s["rotation_deg"] < 1e-8
    # only A's valid area is sampled: inside the rim circle, outside the hole
    r = np.linalg.norm(d.q - [A.cx, A.cy], axis=1)
    assert r.max() <= A.rim_image_radius + 1e-6 and r.min() >= A.hole_radius


def test_known_rotation_is_recovered_and_leaves_no_difference():
    R_true = Rotation.from_rotvec(np.radians([0.8, -0.5, 1.5])).as_matrix()
    d = projection_difference(A, Rotated(A, R_true), SIZE)
    angle = np.degrees(np.linalg.norm(Rotation.from_matrix(d.R @ R_true.T).as_rotvec()))
    assert angle < 1e-6, angle
    assert d.stats()["rotation_deg"] == pytest.approx(np.degrees(np.linalg.norm(np.radians([0.8, -0.5, 1.5]))),
                                                      abs=1e-6)
    finite = np.isfinite(d.diff_px)
    assert finite.mean() > 0.9 and d.diff_px[finite].max() < 1e-6


def test_one_percent_focal_length_grows_with_radius_as_the_pinhole_says():
    # the ideal hyperbolic camera images q = c + f * (x/z, y/z) of the ray's point on the mirror, seen
    # from the second focus: scaling f by 1.01 moves every pixel radially by 0.01 * its radius, and no
    # rotation can undo a radial scale
    B = dataclasses.replace(A, f=A.f * 1.01)
    d = projection_difference(A, B, SIZE)
    r = np.linalg.norm(d.q - [A.cx, A.cy], axis=1)
    expected = 0.01 * r
    assert np.all(np.isfinite(d.diff_px))
    assert np.max(np.abs(d.diff_px - expected)) < 0.03, np.max(np.abs(d.diff_px - expected))
    assert d.stats()["rotation_deg"] < 0.05
    assert d.stats()["max_px"] == pytest.approx(0.01 * r.max(), rel=0.02)
    # the difference grows with radius: correlated with it almost perfectly
    assert np.corrcoef(r, d.diff_px)[0, 1] > 0.999


def test_rotation_and_focal_change_together_are_told_apart():
    # B = A turned by a known rotation AND with f + 1 %: the rotation is fitted away, the 1 % stays
    R_true = Rotation.from_rotvec(np.radians([0.3, 0.6, -2.0])).as_matrix()
    B = Rotated(dataclasses.replace(A, f=A.f * 1.01), R_true)
    d = projection_difference(A, B, SIZE)
    angle = np.degrees(np.linalg.norm(Rotation.from_matrix(d.R @ R_true.T).as_rotvec()))
    assert angle < 0.05, angle
    finite = np.isfinite(d.diff_px)
    r = np.linalg.norm(d.q - [A.cx, A.cy], axis=1)[finite]
    assert finite.mean() > 0.9
    assert np.max(np.abs(d.diff_px[finite] - 0.01 * r)) < 0.05


def test_different_models_or_sizes_are_one_clear_error():
    ca = Calibration(model=A, image_size=SIZE)
    with pytest.raises(CompareError, match="different image sizes"):
        compare_calibrations("a.json", ca, "b.json", Calibration(model=A, image_size=(800, 600)))
    pano = PanoramaCamera(f_s=100.0, eta_top=0.5, width=640.0, height=480.0)
    with pytest.raises(CompareError, match="different camera models"):
        compare_calibrations("a.json", ca, "b.json", Calibration(model=pano, image_size=SIZE))


def test_cli_writes_the_map_and_prints_the_figures(tmp_path):
    save_calibration(tmp_path / "before.json", Calibration(model=A, image_size=SIZE, camera_name="a"))
    save_calibration(tmp_path / "after.json",
                     Calibration(model=dataclasses.replace(A, f=A.f * 1.01), image_size=SIZE, camera_name="a"))
    res = run_panocal(tmp_path, "compare", "before.json", "after.json", "-o", "cmp")
    assert res.returncode == 0, res.stderr
    assert "internal error" not in res.stderr and "Traceback" not in res.stderr
    assert "median" in res.stdout and "95%" in res.stdout and "max" in res.stdout and "rotation" in res.stdout
    png = tmp_path / "cmp" / "diff.png"
    assert png.read_bytes()[:8] == b"\x89PNG\r\n\x1a\n"
    page = (tmp_path / "cmp" / "index.html").read_text(encoding="utf-8")
    assert 'src="diff.png"' in page and "95th percentile" in page
    # the printed max is the physics' 1 % of the largest sampled radius (~1.6 px here)
    res = run_panocal(tmp_path, "compare", "before.json", "after.json", "--json")
    s = json.loads(res.stdout)
    assert 1.4 < s["max_px"] < 1.7 and s["median_px"] > 0.5


def test_cli_different_image_sizes_is_one_line(tmp_path):
    save_calibration(tmp_path / "a.json", Calibration(model=A, image_size=SIZE))
    save_calibration(tmp_path / "b.json", Calibration(model=A, image_size=(800, 600)))
    assert_one_line(run_panocal(tmp_path, "compare", "a.json", "b.json"), "a.json", "b.json", "image sizes")
    assert_one_line(run_panocal(tmp_path, "compare", "a.json", "missing.json"), "missing.json")
    assert_one_line(run_panocal(tmp_path, "compare", "a.json", "a.json", "--step", "nan"), "--step")
    (tmp_path / "f").write_text("x")
    assert_one_line(run_panocal(tmp_path, "compare", "a.json", "a.json", "-o", "f"), "-o", "f")
    # a path that looks like rich markup is printed as it is
    save_calibration(tmp_path / "[red]x.json", Calibration(model=A, image_size=SIZE))
    res = run_panocal(tmp_path, "compare", "[red]x.json", "a.json", "-o", "[b]out")
    assert res.returncode == 0, res.stderr
    assert "[b]out" in res.stdout and (tmp_path / "[b]out" / "diff.png").is_file()
