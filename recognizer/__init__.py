"""recognizer: the seed's key-pose / max-min features and DE random forest (numpy + numba only).

Importing it also points numba's kernel cache at the user cache folder with relocatable
entries (`recognizer.cache.configure_numba`: ``NUMBA_CACHE_DIR`` and
``NUMBA_CACHE_LOCATOR_CLASSES``, unless set), before any kernel module imports numba.

Importing it asks numba for a fork-safe threading layer (``NUMBA_THREADING_LAYER=forksafe``:
TBB when installed, else numba's workqueue) unless the user chose one: the OpenMP layer of
numba's wheels (GNU libgomp) aborts a child forked after a parallel kernel ran (see `harsim`).
The package's own batch kernels do not use that layer (`recognizer.threads`).
"""
import os as _os

_os.environ.setdefault("NUMBA_THREADING_LAYER", "forksafe")

from .cache import configure_numba as _configure_numba  # noqa: E402

_configure_numba()

__version__ = "0.1.0"

# the one error type of every bad model / forest / fall-parameter / agent file (recognizer.validate)
from .validate import ModelFileError, ModelFileNotFoundError  # noqa: E402

__all__ = ["ModelFileError", "ModelFileNotFoundError", "__version__"]
