"""Benchmark: a moving rig's session mapped into one model, panocal beside pycolmap (issue 17).

For each ``--sets`` count (default 30 and 200) a synthetic session of the vertical-square rig
walking through a scene is recorded (:func:`panocal.reprocess.synthetic.synthetic_session`, the
true rig pose of every set in its manifest; ``--kind``: ``corridor``, out and back along a long
corridor, by default, or ``loop`` round the textured room, one per count), then
mapped by both tools, one after the other in the same run, each in a fresh process (so its peak
memory is its own):

* **panocal**: what ``panocal map SESSION -o OUT --executor process --no-panoramas --no-evaluate``
  does, through the library calls it makes: the per-set reconstruction on the process pool
  (:func:`panocal.reprocess.runner.reprocess`, ``--workers``; no per-set panorama PNGs, which the map
  does not use and which pycolmap's side is not asked to write either: its panoramas are prepared
  before its clock starts; and no per-set measurement against the synthetic truth, which for
  pycolmap is done after its clock stops), then the mapping stage on this process (:func:`panocal.reprocess.session_map.map_session`:
  registration, loop closure, one bundle adjustment, the outputs). Wall time of each stage; peak
  memory (psutil, sampled every 50 ms: the whole process tree during the per-set stage, the
  mapping process during the mapping stage);
* **pycolmap** (``pycolmap.global_mapping``, falling back to ``incremental_mapping`` if it registers
  fewer than half the sets), given the same images: every camera's frame of every set as the
  full-sphere panorama of its COLMAP camera (:func:`panocal.reconstruct.colmap.sphere_panorama`,
  as ``panocal reconstruct --colmap`` writes them, EQUIRECTANGULAR, one camera per folder, fixed
  intrinsics), the rig configured (``pycolmap.apply_rig_config``: the four sensors with their known
  metric ``cam_from_rig``, held fixed: ``refine_sensor_from_rig`` off), SIFT
  (``pycolmap.extract_features``), the sequential matcher (``match_sequential``, ``--overlap``
  frames, every image of a neighbouring frame, loop detection off: it needs a vocabulary tree
  file), then the mapper. Preparing the panoramas is timed apart and counted in neither tool.

Against the truth (:func:`panocal.reconstruct.map_output.trajectory_error`): registered sets,
absolute trajectory error after a rigid alignment (mm and % of the path length; also after a
similarity alignment for pycolmap, whose scale comes only from the fixed rig baselines), scale
error of the similarity alignment, and the map's median point error against the true surfaces
(:func:`panocal.reconstruct.evaluate.ray_surface_error` from the nearest true camera centre), each
map's points moved into the scene by the transform that aligns its path to the truth (rigid for
panocal, similarity for pycolmap); panocal's also by the first set's true pose alone (the map's
world frame is its first set's rig frame), which adds the path's drift. The growth from the
smallest to the largest session of one walk: per-set stage, mapping stage, mapping peak memory.

Then the mapping stage's scale curve (``--curve``, default 30 60 100 200): the mapping stage alone
(:func:`panocal.reconstruct.mapping.build_map`) on the first N sets of the largest session, each in a
fresh process: wall time, peak memory, landmarks and observations.

    python bench/map.py [--sets 30 200] [--kind corridor] [--size 256] [--workers 2]
                        [--curve 30 60 100 200] [--overlap 5] [--no-colmap] [--keep]

The last line is the headline: the largest session's figures for both tools and the speed ratio.
"""

from __future__ import annotations

import argparse
import json
import os
import shutil
import subprocess
import sys
import tempfile
import threading
import time
from pathlib import Path

import numpy as np

HERE = Path(__file__).resolve()


# ---------------------------------------------------------------------------------------------
# measuring
# ---------------------------------------------------------------------------------------------
class _Peak:
    """Peak resident memory (bytes) of this process and of its process tree, sampled by a thread."""

    def __init__(self, period_s: float = 0.05):
        import psutil

        self._p = psutil.Process()
        self._psutil = psutil
        self.period_s = period_s
        self.reset()
        self._stop = threading.Event()
        self._t = threading.Thread(target=self._run, daemon=True)
        self._t.start()

    def reset(self) -> None:
        self.self_b = 0
        self.tree_b = 0
        self.child_b = 0

    def sample(self) -> None:
        try:
            own = self._p.memory_info().rss
            kids = []
            for c in self._p.children(recursive=True):
                try:
                    kids.append(c.memory_info().rss)
                except self._psutil.Error:
                    pass
        except self._psutil.Error:
            return
        self.self_b = max(self.self_b, own)
        self.tree_b = max(self.tree_b, own + sum(kids))
        self.child_b = max(self.child_b, max(kids, default=0))

    def _run(self) -> None:
        while not self._stop.wait(self.period_s):
            self.sample()

    def stop(self) -> None:
        self._stop.set()
        self._t.join()


