"""What the catalogue tests add (test_catalog.py, test_catalog_concurrency.py): a synthetic session
of 2 sets, a recalibration of its camera b, and an output reprocessed with it."""

from pathlib import Path

import pytest

from panocal.io import load_calibration, save_calibration
from panocal.reprocess import ReprocessOptions, reprocess
from panocal.reprocess.synthetic import synthetic_session


def catalog_items(root: Path, size: int, metadata: dict):
    """Yields ``(session, recalibration, output)`` under ``root`` (``size`` px images; the
    recalibration's ``metadata``), with the panorama cache in ``root`` while it is alive."""
    with pytest.MonkeyPatch.context() as mp:
        mp.setenv("PANOCAL_CACHE", str(root / "cache"))
        session = synthetic_session(root / "take7", sets=2, size=size, seed=3)
        cal = load_calibration(session / "calib" / "b.json")
        cal.metadata = metadata
        recal = save_calibration(root / "b-recal.json", cal)
        reprocess([session], root / "out", executor="inline", options=ReprocessOptions(panoramas=False),
                  calib_files=[recal], report=False)
        yield session, recal, root / "out" / "take7"
