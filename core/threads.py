"""Thread use of the numerical libraries.

The pipeline works on small arrays (3x3 scatter matrices, banded systems of a few hundred
unknowns, 640x480 images), for which library threads cost more than they save, most of all on
a busy machine: a 900-unknown banded solve takes 0.3 ms on one BLAS thread and tens of
milliseconds on two that contend for the cores. Parallelism comes from processing captures
concurrently instead, and within one capture from OpenCV work run side by side
(server.pipeline.parallel).
"""

from __future__ import annotations

import cv2
import numpy  # noqa: F401 - loads numpy's BLAS, so that the limit below reaches it
import scipy.linalg  # noqa: F401 - and SciPy's, which may be a library of its own
from threadpoolctl import threadpool_limits

_limits = None


def limit_numeric_threads() -> None:
    """Run BLAS (OpenBLAS, MKL) and OpenCV single-threaded in this process, from now on."""
    global _limits
    if _limits is None:
        _limits = threadpool_limits(limits=1, user_api="blas")
        cv2.setNumThreads(1)
