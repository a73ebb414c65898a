"""Benchmark: the whole calibration command, images in and a file out, against OpenCV's pipeline.

For every set it runs, in the same run and on the same image files,

* ``panocal calibrate --board ... IMAGES -o calib.json`` (the installed console script, as a
  subprocess: Python's start, the imports, reading, detection, fit and writing), and the same
  pipeline in this process with the time of each stage: ``read`` (the files decoded),
  ``circle`` (the mirror's rim and hole), ``detect`` (the first detection pass), ``re-detect``
  (the passes with the fitted model where the first found nothing), ``fit`` (every fit and the
  model selection) and ``other`` (duplicates, coverage);
* OpenCV's pipeline as a user writes it, also as a subprocess of its own (this file with
  ``--opencv-pipeline``) and in this process: ``cv2.imread`` (grey), ``cv2.findChessboardCorners``
  (its default flags, as in opencv_contrib's ``omni_calibration`` sample), then
  ``cv2.findChessboardCornersSB`` where that fails, ``cv2.cornerSubPix`` (5x5 window), then
  ``cv2.omnidir.calibrate`` (flags 0, criteria COUNT+EPS 200, 1e-8: the sample's), and its
  K, xi, D written with ``cv2.FileStorage``.

Sets: the real images of ``../shared/data/opencv_omnidir_catadioptric`` (18 images, 1280x960,
6x9 inner corners), and synthetic sets rendered with :func:`panocal.synth.boards.render_board_set`
(:data:`SPECS`), cached in ``--cache``: the default hyperbolic camera at 1280x1280, 800x800 and
640x480; a paraboloid with a telecentric lens at 1024x1024; and the shapes of real cameras
panocal had not seen, with lens distortion, stronger blur and noise, JPEG-compressed where real ones
are: 752x480 (the fisheye-like unified camera) and 640x480 (hyperbolic) JPEGs of a 7x11 board,
1024x768 with a 6x7 board, a 1280x1024 paraboloid with a 6x8 board, 20 ChArUco views (8x6 squares,
DICT_4X4_50) at 1280x1280, and the demo's 640 px images of a 9x6 board given as 7x5 (``wrong7x5``:
a failing detection must be cheap, and say per view what it saw). OpenCV's ChArUco pipeline is
``CharucoDetector.detectBoard`` on the image and, where that finds fewer than 6 corners, on the
horizontally flipped image (a mirror image's parity), with ``matchImagePoints`` into omnidir.

The corners found are compared with the rendered truth (``corners_px`` of the views): the median and
95th percentile distance to the nearest true corner, px, of panocal's and OpenCV's.

Printed per set: the boards found (panocal against OpenCV; the views each fit used in brackets),
the time per stage (wall, s), the in-process total and its CPU time (which another load on the
machine does not inflate), the command's wall time, and the ratios panocal over OpenCV: the
commands' wall times (the target), in process, CPU, and from images to corners (panocal's read,
circle, detect and re-detect against OpenCV's read and detect). The last line is the headline: the
worst command ratio over the sets, the worst images-to-corners ratio, and whether panocal found
at least as many boards as OpenCV on every set.

    python bench/calibrate_e2e.py [--sets real h1280 h800 h640x480 para1024 j752x480 j640x480 h1024x768
                                  para1280x1024 charuco1280 wrong7x5] [--repeat 1] [--cache DIR] [--jobs N]

``--jobs`` is passed to ``panocal calibrate`` as ``PANOCAL_JOBS`` (detection threads; default: all
cores).
"""

from __future__ import annotations

import argparse
import json
import os
import subprocess
import sys
import tempfile
import time
from pathlib import Path

SHARED = Path(os.environ.get("PANOCAL_SHARED", Path(__file__).resolve().parents[2] / "shared")) / "data"
REAL = SHARED / "opencv_omnidir_catadioptric"
STAGES = ("read", "circle", "detect", "re-detect", "fit", "other")
#: OpenCV's omnidir sample: TermCriteria(COUNT + EPS, 200, 1e-8), flags 0
OMNIDIR_CRITERIA = (3, 200, 1e-8)


