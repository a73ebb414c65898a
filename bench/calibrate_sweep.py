"""Benchmark: the default calibration on a wide random sweep of cameras, each against OpenCV's pipeline.

    python bench/calibrate_sweep.py --seed S [--n 200] [--fast] [--source panocal|shared]
                                    [--cache DIR] [--keep-going] [--json FILE]

Cameras S, S+1, ... S+n-1 are drawn from :mod:`panocal.synth.random_cameras`' prior (``--fast``: its
``"fast"`` setting) and rendered once into ``--cache``; ``--source shared`` takes them from the
independent renderer ``../shared/tools/random_camera.py --seed S --out DIR`` instead (hyperbolic
truths only). For every camera, on the same image files:

* ``panocal calibrate --board SPEC FILES -o c.json`` with the installed console script
  (``Path(sys.executable).parent / "panocal"``), a subprocess from a fresh working directory, its
  wall time taken as a whole (Python's start, imports, reading, detection, fit, writing);
* OpenCV's pipeline (``bench/_opencv.py``: imread, findChessboardCorners then
  findChessboardCornersSB, cornerSubPix, or the ChArUco detector on the flipped image, then
  ``cv2.omnidir.calibrate``, and ``cv2.fisheye.calibrate`` too for a fisheye), a subprocess of its own
  timed the same way.

The targets, each checked on every camera (``n/a`` where a measure cannot be taken; a camera meets
every target when none fails):

1. ``internal``: panocal's stderr has no "internal error" and no traceback;
2. ``success``: panocal succeeds wherever OpenCV does (an omnidir RMS of at most 3 px on >= 3
   views; for a fisheye omnidir's or cv2.fisheye's), and where it fails its reason is one line (the last stderr
   line starting with "panocal:");
3. ``views``: panocal uses (c.json ``views[].used``) at least as many views as OpenCV (omnidir's
   ``idx``; for a fisheye the larger of omnidir's and cv2.fisheye's);
4. ``rms``: panocal's ``rms_px`` is no higher than omnidir's RMS (and, for a fisheye, than
   cv2.fisheye's), each tool on its own corners;
5. ``rays``: the chosen model's rays (``load_calibration(c.json).model.rays(q)[1]``) are within 1.2
   times the angular error of the best explicit family, the smallest error over the model
   selection's candidates with status ok (each rebuilt from its ``fitted`` entry, a calibration
   file's model dict). The error is the median angle (mrad) to the true rays over a pixel grid
   (every min(w, h)/80 px) where the truth sees and the boards went (the union of each view's
   true corners' convex hulls; the target), and over the whole true image (a second figure,
   printed). ``n/a`` while the candidates carry no model, or without a true model;
6. ``honest``: where the chosen family is the truth's (hyperbolic: f and b/a; paraboloid: gamma =
   magnification h; unified: xi and gamma; fisheye, kannala_brandt: fx and fy against f), each
   number is within 1 % of the truth, or within 3 of its reported sigma, or reported as not
   determined (``metadata.undetermined[name]``) with a range that holds the truth. Where the
   family differs but both are central cameras of the unified model (hyperbolic, paraboloid,
   unified: a unified camera of xi < 1 is a hyperbolic mirror, one of xi = 1 a paraboloid), the
   same test on the claim's unified (xi, gamma) against the truth's (:func:`claimed_unified`); for
   a hyperbola with its lens off the focus, against its mirror's.
   A file that names the truth's family in ``metadata.ambiguous_families`` passes (its numbers
   are said to hold only for the family chosen; for a unified camera the hyperbola or paraboloid
   it is counts, :func:`equivalent_families`); a Kannala-Brandt lens for a unified camera of
   xi > 1 (a lens, not a mirror) is judged by fx against gamma / (1 + xi), its focal length on the
   axis, and so is one for a unified camera whose images show no lens reflection (no hole: the
   same central projection is a lens's, and nothing in the images says mirror); the generic
   ``unified`` model passes for a fisheye or an offset lens; anything else is a false claim;
7. ``time``: panocal's command takes at most 1.5 times OpenCV's, where both calibrate (``n/a``
   where either fails: the time of a failure is no time to match; the panocal time of those
   cameras is printed as its own worst case).

Printed: one line per camera, then per target the worst camera with its parameters and panocal
against OpenCV, the count of cameras meeting every target, and last the headline
``headline: N of M cameras meet every target; worst: ...``. ``--json FILE`` dumps every camera's
record so that runs can be compared. The OpenCV ray errors (omnidir's, cv2.fisheye's) are recorded
for comparison, not as a target.

The shared tool's truth: a panocal :class:`~panocal.models.HyperbolicCamera` with
``distortion=(k1, 0, 0, 0)`` and ``misalignment=(tilt_x, tilt_y, 0, 0, 0)`` is its model only if it
reproduces every view's true corners (``truth_full.json``) within 0.01 px; otherwise the ray measure
is skipped for that camera (the record says why). The tool tilts its lens by R_y(ty) R_x(tx),
panocal by R_x(rx) R_y(ry), which differ by about rx ry: 0.01-0.03 px at half a degree each.
"""

from __future__ import annotations

import argparse
import json
import math
import os
import shutil
import subprocess
import sys
import tempfile
import time
from dataclasses import dataclass, field
from pathlib import Path

import numpy as np
from numpy.typing import NDArray

# the held-out gain the model selection needs to prefer a model, by which the report tells a rays
# failure the held-out views could have avoided from one they could not
from panocal.calibration.select import MIN_GAIN as SELECT_GAIN

