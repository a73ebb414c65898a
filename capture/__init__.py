"""Capture: camera and trigger drivers, synchronised rig capture, recorded sessions (``panocal.capture``)."""
