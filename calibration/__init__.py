"""Calibration of hyperbolic catadioptric cameras from board images (``panocal.calibration``).

* :mod:`panocal.calibration.boards`: checkerboards and ChArUco boards, and the command line's board specification.
"""
