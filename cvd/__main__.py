"""``python -m cvd`` is the ``cvd`` command (batch workers run it this way)."""

import sys

from .cli import main

if __name__ == "__main__":  # spawned worker processes import this module too
    sys.exit(main())
