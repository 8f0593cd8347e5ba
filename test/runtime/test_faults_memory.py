"""Fault catalogue: what the hostile pass over issue 24's retained freed memory (runtime/memory.py,
scripts/bench_freed_memory.py, the paced bare backend of scripts/bench_depth_node.py) found.

* A release after retention left a thread's arena resident: glibc's ``malloc_trim`` does not return the
  free top of a thread's arena, and the retention's 128 MiB top pad kept ``free`` from doing it (48 of
  160 MiB a thread freed stayed resident; the node computes in a thread of its own).
* ``retain_freed_memory(block_bytes)``: 0 or a negative set glibc's mmap threshold to 1 byte (every block
  mapped afresh, the opposite of retaining); a float was truncated, a string raised a bare ValueError.
* A C library lookup that raises (``find_library`` with no ldconfig and no usable temporary folder)
  escaped a CPU backend's construction.
* ``bench_freed_memory.py``: a size the network refuses (0x0, not a multiple of 32) and a worker that dies
  each gave a traceback, then hung for ever joining the other worker; Ctrl-C hung the same way.
* ``bench_depth_node.py --rate 0.01 --model-runs N`` slept 100 s before every bare forward.

Each case that changes the process-wide malloc settings runs in a fresh interpreter.
"""

from __future__ import annotations

import ctypes.util
import json
import subprocess
import sys
import textwrap
from pathlib import Path

import pytest

from ccnext_core.runtime import memory

ROOT = Path(__file__).resolve().parents[2]

needs_glibc = pytest.mark.skipif(memory._glibc_function("mallopt") is None, reason="glibc's malloc only")


@pytest.fixture(autouse=True)
def _fresh_lookup():
    clear = getattr(getattr(memory, "_c_library", None), "cache_clear", lambda: None)   # looked up once
    clear()
    yield
    clear()


# A thread fills and frees 160 MiB in 8 MiB blocks (its arena grows to three 64 MiB heaps), then ends, as
# a backend's compute thread does at a cleanup; the main thread then releases.
_THREAD_ARENA = textwrap.dedent("""
    import ctypes, json, sys, threading
    sys.path.insert(0, {root!r})
    from ccnext_core.runtime import memory
    retained = memory.retain_freed_memory()
    libc = ctypes.CDLL("libc.so.6")
    libc.malloc.restype, libc.malloc.argtypes = ctypes.c_void_p, [ctypes.c_size_t]
    libc.free.argtypes = [ctypes.c_void_p]
    def rss_mib():
        with open("/proc/self/status") as status:
            return next(int(l.split()[1]) for l in status if l.startswith("VmRSS")) / 1024
    def work():
        blocks = []
        for _ in range(20):
            blocks.append(libc.malloc(8 << 20))
            ctypes.memset(blocks[-1], 1, 8 << 20)
        for block in blocks:
            libc.free(block)
    base = rss_mib()
    worker = threading.Thread(target=work)
    worker.start()
    worker.join()
    kept = rss_mib()
    released = memory.release_freed_memory()
    print(json.dumps(dict(retained=retained, base=base, kept=kept, after=rss_mib(), released=released)))
""")


@needs_glibc
def test_a_release_gives_back_the_free_top_of_an_ended_threads_arena():
    run = subprocess.run([sys.executable, "-c", _THREAD_ARENA.format(root=str(ROOT))], capture_output=True,
                         text=True, timeout=120, check=True)
    result = json.loads(run.stdout)
    assert result["retained"] is True and result["released"] is True
    assert result["kept"] - result["base"] > 150, result   # retained while the thread ran
    assert result["after"] - result["base"] < 16, result   # 48 MiB stayed before the fix


class _Recording:
    """A C function that records its calls (mallopt, malloc_trim) and succeeds."""

    argtypes = restype = None

    def __init__(self, calls: list) -> None:
        self.calls = calls

    def __call__(self, *args):
        self.calls.append(args)
        return 1


def _record_mallopt(monkeypatch) -> list[tuple]:
    calls: list[tuple] = []
    monkeypatch.setattr(memory, "_glibc_function",
                        lambda name: _Recording(calls if name == "mallopt" else []))
    return calls


def test_a_release_ends_the_retention_until_a_backend_retains_again(monkeypatch):
    calls = _record_mallopt(monkeypatch)
    monkeypatch.setattr(memory, "_trim_thread_arenas", lambda: None, raising=False)
    memory.retain_freed_memory()
    memory.release_freed_memory()
    # glibc's defaults for the pad and the trim threshold: a later free in any arena gives its top back
    assert calls[-2:] == [(memory._M_TOP_PAD, 128 << 10), (memory._M_TRIM_THRESHOLD, 128 << 10)]


@pytest.mark.parametrize("value", [0, -1, -(2**40), 1, 4096])
def test_retaining_blocks_below_glibcs_own_threshold_is_refused(monkeypatch, value):
    calls = _record_mallopt(monkeypatch)
    with pytest.raises(ValueError, match="at least"):
        memory.retain_freed_memory(value)
    assert calls == []   # before the fix: mmap threshold 1 byte, every block mapped afresh


@pytest.mark.parametrize("value", [2.5, "1073741824", None, True])
def test_retaining_a_non_integer_size_is_a_type_error(monkeypatch, value):
    calls = _record_mallopt(monkeypatch)
    with pytest.raises(TypeError, match="block_bytes must be an int"):
        memory.retain_freed_memory(value)
    assert calls == []


def _raises(*args, **kwargs):
    raise FileNotFoundError("No usable temporary directory found")


def test_a_c_library_lookup_that_raises_means_no_glibc(monkeypatch):
    monkeypatch.setattr(ctypes.util, "find_library", _raises)
    assert memory.retain_freed_memory() is False
    assert memory.release_freed_memory() is False


def test_a_cpu_backend_is_built_where_the_c_library_lookup_raises(monkeypatch, random_checkpoint):
    from ccnext_core.model.checkpoint import load_model
    from ccnext_core.runtime.backend import CCNeXtBackend

    monkeypatch.setattr(ctypes.util, "find_library", _raises)
    backend = CCNeXtBackend(load_model(random_checkpoint), 64, 64, "cpu", "fp32")
    assert backend.device == "cpu"
