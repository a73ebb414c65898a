"""What more than one command uses (argument groups; reprocess, which ``panocal map`` runs too); a command
imports another's helpers only from here."""

from __future__ import annotations

import argparse

from panocal.terminal import Console
from rich.markup import escape

from panocal.errors import PanocalError


def add_mirror_arguments(parser: argparse.ArgumentParser, b_help: str = "transverse semi-axis b") -> None:
    """The mirror's datasheet options (shared by ``calibrate`` and ``wizard``)."""
    g = parser.add_argument_group("mirror datasheet (metres; one fixes the size)")
    g.add_argument("--mirror-a", type=float, help="conjugate semi-axis a")
    g.add_argument("--mirror-b", type=float, help=b_help)
    g.add_argument("--mirror-e", type=float, help="half the focal distance, e = sqrt(a² + b²)")
    g.add_argument("--rim-radius", type=float, help="radius of the mirror's rim")
    g.add_argument("--mirror-ratio", type=float, help="the mirror's b/a (fixes its shape, i.e. xi)")



def add_reprocess_arguments(parser: argparse.ArgumentParser) -> None:
    """The options of ``panocal reprocess`` (and ``panocal map``, which is ``reprocess --map``)."""
    parser.add_argument("sessions", nargs="*", metavar="SESSION", help="session folders")
    parser.add_argument("-o", "--out", "--output", required=True, metavar="OUT", help="output folder (OUT/<session>/...)")
    parser.add_argument("--executor", default="process", metavar="EXECUTOR",
                        help="inline, process (default), dask or dask://HOST:PORT")
    parser.add_argument("--workers", type=int, default=None, help="worker processes (default: the CPUs)")
    parser.add_argument("--force", action="store_true", help="go on when a session's rig check fails")
    parser.add_argument("--redo", action="store_true", help="recompute every set, also those already done")
    parser.add_argument("--calib", nargs="+", default=[], metavar="CALIB",
                        help="rig calibration files replacing the session's, matched by camera name")
    parser.add_argument("--rig", metavar="LAYOUT", help="layout file or built-in name replacing the session's rig.toml")
    parser.add_argument("--catalog", metavar="DB", help="register the sessions and outputs in this catalogue")
    parser.add_argument("--accept-derotation", action="store_true", help="let derotatable tilts pass the rig check")
    parser.add_argument("--noise-px", type=float, default=0.5, help="panorama noise for the uncertainties (px)")
    parser.add_argument("--min-views", type=int, default=3, help="cameras a point needs (default 3)")
    parser.add_argument("--features", type=int, default=4000, help="SIFT features per panorama (default 4000)")
    parser.add_argument("--detect-scale", type=float, default=None, metavar="S",
                        help="SIFT detects on the panoramas scaled by S, in (0, 1] (default: by the panorama's "
                             "width, to about 1350 px within 0.6 to 1; 1: full size)")
    parser.add_argument("--pano-width", type=int, default=None, help="panorama width, px (default: the mirror's)")
    parser.add_argument("--no-panoramas", action="store_true", help="do not write the panoramas")
    parser.add_argument("--no-evaluate", action="store_true",
                        help="do not measure synthetic sets against their recorded truth")
    parser.add_argument("--no-verify", action="store_true", help="skip the checksum pass over each session first")
    mapping = parser.add_argument_group("mapping (--map, and panocal map)")
    mapping.add_argument("--map", action="store_true", help="map each session's sets into one model (OUT/<session>/map/)")
    mapping.add_argument("--no-bundle", action="store_true", help="map without the final bundle adjustment")
    mapping.add_argument("--loop-radius", type=float, default=1.5, metavar="M",
                         help="sets within this distance are tried as loop closures (m, default 1.5)")
    mapping.add_argument("--window", type=int, default=3, metavar="N",
                         help="sets back a set may register to when its predecessor does not (default 3)")
    mapping.add_argument("--links", type=int, default=5, metavar="N",
                         help="earlier sets each set's points are matched to, for landmarks through several sets "
                              "(default 5; 1: the chain link only)")
    mapping.add_argument("--refine-rig", action="store_true",
                         help="also refine the rig's camera poses in the adjustment, held to the rig calibration's "
                              "1-sigmas (default: the rig as calibrated)")


def _check_reprocess_numbers(args: argparse.Namespace) -> None:
    """The numeric options, before any work: one line naming the option when absurd."""
    from panocal.io.limits import MAX_IMAGE_SIDE, NumberError, check_int, check_number

    checks = [("--noise-px", args.noise_px, lambda v: check_number(v, low=0, low_open=True, high=100, unit="px")),
              ("--min-views", args.min_views, lambda v: check_int(v, low=2, high=64)),
              ("--features", args.features, lambda v: check_int(v, low=1, high=1_000_000)),
              ("--detect-scale", args.detect_scale, lambda v: check_number(v, low=0, low_open=True, high=1)),
              ("--pano-width", args.pano_width, lambda v: check_int(v, low=16, high=MAX_IMAGE_SIDE, unit="px")),
              ("--workers", args.workers, lambda v: check_int(v, low=1, high=1024)),
              ("--loop-radius", args.loop_radius, lambda v: check_number(v, low=0, low_open=True, high=1000, unit="m")),
              ("--window", args.window, lambda v: check_int(v, low=1, high=1000)),
              ("--links", args.links, lambda v: check_int(v, low=1, high=1000))]
    for flag, value, check in checks:
        if value is not None:
            try:
                check(value)
            except NumberError as exc:
                raise PanocalError(f"{flag} {exc}") from None


