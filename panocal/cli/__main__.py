"""``python -m panocal.cli``: the ``panocal`` command."""

import sys

from panocal.cli import main

sys.exit(main())
