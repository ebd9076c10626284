"""``python -m qguide.cli``: the ``qguide`` command line."""

import sys

from qguide.cli import main

if __name__ == "__main__":
    sys.exit(main())
