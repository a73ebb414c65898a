"""Capture synchronised sets from a rig into a recorded session.

    panocal capture --rig vertical-square --driver synthetic --sets 20 -o take1
    panocal capture --rig vertical-square --driver synthetic --motion loop --sets 30 --size 384 -o walk1
    panocal capture --rig box --driver oak --device a=18443010C1B5F5F500 ... --trigger /dev/ttyACM0 --duration 60 -o take2
    panocal capture --rig vertical-square --driver uvc --device a=/dev/video0 ... --sets 100 -o take3
    panocal capture --rig vertical-square --driver raw --device a=/mnt/cam_a ... -o take4

Every camera of the rig layout needs a device (``--device NAME=ID``; not for the synthetic driver):
an OAK device id, a UVC index or /dev/video path, or the folder a tethered RAW camera writes into.
With ``--trigger PORT`` the sets are hardware-triggered through the serial trigger controller
(``--trigger fake`` starts a pseudo-terminal fake wired to synthetic cameras); otherwise frames are
grouped by timestamp within ``--max-skew-ms``. With ``--motion loop|corridor`` the synthetic rig
walks a path of ``--sets`` poses (:mod:`panocal.synth.motion`), one simulated trigger pulse per set,
and the session's metadata records every set's true pose (``ground_truth.T_world_rig``).

A status line shows sets, rate, drops, incomplete sets, skew and disk left. Ctrl-C stops cleanly:
the session is closed with what was captured. A camera that is lost and does not come back ends
the take (status device-lost); a full disk ends it (status disk-full); either way every set
written before is intact. ``panocal session info|verify`` reads the result.
"""

from __future__ import annotations

import argparse
import shutil
import signal
import threading
import time
from collections.abc import Callable
from pathlib import Path

from rich.live import Live
from rich.markup import escape
from rich.text import Text

from panocal.errors import PanocalError
from panocal.progress import line_interval_s
from panocal.terminal import Console  # emoji codes off: paths print verbatim

STATUS_EVERY_S = 0.25
#: RAW stills carry their capture time in whole seconds: frames of one shot may differ by one
RAW_SKEW_MS = 1500.0


def add_arguments(p: argparse.ArgumentParser) -> None:
    p.add_argument("--rig", required=True, metavar="LAYOUT", help="rig layout file or built-in name (panocal rig layouts)")
    p.add_argument("--driver", required=True, choices=("synthetic", "oak", "uvc", "raw"))
    p.add_argument("--device", action="append", default=[], metavar="NAME=ID",
                   help="the device of camera NAME (repeat per camera)")
    p.add_argument("--trigger", metavar="PORT", help="serial trigger controller port ('fake': a simulated one)")
    stop = p.add_mutually_exclusive_group()
    stop.add_argument("--sets", type=int, help="stop after N sets")
    stop.add_argument("--duration", type=float, metavar="S", help="stop after S seconds")
    p.add_argument("-o", "--output", "--out", required=True, type=Path, metavar="SESSION", help="session folder to create")
    p.add_argument("--calib", nargs="*", default=[], type=Path, metavar="CALIB",
                   help="calibration files to store in the session (matched to cameras by their 'camera' name)")
    p.add_argument("--compression", choices=("none", "zstd", "lz4"), default="none")
    p.add_argument("--fps", type=float, default=10.0, help="frame rate (free-running cameras; trigger period)")
    p.add_argument("--max-skew-ms", type=float, help="largest timestamp spread within a set (default 5 ms; "
                                                      "1500 ms for RAW stills, whose capture times are whole seconds)")
    p.add_argument("--exposure-us", type=int, help="manual exposure, microseconds")
    p.add_argument("--gain", type=float, help="manual gain (ISO on OAK)")
    p.add_argument("--focus", type=int, help="manual focus (lens position)")
    p.add_argument("--size", type=int, default=640, help="synthetic driver: image size, px")
    p.add_argument("--seed", type=int, default=0, help="synthetic driver: scene seed")
    p.add_argument("--motion", choices=("loop", "corridor"),
                   help="synthetic driver: the rig walks (a loop through the room, or out and back along a "
                        "corridor), one set per pose of a --sets long path; the session records every set's "
                        "true pose")
    p.add_argument("--force", action="store_true", help="record even if the preflight fails")
    p.add_argument("--preflight-only", action="store_true", help="run the preflight and stop")


