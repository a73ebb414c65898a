"""The per-set job of offline reprocessing: one recorded set to panoramas, a rig check and a cloud.

:func:`run_set` is a pure function of a :class:`SetJob` (the session's path, the set's position in
it, the calibration and layout texts, the options) and writes only into the set's own folder::

    OUT/<session>/sets/<index:06d>/
        panoramas/<camera>.png   the set's equirectangular panoramas, derotated into the rig frame
        points.ply               the reconstructed points (rig frame, m; colour, 1-sigma, views)
        map_points.npz           the points as the session mapper reads them (descriptors, rays)
        summary.json             counts, rig-check status, errors against ground truth, timings
        done.json                the sha256 of the inputs and of every output; written last

``done.json`` holds the sha256 of the inputs (the set's pixel bytes as stored, with each image's
camera, dtype and shape; every calibration text; the layout text; the options; the job's version)
and of every output file. A job whose ``done.json`` matches its inputs and whose outputs still match
their checksums is skipped. Every file is written atomically and ``done.json`` is removed before the
first output is touched and written after the last is on disk, so a killed job never leaves a set
marked done with half its outputs.

The job catches every error of its own and returns it in :class:`SetResult` (``status="failed"``,
one line naming the set and the problem); only a worker that dies escapes it, and the executors
(:mod:`panocal.reprocess.executors`) rerun its set.
"""

from __future__ import annotations

import hashlib
import json
import os
import signal
import socket
import threading
import time
from dataclasses import asdict, dataclass, field
from pathlib import Path
from typing import Any, Mapping

import numpy as np

from panocal.errors import PanocalError
from panocal.io.atomic import atomic_write_bytes, atomic_write_text
from panocal.io.calibfile import calibration_from_dict
from panocal.reconstruct.evaluate import surface_error
from panocal.reconstruct.export import write_ply
from panocal.reconstruct.mapping import save_set_points, set_points
from panocal.reconstruct.matching import MatchOptions
from panocal.reconstruct.pipeline import reconstruct_set, require_points, views_shortfall
from panocal.reprocess.executors import in_worker
from panocal.rigs.check import check_rig_calibrations
from panocal.rigs.layout import layout_from_toml
from panocal.session import SessionReader

__all__ = ["JOB_VERSION", "ReprocessOptions", "SetJob", "SetResult", "run_set", "set_dir", "inputs_digest",
           "sha256_file", "sha256_text", "DONE", "SUMMARY", "POINTS", "MAP_POINTS"]

#: bump when a change in the job changes its outputs, so finished sets are recomputed
JOB_VERSION = 2  # 2: map_points.npz
DONE = "done.json"
SUMMARY = "summary.json"
POINTS = "points.ply"
MAP_POINTS = "map_points.npz"
PANORAMAS = "panoramas"


@dataclass(frozen=True)
class ReprocessOptions:
    """What a set is processed with; every field is part of the inputs' checksum.

    Attributes
    ----------
    noise_px : panorama-pixel noise assumed for the per-point 1-sigma, px.
    min_views : cameras a point needs.
    n_features : SIFT features per panorama (0: all).
    detect_scale : SIFT detects on the panoramas scaled by this, in (0, 1]; None: by their width
        (MatchOptions.detect_scale).
    pano_width : panorama width, px (None: the mirror's rim circumference).
    accept_derotation : let tilts within the derotation bound pass the rig check.
    panoramas : write the panoramas (PNG) beside the points.
    evaluate : measure a synthetic set's points against its recorded truth (``median_error_m``).
    """

    noise_px: float = 0.5
    min_views: int = 3
    n_features: int = 4000
    detect_scale: float | None = None
    pano_width: int | None = None
    accept_derotation: bool = False
    panoramas: bool = True
    evaluate: bool = True

    def __post_init__(self):
        if not (self.noise_px > 0 and np.isfinite(self.noise_px)):
            raise PanocalError(f"reprocess options: noise_px must be > 0, got {self.noise_px!r}")
        if int(self.min_views) < 2:
            raise PanocalError(f"reprocess options: min_views must be >= 2, got {self.min_views!r}")
        if int(self.n_features) < 0:
            raise PanocalError(f"reprocess options: n_features must be >= 0, got {self.n_features!r}")
        if self.detect_scale is not None and not (isinstance(self.detect_scale, (int, float))
                                                  and 0 < self.detect_scale <= 1):
            raise PanocalError(f"reprocess options: detect_scale must be in (0, 1], got {self.detect_scale!r}")
        if self.pano_width is not None and int(self.pano_width) < 16:
            raise PanocalError(f"reprocess options: pano_width must be >= 16 px, got {self.pano_width!r}")

    def to_dict(self) -> dict[str, Any]:
        return asdict(self)


