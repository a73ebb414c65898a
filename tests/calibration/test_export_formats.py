"""OCamCalib's calib_results.txt and Kalibr's camchain YAML (omni + radtan) image like the model.

Each file is read and projected by an independent implementation of its format written here from the
format's documentation (OCamCalib's ocam_functions.cpp get_ocam_model / world2cam / cam2world; Kalibr's
OmniProjection with RadialTangentialDistortion), not by panocal's code.
"""

import math
from pathlib import Path

import numpy as np
import pytest
import yaml
from panocal.calibration.export import export_kalibr, export_ocamcalib

from panocal.errors import ParameterError
from panocal.synth.camera import default_camera
from panocal.testing import assert_one_line, run_panocal

SIZE = (1280, 1280)
RADIAL = default_camera(distortion=(0.012, -0.003, 0.0, 0.0))
DISTORTED = default_camera(distortion=(0.012, -0.003, 4e-4, -2.5e-4))


def visible_points(model, n, rng, fraction=0.95):
    """(n', 3) random mirror-frame points the model sees, at 0.3 to 5 m, spread over the annulus."""
    r = np.sqrt(rng.uniform((model.hole_radius + 1) ** 2, (model.rim_image_radius - 1) ** 2, n))
    az = rng.uniform(-math.pi, math.pi, n)
    q = np.stack([model.cx + r * np.cos(az), model.cy + r * np.sin(az)], axis=-1)
    p = model.unproject(q) * rng.uniform(0.3, 5.0, (n, 1))
    p = p[np.all(np.isfinite(model.project(p)), axis=-1)]
    assert len(p) > fraction * n
    return p


# ---------------------------------------------------------------------------------------------
# OCamCalib, from ocam_functions.cpp
# ---------------------------------------------------------------------------------------------
def read_ocam(path):
    """get_ocam_model: the five non-comment, non-empty lines in order."""
    rows = [ln.split() for ln in Path(path).read_text().splitlines() if ln.strip() and not ln.startswith("#")]
    assert len(rows) == 5
    pol = [float(v) for v in rows[0][1:]]
    invpol = [float(v) for v in rows[1][1:]]
    assert len(pol) == int(rows[0][0]) and len(invpol) == int(rows[1][0])
    xc, yc = map(float, rows[2])
    c, d, e = map(float, rows[3])
    height, width = map(int, rows[4])
    return dict(pol=pol, invpol=invpol, xc=xc, yc=yc, c=c, d=d, e=e, height=height, width=width)


def world2cam(m, P):
    """(n, 3) points in OCamCalib's frame -> (n, 2) (row, column), as ocam_functions.cpp does."""
    out = []
    for X, Y, Z in P:
        norm = math.sqrt(X * X + Y * Y)
        if norm == 0:
            out.append((m["xc"], m["yc"]))
            continue
        theta = math.atan(Z / norm)
        rho, t_i = m["invpol"][0], 1.0
        for coef in m["invpol"][1:]:
            t_i *= theta
            rho += t_i * coef
        x, y = X / norm * rho, Y / norm * rho
        out.append((x * m["c"] + y * m["d"] + m["xc"], x * m["e"] + y + m["yc"]))
    return np.array(out)


def cam2world(m, Q):
    """(n, 2) (row, column) -> (n, 3) unit rays in OCamCalib's frame, as ocam_functions.cpp does."""
    out = []
    invdet = 1.0 / (m["c"] - m["d"] * m["e"])
    for u, v in Q:
        xp = invdet * ((u - m["xc"]) - m["d"] * (v - m["yc"]))
        yp = invdet * (-m["e"] * (u - m["xc"]) + m["c"] * (v - m["yc"]))
        r = math.sqrt(xp * xp + yp * yp)
        zp, r_i = m["pol"][0], 1.0
        for coef in m["pol"][1:]:
            r_i *= r
            zp += r_i * coef
        n = math.sqrt(xp * xp + yp * yp + zp * zp)
        out.append((xp / n, yp / n, zp / n))
    return np.array(out)


