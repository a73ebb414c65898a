"""The random cameras of the calibration sweep: deterministic, as wide as the prior says, rendered true."""

import dataclasses
import math
import time

import numpy as np
import pytest

from panocal.calibration.boards import CharucoBoard, Checkerboard, parse_board
from panocal.errors import ParameterError
from panocal.synth.boards import board_points_px
from panocal.synth.random_cameras import (
    FAMILIES,
    LAWS,
    FisheyeLens,
    _GridRays,
    board_spec,
    case_fingerprint,
    draw_case,
    read_truth,
    render_case,
    write_case,
)


def _first_views(case, n):
    """The case with its first ``n`` views only (for quicker renders)."""
    return dataclasses.replace(case, poses=case.poses[:n], partial=case.partial[:n], oblique=case.oblique[:n])


@pytest.fixture(scope="module")
def prior():
    """300 cameras of the full prior (drawn, not rendered)."""
    return [draw_case(s) for s in range(300)]


def test_the_same_seed_gives_the_same_case_and_another_seed_another():
    a, b, c = draw_case(7), draw_case(7), draw_case(8)
    assert case_fingerprint(a) == case_fingerprint(b)
    assert np.array_equal(a.poses, b.poses) and a.describe() == b.describe() and a.spec == b.spec
    assert case_fingerprint(a) != case_fingerprint(c)
    assert case_fingerprint(draw_case(7, "fast")) != case_fingerprint(a)  # the settings are separate streams
    # and so are the images
    fa, fb = _first_views(draw_case(3, "fast"), 2), _first_views(draw_case(3, "fast"), 2)
    ra, rb = render_case(fa), render_case(fb)
    assert all(np.array_equal(x, y) for x, y in zip(ra.images, rb.images))
    assert ra.encoded == rb.encoded


def test_the_prior_covers_every_kind_of_camera_session_and_image(prior):
    fam = [c.family for c in prior]
    assert set(fam) == set(FAMILIES) and min(fam.count(f) for f in FAMILIES) >= 15
    fisheye = [c for c in prior if c.family == "fisheye"]
    fov = [c.truth["fov_deg"] for c in fisheye]
    assert 150 <= min(fov) < 160 and 190 < max(fov) <= 200
    assert {c.truth["law"] for c in fisheye} == set(LAWS)
    xi = [c.truth["xi"] for c in prior if c.family == "unified"]
    assert min(xi) < 0.2 and max(xi) > 1.4 and max(xi) <= 1.6
    ba = [c.truth["b_over_a"] for c in prior if c.family.startswith("hyperbolic")]
    assert min(ba) < 0.7 and max(ba) > 1.9
    assert any(c.model.central is False for c in prior if c.family == "hyperbolic-offset")
    hyp = [c for c in prior if c.family.startswith("hyperbolic")]
    k1 = [c.lens["k1"] for c in hyp]
    assert min(k1) < -0.25 and max(k1) > 0.05 and sum(k != 0 for k in k1) > 0.3 * len(k1)
    assert max(c.lens["tilt_deg"] for c in hyp) > 0.8 and max(c.lens["tilt_deg"] for c in prior) <= 1.0
    assert any(c.lens["p1"] for c in hyp) and any(c.lens["k2"] for c in hyp)
    w = [c.width for c in prior]
    assert 480 <= min(w) < 560 and 3000 < max(w) <= 4000
    aspects = {round(c.width / c.height, 2) for c in prior}
    assert {1.33, 1.6, 1.0} <= aspects
    cut = [c.rim_cut for c in prior]
    assert 0.1 < np.mean(cut) < 0.6
    assert {type(c.board) for c in prior} == {Checkerboard, CharucoBoard}
    sides = [sorted((c.board.cols, c.board.rows)) for c in prior if isinstance(c.board, Checkerboard)]
    assert min(s[0] for s in sides) == 4 and max(s[1] for s in sides) >= 12
    views = [c.n_views for c in prior]
    assert min(views) == 8 and max(views) >= 35 and max(views) <= 40
    assert sum(c.partial.sum() for c in prior) > 100 and sum(c.oblique.sum() for c in prior) > 100
    # partial checkerboards are a minority of the checkerboard views
    chk = [c for c in prior if isinstance(c.board, Checkerboard)]
    assert sum(c.partial.sum() for c in chk) < 0.1 * sum(c.n_views for c in chk)
    jpeg = [c.look.jpeg_quality for c in prior if c.look.jpeg_quality is not None]
    assert 0.4 < len(jpeg) / len(prior) < 0.8 and min(jpeg) <= 52 and max(jpeg) >= 93
    assert any(c.look.contrast < 0.5 for c in prior)
    wrong = [c for c in prior if c.wrong_board]
    assert 3 <= len(wrong) <= 0.1 * len(prior)
    for c in wrong:
        assert c.spec != board_spec(c.board) and parse_board(c.spec) != c.board
    assert all(parse_board(c.spec) == c.board for c in prior if not c.wrong_board)


