"""Where the tests and benchmarks find the shared third-party data (never copied into the repo).

``$PANOCAL_SHARED`` if set, else the ``shared`` folder beside the checkout.
"""

import os
from pathlib import Path

SHARED = Path(os.environ.get("PANOCAL_SHARED", Path(__file__).resolve().parents[1].parent / "shared"))
