"""Wall-clock timing of named stages into a dict of milliseconds (the planner step's per-stage split)."""

from __future__ import annotations

import time
from contextlib import contextmanager
from typing import Dict, Iterator, Optional


@contextmanager
def timed(timings_ms: Optional[Dict[str, float]], stage: str) -> Iterator[None]:
    """Add the wall time [ms] of the ``with`` block to ``timings_ms[stage]`` (nothing when ``timings_ms`` is None)."""
    if timings_ms is None:
        yield
        return
    start = time.perf_counter()
    try:
        yield
    finally:
        timings_ms[stage] = timings_ms.get(stage, 0.0) + (time.perf_counter() - start) * 1000.0