@pytest.mark.parametrize("model", [default_camera(), RADIAL], ids=["ideal", "radial"])
def test_ocamcalib_file_projects_like_the_model(tmp_path, rng, model):
    path, fit_px = export_ocamcalib(model, tmp_path / "calib_results.txt", SIZE)
    assert fit_px < 0.1
    text = path.read_text()
    assert "#polynomial coefficients for the DIRECT mapping function (ocam_model.ss in MATLAB)" in text
    m = read_ocam(path)
    assert (m["width"], m["height"]) == SIZE and m["pol"][1] == 0.0
    assert (m["xc"], m["yc"]) == (model.cy, model.cx)  # the centre is "row column"

    p = visible_points(model, 1500, rng)
    want = model.project(p)  # (x = column, y = row)
    rc = world2cam(m, p[:, [1, 0, 2]])  # OCamCalib's x runs along rows, y along columns
    err = np.abs(rc[:, ::-1] - want)
    assert err.max() < 0.05, err.max()

    # and back: OCamCalib's ray of each pixel lands on that pixel in the model
    rays = cam2world(m, want[:, ::-1])[:, [1, 0, 2]]
    err = np.abs(model.project(rays, check=False) - want)
    assert err.max() < 0.05, err.max()
    assert not list(tmp_path.glob(".*"))  # atomic: no temporary file left


@pytest.mark.parametrize("overrides, lost", [
    ({"misalignment": (0.01, 0.0, 0.0, 0.0, 0.0)}, "lens tilt"),
    ({"misalignment": (0.0, 0.0, 0.0005, 0.0, 0.0)}, "lens offset"),
    ({"distortion": (0.01, 0.0, 4e-4, 0.0)}, "tangential"),
])
def test_ocamcalib_refuses_what_it_cannot_hold(tmp_path, overrides, lost):
    with pytest.raises(ParameterError, match=lost) as info:
        export_ocamcalib(default_camera(**overrides), tmp_path / "c.txt", SIZE)
    assert "\n" not in str(info.value) and "lost" in str(info.value)
    assert not (tmp_path / "c.txt").exists()


def test_ocamcalib_refuses_a_fit_above_the_limit(tmp_path):
    with pytest.raises(ParameterError, match=r"px at worst, above the 1e-09 px allowed"):
        export_ocamcalib(default_camera(), tmp_path / "c.txt", SIZE, max_error_px=1e-9)
    assert not (tmp_path / "c.txt").exists()


# ---------------------------------------------------------------------------------------------
# Kalibr, from its OmniProjection + RadialTangentialDistortion
# ---------------------------------------------------------------------------------------------
def kalibr_project(cam, P):
    """Kalibr's omni + radtan: (n, 3) points in the camera frame -> (n, 2) pixels."""
    assert cam["camera_model"] == "omni" and cam["distortion_model"] == "radtan"
    xi, fu, fv, pu, pv = cam["intrinsics"]
    k1, k2, p1, p2 = cam["distortion_coeffs"]
    P = np.asarray(P, dtype=float)
    d = np.linalg.norm(P, axis=1)
    rz = 1.0 / (P[:, 2] + xi * d)
    u, v = P[:, 0] * rz, P[:, 1] * rz
    mx2, my2, mxy = u * u, v * v, u * v
    rho2 = mx2 + my2
    rad = k1 * rho2 + k2 * rho2 * rho2
    du = u * rad + 2 * p1 * mxy + p2 * (rho2 + 2 * mx2)
    dv = v * rad + 2 * p2 * mxy + p1 * (rho2 + 2 * my2)
    return np.stack([fu * (u + du) + pu, fv * (v + dv) + pv], axis=1)


def test_kalibr_camchain_projects_like_the_model(tmp_path, rng):
    path = export_kalibr(DISTORTED, tmp_path / "camchain.yaml", SIZE)
    chain = yaml.safe_load(path.read_text())
    assert list(chain) == ["cam0"]
    cam = chain["cam0"]
    assert cam["resolution"] == list(SIZE) and cam["rostopic"] == "/cam0/image_raw" and cam["cam_overlaps"] == []
    p = visible_points(DISTORTED, 2000, rng)
    p_cam = p * [1.0, 1.0, -1.0]  # Kalibr's camera frame is the OpenCV one: S_cv_mirror = diag(1, 1, -1)
    err = np.abs(kalibr_project(cam, p_cam) - DISTORTED.project(p))
    assert err.max() < 1e-6, err.max()


def rigid(rng):
    A = rng.normal(size=(3, 3))
    Q, R = np.linalg.qr(A)
    Q *= np.sign(np.diag(R))
    if np.linalg.det(Q) < 0:
        Q[:, 0] *= -1
    T = np.eye(4)
    T[:3, :3], T[:3, 3] = Q, rng.normal(size=3) * 0.2
    return T