# ---------------------------------------------------------------------------------------------
# OpenCV's pipeline (also run on its own as ``--opencv-pipeline``: only numpy and cv2 imported)
# ---------------------------------------------------------------------------------------------
def _parse_spec(spec: str) -> tuple:
    """``("checkerboard", cols, rows, square)`` or ``("charuco", sx, sy, square, marker, dict)`` of a
    panocal board specification (without importing panocal)."""
    parts = spec.split(":")
    cols, rows = (int(v) for v in parts[1].split("x"))
    if parts[0] == "checkerboard":
        return "checkerboard", cols, rows, float(parts[2])
    return "charuco", cols, rows, float(parts[2]), float(parts[3]), parts[4] if len(parts) > 4 else "DICT_4X4_50"


def opencv_pipeline(files: list[str], spec: str, out: str | None = None, keep_corners: bool = False) -> dict:
    """OpenCV's calibration of the images ``files`` (board ``spec``, panocal's board specification):
    per-stage times (s), the boards found, the views ``cv2.omnidir.calibrate`` used, its RMS (px).
    Writes K, xi, D to ``out`` (FileStorage YAML) when given; ``keep_corners`` adds the corners
    found per file (``corners``: file -> (N, 2) px)."""
    import cv2
    import numpy as np

    t0, c0 = time.perf_counter(), time.process_time()
    imgs = [(f, cv2.imread(f, cv2.IMREAD_GRAYSCALE)) for f in files]
    imgs = [(f, g) for f, g in imgs if g is not None]
    t1 = time.perf_counter()
    board = _parse_spec(spec)
    objs, pts, n_sb, corners = [], [], 0, {}
    crit = (cv2.TERM_CRITERIA_EPS + cv2.TERM_CRITERIA_COUNT, 30, 0.01)
    if board[0] == "checkerboard":
        _, cols, rows, square = board
        size = (cols, rows)
        obj = np.zeros((cols * rows, 1, 3), np.float64)
        obj[:, 0, :2] = np.mgrid[0:cols, 0:rows].T.reshape(-1, 2) * square
        for f, g in imgs:
            ok, c = cv2.findChessboardCorners(g, size, cv2.CALIB_CB_ADAPTIVE_THRESH | cv2.CALIB_CB_NORMALIZE_IMAGE)
            if not ok:
                ok, c = cv2.findChessboardCornersSB(g, size, cv2.CALIB_CB_EXHAUSTIVE)
                n_sb += int(bool(ok))
            if ok:
                c = cv2.cornerSubPix(g, np.ascontiguousarray(c, np.float32), (5, 5), (-1, -1), crit)
                pts.append(c.astype(np.float64).reshape(-1, 1, 2))
                objs.append(obj)
                corners[f] = pts[-1].reshape(-1, 2)
    else:
        _, sx, sy, square, marker, name = board
        cb = cv2.aruco.CharucoBoard((sx, sy), square, marker,
                                    cv2.aruco.getPredefinedDictionary(getattr(cv2.aruco, name)))
        det = cv2.aruco.CharucoDetector(cb)
        for f, g in imgs:
            cc, ci, _, _ = det.detectBoard(g)
            if ci is None or len(ci) < 6:  # a mirror image has odd parity: the markers read flipped
                flipped = np.ascontiguousarray(g[:, ::-1])
                cc, ci, _, _ = det.detectBoard(flipped)
                if ci is not None and len(ci):
                    cc = cc.copy()
                    cc[..., 0] = (g.shape[1] - 1) - cc[..., 0]
                n_sb += int(ci is not None and len(ci) >= 6)
            if ci is not None and len(ci) >= 6:
                o, q = cb.matchImagePoints(cc, ci)
                objs.append(o.astype(np.float64).reshape(-1, 1, 3))
                pts.append(q.astype(np.float64).reshape(-1, 1, 2))
                corners[f] = pts[-1].reshape(-1, 2)
    t2 = time.perf_counter()
    rms, used = float("nan"), 0
    if len(pts) >= 3:
        try:
            rms, K, xi, D, _, _, idx = cv2.omnidir.calibrate(objs, pts, imgs[0][1].shape[::-1], None, None,
                                                            None, 0, OMNIDIR_CRITERIA)
            used = int(np.asarray(idx).size)
            if out:
                fs = cv2.FileStorage(out, cv2.FILE_STORAGE_WRITE)
                fs.write("K", K)
                fs.write("xi", float(np.ravel(xi)[0]))
                fs.write("D", D)
                fs.release()
        except cv2.error:
            rms = float("nan")
    t3 = time.perf_counter()
    res = {"read": t1 - t0, "detect": t2 - t1, "fit": t3 - t2, "total": t3 - t0, "cpu": time.process_time() - c0,
           "found": len(pts), "found_sb": n_sb, "used": used, "rms": float(rms), "n": len(imgs)}
    if keep_corners:
        res["corners"] = corners
    return res


