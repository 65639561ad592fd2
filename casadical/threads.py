"""One BLAS thread inside the numeric kernels.

casadical's matrices are small (30 x 30 normal equations, 600 x 30 Jacobians): a second
OpenBLAS thread buys nothing, and on a busy machine (a study's workers, Dask, a user's own
threads) threads spinning on the same cores made one calibration 3 to 15 times slower.
threadpoolctl is the well-kept way to set the limit for the block only and give the
user's setting back after it.
"""

from __future__ import annotations

import threading
from contextlib import AbstractContextManager

from threadpoolctl import ThreadpoolController

_CONTROLLER: ThreadpoolController | None = None
_LOCK = threading.Lock()


def single_blas_thread() -> AbstractContextManager[object]:
    """A context in which BLAS runs on one thread (about 15 us to enter)."""
    global _CONTROLLER
    with _LOCK:
        if _CONTROLLER is None:  # made once: it looks for the loaded BLAS libraries
            _CONTROLLER = ThreadpoolController()
    return _CONTROLLER.limit(limits=1, user_api="blas")
