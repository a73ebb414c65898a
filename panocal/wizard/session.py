"""The calibration wizard's state machine: capture, detection, auto-capture, calibration, rig steps.

A :class:`WizardSession` owns the cameras (one, or a rig's) and three kinds of threads:

* the **capture** thread reads synchronised sets from a :class:`~panocal.capture.rig.RigCapture`
  (hardware-triggered for synthetic cameras, so that every camera's frame of a set shows the same
  moment) and keeps the latest;
* the **detection** thread runs :func:`~panocal.calibration.detect.detect_board` on the active
  camera's frame of the latest set (frames that came meanwhile are skipped), tracks steadiness,
  applies the auto-capture rules (:mod:`panocal.wizard.coverage`) and draws the live view;
* a **job** thread runs one long step at a time: a camera's calibration
  (:func:`~panocal.calibration.calibrate.calibrate_images` then
  :func:`~panocal.calibration.report.write_report`), or the rig's
  (:func:`~panocal.rigs.calibrate.calibrate_rig` then :func:`~panocal.rigs.check.check_rig`).

The HTTP threads (:mod:`panocal.wizard.server`) only read snapshots and call the actions
(:meth:`~WizardSession.set_auto`, :meth:`~WizardSession.capture_now`,
:meth:`~WizardSession.delete_last`, :meth:`~WizardSession.delete_view`,
:meth:`~WizardSession.set_controls`, :meth:`~WizardSession.calibrate`, :meth:`~WizardSession.save`,
:meth:`~WizardSession.select_camera`, :meth:`~WizardSession.calibrate_rig`), which never wait for
detection or a job. Each camera's live view and the detection shown under it are stored together
(the same frame); the state reports the active camera's only. An action that cannot be done raises :class:`WizardError` with a one-line reason.

Output folder (``out_dir``)::

    views/<camera>/NNN.png           the views kept for that camera's calibration
    sets/<camera>/<active>-NNN.png   rigs: every camera's image of each kept moment
                                     (``panocal rig calibrate --images sets`` reads it)
    report/<camera>/index.html ...   the calibration report and its plots
    <camera>.json                    the saved calibration
    rig/<camera>.json, rig/check/    rigs: the rig calibration (with each camera's rig pose: the files
                                     to use, :meth:`WizardSession.output_files`) and the rig check's
                                     report (``rig.png``: the plot of the rig)
"""

from __future__ import annotations

import math
import queue
import threading
import time
import traceback
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any, Callable, Mapping

import numpy as np
from numpy.typing import NDArray

from panocal.calibration.boards import Board, Checkerboard
from panocal.calibration.calibrate import calibrate_images
from panocal.calibration.detect import detect_board, estimate_mirror_circle, rough_model
from panocal.calibration.fit import FitOptions, MirrorPrior
from panocal.calibration.report import parameter_rows, write_report
from panocal.capture.base import CameraSettings, CaptureError
from panocal.capture.rig import RigCapture
from panocal.errors import PanocalError
from panocal.io import save_calibration
from panocal.io.images import write_image
from panocal.io.names import check_name, output_path
from panocal.rigs.calibrate import calibrate_rig
from panocal.rigs.check import check_rig_calibrations
from panocal.rigs.layout import RigLayout, load_layout
from panocal.rigs.report import write_check_report
from panocal.wizard import draw
from panocal.wizard.coverage import AutoCaptureRules, CaptureCoverage, Criteria, PolarGrid, SteadyTracker, \
    ViewCoverage, corner_distance

#: Seconds without a frame before the page says so.
NO_FRAMES_S = 5.0
_NO_FRAMES = "no frames from the camera(s)"

__all__ = ["WizardError", "KeptView", "CameraState", "WizardSession", "synthetic_session"]


class WizardError(PanocalError):
    """An action of the wizard cannot be done now; the message says why, in one line."""


@dataclass(eq=False)
class KeptView:
    """A view kept for a camera's calibration.

    Attributes
    ----------
    number : the view's running number for its camera (file names).
    image : the camera's frame.
    corners_px : (N, 2) detected corners, px. ids : (N,) their board indices.
    coverage : what the view covers.
    set_images : every camera's frame of the same moment (rigs; the camera's own included).
    sequence : the frame's sequence number.
    azimuth_deg : azimuth of the corners' mean around the grid centre, deg.
    manual : kept by "capture now" rather than auto-capture.
    """

    number: int
    image: NDArray
    corners_px: NDArray
    ids: NDArray
    coverage: ViewCoverage
    set_images: dict[str, NDArray] = field(default_factory=dict)
    sequence: int = 0
    azimuth_deg: float = float("nan")
    manual: bool = False

    @property
    def file(self) -> str:
        return f"{self.number:03d}.png"


