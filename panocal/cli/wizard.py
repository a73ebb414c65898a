"""Calibrate a camera or a rig through a local web page: live view, coverage, auto-capture, results.

    panocal wizard [--driver synthetic] [-o DIR] [--port 8765]
    panocal wizard --rig vertical-square [--driver synthetic] [-o DIR]
    panocal wizard --driver uvc --device 0 --board checkerboard:9x6:0.03 --mirror-b 0.0125 -o DIR
    panocal wizard --rig box --driver oak --device a=ID ... --board ... --mirror-b 0.0125 -o DIR

Open the printed URL in a browser (it is served on 127.0.0.1 unless --host says otherwise). The URL
carries this run's secret token (``/?token=...``): without it the page does not open and no request
changes anything, so other web pages in the same browser cannot drive the wizard. The page shows the camera's live view with the detected corners (green when the board is steady), the
coverage of the mirror image (rings x sectors around the principal point, and board tilt) and
where to put the board next. Auto-capture keeps a view when the board has been steady for
--steady-frames frames, adds coverage and is not a near duplicate of a kept view; "capture now"
keeps the current view, "delete last" drops the last one and each view of the list has its own
"delete". "Camera controls" sets the active camera's exposure (µs), gain and focus through its driver
(as ``panocal capture`` does; the driver refuses values out of its range). Calibrate is enabled once coverage
suffices (the page lists what is missing); the page then shows the parameters with their 1-sigma
uncertainties and the report's plots, and "save" writes DIR/<camera>.json.

With --rig, each camera of the layout is calibrated in turn; after each camera is saved, the rig
calibration and the rig check run on the kept sets (every camera's image of each kept moment)
and their tables and a plot of the rig appear on the page. Auto-capture, once on, goes on for each
next camera after a save. The rig's calibration files, with each camera's pose in the rig, are
DIR/rig/<camera>.json (what ``panocal rig check`` and the reconstruction want); the wizard lists
them when it stops (DIR/<camera>.json are the single-camera calibrations).

The synthetic driver (the default) shows a rendered checkerboard that a synthetic person holds
still, moves, and holds still again around the mirror, so the wizard runs anywhere. The other
drivers are those of ``panocal capture``; they need --device and, with --rig, a datasheet size of
the mirror (--mirror-b, ...) for the rig steps, which work in metres.
"""

from __future__ import annotations

import argparse
import time
from pathlib import Path

from rich.markup import escape

from panocal.errors import PanocalError
from panocal.terminal import Console  # emoji codes off: paths print verbatim


def add_arguments(parser: argparse.ArgumentParser) -> None:
    parser.add_argument("--driver", default="synthetic", choices=("synthetic", "uvc", "oak", "raw"),
                        help="camera driver (default: synthetic)")
    parser.add_argument("--device", action="append", default=[], metavar="[NAME=]ID",
                        help="the device of a camera: an OAK id, a UVC index or /dev/video path, a RAW folder "
                             "(NAME= for each camera of a rig)")
    parser.add_argument("--rig", metavar="LAYOUT", help="calibrate a rig: layout file or built-in name")
    parser.add_argument("--board", default="checkerboard:7x5:0.05",
                        help="checkerboard:COLSxROWS:SQUARE_M or charuco:COLSxROWS:SQUARE_M:MARKER_M[:DICT] "
                             "(default: the synthetic board, checkerboard:7x5:0.05)")
    parser.add_argument("-o", "--out", "--output", default="panocal-wizard", metavar="DIR",
                        help="folder for the kept views, the report and the calibrations (default: ./panocal-wizard)")
    parser.add_argument("--camera-name", default="cam", help="name of a single camera (default: cam)")
    parser.add_argument("--host", default="127.0.0.1", help="address to serve on (default: 127.0.0.1, this machine)")
    parser.add_argument("--port", type=int, default=8765, help="port (default 8765; 0: any free port)")
    parser.add_argument("--open", action="store_true", help="open the page in the default browser")
    parser.add_argument("--auto", action="store_true", help="start with auto-capture on")
    parser.add_argument("--fps", type=float, default=10.0, help="frame rate, Hz (default 10)")
    s = parser.add_argument_group("synthetic driver")
    s.add_argument("--size", type=int, default=480, help="image size, px (default 480)")
    s.add_argument("--seed", type=int, default=0, help="seed of the board poses and the room")
    a = parser.add_argument_group("auto-capture and coverage")
    a.add_argument("--steady-frames", type=int, default=3, help="frames the board must be found in (default 3)")
    a.add_argument("--steady-px", type=float, default=1.5, help="largest corner motion between them, px (default 1.5)")
    a.add_argument("--duplicate-px", type=float, help="mean corner distance below which a view is a near duplicate "
                                                      "(default 2 %% of the image's shorter side)")
    a.add_argument("--min-views", type=int, default=12, help="views needed to calibrate (default 12)")
    from panocal.cli._common import add_mirror_arguments

    add_mirror_arguments(parser, b_help="transverse semi-axis b (synthetic default: 0.0125)")
    m = parser.add_argument_group("model (default: chosen from the data; a flag forces a hyperbolic model)")
    m.add_argument("--distortion", action="store_true", help="fit radial lens distortion k1, k2")
    m.add_argument("--tilt", action="store_true", help="fit the lens tilt against the mirror axis")