def make_drivers(layout, args, console: Console | None = None, motion=None):
    """The rig's drivers for ``args.driver``: camera name -> Driver (``motion``: the moving world of
    ``--motion``, whose sets the synthetic cameras render one by one)."""
    from panocal.capture.devices import make_drivers as real_drivers, parse_devices

    if args.driver != "synthetic":
        return real_drivers(args.driver, parse_devices(args.device, layout.names, driver=args.driver))
    from panocal.capture.synthetic import synthetic_rig

    parse_devices(args.device, layout.names, driver=args.driver, required=False)  # the cameras need none
    if motion is not None:
        return synthetic_rig(layout, seed=args.seed, fps=args.fps, motion=motion)[0]
    if console is not None:
        console.print(f"rendering the synthetic scene for {len(layout)} cameras at {args.size} px ...")
    drivers, _ = synthetic_rig(layout, size=args.size, seed=args.seed, fps=args.fps)
    return drivers


#: most sets a --motion path may have
MAX_MOTION_SETS = 100_000


def _moving_world(layout, args, console: Console):
    """The moving world of ``--motion`` (checked against the other arguments first), or None."""
    if args.motion is None:
        return None
    if args.driver != "synthetic":
        raise PanocalError(f"--motion: only the synthetic driver moves through a synthetic scene, not --driver "
                           f"{args.driver}")
    if args.trigger is not None:
        raise PanocalError("--motion: a moving synthetic rig is triggered by its own simulated trigger; drop --trigger")
    if args.sets is None:
        raise PanocalError("--motion: give the path's length in sets with --sets N (not --duration)")
    if not 2 <= args.sets <= MAX_MOTION_SETS:
        raise PanocalError(f"--sets: a --motion path has 2 to {MAX_MOTION_SETS} sets, got {args.sets}")
    if not 32 <= args.size <= 4096:
        raise PanocalError(f"--size: the synthetic images are 32 to 4096 px, got {args.size}")
    from panocal.synth.motion import make_moving_world  # the synthetic world on demand

    console.print(f"planning a {args.motion} path of {args.sets} sets; each set is rendered at its pose "
                  f"({len(layout)} cameras at {args.size} px)")
    return make_moving_world(args.motion, n_sets=args.sets, size=(args.size, args.size), seed=args.seed,
                             layout=layout)


def _calibrations(paths, layout) -> dict[str, Path]:
    from panocal.io.calibfile import load_calibrations_by_camera

    return {n: p for n, (p, _) in load_calibrations_by_camera(paths, layout.names, "the rig").items()}


class _Trigger:
    """The trigger for ``--trigger``: a serial controller, or a fake one wired to synthetic cameras."""

    def __init__(self, port: str | None, drivers):
        self.fake = None
        self.trigger = None
        if port is None:
            return
        from panocal.capture.trigger import SerialTrigger

        if port == "fake":
            from panocal.capture.fake_trigger import FakeTriggerController

            self.fake = FakeTriggerController()
            for d in drivers.values():
                if hasattr(d, "pulse"):
                    self.fake.on_pulse(d.pulse)
            port = self.fake.port
        self.trigger = SerialTrigger(port, name=f"trigger {port}" if self.fake is None else "trigger (fake)")

    def close(self) -> None:
        """Close the controller (safe twice) and stop the fake."""
        if self.trigger is not None:
            self.trigger.close()
        if self.fake is not None:
            self.fake.close()


def live_view(rig, writer, free_bytes: int, events: list[str], warnings: list[str]):
    """The live view: a row per camera (rate, frames, drops, offset from the set time, state), the
    take's totals (sets, rate, incomplete sets, skew, written, disk left), warnings and the last event."""
    from rich.console import Group
    from rich.table import Table

    st = rig.stats
    table = Table(box=None, pad_edge=False, header_style="bold")
    for col in ("camera", "rate Hz", "frames", "drops", "unmatched", "offset ms", "state"):
        table.add_column(col, justify="left" if col in ("camera", "state") else "right")
    for name, c in st.cameras.items():
        state = "[red]gone[/]" if c.gone else "[yellow]lost[/]" if c.lost else "[green]ok[/]"
        table.add_row(name, f"{c.rate_hz(st.started_ns):.1f}", str(c.frames), str(c.dropped), str(c.unmatched),
                      f"{c.last_offset_ns / 1e6:.2f}", state)
    t = Text()
    t.append(f"sets {st.sets}", style="bold")
    t.append(f"  {st.rate_hz:5.2f}/s  incomplete {st.incomplete}  drops {st.dropped}  "
             f"max skew {st.max_skew_ns / 1e6:.2f} ms  written {writer.bytes_written / 1e6:,.0f} MB  "
             f"disk left {free_bytes / 1e9:,.1f} GB")
    parts = [table, t]
    parts += [Text(f"warning: {w}", style="yellow") for w in warnings]
    if events:
        parts.append(Text(events[-1], style="dim"))
    return Group(*parts)