def test_kalibr_rig_chains_the_cameras(tmp_path, rng):
    cams = [default_camera(), DISTORTED, default_camera(f=880.0)]
    poses = [rigid(rng) for _ in cams]  # rig -> mirror frame of each camera
    path = export_kalibr(cams, tmp_path / "camchain.yaml", [SIZE] * 3, poses=poses)
    chain = yaml.safe_load(path.read_text())
    assert list(chain) == ["cam0", "cam1", "cam2"] and "T_cn_cnm1" not in chain["cam0"]
    assert chain["cam1"]["cam_overlaps"] == [0, 2]
    S = np.diag([1.0, 1.0, -1.0])
    x_rig = rng.normal(size=(50, 3))
    in_cam = [(x_rig @ T[:3, :3].T + T[:3, 3]) @ S for T in poses]  # each camera's OpenCV frame
    for n in (1, 2):
        T = np.array(chain[f"cam{n}"]["T_cn_cnm1"])
        assert T.shape == (4, 4) and np.linalg.det(T[:3, :3]) == pytest.approx(1.0)
        np.testing.assert_allclose(in_cam[n - 1] @ T[:3, :3].T + T[:3, 3], in_cam[n], atol=1e-12)
        # and the chained camera still images like the model
        p_mirror = x_rig @ poses[n][:3, :3].T + poses[n][:3, 3]
        ok = np.all(np.isfinite(cams[n].project(p_mirror)), axis=1)
        if ok.any():
            err = np.abs(kalibr_project(chain[f"cam{n}"], in_cam[n][ok]) - cams[n].project(p_mirror[ok]))
            assert err.max() < 1e-6


@pytest.mark.parametrize("overrides, lost", [
    ({"misalignment": (0.0, 0.01, 0.0, 0.0, 0.0)}, "lens tilt"),
    ({"misalignment": (0.0, 0.0, 0.0, 0.0, 0.001)}, "lens offset"),
])
def test_kalibr_refuses_what_it_cannot_hold(tmp_path, overrides, lost):
    with pytest.raises(ParameterError, match=lost):
        export_kalibr(default_camera(**overrides), tmp_path / "c.yaml", SIZE)
    with pytest.raises(ParameterError, match="poses"):
        export_kalibr([default_camera(), default_camera()], tmp_path / "c.yaml", [SIZE, SIZE])
    assert not (tmp_path / "c.yaml").exists()


# ---------------------------------------------------------------------------------------------
# the CLI
# ---------------------------------------------------------------------------------------------
def test_cli_refuses_an_export_that_would_lose_a_model_term_before_any_work(tmp_path):
    (tmp_path / "imgs").mkdir()
    res = run_panocal(tmp_path, "calibrate", "--board", "checkerboard:9x6:0.06", "imgs", "-o", "c.json",
                      "--tilt", "--export-kalibr", "chain.yaml")
    assert_one_line(res, "--export-kalibr", "lens tilt", "--tilt")
    res = run_panocal(tmp_path, "calibrate", "--board", "checkerboard:9x6:0.06", "imgs", "-o", "c.json",
                      "--tangential", "--export-ocamcalib", "calib_results.txt")
    assert_one_line(res, "--export-ocamcalib", "tangential")
    res = run_panocal(tmp_path, "calibrate", "--board", "checkerboard:9x6:0.06", "imgs", "-o", "c.json",
                      "--export-ocamcalib", "imgs")
    assert_one_line(res, "--export-ocamcalib", "folder")
    assert not (tmp_path / "c.json").exists()


def test_cli_writes_both_exports_and_they_image_like_the_calibration(tmp_path, rng):
    import cv2
    from panocal.calibration.boards import Checkerboard

    from panocal.io import load_calibration
    from panocal.synth.boards import render_board_set

    size = 640
    truth = default_camera(size, size)
    views = render_board_set(truth, Checkerboard(9, 6, 0.06), 8, rng=np.random.default_rng(21), width=size,
                             height=size, distance=(0.3, 0.8))
    (tmp_path / "imgs").mkdir()
    for i, v in enumerate(views):
        cv2.imwrite(str(tmp_path / "imgs" / f"view{i}.png"), v.image)
    res = run_panocal(tmp_path, "calibrate", "--board", "checkerboard:9x6:0.06", "imgs", "-o", "c.json",
                      "--export-ocamcalib", "calib_results.txt", "--export-kalibr", "camchain.yaml")
    assert res.returncode == 0, res.stderr
    assert "OCamCalib polynomials fit the model to" in res.stderr
    model = load_calibration(tmp_path / "c.json").model
    p = visible_points(model, 300, rng, fraction=0.5)  # a fitted model's rim may reach past the image
    want = model.project(p)
    m = read_ocam(tmp_path / "calib_results.txt")
    assert np.abs(world2cam(m, p[:, [1, 0, 2]])[:, ::-1] - want).max() < 0.05
    cam = yaml.safe_load((tmp_path / "camchain.yaml").read_text())["cam0"]
    assert cam["resolution"] == [size, size]
    assert np.abs(kalibr_project(cam, p * [1.0, 1.0, -1.0]) - want).max() < 1e-6
