"""``python -m harsim``: the ``harsim`` command line."""

import sys

from harsim.cli import main

sys.exit(main())
