"""The C heap between forwards and after a lifecycle cleanup (glibc; elsewhere these do little).

* ``retain_freed_memory``: a forward at 1280x384 frees dozens of buffers of 4-32 MiB. glibc gives such
  blocks back to the kernel (mmap'd, or the heap's top trimmed), so the next forward takes them again
  as fresh pages the kernel must zero and fault in one by one: 65 000 minor faults, and the fused fp32
  forward took 642 ms against 541 retained (2 threads, AMD EPYC; docs/BENCHMARKS.md). Inside the node,
  which computes in a thread of its own, 30 000-43 000 faults per 640x192 forward. Raising
  glibc's mmap and trim thresholds keeps them in the heap for the next forward. The resident size
  then stays at the forward's peak between forwards, which it reaches every pair anyway.
* ``release_freed_memory``: dropping the last reference to a network frees its tensors inside the
  process, but glibc keeps freed heap pages in its arenas, so the resident size stays as it was while
  the node is unconfigured. It collects cycles and asks glibc to return free pages (``malloc_trim``,
  which ignores the trim threshold above); elsewhere (no glibc) it only collects. ``malloc_trim`` leaves
  the free top of a thread's arena (the node's compute thread) in place: only a ``free`` in that arena
  returns it, with the top pad and trim threshold then in force. So a release ends the retention
  (glibc's default pad and trim threshold; the next CPU backend retains again) and frees a block in the
  calling thread's arena and in a few short-lived threads' (the arenas of threads that ended): with the
  retention's 128 MiB pad a thread's freed 160 MiB kept 48 MiB resident after a release.
  ``release_this_threads_arena`` does the same for a thread about to end (``ThreadBoundBackend``'s at its
  close), whose arena a release running while it lives cannot reach.
"""

from __future__ import annotations

import ctypes
import ctypes.util
import functools
import gc
import threading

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
# glibc's own mmap threshold, trim threshold and top pad as a process starts (mallopt(3)). A block_bytes below
# the first would map more blocks afresh than glibc does, the opposite of retaining.
_GLIBC_DEFAULT_BYTES = 128 << 10
# A free of at least this much runs glibc's trim of the arena it belongs to (FASTBIN_CONSOLIDATION_THRESHOLD
# is 64 KiB); below the default mmap threshold, so it comes from the arena and not from mmap.
_TRIGGER_BYTES = 96 << 10
# Short-lived threads that each free a block in an arena of their own: a new thread takes an arena that no
# live thread holds (the one a thread that ended left) before it makes a new one.
_TRIM_THREADS = 4
_lock = threading.Lock()
_retained_bytes: int | None = None   # what retain_freed_memory set, until a release ends it


@functools.lru_cache(maxsize=1)
def _c_library() -> ctypes.CDLL | None:
    """The C library where it is glibc, else None; looked up once (find_library runs ldconfig)."""
    try:
        library = ctypes.util.find_library("c")
        if library is None:
            return None
        c = ctypes.CDLL(library)
        if not callable(getattr(c, "gnu_get_libc_version", None)):  # musl has a mallopt that does nothing
            return None
        return c
    except (OSError, AttributeError):  # not glibc (musl, macOS), or no ldconfig/gcc to find it with
        return None


def _glibc_function(name: str) -> ctypes._CFuncPtr | None:
    """The C library's function ``name`` where the C library is glibc and has it, else None."""
    c = _c_library()
    try:
        return None if c is None else getattr(c, name)
    except AttributeError:   # a glibc without it
        return None


def _mallopt() -> ctypes._CFuncPtr | None:
    mallopt = _glibc_function("mallopt")
    if mallopt is not None:
        mallopt.argtypes, mallopt.restype = [ctypes.c_int, ctypes.c_int], ctypes.c_int
    return mallopt


