"""Calibration boards: checkerboards and ChArUco boards, their geometry and their print.

Board frame (``board``), the OpenCV convention
    Origin at the first inner corner, x along the columns, y along the rows, z = x × y. The
    pattern is printed on the board's **-z face**: a viewer in front of the print looks along +z
    and sees x to the right and y downwards, exactly as in ``CharucoBoard.generateImage``. So a
    board "facing" a camera has its +z axis pointing away from it. Units are metres; every corner
    has z = 0.

:func:`parse_board` reads the command line's board specification,
``checkerboard:COLSxROWS:SQUARE_M`` (inner corners) or
``charuco:COLSxROWS:SQUARE_M:MARKER_M[:DICT]`` (squares). A board has 2 to :data:`MAX_BOARD_SIDE`
corners (checkerboard) or squares (ChArUco) a side, and its squares and markers are from
:data:`MIN_SQUARE_M` to :data:`MAX_SQUARE_M`; anything else is refused in one line naming ``--board``.
"""

from __future__ import annotations

import functools
import math
from dataclasses import dataclass

import numpy as np
from numpy.typing import ArrayLike, NDArray

from panocal.errors import ParameterError, check_shape

__all__ = ["Board", "CharucoBoard", "Checkerboard", "INK_ALBEDO", "PAPER_ALBEDO", "parse_board"]

#: Reflectance of the white paper and of the black ink of a printed board.
PAPER_ALBEDO = 0.85
INK_ALBEDO = 0.04

#: Texture resolution (texels per square) of a ChArUco board's print.
CHARUCO_TEXELS_PER_SQUARE = 120

#: Most inner corners (checkerboard) or squares (ChArUco) along a side of a board.
MAX_BOARD_SIDE = 100
#: Smallest and largest side of a square or marker, m (0.1 mm to 2 m).
MIN_SQUARE_M = 1e-4
MAX_SQUARE_M = 2.0


# ---------------------------------------------------------------------------------------------
# argument checks
# ---------------------------------------------------------------------------------------------
def _check_count(owner: str, name: str, value, minimum: int = 2) -> int:
    if isinstance(value, bool) or not isinstance(value, (int, np.integer)) or not minimum <= value <= MAX_BOARD_SIDE:
        raise ParameterError(f"{owner}: {name} must be an integer from {minimum} to {MAX_BOARD_SIDE}, got {value!r}")
    return int(value)


def _check_length(owner: str, name: str, value, *, allow_zero: bool = False) -> float:
    """A square, marker (``MIN_SQUARE_M`` to ``MAX_SQUARE_M``) or margin (``allow_zero``: 0 to 10 m)."""
    try:
        v = float(value)
    except (TypeError, ValueError, OverflowError):
        raise ParameterError(f"{owner}: {name} must be a length in metres, got {value!r}") from None
    low, high = (0.0, 10.0) if allow_zero else (MIN_SQUARE_M, MAX_SQUARE_M)
    if not (math.isfinite(v) and low <= v <= high):
        raise ParameterError(f"{owner}: {name} must be a finite length from {low:g} to {high:g} m, got {value!r}")
    return v


