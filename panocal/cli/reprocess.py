"""Reprocess recorded sessions offline: every set unwarped, rig-checked and reconstructed.

    panocal reprocess SESSION... -o OUT [--executor inline|process|dask|dask://HOST:PORT] [--workers N]
                      [--force] [--redo] [--calib CALIB...] [--rig LAYOUT] [--catalog DB]

Each session is checked first: every checksum (as ``panocal session verify``), a calibration for its
cameras (the session's copies, or ``--calib`` files replacing them by camera name), its layout
(``rig.toml`` or ``--rig``) and the rig check, which stops the run unless ``--force``. Then every set
is processed into OUT/<session>/sets/<index>/: panoramas/<camera>.png, points.ply, summary.json and
done.json (the sha256 of its inputs and outputs). A rerun skips every set whose done.json matches its
inputs (images, calibrations, layout, options) and whose outputs still match their checksums;
``--redo`` recomputes them all. Per session: OUT/<session>/report.html (table of the sets, points per
set, a top view of the points) and reprocess.json.

Executors: ``process`` (default: a local process pool, one worker per CPU), ``inline`` (this
process), ``dask`` (a local Dask cluster, started and stopped here) or ``dask://HOST:PORT`` (a
running Dask scheduler whose workers see the same paths). The results are the same whichever runs
them; a set whose worker dies is run again. ``--catalog DB`` registers the sessions and outputs in a
catalogue (``panocal catalog``). Exit status 1 when any set failed (one line per set).

One run at a time writes an OUT: a second run on it is refused with one line naming OUT and the
pid of the run that holds it (``OUT/.panocal-reprocess.lock``, released by the kernel when that run
ends or is killed). The worker processes die with the run, ``kill -9`` included.
"""

from __future__ import annotations

import argparse

from panocal.terminal import Console
from rich.markup import escape

from panocal.errors import PanocalError


def add_arguments(parser: argparse.ArgumentParser) -> None:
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
    parser.add_argument("--pano-width", type=int, default=None, help="panorama width, px (default: the mirror's)")
    parser.add_argument("--no-panoramas", action="store_true", help="do not write the panoramas")
    parser.add_argument("--no-verify", action="store_true", help="skip the checksum pass over each session first")


def _check_numbers(args: argparse.Namespace) -> None:
    """The numeric options, before any work: one line naming the option when absurd."""
    from panocal.io.limits import MAX_IMAGE_SIDE, NumberError, check_int, check_number

    checks = [("--noise-px", args.noise_px, lambda v: check_number(v, low=0, low_open=True, high=100, unit="px")),
              ("--min-views", args.min_views, lambda v: check_int(v, low=2, high=64)),
              ("--features", args.features, lambda v: check_int(v, low=1, high=1_000_000)),
              ("--pano-width", args.pano_width, lambda v: check_int(v, low=16, high=MAX_IMAGE_SIDE, unit="px")),
              ("--workers", args.workers, lambda v: check_int(v, low=1, high=1024))]
    for flag, value, check in checks:
        if value is not None:
            try:
                check(value)
            except NumberError as exc:
                raise PanocalError(f"{flag} {exc}") from None


def run(args: argparse.Namespace) -> int:
    from panocal.progress import stage_progress
    from panocal.reprocess import ReprocessOptions, reprocess

    from panocal.io.outputs import check_output_dir

    check_output_dir(args.out, "-o")
    _check_numbers(args)
    console = Console(stderr=True)
    # "--calib CALIB... SESSION...": what follows --calib is calibration files (.json), then sessions
    sessions = [a for a in args.calib if not a.lower().endswith(".json")] + list(args.sessions)
    calib = [a for a in args.calib if a.lower().endswith(".json")]
    if not sessions:
        raise PanocalError("no session given: pass one or more session folders (panocal capture writes them)")
    options = ReprocessOptions(noise_px=args.noise_px, min_views=args.min_views, n_features=args.features,
                               pano_width=args.pano_width, accept_derotation=args.accept_derotation,
                               panoramas=not args.no_panoramas)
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
    return 1 if failures else 0