def test_the_fast_setting_is_small_and_short():
    cases = [draw_case(s, "fast") for s in range(60)]
    assert all(480 <= c.width <= 800 and 8 <= c.n_views <= 12 for c in cases)
    assert {c.family for c in cases} == set(FAMILIES)


def test_the_big_images_get_few_views(prior):
    big = [c for c in prior if c.width * c.height > 3e6]
    assert big and all(c.n_views <= 8 for c in big)


def test_rendered_corners_are_the_true_projection_and_the_print_is_where_the_truth_says():
    """The corners come from the true model, and the image shows the board there: the centre of every
    square seen is dark where the print is black and bright where it is white."""
    seeds = [s for s in range(40) if isinstance(draw_case(s, "fast").board, Checkerboard)][:3]
    for seed in seeds:
        case = _first_views(draw_case(seed, "fast"), 4)
        r = render_case(case)
        board = case.board
        P = board.object_points()
        i, j = np.meshgrid(np.arange(-1, board.cols), np.arange(-1, board.rows))
        centres = np.stack([(i.ravel() + 0.5) * board.square, (j.ravel() + 0.5) * board.square,
                            np.zeros(i.size)], axis=-1)
        black = board.albedo(centres[:, :2]) < 0.5
        agree = total = 0
        for img, q, T in zip(r.images, r.corners_px, case.poses):
            assert np.array_equal(q, board_points_px(case.model, P, T, case.width, case.height), equal_nan=True)
            qc = board_points_px(case.model, centres, T, case.width, case.height)
            seen = np.isfinite(qc[:, 0])
            if seen.sum() < 6:
                continue
            v = img[np.round(qc[seen, 1]).astype(int), np.round(qc[seen, 0]).astype(int)].astype(float)
            threshold = 0.5 * (np.median(v[black[seen]]) + np.median(v[~black[seen]]))
            agree += int(np.sum((v < threshold) == black[seen]))
            total += int(seen.sum())
        assert total > 100 and agree / total > 0.97, (seed, agree, total)


@pytest.mark.parametrize("law", LAWS)
def test_the_fisheye_truth_obeys_its_law_and_round_trips(law):
    g = {"equidistant": lambda t: t, "equisolid": lambda t: 2 * np.sin(t / 2),
         "stereographic": lambda t: 2 * np.tan(t / 2)}[law]
    lens = FisheyeLens(f=250.0, cx=400.3, cy=299.7, law=law, fov_deg=196.0)
    rng = np.random.default_rng(1)
    q = np.stack([rng.uniform(0, 800, 4000), rng.uniform(0, 600, 4000)], axis=-1)
    o, d = lens.rays(q)
    seen = np.isfinite(d[:, 0])
    r = np.hypot(q[:, 0] - lens.cx, q[:, 1] - lens.cy)
    assert np.array_equal(seen, r <= lens.rim_image_radius)
    theta = np.arccos(np.clip(-d[seen, 2], -1, 1))  # the angle from the axis, -z
    assert np.allclose(lens.f * g(theta), r[seen], atol=1e-9)
    if law == "equidistant":
        assert np.allclose(theta, r[seen] / lens.f, atol=1e-12)
    assert np.all(o[seen] == 0) and np.allclose(np.linalg.norm(d[seen], axis=1), 1)
    assert np.allclose(lens.project(d[seen] * 3.0), q[seen], atol=1e-9)
    # the image's azimuth is the direction's (the mirror frame's parity: pixel x along +x)
    assert np.allclose(np.arctan2(d[seen, 1], d[seen, 0]), np.arctan2(q[seen, 1] - lens.cy, q[seen, 0] - lens.cx))
    # beyond the field of view: nothing
    assert np.isnan(lens.project([[0.0, 0.0, 1.0], [1.0, 0.0, 0.5]])).all()
    assert lens.rim_elevation == pytest.approx(math.radians(98.0 - 90.0))


