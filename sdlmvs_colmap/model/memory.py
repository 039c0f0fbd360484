"""CPU allocator policy for the network's large, short-lived tensors.

glibc serves an allocation above its mmap threshold (128 KiB, adapting up to 32 MiB) with
fresh pages from ``mmap`` and unmaps them on ``free``, so every cost volume of every forward
pass is page-faulted and zeroed again: about 570 000 page faults (2.3 GB) per 768 x 384
view at 3 views. With the mmap and trim thresholds raised, freed buffers stay in the heap
and the next op reuses them (about 5 000 faults). The process keeps its peak memory after
inference instead of handing it back to the system; set ``SDLMVS_MALLOC_TUNING=0`` to
leave glibc's defaults alone.
"""
from __future__ import annotations

import ctypes
import os
import sys

from .. import logger

_M_TRIM_THRESHOLD, _M_MMAP_THRESHOLD = -1, -3
_applied: bool | None = None


def reuse_freed_buffers() -> bool:
    """Raise glibc's mmap/trim thresholds once per process; True when they are raised."""
    global _applied
    if _applied is None:
        _applied = False
        if sys.platform.startswith("linux") and os.environ.get("SDLMVS_MALLOC_TUNING", "1") != "0":
            try:
                mallopt = ctypes.CDLL("libc.so.6").mallopt
            except (OSError, AttributeError):  # not glibc (e.g. musl)
                return False
            mmap_ok = mallopt(_M_MMAP_THRESHOLD, 1 << 30)  # up to 1 GiB from the heap
            trim_ok = mallopt(_M_TRIM_THRESHOLD, (1 << 31) - 1)  # never shrink it
            _applied = bool(mmap_ok and trim_ok)
            logger.debug("glibc malloc thresholds raised: %s", _applied)
    return _applied
