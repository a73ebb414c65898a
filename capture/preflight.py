"""Before and during a take in the field: the preflight, and warnings before a problem stops the take.

:func:`preflight` checks, before anything is recorded, that every camera opens and delivers a
frame (and at what size and rate), that the trigger controller answers, that the rig's stored
calibrations pass the rig check, and that the disk holds the planned sets. :func:`live_warnings`
looks at a running take's figures and says what is about to go wrong (disk filling, a camera
slowing down or dropping frames, skew near the limit, a camera lost).
"""

from __future__ import annotations

import math
import shutil
from dataclasses import dataclass, field
from pathlib import Path
from typing import Mapping, Sequence

from panocal.capture.base import CaptureError, Driver, TriggerController, monotonic_ns
from panocal.errors import PanocalError
from panocal.rigs.check import check_rig_files

__all__ = ["Check", "PreflightReport", "preflight", "live_warnings", "DISK_MARGIN"]

#: fraction of the planned bytes kept free on top of them
DISK_MARGIN = 0.10


@dataclass(frozen=True)
class Check:
    """One preflight item: ``level`` is "ok", "warn" or "fail"."""

    item: str
    level: str
    message: str


@dataclass
class PreflightReport:
    """The preflight's checks, and what it measured."""

    checks: list[Check] = field(default_factory=list)
    bytes_per_set: int = 0
    planned_sets: int | None = None
    free_bytes: int = 0
    rates_hz: dict[str, float] = field(default_factory=dict)

    @property
    def ok(self) -> bool:
        return not any(c.level == "fail" for c in self.checks)

    def add(self, item: str, level: str, message: str) -> None:
        self.checks.append(Check(item, level, message))

    def failures(self) -> list[Check]:
        return [c for c in self.checks if c.level == "fail"]


def _probe(driver: Driver, frames: int, timeout_s: float) -> tuple[tuple, float, int]:
    """Open (if needed) and grab ``frames`` frames: (shape, rate Hz, bytes per frame)."""
    if not driver.is_open:
        driver.open()
    t0 = monotonic_ns()
    shape, nbytes = (), 0
    for _ in range(frames):
        f = driver.grab(timeout_s)
        shape, nbytes = f.shape, int(f.image.nbytes)
    dt = (monotonic_ns() - t0) / 1e9
    return shape, (frames / dt if dt > 0 and frames > 1 else float("nan")), nbytes