@dataclass(frozen=True)
class SetJob:
    """Everything one set's job needs (picklable, small: texts, not objects).

    Attributes
    ----------
    session : the session folder (absolute).
    position : the set's position in the session (``SessionReader.read_set(position)``).
    index : the set's index (names its output folder).
    out : the session's output folder, ``OUT/<session-name>`` (absolute).
    calibrations : ((camera, calibration JSON text), ...), sorted by camera.
    rig_layout : the layout's TOML text.
    options : the processing options.
    ground_truth : what the session says its scene is (``{"synthetic_seed": N}``), or None; for a
        set of a moving session also its scene, path and the set's true pose (``"T_world_rig"``:
        4 x 4 list, rig frame -> world, m), at which its cloud is measured.
    redo : recompute even when ``done.json`` matches.
    crash_marker : fault injection for tests: when set and the file does not exist, the job
        creates it and kills its own worker process (not part of the checksum).
    """

    session: str
    position: int
    index: int
    out: str
    calibrations: tuple[tuple[str, str], ...]
    rig_layout: str
    options: ReprocessOptions = ReprocessOptions()
    ground_truth: Mapping[str, Any] | None = None
    redo: bool = False
    crash_marker: str | None = None

    @property
    def name(self) -> str:
        return f"{Path(self.session).name}: set {self.index}"


@dataclass
class SetResult:
    """What a job did. ``status`` is ``done`` (computed now), ``skipped`` (already done) or ``failed``."""

    session: str
    index: int
    status: str
    message: str = ""
    points: int = 0
    median_sigma_m: float | None = None
    median_error_m: float | None = None
    rig_check: str = ""
    seconds: float = 0.0
    result_sha256: str = ""
    outputs: dict[str, str] = field(default_factory=dict)
    worker: str = ""

    @property
    def ok(self) -> bool:
        return self.status != "failed"

    def to_dict(self) -> dict[str, Any]:
        return asdict(self)


# ---- checksums ---------------------------------------------------------------------------------

def sha256_text(text: str | bytes) -> str:
    """sha256 (hex) of a text's UTF-8 bytes.

    >>> sha256_text("panocal")[:12]
    '6c63ba008238'
    """
    return hashlib.sha256(text.encode("utf-8") if isinstance(text, str) else text).hexdigest()


def sha256_file(path: str | os.PathLike) -> str:
    h = hashlib.sha256()
    with open(path, "rb") as f:
        for block in iter(lambda: f.read(1 << 20), b""):
            h.update(block)
    return h.hexdigest()


def _canonical(obj) -> str:
    return json.dumps(obj, sort_keys=True, separators=(",", ":"), allow_nan=False)


def images_digest(capture_set) -> str:
    """sha256 of a set's images as stored: per camera (sorted), its name, dtype, shape and pixel bytes."""
    h = hashlib.sha256()
    h.update(f"set {int(capture_set.index)}\n".encode())
    for cam in sorted(capture_set.frames):
        img = np.ascontiguousarray(capture_set.frames[cam].image)
        h.update(f"{cam} {img.dtype.str} {list(img.shape)}\n".encode())
        h.update(memoryview(img).cast("B") if img.size else b"")
    return h.hexdigest()