HERE = Path(__file__).resolve().parent
OPENCV_SCRIPT = HERE / "_opencv.py"
SHARED_TOOL = Path(os.environ.get("PANOCAL_SHARED", HERE.parents[1] / "shared")) / "tools" / "random_camera.py"
TARGETS = ("internal", "success", "views", "rms", "rays", "honest", "time")
#: the calibration-file model name of each truth family
MODEL_OF_FAMILY = {"hyperbolic": "hyperbolic", "hyperbolic-offset": "hyperbolic", "paraboloid": "paraboloid",
                   "unified": "unified", "fisheye": "kannala_brandt"}
RAY_FACTOR, TIME_FACTOR, HONEST_REL, HONEST_SIGMAS = 1.2, 1.5, 0.01, 3.0
#: OpenCV's calibration counts as a success only up to this RMS (px)
OPENCV_SANE_RMS_PX = 3.0
TIMEOUT_S = 1800


# ---------------------------------------------------------------------------------------------
# the cameras
# ---------------------------------------------------------------------------------------------
@dataclass
class Camera:
    """One camera of the sweep: its image files and its truth (from either source)."""

    seed: int
    source: str
    folder: Path
    files: list[str]
    spec: str
    family: str
    truth: dict
    lens: dict
    size: tuple[int, int]
    wrong_board: bool
    jpeg: int | None
    model: object | None  # the true camera, or None (no usable truth model)
    corners: list  # per view, (N, 2) true corner pixels (NaN where not seen)
    describe: str
    shape: str
    render_s: float = 0.0
    notes: list[str] = field(default_factory=list)

    @property
    def fisheye(self) -> bool:
        return self.family == "fisheye"


def generated_camera(seed: int, setting: str, cache: Path) -> Camera:
    """The random camera ``seed`` of ``setting``, rendered into ``cache`` once (reused while the drawn
    case's fingerprint is the one in its ``truth.json``)."""
    from panocal.synth.random_cameras import case_fingerprint, draw_case, read_truth, write_case

    folder = cache / f"{setting}-{seed:06d}"
    t = time.perf_counter()
    case = draw_case(seed, setting)
    truth = None
    if (folder / "truth.json").exists():
        try:
            truth = read_truth(folder)
            if truth.get("fingerprint") != case_fingerprint(case) or \
                    not all((folder / v["file"]).exists() for v in truth["views"]):
                truth = None
        except Exception:  # a stale or half-written cache: rendered again
            truth = None
    if truth is None:
        if folder.exists():
            shutil.rmtree(folder)
        write_case(case, folder)
        truth = read_truth(folder)
    render_s = time.perf_counter() - t
    return camera_from_truth(truth, folder, render_s)


def camera_from_truth(truth: dict, folder: Path, render_s: float = 0.0) -> Camera:
    """A :class:`Camera` of a written random case (:func:`panocal.synth.random_cameras.read_truth`)."""
    corners = [np.array([c if c is not None else [np.nan, np.nan] for c in v["corners_px"]], float).reshape(-1, 2)
               for v in truth["views"]]
    t = truth["truth"]
    family = truth["family"]
    shape = {"hyperbolic": lambda: f"b/a {t['b_over_a']:.2f}", "hyperbolic-offset": lambda: f"b/a {t['b_over_a']:.2f}",
             "unified": lambda: f"xi {t['xi']:.2f}", "fisheye": lambda: f"{t['law']} {t['fov_deg']:.0f}deg",
             "paraboloid": lambda: "xi 1"}[family]()
    return Camera(seed=int(truth["seed"]), source="panocal", folder=folder,
                  files=[str(folder / v["file"]) for v in truth["views"]], spec=truth["board"], family=family,
                  truth=t, lens=truth["lens"], size=tuple(truth["image_size"]), wrong_board=truth["wrong_board"],
                  jpeg=truth["look"]["jpeg_quality"], model=truth["model_object"], corners=corners,
                  describe=truth["describe"], shape=shape, render_s=render_s)


def shared_camera(seed: int, cache: Path) -> Camera:
    """The shared tool's camera ``seed`` (rendered into ``cache`` once), with a panocal truth model
    where one reproduces its corners to 0.01 px."""
    from panocal.models import HyperbolicCamera

    folder = cache / f"shared-{seed:06d}"
    t = time.perf_counter()
    if not (folder / "truth.json").exists() or not (folder / "truth_full.json").exists():
        if folder.exists():
            shutil.rmtree(folder)
        r = subprocess.run([sys.executable, str(SHARED_TOOL), "--seed", str(seed), "--out", str(folder)],
                           capture_output=True, text=True)
        if r.returncode != 0:
            raise RuntimeError(f"shared tool failed on seed {seed}: {r.stderr.strip()[-300:]}")
    render_s = time.perf_counter() - t
    truth = json.loads((folder / "truth.json").read_text())
    full = json.loads((folder / "truth_full.json").read_text())
    cam = truth["camera"]
    w, h = int(cam["width"]), int(cam["height"])
    model = HyperbolicCamera(a=cam["a"], b=cam["b"], f=cam["fpx"], cx=cam["cx"], cy=cam["cy"], rim_radius=cam["r_max"],
                             distortion=(truth["k1"], 0.0, 0.0, 0.0),
                             misalignment=(cam["tilt_x"], cam["tilt_y"], 0.0, 0.0, 0.0))
    obj = np.asarray(full["board"]["object_points"], float)
    corners, worst = [], 0.0
    for v in full["views"]:
        uv = np.asarray(v["corners_uv"], float).reshape(-1, 2)
        ok = np.asarray(v["corners_valid"], bool)
        uv[~ok] = np.nan
        corners.append(uv)
        q = model.project(obj @ np.asarray(v["R_w"]).T + np.asarray(v["t_w"]))
        both = ok & np.isfinite(q[:, 0])
        if (ok & ~np.isfinite(q[:, 0])).any():
            worst = math.inf
        if both.any():
            worst = max(worst, float(np.abs(q[both] - uv[both]).max()))
    notes = []
    if not worst < 0.01:
        notes.append(f"rays n/a: the panocal model of the shared truth is {worst:.3f} px from its corners")
        model = None
    else:  # the lens' own disc as the hole: its image radius at the elevation it blocks below
        eta = math.radians(cam["block_elevation_deg"])
        q = model.project(np.array([math.cos(eta), 0.0, math.sin(eta)]) * 10.0)
        import dataclasses

        model = dataclasses.replace(model, hole_radius=float(abs(q[0] - cam["cx"])) if np.isfinite(q[0]) else None)
    ratio = cam["b"] / cam["a"]
    return Camera(seed=seed, source="shared", folder=folder,
                  files=[str(folder / v["image"]) for v in full["views"]], spec=truth["board"], family="hyperbolic",
                  truth={"f": cam["fpx"], "b_over_a": ratio},
                  lens={"k1": truth["k1"], "k2": 0.0, "p1": 0.0, "p2": 0.0,
                        "tilt_deg": math.hypot(*truth["tilt_deg"]), "offset_mm": 0.0},
                  size=(w, h), wrong_board=False, jpeg=truth.get("jpeg"), model=model, corners=corners,
                  describe=f"shared hyperbolic b/a {ratio:.2f} f {cam['fpx']:.0f} px, {w}x{h}, {truth['board']}",
                  shape=f"b/a {ratio:.2f}", render_s=render_s, notes=notes)


