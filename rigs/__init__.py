"""Rigs: layout files, rig calibration and the rig check (``panocal.rigs``)."""
