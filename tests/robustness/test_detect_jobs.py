"""``$PANOCAL_JOBS`` (the threads reading images and detecting boards) set to nonsense: one clear
line naming it, before any image is read; a good value changes nothing but the speed."""

import cv2
import numpy as np
import pytest

from panocal.calibration.detect import detection_jobs
from panocal.errors import ParameterError
from panocal.testing import assert_one_line, run_panocal


@pytest.mark.parametrize("value", ["lots", "0", "-2", "2.5", "99999"])
def test_calibrate_refuses_a_bad_panocal_jobs(tmp_path, value):
    cv2.imwrite(str(tmp_path / "a.png"), np.zeros((64, 64), np.uint8))
    res = run_panocal(tmp_path, "calibrate", "--board", "checkerboard:9x6:0.04", "a.png", "-o", "c.json",
                      env={"PANOCAL_JOBS": value})
    assert_one_line(res, "$PANOCAL_JOBS must be a whole number of threads from 1 to 1024", repr(value))
    assert not (tmp_path / "c.json").exists()


def test_panocal_jobs_sets_the_threads(monkeypatch):
    monkeypatch.setenv("PANOCAL_JOBS", " 3 ")
    assert detection_jobs() == 3
    assert detection_jobs(1) == 1  # an explicit number wins
    monkeypatch.delenv("PANOCAL_JOBS")
    assert detection_jobs() >= 1
    monkeypatch.setenv("PANOCAL_JOBS", "")
    assert detection_jobs() >= 1  # empty: as if unset
    with pytest.raises(ParameterError, match="jobs must be"):
        detection_jobs(0)