# ---------------------------------------------------------------------------------------------
# the two tools
# ---------------------------------------------------------------------------------------------
def _user_env() -> dict:
    """This process's environment as a user's shell has it (bytecode caching on, see bench/calibrate_e2e.py)."""
    env = dict(os.environ)
    env.pop("PYTHONDONTWRITEBYTECODE", None)
    return env


def run_panocal(cam: Camera, workdir: Path, timeout: float = TIMEOUT_S) -> dict:
    """``panocal calibrate`` as a subprocess from ``workdir`` (created, fresh): wall time (s), exit code,
    the error line, whether it crashed, and the calibration file it wrote."""
    exe = Path(sys.executable).parent / "panocal"
    workdir.mkdir(parents=True, exist_ok=True)
    out = workdir / "c.json"
    t = time.perf_counter()
    try:
        r = subprocess.run([str(exe), "calibrate", "--board", cam.spec, *cam.files, "-o", str(out)], cwd=workdir,
                           capture_output=True, text=True, env=_user_env(), timeout=timeout)
        rc, stderr = r.returncode, r.stderr
    except subprocess.TimeoutExpired as exc:
        rc, stderr = -1, (exc.stderr.decode() if isinstance(exc.stderr, bytes) else exc.stderr or "") + \
            f"\npanocal: (bench) no answer within {timeout:.0f} s"
    wall = time.perf_counter() - t
    lines = [ln for ln in stderr.splitlines() if ln.startswith("panocal:")]
    crashed = "internal error" in stderr.lower() or "Traceback (most recent call last)" in stderr
    ok = rc == 0 and out.exists()
    return {"wall": wall, "rc": rc, "ok": ok, "error": lines[-1] if lines else "", "crashed": crashed,
            "stderr_tail": stderr.strip().splitlines()[-3:] if stderr.strip() else [],
            "calibration": str(out) if ok else None}


def _opencv_module():
    """bench/_opencv.py, imported by path (so that the tests can use it too)."""
    import importlib.util

    spec = importlib.util.spec_from_file_location("_panocal_bench_opencv", OPENCV_SCRIPT)
    mod = importlib.util.module_from_spec(spec)
    spec.loader.exec_module(mod)
    return mod


def run_opencv(cam: Camera, in_process: bool = False, timeout: float = TIMEOUT_S) -> dict:
    """OpenCV's pipeline on the camera's files: as a subprocess (timed as a whole), or in this process."""
    if in_process:
        t = time.perf_counter()
        res = _opencv_module().opencv_pipeline(cam.files, cam.spec, fisheye=cam.fisheye)
        return res | {"wall": time.perf_counter() - t}
    cmd = [sys.executable, str(OPENCV_SCRIPT), "--board", cam.spec, *(["--fisheye"] if cam.fisheye else []),
           *cam.files]
    t = time.perf_counter()
    r = subprocess.run(cmd, capture_output=True, text=True, env=_user_env(), timeout=timeout)
    wall = time.perf_counter() - t
    if r.returncode != 0:
        raise RuntimeError(f"OpenCV pipeline failed: {r.stderr.strip()[-300:]}")
    return json.loads(r.stdout.strip().splitlines()[-1]) | {"wall": wall}


