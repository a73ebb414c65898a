"""Calibration of hyperbolic catadioptric cameras from board images (``panocal.calibration``).

* :mod:`~panocal.calibration.boards`: checkerboards and ChArUco boards, and the command line's board specification;
* :mod:`~panocal.calibration.detect`: finding boards through the mirror (raw image, perspective views);
* :mod:`~panocal.calibration.fit`: the least-squares fit, datasheet priors, uncertainties;
* :mod:`~panocal.calibration.calibrate`: the pipeline from images to a :class:`~panocal.calibration.result.CalibResult`;
* :mod:`~panocal.calibration.report` and :mod:`~panocal.calibration.export`: the HTML report, OpenCV and COLMAP exports.
"""