def _rss() -> int:
    import psutil

    return psutil.Process().memory_info().rss


def _sub(mode: str, *args) -> dict:
    """Run this script's ``mode`` in a fresh process; its last stdout line is the JSON result."""
    cmd = [sys.executable, str(HERE), f"--_{mode}", *map(str, args)]
    p = subprocess.run(cmd, capture_output=True, text=True, check=False)
    if p.returncode != 0 or not p.stdout.strip():
        tail = "\n".join((p.stderr or "").strip().splitlines()[-15:])
        return {"error": f"{mode} exited {p.returncode}: {tail}"}
    return json.loads(p.stdout.strip().splitlines()[-1])


# ---------------------------------------------------------------------------------------------
# the worker processes
# ---------------------------------------------------------------------------------------------
def _panocal_job(session: str, out: str, workers: int) -> dict:
    """``panocal map SESSION -o OUT --executor process --no-panoramas --no-evaluate``'s two stages, timed."""
    from panocal.reprocess.jobs import ReprocessOptions
    from panocal.reprocess.runner import reprocess
    from panocal.reprocess.session_map import map_session

    peak = _Peak()
    t0 = time.perf_counter()
    run = reprocess([session], out, executor="process", workers=workers,
                    options=ReprocessOptions(panoramas=False, evaluate=False))[0]
    t_sets = time.perf_counter() - t0
    peak.sample()
    sets_tree, sets_child = peak.tree_b, peak.child_b
    failed = [f"set {r.index}: {r.message}" for r in run.results if r.status == "failed"]
    per_set = [r.seconds for r in run.results if r.status == "done"]
    peak.reset()
    summary, t_map, map_peak_b, base = _measured(peak, lambda: map_session(run))
    return {"t_sets": t_sets, "t_map": t_map, "per_set_s": float(np.median(per_set)) if per_set else None,
            "failed": failed, "sets_tree_mb": sets_tree / 2**20, "sets_worker_mb": sets_child / 2**20,
            "map_peak_mb": map_peak_b / 2**20, "map_base_mb": base / 2**20, "session_out": str(run.plan.out),
            "set_indices": [r.index for r in run.results if r.status in ("done", "skipped")],
            "points_per_set": float(np.median([r.points for r in run.results if r.status == "done"] or [0])),
            "summary": {k: v for k, v in summary.items() if k != "truth"}, "truth": summary.get("truth")}


def _measured(peak: "_Peak", fn):
    """``(fn(), seconds, this process's peak RSS bytes, its RSS before)``; ``peak`` is stopped after."""
    base = _rss()
    t = time.perf_counter()
    out = fn()
    dt = time.perf_counter() - t
    peak.sample()
    peak.stop()
    return out, dt, peak.self_b, base


def _curve_job(session_out: str, n: int) -> dict:
    """The mapping stage alone (build_map) on the first ``n`` sets of a reprocessed session."""
    from panocal.reconstruct.mapping import build_map, load_set_points
    from panocal.reprocess.jobs import MAP_POINTS, set_dir

    idx = sorted(int(p.name) for p in (Path(session_out) / "sets").iterdir() if p.name.isdigit()
                 and (p / MAP_POINTS).exists())[:n]
    sets = [load_set_points(set_dir(session_out, i) / MAP_POINTS) for i in idx]
    result, dt, peak_b, base = _measured(_Peak(), lambda: build_map(sets))
    return {"sets": len(sets), "seconds": dt, "peak_mb": peak_b / 2**20, "base_mb": base / 2**20,
            "registered": int(result.registered.sum()), "landmarks": len(result),
            "observations": int(np.sum(result.n_obs)), "set_points": int(sum(len(s) for s in sets)),
            "timings_s": {k: float(v) for k, v in result.timings_s.items()}}


