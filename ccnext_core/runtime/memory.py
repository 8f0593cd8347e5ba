"""The C heap between forwards and after a lifecycle cleanup (glibc; elsewhere these do little).

* ``retain_freed_memory``: a forward at 1280x384 frees dozens of buffers of 4-32 MiB. glibc gives such
  blocks back to the kernel (mmap'd, or the heap's top trimmed), so the next forward takes them again
  as fresh pages the kernel must zero and fault in one by one: 65 000 minor faults and about a fifth of
  the fused fp32 forward (853 against 674 ms, 2 threads, AMD EPYC; docs/BENCHMARKS.md). Raising
  glibc's mmap and trim thresholds keeps them in the heap for the next forward. The resident size
  then stays at the forward's peak between forwards, which it reaches every pair anyway.
* ``release_freed_memory``: dropping the last reference to a network frees its tensors inside the
  process, but glibc keeps freed heap pages in its arenas, so the resident size stays as it was while
  the node is unconfigured. It collects cycles and asks glibc to return free pages (``malloc_trim``,
  which ignores the trim threshold above); elsewhere (no glibc) it only collects.
"""

from __future__ import annotations

import ctypes
import ctypes.util
import gc

# mallopt parameters of glibc's malloc.h
_M_TRIM_THRESHOLD, _M_TOP_PAD, _M_MMAP_THRESHOLD = -1, -2, -3
# Blocks up to this size stay in the heap when freed (mallopt takes an int: at most 2 GiB - 1). The
# faithful network's largest map at 1280x384 is 240 MiB; the fused path's are 32 MiB and less.
RETAINED_BLOCK_BYTES = 1 << 30
# A thread's arena (the node computes in a thread of its own) is made of heaps of at most 64 MiB, and glibc
# unmaps a heap that becomes wholly free unless the top pad exceeds what that gives back, whatever the trim
# threshold: a node forward at 640x192 faulted 7 700-17 900 pages that way. Twice the heap size keeps them.
# The pad is address space reserved on growth, not memory: pages count only when touched.
_TOP_PAD_BYTES = 128 << 20


def _glibc_function(name: str) -> ctypes._CFuncPtr | None:
    """The C library's function ``name`` where the C library is glibc, else None."""
    library = ctypes.util.find_library("c")
    if library is None:
        return None
    try:
        c = ctypes.CDLL(library)
        if not callable(getattr(c, "gnu_get_libc_version", None)):  # musl has a mallopt that does nothing
            return None
        return getattr(c, name)
    except (OSError, AttributeError):  # not glibc (musl, macOS)
        return None


def retain_freed_memory(block_bytes: int = RETAINED_BLOCK_BYTES) -> bool:
    """Keep freed blocks of up to ``block_bytes`` in this process's heaps for reuse instead of giving
    them back to the kernel (glibc's mmap and trim thresholds and its top pad, process-wide, for every
    thread's arena). True when glibc took the settings; False elsewhere (nothing changed)."""
    mallopt = _glibc_function("mallopt")
    if mallopt is None:
        return False
    mallopt.argtypes, mallopt.restype = [ctypes.c_int, ctypes.c_int], ctypes.c_int
    value = max(1, min(int(block_bytes), 2**31 - 1))
    return all([mallopt(_M_MMAP_THRESHOLD, value), mallopt(_M_TRIM_THRESHOLD, value),
                mallopt(_M_TOP_PAD, _TOP_PAD_BYTES)])


def release_freed_memory() -> bool:
    """Collect garbage and trim the C heap; True when the C library trimmed (glibc)."""
    gc.collect()
    trim = _glibc_function("malloc_trim")
    if trim is None:
        return False
    trim.argtypes, trim.restype = [ctypes.c_size_t], ctypes.c_int
    trim(0)
    return True
