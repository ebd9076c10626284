"""``python -m qguide``: the ``qguide`` command line (the same as ``python -m qguide.cli``)."""

import sys

from qguide.cli import main

if __name__ == "__main__":
    sys.exit(main())
