"""File formats: calibration files (:mod:`panocal.io.calibfile`), atomic writes (:mod:`panocal.io.atomic`)."""

from panocal.io.calibfile import FORMAT_VERSION, Calibration, load_calibration, save_calibration

__all__ = ["FORMAT_VERSION", "Calibration", "load_calibration", "save_calibration"]
