"""Plan and run the reprocessing of recorded sessions: the gates, the jobs, the records.

:func:`plan_session` checks a session before any work (every checksum through
:func:`panocal.session.verify_session`, a calibration for its cameras, a rig layout, the rig
check) and makes one :class:`~panocal.reprocess.jobs.SetJob` per set. :func:`reprocess` plans every
session first (so a bad one stops the run before anything is computed), runs all their jobs on one
executor, then writes per session::

    OUT/<session>/reprocess.json   the session, calibrations and layout used (sha256), the options,
                                   the executor, and each set's status, points and result checksum
    OUT/<session>/calib/<camera>.json, rig.toml   copies of what the sets were processed with
    OUT/<session>/report.html      the summary report (:mod:`panocal.reprocess.report`)

One run at a time writes an output folder: :func:`reprocess` holds ``OUT/.panocal-reprocess.lock``
(:func:`output_lock`, an ``fcntl.flock`` that the kernel releases when its holder dies, so a
killed run never blocks the next one) from the end of planning to the end; a second run on the
same OUT is refused with one line naming the folder and the holder's pid.
"""

from __future__ import annotations

import contextlib
import json
import os
import socket
import time
from collections.abc import Callable, Sequence
from dataclasses import dataclass, field, replace
from pathlib import Path
from typing import Any

from panocal.catalog import Catalog
from panocal.errors import PanocalError, RigCheckError
from panocal.io.atomic import atomic_write_text
from panocal.io.calibfile import load_calibrations_by_camera
from panocal.reprocess.executors import Executor, make_executor
from panocal.reprocess.jobs import ReprocessOptions, SetJob, SetResult, check_rig_texts, run_set, sha256_text
from panocal.reprocess.report import write_session_report
from panocal.rigs.layout import layout_file, load_layout
from panocal.session import SessionError, SessionReader, session_id, verify_session
from panocal.session.outputs import RECORD
from panocal.session.truth import moving_truth, true_rig_poses

__all__ = ["SessionPlan", "SessionRun", "plan_session", "reprocess", "ground_truth_of", "LOCK", "output_lock",
           "OutputLockedError"]

LOCK = ".panocal-reprocess.lock"


class OutputLockedError(PanocalError):
    """Another run holds the output folder's lock."""


@contextlib.contextmanager
def output_lock(out_root: str | os.PathLike):
    """Hold ``out_root/.panocal-reprocess.lock`` (creating the folder) for the ``with`` block.

    An exclusive ``fcntl.flock`` on the file, not its existence, is the lock: the kernel drops it
    when the holder's file is closed or the holder dies (``kill -9`` included), so a dead run's lock
    never blocks. The holder writes its pid and host into the file for the message of the one
    refused. Where ``fcntl`` is missing (Windows) nothing is locked.

    Raises
    ------
    OutputLockedError : another process holds it (the message names the folder and its pid).
    PanocalError : the folder or the lock file cannot be created.
    """
    try:
        import fcntl  # POSIX only
    except ImportError:  # pragma: no cover - not POSIX
        yield
        return
    out = Path(out_root)
    try:
        out.mkdir(parents=True, exist_ok=True)
        fd = os.open(out / LOCK, os.O_RDWR | os.O_CREAT | getattr(os, "O_CLOEXEC", 0), 0o666)
    except OSError as exc:
        raise PanocalError(f"{out}: cannot use as the output folder ({exc.strerror or exc})") from None
    try:
        try:
            fcntl.flock(fd, fcntl.LOCK_EX | fcntl.LOCK_NB)
        except BlockingIOError:
            try:
                holder = os.pread(fd, 200, 0).decode("utf-8", "replace").split()
            except OSError:
                holder = []
            who = f"pid {holder[0]}" + (f" on {holder[1]}" if len(holder) > 1 else "") if holder else "pid unknown"
            raise OutputLockedError(f"{out}: another panocal reprocess ({who}) is writing into this output folder; "
                                    f"wait for it to end or give another -o") from None
        except OSError as exc:  # e.g. a file system without locks
            raise PanocalError(f"{out / LOCK}: cannot lock the output folder ({exc.strerror or exc})") from None
        os.ftruncate(fd, 0)
        os.pwrite(fd, f"{os.getpid()} {socket.gethostname()}\n".encode(), 0)
        try:
            yield
        finally:
            with contextlib.suppress(OSError):
                os.ftruncate(fd, 0)
    finally:
        os.close(fd)  # releases the lock