# ---------------------------------------------------------------------------------------------
# the sets
# ---------------------------------------------------------------------------------------------
#: Blur and noise of the sets of real cameras' shapes (a little more than ImageEffects' defaults).
REAL_EFFECTS = dict(blur_sigma_px=0.9, vignetting=0.3, read_noise=0.01, shot_noise=0.003)

#: The synthetic sets: camera family, image size (w, h), the board rendered (panocal's
#: specification), the board given to the command (``given``, default the rendered one), board
#: distances (m), views, seed, and optionally lens ``distortion`` (k1, k2, p1, p2), ``effects``
#: (ImageEffects fields), ``jpeg`` quality, ``supersample``.
SPECS = {
    "h1280": dict(family="hyperbolic", size=(1280, 1280), board="checkerboard:9x6:0.06", distance=(0.3, 0.8), n=16,
                  seed=1),
    "h800": dict(family="hyperbolic", size=(800, 800), board="checkerboard:9x6:0.04", distance=(0.3, 0.8), n=16,
                 seed=2),
    "h640x480": dict(family="hyperbolic", size=(640, 480), board="checkerboard:8x6:0.03", distance=(0.25, 0.6), n=14,
                     seed=3),
    "para1024": dict(family="paraboloid-e2e", size=(1024, 1024), board="checkerboard:9x6:0.05", distance=(0.3, 0.8),
                     n=16, seed=4),
    "j752x480": dict(family="unified", size=(752, 480), board="checkerboard:7x11:0.04", distance=(0.35, 0.8), n=15,
                     seed=5, distortion=(0.06, -0.004, 0.0005, -0.0003), effects=REAL_EFFECTS, jpeg=90),
    "j640x480": dict(family="hyperbolic", size=(640, 480), board="checkerboard:7x11:0.03", distance=(0.3, 0.7), n=15,
                     seed=6, distortion=(-0.03, 0.004, 0.0004, -0.0002), effects=REAL_EFFECTS, jpeg=90),
    "h1024x768": dict(family="hyperbolic", size=(1024, 768), board="checkerboard:6x7:0.05", distance=(0.3, 0.8),
                      n=15, seed=7, distortion=(0.03, -0.002, 0.0, 0.0), effects=REAL_EFFECTS),
    "para1280x1024": dict(family="paraboloid", size=(1280, 1024), board="checkerboard:6x8:0.05",
                          distance=(0.3, 0.8), n=15, seed=8, distortion=(0.02, -0.001, 0.0, 0.0),
                          effects=REAL_EFFECTS),
    "charuco1280": dict(family="hyperbolic", size=(1280, 1280), board="charuco:8x6:0.05:0.037:DICT_4X4_50",
                        distance=(0.35, 0.9), n=20, seed=9, distortion=(0.02, 0.0, 0.0, 0.0), effects=REAL_EFFECTS),
    # the demo's images (panocal demo: 640 px, 12 views of a 9x6 board, supersample 2) given as 7x5
    "wrong7x5": dict(family="hyperbolic", size=(640, 640), board="checkerboard:9x6:0.05",
                     given="checkerboard:7x5:0.05", distance=(0.4, 1.2), n=12, seed=10, supersample=2),
}


