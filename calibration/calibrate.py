"""The calibration pipeline: images -> board detection -> fit -> re-detection -> fit -> result.

:func:`calibrate_images` runs the whole thing on images in memory or on disk:

1. read the images (an unreadable or corrupt file is skipped with a warning naming it);
2. set identical images aside (a copy adds no information, but a fit would count it);
3. find the mirror's rim and hole circles, and make a rough model from them;
4. detect the board in every image (several at once, one per core), on the raw image and on
   perspective views unwarped with the current model, and set near-duplicate views aside
   (:mod:`panocal.calibration.duplicates`, the wizard's rule): one view of each board position is
   used, and the result says how many were dropped;
5. fit (:func:`panocal.calibration.fit.fit_calibration` with the model the options force, or the
   model chosen from the data, :func:`panocal.calibration.select.select_model`);
6. re-detect the board where it was not found, with the fitted model (reusing what the first pass
   learnt of each image: :class:`~panocal.calibration.detect.DetectionCache`), and refit while
   that finds more views;
7. check the coverage of the mirror image, and warn, saying what to capture next, when it is poor.
"""

from __future__ import annotations

import re
from concurrent.futures import ThreadPoolExecutor
from dataclasses import replace
from pathlib import Path
from typing import Callable, Iterable

from numpy.typing import NDArray

from panocal.calibration.boards import Board, Checkerboard
from panocal.calibration.coverage import coverage
from panocal.calibration.duplicates import REPEAT_FRACTION, duplicate_threshold_px, find_duplicates, identical_images
from panocal.calibration.detect import DetectionCache, detect_all, detection_jobs, estimate_mirror_circle, rough_model
from panocal.calibration.fit import FitOptions, MirrorPrior, fit_calibration
from panocal.calibration.result import CalibResult, Detection
from panocal.calibration.select import quick_model, select_model
from panocal.errors import PanocalError
from panocal.io.images import DEFAULT_MAX_PIXELS, read_image

__all__ = ["CalibrationError", "calibrate_images", "read_images"]


class CalibrationError(PanocalError):
    """Calibration is impossible with this input; the message says what to do."""


def read_images(paths: Iterable[str | Path], warn: Callable[[str], None] = lambda m: None, *,
                max_pixels: int = DEFAULT_MAX_PIXELS, jobs: int | None = None) -> dict[str, NDArray]:
    """Read images by path, keeping their depth (grey or colour, 8 or 16 bit).

    Each image's size is checked from its header first (:func:`panocal.io.images.read_image`):
    one of more than ``max_pixels`` pixels is not decoded. Files that cannot be read are reported
    through ``warn`` (one line naming the file) and skipped. The files are decoded in ``jobs``
    threads (default :func:`panocal.calibration.detect.detection_jobs`); the images and the
    warnings come in the order of ``paths``.
    """

    paths = list(paths)

    def one(p):
        try:
            return read_image(Path(p), max_pixels), None
        except PanocalError as exc:
            return None, exc

    n_jobs = min(detection_jobs(jobs), max(1, len(paths)))
    if n_jobs > 1:
        with ThreadPoolExecutor(max_workers=n_jobs, thread_name_prefix="panocal-read") as pool:
            got = list(pool.map(one, paths))
    else:
        got = [one(p) for p in paths]
    out = {}
    for p, (img, exc) in zip(paths, got):
        if exc is not None:
            warn(f"skipped {exc}")
        else:
            out[str(p)] = img
    return out


#: Most kinds of failure :func:`_reasons_summary` spells out.
SUMMARY_KINDS = 3


def _reasons_summary(detections: list[Detection]) -> str:
    """Why no image gave a board, as one line of bounded length however many images there are: the
    images grouped by their reason with its numbers left out (a 3x3 and a 5x12 board seen instead of
    the 9x12 given are one kind), the most common kinds first, each with its first image and that
    image's reason; the rest counted."""
    groups: dict[str, list[Detection]] = {}
    for d in detections:
        groups.setdefault(re.sub(r"\d+(\.\d+)?", "#", d.reason or ""), []).append(d)
    kinds = sorted(groups.values(), key=len, reverse=True)
    parts = [(f"{len(g)} images like {g[0].file}: " if len(g) > 1 else f"{g[0].file}: ") + (g[0].reason or "")
             for g in kinds[:SUMMARY_KINDS]]
    rest = sum(len(g) for g in kinds[SUMMARY_KINDS:])
    if rest:
        parts.append(f"{rest} more image{'s' if rest > 1 else ''} for other reasons")
    return "; ".join(parts)


