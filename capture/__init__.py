"""Capture: camera and trigger drivers, synchronised rig capture (``panocal.capture``).

- :mod:`~panocal.capture.base`: the driver and trigger-controller interfaces, and the errors (the frames and
  sets a driver hands out are :mod:`panocal.session`'s, re-exported here);
- drivers: :mod:`~panocal.capture.oak` (OAK, depthai 3), :mod:`~panocal.capture.uvc` (OpenCV),
  :mod:`~panocal.capture.raw` (RAW stills through rawpy, watch folders), :mod:`~panocal.capture.synthetic`;
- :mod:`~panocal.capture.trigger`: the serial trigger controller (protocol in ``TRIGGER_PROTOCOL.md``),
  and :mod:`~panocal.capture.fake_trigger`, a pseudo-terminal fake of it;
- :mod:`~panocal.capture.rig`: synchronised sets across a rig's cameras;
- :mod:`~panocal.capture.preflight`: the field preflight and live warnings.

Drivers are imported from their modules (``from panocal.capture.oak import OAKDriver``), so that
importing the package does not import every device library. Captures are recorded through
:class:`panocal.session.SessionWriter` (the session format is its own package, :mod:`panocal.session`).
"""