def status_line(rig, writer, free_bytes: int, warnings: list[str]) -> str:
    """The live view as one plain line, for a console that is not a terminal (a log, ``| tee``):
    the take's totals, each camera's frames and drops, and the warnings."""
    st = rig.stats
    cams = ", ".join(f"{n} {c.frames} frames {c.dropped} drops" + (" GONE" if c.gone else " lost" if c.lost else "")
                     for n, c in st.cameras.items())
    line = (f"capture: sets {st.sets} ({st.rate_hz:.2f}/s), incomplete {st.incomplete}, max skew "
            f"{st.max_skew_ns / 1e6:.2f} ms, written {writer.bytes_written / 1e6:,.0f} MB, disk left "
            f"{free_bytes / 1e9:,.1f} GB; {cams}")
    return line + "".join(f"; warning: {w}" for w in warnings)


class _PlainStatus:
    """:class:`rich.live.Live`'s ``update`` for a console that is not a terminal: a plain status line
    every :func:`panocal.progress.line_interval_s` seconds and one at the end (Live itself shows
    nothing there until the take is over)."""

    def __init__(self, console: Console, line: Callable[[], str]):
        self.console, self.line, self.every_s = console, line, line_interval_s()
        self._last = time.monotonic()

    def __enter__(self) -> "_PlainStatus":
        return self

    def update(self, _renderable=None) -> None:
        if time.monotonic() - self._last >= self.every_s:
            self.console.print(self.line(), markup=False, highlight=False, soft_wrap=True)
            self._last = time.monotonic()

    def __exit__(self, *exc) -> None:
        self.console.print(self.line(), markup=False, highlight=False, soft_wrap=True)


def print_preflight(console: Console, rep) -> None:
    from rich.table import Table

    table = Table(title="preflight", box=None, header_style="bold")
    table.add_column("item")
    table.add_column("")
    table.add_column("")
    colour = {"ok": "green", "warn": "yellow", "fail": "red"}
    for c in rep.checks:
        table.add_row(escape(c.item), f"[{colour[c.level]}]{c.level}[/]", escape(c.message))
    console.print(table)


def run(args: argparse.Namespace) -> int:
    from panocal.rigs.layout import load_layout

    console = Console(stderr=True)
    if args.max_skew_ms is None:
        args.max_skew_ms = RAW_SKEW_MS if args.driver == "raw" else 5.0
    layout = load_layout(args.rig)
    calibrations = _calibrations(args.calib, layout)
    if args.output.exists() and any(args.output.iterdir()) and not args.preflight_only:
        raise PanocalError(f"{args.output}: exists and is not empty; choose a new session folder")
    motion = _moving_world(layout, args, console)
    calib_dir = None
    if motion is not None and not calibrations:  # the synthetic cameras' exact calibrations: a take to map
        import tempfile

        from panocal.capture.synthetic import exact_calibrations

        calib_dir = tempfile.TemporaryDirectory(prefix="panocal-motion-calib-")
        calibrations = exact_calibrations(motion.rig, layout.name, args.size, calib_dir.name,
                                          source="panocal capture --motion (exact)")
    try:
        return _take(args, console, layout, calibrations, motion)
    finally:
        if calib_dir is not None:
            calib_dir.cleanup()


