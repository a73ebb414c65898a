"""The calibration pipeline: images -> board detection -> fit -> re-detection -> fit -> result.

:func:`calibrate_images` runs the whole thing on images in memory or on disk:

1. read the images (an unreadable or corrupt file is skipped with a warning naming it);
2. find the mirror's rim and hole circles, and make a rough model from them;
3. detect the board in every image, on the raw image and on perspective views unwarped with the
   current model;
4. fit (:func:`panocal.calibration.fit.fit_calibration`);
5. re-detect the board where it was not found, with the fitted model, and refit while that finds
   more views;
6. check the coverage of the mirror image, and say what to capture next when it is poor.
"""

from __future__ import annotations

from dataclasses import replace
from pathlib import Path
from typing import Callable, Iterable

import numpy as np
from numpy.typing import NDArray

from panocal.calibration.boards import Board
from panocal.calibration.detect import detect_board, estimate_mirror_circle, rough_model
from panocal.calibration.fit import FitOptions, MirrorPrior, fit_calibration
from panocal.calibration.result import CalibResult, Detection
from panocal.errors import PanocalError

__all__ = ["CalibrationError", "calibrate_images", "read_images"]


class CalibrationError(PanocalError):
    """Calibration is impossible with this input; the message says what to do."""


def read_images(paths: Iterable[str | Path], warn: Callable[[str], None] = lambda m: None) -> dict[str, NDArray]:
    """Read images by path, keeping their depth (grey or colour, 8 or 16 bit).

    Files that cannot be read are reported through ``warn`` (one line naming the file) and skipped.
    """
    from panocal.unwarp import read_image

    out = {}
    for p in paths:
        try:
            out[str(p)] = read_image(Path(p))
        except PanocalError as exc:
            warn(f"skipped {exc}")
    return out


def calibrate_images(images: dict[str, NDArray], board: Board, *, prior: MirrorPrior = MirrorPrior(),
                     options: FitOptions = FitOptions(), max_rounds: int = 3, min_coverage: float = 0.5,
                     progress: Callable[[str, int, int], None] | None = None,
                     warn: Callable[[str], None] = lambda m: None) -> CalibResult:
    """Calibrate one camera from its board images.

    Parameters
    ----------
    images : file name -> image (H, W[, C]), all from the same camera.
    board : the board.
    prior : datasheet values of the mirror.
    options : optional model terms.
    max_rounds : detect -> fit rounds at most.
    min_coverage : fraction of the mirror image's sectors that must hold corners.
    progress : ``progress(stage, done, total)`` for a progress bar.
    warn : receives one-line warnings (skipped images).

    Returns
    -------
    CalibResult; its ``message`` explains a failure.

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

    circle = estimate_mirror_circle(list(images.values()))
    # without the mirror's circle there is no rough model: detect on the raw images only, then
    # with the fitted model
    model = rough_model(circle, size) if circle.ok else None
    detections: list[Detection] = []
    for i, name in enumerate(names):
        report("detect", i, len(names))
        detections.append(detect_board(images[name], board, model=model, file=name, circle=circle))
    report("detect", len(names), len(names))

    found = [d for d in detections if d.found]
    if not found:
        lines = "; ".join(f"{d.file}: {d.reason}" for d in detections)
        raise CalibrationError(f"no board found in any of the {len(detections)} images ({lines})")

    result = fit_calibration(detections, board, size, prior=prior, options=options, circle=circle)
    for _round in range(max_rounds - 1):
        if result.model is None:
            break
        missing = [k for k, d in enumerate(detections) if not d.found]
        if not missing:
            break
        gained = 0
        for j, k in enumerate(missing):
            report("re-detect", j, len(missing))
            det = detect_board(images[names[k]], board, model=result.model, file=names[k], circle=circle)
            if det.found:
                detections[k] = det
                gained += 1
        report("re-detect", len(missing), len(missing))
        if not gained:
            break
        result = fit_calibration(detections, board, size, prior=prior, options=options, circle=circle,
                                 init_model=result.model if result.ok else None)
    if not result.ok:
        return result
    return _check_coverage(result, min_coverage)


def _check_coverage(result: CalibResult, min_coverage: float) -> CalibResult:
    from panocal.calibration.report import coverage

    cov = coverage(result)
    if cov.fraction < min_coverage:
        hints = "; ".join(cov.hints[:3])
        return replace(result, ok=False,
                       message=f"poor coverage: corners fill only {100 * cov.fraction:.0f} % of the mirror image's "
                               f"sectors (at least {100 * min_coverage:.0f} % needed); capture next: {hints}. "
                               f"The fit so far: {result.message}")
    return result