def ground_truth_of(manifest: dict, source: str = "manifest.json") -> dict | None:
    """What the session says its scene is: ``metadata.ground_truth`` (``{"synthetic_seed": N}``), or
    the seed of a session recorded with the synthetic driver. A moving synthetic session's adds its
    scene and path (``{"synthetic_seed": N, "scene": {...}, "motion": "loop"}``); its sets' true poses
    are :func:`panocal.session.truth.true_rig_poses`'s (checked there: a malformed truth raises
    :class:`~panocal.session.truth.GroundTruthError` naming ``source``)."""
    meta = manifest.get("metadata") or {}
    moving = moving_truth(manifest, source)
    if moving is not None:
        return {"synthetic_seed": moving["synthetic_seed"], "scene": moving["scene"], "motion": moving["motion"]}
    gt = meta.get("ground_truth")
    if isinstance(gt, dict) and isinstance(gt.get("synthetic_seed"), int):
        return {"synthetic_seed": int(gt["synthetic_seed"])}
    if meta.get("driver") == "synthetic" and isinstance(meta.get("seed"), int):
        return {"synthetic_seed": int(meta["seed"])}
    return None


@dataclass
class SessionPlan:
    """A checked session and its jobs."""

    path: Path
    name: str
    session_id: str
    out: Path
    manifest: dict
    calibrations: dict[str, str]  # camera -> JSON text
    calibration_sources: dict[str, str]  # camera -> file it came from
    layout_text: str
    layout_name: str
    layout_source: str
    rig_check: Any  # RigCheck
    ground_truth: dict | None
    jobs: list[SetJob] = field(default_factory=list)


@dataclass
class SessionRun:
    """What became of a session's sets."""

    plan: SessionPlan
    results: list[SetResult]
    executor: str
    started: str
    finished: str
    seconds: float
    report: Path | None = None

    @property
    def failed(self) -> list[SetResult]:
        return [r for r in self.results if r.status == "failed"]

    def count(self, status: str) -> int:
        return sum(r.status == status for r in self.results)


def _utc(t: float | None = None) -> str:
    return time.strftime("%Y-%m-%dT%H:%M:%SZ", time.gmtime(t))


def _layout_text(rig: str) -> tuple[str, str]:
    """(TOML text, source) of a layout file or built-in layout name."""

    p = layout_file(rig)
    load_layout(p)  # the one-line error for a bad file
    return p.read_text("utf-8"), str(p)