@dataclass(eq=False)
class CameraState:
    """What the wizard knows about one camera."""

    name: str
    image_size: tuple[int, int] | None = None
    circle: Any = None
    model: Any = None              # for detection and tilt: rough (from the circle), then calibrated
    coverage: CaptureCoverage | None = None
    views: list[KeptView] = field(default_factory=list)
    next_number: int = 0
    result: Any = None             # CalibResult
    report_dir: Path | None = None
    saved: Path | None = None
    calibration: Any = None        # the saved Calibration
    version: int = 0               # bumped whenever views or results change (the page reloads plots)


def _one_line(exc: BaseException) -> str:
    msg = " ".join(str(exc).split())
    return msg if isinstance(exc, PanocalError) else f"{type(exc).__name__}: {msg}"


def _board_text(board: Board) -> str:
    if isinstance(board, Checkerboard):
        return f"checkerboard {board.cols}x{board.rows} inner corners, {1e3 * board.square:g} mm squares"
    return repr(board)


def _f(v) -> float | None:
    try:
        v = float(v)
    except (TypeError, ValueError):
        return None
    return v if math.isfinite(v) else None


class WizardSession:
    """The wizard for one camera or a rig.

    Parameters
    ----------
    drivers : camera name -> :class:`~panocal.capture.base.Driver`, in the rig's order.
    board : the calibration board.
    out_dir : output folder (see the module docstring).
    trigger : a trigger controller firing every camera at once (synthetic cameras:
        :class:`~panocal.wizard.synthetic_board.PulseTrigger`); None to group free-running frames.
    fps : sets per second with a trigger.
    layout : the rig layout (:class:`~panocal.rigs.layout.RigLayout`) for the rig steps, or None.
    rules, criteria : auto-capture rules and what coverage is enough.
    prior, options : the mirror's datasheet values, and the model the fit is forced to (None: chosen
        from the data, :func:`panocal.calibration.select.select_model`).
    synthetic : the :class:`~panocal.wizard.synthetic_board.SyntheticBoards` behind synthetic
        drivers (its walk follows the active camera), or None.
    max_skew_ms : the largest timestamp spread within a set of free-running cameras.
    """

    def __init__(self, drivers: Mapping[str, Any], board: Board, out_dir: str | Path, *, trigger=None,
                 fps: float = 10.0, layout=None, rules: AutoCaptureRules = AutoCaptureRules(),
                 criteria: Criteria = Criteria(), prior: MirrorPrior = MirrorPrior(),
                 options: FitOptions | None = None, synthetic=None, max_skew_ms: float = 20.0):
        if not drivers:
            raise WizardError("wizard: no camera")
        for n in drivers:   # a name becomes a folder and file names under out_dir
            check_name(n, "camera name", "wizard")
        self.drivers = dict(drivers)
        self.names = tuple(self.drivers)
        if layout is not None and set(layout.names) != set(self.names):
            raise WizardError(f"wizard: the drivers ({', '.join(self.names)}) are not the layout's cameras "
                              f"({', '.join(layout.names)})")
        self.board = board
        self.out_dir = Path(out_dir)
        self.trigger = trigger
        self.fps = float(fps)
        self.layout = layout
        self.rules = rules
        self.criteria = criteria
        self.prior = prior
        self.options = options
        self.synthetic = synthetic
        self.max_skew_ms = float(max_skew_ms)
        self.cameras = {n: CameraState(n) for n in self.names}
        self.active = self.names[0]
        self.auto = False
        self._auto_wanted = False      # the operator's choice: calibrating pauses auto-capture, the next camera resumes it
        self.message = "press start auto-capture, then hold the board still where the hint says"
        self.error = ""
        self.job: dict | None = None
        self.rig_result: dict | None = None
        self.rig_version = 0
        self._n_corners = len(board.object_points()) if isinstance(board, Checkerboard) else None
        self._lock = threading.RLock()
        self._cond = threading.Condition()
        self._stop = threading.Event()
        self._latest = None            # the latest CaptureSet
        self._tracker = SteadyTracker(rules.steady_frames, rules.steady_px, self._n_corners)
        self._live: dict[str, bytes] = {}
        # camera -> the detection of its latest processed frame (the one its live view shows)
        self._detections: dict[str, dict] = {}
        self._rig_dets: dict[tuple[str, int, str], Any] = {}   # (owner, view number, camera) -> Detection
        self._rig_queue: queue.Queue = queue.Queue()
        self._threads: list[threading.Thread] = []
        self._capture = None
        self._frames_processed = 0
        self._last_det = None          # (set, frame, detection) of the latest frame with a board
        self._started = False

    # =========================================================================================
    # lifecycle
    # =========================================================================================
    def start(self) -> "WizardSession":
        """Open the cameras and start the capture and detection threads."""

        if self._started:
            return self
        self.out_dir.mkdir(parents=True, exist_ok=True)
        self._capture = RigCapture(self.drivers, trigger=self.trigger, rate_hz=self.fps if self.trigger else None,
                                   max_skew_ns=int(self.max_skew_ms * 1e6), on_event=self._event)
        self._capture.start()
        loops = [(self._capture_loop, "wizard-capture"), (self._detect_loop, "wizard-detect")]
        if self.layout is not None:
            loops.append((self._rig_detect_loop, "wizard-rig-detect"))
        for target, name in loops:
            t = threading.Thread(target=target, name=name, daemon=True)
            t.start()
            self._threads.append(t)
        self._started = True
        if self.synthetic is not None:
            self.synthetic.set_active(self.active)
        return self

    def close(self) -> None:
        """Stop every thread and close the cameras."""
        self._stop.set()
        if self._capture is not None:
            self._capture.stop("wizard closed")
        with self._cond:
            self._cond.notify_all()
        self._rig_queue.put(None)
        for t in self._threads:
            t.join(timeout=10)
        if self._capture is not None:
            self._capture.close()
        self._started = False

    def __enter__(self) -> "WizardSession":
        return self.start()

    def __exit__(self, *exc) -> None:
        self.close()

    def _event(self, msg: str) -> None:
        with self._lock:
            self.message = msg

    # =========================================================================================
    # threads
    # =========================================================================================
    def _capture_loop(self) -> None:
        try:
            for s in self._capture.sets():
                if self._stop.is_set():
                    break
                with self._cond:
                    self._latest = s
                    self._cond.notify_all()
        except Exception as exc:  # a camera failed for good: say so on the page
            with self._lock:
                self.error = f"capture stopped: {_one_line(exc)}"
        if not self._stop.is_set():
            with self._lock:
                self.error = self.error or f"capture stopped: {self._capture.stop_reason}"

    def _detect_loop(self) -> None:
        seen = None
        t_last = time.monotonic()
        while not self._stop.is_set():
            with self._cond:
                while not self._stop.is_set() and (self._latest is None or self._latest.index == seen):
                    self._cond.wait(0.5)
                    quiet = time.monotonic() - t_last
                    if quiet > NO_FRAMES_S and not self.error:
                        with self._lock:
                            self.error = f"{_NO_FRAMES} for {quiet:.0f} s"
                s = self._latest
            t_last = time.monotonic()
            if self._stop.is_set() or s is None:
                break
            with self._lock:   # frames again: the "no frames" line is no longer true
                if self.error.startswith(_NO_FRAMES):
                    self.error = ""
            seen = s.index
            try:
                self._process(s)
            except Exception as exc:  # never let the thread die: show the error on the page
                with self._lock:
                    self.error = f"detection: {_one_line(exc)}"
                traceback.print_exc()
                time.sleep(0.2)

    def _rig_detection(self, owner: str, v: KeptView, camera: str):
        """The board in ``camera``'s image of kept moment ``(owner, v)``, detected once and cached.

        The camera's current model only shapes the perspective views the detector searches; the
        corners are found and refined in the mirror image, so a rough model costs no accuracy."""

        key = (owner, v.number, camera)
        det = self._rig_dets.get(key)
        if det is None and camera in v.set_images:
            st = self.cameras[camera]
            det = detect_board(v.set_images[camera], self.board, model=st.model, circle=st.circle,
                               file=f"{owner}-{v.file}/{camera}", tiling=False)
            self._rig_dets[key] = det
        return det

    def _rig_detect_loop(self) -> None:
        """Detect the board in the other cameras' images of every kept moment, ahead of the rig step."""
        while not self._stop.is_set():
            item = self._rig_queue.get()
            if item is None:
                break
            try:
                self._rig_detection(*item)
            except Exception as exc:
                with self._lock:
                    self.error = f"rig detection: {_one_line(exc)}"

    def _setup_camera(self, st: CameraState, image: NDArray) -> None:
        """First frame of a camera: its size, mirror circle, rough model and coverage grid."""

        h, w = image.shape[:2]
        st.image_size = (int(w), int(h))
        circle = estimate_mirror_circle(image)
        if circle.ok:
            st.circle = circle
            st.model = rough_model(circle, st.image_size)
            grid = PolarGrid.from_circle(circle, st.image_size)
        else:
            cx, cy = (w - 1) / 2.0, (h - 1) / 2.0
            grid = PolarGrid((cx, cy), 0.0, float(min(cx, cy)), st.image_size)
            self.error = f"{st.name}: {circle.reason}; coverage is drawn around the image centre"
        st.coverage = CaptureCoverage(grid, self.criteria, self.rules)

    def _process(self, s) -> None:
        name = self.active
        frame = s.frames.get(name)
        if frame is None:
            return
        st = self.cameras[name]
        if st.image_size is None:
            self._setup_camera(st, frame.image)
        t0 = time.perf_counter()
        det = detect_board(frame.image, self.board, model=st.model, circle=st.circle, tiling=False)
        seconds = time.perf_counter() - t0
        with self._lock:
            if name != self.active:  # the camera changed meanwhile
                return
            found = bool(det.found)
            steady = self._tracker.update(det.corners_px if found else None, det.ids if found else None)
            verdict = ""
            if found and steady and self.auto and not self._busy(name):
                verdict = self._consider(st, s, frame, det, manual=False)
            elif found and not steady:
                verdict = "board found; hold it still"
            elif found and not self.auto:
                verdict = "steady: start auto-capture or capture now"
            elif not found:
                verdict = "no board in view"
            detection = {"found": found, "steady": bool(steady), "n_corners": int(det.n_corners) if found else 0,
                         "motion_px": _f(self._tracker.motion_px), "verdict": verdict, "seconds": seconds,
                         "sequence": int(frame.sequence), "camera": name}
            self._last_det = (s, frame, det) if found else None
            self._frames_processed += 1
            target = st.coverage.target_cell(self._last_azimuth(st)) if st.coverage is not None else None
            grid = st.coverage.grid if st.coverage is not None else None
        label = ("steady" if steady else "moving") if found else "no board"
        img = draw.live_view(frame.image, corners_px=det.corners_px if found else None, steady=steady, grid=grid,
                             target=target, label=f"{name}: {label}")
        jpeg = draw.encode(img, ".jpg", 80)
        with self._lock:   # the live view and the text under it always come from the same frame
            self._live[name] = jpeg
            self._detections[name] = detection

    # =========================================================================================
    # keeping views
    # =========================================================================================
    @staticmethod
    def _last_azimuth(st: CameraState) -> float | None:
        return st.views[-1].azimuth_deg if st.views else None

    def _consider(self, st: CameraState, s, frame, det, *, manual: bool) -> str:
        """Keep the detection as a view of ``st`` if the rules allow; the verdict, one line. Lock held."""
        cov = st.coverage
        view = cov.measure(st.model, self.board, det.corners_px, det.ids)
        dup_px = self.rules.duplicate_threshold_px(st.image_size)
        for v in st.views:
            d = corner_distance(det.corners_px, det.ids, v.corners_px, v.ids, n_corners=self._n_corners)
            if d <= dup_px:
                return f"near duplicate of view {v.number} ({d:.1f} px <= {dup_px:.1f} px): move the board elsewhere"
        adds = cov.adds(view)
        if adds is None and not manual:
            return "adds no coverage here: " + cov.hint(self._last_azimuth(st))
        self._keep(st, s, frame, det, view, manual)
        return f"kept view {st.views[-1].number}" + (f": {adds}" if adds else " (manual)")

    def _keep(self, st: CameraState, s, frame, det, view: ViewCoverage, manual: bool) -> None:
        g = st.coverage.grid
        m = np.mean(det.corners_px, axis=0)
        az = math.degrees(math.atan2(m[1] - g.centre_px[1], m[0] - g.centre_px[0])) % 360.0
        set_images = {n: f.image for n, f in s.frames.items()} if len(self.names) > 1 else {}
        kv = KeptView(st.next_number, frame.image, np.asarray(det.corners_px, float).copy(),
                      np.asarray(det.ids, int).copy(), view, set_images, int(frame.sequence), az, manual)
        st.next_number += 1
        st.views.append(kv)
        cov_views = st.coverage.views
        cov_views.append(view)
        st.result = None
        st.version += 1
        d = output_path(self.out_dir, "views", st.name)
        d.mkdir(parents=True, exist_ok=True)
        write_image(output_path(d, kv.file), kv.image)
        for n, img in set_images.items():
            sd = output_path(self.out_dir, "sets", n)
            sd.mkdir(parents=True, exist_ok=True)
            write_image(output_path(sd, f"{st.name}-{kv.file}"), img)
            if n == st.name:
                self._rig_dets[(st.name, kv.number, n)] = det
            else:
                self._rig_queue.put((st.name, kv, n))
        self.message = f"{st.name}: kept view {kv.number} ({len(st.views)} views)"

    # =========================================================================================
    # actions
    # =========================================================================================
    def show_error(self, msg: str) -> None:
        """Show ``msg`` as the page's error line (until the next action succeeds)."""
        with self._lock:
            self.error = " ".join(str(msg).split())

    def _done(self, msg: str) -> str:
        """An action succeeded: its message, and no error left on the page. Lock held."""
        self.message = msg
        self.error = ""
        return msg

    def _require_idle(self, what: str, camera: str | None = None) -> None:
        """Refuse while a job runs: any job, or with ``camera`` only one calibrating that camera."""
        if self.job is not None and (camera is None or self.job.get("camera") == camera):
            raise WizardError(f"cannot {what} while {self.job['name']} runs")

    def _busy(self, camera: str) -> bool:
        return self.job is not None and self.job.get("camera") == camera

    def set_auto(self, on: bool) -> str:
        with self._lock:
            if on:
                self._require_idle("start auto-capture", self.active)
            self.auto = self._auto_wanted = bool(on)
            return self._done("auto-capture on: hold the board still where the hint says" if on else "auto-capture off")

    def capture_now(self) -> str:
        """Keep the latest detection of the active camera (steady or not), unless a near duplicate."""
        with self._lock:
            self._require_idle("capture", self.active)
            last = getattr(self, "_last_det", None)
            st = self.cameras[self.active]
            if last is None or st.coverage is None:
                raise WizardError(f"{self.active}: no board in view to capture")
            s, frame, det = last
            verdict = self._consider(st, s, frame, det, manual=True)
            if not verdict.startswith("kept"):
                raise WizardError(verdict)
            return self._done(f"{st.name}: {verdict}")

    def delete_last(self) -> str:
        """Delete the active camera's last kept view."""
        return self.delete_view(None)

    def delete_view(self, number: int | None) -> str:
        """Delete the active camera's kept view ``number`` (None: the last one): its coverage, its files
        and its rig images go with it."""
        with self._lock:
            self._require_idle("delete a view", self.active)
            st = self.cameras[self.active]
            if not st.views:
                raise WizardError(f"{st.name}: no view to delete")
            if number is None:
                i = len(st.views) - 1
            else:
                found = [k for k, v in enumerate(st.views) if v.number == number]
                if not found:
                    raise WizardError(f"{st.name}: no view {number} (kept: "
                                      f"{', '.join(str(v.number) for v in st.views)})")
                i = found[0]
            kv = st.views.pop(i)
            st.coverage.views.pop(i)
            for k in [k for k in self._rig_dets if k[0] == st.name and k[1] == kv.number]:
                del self._rig_dets[k]
            st.result = None
            st.version += 1
            for p in [output_path(self.out_dir, "views", st.name, kv.file)] + \
                     [output_path(self.out_dir, "sets", n, f"{st.name}-{kv.file}") for n in kv.set_images]:
                p.unlink(missing_ok=True)
            return self._done(f"{st.name}: deleted view {kv.number} ({len(st.views)} views left)")

    def set_controls(self, camera: str | None = None, *, exposure_us=None, gain=None, focus=None) -> str:
        """Set ``camera``'s (default: the active one's) exposure (µs), gain (ISO or the driver's unit) and
        focus (the driver's unit) through its driver's :meth:`~panocal.capture.base.Driver.configure`;
        None leaves a control as it is. The driver checks the ranges; a refused value is a
        :class:`WizardError` naming the camera and the control."""

        name = camera or self.active
        if name not in self.cameras:
            raise WizardError(f"no camera {name!r} (cameras: {', '.join(self.names)})")
        vals = {}
        for key, v, integer in (("exposure_us", exposure_us, True), ("gain", gain, False), ("focus", focus, True)):
            if v is None:
                continue
            if isinstance(v, bool) or not isinstance(v, (int, float)) or not math.isfinite(v) or v < 0:
                raise WizardError(f"{name}: {key} must be a finite number >= 0, not {v!r:.40}")
            if integer and float(v) != int(v):
                raise WizardError(f"{name}: {key} must be a whole number, not {v!r}")
            vals[key] = int(v) if integer else float(v)
        if not vals:
            raise WizardError(f"{name}: no control given (exposure_us, gain, focus)")
        try:
            got = self.drivers[name].configure(CameraSettings(**vals))
        except CaptureError as exc:
            raise WizardError(_one_line(exc)) from None
        with self._lock:
            shown = ", ".join(f"{k} {getattr(got, k)}" for k in vals)
            return self._done(f"{name}: {shown}")

    def _controls_json(self, name: str) -> dict:
        """The driver's current exposure, gain and focus (None: the camera's automatic value)."""
        st = getattr(self.drivers[name], "settings", None)
        return {k: (getattr(st, k, None) if st is not None else None) for k in ("exposure_us", "gain", "focus")}

    def output_files(self) -> list[Path]:
        """The calibration files to use: with a rig calibration, ``rig/<camera>.json`` of every placed
        camera (they carry the rig pose, as ``panocal rig check`` needs); else each saved
        ``<camera>.json``."""
        with self._lock:
            rig = [Path(p) for p in (self.rig_result or {}).get("files", [])]
            return rig or [st.saved for st in self.cameras.values() if st.saved]

    def rig_file(self, name: str) -> Path | None:
        """A file of the rig check's report folder (``rig/check/``: ``rig.png``, ``index.html``), or None."""
        if self.rig_result is None or "\\" in name:
            return None
        try:
            p = output_path(self.out_dir, "rig", "check", name)
        except PanocalError:
            return None
        return p if p.is_file() else None

    def select_camera(self, name: str) -> str:
        with self._lock:
            if name not in self.cameras:
                raise WizardError(f"no camera {name!r} (cameras: {', '.join(self.names)})")
            self._select(name)
            return self._done(self.message)

    def _select(self, name: str) -> None:
        self.active = name
        self._tracker.reset()
        self._last_det = None
        if self.synthetic is not None:
            self.synthetic.set_active(name)
        self.message = f"calibrating camera {name}"

    def calibrate(self) -> str:
        """Start calibrating the active camera from its views (in the job thread)."""
        with self._lock:
            self._require_idle("calibrate")
            st = self.cameras[self.active]
            if st.coverage is None or not st.coverage.sufficient:
                missing = st.coverage.missing() if st.coverage is not None else ["no frame yet"]
                raise WizardError(f"{st.name}: coverage does not suffice yet: " + "; ".join(missing))
            self.auto = False
            images = {f"{st.name}/{v.file}": v.image for v in st.views}
            self._start_job(f"calibrating {st.name}", lambda progress: self._calibrate_job(st, images, progress),
                            camera=st.name)
            return self.message

    def _calibrate_job(self, st: CameraState, images: dict, progress) -> str:
        result = calibrate_images(images, self.board, prior=self.prior, options=self.options,
                                  duplicate_px=self.rules.duplicate_px,  # the rule the views were kept by
                                  progress=lambda stage, i, n: progress(f"{stage} {i}/{n}"))
        progress("writing the report")
        report_dir = output_path(self.out_dir, "report", st.name)
        write_report(result, report_dir, images=images, title=f"Calibration of {st.name} (panocal wizard)")
        with self._lock:
            st.result = result
            st.report_dir = report_dir
            st.version += 1
            if result.ok:
                st.model = result.model
        if not result.ok:
            raise WizardError(f"{st.name}: calibration failed: {result.message}")
        return f"{st.name}: {result.message}"

    def save(self) -> str:
        """Save the active camera's calibration to ``out_dir/<camera>.json``; in a rig, move on to the
        next camera and, with two or more saved, run the rig steps."""

        with self._lock:
            self._require_idle("save")
            st = self.cameras[self.active]
            if st.result is None or not st.result.ok:
                raise WizardError(f"{st.name}: nothing to save: calibrate first")
            cal = st.result.to_calibration(camera_name=st.name, metadata={"tool": "panocal wizard"})
            st.saved = save_calibration(output_path(self.out_dir, f"{st.name}.json"), cal)
            st.calibration = cal
            st.version += 1
            msg = f"saved {st.saved}"
            if self.layout is not None:
                todo = [n for n in self.names if self.cameras[n].saved is None]
                if todo:
                    self._select(todo[0])
                    self.auto = self._auto_wanted   # auto-capture goes on for the next camera if it was on
                    msg += f"; next: camera {todo[0]}" + ("" if not self.auto else " (auto-capture on)")
                if sum(self.cameras[n].calibration is not None for n in self.names) >= 2:
                    self._start_job("rig calibration", self._rig_job)
                    self.message = msg + "; rig calibration ..."
                    return self.message
            return self._done(msg)

    def calibrate_rig(self) -> str:
        with self._lock:
            self._require_idle("calibrate the rig")
            if self.layout is None:
                raise WizardError("no rig: start the wizard with --rig LAYOUT")
            if sum(self.cameras[n].calibration is not None for n in self.names) < 2:
                raise WizardError("the rig calibration needs two or more saved camera calibrations")
            self._start_job("rig calibration", self._rig_job)
            return self.message

    def _start_job(self, name: str, fn: Callable[[Callable[[str], None]], str], camera: str | None = None) -> None:
        """Run ``fn(progress)`` in the job thread (``camera``: the camera it calibrates). Lock held."""
        job = {"name": name, "camera": camera, "progress": "", "started": time.time()}
        self.job = job
        self.error = ""
        self.message = f"{name} ..."

        def progress(text: str) -> None:
            job["progress"] = text

        def run() -> None:
            try:
                msg = fn(progress)
                with self._lock:
                    self.message = msg
            except Exception as exc:
                with self._lock:
                    self.error = _one_line(exc)
                if not isinstance(exc, PanocalError):
                    traceback.print_exc()
            finally:
                with self._lock:
                    self.job = None

        t = threading.Thread(target=run, name="wizard-job", daemon=True)
        t.start()

    # ---- the rig ----------------------------------------------------------------------------
    def _rig_job(self, progress) -> str:
        with self._lock:
            saved = [n for n in self.names if self.cameras[n].calibration is not None]
            models = {n: self.cameras[n].calibration.model for n in saved}
            moments = [(st.name, v) for st in self.cameras.values() for v in st.views if v.set_images]
        captures = []
        for k, (owner, v) in enumerate(moments):
            progress(f"detecting the board in set {k + 1}/{len(moments)}")
            cap = {}
            for n in saved:
                det = self._rig_detection(owner, v, n)
                if det is not None and det.found:
                    cap[n] = det
            captures.append(cap)
        shared = sum(1 for cap in captures if len(cap) >= 2)
        progress(f"fitting the rig ({shared} sets seen by two or more cameras)")
        result = calibrate_rig(models, captures, self.board, layout=self.layout, names=saved)
        rows = []
        for i, n in enumerate(saved):
            T = result.T_rig_cam[i]
            rows.append({"camera": n, "placed": bool(np.isfinite(T).all()), "sets": int(result.n_sets.get(n, 0)),
                         "rms_px": _f(result.camera_rms_px.get(n)),
                         "sigma_rotation_deg": [_f(x) for x in result.sigma_rot_deg[i]],
                         "sigma_position_mm": [_f(x) for x in result.sigma_pos_mm[i]],
                         "position_m": [_f(x) for x in T[:3, 3]] if np.isfinite(T).all() else None})
        out = output_path(self.out_dir, "rig")
        placed = {n: result.calibration(n, self.cameras[n].calibration, self.layout.name) for n in saved
                  if np.isfinite(result.pose(n)).all()}
        files = [save_calibration(output_path(out, f"{n}.json"), cal) for n, cal in placed.items()]
        check = None
        if placed:
            progress("checking the rig against its layout")
            check = check_rig_calibrations(self.layout, placed)
            write_check_report(check, output_path(out, "check"))
        with self._lock:
            self.rig_result = {"ok": bool(result.ok), "message": result.message, "cameras": rows,
                               "shared_sets": shared, "n_sets": len(captures), "calibrated": saved,
                               "files": [str(f) for f in files],
                               "plot": "/rig/rig.png" if check is not None else None,
                               "report": "/rig/index.html" if check is not None else None,
                               "check": None if check is None else {"ok": bool(check.ok), "summary": check.summary(),
                                                                    "rows": check.rows(), "notes": list(check.notes)}}
            self.rig_version += 1
        if not result.ok:
            raise WizardError(result.message)
        return result.message + (f"; {check.summary()}" if check is not None else "")

    # =========================================================================================
    # reading
    # =========================================================================================
    def live_jpeg(self, camera: str | None = None) -> bytes | None:
        """The latest live view of ``camera`` (default: the active one) as JPEG, or None yet."""
        return self._live.get(camera or self.active)

    def coverage_png(self, camera: str | None = None) -> bytes | None:
        with self._lock:
            st = self.cameras.get(camera or self.active)
            if st is None:
                raise WizardError(f"no camera {camera!r}")
            if st.coverage is None:
                return None
            cov = CaptureCoverage(st.coverage.grid, st.coverage.criteria, st.coverage.rules, list(st.coverage.views))
            target = cov.target_cell(self._last_azimuth(st))
        return draw.encode(draw.coverage_plot(cov, target=target), ".png")

    def report_file(self, camera: str, name: str) -> Path | None:
        """A file of ``camera``'s report folder (plain file names only), or None."""
        st = self.cameras.get(camera)
        if st is None or st.report_dir is None or "\\" in name:
            return None
        try:
            p = output_path(st.report_dir, name)
        except PanocalError:
            return None
        return p if p.is_file() else None

    def _result_json(self, st: CameraState) -> dict | None:
        r = st.result
        if r is None:
            return None
        out: dict[str, Any] = {"ok": bool(r.ok), "message": r.message, "rms_px": _f(r.rms_px),
                               "views_used": len(r.used_views), "views": len(r.views), "scale": r.scale}
        if r.model is not None:
            params = []
            for name, value, sd, unit, status, doc in parameter_rows(r):
                params.append({"name": name, "value": _f(value), "sigma": _f(sd), "unit": unit, "status": status,
                               "meaning": doc})
            out["params"] = params
        if st.report_dir is not None:
            base = f"/report/{st.name}/"
            out["report"] = base + "index.html"
            out["plots"] = [base + p for p in ("residuals.png", "coverage.png", "view_rms.png")
                            if (st.report_dir / p).is_file()]
        return out

    def status(self) -> dict:
        """A JSON-friendly snapshot of everything the page shows."""
        with self._lock:
            cams = []
            for n in self.names:
                st = self.cameras[n]
                cov = st.coverage
                c: dict[str, Any] = {"name": n, "active": n == self.active, "image_size": st.image_size,
                                     "n_views": len(st.views), "version": st.version,
                                     "saved": str(st.saved) if st.saved else None,
                                     "views": [{"number": v.number, "file": v.file, "manual": v.manual,
                                                "tilt_deg": _f(v.coverage.tilt_deg), "azimuth_deg": _f(v.azimuth_deg)}
                                               for v in st.views],
                                     "result": self._result_json(st), "controls": self._controls_json(n)}
                if cov is not None:
                    missing = cov.missing()
                    c["coverage"] = {"grid": cov.grid.to_json(), "cell_views": cov.cell_views.tolist(),
                                     "reachable": cov.grid.reachable.tolist(), "tilt_views": cov.tilt_views.tolist(),
                                     "summary": cov.summary(), "missing": missing, "sufficient": not missing,
                                     "hint": cov.hint(self._last_azimuth(st)),
                                     "target": cov.target_cell(self._last_azimuth(st))}
                else:
                    c["coverage"] = None
                cams.append(c)
            st = self.cameras[self.active]
            can_cal = self.job is None and st.coverage is not None and st.coverage.sufficient
            return {"mode": "rig" if self.layout is not None else "single",
                    "layout": self.layout.name if self.layout is not None else None,
                    "board": _board_text(self.board), "synthetic": self.synthetic is not None,
                    "out_dir": str(self.out_dir), "active": self.active, "auto": self.auto,
                    "job": dict(self.job) if self.job else None, "message": self.message, "error": self.error,
                    "detection": dict(self._detections.get(self.active) or
                                      {"found": False, "steady": False, "n_corners": 0, "motion_px": None,
                                       "verdict": "", "seconds": None, "sequence": None, "camera": self.active}),
                    "frames_processed": self._frames_processed,
                    "can_calibrate": bool(can_cal), "busy": self._busy(self.active),
                    "can_save": bool(self.job is None and st.result is not None and st.result.ok),
                    "can_calibrate_rig": bool(self.layout is not None and self.job is None and
                                              sum(self.cameras[n].calibration is not None for n in self.names) >= 2),
                    "cameras": cams, "rig": self.rig_result, "rig_version": self.rig_version}