def build_session(args: argparse.Namespace):
    """The :class:`~panocal.wizard.session.WizardSession` that ``args`` describe (not started)."""
    from panocal.calibration.boards import parse_board
    from panocal.calibration.fit import FitOptions, MirrorPrior
    from panocal.wizard.coverage import AutoCaptureRules, Criteria
    from panocal.wizard.session import WizardSession, synthetic_session

    from panocal.io.names import check_name

    check_name(args.camera_name, "camera name", "--camera-name")
    board = parse_board(args.board)
    rules = AutoCaptureRules(steady_frames=args.steady_frames, steady_px=args.steady_px,
                             duplicate_px=args.duplicate_px)
    criteria = Criteria(min_views=args.min_views)
    sizes = dict(a=args.mirror_a, b=args.mirror_b, e=args.mirror_e, rim_radius=args.rim_radius)
    given = any(v is not None for v in sizes.values())
    # no model flag: the model is chosen from the data, as by 'panocal calibrate'
    options = FitOptions(distortion=args.distortion, tilt=args.tilt) if args.distortion or args.tilt else None
    layout = None
    if args.rig:
        from panocal.rigs.layout import load_layout

        layout = load_layout(args.rig)
    if args.driver == "synthetic":
        if args.device:
            raise PanocalError("--device is not used by the synthetic driver")
        prior = MirrorPrior(b_over_a=args.mirror_ratio, **sizes) if given or args.mirror_ratio else None
        return synthetic_session(args.out, layout=layout, board=board, size=args.size, seed=args.seed, fps=args.fps,
                                 prior=prior, camera_name=args.camera_name, rules=rules, criteria=criteria,
                                 options=options)
    if layout is not None and not given:
        raise PanocalError("the rig steps work in metres: give the mirror's size (--mirror-b, --mirror-a, --mirror-e "
                           "or --rim-radius)")
    from panocal.capture.devices import make_drivers, parse_devices

    names = layout.names if layout is not None else (args.camera_name,)
    drivers = make_drivers(args.driver, parse_devices(args.device, names, driver=args.driver, bare=True))
    return WizardSession(drivers, board, args.out, fps=args.fps, layout=layout, rules=rules, criteria=criteria,
                         prior=MirrorPrior(b_over_a=args.mirror_ratio, **sizes), options=options)


def run(args: argparse.Namespace) -> int:
    from panocal.wizard.server import WizardServer

    console = Console()
    session = build_session(args)
    try:
        server = WizardServer(session, args.host, args.port)
    except OSError as exc:
        raise PanocalError(f"cannot serve on {args.host}:{args.port}: {exc.strerror or exc}") from None
    try:
        session.start()
        if args.auto:
            session.set_auto(True)
        server.start()
        console.print(f"panocal wizard: open {escape(server.page_url)}  (output in {escape(str(Path(args.out)))}; Ctrl-C stops)",
                      soft_wrap=True, highlight=False)
        if args.host not in ("127.0.0.1", "localhost", "::1"):
            console.print(f"[yellow]warning[/yellow] serving on {escape(args.host)}: other machines can reach the "
                          "wizard", highlight=False)
        if args.open:
            import webbrowser

            webbrowser.open(server.page_url)
        while True:
            time.sleep(0.5)
    except KeyboardInterrupt:
        console.print("panocal wizard: stopped", highlight=False)
    finally:
        server.stop()
        session.close()
    print_outputs(console, session, args.rig)
    return 0


def print_outputs(console, session, rig_arg: str | None = None) -> None:
    """Say which calibration files to use: the rig's (with the rig pose) after a rig calibration, else
    each saved camera's."""
    files = [str(p) for p in session.output_files()]
    if not files:
        return
    rig = bool(session.rig_result and session.rig_result.get("files"))
    head = f"rig calibration ({session.layout.name}): " if rig else "saved: "
    console.print(head + escape(", ".join(files)), soft_wrap=True, highlight=False)
    if rig:
        console.print(f"check it again with: panocal rig check --rig {escape(rig_arg or session.layout.name)} --calib "
                      + escape(" ".join(files)), soft_wrap=True, highlight=False)