def inputs_digest(job: SetJob, images_sha256: str) -> dict[str, str]:
    """The sha256 of each input of a job and of all of them (``"all"``)."""
    d = {
        "images": images_sha256,
        "calibrations": sha256_text(_canonical({c: sha256_text(t) for c, t in job.calibrations})),
        "rig_layout": sha256_text(job.rig_layout),
        "options": sha256_text(_canonical(job.options.to_dict())),
        "ground_truth": sha256_text(_canonical(dict(job.ground_truth) if job.ground_truth else None)),
        "job_version": str(JOB_VERSION),
    }
    d["all"] = sha256_text(_canonical(d))
    return d


def set_dir(out: str | os.PathLike, index: int) -> Path:
    """``OUT/<session>/sets/<index:06d>``.

    >>> set_dir("out/take1", 7).as_posix()
    'out/take1/sets/000007'
    """
    return Path(out) / "sets" / f"{int(index):06d}"


def result_digest(outputs: Mapping[str, str]) -> str:
    """sha256 over the outputs that do not depend on who ran the job (all but summary.json, which
    holds timings): the same for every executor."""
    return sha256_text(_canonical({k: v for k, v in outputs.items() if k != SUMMARY}))


# ---- per-process caches ------------------------------------------------------------------------

_LOCAL = threading.local()  # a Dask worker may run jobs in several threads
_SCENES: dict[Any, Any] = {}


def _reader(session: str):
    """A SessionReader per session per thread (reopened when the manifest changes)."""

    if not hasattr(_LOCAL, "readers"):
        _LOCAL.readers = {}
    _READERS: dict[str, tuple[int, Any]] = _LOCAL.readers

    try:
        stamp = (Path(session) / "manifest.json").stat().st_mtime_ns
    except OSError:
        stamp = -1
    hit = _READERS.get(session)
    if hit is not None and hit[0] == stamp:
        return hit[1]
    if hit is not None:
        hit[1].close()
    r = SessionReader(session)
    _READERS[session] = (stamp, r)
    while len(_READERS) > 8:
        _READERS.pop(next(iter(_READERS)))[1].close()
    return r


def _scene(seed: int):
    if seed not in _SCENES:
        from panocal.synth.scene import Scene  # the synthetic world (scipy, the ray tracer), only for a synthetic run

        _SCENES.clear()
        _SCENES[seed] = Scene.default(int(seed))
    return _SCENES[seed]


def _moving_scene(seed: int, spec: Mapping[str, Any]):
    """The scene of a moving synthetic session (:func:`panocal.synth.motion.scene_of`), cached like
    :func:`_scene`."""
    key = (int(seed), json.dumps(dict(spec), sort_keys=True))
    if key not in _SCENES:
        from panocal.synth.motion import scene_of  # the synthetic world, only for a synthetic run

        _SCENES.clear()
        _SCENES[key] = scene_of(dict(spec), int(seed))
    return _SCENES[key]


def _worker_name() -> str:
    return f"{socket.gethostname()}:{os.getpid()}"


# ---- the job -----------------------------------------------------------------------------------

def _skip(job: SetJob, d: Path, inputs: Mapping[str, str]) -> SetResult | None:
    """The recorded result when ``done.json`` matches the inputs and every output its checksum."""
    try:
        done = json.loads((d / DONE).read_text("utf-8"))
    except (OSError, ValueError):
        return None
    if not isinstance(done, dict) or done.get("inputs", {}).get("all") != inputs["all"]:
        return None
    outputs = done.get("outputs")
    if not isinstance(outputs, dict) or SUMMARY not in outputs:
        return None
    for rel, sha in outputs.items():
        try:
            if sha256_file(d / rel) != sha:
                return None
        except OSError:
            return None
    try:
        s = json.loads((d / SUMMARY).read_text("utf-8"))
    except (OSError, ValueError):
        return None
    return SetResult(session=job.session, index=job.index, status="skipped", message=s.get("error") or "",
                     points=int(s.get("points", 0)), median_sigma_m=s.get("median_sigma_m"),
                     median_error_m=s.get("median_error_m"), rig_check=s.get("rig_check", ""),
                     seconds=float(s.get("timings_s", {}).get("job", 0.0)), result_sha256=done.get("result_sha256", ""),
                     outputs=dict(outputs), worker=_worker_name())


