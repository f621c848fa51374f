"""One thread pool for the parts of a capture that can run side by side.

OpenCV releases the GIL, so independent OpenCV work of one capture (the GrabCut re-cuts of its
items, the search for dish rims, the compression of its stored pictures) uses the second core of an otherwise idle
machine. Results do not depend on the order the threads run in: each task reads shared inputs
and returns its own output. Stages that are mostly NumPy gain nothing this way (they take turns
at the GIL), and on a machine busy with other captures the threads just take turns too.
"""

from __future__ import annotations

import functools
import os
from concurrent.futures import ThreadPoolExecutor


@functools.cache
def pool() -> ThreadPoolExecutor:
    # The cores this process may run on (a container's affinity), not the host's.
    return ThreadPoolExecutor(max_workers=max(2, len(os.sched_getaffinity(0))), thread_name_prefix="pipeline")
