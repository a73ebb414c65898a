"""Capture synchronised sets from a rig into a recorded session.

    panocal capture --rig vertical-square --driver synthetic --sets 20 -o take1
    panocal capture --rig box --driver oak --device a=18443010C1B5F5F500 ... --trigger /dev/ttyACM0 --duration 60 -o take2
    panocal capture --rig vertical-square --driver uvc --device a=/dev/video0 ... --sets 100 -o take3
    panocal capture --rig vertical-square --driver raw --device a=/mnt/cam_a ... -o take4

Every camera of the rig layout needs a device (``--device NAME=ID``; not for the synthetic driver):
an OAK device id, a UVC index or /dev/video path, or the folder a tethered RAW camera writes into.
With ``--trigger PORT`` the sets are hardware-triggered through the serial trigger controller
(``--trigger fake`` starts a pseudo-terminal fake wired to synthetic cameras); otherwise frames are
grouped by timestamp within ``--max-skew-ms``.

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
from pathlib import Path

from rich.console import Console
from rich.live import Live
from rich.text import Text

from panocal.errors import PanocalError

STATUS_EVERY_S = 0.25


def add_arguments(p: argparse.ArgumentParser) -> None:
    p.add_argument("--rig", required=True, metavar="LAYOUT", help="rig layout file or built-in name (panocal rig layouts)")
    p.add_argument("--driver", required=True, choices=("synthetic", "oak", "uvc", "raw"))
    p.add_argument("--device", action="append", default=[], metavar="NAME=ID",
                   help="the device of camera NAME (repeat per camera)")
    p.add_argument("--trigger", metavar="PORT", help="serial trigger controller port ('fake': a simulated one)")
    stop = p.add_mutually_exclusive_group()
    stop.add_argument("--sets", type=int, help="stop after N sets")
    stop.add_argument("--duration", type=float, metavar="S", help="stop after S seconds")
    p.add_argument("-o", "--output", required=True, type=Path, metavar="SESSION", help="session folder to create")
    p.add_argument("--calib", nargs="*", default=[], type=Path, metavar="CALIB",
                   help="calibration files to store in the session (matched to cameras by their 'camera' name)")
    p.add_argument("--compression", choices=("none", "zstd", "lz4"), default="none")
    p.add_argument("--fps", type=float, default=10.0, help="frame rate (free-running cameras; trigger period)")
    p.add_argument("--max-skew-ms", type=float, default=5.0, help="largest timestamp spread within a set")
    p.add_argument("--exposure-us", type=int, help="manual exposure, microseconds")
    p.add_argument("--gain", type=float, help="manual gain (ISO on OAK)")
    p.add_argument("--focus", type=int, help="manual focus (lens position)")
    p.add_argument("--size", type=int, default=640, help="synthetic driver: image size, px")
    p.add_argument("--seed", type=int, default=0, help="synthetic driver: scene seed")


def _devices(layout, args) -> dict[str, str]:
    devices = {}
    for item in args.device:
        name, sep, dev = item.partition("=")
        if not sep or not name or not dev:
            raise PanocalError(f"--device {item!r}: expected NAME=ID")
        if name not in layout.names:
            raise PanocalError(f"--device {item!r}: the rig has no camera {name!r} (cameras: {', '.join(layout.names)})")
        devices[name] = dev
    missing = [n for n in layout.names if n not in devices]
    if missing and args.driver != "synthetic":
        raise PanocalError(f"--driver {args.driver}: no --device for camera(s) {', '.join(missing)}")
    return devices


def make_drivers(layout, args, console: Console | None = None):
    """The rig's drivers for ``args.driver``: camera name -> Driver."""
    devices = _devices(layout, args)
    if args.driver == "synthetic":
        from panocal.capture.synthetic import synthetic_rig

        if console is not None:
            console.print(f"rendering the synthetic scene for {len(layout)} cameras at {args.size} px ...")
        drivers, _ = synthetic_rig(layout, size=args.size, seed=args.seed, fps=args.fps)
        return drivers
    if args.driver == "oak":
        from panocal.capture.oak import OAKDriver

        return {n: OAKDriver(devices[n], name=n) for n in layout.names}
    if args.driver == "uvc":
        from panocal.capture.uvc import UVCDriver

        return {n: UVCDriver(devices[n], name=n) for n in layout.names}
    from panocal.capture.raw import RawDriver

    return {n: RawDriver.watch(devices[n], name=n) for n in layout.names}


