"""What ``panocal calibrate`` loads: numpy and OpenCV, not scipy, nor what only pages and sessions need.

scipy's modules took 0.5 to 0.9 s to import (scipy.optimize for the solver, scipy.spatial for the
detector's KD-tree, scipy.cluster for its k-means), a third of the command on a set of 16 images;
the fit's solver (calibration/lm.py) and the detector's point-set helpers
(calibration/neighbours.py) are numpy's own, so a calibration imports none of it.
"""

import re

import pytest

from panocal.testing import SHARED, run_panocal

REAL = SHARED / "data" / "opencv_omnidir_catadioptric"


@pytest.mark.skipif(not REAL.is_dir(), reason=f"no shared images at {REAL}")
def test_the_default_calibration_of_real_images_imports_no_scipy(tmp_path):
    files = sorted(REAL.glob("*.jpg"))
    # Python's import profile (-X importtime) of the installed command, on its standard error
    res = run_panocal(tmp_path, "calibrate", "--board", "checkerboard:6x9:0.03", *files, "-o", "c.json",
                      env={"PYTHONPROFILEIMPORTTIME": "1"}, timeout=300)
    assert res.returncode == 0, res.stderr[-2000:]
    imported = re.findall(r"^import time:\s+\d+ \|\s+\d+ \|\s*(\S+)", res.stderr, flags=re.M)
    assert "numpy" in imported and "cv2" in imported          # the profile is there
    assert [m for m in imported if m.split(".")[0] == "scipy"] == []
    # Jinja2 only where a page is written, and the session format (MCAP, the writer, repair, export)
    # only where a session is read: 60 to 90 ms of every calibration of plain images
    assert [m for m in imported if m.split(".")[0] in ("jinja2", "mcap")] == []
    assert [m for m in imported if m.startswith("panocal.session.") and m != "panocal.session.inputs"] == []
    assert (tmp_path / "c.json").is_file()