def _take(args: argparse.Namespace, console: Console, layout, calibrations: dict, motion) -> int:
    """The take of :func:`run` once its arguments are checked."""
    from panocal.capture.base import CameraSettings
    from panocal.capture.preflight import live_warnings, preflight
    from panocal.capture.rig import RigCapture
    from panocal.session import DiskFullError, SessionWriter

    # tests fake the drivers by replacing make_drivers(layout, args, console): motion only when there is one
    drivers = make_drivers(layout, args, console) if motion is None else make_drivers(layout, args, console, motion)
    trig = _Trigger(args.trigger, drivers)
    if motion is not None:  # one pulse per set, so set k is the frame of pose k of every camera
        from panocal.capture.synthetic import SyntheticTrigger

        trig.trigger = SyntheticTrigger(drivers)
    settings = CameraSettings(exposure_us=args.exposure_us, gain=args.gain, focus=args.focus)
    planned = args.sets if args.sets is not None else (int(args.duration * args.fps) if args.duration else 10)

    def release() -> None:
        for d in drivers.values():
            d.close()
        trig.close()

    try:
        # a moving rig's preflight takes no frame: frame k of every camera is set k's pose
        rep = preflight(drivers, args.output, trigger=trig.trigger if motion is None else None, layout=layout,
                        calibrations=list(calibrations.values()), planned_sets=planned,
                        expected_fps=None if args.trigger else args.fps,
                        frames=0 if args.driver == "raw" or motion is not None else 3)
        if settings != CameraSettings():
            for d in drivers.values():
                d.configure(settings)
    except BaseException:
        release()
        raise
    print_preflight(console, rep)
    if args.preflight_only or (not rep.ok and not args.force):
        release()
        if not rep.ok and not args.preflight_only:
            first = rep.failures()[0]
            raise PanocalError(f"preflight failed: {first.item}: {first.message} (--force records anyway)")
        return 0 if rep.ok else 1
    events: list[str] = []
    writer = SessionWriter(args.output, cameras=layout.names, rig_layout=args.rig,
                           calibrations=calibrations, compression=args.compression,
                           metadata={"driver": args.driver, "rig": layout.name, "trigger": args.trigger or "",
                                     "fps": args.fps, "max_skew_ms": args.max_skew_ms,
                                     **({"seed": args.seed, "size": args.size} if args.driver == "synthetic" else {}),
                                     **({"motion": args.motion, "ground_truth": motion.ground_truth()}
                                        if motion is not None else {}),
                                     "preflight": [c.__dict__ for c in rep.checks]})
    status, reason = "complete", ""
    rig = RigCapture(drivers, trigger=trig.trigger, max_skew_ns=int(args.max_skew_ms * 1e6),
                     grab_timeout_s=max(1.0, 3.0 / args.fps), on_event=events.append, rate_hz=args.fps)
    stop = threading.Event()
    old = signal.signal(signal.SIGTERM, lambda *a: stop.set())
    warned: list[str] = []
    bytes_per_set = float(rep.bytes_per_set)

    def view():
        free = shutil.disk_usage(args.output).free
        per_set = writer.bytes_written / writer.sets_written if writer.sets_written else bytes_per_set
        w = live_warnings(rig.stats, free_bytes=free, bytes_per_set=per_set,
                          expected_fps=args.fps, max_skew_ns=int(args.max_skew_ms * 1e6))
        for line in w:
            if line.split(":")[0] not in {x.split(":")[0] for x in warned}:
                warned.append(line)
        return live_view(rig, writer, free, events, w)

    try:
        rig.start()
        n = args.sets if args.sets is not None else (None if args.duration is not None else 10)
        shown_live = (Live(view(), console=console, refresh_per_second=4, transient=True) if console.is_terminal
                      else _PlainStatus(console, lambda: status_line(rig, writer, shutil.disk_usage(args.output).free,
                                                                     warned)))
        with shown_live as live:
            last = 0.0
            for s in rig.sets(n=n, duration_s=args.duration):
                if motion is not None and any(f.sequence != s.index for f in s.frames.values()):
                    raise PanocalError(f"--motion: set {s.index} holds frames of other poses (sequences "
                                       f"{sorted(f.sequence for f in s.frames.values())}); its recorded truth "
                                       f"would be wrong, so the take stops here")
                writer.write_set(s)
                if time.monotonic() - last > STATUS_EVERY_S:
                    live.update(view())
                    last = time.monotonic()
                if stop.is_set():
                    status, reason = "interrupted", "SIGTERM"
                    break
            live.update(view())
        if rig.stop_reason == "device-lost":
            gone = [n for n, c in rig.stats.cameras.items() if c.gone]
            status, reason = "device-lost", "; ".join(rig.stats.cameras[n].last_error for n in gone)
    except KeyboardInterrupt:
        status, reason = "interrupted", "Ctrl-C"
    except DiskFullError as exc:
        status, reason = "disk-full", str(exc)
    except BaseException as exc:
        status, reason = "failed", str(exc)
        raise
    finally:
        signal.signal(signal.SIGTERM, old)
        rig.close()
        trig.close()
        writer.close(status=status, reason=reason)
        _summary(console, rig, writer, status, reason, warned)
    return 0 if status in ("complete", "interrupted") else 1


def _summary(console: Console, rig, writer, status: str, reason: str, warned: list[str] = ()) -> None:
    from rich.table import Table

    st = rig.stats
    table = Table(title="take summary", box=None, header_style="bold")
    for col in ("camera", "frames", "drops", "unmatched", "reconnects", "max offset ms", "state"):
        table.add_column(col, justify="left" if col in ("camera", "state") else "right")
    for name, c in st.cameras.items():
        table.add_row(escape(name), str(c.frames), str(c.dropped), str(c.unmatched), str(c.reconnects),
                      f"{c.max_offset_ns / 1e6:.2f}", "gone" if c.gone else "ok")
    console.print(table)
    for w in warned:
        console.print(f"warning during the take: {escape(str(w))}", style="yellow")
    console.print(f"session {escape(str(writer.path))}: {status}; {writer.sets_written} sets ({st.incomplete} "
                  f"incomplete), {st.dropped} dropped frames, max skew {st.max_skew_ns / 1e6:.2f} ms, "
                  f"{writer.bytes_written / 1e6:,.1f} MB"
                  + (f" ({escape(str(reason))})" if reason and status != "complete" else ""))
    if status == "device-lost":
        console.print(f"panocal: {escape(str(reason))}", style="red")