# ---------------------------------------------------------------------------------------------
# boards
# ---------------------------------------------------------------------------------------------
class _Board:
    """Geometry shared by the boards; subclasses give ``square``, ``margin_m`` and the pattern."""

    square: float

    def _pattern_bounds(self) -> tuple[float, float, float, float]:  # pragma: no cover - abstract
        raise NotImplementedError

    @property
    def margin_m(self) -> float:
        """Width of the white paper margin around the pattern, m (one square unless given)."""
        margin = getattr(self, "margin")
        return self.square if margin is None else float(margin)

    def extent(self) -> NDArray:
        """The printed sheet, pattern plus margin: (4,) ``x_min, x_max, y_min, y_max``, board frame, m."""
        x0, x1, y0, y1 = self._pattern_bounds()
        m = self.margin_m
        return np.array([x0 - m, x1 + m, y0 - m, y1 + m])

    def centre(self) -> NDArray:
        """(3,) centre of the sheet, board frame, m."""
        x0, x1, y0, y1 = self.extent()
        return np.array([(x0 + x1) / 2.0, (y0 + y1) / 2.0, 0.0])

    def outline(self, n_per_side: int = 32) -> NDArray:
        """(4 n_per_side, 3) points along the edge of the sheet (board frame, m, z = 0)."""
        x0, x1, y0, y1 = self.extent()
        s = np.arange(n_per_side) / n_per_side
        xs = np.concatenate([x0 + s * (x1 - x0), np.full_like(s, x1), x1 - s * (x1 - x0), np.full_like(s, x0)])
        ys = np.concatenate([np.full_like(s, y0), y0 + s * (y1 - y0), np.full_like(s, y1), y1 - s * (y1 - y0)])
        return np.stack([xs, ys, np.zeros_like(xs)], axis=-1)

    def inside(self, xy: ArrayLike) -> NDArray:
        """(N,) bool: board-frame points ``xy`` (N, 2), m, lie on the sheet (within :meth:`extent`)."""
        xy = check_shape(xy, "N,2", "xy")
        x0, x1, y0, y1 = self.extent()
        return (xy[:, 0] >= x0) & (xy[:, 0] <= x1) & (xy[:, 1] >= y0) & (xy[:, 1] <= y1)

    @property
    def corner_ids(self) -> NDArray:
        """(N,) int identifiers of the corners, in the order of ``object_points()``."""
        return np.arange(self.object_points().shape[0])


@dataclass(frozen=True)
class Checkerboard(_Board):
    """A chessboard of ``cols`` x ``rows`` inner corners, as ``cv2.findChessboardCorners`` sees it.

    Parameters
    ----------
    cols, rows : number of inner corners along x and y (the pattern has (cols+1) x (rows+1) squares;
        OpenCV's ``patternSize`` is ``(cols, rows)``).
    square : side of a square, m.
    margin : white paper around the pattern, m; None for one square.

    The square whose corner is the origin and that lies at negative x and y is black.

    Examples
    --------
    >>> board = Checkerboard(9, 6, 0.04)
    >>> board.object_points().shape
    (54, 3)
    >>> board.extent()  # x from -2 squares (square + margin) to 9 + 1 squares
    array([-0.08,  0.4 , -0.08,  0.28])
    """

    cols: int
    rows: int
    square: float
    margin: float | None = None

    def __post_init__(self):
        _check_count("Checkerboard", "cols", self.cols)
        _check_count("Checkerboard", "rows", self.rows)
        object.__setattr__(self, "square", _check_length("Checkerboard", "square", self.square))
        if self.margin is not None:
            object.__setattr__(self, "margin", _check_length("Checkerboard", "margin", self.margin, allow_zero=True))

    @property
    def pattern_size(self) -> tuple[int, int]:
        """``(cols, rows)``, OpenCV's ``patternSize``."""
        return self.cols, self.rows

    def _pattern_bounds(self):
        s = self.square
        return -s, self.cols * s, -s, self.rows * s

    def object_points(self) -> NDArray:
        """(cols rows, 3) inner corners in the board frame, m, row by row (x fastest), z = 0."""
        r, c = np.mgrid[0:self.rows, 0:self.cols]
        return np.stack([c.ravel() * self.square, r.ravel() * self.square, np.zeros(c.size)], axis=-1)

    def albedo(self, xy: ArrayLike) -> NDArray:
        """Reflectance (N,) in [0, 1] of the print at board-frame points ``xy`` (N, 2), m.

        Computed analytically: ink on the black squares, paper elsewhere (including beyond the sheet).
        """
        xy = check_shape(xy, "N,2", "xy")
        s = self.square
        i = np.floor(xy[:, 0] / s)
        j = np.floor(xy[:, 1] / s)
        in_pattern = (i >= -1) & (i <= self.cols - 1) & (j >= -1) & (j <= self.rows - 1)
        black = in_pattern & ((i + j) % 2 == 0)
        return np.where(black, INK_ALBEDO, PAPER_ALBEDO)


@functools.lru_cache(maxsize=16)
def _charuco_cv(squares_x: int, squares_y: int, square: float, marker: float, dictionary: str):
    import cv2  # heavy: OpenCV, only when an image is handled here

    d = cv2.aruco.getPredefinedDictionary(getattr(cv2.aruco, dictionary))
    return cv2.aruco.CharucoBoard((squares_x, squares_y), square, marker, d)


