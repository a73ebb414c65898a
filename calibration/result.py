"""What board detection and calibration produce: :class:`Detection`, :class:`ViewResult`, :class:`CalibResult`.

A failed calibration is a :class:`CalibResult` with ``ok=False`` and a ``message`` saying why and
what to do, rather than an exception (it is falsy, skimage-style).
"""

from __future__ import annotations

from dataclasses import dataclass, field
from typing import Any

import numpy as np
from numpy.typing import NDArray

from panocal.calibration.boards import Board
from panocal.io import Calibration
from panocal.io.calibfile import scale_from_note
from panocal.models import CameraModel

__all__ = ["Detection", "ViewResult", "CalibResult"]


@dataclass
class Detection:
    """A board found (or not) in one mirror image.

    Attributes
    ----------
    file : name of the image (path or label).
    found : whether enough of the board was found to use the view.
    corners_px : (N, 2) corner pixels in the mirror image ((0, 0) = centre of the top-left pixel),
        sub-pixel refined; empty when not found.
    ids : (N,) indices of the corners into ``board.object_points()``.
    method : how they were found: ``"raw"``, ``"raw-flipped"`` (ChArUco on the mirrored image) or
        ``"perspective"`` (on a view unwarped around a candidate region with the current model).
    reason : why not found (or a note when found), for the user.
    """

    file: str
    found: bool
    corners_px: NDArray = field(default_factory=lambda: np.zeros((0, 2)))
    ids: NDArray = field(default_factory=lambda: np.zeros(0, dtype=int))
    method: str = ""
    reason: str | None = None

    @property
    def n_corners(self) -> int:
        return int(len(self.ids))


@dataclass
class ViewResult:
    """One view in a calibration.

    Attributes
    ----------
    file : image name.
    used : whether the view took part in the final fit.
    rms_px : RMS reprojection error of its inlier corners, px (None if not used).
    reason : why it was not used, or which corners were rejected.
    T_mirror_board : (4, 4) board pose in the mirror frame (board points in m; mirror frame
        scaled as the fitted model), or None.
    corners_px : (N, 2) detected corners, px. ids : (N,) their board indices.
    residuals_px : (N, 2) detected minus projected, px (NaN where not fitted).
    inliers : (N,) bool, corners kept by the outlier rejection.
    method : detection method (see :class:`Detection`).
    """

    file: str
    used: bool
    rms_px: float | None = None
    reason: str | None = None
    T_mirror_board: NDArray | None = None
    corners_px: NDArray = field(default_factory=lambda: np.zeros((0, 2)))
    ids: NDArray = field(default_factory=lambda: np.zeros(0, dtype=int))
    residuals_px: NDArray = field(default_factory=lambda: np.zeros((0, 2)))
    inliers: NDArray = field(default_factory=lambda: np.zeros(0, dtype=bool))
    method: str = ""

    def record(self) -> dict[str, Any]:
        """The calibration file's ``views`` entry: ``file``, ``used``, and ``rms_px`` or ``reason``."""
        d: dict[str, Any] = {"file": self.file, "used": bool(self.used)}
        if self.used and self.rms_px is not None:
            d["rms_px"] = round(float(self.rms_px), 6)
            d["corners"] = int(self.inliers.sum())
        if self.reason:
            d["reason"] = self.reason
        if self.method:
            d["detected_by"] = self.method
        return d