def plan_session(path: str | os.PathLike, out_root: str | os.PathLike, *,
                 options: ReprocessOptions = ReprocessOptions(), calib_files: Sequence[str | os.PathLike] = (),
                 rig: str | None = None, force: bool = False, redo: bool = False, verify: bool = True,
                 warn: Callable[[str], None] = lambda msg: None,
                 progress: Callable[[str, int, int], None] | None = None) -> SessionPlan:
    """Check a session and make its jobs.

    Raises
    ------
    PanocalError
        One line naming the session and the problem: no such folder, a problem
        :func:`~panocal.session.verify_session` found, no calibration or layout, or a failed
        rig check (unless ``force``, which gives ``warn`` the check's summary instead).
    """

    root = Path(path).absolute()
    if not root.is_dir():
        raise SessionError(f"{root}: no such session folder")
    if verify:
        rep = verify_session(root, progress=progress)
        if not rep.ok:
            more = f" (and {len(rep.problems) - 1} more problem(s))" if len(rep.problems) > 1 else ""
            raise SessionError(f"{root}: {rep.problems[0]}{more}; `panocal session verify {root}` lists the problems, "
                               f"`panocal session repair {root}` salvages the complete sets")
    r = SessionReader(root)
    try:
        calibs = dict(r.calibrations)
        sources = {c: str(root / "calib" / f"{c}.json") for c in calibs}
        for cam, (p, _) in load_calibrations_by_camera(calib_files, r.cameras, f"the session {root.name}").items():
            calibs[cam] = p.read_text("utf-8")
            sources[cam] = str(p.absolute())
        if not calibs:
            raise PanocalError(f"{root}: the session holds no calibrations; pass the rig calibration files with "
                               f"--calib")
        if rig is not None:
            layout_text, layout_source = _layout_text(rig)
        elif r.rig_layout is not None:
            layout_text, layout_source = r.rig_layout, str(root / "rig.toml")
        else:
            raise PanocalError(f"{root}: the session holds no rig layout (rig.toml); pass --rig LAYOUT")
        layout, _, check = check_rig_texts(layout_text, calibs, accept_derotation=options.accept_derotation,
                                           source=layout_source)
        if not check.ok:
            if not force:
                raise RigCheckError(f"{root.name}: {check.summary()} (--force reprocesses anyway)")
            warn(f"{root.name}: {check.summary()} -- going on (--force)")
        gt = ground_truth_of(r.manifest, str(root / "manifest.json"))
        poses = true_rig_poses(r.manifest, str(root / "manifest.json")) or {}
        out = Path(out_root).absolute() / root.name
        texts = tuple(sorted(calibs.items()))

        def set_truth(index: int) -> dict | None:
            """The session's truth, with the set's true pose for a moving session (a set without one
            has no truth to be measured against)."""
            if gt is None or "motion" not in gt:
                return gt
            return {**gt, "T_world_rig": poses[index].tolist()} if index in poses else None

        indices = [int(r.set_info(i)["index"]) for i in range(len(r))]
        jobs = [SetJob(session=str(root), position=i, index=k, out=str(out), calibrations=texts,
                       rig_layout=layout_text, options=options, ground_truth=set_truth(k), redo=redo)
                for i, k in enumerate(indices)]
        return SessionPlan(path=root, name=root.name, session_id=session_id(r.manifest), out=out, manifest=r.manifest,
                           calibrations=calibs, calibration_sources=sources, layout_text=layout_text,
                           layout_name=layout.name, layout_source=layout_source, rig_check=check, ground_truth=gt,
                           jobs=jobs)
    finally:
        r.close()


def _write_record(run: SessionRun, options: ReprocessOptions) -> Path:

    p = run.plan
    for cam, text in p.calibrations.items():
        atomic_write_text(p.out / "calib" / f"{cam}.json", text)
    atomic_write_text(p.out / "rig.toml", p.layout_text)
    res = sorted(run.results, key=lambda r: r.index)
    idx = [r.index for r in res]
    m = p.manifest
    rec = {
        "format": "panocal.reprocess", "version": 1,
        "session": {"path": str(p.path), "name": p.name, "id": p.session_id, "created": m.get("created"),
                    "cameras": list(m.get("cameras") or []), "sets": len(m.get("sets") or []),
                    "status": m.get("status")},
        "rig_layout": {"name": p.layout_name, "source": p.layout_source, "sha256": sha256_text(p.layout_text),
                       "file": "rig.toml"},
        "rig_check": {"ok": bool(p.rig_check.ok), "summary": p.rig_check.summary()},
        "calibrations": {cam: {"sha256": sha256_text(text), "source": p.calibration_sources.get(cam, ""),
                               "file": f"calib/{cam}.json"} for cam, text in sorted(p.calibrations.items())},
        "options": options.to_dict(), "ground_truth": p.ground_truth, "executor": run.executor,
        "started": run.started, "finished": run.finished, "seconds": round(run.seconds, 3),
        "set_range": [min(idx), max(idx)] if idx else None,
        "counts": {s: run.count(s) for s in ("done", "skipped", "failed")},
        "sets": [{"index": r.index, "status": r.status, "message": r.message, "points": r.points,
                  "median_error_m": r.median_error_m, "median_sigma_m": r.median_sigma_m, "rig_check": r.rig_check,
                  "seconds": round(r.seconds, 3), "result_sha256": r.result_sha256} for r in res],
    }
    return atomic_write_text(p.out / RECORD, json.dumps(rec, indent=2) + "\n")


