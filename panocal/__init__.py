"""panocal: calibration, panoramas and multi-view reconstruction for rigs of hyperbolic catadioptric cameras."""

__version__ = "0.1.0"
