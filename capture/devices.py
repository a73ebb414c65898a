"""The real drivers behind the CLI's ``--driver oak|uvc|raw --device NAME=ID`` (capture and wizard).

:func:`parse_devices` matches ``--device`` items to a rig's cameras; :func:`make_drivers` builds
one driver per camera (not opened): an OAK device id, a UVC index or /dev/video path, or the
folder a tethered RAW camera writes into.
"""

from __future__ import annotations

from collections.abc import Mapping, Sequence

from panocal.errors import PanocalError

__all__ = ["REAL_DRIVERS", "parse_devices", "make_drivers"]

REAL_DRIVERS = ("oak", "uvc", "raw")


def parse_devices(items: Sequence[str], names: Sequence[str], *, driver: str, bare: bool = False,
                  required: bool = True) -> dict[str, str]:
    """Camera name -> device from ``NAME=ID`` items; with ``required``, every camera needs one.
    With ``bare``, an item without ``NAME=`` is the device of the first camera (one-camera rigs)."""
    out = {}
    for item in items:
        name, sep, dev = item.partition("=")
        if not sep and bare:
            name, dev = names[0], item
        if not sep and not bare or not name or not dev:
            raise PanocalError(f"--device {item!r}: expected {'[NAME=]' if bare else 'NAME='}ID")
        if name not in names:
            raise PanocalError(f"--device {item!r}: the rig has no camera {name!r} (cameras: {', '.join(names)})")
        out[name] = dev
    missing = [n for n in names if n not in out]
    if missing and required:
        raise PanocalError(f"--driver {driver}: no --device for camera(s) {', '.join(missing)}")
    return out


def make_drivers(driver: str, devices: Mapping[str, str]) -> dict:
    """Camera name -> a (closed) driver of kind ``driver`` on each camera's device."""
    if driver == "oak":
        from panocal.capture.oak import OAKDriver  # optional: depthai, only for OAK cameras

        return {n: OAKDriver(d, name=n) for n, d in devices.items()}
    if driver == "uvc":
        from panocal.capture.uvc import UVCDriver  # heavy: OpenCV's capture, only for UVC cameras

        return {n: UVCDriver(d, name=n) for n, d in devices.items()}
    if driver == "raw":
        from panocal.capture.raw import RawDriver  # optional: rawpy, only for raw cameras

        return {n: RawDriver.watch(d, name=n) for n, d in devices.items()}
    raise PanocalError(f"--driver {driver!r}: unknown (drivers: {', '.join(REAL_DRIVERS)})")
