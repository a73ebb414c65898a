"""Where the tests and benchmarks find their data.

:data:`SHARED`: the shared third-party data (never copied into the repo): ``$PANOCAL_SHARED`` if
set, else the ``shared`` folder beside the checkout. :data:`FIXTURES`: the repository's own small
test files (``fixtures/``).
"""

import os
from pathlib import Path

SHARED = Path(os.environ.get("PANOCAL_SHARED", Path(__file__).resolve().parents[1].parent / "shared"))
FIXTURES = Path(__file__).resolve().parents[1] / "fixtures"