def preflight(drivers: Mapping[str, Driver], out_dir: str | Path, *, trigger: TriggerController | None = None,
              layout=None, calibrations: Sequence[str | Path] = (), planned_sets: int | None = None,
              expected_fps: float | None = None, frames: int = 3, timeout_s: float = 3.0) -> PreflightReport:
    """Check a rig before a take. Drivers are left open (the take uses them next).

    Parameters
    ----------
    drivers : camera name -> driver.
    out_dir : where the session will be written (its file system's free space is checked).
    trigger : the trigger controller, if the take is hardware-triggered.
    layout : the rig layout; with ``calibrations`` the rig check runs.
    calibrations : calibration files of the rig's cameras (with their rig poses).
    planned_sets : sets the take will record (None: unknown; the disk is then only reported).
    expected_fps : the rate the cameras should run at, Hz (a camera below 80 % of it is a warning).
    frames : frames to grab from every camera (0: only open them, e.g. tethered RAW cameras
        whose frames come when their shutter is pressed).
    timeout_s : how long to wait for each frame, s.
    """
    rep = PreflightReport(planned_sets=planned_sets)
    for name, d in drivers.items():
        try:
            shape, rate, nbytes = _probe(d, frames if trigger is None else 0, timeout_s)
        except CaptureError as exc:
            rep.add(f"camera {name}", "fail", str(exc))
            continue
        if trigger is not None or not frames:
            why = "with the trigger" if trigger is not None else "when the camera writes them"
            rep.add(f"camera {name}", "ok", f"opened (frames come {why})")
            continue
        rep.rates_hz[name] = rate
        rep.bytes_per_set += nbytes
        msg = f"{'x'.join(map(str, shape[1::-1]))}{'x' + str(shape[2]) if len(shape) > 2 else ''} at {rate:.1f} Hz"
        slow = expected_fps is not None and math.isfinite(rate) and rate < 0.8 * expected_fps
        rep.add(f"camera {name}", "warn" if slow else "ok", msg + (f" (expected {expected_fps:g} Hz)" if slow else ""))
    if trigger is not None:
        try:
            trigger.open()
            fw = trigger.firmware_version()
            status = trigger.status()
            rep.add("trigger", "ok", f"{getattr(trigger, 'name', 'trigger')}: {fw}, {status.pulses} pulses so far")
            # one pulse, to see every camera answer it (in the mode the take will use)
            opened = {n: d for n, d in drivers.items() if d.is_open}
            for d in opened.values():
                d.set_trigger_mode("external")
            trigger.fire()
            for name, d in opened.items():
                try:
                    f = d.grab(timeout_s)
                    rep.bytes_per_set += int(f.image.nbytes)
                except CaptureError as exc:
                    rep.add(f"camera {name}", "fail", f"no frame for a trigger pulse ({exc})")
        except CaptureError as exc:
            rep.add("trigger", "fail", str(exc))
    if layout is not None and calibrations:
        try:
            chk = check_rig_files(layout, list(calibrations), accept_derotation=True)
            bad = [c for c in chk.cameras if c.status not in ("ok", "tilted")]
            if chk.ok:
                rep.add("rig check", "ok", f"{len(chk.cameras)} cameras within the layout's tolerances")
            else:
                rep.add("rig check", "fail", "; ".join(f"{c.name}: {c.status}" for c in bad) or "failed")
        except PanocalError as exc:
            rep.add("rig check", "fail", str(exc))
    elif layout is not None:
        rep.add("rig check", "warn", "no calibrations given: the rig is not checked")
    out = Path(out_dir)
    probe_dir = out if out.exists() else next((p for p in out.parents if p.exists()), Path("."))
    rep.free_bytes = shutil.disk_usage(probe_dir).free
    if planned_sets and rep.bytes_per_set:
        need = int(planned_sets * rep.bytes_per_set * (1 + DISK_MARGIN))
        lvl = "ok" if need <= rep.free_bytes else "fail"
        rep.add("disk", lvl, f"{planned_sets} sets need {need / 1e9:,.2f} GB; {rep.free_bytes / 1e9:,.2f} GB free")
    else:
        sets = rep.free_bytes // rep.bytes_per_set if rep.bytes_per_set else 0
        rep.add("disk", "ok", f"{rep.free_bytes / 1e9:,.2f} GB free" + (f" (about {sets:,} sets)" if sets else ""))
    return rep


def live_warnings(stats, *, free_bytes: int, bytes_per_set: float, expected_fps: float | None,
                  max_skew_ns: int, warn_minutes: float = 5.0) -> list[str]:
    """What is about to go wrong in a running take, one line each.

    Parameters
    ----------
    stats : the take's :class:`panocal.capture.rig.CaptureStats`.
    free_bytes : free space left on the session's disk, bytes.
    bytes_per_set : what a set takes on disk, bytes.
    expected_fps : the rate the sets should come at, Hz.
    max_skew_ns : the take's skew limit, ns.
    warn_minutes : warn when the disk fills within this many minutes at the current rate.
    """
    out = []
    rate = stats.rate_hz
    if bytes_per_set > 0:
        sets_left = free_bytes / bytes_per_set
        if rate > 0 and sets_left / rate < warn_minutes * 60:
            out.append(f"disk: {free_bytes / 1e9:.2f} GB left, full in {sets_left / rate / 60:.1f} min at {rate:.1f} sets/s")
        elif sets_left < 10:
            out.append(f"disk: room for {int(sets_left)} more sets only")
    for name, c in stats.cameras.items():
        if c.gone:
            out.append(f"camera {name}: gone ({c.last_error})")
        elif c.lost:
            out.append(f"camera {name}: lost, reconnecting")
        else:
            r = c.rate_hz(stats.started_ns)
            if expected_fps and stats.sets >= 5 and r < 0.8 * expected_fps:
                out.append(f"camera {name}: {r:.1f} Hz, below 80 % of {expected_fps:g} Hz")
            if c.dropped:
                out.append(f"camera {name}: {c.dropped} frames dropped")
            if max_skew_ns and c.last_offset_ns > 0.8 * max_skew_ns / 2:
                out.append(f"camera {name}: {c.last_offset_ns / 1e6:.2f} ms off the set time, near the skew limit")
    if stats.sets >= 5 and stats.incomplete > 0.1 * stats.sets:
        out.append(f"{stats.incomplete} of {stats.sets} sets incomplete")
    return out

