"""Give memory freed by Python objects back to the operating system (a lifecycle cleanup).

Dropping the last reference to a network frees its tensors inside the process, but glibc keeps
freed heap pages in its arenas, so the resident size stays as it was while the node is
unconfigured. `release_freed_memory` collects cycles and asks glibc to return free pages
(`malloc_trim`); elsewhere (no glibc) it only collects.
"""

from __future__ import annotations

import ctypes
import ctypes.util
import gc


def release_freed_memory() -> bool:
    """Collect garbage and trim the C heap; True when the C library trimmed (glibc)."""
    gc.collect()
    name = ctypes.util.find_library("c")
    if name is None:
        return False
    try:
        trim = ctypes.CDLL(name).malloc_trim
    except (OSError, AttributeError):  # not glibc (musl, macOS)
        return False
    trim.argtypes, trim.restype = [ctypes.c_size_t], ctypes.c_int
    trim(0)
    return True
