"""Offline reprocessing: the per-set job, resumability, the executors (inline, process pool, a local
Dask cluster), workers that die, the CLI's one-line errors."""

import json
import os
import shutil

import numpy as np
import pytest

from panocal.cli import main
from panocal.errors import PanocalError, RigCheckError
from panocal.reconstruct.export import read_ply
from panocal.reprocess import ReprocessOptions, make_executor, reprocess, set_dir
from panocal.reprocess.jobs import DONE, POINTS, SUMMARY, sha256_file
from panocal.reprocess.synthetic import synthetic_session

SIZE = 256
N_SETS = 3


@pytest.fixture(scope="module")
def env(tmp_path_factory):
    """A 3-set session of the vertical-square rig at 256 px (ground truth known), the remap-table
    cache in a temporary folder (workers inherit it), and the inline run as the reference."""
    root = tmp_path_factory.mktemp("reprocess")
    old = os.environ.get("PANOCAL_CACHE")
    os.environ["PANOCAL_CACHE"] = str(root / "cache")
    from panocal.capture.synthetic import synthetic_rig

    _, world = synthetic_rig("vertical-square", size=SIZE, seed=0)
    session = synthetic_session(root / "take1", sets=N_SETS, size=SIZE, seed=0, world=world)
    runs = reprocess([session], root / "inline", executor="inline")
    yield {"root": root, "world": world, "session": session, "inline": runs[0]}
    if old is None:
        os.environ.pop("PANOCAL_CACHE", None)
    else:
        os.environ["PANOCAL_CACHE"] = old


@pytest.fixture(scope="module")
def dask_ex(env):
    """One local Dask cluster (2 worker processes) for the Dask tests."""
    pytest.importorskip("distributed")
    ex = make_executor("dask", workers=2)
    yield ex
    ex.close()


def _digests(run):
    return {r.index: r.result_sha256 for r in run.results}


def _complete(run, ref):
    """Every set finished, with the reference's results. A set that had finished but whose result had
    not come back from the worker that died is run again and finds its outputs complete: skipped."""
    statuses = [r.status for r in run.results]
    return set(statuses) <= {"done", "skipped"} and len(statuses) == N_SETS and _digests(run) == _digests(ref)


def _points(out, index):
    return read_ply(set_dir(out, index) / POINTS)


def test_inline_run_writes_every_set_and_the_report(env):
    run = env["inline"]
    out = run.plan.out
    assert [r.status for r in run.results] == ["done"] * N_SETS
    for r in run.results:
        d = set_dir(out, r.index)
        assert sorted(p.name for p in (d / "panoramas").iterdir()) == ["a.png", "b.png", "c.png", "d.png"]
        s = json.loads((d / SUMMARY).read_text())
        assert s["points"] == r.points == len(_points(out, r.index)) >= 100
        assert s["rig_check"] == "passed" and s["cameras"] == ["a", "b", "c", "d"]
        assert 0 < s["median_error_m"] < 0.1  # against the synthetic scene's true surfaces
        done = json.loads((d / DONE).read_text())
        assert done["outputs"][POINTS] == sha256_file(d / POINTS)
        assert set(done["inputs"]) >= {"images", "calibrations", "rig_layout", "options", "all"}
    assert len({r.result_sha256 for r in run.results}) == N_SETS  # each set's noise of its own
    rec = json.loads((out / "reprocess.json").read_text())
    assert rec["counts"] == {"done": N_SETS, "skipped": 0, "failed": 0} and rec["set_range"] == [0, N_SETS - 1]
    assert set(rec["calibrations"]) == {"a", "b", "c", "d"} and (out / "calib" / "a.json").is_file()
    page = (out / "report.html").read_text()
    assert "points_per_set.png" in page and "cloud_top.png" in page and "median error mm" in page
    assert (out / "points_per_set.png").stat().st_size > 1000 and (out / "cloud_top.png").stat().st_size > 1000


