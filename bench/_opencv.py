"""OpenCV's calibration pipeline as a user writes it, for the benchmarks and the CI sweep.

    python bench/_opencv.py --board SPEC [--fisheye] IMAGES...      (prints one JSON line)

Only numpy and cv2 are imported, so that the command's wall time is OpenCV's own. The board is
panocal's ``--board`` specification (``checkerboard:COLSxROWS:SQUARE`` counting inner corners,
``charuco:COLSxROWS:SQUARE:MARKER[:DICT]`` counting squares), parsed here without panocal.

* ``cv2.imread`` (grey);
* checkerboard: ``cv2.findChessboardCorners`` (ADAPTIVE_THRESH | NORMALIZE_IMAGE, opencv_contrib's
  omni_calibration sample's flags), then ``cv2.findChessboardCornersSB`` (EXHAUSTIVE) where that
  fails, then ``cv2.cornerSubPix`` (5x5 window, 30 iterations, 0.01);
* ChArUco: ``cv2.aruco.CharucoDetector(board).detectBoard`` on the horizontally flipped image (a
  mirror image has odd parity, docs/maths.md §2, so the markers read only flipped), the corners'
  x mapped back (``width - 1 - x``), ``board.matchImagePoints``; a view needs 6 corners;
* ``cv2.omnidir.calibrate`` (flags 0, criteria COUNT+EPS 200 1e-8, as bench/calibrate_e2e.py) on
  the views found, when there are 3;
* with ``--fisheye``, also ``cv2.fisheye.calibrate`` (RECOMPUTE_EXTRINSIC | FIX_SKEW, the same
  criteria) on the same corners.

The result (:func:`opencv_pipeline`): per-stage times (s), the views found (``found``, and the files
``found_files``), and per fit (``omnidir``, ``fisheye``) ``ok`` (a finite RMS over at least 3 views),
``rms`` (px), ``used`` (views the fit used: omnidir's ``idx``, all of them for fisheye) and the
intrinsics (``K``, ``D``, and omnidir's ``xi``), or the error OpenCV raised.
"""

from __future__ import annotations

import argparse
import json
import math
import sys
import time

#: TermCriteria(COUNT + EPS, 200, 1e-8): the omni_calibration sample's
CRITERIA = (3, 200, 1e-8)
#: ChArUco corners a view needs to be calibrated from
MIN_CHARUCO = 6


def parse_spec(spec: str) -> tuple:
    """``("checkerboard", cols, rows, square)`` or ``("charuco", sx, sy, square, marker, dict)`` of a
    panocal board specification (its format: panocal.calibration.boards.parse_board)."""
    parts = spec.split(":")
    cols, rows = (int(v) for v in parts[1].lower().split("x"))
    if parts[0] == "checkerboard":
        return "checkerboard", cols, rows, float(parts[2])
    return "charuco", cols, rows, float(parts[2]), float(parts[3]), parts[4] if len(parts) > 4 else "DICT_4X4_50"


def _detect_checkerboard(imgs, cols: int, rows: int, square: float):
    import cv2
    import numpy as np

    obj = np.zeros((cols * rows, 1, 3), np.float64)
    obj[:, 0, :2] = np.mgrid[0:cols, 0:rows].T.reshape(-1, 2) * square
    crit = (cv2.TERM_CRITERIA_EPS + cv2.TERM_CRITERIA_COUNT, 30, 0.01)
    found = []
    for f, g in imgs:
        ok, c = cv2.findChessboardCorners(g, (cols, rows), cv2.CALIB_CB_ADAPTIVE_THRESH | cv2.CALIB_CB_NORMALIZE_IMAGE)
        if not ok:
            ok, c = cv2.findChessboardCornersSB(g, (cols, rows), cv2.CALIB_CB_EXHAUSTIVE)
        if ok:
            c = cv2.cornerSubPix(g, np.ascontiguousarray(c, np.float32), (5, 5), (-1, -1), crit)
            found.append((f, obj, c.astype(np.float64).reshape(-1, 1, 2)))
    return found