def synthetic_session(out_dir: str | Path, *, layout=None, board: Board | None = None, size: int = 480,
                      seed: int = 0, fps: float = 10.0, walk=None, prior: MirrorPrior | None = None,
                      camera_name: str = "cam", **kw) -> WizardSession:
    """A :class:`WizardSession` over synthetic cameras showing a board moved about by a synthetic
    person (:class:`~panocal.wizard.synthetic_board.SyntheticBoards`).

    Parameters
    ----------
    out_dir : output folder.
    layout : a rig layout (or its name or path) for a synthetic rig; None for one camera ``cam``.
    board : the board (default a 7 x 5 checkerboard of 50 mm squares).
    size : image width and height, px.
    seed : seed of the poses, the room and the noise.
    fps : frames per second.
    walk : the person's timing (:class:`~panocal.wizard.synthetic_board.Walk`).
    prior : the mirror's datasheet values; default the synthetic mirror's b (so the calibration is
        in metres, as the rig steps need).
    camera_name : the single camera's name (without a layout).
    **kw : passed to :class:`WizardSession` (``rules``, ``criteria``, ``options``).

    The session's ``synthetic`` attribute holds the boards, whose :meth:`truth` gives each camera's
    true model.
    """
    # the synthetic world (scipy, the ray tracer), only for a synthetic session
    from panocal.synth.camera import default_camera
    from panocal.synth.scene import SyntheticRig
    from panocal.wizard.synthetic_board import SyntheticBoards, Walk, single_camera_rig, synthetic_drivers

    model = default_camera(size, size)
    if layout is not None:
        if not isinstance(layout, RigLayout):
            layout = load_layout(layout)
        rig = SyntheticRig.from_layout(layout, model)
    else:
        rig = single_camera_rig(model, check_name(camera_name, "camera name", "wizard"))
    board = board or Checkerboard(7, 5, 0.05)
    boards = SyntheticBoards(rig, board, size=(size, size), walk=walk or Walk(), seed=seed)
    drivers, trigger = synthetic_drivers(boards, fps=fps)
    if prior is None:
        prior = MirrorPrior(b=float(model.b))
    return WizardSession(drivers, board, out_dir, trigger=trigger, fps=fps, layout=layout, prior=prior,
                         synthetic=boards, **kw)