@dataclass
class CalibResult:
    """The outcome of a calibration.

    Attributes
    ----------
    ok : whether the fit succeeded. A failed result has a ``message`` and maybe no model.
    message : a one-paragraph summary for the user (what was fitted, what was held and why).
    model : the fitted camera model of one of the catadioptric families (:class:`~panocal.models.HyperbolicCamera`,
        :class:`~panocal.models.ParaboloidCamera`, :class:`~panocal.models.UnifiedCamera`); None if no
        fit was possible.
    sigma : 1-sigma uncertainty of every fitted parameter, by name, in the parameter's unit
        (``xi``, ``b_over_a``, ``f``, ``cx``, ``cy``, and ``a``, ``b``, ``e`` where the scale is known,
        plus any optional terms: ``k1``..``p2``, ``tilt_x``, ``tilt_y``, ``offset_x``..``offset_z``).
    rms_px : RMS reprojection error over all inlier corners, px.
    views : per-view results, in input order.
    board : the board.
    image_size : (width, height) px.
    fixed : parameter name -> why it was held fixed (e.g. xi held because distortion is free).
    scale : how the absolute size was fixed: e.g. ``"mirror b = 0.0125 m (datasheet)"`` or
        ``"relative: b = 1 (no datasheet value given)"``.
    param_names : names of the fitted intrinsic parameters, in the order of ``covariance``.
    covariance : (P, P) covariance of those parameters.
    n_duplicates : views dropped as duplicates of another view (identical images or near-duplicate
        board positions, :mod:`panocal.calibration.duplicates`); their ``reason`` names the view kept.
    undetermined : the physical numbers these views do not determine: name -> ``{"range": [low, high],
        "reason": why and what would}`` (their 1-sigma covers the range at 3 sigma;
        :mod:`panocal.calibration.honesty`).
    ambiguous : the families the views cannot tell apart, the chosen one first (empty when none).
    warnings : one-line warnings about a calibration that is made (poor coverage of the image).
    selection : how the model was chosen when no model flags were given (None when the user forced
        one): ``{"criterion": str, "folds": int, "candidates": [{"model", "terms", "label",
        "status", "rms_px", "cv_rms_px", "bic", "n_params", "significance", "note"}, ...],
        "chosen": label, "reasons": [str, ...]}``, see :mod:`panocal.calibration.select`.
    """

    ok: bool
    message: str
    model: CameraModel | None = None
    sigma: dict[str, float] = field(default_factory=dict)
    rms_px: float | None = None
    views: list[ViewResult] = field(default_factory=list)
    board: Board | None = None
    image_size: tuple[int, int] | None = None
    fixed: dict[str, str] = field(default_factory=dict)
    scale: str = ""
    param_names: tuple[str, ...] = ()
    covariance: NDArray | None = None
    n_duplicates: int = 0
    selection: dict | None = None
    undetermined: dict[str, dict] = field(default_factory=dict)
    ambiguous: tuple[str, ...] = ()
    warnings: tuple[str, ...] = ()

    def __bool__(self) -> bool:
        return self.ok

    @property
    def used_views(self) -> list[ViewResult]:
        return [v for v in self.views if v.used]

    def to_calibration(self, camera_name: str | None = None, metadata: dict | None = None) -> Calibration:
        """The calibration file's content (see :mod:`panocal.io.calibfile`)."""
        if self.model is None:
            raise ValueError("a failed calibration has no model to save")
        meta = {"board": repr(self.board), "scale": self.scale}
        if self.fixed:
            meta["held_fixed"] = dict(self.fixed)
        if self.n_duplicates:
            meta["duplicate_views_dropped"] = int(self.n_duplicates)
        if self.selection is not None:
            meta["model_selection"] = self.selection
        if self.undetermined:
            meta["undetermined"] = {k: dict(v) for k, v in self.undetermined.items()}
        if self.ambiguous:
            meta["ambiguous_families"] = list(self.ambiguous)
        if self.warnings:
            meta["warnings"] = list(self.warnings)
        meta.update(metadata or {})
        return Calibration(model=self.model, camera_name=camera_name, image_size=self.image_size,
                           sigma=dict(self.sigma), rms_px=self.rms_px, views=[v.record() for v in self.views],
                           metadata=meta, scale=scale_from_note(self.scale))

    @property
    def relative(self) -> bool:
        """Whether the lengths (a, b, e, the rim radius, the lens offsets) are relative to b = 1."""
        return scale_from_note(self.scale) == "relative"