def check_rig_texts(layout_text: str, calibrations: Mapping[str, str], *, accept_derotation: bool = False,
                    source: str = "rig.toml"):
    """The rig check (:func:`panocal.rigs.check.check_rig_calibrations`) of calibration texts
    against a layout text.

    Returns (layout, {camera: Calibration}, RigCheck)."""

    layout = layout_from_toml(layout_text, source)
    calibs = {}
    for cam, text in calibrations.items():
        try:
            doc = json.loads(text)
        except ValueError as exc:
            raise PanocalError(f"calibration of camera {cam}: not valid JSON ({exc})") from None
        calibs[cam] = calibration_from_dict(doc, source=f"calibration of camera {cam}")
    return layout, calibs, check_rig_calibrations(layout, calibs, accept_derotation=accept_derotation)


def _encode_png(img: np.ndarray) -> bytes:
    import cv2  # heavy: OpenCV, only when an image is handled here

    ok, buf = cv2.imencode(".png", img)
    if not ok:
        raise PanocalError(f"cannot encode a {img.dtype} {img.shape} panorama as PNG")
    return buf.tobytes()


def run_set(job: SetJob) -> SetResult:
    """Process one set (see the module docstring); never raises for a problem of the set itself."""
    t0 = time.perf_counter()
    d = set_dir(job.out, job.index)
    try:
        return _run(job, d, t0)
    except PanocalError as exc:
        msg = str(exc)
    except Exception as exc:  # a bug or an unexpected library error: report it as the set's failure
        msg = f"internal error: {type(exc).__name__}: {exc}"
    return SetResult(session=job.session, index=job.index, status="failed", message=msg,
                     seconds=time.perf_counter() - t0, worker=_worker_name())


