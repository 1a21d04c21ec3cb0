"""``python -m cvd`` is the ``cvd`` command (batch workers run it this way)."""

import sys

from .cli import main

sys.exit(main())
