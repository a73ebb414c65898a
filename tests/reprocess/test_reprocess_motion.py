"""Reprocessing a moving synthetic session: each set's cloud (in its own rig frame) is measured
against the true surfaces at the set's true pose, so its median surface error is as small as a
static session's (before, the rig frame was taken for the world frame: errors of metres)."""

import json
import os

import numpy as np
import pytest

from panocal.reprocess import reprocess
from panocal.reprocess.jobs import SUMMARY, set_dir
from panocal.reprocess.runner import ground_truth_of
from panocal.reprocess.synthetic import synthetic_session
from panocal.session import SessionReader

SIZE = 256


@pytest.fixture(scope="module")
def runs(tmp_path_factory):
    """A 2-set static session and a 2-set moving (loop) session of the same seed, reprocessed inline."""
    root = tmp_path_factory.mktemp("reprocess-motion")
    old = os.environ.get("PANOCAL_CACHE")
    os.environ["PANOCAL_CACHE"] = str(root / "cache")
    static = synthetic_session(root / "static", sets=2, size=SIZE, seed=0)
    moving = synthetic_session(root / "moving", sets=2, size=SIZE, seed=0, motion="loop")
    out = {"static": reprocess([static], root / "out", executor="inline")[0],
           "moving": reprocess([moving], root / "out", executor="inline")[0], "root": root, "moving_path": moving}
    yield out
    if old is None:
        os.environ.pop("PANOCAL_CACHE", None)
    else:
        os.environ["PANOCAL_CACHE"] = old


def _errors(run):
    return [json.loads((set_dir(run.plan.out, r.index) / SUMMARY).read_text())["median_error_m"] for r in run.results]


def test_a_moving_sets_surface_error_is_as_small_as_a_static_ones(runs):
    static, moving = _errors(runs["static"]), _errors(runs["moving"])
    assert all(r.status == "done" for r in runs["moving"].results)
    assert None not in moving and None not in static
    # at 256 px a static set's median point is ~5 cm off the true surfaces; a moving set's must be
    # too (measured as if the rig stood at the origin, it was 0.5 to 1 m)
    assert max(moving) < 0.1, moving
    assert np.median(moving) < 1.5 * np.median(static) + 0.01, (moving, static)


def test_each_job_carries_its_own_true_pose_and_the_record_only_the_session_truth(runs):
    m = SessionReader(runs["moving_path"]).manifest
    gt = ground_truth_of(m)
    assert gt["motion"] == "loop" and gt["scene"] == {"kind": "room"} and "T_world_rig" not in gt
    jobs = runs["moving"].plan.jobs
    truth = m["metadata"]["ground_truth"]["T_world_rig"]
    for j in jobs:
        np.testing.assert_array_equal(np.array(j.ground_truth["T_world_rig"]), np.array(truth[str(j.index)]))
    record = json.loads((runs["moving"].plan.out / "reprocess.json").read_text())
    assert record["ground_truth"] == gt


def test_a_static_sessions_ground_truth_is_unchanged(runs):
    assert runs["static"].plan.ground_truth == {"synthetic_seed": 0}
    assert all(j.ground_truth == {"synthetic_seed": 0} for j in runs["static"].plan.jobs)


def test_without_evaluate_the_sets_are_the_same_and_not_measured(runs, tmp_path):
    """``--no-evaluate`` (ReprocessOptions(evaluate=False)): the same points, no truth measurement."""
    from panocal.reprocess.jobs import POINTS, ReprocessOptions

    plain = reprocess([runs["moving_path"]], tmp_path / "out", executor="inline",
                      options=ReprocessOptions(evaluate=False))[0]
    assert _errors(plain) == [None, None] and all(e is not None for e in _errors(runs["moving"]))
    for r in plain.results:
        a = (set_dir(plain.plan.out, r.index) / POINTS).read_bytes()
        assert a == (set_dir(runs["moving"].plan.out, r.index) / POINTS).read_bytes()
        timings = json.loads((set_dir(plain.plan.out, r.index) / SUMMARY).read_text())["timings_s"]
        assert "evaluate" not in timings