def _run(job: SetJob, d: Path, t0: float) -> SetResult:

    r = _reader(job.session)
    cs = r.read_set(job.position)
    if int(cs.index) != job.index:
        raise PanocalError(f"{job.session}: set position {job.position} holds set {cs.index}, expected set "
                           f"{job.index} (the session changed since the run was planned)")
    inputs = inputs_digest(job, images_digest(cs))
    if not job.redo:
        hit = _skip(job, d, inputs)
        if hit is not None:
            return hit
    if job.crash_marker and not os.path.exists(job.crash_marker):
        Path(job.crash_marker).write_text(f"{_worker_name()}\n")
        os.kill(os.getpid(), signal.SIGKILL)  # a worker dying mid-set (tests)
    (d / DONE).unlink(missing_ok=True)  # from here on the set is not done until done.json is back

    opts = job.options
    layout, calibs, check = check_rig_texts(job.rig_layout, dict(job.calibrations),
                                            accept_derotation=opts.accept_derotation)
    names = [n for n in layout.names if n in calibs and n in cs.frames]
    if len(names) < 2:
        raise PanocalError(f"needs images of two or more calibrated cameras, has "
                           f"{', '.join(names) or 'none'} (missing: {', '.join(cs.missing) or 'none'})")

    short = views_shortfall(names, int(opts.min_views))
    if short:  # a set that cannot give a point is a failed set with its reason, not an empty cloud
        raise PanocalError(short)
    poses = check.poses({n: calibs[n] for n in names})
    images = {n: cs.frames[n].image for n in names}
    pc = reconstruct_set(images, {n: calibs[n].model for n in names}, poses, width=opts.pano_width,
                         options=MatchOptions(n_features=int(opts.n_features), min_views=int(opts.min_views),
                                              detect_scale=opts.detect_scale),
                         sigma_px=float(opts.noise_px), keep_panoramas=opts.panoramas,
                         threads=1 if in_worker() else None)  # a pool's workers are its parallelism
    require_points(pc, int(opts.min_views))
    timings = {k: round(float(v), 4) for k, v in pc.timings_s.items()}

    median_error = None
    if opts.evaluate and job.ground_truth and job.ground_truth.get("synthetic_seed") is not None and len(pc):
        ts = time.perf_counter()
        gt = job.ground_truth
        if gt.get("T_world_rig") is not None:  # a moving rig: the set's cloud measured at its true pose
            err = surface_error(_moving_scene(int(gt["synthetic_seed"]), gt["scene"]), pc,
                                np.asarray(gt["T_world_rig"], dtype=float))
        else:
            err = surface_error(_scene(int(gt["synthetic_seed"])), pc)
        median_error = float(np.median(err))
        timings["evaluate"] = round(time.perf_counter() - ts, 4)

    ts = time.perf_counter()
    outputs: dict[str, str] = {}
    if opts.panoramas:
        for n, pano in pc.panoramas.items():
            data = _encode_png(pano)
            atomic_write_bytes(d / PANORAMAS / f"{n}.png", data)
            outputs[f"{PANORAMAS}/{n}.png"] = sha256_text(data)
    write_ply(d / POINTS, pc.X, pc.colour, pc.sigma_m, pc.n_views)
    outputs[POINTS] = sha256_file(d / POINTS)
    save_set_points(d / MAP_POINTS, set_points(pc, job.index, float(cs.timestamp_ns) * 1e-9))
    outputs[MAP_POINTS] = sha256_file(d / MAP_POINTS)
    timings["write"] = round(time.perf_counter() - ts, 4)
    timings["job"] = round(time.perf_counter() - t0, 4)
    median_sigma = float(np.median(pc.sigma_m)) if len(pc) else None
    rig_status = "passed" if check.ok else "failed"
    summary = {
        "format": "panocal.reprocess-set-summary", "version": 1, "session": job.session, "index": job.index,
        "layout": layout.name, "rig_check": rig_status, "rig_check_summary": check.summary(),
        "cameras": list(pc.names), "missing_cameras": list(cs.missing), "points": len(pc),
        "by_views": {str(k): int(v) for k, v in pc.tracks.stats.get("by_views", {}).items()},
        "near_critical": int(pc.tracks.stats.get("near_critical", 0)), "median_sigma_m": median_sigma,
        "median_rms_px": float(np.median(pc.rms_px)) if len(pc) else None, "median_error_m": median_error,
        "pano_width_px": int(pc.pano_width), "timestamp_ns": int(cs.timestamp_ns), "skew_ns": int(cs.skew_ns),
        "options": opts.to_dict(), "timings_s": timings, "worker": _worker_name(), "error": None,
    }
    text = json.dumps(summary, indent=2) + "\n"
    atomic_write_text(d / SUMMARY, text)
    outputs[SUMMARY] = sha256_text(text)
    digest = result_digest(outputs)
    done = {"format": "panocal.reprocess-done", "version": 1, "index": job.index, "inputs": inputs,
            "outputs": outputs, "result_sha256": digest,
            "finished": time.strftime("%Y-%m-%dT%H:%M:%SZ", time.gmtime())}
    atomic_write_text(d / DONE, json.dumps(done, indent=2) + "\n")
    return SetResult(session=job.session, index=job.index, status="done", points=len(pc), median_sigma_m=median_sigma,
                     median_error_m=median_error, rig_check=rig_status, seconds=time.perf_counter() - t0,
                     result_sha256=digest, outputs=outputs, worker=_worker_name())