def _log(root: Path, msg: str) -> None:
    with open(root / "log.txt", "a") as f:
        f.write(msg + "\n")


def _colmap_job(spec_path: str) -> dict:
    """pycolmap's SfM on the panoramas a spec (JSON) names; writes the poses and points to an npz."""
    import pycolmap

    spec = json.loads(Path(spec_path).read_text())
    root = Path(spec["root"])
    images, db_path, out = root / "images", root / "database.db", root / "sparse"
    out.mkdir(exist_ok=True)
    W, H = spec["W"], spec["H"]
    threads = int(spec["threads"])
    peak = _Peak()
    t = {}
    ts = time.perf_counter()
    reader = pycolmap.ImageReaderOptions()
    reader.camera_model = "EQUIRECTANGULAR"
    reader.camera_params = f"{W},{H}"
    ext = pycolmap.FeatureExtractionOptions()
    ext.num_threads = threads
    ext.use_gpu = False
    ext.sift.first_octave = int(spec["first_octave"])
    pycolmap.extract_features(db_path, images, camera_mode=pycolmap.CameraMode.PER_FOLDER, reader_options=reader,
                              extraction_options=ext, device=pycolmap.Device.cpu)
    t["extract"] = time.perf_counter() - ts
    _log(root, f"extract {t['extract']:.1f} s")
    ts = time.perf_counter()
    cams = []
    for k, (name, t_cr) in enumerate(zip(spec["names"], spec["t_cam_from_rig"])):
        c = pycolmap.RigConfigCamera()
        c.image_prefix = f"{name}/"
        if k == 0:
            c.ref_sensor = True
        else:
            c.cam_from_rig = pycolmap.Rigid3d(pycolmap.Rotation3d(np.eye(3)), np.asarray(t_cr, float))
        cams.append(c)
    cfg = pycolmap.RigConfig()
    cfg.cameras = cams
    db = pycolmap.Database.open(db_path) if hasattr(pycolmap.Database, "open") else pycolmap.Database(db_path)
    pycolmap.apply_rig_config([cfg], db)
    n_rigs, n_frames, n_images = db.num_rigs(), db.num_frames(), db.num_images()
    db.close()
    t["rig"] = time.perf_counter() - ts
    ts = time.perf_counter()
    mopt = pycolmap.FeatureMatchingOptions()
    mopt.num_threads = threads
    mopt.use_gpu = False
    pair = pycolmap.SequentialPairingOptions()
    pair.overlap = int(spec["overlap"])
    pair.quadratic_overlap = False
    pair.expand_rig_images = True
    pair.loop_detection = False
    pycolmap.match_sequential(db_path, matching_options=mopt, pairing_options=pair, device=pycolmap.Device.cpu)
    t["match"] = time.perf_counter() - ts
    _log(root, f"match {t['match']:.1f} s")
    db = pycolmap.Database.open(db_path) if hasattr(pycolmap.Database, "open") else pycolmap.Database(db_path)
    n_pairs, n_verified = db.num_matched_image_pairs(), db.num_verified_image_pairs()
    db.close()
    used, note, recs = None, [], {}
    S = int(spec["n_sets"])
    for mapper in ("global_mapping", "incremental_mapping"):
        ts = time.perf_counter()
        try:
            if mapper == "global_mapping":
                o = pycolmap.GlobalPipelineOptions()
                o.num_threads = threads
                m = o.mapper
                m.num_threads = threads
                m.refine_sensor_from_rig = False
                m.rotation_averaging.refine_sensor_from_rig = False
                m.global_positioning.refine_sensor_from_rig = False
                m.global_positioning.use_gpu = False
                m.bundle_adjustment.refine_sensor_from_rig = False
                m.bundle_adjustment.refine_focal_length = False
                m.bundle_adjustment.refine_extra_params = False
                m.bundle_adjustment.ceres.use_gpu = False
                recs = pycolmap.global_mapping(db_path, images, out / "global", o)
            else:
                o = pycolmap.IncrementalPipelineOptions()
                o.num_threads = threads
                o.ba_refine_sensor_from_rig = False
                o.ba_refine_focal_length = False
                o.ba_refine_extra_params = False
                o.ba_use_gpu = False
                recs = pycolmap.incremental_mapping(db_path, images, out / "incremental", o)
        except Exception as exc:  # noqa: BLE001 -- report what pycolmap said, then try the other mapper
            note.append(f"{mapper}: {type(exc).__name__}: {exc}")
            recs = {}
        t[mapper] = time.perf_counter() - ts
        _log(root, f"{mapper} {t[mapper]:.1f} s")
        best = max(recs.values(), key=lambda r: r.num_reg_frames(), default=None) if recs else None
        n_reg = best.num_reg_frames() if best is not None else 0
        note.append(f"{mapper}: {len(recs)} model(s), largest {n_reg} of {S} frames")
        if best is not None and n_reg >= S / 2:
            used = mapper
            break
    t["total"] = sum(v for k, v in t.items())
    peak.sample()
    peak.stop()
    T = np.full((S, 4, 4), np.nan)
    xyz = np.zeros((0, 3))
    if used is not None:
        R_cr = np.asarray(spec["R_colmap_rig"], float)
        C0 = np.asarray(spec["C0"], float)
        for frame in best.frames.values():
            if not frame.has_pose:
                continue
            names = [best.image(d.id).name for d in frame.data_ids if best.exists_image(d.id)]
            if not names:
                continue
            s = int(Path(names[0]).stem)
            M = frame.rig_from_world.matrix()  # x_c0 = R X + t (the reference sensor's COLMAP frame)
            # panocal's rig frame: x_rig = R_cr^T x_c0 + C0
            T_rig_world = np.eye(4)
            T_rig_world[:3, :3] = R_cr.T @ M[:, :3]
            T_rig_world[:3, 3] = R_cr.T @ M[:, 3] + C0
            T[s] = np.linalg.inv(T_rig_world)
        xyz = np.array([p.xyz for p in best.points3D.values()]).reshape(-1, 3)
    np.savez(root / "result.npz", T_world_rig=T, xyz=xyz)
    return {"used": used, "notes": note, "t": t, "peak_mb": peak.self_b / 2**20, "rigs": n_rigs, "frames": n_frames,
            "images": n_images, "pairs": n_pairs, "verified_pairs": n_verified, "result": str(root / "result.npz")}