def _synthetic_specs() -> dict[str, dict]:
    return dict(SPECS)


def _camera(spec: dict):
    from panocal.synth.camera import default_camera, default_paraboloid, default_unified

    w, h = spec["size"]
    extra = {"distortion": tuple(spec["distortion"])} if "distortion" in spec else {}
    if spec["family"] == "hyperbolic":
        return default_camera(w, h, **extra)
    if spec["family"] == "paraboloid":
        return default_paraboloid(w, h, **extra)
    if spec["family"] == "unified":
        return default_unified(w, h, **extra)
    from panocal.models import ParaboloidCamera

    # para1024: the default camera's field of view (rim at ~19 degrees above the horizon) with a
    # paraboloid: h = 15 mm, the rim circle at 96 % of the shorter side
    s = min(w, h) / 2 * 0.96
    hh = 0.015
    rim = hh * 1.4  # mirror radius of the rim (m): elevation atan((r^2/(2h) - h/2) / r) ~ 19 degrees
    mag = s / rim
    return ParaboloidCamera(h=hh, magnification=mag, cx=(w - 1) / 2, cy=(h - 1) / 2, rim_radius=rim,
                            hole_radius=0.07 * min(w, h))


def _spec_record(spec: dict) -> dict:
    return json.loads(json.dumps(spec))  # tuples as lists, as read back


def synthetic_set(name: str, spec: dict, cache: Path) -> tuple[list[str], str, str]:
    """The image files of a synthetic set (rendered once into ``cache``, with the true corners in
    ``truth.npz``), the board rendered and the board given (panocal's specifications)."""
    import cv2
    import numpy as np

    from panocal.calibration.boards import parse_board
    from panocal.synth.boards import render_board_set
    from panocal.synth.render import ImageEffects

    folder = cache / name
    done = folder / "done.json"
    ext = "jpg" if spec.get("jpeg") else "png"
    if not (done.exists() and json.loads(done.read_text()) == _spec_record(spec)):
        folder.mkdir(parents=True, exist_ok=True)
        for f in list(folder.glob("*.png")) + list(folder.glob("*.jpg")):
            f.unlink()
        w, h = spec["size"]
        views = render_board_set(_camera(spec), parse_board(spec["board"]), spec["n"],
                                 rng=np.random.default_rng(spec["seed"]), width=w, height=h,
                                 distance=tuple(spec["distance"]), effects=ImageEffects(**spec.get("effects", {})),
                                 supersample=spec.get("supersample", 4))
        params = [cv2.IMWRITE_JPEG_QUALITY, int(spec["jpeg"])] if spec.get("jpeg") else []
        for i, v in enumerate(views):
            cv2.imwrite(str(folder / f"view{i:02d}.{ext}"), v.image, params)
        np.savez(folder / "truth.npz", names=np.array([f"view{i:02d}.{ext}" for i in range(len(views))]),
                 corners=np.stack([v.corners_px for v in views]), ids=views[0].corner_ids)
        done.write_text(json.dumps(_spec_record(spec)))
    return sorted(str(f) for f in folder.glob(f"*.{ext}")), spec["board"], spec.get("given", spec["board"])


def real_set() -> tuple[list[str], str, str] | None:
    if not REAL.is_dir():
        return None
    files = sorted((str(f) for f in REAL.glob("*.jpg")), key=lambda p: int(Path(p).stem))
    # 6x9 inner corners (the data's README); square size not documented
    return files, "checkerboard:6x9:0.02", "checkerboard:6x9:0.02"