def _detect_charuco(imgs, sx: int, sy: int, square: float, marker: float, name: str):
    import cv2
    import numpy as np

    board = cv2.aruco.CharucoBoard((sx, sy), square, marker, cv2.aruco.getPredefinedDictionary(getattr(cv2.aruco, name)))
    det = cv2.aruco.CharucoDetector(board)
    found = []
    for f, g in imgs:
        cc, ids, _, _ = det.detectBoard(np.ascontiguousarray(g[:, ::-1]))
        if ids is None or len(ids) < MIN_CHARUCO:
            continue
        cc = cc.astype(np.float64).copy()
        cc[..., 0] = (g.shape[1] - 1) - cc[..., 0]
        o, q = board.matchImagePoints(cc.astype(np.float32), ids)
        found.append((f, o.astype(np.float64).reshape(-1, 1, 3), q.astype(np.float64).reshape(-1, 1, 2)))
    return found


def _omnidir(found, size):
    import cv2
    import numpy as np

    if len(found) < 3:
        return {"ok": False, "rms": math.nan, "used": 0, "error": f"{len(found)} views found, 3 needed"}
    try:
        rms, K, xi, D, _, _, idx = cv2.omnidir.calibrate([o for _, o, _ in found], [q for _, _, q in found], size,
                                                        None, None, None, 0, CRITERIA)
    except cv2.error as exc:
        return {"ok": False, "rms": math.nan, "used": 0, "error": str(exc).strip().splitlines()[-1][:200]}
    idx = [int(i) for i in np.asarray(idx).ravel()] if idx is not None else []
    rms = float(rms)
    return {"ok": bool(math.isfinite(rms) and len(idx) >= 3), "rms": rms, "used": len(idx),
            "used_files": [found[i][0] for i in idx], "K": np.asarray(K).tolist(),
            "xi": float(np.ravel(xi)[0]), "D": np.asarray(D).ravel().tolist()}


def _fisheye(found, size):
    import cv2
    import numpy as np

    if len(found) < 3:
        return {"ok": False, "rms": math.nan, "used": 0, "error": f"{len(found)} views found, 3 needed"}
    flags = cv2.fisheye.CALIB_RECOMPUTE_EXTRINSIC | cv2.fisheye.CALIB_FIX_SKEW
    try:
        rms, K, D, _, _ = cv2.fisheye.calibrate([o for _, o, _ in found], [q for _, _, q in found], size, None, None,
                                                flags=flags, criteria=CRITERIA)
    except cv2.error as exc:
        return {"ok": False, "rms": math.nan, "used": 0, "error": str(exc).strip().splitlines()[-1][:200]}
    rms = float(rms)
    return {"ok": bool(math.isfinite(rms)), "rms": rms, "used": len(found) if math.isfinite(rms) else 0,
            "K": np.asarray(K).tolist(), "D": np.asarray(D).ravel().tolist()}


def opencv_pipeline(files: list[str], spec: str, fisheye: bool = False) -> dict:
    """OpenCV's calibration of the images ``files`` with the board ``spec`` (see the module docstring)."""
    import cv2

    t0, c0 = time.perf_counter(), time.process_time()
    imgs = [(f, cv2.imread(f, cv2.IMREAD_GRAYSCALE)) for f in files]
    imgs = [(f, g) for f, g in imgs if g is not None]
    t1 = time.perf_counter()
    board = parse_spec(spec)
    found = _detect_checkerboard(imgs, *board[1:]) if board[0] == "checkerboard" else _detect_charuco(imgs, *board[1:])
    t2 = time.perf_counter()
    size = imgs[0][1].shape[::-1] if imgs else (0, 0)
    res = {"n": len(imgs), "found": len(found), "found_files": [f for f, _, _ in found],
           "omnidir": _omnidir(found, size)}
    t3 = time.perf_counter()
    if fisheye:
        res["fisheye"] = _fisheye(found, size)
    t4 = time.perf_counter()
    res.update({"read": t1 - t0, "detect": t2 - t1, "fit": t3 - t2, "fit_fisheye": t4 - t3, "total": t4 - t0,
                "cpu": time.process_time() - c0})
    return res


def main(argv=None) -> int:
    p = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    p.add_argument("--board", required=True, help="panocal's board specification")
    p.add_argument("--fisheye", action="store_true", help="also cv2.fisheye.calibrate")
    p.add_argument("files", nargs="+")
    args = p.parse_args(argv)
    print(json.dumps(opencv_pipeline(args.files, args.board, args.fisheye)))
    return 0


if __name__ == "__main__":
    sys.exit(main())
