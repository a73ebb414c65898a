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
(the default hyperbolic camera at 1280x1280, 800x800 and 640x480; a paraboloid with a telecentric
lens at 1024x1024 when :class:`panocal.models.ParaboloidCamera` is there), cached in ``--cache``.

Printed per set: the boards found (panocal against OpenCV; the views each fit used in brackets),
the time per stage (wall, s), the in-process total and its CPU time (which another load on the
machine does not inflate), the command's wall time, and the ratios panocal over OpenCV: the
commands' wall times (the target), in process, CPU, and from images to corners (panocal's read,
circle, detect and re-detect against OpenCV's read and detect). The last line is the headline: the
worst command ratio over the sets, the worst images-to-corners ratio, and whether panocal found
at least as many boards as OpenCV on every set.

    python bench/calibrate_e2e.py [--sets real h1280 h800 h640x480 para1024] [--repeat 1]
                                  [--cache DIR] [--jobs N]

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
def opencv_pipeline(files: list[str], cols: int, rows: int, square: float, out: str | None = None) -> dict:
    """OpenCV's calibration of the images ``files`` (a board of ``cols`` x ``rows`` inner corners,
    ``square`` m): per-stage times (s), the boards found, the views ``cv2.omnidir.calibrate`` used,
    its RMS (px). Writes K, xi, D to ``out`` (FileStorage YAML) when given."""
    import cv2
    import numpy as np

    t0, c0 = time.perf_counter(), time.process_time()
    imgs = [cv2.imread(f, cv2.IMREAD_GRAYSCALE) for f in files]
    imgs = [g for g in imgs if g is not None]
    t1 = time.perf_counter()
    size = (cols, rows)
    obj = np.zeros((cols * rows, 1, 3), np.float64)
    obj[:, 0, :2] = np.mgrid[0:cols, 0:rows].T.reshape(-1, 2) * square
    pts, n_sb = [], 0
    crit = (cv2.TERM_CRITERIA_EPS + cv2.TERM_CRITERIA_COUNT, 30, 0.01)
    for g in imgs:
        ok, c = cv2.findChessboardCorners(g, size, cv2.CALIB_CB_ADAPTIVE_THRESH | cv2.CALIB_CB_NORMALIZE_IMAGE)
        if not ok:
            ok, c = cv2.findChessboardCornersSB(g, size, cv2.CALIB_CB_EXHAUSTIVE)
            n_sb += int(bool(ok))
        if ok:
            c = cv2.cornerSubPix(g, np.ascontiguousarray(c, np.float32), (5, 5), (-1, -1), crit)
            pts.append(c.astype(np.float64).reshape(-1, 1, 2))
    t2 = time.perf_counter()
    rms, used = float("nan"), 0
    if len(pts) >= 3:
        try:
            rms, K, xi, D, _, _, idx = cv2.omnidir.calibrate([obj] * len(pts), pts, imgs[0].shape[::-1], None, None,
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
    return {"read": t1 - t0, "detect": t2 - t1, "fit": t3 - t2, "total": t3 - t0, "cpu": time.process_time() - c0,
            "found": len(pts),
            "found_sb": n_sb, "used": used, "rms": float(rms), "n": len(imgs)}


# ---------------------------------------------------------------------------------------------
# the sets
# ---------------------------------------------------------------------------------------------
def _synthetic_specs() -> dict[str, dict]:
    specs = {
        "h1280": dict(family="hyperbolic", size=(1280, 1280), board=(9, 6, 0.06), distance=(0.3, 0.8), n=16, seed=1),
        "h800": dict(family="hyperbolic", size=(800, 800), board=(9, 6, 0.04), distance=(0.3, 0.8), n=16, seed=2),
        "h640x480": dict(family="hyperbolic", size=(640, 480), board=(8, 6, 0.03), distance=(0.25, 0.6), n=14,
                         seed=3),
    }
    try:
        from panocal.models import ParaboloidCamera  # noqa: F401  (helper M's model, when it is there)

        specs["para1024"] = dict(family="paraboloid", size=(1024, 1024), board=(9, 6, 0.05), distance=(0.3, 0.8),
                                 n=16, seed=4)
    except ImportError:
        pass
    return specs


def _camera(spec: dict):
    from panocal.synth.camera import default_camera

    w, h = spec["size"]
    if spec["family"] == "hyperbolic":
        return default_camera(w, h)
    from panocal.models import ParaboloidCamera

    # the default camera's field of view (rim at ~19 degrees above the horizon) with a paraboloid:
    # h = 15 mm, the rim circle at 96 % of the shorter side
    s = min(w, h) / 2 * 0.96
    hh = 0.015
    rim = hh * 1.4  # mirror radius of the rim (m): elevation atan((r^2/(2h) - h/2) / r) ~ 19 degrees
    mag = s / rim
    return ParaboloidCamera(h=hh, magnification=mag, cx=(w - 1) / 2, cy=(h - 1) / 2, rim_radius=rim,
                            hole_radius=0.07 * min(w, h))


def synthetic_set(name: str, spec: dict, cache: Path) -> tuple[list[str], tuple[int, int, float]]:
    """The image files of a synthetic set (rendered once into ``cache``) and its board."""
    import cv2
    import numpy as np

    from panocal.calibration.boards import Checkerboard
    from panocal.synth.boards import render_board_set

    cols, rows, square = spec["board"]
    folder = cache / name
    done = folder / "done.json"
    if not (done.exists() and json.loads(done.read_text()) == spec | {"size": list(spec["size"]),
                                                                        "board": list(spec["board"]),
                                                                        "distance": list(spec["distance"])}):
        folder.mkdir(parents=True, exist_ok=True)
        for f in folder.glob("*.png"):
            f.unlink()
        w, h = spec["size"]
        views = render_board_set(_camera(spec), Checkerboard(cols, rows, square), spec["n"],
                                 rng=np.random.default_rng(spec["seed"]), width=w, height=h,
                                 distance=spec["distance"])
        for i, v in enumerate(views):
            cv2.imwrite(str(folder / f"view{i:02d}.png"), v.image)
        done.write_text(json.dumps(spec | {"size": list(spec["size"]), "board": list(spec["board"]),
                                           "distance": list(spec["distance"])}))
    return sorted(str(f) for f in folder.glob("*.png")), (cols, rows, square)


def real_set() -> tuple[list[str], tuple[int, int, float]] | None:
    if not REAL.is_dir():
        return None
    files = sorted((str(f) for f in REAL.glob("*.jpg")), key=lambda p: int(Path(p).stem))
    return files, (6, 9, 0.02)  # 6x9 inner corners (the data's README); square size not documented


# ---------------------------------------------------------------------------------------------
# panocal, in process with the time of each stage
# ---------------------------------------------------------------------------------------------
def panocal_stages(files: list[str], board_spec: str) -> dict:
    """The CLI's pipeline in this process: time per stage (s), boards found, views used, ok."""
    import panocal.calibration.calibrate as cal
    from panocal.calibration.boards import parse_board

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

    try:
        t0, c0 = time.perf_counter(), time.process_time()
        images = cal.read_images(files)
        t1 = time.perf_counter()
        res = cal.calibrate_images(images, board, progress=progress)
        t2 = time.perf_counter()
    finally:
        for name, fn in saved.items():
            setattr(cal, name, fn)
    spent["read"] = t1 - t0
    spent["other"] = max(0.0, (t2 - t1) - sum(spent[s] for s in ("circle", "detect", "re-detect", "fit")))
    spent["total"] = t2 - t0
    spent["cpu"] = time.process_time() - c0
    found = sum(1 for v in res.views if v.method)  # a board found (also a near-duplicate view of it)
    return spent | {"found": found, "used": sum(v.used for v in res.views), "ok": bool(res.ok),
                    "rms": float(res.rms_px) if res.rms_px is not None else float("nan"),
                    "chosen": (res.selection or {}).get("chosen", "") if getattr(res, "selection", None) else ""}


def _user_env() -> dict:
    """This process's environment as a user's shell has it: Python caches the modules' bytecode
    (a ``PYTHONDONTWRITEBYTECODE`` set here, as on some CI machines, would make every command
    compile its modules again; the first of ``--repeat`` runs writes the cache)."""
    env = dict(os.environ)
    env.pop("PYTHONDONTWRITEBYTECODE", None)
    return env


def panocal_command(files: list[str], board_spec: str, out: Path, jobs: int | None) -> dict:
    """``panocal calibrate`` as a subprocess: wall time (s), exit code, the error line."""
    exe = Path(sys.executable).parent / "panocal"
    env = _user_env()
    if jobs:
        env["PANOCAL_JOBS"] = str(jobs)
    t = time.perf_counter()
    r = subprocess.run([str(exe), "calibrate", "--board", board_spec, *files, "-o", str(out)], capture_output=True,
                       text=True, env=env)
    wall = time.perf_counter() - t
    err = [ln for ln in r.stderr.splitlines() if ln.startswith("panocal:")]
    return {"wall": wall, "rc": r.returncode, "error": err[-1][:160] if err else ""}


def opencv_command(files: list[str], board: tuple[int, int, float], out: Path) -> dict:
    """This file's ``--opencv-pipeline`` as a subprocess: wall time (s) and the in-process figures."""
    cols, rows, square = board
    t = time.perf_counter()
    r = subprocess.run([sys.executable, __file__, "--opencv-pipeline", "--pattern", f"{cols}x{rows}",
                        "--square", str(square), "-o", str(out), *files], capture_output=True, text=True,
                       env=_user_env())
    wall = time.perf_counter() - t
    if r.returncode != 0:
        raise RuntimeError(f"OpenCV pipeline failed: {r.stderr.strip()[-300:]}")
    return json.loads(r.stdout.strip().splitlines()[-1]) | {"wall": wall}


# ---------------------------------------------------------------------------------------------
def run_set(name: str, files: list[str], board: tuple[int, int, float], tmp: Path, repeat: int,
            jobs: int | None) -> dict:
    cols, rows, square = board
    spec = f"checkerboard:{cols}x{rows}:{square}"
    best = {}
    for _ in range(repeat):
        runs = {"cv_cmd": opencv_command(files, board, tmp / f"{name}_omnidir.yaml"),
                "pc_cmd": panocal_command(files, spec, tmp / f"{name}_calib.json", jobs),
                "cv": opencv_pipeline(files, cols, rows, square),
                "pc": panocal_stages(files, spec)}
        for k, v in runs.items():
            key = "wall" if k.endswith("cmd") else "total"
            if k not in best or v[key] < best[k][key]:
                best[k] = v
    return best


def _fmt_row(label: str, d: dict, keys) -> str:
    return f"  {label:<22}" + "".join(f"{d.get(k, float('nan')):>10.2f}" for k in keys)


def main(argv=None) -> int:
    p = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    p.add_argument("--sets", nargs="*", help="sets to run (default: all): real, h1280, h800, h640x480, para1024")
    p.add_argument("--repeat", type=int, default=1, help="runs per set; the fastest is shown")
    p.add_argument("--cache", default=str(Path(tempfile.gettempdir()) / "panocal-e2e-sets"),
                   help="folder of the rendered synthetic sets")
    p.add_argument("--jobs", type=int, help="detection threads of panocal calibrate (PANOCAL_JOBS)")
    p.add_argument("--opencv-pipeline", action="store_true", help=argparse.SUPPRESS)
    p.add_argument("--pattern", help=argparse.SUPPRESS)
    p.add_argument("--square", type=float, default=1.0, help=argparse.SUPPRESS)
    p.add_argument("-o", help=argparse.SUPPRESS)
    p.add_argument("files", nargs="*", help=argparse.SUPPRESS)
    args = p.parse_args(argv)
    if args.opencv_pipeline:
        cols, rows = (int(v) for v in args.pattern.split("x"))
        print(json.dumps(opencv_pipeline(args.files, cols, rows, args.square, args.o)))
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
        for name, (files, board) in sets.items():
            r = run_set(name, files, board, Path(td), args.repeat, args.jobs)
            results[name] = r
            pc, cv, pcc, cvc = r["pc"], r["cv"], r["pc_cmd"], r["cv_cmd"]
            print(f"\n{name}: {len(files)} images, board {board[0]}x{board[1]}; boards found panocal {pc['found']} "
                  f"(fit used {pc['used']}{', ' + pc['chosen'] if pc['chosen'] else ''}, "
                  f"{'ok' if pc['ok'] else 'FAILED'}, rms {pc['rms']:.3f} px), OpenCV {cv['found']} "
                  f"({cv['found_sb']} by the SB detector; omnidir used {cv['used']}, rms {cv['rms']:.3f} px)")
            keys = STAGES + ("total", "cpu")
            print(f"  {'':<22}" + "".join(f"{k:>10}" for k in keys) + f"{'command':>10}")
            print(_fmt_row("panocal", pc, keys) + f"{pcc['wall']:>10.2f}"
                  + (f"   exit {pcc['rc']}: {pcc['error']}" if pcc["rc"] else ""))
            print(_fmt_row("OpenCV", cv, keys) + f"{cvc['wall']:>10.2f}")
            r["ratio"] = pcc["wall"] / cvc["wall"]
            r["ratio_in"] = pc["total"] / cv["total"]
            r["ratio_mine"] = sum(pc[k] for k in ("read", "circle", "detect", "re-detect")) / (cv["read"] + cv["detect"])
            print(f"  ratio panocal/OpenCV: command {r['ratio']:.2f}, in process {r['ratio_in']:.2f} "
                  f"(CPU {pc['cpu'] / cv['cpu']:.2f}); images to corners (read, circle, detect, re-detect against "
                  f"read, detect) {r['ratio_mine']:.2f}")
    if not results:
        print("no sets")
        return 1
    worst = max(results, key=lambda k: results[k]["ratio"])
    as_many = all(r["pc"]["found"] >= r["cv"]["found"] for r in results.values())
    worst_det = max(results, key=lambda k: results[k]["ratio_mine"])
    print(f"\nheadline: worst end-to-end ratio panocal/OpenCV {results[worst]['ratio']:.2f} ({worst}; target <= 1.5), "
          f"images to corners {results[worst_det]['ratio_mine']:.2f} ({worst_det}); panocal found at least as many "
          f"boards as OpenCV on every set: {'yes' if as_many else 'NO'}")
    return 0


if __name__ == "__main__":
    sys.exit(main())