@functools.lru_cache(maxsize=16)
def _charuco_texture(squares_x: int, squares_y: int, square: float, marker: float, dictionary: str,
                     texels: int) -> tuple[NDArray, int]:
    """The print as albedo, (squares_y t + 2, squares_x t + 2) float, padded with one texel of paper,
    and t, its texels per square: ``texels``, or the nearest count OpenCV can draw the board at.

    ``generateImage`` fails an assertion for some sizes (OpenCV 5.1: an 11x5 board of 0.0369 m
    markers on 0.05 m squares at 120 texels a square, sweep camera 12103, which the bench could not
    render); a texel more or less draws it."""
    import cv2  # heavy: OpenCV, only when an image is handled here

    board = _charuco_cv(squares_x, squares_y, square, marker, dictionary)
    for t in (texels, *(texels + d * s for d in range(1, 9) for s in (1, -1))):
        try:
            img = board.generateImage((squares_x * t, squares_y * t), marginSize=0, borderBits=1)
        except cv2.error:
            continue
        tex = INK_ALBEDO + (PAPER_ALBEDO - INK_ALBEDO) * (img.astype(np.float64) / 255.0)
        tex = np.pad(tex, 1, constant_values=PAPER_ALBEDO)
        tex.setflags(write=False)
        return tex, t
    raise ParameterError(f"OpenCV cannot draw the {squares_x}x{squares_y} ChArUco board at {texels - 8} to "
                         f"{texels + 8} texels a square")


@dataclass(frozen=True)
class CharucoBoard(_Board):
    """OpenCV's ChArUco board: a chessboard whose white squares hold ArUco markers.

    Parameters
    ----------
    squares_x, squares_y : number of squares along x and y (OpenCV's ``size``).
    square : side of a square, m.
    marker : side of a marker, m (0 < marker < square).
    dictionary : name of a ``cv2.aruco`` predefined dictionary, e.g. ``"DICT_4X4_50"``.
    margin : white paper around the pattern, m; None for one square.

    The corners, their ids and order are OpenCV's (``getChessboardCorners``), shifted so that the
    first one is the origin. The print is sampled from ``generateImage`` at
    :data:`CHARUCO_TEXELS_PER_SQUARE` texels per square.

    Examples
    --------
    >>> board = CharucoBoard(6, 8, 0.04, 0.03)
    >>> board.object_points().shape, board.corner_ids[:3]
    ((35, 3), array([0, 1, 2]))
    """

    squares_x: int
    squares_y: int
    square: float
    marker: float
    dictionary: str = "DICT_4X4_50"
    margin: float | None = None

    def __post_init__(self):
        import cv2  # heavy: OpenCV, only when an image is handled here

        _check_count("CharucoBoard", "squares_x", self.squares_x)
        _check_count("CharucoBoard", "squares_y", self.squares_y)
        square = _check_length("CharucoBoard", "square", self.square)
        marker = _check_length("CharucoBoard", "marker", self.marker)
        if not marker < square:
            raise ParameterError(f"CharucoBoard: marker must be smaller than square ({square} m), got {marker} m")
        object.__setattr__(self, "square", square)
        object.__setattr__(self, "marker", marker)
        if self.margin is not None:
            object.__setattr__(self, "margin", _check_length("CharucoBoard", "margin", self.margin, allow_zero=True))
        name = self.dictionary
        if not (isinstance(name, str) and name.startswith("DICT_") and hasattr(cv2.aruco, name)):
            raise ParameterError(f"CharucoBoard: dictionary must name a cv2.aruco predefined dictionary "
                                 f"such as 'DICT_4X4_50', got {name!r}")
        n_markers = (self.squares_x * self.squares_y) // 2
        size = cv2.aruco.getPredefinedDictionary(getattr(cv2.aruco, name)).bytesList.shape[0]
        if n_markers > size:
            raise ParameterError(f"CharucoBoard: dictionary {name} has {size} markers, but a "
                                 f"{self.squares_x} x {self.squares_y} board needs {n_markers}")

    def cv_board(self):
        """The equivalent ``cv2.aruco.CharucoBoard`` (object points in metres, origin at its outer corner)."""
        return _charuco_cv(self.squares_x, self.squares_y, self.square, self.marker, self.dictionary)

    def _pattern_bounds(self):
        s = self.square
        return -s, (self.squares_x - 1) * s, -s, (self.squares_y - 1) * s

    def object_points(self) -> NDArray:
        """((squares_x-1)(squares_y-1), 3) chessboard corners, board frame, m, in OpenCV's id order."""
        p = np.asarray(self.cv_board().getChessboardCorners(), dtype=np.float64).reshape(-1, 3)
        return p - np.array([self.square, self.square, 0.0])

    def albedo(self, xy: ArrayLike) -> NDArray:
        """Reflectance (N,) in [0, 1] at board-frame points ``xy`` (N, 2), m.

        Bilinear interpolation of the ``generateImage`` print; paper outside the pattern.
        """
        xy = check_shape(xy, "N,2", "xy")
        tex, n = _charuco_texture(self.squares_x, self.squares_y, self.square, self.marker, self.dictionary,
                                  CHARUCO_TEXELS_PER_SQUARE)
        # texel (i, j) of the unpadded print has its centre at x = (j + 0.5) s/n - s; +1 for the padding
        u = (xy[:, 0] + self.square) * (n / self.square) + 0.5
        v = (xy[:, 1] + self.square) * (n / self.square) + 0.5
        h, w = tex.shape
        inside = (u >= 0) & (u <= w - 1) & (v >= 0) & (v <= h - 1)
        u = np.clip(u, 0, w - 1)
        v = np.clip(v, 0, h - 1)
        j0 = np.minimum(np.floor(u).astype(np.intp), w - 2)
        i0 = np.minimum(np.floor(v).astype(np.intp), h - 2)
        fu = u - j0
        fv = v - i0
        val = ((1 - fv) * ((1 - fu) * tex[i0, j0] + fu * tex[i0, j0 + 1])
               + fv * ((1 - fu) * tex[i0 + 1, j0] + fu * tex[i0 + 1, j0 + 1]))
        return np.where(inside, val, PAPER_ALBEDO)


