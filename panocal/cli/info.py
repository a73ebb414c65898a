"""Show what a calibration file holds: the model, its parameters with units, and derived values.

    panocal info CALIB.json [CALIB.json ...] [--json]

Lengths are printed in metres for an absolute calibration (a datasheet value fixed the size) and
as "relative (b = 1)" for a relative one (images alone fix only the mirror's shape; see the file's
``scale``). A rig calibration (``panocal rig calibrate``) also shows the camera's pose in the rig:
its centre (m), its rotation (rotation vector, degrees), the axis' tilt from the rig's +z, and the
1-sigma of each. ``--json`` prints the same as a JSON list, one object per file.
"""

from __future__ import annotations

import argparse
import json
import math

import numpy as np
from rich.table import Table

from panocal.io import load_calibration
from panocal.io.calibfile import RELATIVE_UNIT, Calibration, length_unit
from panocal.terminal import Console, shown


#: units of the values a model derives (written for convenience, not in its parameter declarations)
DERIVED_UNITS = {"e": "m"}

#: the ``--json`` field (and the table's section) of the unified-model parameters (xi, gamma) that every
#: catadioptric family converts to: the parameters, not the family of that name
UNIFIED = "unified"


def add_arguments(parser: argparse.ArgumentParser) -> None:
    parser.add_argument("calib", nargs="+", metavar="CALIB", help="calibration file(s)")
    parser.add_argument("--json", action="store_true", help="print JSON (a list, one object per file)")


def describe(path, calib: Calibration) -> dict:
    """What ``panocal info`` shows of one calibration, JSON-ready.

    Keys: ``file``, ``model``, ``camera_name``, ``image_size`` ([w, h] px or None), ``scale``
    (``"absolute"`` or ``"relative"``), ``length_unit`` (``"m"`` or ``"relative (b = 1)"``),
    ``parameters`` (list of ``section``, ``name``, ``value``, ``sigma``, ``unit``), ``unified``
    (``xi``, 1; ``gamma``, px), ``rms_px``, ``rig`` (None, or the pose: ``layout``, ``reference``,
    ``T_rig_cam`` (4, 4) mirror frame -> rig frame, m; ``position_m`` (3,); ``rotation_vector_deg``
    (3,); ``axis_tilt_deg``; ``sigma_position_mm`` (3,) and ``sigma_rotation_deg`` (3,) or None).
    """
    model = calib.model
    scale = calib.scale_kind
    d = model.to_dict()
    units = d["units"]
    params = []
    for section, values in d.items():
        if section in ("model", "units"):
            continue
        for name, value in values.items():
            if value is None:
                continue
            sigma = calib.sigma.get(name)
            params.append({"section": section, "name": name, "value": value,
                           "sigma": None if sigma is None or not math.isfinite(sigma) else sigma,
                           "unit": length_unit(units.get(name) or DERIVED_UNITS.get(name, ""), scale)})
    out = {"file": str(path), "model": model.name, "camera_name": calib.camera_name,
           "image_size": None if calib.image_size is None else list(calib.image_size), "scale": scale,
           "length_unit": RELATIVE_UNIT if scale == "relative" else "m", "parameters": params,
           UNIFIED: None, "rms_px": calib.rms_px, "rig": None}
    if hasattr(model, "to_unified"):
        xi, gamma = model.to_unified()
        out[UNIFIED] = {"xi": float(xi), "gamma": float(gamma)}
    if calib.T_rig_cam is not None:
        from scipy.spatial.transform import Rotation

        T = np.asarray(calib.T_rig_cam, dtype=float)
        z = T[:3, 2]
        rig = calib.rig or {}
        out["rig"] = {"layout": rig.get("layout"), "reference": rig.get("reference"), "T_rig_cam": T.tolist(),
                      "position_m": T[:3, 3].tolist(),
                      "rotation_vector_deg": Rotation.from_matrix(T[:3, :3]).as_rotvec(degrees=True).tolist(),
                      "axis_tilt_deg": math.degrees(math.atan2(float(np.hypot(z[0], z[1])), float(z[2]))),
                      "sigma_position_mm": rig.get("sigma_position_mm"),
                      "sigma_rotation_deg": rig.get("sigma_rotation_deg"),
                      "rms_px": rig.get("rms_px"), "n_sets": rig.get("n_sets")}
    return out


def run(args: argparse.Namespace) -> int:
    infos = [describe(path, load_calibration(path)) for path in args.calib]
    if args.json:
        print(json.dumps(infos, indent=2, allow_nan=False))
        return 0
    console = Console()
    for info in infos:
        _print(console, info)
    return 0


def _print(console: Console, info: dict) -> None:
    title = f"{info['file']}: {info['model']}" + (f" ({info['camera_name']})" if info["camera_name"] else "")
    console.print(shown(title), soft_wrap=True, highlight=False)  # a path is never wrapped or cut
    if info["scale"] == "relative":
        console.print(f"scale: {RELATIVE_UNIT}: no datasheet value was given, so the lengths (a, b, e, the rim "
                      "radius, the lens offsets) are in units of the mirror's b, not metres", soft_wrap=True,
                      highlight=False)
    else:
        console.print("scale: absolute: lengths in m", soft_wrap=True, highlight=False)
    table = Table()
    table.add_column("section")
    table.add_column("parameter")
    table.add_column("value", justify="right")
    table.add_column("1-sigma", justify="right")
    table.add_column("unit")
    for p in info["parameters"]:
        table.add_row(shown(p["section"]), shown(p["name"]), shown(_fmt(p["value"])),
                      "" if p["sigma"] is None else _fmt(p["sigma"]), shown(p["unit"]))
    if info[UNIFIED] is not None:
        table.add_row(UNIFIED, "xi", _fmt(info[UNIFIED]["xi"]), "", "1")
        table.add_row(UNIFIED, "gamma", _fmt(info[UNIFIED]["gamma"]), "", "px")
    if info["rms_px"] is not None:
        table.add_row("fit", "rms", _fmt(info["rms_px"]), "", "px")
    rig = info["rig"]
    if rig is not None:
        s_pos, s_rot = rig["sigma_position_mm"], rig["sigma_rotation_deg"]
        table.add_row("rig pose", "position", _fmt(rig["position_m"]),
                      "" if s_pos is None else _fmt([v / 1e3 for v in s_pos]), "m")
        table.add_row("rig pose", "rotation", _fmt(rig["rotation_vector_deg"]), "" if s_rot is None else _fmt(s_rot),
                      "degrees (rotation vector)")
        tilt_sd = "" if s_rot is None else _fmt(float(np.hypot(s_rot[0], s_rot[1])))
        table.add_row("rig pose", "axis tilt", _fmt(rig["axis_tilt_deg"]), tilt_sd, "degrees from the rig's +z")
        if rig.get("rms_px") is not None:
            table.add_row("rig pose", "rms", _fmt(rig["rms_px"]), "", "px")
    console.print(table)
    if rig is not None:
        where = ", ".join(f"{k} {shown(rig[k])}" for k in ("layout", "reference") if rig.get(k))
        console.print("rig pose: mirror frame -> rig frame" + (f" ({where})" if where else ""), soft_wrap=True,
                      highlight=False)


def _fmt(v) -> str:
    if isinstance(v, (list, tuple)):
        return ", ".join("n/a" if x is None else f"{x:.6g}" for x in v)
    if isinstance(v, str):
        return v
    return f"{v:.6g}"
