"""recognizer: the seed's key-pose / max-min features and DE random forest (numpy + numba only).

Importing it asks numba for a fork-safe threading layer (``NUMBA_THREADING_LAYER=forksafe``:
TBB when installed, else numba's workqueue) unless the user chose one: the OpenMP layer of
numba's wheels (GNU libgomp) aborts a child forked after a parallel kernel ran (see `harsim`).
"""
import os as _os

_os.environ.setdefault("NUMBA_THREADING_LAYER", "forksafe")

__version__ = "0.1.0"

# the one error type of every bad model / forest / fall-parameter / agent file (recognizer.validate)
from .validate import ModelFileError, ModelFileNotFoundError  # noqa: E402

__all__ = ["ModelFileError", "ModelFileNotFoundError", "__version__"]