def corner_errors(corners: dict, files: list[str]) -> tuple[float, float] | None:
    """(median, 95th percentile) px of the distance of every corner found (``corners``: file ->
    (N, 2) px) to the nearest true corner of its view (the set's ``truth.npz``), or None without a truth."""
    import numpy as np

    if not files:
        return None
    truth = Path(files[0]).parent / "truth.npz"
    if not truth.exists():
        return None
    t = np.load(truth)
    gt = dict(zip((str(n) for n in t["names"]), t["corners"]))
    err = []
    for f, q in corners.items():
        g = gt.get(Path(f).name)
        if g is None or not len(q):
            continue
        g = g[np.isfinite(g).all(axis=1)]
        err.append(np.min(np.linalg.norm(np.asarray(q)[:, None, :] - g[None], axis=-1), axis=1))
    if not err:
        return None
    e = np.concatenate(err)
    return float(np.median(e)), float(np.percentile(e, 95))


# ---------------------------------------------------------------------------------------------
# panocal, in process with the time of each stage
# ---------------------------------------------------------------------------------------------
def panocal_stages(files: list[str], board_spec: str) -> dict:
    """The CLI's pipeline in this process: time per stage (s), boards found, views used, ok, the
    corners found (``corners``: file -> (N, 2) px), and the error (with every view's reason) when it
    raised one."""
    import panocal.calibration.calibrate as cal
    from panocal.calibration.boards import parse_board
    from panocal.errors import PanocalError

    board = parse_board(board_spec)
    spent = dict.fromkeys(STAGES, 0.0)
    saved = {}

    def timed(name, stage):
        fn = getattr(cal, name)
        saved[name] = fn

        def wrapper(*a, **k):
            t = time.perf_counter()
            try:
                return fn(*a, **k)
            finally:
                spent[stage] += time.perf_counter() - t
        setattr(cal, name, wrapper)

    for name, stage in (("estimate_mirror_circle", "circle"), ("fit_calibration", "fit"), ("select_model", "fit"),
                        ("quick_model", "fit")):
        if hasattr(cal, name):
            timed(name, stage)
    opened: dict[str, float] = {}

    def progress(stage, done, total):
        # a pass of a detection stage runs from its (stage, 0, n) call to its (stage, n, n) call
        if stage not in ("detect", "re-detect"):
            return
        now = time.perf_counter()
        if done == 0 and stage not in opened:
            opened[stage] = now
        if done >= total and stage in opened:
            spent[stage] += now - opened.pop(stage)

    res, error = None, ""
    try:
        t0, c0 = time.perf_counter(), time.process_time()
        images = cal.read_images(files)
        t1 = time.perf_counter()
        try:
            res = cal.calibrate_images(images, board, progress=progress)
        except PanocalError as exc:
            error = str(exc)
        t2 = time.perf_counter()
    finally:
        for name, fn in saved.items():
            setattr(cal, name, fn)
    spent["read"] = t1 - t0
    spent["other"] = max(0.0, (t2 - t1) - sum(spent[s] for s in ("circle", "detect", "re-detect", "fit")))
    spent["total"] = t2 - t0
    spent["cpu"] = time.process_time() - c0
    if res is None:
        return spent | {"found": 0, "used": 0, "ok": False, "rms": float("nan"), "chosen": "", "corners": {},
                        "error": error}
    found = sum(1 for v in res.views if v.method)  # a board found (also a near-duplicate view of it)
    return spent | {"found": found, "used": sum(v.used for v in res.views), "ok": bool(res.ok),
                    "rms": float(res.rms_px) if res.rms_px is not None else float("nan"),
                    "chosen": (res.selection or {}).get("chosen", "") if getattr(res, "selection", None) else "",
                    "corners": {v.file: v.corners_px for v in res.views if v.method and len(v.corners_px)},
                    "error": ""}


def _user_env() -> dict:
    """This process's environment as a user's shell has it: Python caches the modules' bytecode
    (a ``PYTHONDONTWRITEBYTECODE`` set here, as on some CI machines, would make every command
    compile its modules again; the first of ``--repeat`` runs writes the cache)."""
    env = dict(os.environ)
    env.pop("PYTHONDONTWRITEBYTECODE", None)
    return env