def test_rerun_skips_finished_sets_and_reruns_changed_ones(env):
    out_root = env["root"] / "resume"
    shutil.copytree(env["root"] / "inline", out_root)
    out = out_root / "take1"
    again = reprocess([env["session"]], out_root, executor="inline")[0]
    assert [r.status for r in again.results] == ["skipped"] * N_SETS
    assert _digests(again) == _digests(env["inline"])
    # a damaged output: that set alone is recomputed, to the same result
    ply = set_dir(out, 1) / POINTS
    data = bytearray(ply.read_bytes())
    data[-3] ^= 0xFF
    ply.write_bytes(bytes(data))
    # a set whose run was killed before done.json: recomputed
    (set_dir(out, 2) / DONE).unlink()
    again = reprocess([env["session"]], out_root, executor="inline")[0]
    assert [r.status for r in again.results] == ["skipped", "done", "done"]
    assert _digests(again) == _digests(env["inline"])
    # other options: every set is recomputed
    changed = reprocess([env["session"]], out_root, executor="inline",
                        options=ReprocessOptions(min_views=2, panoramas=False))[0]
    assert [r.status for r in changed.results] == ["done"] * N_SETS
    assert all(r.points > e.points for r, e in zip(changed.results, env["inline"].results))  # two-view tracks too
    # --redo recomputes even what matches
    redo = reprocess([env["session"]], out_root, executor="inline", options=ReprocessOptions(min_views=2,
                                                                                              panoramas=False),
                     redo=True)[0]
    assert [r.status for r in redo.results] == ["done"] * N_SETS and _digests(redo) == _digests(changed)


def _in_worker(_):
    from panocal.reprocess.executors import in_worker

    return in_worker()


def test_a_pool_worker_knows_it_is_one_and_runs_its_set_on_one_thread():
    """Each worker runs a set's cameras on one thread (the workers are the parallelism); this process,
    the inline executor's, keeps one thread per camera."""
    from panocal.reprocess.executors import in_worker

    with make_executor("process", workers=1) as ex:
        assert [r for _, r, _ in ex.run(_in_worker, [0, 1])] == [True, True]
    with make_executor("inline") as ex:
        assert [r for _, r, _ in ex.run(_in_worker, [0])] == [False]
    assert not in_worker()


def test_process_pool_gives_identical_results_and_reruns_a_killed_workers_set(env):
    ex = make_executor("process", workers=2)
    try:
        run = reprocess([env["session"]], env["root"] / "process", executor=ex)[0]
        assert [r.status for r in run.results] == ["done"] * N_SETS
        assert _digests(run) == _digests(env["inline"])
        assert len({r.worker for r in run.results}) == 2  # both workers took sets
        for i in range(N_SETS):
            assert np.array_equal(_points(run.plan.out, i), _points(env["inline"].plan.out, i))
        # set 1 kills its worker once: the pool is recreated, the set rerun, the results the same
        marker = env["root"] / "kill-process"
        run = reprocess([env["session"]], env["root"] / "process-killed", executor=ex, crash_once=(1, str(marker)))[0]
        assert marker.exists() and ex.restarts == 1 and _complete(run, env["inline"])
    finally:
        ex.close()


def test_dask_local_cluster_gives_identical_results(env, dask_ex):
    run = reprocess([env["session"]], env["root"] / "dask", executor=dask_ex)[0]
    assert run.executor.startswith("dask (local cluster), 2 workers")
    assert [r.status for r in run.results] == ["done"] * N_SETS and _digests(run) == _digests(env["inline"])
    for i in range(N_SETS):
        assert np.array_equal(_points(run.plan.out, i), _points(env["inline"].plan.out, i))


def test_dask_reruns_the_set_of_a_worker_that_dies(env, dask_ex):
    # a set that kills its worker process once (mid-set): Dask reschedules it
    marker = env["root"] / "kill-dask"
    run = reprocess([env["session"]], env["root"] / "dask-crash", executor=dask_ex, crash_once=(2, str(marker)))[0]
    assert marker.exists() and _complete(run, env["inline"])
    # a worker killed from outside while sets are running (os.kill of a pid from client.run)
    killed = []

    def kill_one(result):
        if not killed:
            pids = dask_ex.worker_pids()
            victim = next(pid for addr, pid in sorted(pids.items()) if pid != os.getpid())
            os.kill(victim, 9)
            killed.append(victim)

    dask_ex.client.wait_for_workers(2, timeout=60)
    run = reprocess([env["session"]], env["root"] / "dask-killed", executor=dask_ex, on_result=kill_one,
                    redo=True)[0]
    assert killed and _complete(run, env["inline"])
    dask_ex.client.wait_for_workers(2, timeout=60)  # the nanny brought it back


