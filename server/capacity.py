"""How many pipeline runs fit in this machine's memory at once.

The budget is a fraction of the memory this process may use: the cgroup limit when one is set
(a container), else the machine's physical memory. Runs are CPU-bound and mostly
single-threaded (the segmenter and a capture's GrabCut re-cuts use a second core when one is
free), so more runs than cores would only queue inside the process; the count is capped there.
"""

from __future__ import annotations

import os
from pathlib import Path


def memory_limit_bytes() -> int:
    """The cgroup (v2 or v1) memory limit if set, else physical memory."""
    physical = os.sysconf("SC_PAGE_SIZE") * os.sysconf("SC_PHYS_PAGES")
    for path in ("/sys/fs/cgroup/memory.max", "/sys/fs/cgroup/memory/memory.limit_in_bytes"):
        try:
            text = Path(path).read_text().strip()
        except OSError:
            continue
        if text.isdigit() and 0 < int(text) < physical:
            return int(text)
    return physical


def runs_that_fit(run_bytes: int, budget_fraction: float = 0.5) -> int:
    """Runs of `run_bytes` peak each that fit in budget_fraction of the memory limit (>= 1,
    <= the cores)."""
    fit = int(memory_limit_bytes() * budget_fraction // run_bytes)
    return max(1, min(fit, os.cpu_count() or 1))