#: Any board type.
Board = Checkerboard | CharucoBoard


def parse_board(spec: str) -> Board:
    """A board from its command-line specification.

    ``checkerboard:COLSxROWS:SQUARE_M`` counts inner corners; ``charuco:COLSxROWS:SQUARE_M:MARKER_M[:DICT]``
    counts squares (DICT defaults to DICT_4X4_50). Sizes are in metres.

    Examples
    --------
    >>> parse_board("checkerboard:9x6:0.04")
    Checkerboard(cols=9, rows=6, square=0.04, margin=None)
    >>> parse_board("charuco:6x8:0.04:0.03:DICT_5X5_100").dictionary
    'DICT_5X5_100'
    """
    shown = repr(str(spec)) if len(str(spec)) <= 80 else f"{str(spec)[:60]!r}...({len(str(spec))} characters)"
    usage = f"--board {shown}: expected checkerboard:COLSxROWS:SQUARE_M or charuco:COLSxROWS:SQUARE_M:MARKER_M[:DICT]"
    parts = str(spec).strip().split(":")
    kind = parts[0].lower()
    try:
        counts = parts[1].lower().split("x")
        if len(counts) != 2 or not all(c.strip().isdigit() and len(c.strip()) <= 6 for c in counts):
            raise ValueError(counts)
        cols, rows = (int(v) for v in counts)
        if kind == "checkerboard" and len(parts) == 3:
            return Checkerboard(cols, rows, float(parts[2]))
        if kind == "charuco" and len(parts) in (4, 5):
            return CharucoBoard(cols, rows, float(parts[2]), float(parts[3]),
                                *(parts[4:5] or ["DICT_4X4_50"]))
    except ParameterError as exc:
        msg = str(exc).split(": ", 1)[-1]  # without the class name: the argument names the board
        raise ParameterError(f"--board {shown}: {msg}") from None
    except (IndexError, ValueError, OverflowError):
        raise ParameterError(usage) from None
    raise ParameterError(usage)