def test_the_fisheye_focal_is_the_slope_at_the_axis_with_its_distortion():
    lens = FisheyeLens(f=300.0, cx=0.0, cy=0.0, law="equisolid", fov_deg=180.0, poly=(0.03, -0.004))
    h = 1e-6
    assert (lens.radius(h) - lens.radius(0.0)) / h == pytest.approx(300.0, rel=1e-9)
    t = np.linspace(0.01, math.pi / 2, 50)
    assert np.allclose(lens.theta_of_radius(lens.radius(t)), t, atol=1e-12)
    with pytest.raises(ParameterError, match="grow"):
        FisheyeLens(f=300.0, cx=0.0, cy=0.0, law="equidistant", fov_deg=200.0, poly=(-0.5, 0.0))
    with pytest.raises(ParameterError, match="law"):
        FisheyeLens(f=300.0, cx=0.0, cy=0.0, law="orthographic", fov_deg=170.0)


def test_the_cached_ray_grid_is_the_camera_to_a_thousandth_of_a_pixel():
    """The renderer's sub-samples interpolate the cached grid's rays: re-projected, every family's
    interpolated ray lands within 1e-3 px of the pixel it was asked for."""
    done = set()
    for seed in range(40):
        case = draw_case(seed, "fast")
        if case.family in done:
            continue
        done.add(case.family)
        cam = _GridRays(case.model, case.width, case.height)
        rng = np.random.default_rng(seed)
        q = np.stack([rng.uniform(-1, case.width, 20000), rng.uniform(-1, case.height, 20000)], axis=-1)
        o, d = cam.rays(q)
        o_true, d_true = case.model.rays(q)
        assert np.array_equal(np.isfinite(d[:, 0]), np.isfinite(d_true[:, 0]))
        ok = np.isfinite(d[:, 0])
        back = case.model.project(o[ok] + 2.0 * d[ok])
        err = np.linalg.norm(back - q[ok], axis=1)
        assert np.nanmax(err) < 1e-3, (case.family, np.nanmax(err))
        assert cam.rays(q[:0])[1].shape == (0, 3)
    assert done == set(FAMILIES)


def test_truth_json_round_trips(tmp_path):
    case = draw_case(5, "fast")
    r = render_case(case)
    files = write_case(r, tmp_path)
    assert [f.name for f in files] == case.files and all(f.stat().st_size > 1000 for f in files)
    assert files[0].suffix == (".png" if case.look.jpeg_quality is None else ".jpg")
    t = read_truth(tmp_path)
    assert t["seed"] == 5 and t["family"] == case.family and t["truth"] == case.truth
    assert t["board"] == case.spec and t["image_size"] == [case.width, case.height]
    assert t["fingerprint"] == case_fingerprint(case)
    p = np.random.default_rng(0).normal(size=(200, 3))
    assert np.array_equal(t["model_object"].project(p), case.model.project(p), equal_nan=True)
    for v, q, T in zip(t["views"], r.corners_px, case.poses):
        back = np.array([c if c is not None else [np.nan, np.nan] for c in v["corners_px"]], float)
        assert np.array_equal(back, q, equal_nan=True) and np.allclose(v["T_mirror_board"], T)


def test_a_fast_case_renders_in_a_few_seconds():
    case = draw_case(11, "fast")
    t = time.process_time()
    render_case(case)
    cpu = time.process_time() - t
    assert cpu < 8.0 and cpu / case.n_views < 0.8, cpu


def test_bad_seeds_and_settings_are_refused():
    with pytest.raises(ParameterError, match="seed"):
        draw_case(-1)
    with pytest.raises(ParameterError, match="setting"):
        draw_case(1, "slow")
