"""File formats: calibration files (:mod:`panocal.io.calibfile`)."""

from panocal.io.calibfile import FORMAT_VERSION, Calibration, load_calibration, save_calibration

__all__ = ["FORMAT_VERSION", "Calibration", "load_calibration", "save_calibration"]