def reprocess(sessions: Sequence[str | os.PathLike], out_root: str | os.PathLike, *,
              executor: str | Executor = "process", workers: int | None = None,
              options: ReprocessOptions = ReprocessOptions(), calib_files: Sequence[str | os.PathLike] = (),
              rig: str | None = None, force: bool = False, redo: bool = False, verify: bool = True,
              report: bool = True, catalog: str | os.PathLike | None = None,
              warn: Callable[[str], None] = lambda msg: None,
              on_planned: Callable[[list[SessionPlan]], None] | None = None,
              on_result: Callable[[SetResult], None] | None = None,
              progress: Callable[[str, int, int], None] | None = None,
              crash_once: tuple[int, str] | None = None) -> list[SessionRun]:
    """Reprocess sessions into ``OUT/<session-name>/`` (see the module docstring).

    Parameters
    ----------
    sessions : session folders.
    out_root : the output folder OUT.
    executor : ``inline``, ``process``, ``dask``, ``dask://HOST:PORT`` or an :class:`Executor`
        (left open for the caller to close).
    workers : worker processes (default: the CPUs).
    options : the processing options (part of every set's checksum).
    calib_files : calibration files that replace the session's copies, matched by camera name.
    rig : a layout (file or built-in name) that replaces the session's ``rig.toml``.
    force : go on when a session's rig check fails.
    redo : recompute every set, even the finished ones.
    verify : check every checksum of each session first.
    report : write each session's ``report.html``.
    catalog : a catalogue database to register the sessions and outputs in.
    on_planned, on_result : called with the plans (before any job runs), then with each result.
    progress : ``progress(stage, done, total)`` while sessions are verified.
    crash_once : (set index, marker file): that set's job kills its worker once (tests).
    """
    out_root = Path(out_root).absolute()
    plans = [plan_session(s, out_root, options=options, calib_files=calib_files, rig=rig, force=force, redo=redo,
                          verify=verify, warn=warn, progress=progress) for s in sessions]
    by_name: dict[str, SessionPlan] = {}
    for p in plans:
        if p.name in by_name:
            raise PanocalError(f"{p.path} and {by_name[p.name].path}: two sessions named {p.name!r} would share the "
                               f"output folder {p.out}; reprocess them into different -o folders")
        by_name[p.name] = p
    if crash_once is not None:
        for p in plans:
            p.jobs = [replace(j, crash_marker=str(crash_once[1])) if j.index == crash_once[0] else j for j in p.jobs]
    with output_lock(out_root):
        return _run_plans(plans, out_root, executor=executor, workers=workers, options=options, report=report,
                          catalog=catalog, on_planned=on_planned, on_result=on_result)


def _run_plans(plans: list[SessionPlan], out_root: Path, *, executor, workers, options, report, catalog, on_planned,
               on_result) -> list[SessionRun]:
    """Run the planned jobs and write the records (holding the output folder's lock)."""
    if on_planned:
        on_planned(plans)
    jobs = [j for p in plans for j in p.jobs]
    ex = make_executor(executor, workers) if isinstance(executor, str) else executor
    results: dict[str, list[SetResult]] = {p.name: [] for p in plans}
    t0, started = time.perf_counter(), _utc()
    try:
        described = ex.describe()
        for job, result, lost in ex.run(run_set, jobs):
            if result is None:
                result = SetResult(session=job.session, index=job.index, status="failed", message=lost or "lost")
            results[Path(job.session).name].append(result)
            if on_result:
                on_result(result)
    finally:
        if isinstance(executor, str):
            ex.close()
    finished, seconds = _utc(), time.perf_counter() - t0
    runs = []
    for p in plans:
        run = SessionRun(plan=p, results=sorted(results[p.name], key=lambda r: r.index), executor=described,
                         started=started, finished=finished, seconds=seconds)
        _write_record(run, options)
        if report:
            run.report = write_session_report(run)
        runs.append(run)
    if catalog is not None:
        with Catalog(catalog) as cat:
            for run in runs:
                cat.add_session(run.plan.path)
                cat.add_output(run.plan.out)
    return runs
