"""``python -m recognizer``: the ``recognizer`` command line."""

import sys

from .cli import main

sys.exit(main())
