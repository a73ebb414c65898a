"""``python -m panocal``: the same as the ``panocal`` command."""

import sys

from panocal.cli import main

sys.exit(main())