def _calibrations(paths, layout) -> dict[str, Path]:
    from panocal.io.calibfile import load_calibration

    out = {}
    for p in paths:
        cal = load_calibration(p)
        name = cal.camera_name or p.stem
        if name not in layout.names:
            raise PanocalError(f"{p}: camera {name!r} is not in the rig (cameras: {', '.join(layout.names)})")
        out[name] = p
    return out


class _Trigger:
    """The trigger for ``--trigger``: a serial controller, or a fake one wired to synthetic cameras."""

    def __init__(self, port: str | None, drivers, fps: float):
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
        if self.fake is not None:
            self.fake.close()


def status_line(stats, writer, out_dir: Path, events: list[str]) -> Text:
    """The live status: sets, rate, drops, incomplete sets, skew, written, disk left, last event."""
    free = shutil.disk_usage(out_dir).free
    t = Text()
    t.append(f"sets {stats.sets}", style="bold")
    t.append(f"  {stats.rate_hz:5.2f}/s  drops {stats.dropped}  incomplete {stats.incomplete}  "
             f"max skew {stats.max_skew_ns / 1e6:.2f} ms  written {writer.bytes_written / 1e6:,.0f} MB  "
             f"disk left {free / 1e9:,.1f} GB")
    lost = [n for n, c in stats.cameras.items() if c.lost or c.gone]
    if lost:
        t.append(f"  lost: {', '.join(lost)}", style="bold red")
    if events:
        t.append(f"\n{events[-1]}", style="yellow")
    return t


def run(args: argparse.Namespace) -> int:
    from panocal.capture.rig import RigCapture
    from panocal.capture.base import CameraSettings
    from panocal.capture.session import DiskFullError, SessionWriter
    from panocal.rigs.layout import load_layout

    console = Console(stderr=True)
    layout = load_layout(args.rig)
    calibrations = _calibrations(args.calib, layout)
    drivers = make_drivers(layout, args, console)
    trig = _Trigger(args.trigger, drivers, args.fps)
    settings = CameraSettings(exposure_us=args.exposure_us, gain=args.gain, focus=args.focus)
    events: list[str] = []
    writer = SessionWriter(args.output, cameras=layout.names, rig_layout=args.rig,
                           calibrations=calibrations, compression=args.compression,
                           metadata={"driver": args.driver, "rig": layout.name, "trigger": args.trigger or "",
                                     "fps": args.fps, "max_skew_ms": args.max_skew_ms})
    status, reason = "complete", ""
    rig = RigCapture(drivers, trigger=trig.trigger, max_skew_ns=int(args.max_skew_ms * 1e6),
                     grab_timeout_s=max(1.0, 3.0 / args.fps), on_event=events.append, rate_hz=args.fps)
    stop = threading.Event()
    old = signal.signal(signal.SIGTERM, lambda *a: stop.set())
    try:
        rig.start()
        if settings != CameraSettings():
            for d in drivers.values():
                d.configure(settings)
        n = args.sets if args.sets is not None else (None if args.duration is not None else 10)
        with Live(status_line(rig.stats, writer, args.output, events), console=console,
                  refresh_per_second=4, transient=True) as live:
            last = 0.0
            for s in rig.sets(n=n, duration_s=args.duration):
                writer.write_set(s)
                if time.monotonic() - last > STATUS_EVERY_S:
                    live.update(status_line(rig.stats, writer, args.output, events))
                    last = time.monotonic()
                if stop.is_set():
                    status, reason = "interrupted", "SIGTERM"
                    break
            live.update(status_line(rig.stats, writer, args.output, events))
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
        _summary(console, rig, writer, status, reason)
    return 0 if status in ("complete", "interrupted") else 1


def _summary(console: Console, rig, writer, status: str, reason: str) -> None:
    st = rig.stats
    console.print(f"session {writer.path}: {status}; {writer.sets_written} sets ({st.incomplete} incomplete), "
                  f"{st.dropped} dropped frames, max skew {st.max_skew_ns / 1e6:.2f} ms, "
                  f"{writer.bytes_written / 1e6:,.1f} MB" + (f" ({reason})" if reason and status != "complete" else ""))
    if status == "device-lost":
        console.print(f"panocal: {reason}", style="red")