def calibrate_images(images: dict[str, NDArray], board: Board, *, prior: MirrorPrior = MirrorPrior(),
                     options: FitOptions | None = None, max_rounds: int = 3, min_coverage: float = 0.5,
                     progress: Callable[[str, int, int], None] | None = None,
                     warn: Callable[[str], None] = lambda m: None, drop_duplicates: bool = True,
                     duplicate_px: float | None = None, jobs: int | None = None) -> CalibResult:
    """Calibrate one camera from its board images.

    Parameters
    ----------
    images : file name -> image (H, W[, C]), all from the same camera.
    board : the board.
    prior : datasheet values of the mirror.
    options : the model family and terms to fit; None (the default) chooses them from the data
        (:func:`panocal.calibration.select.select_model`).
    max_rounds : detect -> fit rounds at most.
    min_coverage : fraction of the mirror image's sectors that should hold corners (below it, a warning).
    progress : ``progress(stage, done, total)`` for a progress bar.
    warn : receives one-line warnings (skipped images).
    drop_duplicates : use one view of each board position: identical images and near-duplicate
        views (mean corner distance at most ``duplicate_px``, default 2 % of the image's shorter
        side) are not used, each with a reason naming the view it repeats.
    duplicate_px : the near-duplicate threshold, px.
    jobs : threads detecting the board in several images at once (default
        :func:`panocal.calibration.detect.detection_jobs`: ``$PANOCAL_JOBS`` or every core); the
        detections are the same for any number.

    Returns
    -------
    CalibResult; its ``message`` explains a failure and says how many duplicates were dropped
    (``n_duplicates``).

    Raises
    ------
    CalibrationError
        No image could be used, no board was found anywhere (the message lists the files and why),
        or the images have different sizes.
    """
    if not images:
        raise CalibrationError("no readable images")
    sizes = {(img.shape[1], img.shape[0]) for img in images.values()}
    if len(sizes) > 1:
        by_size = {}
        for name, img in images.items():
            by_size.setdefault((img.shape[1], img.shape[0]), []).append(name)
        detail = "; ".join(f"{w}x{h}: {', '.join(names[:3])}{' ...' if len(names) > 3 else ''}"
                           for (w, h), names in by_size.items())
        raise CalibrationError(f"the images have different sizes ({detail}); calibrate each camera separately")
    size = sizes.pop()
    names = list(images)
    report = progress or (lambda stage, i, n: None)
    same = identical_images(images) if drop_duplicates else {}
    distinct = [n for n in names if n not in same]

    circle = estimate_mirror_circle([images[n] for n in distinct], jobs=jobs)
    # without the mirror's circle there is no rough model: detect on the raw images only, then
    # with the fitted model
    model = rough_model(circle, size) if circle.ok else None
    # what the first pass learns about each image (grey image, saddle points, the raw-image
    # detectors' results) is kept for the re-detection with the fitted model
    caches = {n: DetectionCache() for n in distinct}
    n_same = len(names) - len(distinct)  # identical images: nothing to detect, counted done first
    for k in range(n_same + 1):
        report("detect", k, len(names))
    first = dict(zip(distinct, detect_all([images[n] for n in distinct], board, model=model, circle=circle,
                                          files=distinct, jobs=jobs, caches=[caches[n] for n in distinct],
                                          progress=lambda i, m: report("detect", n_same + i, len(names)))))
    detections: list[Detection] = [
        first[n] if n in first else Detection(file=n, found=False, reason=f"duplicate of {same[n]} (identical image)")
        for n in names]
    n_corners = len(board.object_points()) if isinstance(board, Checkerboard) else None
    dup_px = duplicate_threshold_px(size, duplicate_px, fraction=REPEAT_FRACTION)
    dropped = set(same)

    def drop_near_duplicates() -> None:
        if not drop_duplicates:
            return
        for k, (j, d) in find_duplicates(detections, dup_px, n_corners=n_corners).items():
            detections[k] = Detection(file=names[k], found=False, method=detections[k].method,
                                      reason=f"duplicate of {names[j]} (corners {d:.1f} px <= {dup_px:.1f} px apart)")
            dropped.add(names[k])

    drop_near_duplicates()

    found = [d for d in detections if d.found]
    if not found:
        raise CalibrationError(f"no board found in any of the {len(detections)} images ({_reasons_summary(detections)})")

    def fit(init_model=None, final: bool = False) -> CalibResult:
        if options is not None:
            return fit_calibration(detections, board, size, prior=prior, options=options, circle=circle,
                                   init_model=init_model)
        if final:
            return select_model(detections, board, size, prior=prior, circle=circle, init_model=init_model,
                                progress=report)
        # a model for the re-detection only: the chosen one comes once every board is found
        return quick_model(detections, board, size, prior=prior, circle=circle, init_model=init_model)

    def missing_views() -> list[int]:
        return [k for k, d in enumerate(detections) if not d.found and names[k] not in dropped]

    result = fit(final=not missing_views() or max_rounds < 2)
    for _round in range(max_rounds - 1):
        if result.model is None:
            break
        missing = missing_views()
        if not missing:
            break
        report("re-detect", 0, len(missing))
        # with the fitted model the classic detector finds in a view what any detector will; the
        # sector-based one (0.1-0.4 s a view where it fails) looks at the best view only (ChArUco:
        # one view searched for the whole chessboard), and a view still not found keeps the first
        # pass's reason (no diagnostics)
        again = detect_all([images[names[k]] for k in missing], board, model=result.model, circle=circle,
                           files=[names[k] for k in missing], jobs=jobs, caches=[caches[names[k]] for k in missing],
                           progress=lambda i, m: report("re-detect", i, m), sb_views=1, diagnose=False)
        gained = 0
        for k, det in zip(missing, again):
            if det.found:
                detections[k] = det
                gained += 1
        if not gained:
            break
        drop_near_duplicates()
        result = fit(result.model if result.ok else None)
    if options is None and result.selection is None:
        result = fit(result.model if result.ok else None, final=True)
    if dropped:
        result = replace(result, n_duplicates=len(dropped),
                         message=f"{result.message}; {len(dropped)} duplicate view(s) dropped (one view of each "
                                 "board position is used)")
    if not result.ok:
        return result
    return _check_coverage(result, min_coverage)


def _check_coverage(result: CalibResult, min_coverage: float) -> CalibResult:
    """The result with a warning where the corners fill less than ``min_coverage`` of the mirror
    image's sectors: the calibration holds where the boards went (its projection uncertainty says
    how much less beyond), and the warning says what to capture next."""
    cov = coverage(result)
    if cov.fraction < min_coverage:
        hints = "; ".join(cov.hints[:3]) or "views with the board all around the image"
        return replace(result, warnings=result.warnings + (
            f"poor coverage: corners fill only {100 * cov.fraction:.0f} % of the mirror image's sectors (at least "
            f"{100 * min_coverage:.0f} % wanted): the calibration holds where the boards went; capture next: "
            f"{hints}",))
    return result