def _child_cpu() -> float:
    """CPU time (user + system, s) of this process's finished children so far."""
    t = os.times()
    return t.children_user + t.children_system


def panocal_command(files: list[str], board_spec: str, out: Path, jobs: int | None) -> dict:
    """``panocal calibrate`` as a subprocess: wall and CPU time (s), exit code, the error line."""
    exe = Path(sys.executable).parent / "panocal"
    env = _user_env()
    if jobs:
        env["PANOCAL_JOBS"] = str(jobs)
    t, c = time.perf_counter(), _child_cpu()
    r = subprocess.run([str(exe), "calibrate", "--board", board_spec, *files, "-o", str(out)], capture_output=True,
                       text=True, env=env)
    wall, cpu = time.perf_counter() - t, _child_cpu() - c
    err = [ln for ln in r.stderr.splitlines() if ln.startswith("panocal:")]
    return {"wall": wall, "cpu": cpu, "rc": r.returncode, "error": err[-1][:160] if err else ""}


def opencv_command(files: list[str], spec: str, out: Path) -> dict:
    """This file's ``--opencv-pipeline`` as a subprocess: wall and CPU time (s) and the in-process figures."""
    t, c = time.perf_counter(), _child_cpu()
    r = subprocess.run([sys.executable, __file__, "--opencv-pipeline", "--board", spec, "-o", str(out), *files],
                       capture_output=True, text=True, env=_user_env())
    wall, cpu = time.perf_counter() - t, _child_cpu() - c
    if r.returncode != 0:
        raise RuntimeError(f"OpenCV pipeline failed: {r.stderr.strip()[-300:]}")
    return json.loads(r.stdout.strip().splitlines()[-1]) | {"wall": wall, "cpu_cmd": cpu}


# ---------------------------------------------------------------------------------------------
def run_set(name: str, files: list[str], spec: str, tmp: Path, repeat: int, jobs: int | None) -> dict:
    best = {}
    for _ in range(repeat):
        runs = {"cv_cmd": opencv_command(files, spec, tmp / f"{name}_omnidir.yaml"),
                "pc_cmd": panocal_command(files, spec, tmp / f"{name}_calib.json", jobs),
                "cv": opencv_pipeline(files, spec, keep_corners=True),
                "pc": panocal_stages(files, spec)}
        for k, v in runs.items():
            key = "wall" if k.endswith("cmd") else "total"
            if k not in best or v[key] < best[k][key]:
                best[k] = v
    return best


def _fmt_row(label: str, d: dict, keys) -> str:
    return f"  {label:<22}" + "".join(f"{d.get(k, float('nan')):>10.2f}" for k in keys)


def _fmt_err(e) -> str:
    return "-" if e is None else f"{e[0]:.3f}/{e[1]:.3f} px"


