"""``python -m harsim``: the ``harsim`` command line."""

import sys

from .cli import main

sys.exit(main())
