"""The calibration wizard (``panocal wizard``): a local web page that walks a user through
calibrating one camera or a whole rig.

- :mod:`panocal.wizard.coverage`: coverage of the mirror image (rings x sectors) and of board tilt,
  steadiness, near duplicates, and what is enough to calibrate;
- :mod:`panocal.wizard.session`: the state machine (capture, detection and job threads; actions);
- :mod:`panocal.wizard.server`: the JSON API and the static page (``static/``) on the standard
  library's ``ThreadingHTTPServer``;
- :mod:`panocal.wizard.draw`: the live view's overlay and the coverage plot;
- :mod:`panocal.wizard.synthetic_board`: a synthetic person showing a board to synthetic cameras.

>>> from panocal.wizard.coverage import Criteria
>>> Criteria().min_views
12
"""

__all__ = ["coverage", "draw", "server", "session", "synthetic_board"]