def main(argv=None) -> int:
    p = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    p.add_argument("--sets", nargs="*", help=f"sets to run (default: all): real, {', '.join(SPECS)}")
    p.add_argument("--repeat", type=int, default=1, help="runs per set; the fastest is shown")
    p.add_argument("--cache", default=str(Path(tempfile.gettempdir()) / "panocal-e2e-sets"),
                   help="folder of the rendered synthetic sets")
    p.add_argument("--jobs", type=int, help="detection threads of panocal calibrate (PANOCAL_JOBS)")
    p.add_argument("--opencv-pipeline", action="store_true", help=argparse.SUPPRESS)
    p.add_argument("--board", help=argparse.SUPPRESS)
    p.add_argument("-o", help=argparse.SUPPRESS)
    p.add_argument("files", nargs="*", help=argparse.SUPPRESS)
    args = p.parse_args(argv)
    if args.opencv_pipeline:
        print(json.dumps(opencv_pipeline(args.files, args.board, args.o)))
        return 0

    sets: dict[str, tuple] = {}
    real = real_set()
    if real is not None:
        sets["real"] = real
    cache = Path(args.cache)
    for name, spec in _synthetic_specs().items():
        if args.sets and name not in args.sets:
            continue
        sets[name] = synthetic_set(name, spec, cache)
    if args.sets:
        sets = {k: v for k, v in sets.items() if k in args.sets}
    results = {}
    with tempfile.TemporaryDirectory() as td:
        for name, (files, shown, given) in sets.items():
            r = run_set(name, files, given, Path(td), args.repeat, args.jobs)
            results[name] = r
            pc, cv, pcc, cvc = r["pc"], r["cv"], r["pc_cmd"], r["cv_cmd"]
            board = shown.split(":")[1] + (f" given as {given.split(':')[1]}" if given != shown else "")
            kind = "" if shown.startswith("checkerboard") else " ChArUco"
            print(f"\n{name}: {len(files)} images, board{kind} {board}; boards found panocal {pc['found']} "
                  f"(fit used {pc['used']}{', ' + pc['chosen'] if pc['chosen'] else ''}, "
                  f"{'ok' if pc['ok'] else 'FAILED'}, rms {pc['rms']:.3f} px), OpenCV {cv['found']} "
                  f"({cv['found_sb']} by the SB detector{' or flipped' if kind else ''}; omnidir used {cv['used']}, "
                  f"rms {cv['rms']:.3f} px)")
            pe, ce = corner_errors(pc["corners"], files), corner_errors(cv["corners"], files)
            if pe is not None or ce is not None:
                print(f"  corner error against the truth (median/p95): panocal {_fmt_err(pe)}, OpenCV {_fmt_err(ce)}")
            if pc["error"]:
                print(f"  panocal: {pc['error'][:400]}")
            keys = STAGES + ("total", "cpu")
            print(f"  {'':<22}" + "".join(f"{k:>10}" for k in keys) + f"{'command':>10}{'cmd cpu':>10}")
            print(_fmt_row("panocal", pc, keys) + f"{pcc['wall']:>10.2f}{pcc['cpu']:>10.2f}"
                  + (f"   exit {pcc['rc']}: {pcc['error']}" if pcc["rc"] else ""))
            print(_fmt_row("OpenCV", cv, keys) + f"{cvc['wall']:>10.2f}{cvc['cpu_cmd']:>10.2f}")
            r["ratio"] = pcc["wall"] / cvc["wall"]
            r["ratio_cpu"] = pcc["cpu"] / max(cvc["cpu_cmd"], 1e-9)
            r["ratio_in"] = pc["total"] / cv["total"]
            r["ratio_mine"] = sum(pc[k] for k in ("read", "circle", "detect", "re-detect")) / (cv["read"] + cv["detect"])
            print(f"  ratio panocal/OpenCV: command {r['ratio']:.2f} (CPU {r['ratio_cpu']:.2f}), in process "
                  f"{r['ratio_in']:.2f} (CPU {pc['cpu'] / cv['cpu']:.2f}); images to corners (read, circle, detect, "
                  f"re-detect against read, detect) {r['ratio_mine']:.2f}; fit {pc['fit']:.2f} s of panocal's "
                  f"{pc['total']:.2f} s ({100 * pc['fit'] / max(pc['total'], 1e-9):.0f} %)")
    if not results:
        print("no sets")
        return 1
    worst = max(results, key=lambda k: results[k]["ratio"])
    worst_cpu = max(results, key=lambda k: results[k]["ratio_cpu"])
    as_many = [k for k, r in results.items() if r["pc"]["found"] < r["cv"]["found"]]
    worst_det = max(results, key=lambda k: results[k]["ratio_mine"])
    print(f"\nheadline: worst end-to-end ratio panocal/OpenCV {results[worst]['ratio']:.2f} ({worst}; target <= 1.5), "
          f"CPU {results[worst_cpu]['ratio_cpu']:.2f} ({worst_cpu}), images to corners "
          f"{results[worst_det]['ratio_mine']:.2f} ({worst_det}); panocal found at least as many boards as OpenCV on "
          f"every set: {'yes' if not as_many else 'NO (' + ', '.join(as_many) + ')'}")
    return 0


if __name__ == "__main__":
    sys.exit(main())