def test_cli_with_a_running_dask_scheduler_and_the_catalogue(env, dask_ex, capsys):
    addr = dask_ex.cluster.scheduler_address.replace("tcp://", "dask://")
    out, db = env["root"] / "cli-dask", env["root"] / "cat.sqlite"
    assert main(["reprocess", str(env["session"]), "-o", str(out), "--executor", addr, "--catalog", str(db)]) == 0
    text = capsys.readouterr().out
    assert "take1: 3 sets: 3 processed, 0 already done, 0 failed" in text and "report:" in text
    rec = json.loads((out / "take1" / "reprocess.json").read_text())
    assert rec["executor"].startswith("dask (tcp://127.0.0.1")
    assert [s["result_sha256"] for s in rec["sets"]] == [_digests(env["inline"])[i] for i in range(N_SETS)]
    from panocal.catalog import Catalog

    with Catalog(db) as cat:
        assert [o["path"] for o in cat.list("outputs")] == [str(out / "take1")]
        assert cat.list("sessions")[0]["path"] == str(env["session"])


def test_cli_one_line_errors(env, tmp_path, capsys):
    # a missing session
    assert main(["reprocess", str(tmp_path / "nope"), "-o", str(tmp_path / "o")]) == 1
    err = capsys.readouterr().err.strip().splitlines()
    assert err == [f"panocal: {tmp_path / 'nope'}: no such session folder"]
    # a damaged image: the session is refused with verify's line naming the segment
    bad = tmp_path / "bad"
    shutil.copytree(env["session"], bad)
    seg = bad / "segments" / "000000.mcap"
    data = bytearray(seg.read_bytes())
    data[len(data) // 2] ^= 0xFF
    seg.write_bytes(bytes(data))
    assert main(["reprocess", str(bad), "-o", str(tmp_path / "o"), "--executor", "inline"]) == 1
    err = capsys.readouterr().err.strip().splitlines()
    assert len(err) == 1 and err[0].startswith(f"panocal: {bad}: segments/000000.mcap: ") and "repair" in err[0]
    # an unknown executor
    assert main(["reprocess", str(env["session"]), "-o", str(tmp_path / "o"), "--executor", "spark"]) == 1
    assert capsys.readouterr().err.strip() == ("panocal: unknown executor 'spark' (expected inline, process, dask, "
                                               "dask://HOST:PORT)")


def test_rig_check_failure_stops_unless_forced(env, tmp_path, capsys):
    from panocal.geometry.poses import T_from_R_t, rot_x
    from panocal.io import load_calibration, save_calibration

    cal = load_calibration(env["session"] / "calib" / "b.json")
    cal.T_rig_cam = cal.T_rig_cam @ T_from_R_t(rot_x(np.radians(1.5)), np.zeros(3))
    tilted = save_calibration(tmp_path / "b.json", cal)
    args = ["reprocess", str(env["session"]), "-o", str(tmp_path / "o"), "--executor", "inline", "--calib", str(tilted)]
    assert main(args) == 1
    err = capsys.readouterr().err.strip().splitlines()
    assert len(err) == 1 and err[0].startswith("panocal: take1: rig check FAILED for vertical-square: b ")
    assert "--force" in err[0]
    with pytest.raises(RigCheckError):
        reprocess([env["session"]], tmp_path / "o", executor="inline", calib_files=[tilted])
    assert main(args + ["--force", "--no-panoramas"]) == 0
    io = capsys.readouterr()
    assert "going on (--force)" in io.err
    s = json.loads((set_dir(tmp_path / "o" / "take1", 0) / SUMMARY).read_text())
    assert s["rig_check"] == "failed"
    rec = json.loads((tmp_path / "o" / "take1" / "reprocess.json").read_text())
    assert rec["calibrations"]["b"]["source"] == str(tilted) and not rec["rig_check"]["ok"]


def test_a_failed_set_is_named_and_sets_the_exit_status(env, tmp_path, capsys):
    session = synthetic_session(tmp_path / "gaps", sets=2, size=SIZE, seed=0, world=env["world"],
                                drop={1: ("b", "c", "d")})
    assert main(["reprocess", str(session), "-o", str(tmp_path / "o"), "--executor", "inline"]) == 1
    io = capsys.readouterr()
    lines = [ln for ln in io.err.splitlines() if ln.startswith("failed:")]
    assert lines == ["failed: gaps: set 1: needs images of two or more calibrated cameras, has a (missing: b, c, d)"]
    assert "gaps: 2 sets: 1 processed, 0 already done, 1 failed" in io.out
    page = (tmp_path / "o" / "gaps" / "report.html").read_text()
    assert '<td class="bad">failed</td>' in page
    assert not (set_dir(tmp_path / "o" / "gaps", 1) / DONE).exists()


def test_two_sessions_of_one_name_are_refused(env, tmp_path):
    other = tmp_path / "elsewhere" / "take1"
    shutil.copytree(env["session"], other)
    with pytest.raises(PanocalError, match="two sessions named 'take1'"):
        reprocess([env["session"], other], tmp_path / "o", executor="inline", verify=False)