# ---------------------------------------------------------------------------------------------
# the main process
# ---------------------------------------------------------------------------------------------
def _similarity(p: np.ndarray, q: np.ndarray, scale: bool = True) -> tuple[float, np.ndarray, np.ndarray]:
    """(s, R, t) minimising |q - (s R p + t)|² over point pairs (M, 3) (Umeyama; s = 1 without ``scale``)."""
    mp, mq = p.mean(0), q.mean(0)
    A, B = p - mp, q - mq
    U, D, Vt = np.linalg.svd(B.T @ A / len(p))
    S = np.diag([1.0, 1.0, np.sign(np.linalg.det(U @ Vt)) or 1.0])
    R = U @ S @ Vt
    s = float(np.trace(np.diag(D) @ S) / np.mean(np.sum(A * A, 1))) if scale else 1.0
    return s, R, mq - s * R @ mp


def _point_error(scene, X_world: np.ndarray, centres: np.ndarray, n_max: int = 20000) -> float:
    """Median distance (m) of points (in the scene's world frame) to the true surfaces along the ray
    from the nearest true camera centre (a seeded sample of at most ``n_max`` points)."""
    from panocal.reconstruct.evaluate import ray_surface_error

    X = X_world[np.all(np.isfinite(X_world), axis=1)]
    if not len(X):
        return float("nan")
    if len(X) > n_max:
        X = X[np.random.default_rng(0).permutation(len(X))[:n_max]]
    errs = [ray_surface_error(scene, X[i:i + 2000], centres) for i in range(0, len(X), 2000)]
    e = np.concatenate(errs)
    return float(np.median(e[np.isfinite(e)])) if np.isfinite(e).any() else float("nan")


def _aligned_point_error(scene, X: np.ndarray, tum: Path, errors_m, set_indices, T_true: np.ndarray,
                         centres: np.ndarray) -> float:
    """:func:`_point_error` of panocal's map points (its world frame) moved into the scene by the rigid
    transform that aligns its trajectory (``tum``: a pose per set compared, in set order; the sets
    compared are where ``errors_m`` is finite) to the truth: the treatment pycolmap's points get."""
    from panocal.reconstruct.map_output import read_tum

    _, T_map = read_tum(tum)
    reg = np.isfinite(np.asarray(errors_m, float))
    if T_map.shape[0] != reg.sum() or reg.sum() < 3:
        return float("nan")
    _, R, t = _similarity(T_map[:, :3, 3], T_true[np.asarray(set_indices)[reg], :3, 3], scale=False)
    return _point_error(scene, X @ R.T + t, centres)