def retain_freed_memory(block_bytes: int = RETAINED_BLOCK_BYTES) -> bool:
    """Keep freed blocks of up to ``block_bytes`` (bytes, at least 128 KiB, glibc's own threshold; more than
    2 GiB - 1 counts as that) in this process's heaps for reuse instead of giving them back to the kernel
    (glibc's mmap and trim thresholds and its top pad, process-wide, for every thread's arena). True when
    glibc took the settings; False elsewhere (nothing changed). TypeError for a non-integer, ValueError
    below 128 KiB (0 or a negative would have every block mapped afresh)."""
    if isinstance(block_bytes, bool) or not isinstance(block_bytes, int):
        raise TypeError(f"block_bytes must be an int, got {type(block_bytes).__name__}")
    if block_bytes < _GLIBC_DEFAULT_BYTES:
        raise ValueError(f"block_bytes must be at least {_GLIBC_DEFAULT_BYTES} (glibc's own threshold), "
                         f"got {block_bytes}")
    mallopt = _mallopt()
    if mallopt is None:
        return False
    global _retained_bytes
    value = min(block_bytes, 2**31 - 1)   # mallopt takes an int
    with _lock:   # not interleaved with a release's reset
        _retained_bytes = value
        return all([mallopt(_M_MMAP_THRESHOLD, value), mallopt(_M_TRIM_THRESHOLD, value),
                    mallopt(_M_TOP_PAD, _TOP_PAD_BYTES)])


def _free_a_block(started: threading.Barrier | None = None) -> None:
    """malloc and free a block in this thread's arena: glibc then trims that arena (pad and threshold now in
    force). With ``started``, the block is held until every helper has its own arena."""
    c = _c_library()
    if c is None:
        return
    c.malloc.argtypes, c.malloc.restype = [ctypes.c_size_t], ctypes.c_void_p
    c.free.argtypes, c.free.restype = [ctypes.c_void_p], None
    block = c.malloc(_TRIGGER_BYTES)
    try:
        if started is not None:
            started.wait(5)
    except threading.BrokenBarrierError:   # a helper did not start: the others trim all the same
        pass
    finally:
        c.free(block)


def _trim_thread_arenas() -> None:
    """Run glibc's trim of the calling thread's arena and of up to ``_TRIM_THREADS`` others that no live
    thread holds (each helper thread is given one of those before a new one is made)."""
    _free_a_block()
    started = threading.Barrier(_TRIM_THREADS)
    helpers = [threading.Thread(target=_free_a_block, args=(started,), name="ccnext-trim", daemon=True)
               for _ in range(_TRIM_THREADS)]
    for helper in helpers:
        try:
            helper.start()
        except RuntimeError:   # no thread to be had: trim what the others reach
            started.abort()
            break
    for helper in helpers:
        if helper.ident is not None:
            helper.join(10)


def release_freed_memory() -> bool:
    """Collect garbage and give the C heap's free pages back, every arena's; end the retention (glibc's
    default pad and trim threshold until the next ``retain_freed_memory``). True when the C library trimmed
    (glibc)."""
    gc.collect()
    trim = _glibc_function("malloc_trim")
    if trim is None:
        return False
    trim.argtypes, trim.restype = [ctypes.c_size_t], ctypes.c_int
    global _retained_bytes
    mallopt = _mallopt()
    if mallopt is not None:
        with _lock:
            _retained_bytes = None
            mallopt(_M_TOP_PAD, _GLIBC_DEFAULT_BYTES)
            mallopt(_M_TRIM_THRESHOLD, _GLIBC_DEFAULT_BYTES)
        _trim_thread_arenas()
    trim(0)
    return True


def release_this_threads_arena() -> None:
    """Give back the free top of the calling thread's arena, for a thread about to end (a backend's compute
    thread at its close): a release that runs while the thread still lives cannot reach that arena, and once
    it has ended nothing frees in it. The retention, where on, is set again at once (process-wide)."""
    mallopt = _mallopt()
    if mallopt is None:
        return
    with _lock:
        mallopt(_M_TOP_PAD, _GLIBC_DEFAULT_BYTES)
        mallopt(_M_TRIM_THRESHOLD, _GLIBC_DEFAULT_BYTES)
        try:
            _free_a_block()
        finally:
            if _retained_bytes is not None:
                mallopt(_M_TRIM_THRESHOLD, _retained_bytes)
                mallopt(_M_TOP_PAD, _TOP_PAD_BYTES)