def run_reprocess(args: argparse.Namespace) -> int:
    """``panocal reprocess`` (``--map``: and ``panocal map``); the exit status."""
    from panocal.progress import stage_progress
    from panocal.reprocess import ReprocessOptions, reprocess

    from panocal.io.outputs import check_output_dir

    check_output_dir(args.out, "-o")
    _check_reprocess_numbers(args)
    console = Console(stderr=True)
    # "--calib CALIB... SESSION...": what follows --calib is calibration files (.json), then sessions
    sessions = [a for a in args.calib if not a.lower().endswith(".json")] + list(args.sessions)
    calib = [a for a in args.calib if a.lower().endswith(".json")]
    if not sessions:
        raise PanocalError("no session given: pass one or more session folders (panocal capture writes them)")
    options = ReprocessOptions(noise_px=args.noise_px, min_views=args.min_views, n_features=args.features,
                               detect_scale=args.detect_scale,
                               pano_width=args.pano_width, accept_derotation=args.accept_derotation,
                               panoramas=not args.no_panoramas, evaluate=not args.no_evaluate)
    failures: list[str] = []
    with stage_progress(console) as (bar, progress):
        def warn(msg: str) -> None:
            bar.console.print(f"[yellow]warning[/yellow] {escape(msg)}", soft_wrap=True, highlight=False)

        state = {"done": 0, "total": 0}

        def planned(plans) -> None:
            state["total"] = sum(len(p.jobs) for p in plans)
            progress("sets", 0, state["total"])

        def result(r) -> None:
            state["done"] += 1
            if r.status == "failed":
                line = f"{r.session.rstrip('/').rsplit('/', 1)[-1]}: set {r.index}: {r.message}"
                failures.append(line)
                bar.console.print(f"failed: {escape(line)}", soft_wrap=True, highlight=False)
            progress("sets", state["done"], state["total"])

        runs = reprocess(sessions, args.out, executor=args.executor, workers=args.workers, options=options,
                         calib_files=calib, rig=args.rig, force=args.force, redo=args.redo,
                         verify=not args.no_verify, catalog=args.catalog, warn=warn, on_planned=planned,
                         on_result=result, progress=progress)
    out = Console()
    for run in runs:
        n = {s: run.count(s) for s in ("done", "skipped", "failed")}
        pts = sum(r.points for r in run.results if r.status != "failed")
        out.print(f"{escape(run.plan.name)}: {len(run.results)} sets: {n['done']} processed, {n['skipped']} already "
                  f"done, {n['failed']} failed; {pts} points; {escape(run.executor)}, {run.seconds:.1f} s",
                  soft_wrap=True, highlight=False)
        if run.report is not None:
            out.print(f"report: {escape(str(run.report))}", soft_wrap=True, highlight=False)
    if args.map:
        failures += _map(runs, args, console, out)
    return 1 if failures else 0


def _map(runs, args: argparse.Namespace, console, out) -> list[str]:
    """Map every run's session (``--map``); one printed line per map, its failure as one line."""
    from panocal.progress import stage_progress
    from panocal.reconstruct.mapping import MapOptions, MappingError
    from panocal.reprocess.session_map import map_session

    options = MapOptions(bundle=not args.no_bundle, loop_radius_m=args.loop_radius, window=args.window,
                         links=args.links, noise_px=args.noise_px, refine_rig=args.refine_rig)
    failed = []
    for run in runs:
        try:
            with stage_progress(console) as (_, progress):
                s = map_session(run, options, progress=progress)
        except MappingError as exc:
            failed.append(str(exc))
            console.print(f"failed: {escape(str(exc))}", soft_wrap=True, highlight=False)
            continue
        line = (f"{escape(run.plan.name)}: map of {s['registered']} of {s['sets']} sets, {s['landmarks']} points, "
                f"{s['loops']} loop closure(s), path {s['path_m']:.2f} m")
        t = s.get("truth") or {}
        if "ate_rms_m" in t:
            line += (f"; against the truth: trajectory {1e3 * t['ate_rms_m']:.1f} mm rms ({100 * t['ate_rel']:.3f} % "
                     f"of the path), scale error {100 * t['scale_error']:.3f} %")
        out.print(line + f"; {s['seconds']:.1f} s", soft_wrap=True, highlight=False)
        out.print(f"map: {escape(s['folder'])}", soft_wrap=True, highlight=False)
    return failed