# ---------------------------------------------------------------------------------------------
# the measures
# ---------------------------------------------------------------------------------------------
def _grid(size: tuple[int, int]) -> tuple[NDArray, int]:
    w, h = size
    step = max(2, min(w, h) // 80)
    ys, xs = np.mgrid[step // 2:h:step, step // 2:w:step]
    return np.stack([xs.ravel(), ys.ravel()], axis=1).astype(float), step


def board_region(size: tuple[int, int], corners: list) -> NDArray:
    """(H, W) bool: where the boards went, the union of each view's true corners' convex hull."""
    import cv2

    w, h = size
    mask = np.zeros((h, w), np.uint8)
    for q in corners:
        q = q[np.isfinite(q[:, 0])]
        if len(q) >= 3:
            hull = cv2.convexHull(np.round(q).astype(np.int32))
            cv2.fillConvexPoly(mask, hull, 1)
    return mask.astype(bool)


def ray_errors(model, truth, size: tuple[int, int], region: NDArray) -> tuple[float, float]:
    """Median angle (mrad) between ``model``'s and ``truth``'s rays on a pixel grid: where the truth
    sees and the boards went, and where the truth sees (:func:`panocal.synth.failure_sets.ray_error_mrad`'s
    figure: inf when the model sees less than half of it)."""
    from panocal.synth.failure_sets import ray_error_mrad

    q, _ = _grid(size)
    d_true = truth.rays(q)[1]
    seen = np.isfinite(d_true[:, 0]) & region[q[:, 1].astype(int), q[:, 0].astype(int)]
    d_est = model.rays(q[seen])[1]
    ok = np.isfinite(d_est).all(axis=1)
    if not ok.size or ok.mean() < 0.5:  # no board pixel, or the model sees less than half of them
        boards = math.inf
    else:
        boards = 1e3 * float(np.median(np.arccos(np.clip(np.sum(d_est[ok] * d_true[seen][ok], axis=1), -1, 1))))
    return boards, ray_error_mrad(model, truth, size)


def opencv_models(cv: dict):
    """OpenCV's fitted cameras as panocal models (mirror frame), for their ray errors: omnidir's as a
    unified model on normalised pixels (K with skew undone), cv2.fisheye's as Kannala-Brandt."""
    from panocal.models import UnifiedCamera, get_model

    out = {}
    om = cv.get("omnidir", {})
    if om.get("ok"):
        K = np.asarray(om["K"])
        unit = UnifiedCamera(xi=max(om["xi"], 0.0), gamma=1.0, cx=0.0, cy=0.0, distortion=tuple(om["D"][:4]))

        class _Omnidir:
            central = True

            def rays(self, q):
                q = np.asarray(q, float)
                y = (q[..., 1] - K[1, 2]) / K[1, 1]
                x = (q[..., 0] - K[0, 2] - K[0, 1] * y) / K[0, 0]
                return unit.rays(np.stack([x, y], axis=-1))

        out["omnidir"] = _Omnidir()
    fe = cv.get("fisheye", {})
    if fe.get("ok"):
        try:
            K, D = np.asarray(fe["K"]), fe["D"]
            out["fisheye"] = get_model("kannala_brandt")(fx=K[0, 0], fy=K[1, 1], cx=K[0, 2], cy=K[1, 2],
                                                         k1=D[0], k2=D[1], k3=D[2], k4=D[3])
        except Exception as exc:  # no Kannala-Brandt model, or OpenCV's numbers out of its range
            out["fisheye_error"] = str(exc)[:120]
    return out


def _section_value(d: dict, name: str):
    for sec in ("camera", "mirror"):
        if isinstance(d.get(sec), dict) and name in d[sec]:
            return d[sec][name]
    return None


def physical_values(cal: dict) -> dict[str, tuple[float, float]]:
    """The chosen family's physical numbers in a calibration file, name -> (value, 1-sigma), with
    the truth's names (hyperbolic f, b_over_a; paraboloid gamma; unified xi, gamma; kannala_brandt
    fx, fy); sigma NaN where the file gives none."""
    sig = cal.get("sigma") or {}
    s = lambda n: float(sig.get(n, math.nan)) if sig.get(n) is not None else math.nan  # noqa: E731
    v = lambda n: float(_section_value(cal, n))  # noqa: E731
    name = cal.get("model")
    if name == "hyperbolic":
        return {"f": (v("f"), s("f")), "b_over_a": (v("b") / v("a"), s("b_over_a"))}
    if name == "paraboloid":
        h, mag = v("h"), v("magnification")
        sg = s("gamma")
        if not math.isfinite(sg):
            sg = math.hypot(s("magnification") * h, s("h") * mag)
        return {"gamma": (mag * h, sg)}
    if name == "unified":
        return {"xi": (v("xi"), s("xi")), "gamma": (v("gamma"), s("gamma"))}
    if name == "kannala_brandt":
        return {"fx": (v("fx"), s("fx")), "fy": (v("fy"), s("fy"))}
    return {}


def _unified_of_hyperbola(f: float, r: float) -> tuple[float, float]:
    """(xi, gamma) of Mei's unified model for a hyperbolic mirror of b/a = ``r`` seen by a pinhole
    of focal length ``f`` px at its second focus (docs/maths.md §2; a = 1, b = r)."""
    c2 = 1.0 + 2.0 * r * r
    return 2.0 * r * math.sqrt(1.0 + r * r) / c2, f / c2


def claimed_unified(cal: dict) -> dict[str, tuple[float, float, tuple | None]]:
    """The unified model's (xi, gamma) a central mirror claim amounts to, name -> (value, 1-sigma,
    (lo, hi) range where the file says it is not determined, else None): the same camera in the
    other family's terms, so that a hyperbola claimed for a unified camera of xi < 1 (which is one),
    or a paraboloid for one of xi = 1, is judged by its numbers. Empty for a claim with no unified
    equivalent (a fisheye lens)."""
    phys = physical_values(cal)
    und = (cal.get("metadata") or {}).get("undetermined") or {}
    rng = lambda n: tuple(und[n]["range"]) if (und.get(n) or {}).get("range") else None  # noqa: E731
    name = cal.get("model")
    if name == "unified":
        return {n: (v, sd, rng(n)) for n, (v, sd) in phys.items()}
    if name == "paraboloid":
        g, sg = phys["gamma"]
        return {"xi": (1.0, 0.0, None), "gamma": (g, sg, rng("gamma"))}
    if name == "hyperbolic":
        (f, sf), (r, sr) = phys["f"], phys["b_over_a"]
        xi, gamma = _unified_of_hyperbola(f, r)
        sf = sf if math.isfinite(sf) else 0.0
        sr = sr if math.isfinite(sr) else 0.0
        dr = max(1e-6 * r, 1e-9)
        dxi = (_unified_of_hyperbola(f, r + dr)[0] - xi) / dr
        dg_r = (_unified_of_hyperbola(f, r + dr)[1] - gamma) / dr
        r_rng, f_rng = rng("b_over_a"), rng("f")
        xi_rng = tuple(sorted(_unified_of_hyperbola(f, x)[0] for x in r_rng)) if r_rng else None
        g_rng = None
        if r_rng or f_rng:
            fs, rs = f_rng or (f, f), r_rng or (r, r)
            gs = [_unified_of_hyperbola(a, b)[1] for a in fs for b in rs]
            g_rng = (min(gs), max(gs))
        return {"xi": (xi, abs(dxi) * sr, xi_rng),
                "gamma": (gamma, math.hypot(gamma / f * sf, dg_r * sr), g_rng)}
    return {}


def _judged(value: float, sd: float, true: float, rng: tuple | None) -> dict:
    err = value - true
    rel = abs(err) / abs(true)
    z = abs(err) / sd if sd > 0 and math.isfinite(sd) else math.inf
    in_range = bool(rng and rng[0] <= true <= rng[1])
    return {"value": value, "truth": true, "sigma": sd, "rel": rel, "z": z, "undetermined": rng is not None,
            "range": rng, "in_range": in_range, "score": 0.0 if in_range else min(rel / HONEST_REL, z / HONEST_SIGMAS)}


def equivalent_families(cam: Camera) -> set[str]:
    """The model families that describe the camera exactly: its own, and for a unified camera the
    mirror it is (xi < 1: a hyperbola; xi = 1: a paraboloid)."""
    out = {MODEL_OF_FAMILY[cam.family], cam.family}
    if cam.family == "unified":
        xi = cam.truth["xi"]
        out |= {"paraboloid"} if abs(xi - 1.0) < 1e-9 else {"hyperbolic"} if xi < 1.0 else set()
    return out


def honesty(cam: Camera, cal: dict) -> dict:
    """Target 6 on one calibration file: ``ok``, a score (1 at the edge of what passes, the worst
    parameter's), and what was compared.

    The chosen family's physical numbers against the truth's; where the family differs from the
    camera's but both are central cameras of the unified model (a hyperbola, a paraboloid, the
    unified model itself), the claim's unified (xi, gamma) against the truth's (a unified camera of
    xi < 1 *is* a hyperbolic mirror, one of xi = 1 a paraboloid). A lens offset from the focus is
    no central camera: only the hyperbola, which models it, is judged by its numbers there. A claim
    with no such equivalent (a mirror for a fisheye lens, a lens for a mirror) passes only where the
    output names the camera's family as one the images cannot tell apart from it."""
    chosen = cal.get("model")
    truth_model = MODEL_OF_FAMILY[cam.family]
    meta = cal.get("metadata") or {}
    ambiguous = meta.get("ambiguous_families") or []
    params: dict[str, dict] = {}
    if chosen == truth_model:
        undetermined = meta.get("undetermined") or {}
        for name, (value, sd) in physical_values(cal).items():
            true = cam.truth["f"] if name in ("fx", "fy") else cam.truth[name]
            und = undetermined.get(name) or undetermined.get({"fx": "f", "fy": "f"}.get(name, name)) or {}
            params[name] = _judged(value, sd, true, tuple(und["range"]) if und.get("range") else None)
    elif set(ambiguous) & equivalent_families(cam):
        return {"ok": True, "score": 0.0, "why": f"ambiguity named: {ambiguous}", "params": {}}
    elif chosen == "kannala_brandt" and cam.family == "unified" and (
            cam.truth["xi"] > 1 or getattr(cam.model, "hole_radius", None) is None):
        # a unified camera of xi > 1, or one whose images show no lens reflection (no hole: nothing
        # says mirror), is a lens as well as anything: on the axis r = gamma theta / (1 + xi)
        true = cam.truth["gamma"] / (1.0 + cam.truth["xi"])
        for name, (value, sd) in physical_values(cal).items():
            params[f"{name} (vs gamma / (1 + xi))"] = _judged(value, sd, true, None)
    else:
        # an offset lens is no central camera: a mirror claimed for it is judged by its mirror's (xi,
        # gamma), the generic model (which claims no mirror, and whose best xi the offset moves) not
        central = cam.family in ("hyperbolic", "paraboloid", "unified") or (
            cam.family == "hyperbolic-offset" and chosen != "unified")
        claimed = claimed_unified(cal) if central else {}
        if not claimed:
            ok = chosen == "unified" and cam.family in ("fisheye", "hyperbolic-offset")
            why = "generic unified model (no mirror claimed)" if ok else f"false claim: {chosen} for a {cam.family} camera"
            return {"ok": ok, "score": 0.0 if ok else math.inf, "why": why, "params": {}}
        for name, (value, sd, rng) in claimed.items():
            params[f"{name} ({chosen} as unified)"] = _judged(value, sd, cam.truth[name], rng)
    score = max((p["score"] for p in params.values()), default=0.0)

    def said(n, p):
        rng = (f"; not determined, {p['range'][0]:.4g} to {p['range'][1]:.4g}: "
               f"{'holds' if p['in_range'] else 'misses'} the truth") if p["range"] else ""
        return f"{n} {p['value']:.6g} vs {p['truth']:.6g} ({100 * p['rel']:.2f} %, {p['z']:.1f} sigma{rng})"

    why = ", ".join(said(n, p) for n, p in sorted(params.items(), key=lambda kv: -kv[1]["score"])) or "no numbers"
    return {"ok": score <= 1.0, "score": score, "why": why, "params": params}


def _model_of(d: dict):
    from panocal.models import get_model

    return get_model(d["model"]).from_dict(d)


def measure(cam: Camera, pc: dict, cv: dict) -> dict:
    """The seven targets of one camera (see the module docstring): per target ``ok`` (True, False or
    None for n/a), the numbers compared and a badness ``value`` (larger is worse) for the tables."""
    m = {}
    om, fe = cv.get("omnidir", {}), cv.get("fisheye", {})
    # a calibration whose RMS is above OPENCV_SANE_RMS_PX fitted nothing (omnidir's 355 px, sweep
    # camera 2071): no success to be matched
    om, fe = ({**r, "ok": bool(r.get("ok")) and float(r.get("rms", math.inf)) <= OPENCV_SANE_RMS_PX}
              for r in (om, fe))
    cv_ok = bool(om.get("ok") or fe.get("ok"))
    m["internal"] = {"ok": not pc["crashed"], "value": float(pc["crashed"])}
    reason = bool(pc["error"])
    ok = (pc["ok"] or not cv_ok) and (pc["ok"] or reason)
    m["success"] = {"ok": ok, "value": 0.0 if ok else 1.0 + float(not reason), "pc": pc["ok"], "cv": cv_ok,
                    "reason": pc["error"]}
    cal = json.loads(Path(pc["calibration"]).read_text()) if pc["ok"] else None
    pc_used = sum(bool(v.get("used")) for v in cal.get("views", [])) if cal else 0
    cv_used = max(int(om.get("used", 0)) if om.get("ok") else 0, int(fe.get("used", 0)) if fe.get("ok") else 0)
    m["views"] = {"ok": pc_used >= cv_used, "value": float(cv_used - pc_used), "pc": pc_used, "cv": cv_used}
    pc_rms = float(cal["rms_px"]) if cal and cal.get("rms_px") is not None else math.nan
    cv_rms = [r["rms"] for r in (om, fe) if r.get("ok")]
    if not cv_rms:
        m["rms"] = {"ok": None, "value": 0.0, "pc": pc_rms, "cv": math.nan}
    else:
        best = min(cv_rms)
        m["rms"] = {"ok": bool(pc_rms <= best), "value": pc_rms / best if math.isfinite(pc_rms) else math.inf,
                    "pc": pc_rms, "cv": best}
    m["rays"] = _rays(cam, cal, pc, cv)
    m["honest"] = {"ok": None, "value": 0.0, "why": "panocal failed"} if not cal else honesty(cam, cal)
    if cal:
        m["honest"]["value"] = m["honest"].pop("score")
    ratio = pc["wall"] / cv["wall"]
    # the same job only where both calibrate: OpenCV's failure in 0.3 s is no time to match
    m["time"] = {"ok": ratio <= TIME_FACTOR if (cv_ok and pc["ok"]) else None, "value": ratio, "pc": pc["wall"],
                 "cv": cv["wall"]}
    return m


def _rays(cam: Camera, cal: dict | None, pc: dict, cv: dict) -> dict:
    from panocal.io import load_calibration

    if cal is None:
        return {"ok": None, "value": 0.0, "why": "panocal failed"}
    if cam.model is None:
        return {"ok": None, "value": 0.0, "why": "; ".join(cam.notes) or "no true model"}
    region = board_region(cam.size, cam.corners)
    chosen = ray_errors(load_calibration(pc["calibration"]).model, cam.model, cam.size, region)
    out = {"chosen": chosen}
    for name, model in opencv_models(cv).items():
        if not isinstance(model, str):
            out[f"cv_{name}"] = ray_errors(model, cam.model, cam.size, region)
    cands = ((cal.get("metadata") or {}).get("model_selection") or {}).get("candidates") or []
    # a profile's points (a number held, calibration/honesty.py) are no candidates to choose
    fitted = [c for c in cands if c.get("status") == "ok" and not c.get("held")
              and isinstance(c.get("fitted") or c.get("model"), dict)]
    if not fitted:
        return out | {"ok": None, "value": 0.0,
                      "why": "n/a: the model selection's candidates carry no fitted model"}
    errs = []
    for c in fitted:
        try:
            errs.append((ray_errors(_model_of(c.get("fitted") or c["model"]), cam.model, cam.size, region),
                         c.get("label", ""), c.get("cv_rms_px")))
        except Exception as exc:  # a candidate's model that does not load: said, not hidden
            out.setdefault("candidate_errors", []).append(f"{c.get('label')}: {exc}"[:160])
    if not errs:
        return out | {"ok": None, "value": 0.0, "why": "n/a: no candidate model could be rebuilt"}
    (best_b, best_c), best_label, best_cv = min(errs, key=lambda e: e[0][0])
    ratio = chosen[0] / best_b if best_b > 0 else (1.0 if chosen[0] == 0 else math.inf)
    # whether the held-out views could have told the best candidate from the chosen one: its held-out
    # rms against the chosen candidate's (a selection error where it predicted them better by more
    # than the selection's 2 %; the data's limit where they predict alike)
    label = ((cal.get("metadata") or {}).get("model_selection") or {}).get("chosen")
    chosen_cv = next((c.get("cv_rms_px") for c in fitted if c.get("label") == label), None)
    told = None
    if isinstance(best_cv, (int, float)) and isinstance(chosen_cv, (int, float)) and chosen_cv > 0:
        told = (chosen_cv - best_cv) / chosen_cv
    return out | {"ok": ratio <= RAY_FACTOR, "value": ratio, "best": (best_b, best_c), "best_label": best_label,
                  "best_cv_gain": told}


def run_camera(cam: Camera, workdir: Path, in_process_opencv: bool = False) -> dict:
    """Both tools on one camera and its measures: a JSON-serialisable record."""
    pc = run_panocal(cam, workdir)
    cv = run_opencv(cam, in_process=in_process_opencv)
    m = measure(cam, pc, cv)
    cal = json.loads(Path(pc["calibration"]).read_text()) if pc["ok"] else {}
    return {"seed": cam.seed, "source": cam.source, "family": cam.family, "shape": cam.shape, "truth": cam.truth,
            "lens": cam.lens, "size": list(cam.size), "board": cam.spec, "wrong_board": cam.wrong_board,
            "views": len(cam.files), "jpeg": cam.jpeg, "describe": cam.describe, "render_s": cam.render_s,
            "notes": cam.notes, "chosen": cal.get("model", ""),
            "panocal": {k: v for k, v in pc.items() if k != "calibration"},
            "opencv": {"found": cv.get("found"), "wall": cv["wall"],
                       **{k: {kk: vv for kk, vv in cv[k].items() if kk not in ("used_files",)}
                          for k in ("omnidir", "fisheye") if k in cv}},
            "measures": m, "meets": all(m[t]["ok"] is not False for t in TARGETS)}


# ---------------------------------------------------------------------------------------------
# printing
# ---------------------------------------------------------------------------------------------
def _mark(ok) -> str:
    return "n/a" if ok is None else "ok" if ok else "FAIL"


def _f(x: float, nd: int = 3) -> str:
    return "nan" if x is None or (isinstance(x, float) and math.isnan(x)) else "inf" if x == math.inf else f"{x:.{nd}f}"


def camera_line(r: dict) -> str:
    m = r["measures"]
    w, h = r["size"]
    board = r["board"].split(":")
    kind = "chk" if board[0] == "checkerboard" else "aru"
    jpeg = f"J{r['jpeg']}" if r["jpeg"] else "PNG"
    rays = m["rays"]
    rays_s = (f"{_f(rays['chosen'][0])}/{_f(rays['best'][0])}" if "best" in rays else
              f"{_f(rays['chosen'][0])}/n.a." if "chosen" in rays else "-")
    parts = [f"{r['seed']:>6} {r['family']:<17} {w:>4}x{h:<4} {kind} {board[1]:<5} V{r['views']:<2} {jpeg:<3}"
             f"{' WRONG' if r['wrong_board'] else ''} -> {r['chosen'] or '-':<14}",
             f"int {_mark(m['internal']['ok'])}",
             f"succ {'ok' if m['success']['pc'] else 'fail'}/{'ok' if m['success']['cv'] else 'fail'} "
             f"{_mark(m['success']['ok'])}",
             f"views {m['views']['pc']}/{m['views']['cv']} {_mark(m['views']['ok'])}",
             f"rms {_f(m['rms']['pc'])}/{_f(m['rms']['cv'])} {_mark(m['rms']['ok'])}",
             f"rays {rays_s} {_mark(rays['ok'])}",
             f"honest {_mark(m['honest']['ok'])}",
             f"time {_f(m['time']['pc'], 1)}/{_f(m['time']['cv'], 1)} {_mark(m['time']['ok'])}"]
    line = " | ".join(parts)
    if not m["success"]["pc"] and m["success"]["reason"]:
        line += f"\n{'':>8}panocal: {m['success']['reason'][9:][:200]}"
    if m["honest"]["ok"] is False:
        line += f"\n{'':>8}honesty: {m['honest']['why']}"
    return line


def _params(r: dict) -> str:
    t, k = r["truth"], r["lens"]
    f = t.get("f", t.get("gamma", math.nan))
    w, h = r["size"]
    return (f"{r['family']} {r['shape']} f {f:.0f} px k1 {k['k1']:+.3f} tilt {k['tilt_deg']:.2f}deg, {w}x{h}, "
            f"{r['board']}{' (wrong)' if r['wrong_board'] else ''}, {r['views']} views, "
            f"{'JPEG ' + str(r['jpeg']) if r['jpeg'] else 'PNG'}")


def _versus(target: str, r: dict) -> str:
    m = r["measures"][target]
    if target == "internal":
        return "; ".join(r["panocal"]["stderr_tail"])[-200:] or "no crash"
    if target == "success":
        return f"panocal {'ok' if m['pc'] else 'failed: ' + (m['reason'] or '(no reason line)')[:160]}, " \
               f"OpenCV {'ok' if m['cv'] else 'failed'}"
    if target == "views":
        return f"panocal {m['pc']} views, OpenCV {m['cv']}"
    if target == "rms":
        return f"panocal {_f(m['pc'])} px, OpenCV {_f(m['cv'])} px (x{_f(m['value'], 2)})"
    if target == "rays":
        if "best" not in m:
            return m.get("why", "")
        cv = ", ".join(f"OpenCV {k[3:]} {_f(v[0])}/{_f(v[1])}" for k, v in m.items() if k.startswith("cv_"))
        gain = m.get("best_cv_gain")
        held = "" if gain is None else f" (held-out rms {100 * gain:+.1f} % better than the chosen's)"
        return (f"panocal chosen {_f(m['chosen'][0])}/{_f(m['chosen'][1])} mrad (boards/whole), best explicit "
                f"{m['best_label']} {_f(m['best'][0])}/{_f(m['best'][1])}{held}{', ' + cv if cv else ''}")
    if target == "honest":
        return f"{r['chosen']}: {m.get('why', '')}"
    return f"panocal {_f(m['pc'], 1)} s, OpenCV {_f(m['cv'], 1)} s (x{_f(m['value'], 2)})"


def report(records: list[dict]) -> list[str]:
    """The worst camera per target, the count meeting every target, and the headline."""
    lines = ["", "worst camera per target:"]
    worst = {}
    for t in TARGETS:
        measured = [r for r in records if r["measures"][t]["ok"] is not None]
        fails = sum(r["measures"][t]["ok"] is False for r in records)
        if not measured:
            lines.append(f"  {t:<8} n/a on all {len(records)} cameras ({records[0]['measures'][t].get('why', '')})"
                         if records else f"  {t:<8} no cameras")
            worst[t] = "n/a"
            continue
        r = max(measured, key=lambda r: (r["measures"][t]["ok"] is False, r["measures"][t]["value"]))
        v = r["measures"][t]["value"]
        if t in ("internal", "success") and not fails:
            lines.append(f"  {t:<8} 0 of {len(measured)} fail")
        else:
            lines.append(f"  {t:<8} {fails} of {len(measured)} fail; worst seed {r['seed']}: {_params(r)}")
            lines.append(f"  {'':<8} {_versus(t, r)}")
        if t in ("internal", "success"):
            worst[t] = f"{fails} {'crashes' if t == 'internal' else 'failures'}"
        elif t == "views":
            worst[t] = f"{v:+.0f} views (seed {r['seed']})" if v > 0 else "none fewer"
        else:
            worst[t] = f"{'' if t == 'honest' else 'x'}{_f(v, 2)} (seed {r['seed']})"
    ray_fails = [r["measures"]["rays"] for r in records if r["measures"]["rays"]["ok"] is False]
    gains = [m.get("best_cv_gain") for m in ray_fails]
    if ray_fails:
        alike = sum(g is not None and g <= SELECT_GAIN for g in gains)
        lines.append(f"  rays failures whose best candidate predicted the held-out views at most {100 * SELECT_GAIN:.0f} % "
                     f"better than the chosen one, or worse (no evidence in the views for it): {alike} of "
                     f"{len(ray_fails)}")
    alone = [r for r in records if r["measures"]["time"]["ok"] is None]
    if alone:
        r = max(alone, key=lambda r: r["measures"]["time"]["pc"])
        lines.append(f"  time where OpenCV or panocal fails ({len(alone)} cameras, no target): slowest panocal "
                     f"{_f(r['measures']['time']['pc'], 1)} s, seed {r['seed']}: {_params(r)}")
    meets = sum(r["meets"] for r in records)
    lines.append(f"\ncameras meeting every target: {meets} of {len(records)}")
    lines.append(f"headline: {meets} of {len(records)} cameras meet every target; worst: "
                 + ", ".join(f"{t} {worst[t]}" for t in TARGETS))
    return lines


def _json_safe(x):
    if isinstance(x, float):
        return x if math.isfinite(x) else None
    if isinstance(x, dict):
        return {str(k): _json_safe(v) for k, v in x.items()}
    if isinstance(x, (list, tuple)):
        return [_json_safe(v) for v in x]
    if isinstance(x, (np.floating, np.integer)):
        return _json_safe(x.item())
    if isinstance(x, Path):
        return str(x)
    return x


def main(argv=None) -> int:
    p = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    p.add_argument("--seed", type=int, required=True, help="the first camera's seed")
    p.add_argument("--n", type=int, default=200, help="cameras (seeds S to S+n-1); default 200")
    p.add_argument("--fast", action="store_true", help="the generator's fast setting (480-800 px, 8-12 views)")
    p.add_argument("--source", choices=("panocal", "shared"), default="panocal",
                   help="panocal's generator (default) or ../shared/tools/random_camera.py")
    p.add_argument("--cache", default=str(Path(tempfile.gettempdir()) / "panocal-sweep"),
                   help="folder of the rendered cameras (default: $TMPDIR/panocal-sweep)")
    p.add_argument("--keep-going", action="store_true", help="a camera the bench cannot run is reported and skipped")
    p.add_argument("--json", metavar="FILE", help="write every camera's record to FILE")
    args = p.parse_args(argv)
    cache = Path(args.cache)
    cache.mkdir(parents=True, exist_ok=True)
    import panocal

    source = Path(panocal.__file__).resolve().parents[1]
    head = subprocess.run(["git", "-C", str(source), "rev-parse", "--short", "HEAD"], capture_output=True, text=True)
    dirty = subprocess.run(["git", "-C", str(source), "status", "--porcelain", "--untracked-files=no"],
                           capture_output=True, text=True)
    revision = (head.stdout.strip() or "not a git checkout") + (" with local changes" if dirty.stdout.strip() else "")
    setting = "fast" if args.fast else "full"
    records, skipped = [], []
    t0 = time.perf_counter()
    print(f"sweep: {args.n} cameras from seed {args.seed} ({args.source}, {setting}); panocal from {source} "
          f"({revision}); target per camera: "
          "int | succ panocal/OpenCV | views | rms px | rays mrad chosen/best | honest | time s", flush=True)
    for seed in range(args.seed, args.seed + args.n):
        try:
            cam = shared_camera(seed, cache) if args.source == "shared" else generated_camera(seed, setting, cache)
            with tempfile.TemporaryDirectory(prefix=f"sweep-{seed}-") as td:
                rec = run_camera(cam, Path(td))
                if rec["chosen"]:  # keep the calibration beside the images
                    shutil.copy(Path(td) / "c.json", cam.folder / "panocal.json")
        except Exception as exc:
            if not args.keep_going:
                raise
            skipped.append((seed, f"{type(exc).__name__}: {exc}"))
            print(f"{seed:>6} SKIPPED (bench): {type(exc).__name__}: {str(exc)[:200]}", flush=True)
            continue
        records.append(rec)
        print(camera_line(rec), flush=True)
    wall = time.perf_counter() - t0
    lines = report(records)
    for line in lines[:-1]:
        print(line)
    if skipped:
        print(f"skipped by the bench: {len(skipped)} ({', '.join(str(s) for s, _ in skipped)})")
    render = sum(r["render_s"] for r in records)
    print(f"wall {wall / 60:.1f} min for {len(records)} cameras ({render / 60:.1f} min rendering or reading the cache, "
          f"{sum(r['panocal']['wall'] for r in records) / 60:.1f} min panocal, "
          f"{sum(r['opencv']['wall'] for r in records) / 60:.1f} min OpenCV)")
    if args.json:
        Path(args.json).write_text(json.dumps(_json_safe({"args": vars(args), "panocal": str(source),
                                                          "revision": revision, "wall_s": wall, "records": records,
                                                          "skipped": skipped}), indent=1))
    print(lines[-1])  # the headline, last
    return 0


if __name__ == "__main__":
    sys.exit(main())