def _prepare_panoramas(session: Path, world, width: int, root: Path) -> tuple[int, int, float]:
    """Write every set's every camera as its full-sphere panorama, root/images/<camera>/<set>.png."""
    from panocal.io.images import write_image
    from panocal.reconstruct.colmap import sphere_panorama, sphere_size
    from panocal.session import SessionReader

    t = time.perf_counter()
    rig = world.rig
    with SessionReader(session) as r:
        for i in range(len(r)):
            cs = r.read_set(i)
            for name, model, T in zip(rig.names, rig.models, rig.T_rig_cam):
                if name not in cs.frames:
                    continue
                p = root / "images" / name / f"{int(cs.index):05d}.png"
                p.parent.mkdir(parents=True, exist_ok=True)
                write_image(p, sphere_panorama(cs.frames[name].image, model, T[:3, :3], width))
    W, H = sphere_size(width)
    return W, H, time.perf_counter() - t


def _fmt(v, spec: str, scale: float = 1.0) -> str:
    return "-" if v is None or not np.isfinite(v) else format(v * scale, spec)


def _run_size(n: int, kind: str, args, tmp: Path) -> dict:
    from panocal.geometry.poses import transform
    from panocal.reconstruct.colmap import R_COLMAP_RIG
    from panocal.reconstruct.export import read_ply
    from panocal.reconstruct.map_output import trajectory_error
    from panocal.reconstruct.mapping import load_set_points
    from panocal.reprocess.jobs import MAP_POINTS, set_dir
    from panocal.reprocess.synthetic import synthetic_session
    from panocal.synth.motion import make_moving_world

    out = {"sets": n, "kind": kind}
    t = time.perf_counter()
    world = make_moving_world(kind, n_sets=n, size=(args.size, args.size), seed=args.seed,
                              supersample=args.supersample)
    session = synthetic_session(tmp / f"{kind}-{n}", motion=kind, sets=n, size=args.size, seed=args.seed,
                                world=world, supersample=args.supersample)
    out["t_render"] = time.perf_counter() - t
    T_true = world.T_world_rig
    centres = np.einsum("sij,cjk->scik", T_true, world.rig.T_rig_cam)[:, :, :3, 3].reshape(-1, 3)
    out["path_m"] = float(np.sum(np.linalg.norm(np.diff(T_true[:, :3, 3], axis=0), axis=1)))
    print(f"[{n} sets, {kind}] rendered and recorded in {out['t_render']:.0f} s; path {out['path_m']:.1f} m",
          file=sys.stderr, flush=True)

    # panocal
    pc = _sub("panocal", session, tmp / f"out-{kind}-{n}", args.workers)
    out["panocal"] = pc
    if "error" not in pc:
        sm, tr = pc["summary"], pc["truth"] or {}
        first = int(pc["set_indices"][0])
        ply = read_ply(Path(sm["folder"]) / "map.ply")
        X = np.stack([ply["x"], ply["y"], ply["z"]], axis=1)
        pc["point_err_first_m"] = _point_error(world.scene, transform(T_true[first], X), centres)
        pc["point_err_m"] = _aligned_point_error(world.scene, X, Path(sm["folder"]) / "trajectory.tum",
                                                 tr.get("errors_m", []), pc["set_indices"], T_true, centres)
        pc["registered"], pc["ate_m"], pc["ate_rel"] = sm["registered"], tr.get("ate_rms_m"), tr.get("ate_rel")
        pc["scale_err"], pc["total_s"] = tr.get("scale_error"), pc["t_sets"] + pc["t_map"]
        print(f"[{n} sets] panocal: {pc['registered']} registered, {pc['t_sets']:.0f} + {pc['t_map']:.0f} s",
              file=sys.stderr, flush=True)
    else:
        print(f"[{n} sets] panocal failed: {pc['error']}", file=sys.stderr, flush=True)

    # pycolmap
    if not args.no_colmap:
        root = tmp / f"colmap-{kind}-{n}"
        root.mkdir()
        if "error" not in pc:
            width = load_set_points(set_dir(pc["session_out"], int(pc["set_indices"][0])) / MAP_POINTS).pano_width
        else:
            from panocal.panorama import default_width
            width = int(default_width(world.rig.models[0]))
        W, H, t_prep = _prepare_panoramas(session, world, width, root)
        C = world.rig.T_rig_cam[:, :3, 3]
        spec = {"root": str(root), "W": W, "H": H, "threads": args.workers, "overlap": args.overlap, "n_sets": n,
                "first_octave": args.first_octave, "names": list(world.rig.names), "t_cam_from_rig": [(R_COLMAP_RIG @ (C[0] - c)).tolist() for c in C],
                "R_colmap_rig": R_COLMAP_RIG.tolist(), "C0": C[0].tolist()}
        (root / "spec.json").write_text(json.dumps(spec))
        print(f"[{n} sets] panoramas {W} x {H} written in {t_prep:.0f} s; pycolmap...", file=sys.stderr, flush=True)
        cm = _sub("colmap", root / "spec.json")
        cm["t_prep"], cm["W"], cm["H"] = t_prep, W, H
        out["colmap"] = cm
        if "error" not in cm:
            z = np.load(cm["result"])
            T_est, xyz = z["T_world_rig"], z["xyz"]
            ok = np.isfinite(T_est).all(axis=(1, 2))
            cm["registered"] = int(ok.sum())
            cm["total_s"] = cm["t"]["total"]
            err = trajectory_error(T_est, T_true)
            cm["ate_m"], cm["ate_rel"], cm["scale_err"] = err.get("ate_rms_m"), err.get("ate_rel"), err.get("scale_error")
            if ok.sum() >= 3:
                s, R, tt = _similarity(T_est[ok, :3, 3], T_true[ok, :3, 3])
                e = np.linalg.norm(s * T_est[ok, :3, 3] @ R.T + tt - T_true[ok, :3, 3], axis=1)
                cm["ate_sim_m"] = float(np.sqrt(np.mean(e**2)))
                cm["point_err_m"] = _point_error(world.scene, s * xyz @ R.T + tt, centres) if len(xyz) else float("nan")
            print(f"[{n} sets] pycolmap ({cm['used']}): {cm['registered']} registered, {cm['total_s']:.0f} s",
                  file=sys.stderr, flush=True)
        else:
            print(f"[{n} sets] pycolmap failed: {cm['error']}", file=sys.stderr, flush=True)
    return out


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--sets", type=int, nargs="+", default=[30, 200])
    ap.add_argument("--kind", nargs="+", default=["corridor"], choices=["loop", "corridor"],
                    help="the walk of each --sets count, in order (the last one repeats; default corridor)")
    ap.add_argument("--size", type=int, default=256, help="image size, px (default 256)")
    ap.add_argument("--supersample", type=int, default=1, help="renderer samples per pixel side (default 1)")
    ap.add_argument("--seed", type=int, default=0)
    ap.add_argument("--workers", type=int, default=2, help="process-pool workers and pycolmap threads (default 2)")
    ap.add_argument("--overlap", type=int, default=1,
                    help="pycolmap sequential matcher: frames ahead, every image of each (default 1)")
    ap.add_argument("--first-octave", type=int, default=0,
                    help="pycolmap SIFT's first octave (default 0: the image as it is; -1 doubles it first)")
    ap.add_argument("--curve", type=int, nargs="*", default=[30, 60, 100, 200],
                    help="mapping-stage scale curve: set counts (first N sets of the largest session)")
    ap.add_argument("--no-colmap", action="store_true", help="panocal only")
    ap.add_argument("--keep", action="store_true", help="keep the sessions and outputs (printed)")
    ap.add_argument("--_panocal", nargs=3, help=argparse.SUPPRESS)
    ap.add_argument("--_colmap", nargs=1, help=argparse.SUPPRESS)
    ap.add_argument("--_curve", nargs=2, help=argparse.SUPPRESS)
    args = ap.parse_args()
    if args._panocal:
        print(json.dumps(_panocal_job(args._panocal[0], args._panocal[1], int(args._panocal[2]))))
        return
    if args._colmap:
        print(json.dumps(_colmap_job(args._colmap[0])))
        return
    if args._curve:
        print(json.dumps(_curve_job(args._curve[0], int(args._curve[1]))))
        return

    head = subprocess.run(["git", "rev-parse", "--short", "HEAD"], cwd=HERE.parent, capture_output=True,
                          text=True, check=False).stdout.strip()
    tmp = Path(tempfile.mkdtemp(prefix="panocal-bench-map-"))
    t_all = time.perf_counter()
    load0 = os.getloadavg()[0]
    results = []
    try:
        for i, n in enumerate(args.sets):
            kind = args.kind[min(i, len(args.kind) - 1)]
            results.append(_run_size(n, kind, args, tmp))
        big = max((r for r in results if "error" not in r.get("panocal", {"error": 1})), key=lambda r: r["sets"],
                  default=None)
        curve = []
        if big is not None:
            for n in sorted(set(args.curve)):
                if n <= big["sets"]:
                    c = _sub("curve", big["panocal"]["session_out"], n)
                    curve.append(c)
                    print(f"[curve] {n} sets: {c.get('seconds', float('nan')):.1f} s", file=sys.stderr, flush=True)
        if args.keep:
            (tmp / "results.json").write_text(json.dumps({"results": results, "curve": curve}, indent=1))
    finally:
        if args.keep:
            print(f"kept {tmp}", file=sys.stderr)
        else:
            shutil.rmtree(tmp, ignore_errors=True)

    load1 = os.getloadavg()[0]
    print(f"bench/map.py at {head}: {args.size} px images (supersample {args.supersample}), {args.workers} workers, "
          f"pycolmap sequential matcher overlap {args.overlap} (SIFT first octave {args.first_octave}), loop detection "
          f"off; {time.perf_counter() - t_all:.0f} s; load average {load0:.1f} at the start, {load1:.1f} at the end")
    print("ATE after a rigid alignment; points: median distance to the true surfaces after the trajectory's alignment "
          "(rigid for panocal, similarity for pycolmap); time: panocal's per-set + mapping stages, pycolmap's "
          "extraction + matching + mapping")
    print()
    hdr = (f"{'sets':>5s} {'walk':9s} {'path m':>7s} {'tool':24s} {'reg':>7s} {'ATE mm':>8s} {'ATE %':>7s} "
           f"{'scale %':>8s} {'pts mm':>7s} {'time s':>8s} {'peak MB':>8s}")
    print(hdr)
    print("-" * len(hdr))
    for r in results:
        n = r["sets"]
        for tool in ("panocal", "colmap"):
            d = r.get(tool)
            if d is None:
                continue
            if "error" in d or (tool == "colmap" and d.get("used") is None):
                why = d.get("error") or "; ".join(d.get("notes", []))
                print(f"{n:5d} {r['kind']:9s} {r['path_m']:7.1f} {tool:24s} failed: {why}")
                continue
            label = "panocal map" if tool == "panocal" else f"pycolmap {d['used']}"
            peak = max(d["sets_tree_mb"], d["map_peak_mb"]) if tool == "panocal" else d["peak_mb"]
            print(f"{n:5d} {r['kind']:9s} {r['path_m']:7.1f} {label:24s} {d['registered']:3d}/{n:<3d} "
                  f"{_fmt(d['ate_m'], '8.1f', 1e3)} {_fmt(d['ate_rel'], '7.3f', 100)} "
                  f"{_fmt(d['scale_err'], '8.3f', 100)} {_fmt(d.get('point_err_m'), '7.1f', 1e3)} "
                  f"{d['total_s']:8.1f} {peak:8.0f}")
    print()
    for r in results:
        pc, cm = r.get("panocal", {}), r.get("colmap")
        n = r["sets"]
        if "error" not in pc:
            sm = pc["summary"]
            print(f"{n} sets {r['kind']}, panocal: per-set stage {pc['t_sets']:.1f} s ({pc['per_set_s']:.2f} s a set on one worker, "
                  f"median; {pc['points_per_set']:.0f} points a set; tree peak {pc['sets_tree_mb']:.0f} MB, a worker "
                  f"{pc['sets_worker_mb']:.0f} MB), mapping stage {pc['t_map']:.1f} s "
                  f"({', '.join(f'{k} {v:.1f}' for k, v in sm['timings_s'].items())}; peak {pc['map_peak_mb']:.0f} MB, "
                  f"{pc['map_base_mb']:.0f} MB before it); {sm['landmarks']} landmarks, {sm['loops']} loop closure(s); "
                  f"points {_fmt(pc.get('point_err_first_m'), '.1f', 1e3)} mm moved by the first set's true pose "
                  f"instead of the trajectory's alignment"
                  + (f"; failed sets: {pc['failed'][:3]}" if pc["failed"] else ""))
        if cm is not None and "error" not in cm:
            ts = ", ".join(f"{k} {v:.1f}" for k, v in cm["t"].items() if k != "total")
            print(f"{n} sets {r['kind']}, pycolmap: {ts} s; {cm['images']} images, {cm['frames']} frames, {cm['rigs']} rig(s); "
                  f"{cm['pairs']} image pairs matched, {cm['verified_pairs']} verified; "
                  f"ATE after a similarity {_fmt(cm.get('ate_sim_m'), '.1f', 1e3)} mm; {'; '.join(cm['notes'])}; "
                  f"panoramas {cm['W']} x {cm['H']} prepared in {cm['t_prep']:.1f} s (not counted)")
        elif cm is not None:
            print(f"{n} sets {r['kind']}, pycolmap: {cm['error']}")
    ok = [r for r in results if "error" not in r.get("panocal", {"error": 1})]
    big_ok = max(ok, key=lambda r: r["sets"], default=None)
    same = [r for r in ok if big_ok is not None and r["kind"] == big_ok["kind"] and r["sets"] < big_ok["sets"]]
    if same:
        a, b = min(same, key=lambda r: r["sets"]), big_ok
        pa, pb = a["panocal"], b["panocal"]
        print(f"growth {a['sets']} -> {b['sets']} sets of the {b['kind']} ({b['sets'] / a['sets']:.1f}x): per-set stage "
              f"{pb['t_sets'] / pa['t_sets']:.2f}x, mapping stage {pb['t_map'] / pa['t_map']:.2f}x, mapping peak "
              f"memory {pb['map_peak_mb'] / pa['map_peak_mb']:.2f}x ({pa['map_peak_mb']:.0f} -> {pb['map_peak_mb']:.0f} MB; "
              f"above the process's {pa['map_base_mb']:.0f} MB before it: {pa['map_peak_mb'] - pa['map_base_mb']:.0f} -> "
              f"{pb['map_peak_mb'] - pb['map_base_mb']:.0f} MB)")
    if curve:
        print()
        print(f"mapping stage alone (build_map), first N sets of the {big['sets']}-set {big['kind']}:")
        print(f"{'sets':>5s} {'set points':>10s} {'landmarks':>9s} {'obs':>8s} {'time s':>7s} {'s/set':>6s} "
              f"{'peak MB':>8s} {'above MB':>8s}")
        for c in curve:
            if "error" in c:
                print(f"curve failed: {c['error']}")
                continue
            print(f"{c['sets']:5d} {c['set_points']:10d} {c['landmarks']:9d} {c['observations']:8d} {c['seconds']:7.1f} "
                  f"{c['seconds'] / c['sets']:6.3f} {c['peak_mb']:8.0f} {c['peak_mb'] - c['base_mb']:8.0f}")
    # the headline
    if not ok:
        print("map: panocal failed on every session")
        return
    b = big_ok
    pb, cb = b["panocal"], b.get("colmap")
    line = (f"map: {b['sets']} sets ({b['kind']}, {b['path_m']:.0f} m): panocal {100 * pb['registered'] / b['sets']:.0f}% "
            f"registered, ATE {_fmt(pb['ate_rel'], '.3f', 100)}% of path ({_fmt(pb['ate_m'], '.0f', 1e3)} mm), scale "
            f"{_fmt(pb['scale_err'], '.2f', 100)}%, points {_fmt(pb.get('point_err_m'), '.0f', 1e3)} mm, "
            f"{pb['total_s']:.0f} s")
    if cb is not None and "error" not in cb and cb.get("used"):
        line += (f"; {cb['total_s'] / pb['total_s']:.1f}x faster than pycolmap {cb['used']} "
                 f"({100 * cb['registered'] / b['sets']:.0f}% registered, ATE {_fmt(cb['ate_rel'], '.3f', 100)}% rigid, "
                 f"{_fmt(cb.get('ate_sim_m'), '.0f', 1e3)} mm after a similarity, scale {_fmt(cb['scale_err'], '.2f', 100)}%, "
                 f"{cb['total_s']:.0f} s)")
    elif cb is not None:
        line += "; pycolmap did not map it (see above)"
    print(line)


if __name__ == "__main__":
    main()
