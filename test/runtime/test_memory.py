"""runtime.memory: freed blocks kept for the next forward, and given back by a cleanup (glibc only).

Each case runs in a fresh interpreter: the setting is process-wide and cannot be undone."""

from __future__ import annotations

import json
import subprocess
import sys
import textwrap
from pathlib import Path

import pytest

from ccnext_core.runtime.memory import _glibc_function

ROOT = Path(__file__).resolve().parents[2]

needs_glibc = pytest.mark.skipif(_glibc_function("mallopt") is None, reason="glibc's malloc only")

# Allocate, fill and free a 40 MiB block through the C heap (the stem's map at 1280x384 is 31 MiB, the
# faithful network's hidden map 240 MiB) several times, counting minor page faults per round; then a
# 200 MiB block, freed, and the resident size before and after a cleanup. glibc maps every block over
# 32 MiB afresh unless told otherwise.
_PROBE = textwrap.dedent("""
    import ctypes, json, resource, sys
    sys.path.insert(0, {root!r})
    from ccnext_core.runtime import memory
    retained = memory.retain_freed_memory() if {retain} else None
    libc = ctypes.CDLL("libc.so.6")
    libc.malloc.restype, libc.malloc.argtypes = ctypes.c_void_p, [ctypes.c_size_t]
    libc.free.argtypes = [ctypes.c_void_p]
    def touched(size):
        block = libc.malloc(size)
        ctypes.memset(block, 1, size)
        return block
    faults = []
    def rounds():
        held = touched(30 << 20)   # in use throughout, as the network's weights are: a thread's 40 MiB
        for _ in range(6):         # block then takes a second 64 MiB heap of its arena
            before = resource.getrusage(resource.RUSAGE_SELF).ru_minflt
            libc.free(touched(40 << 20))
            faults.append(resource.getrusage(resource.RUSAGE_SELF).ru_minflt - before)
        libc.free(held)
    if {thread}:   # a thread's own arena, as the node's compute thread has
        import threading
        worker = threading.Thread(target=rounds)
        worker.start()
        worker.join()
    else:
        rounds()
    def rss_mib():
        with open("/proc/self/status") as status:
            return next(int(l.split()[1]) for l in status if l.startswith("VmRSS")) / 1024
    libc.free(touched(200 << 20))
    kept = rss_mib()
    released = memory.release_freed_memory()
    print(json.dumps(dict(retained=retained, faults=faults, kept=kept, after=rss_mib(), released=released)))
""")


def _probe(retain: bool, thread: bool = False) -> dict:
    run = subprocess.run([sys.executable, "-c", _PROBE.format(root=str(ROOT), retain=retain, thread=thread)],
                         capture_output=True, text=True, timeout=120, check=True)
    return json.loads(run.stdout)


@needs_glibc
def test_glibc_gives_large_freed_blocks_back_by_default_so_each_one_faults_again():
    # The premise of retain_freed_memory: without it every 40 MiB block comes back from the kernel.
    faults = _probe(False)["faults"]
    assert min(faults[1:]) > 8000, faults   # 40 MiB = 10240 pages of 4 KiB


@needs_glibc
@pytest.mark.parametrize("thread", [False, True], ids=["main thread", "own thread"])
def test_retained_blocks_are_reused_without_page_faults(thread):
    # In a thread, glibc unmapped each wholly freed 64 MiB heap with the thresholds alone (10 240 faults a
    # round): the top pad keeps it.
    result = _probe(True, thread)
    assert result["retained"] is True
    assert max(result["faults"][1:]) < 100, result["faults"]


@needs_glibc
def test_a_cleanup_still_gives_retained_memory_back():
    result = _probe(True)
    assert result["released"] is True
    assert result["kept"] - result["after"] > 150, result   # the freed 200 MiB block was held, then returned


def test_retaining_without_glibc_changes_nothing_and_says_so(monkeypatch):
    from ccnext_core.runtime import memory

    monkeypatch.setattr(memory, "_glibc_function", lambda name: None)
    assert memory.retain_freed_memory() is False
    assert memory.release_freed_memory() is False


@needs_glibc
def test_a_cpu_backend_keeps_a_forward_free_of_page_faults_and_its_memory_flat():
    # Behaviour, not a flag: once a CPU backend is built, a 1280x384 fused fp32 forward (65 000 minor faults
    # each with glibc as it starts, measured) reuses its buffers, and repeated forwards do not grow.
    code = textwrap.dedent(f"""
        import json, resource, sys
        sys.path.insert(0, {str(ROOT)!r})
        import numpy as np, torch
        from ccnext_core.evaluation.bench import randomise_parameters
        from ccnext_core.model.network import CCNeXt
        from ccnext_core.model.config import CCNeXtConfig
        from ccnext_core.runtime.backend import CCNeXtBackend
        torch.set_num_threads(2)
        model = randomise_parameters(CCNeXt(CCNeXtConfig()), 0).eval()
        backend = CCNeXtBackend(model, 1280, 384, "cpu", "auto")
        pair = np.random.default_rng(0).integers(0, 255, (2, 384, 1280, 3), dtype=np.uint8)
        def rss_mib():
            with open("/proc/self/status") as status:
                return next(int(l.split()[1]) for l in status if l.startswith("VmRSS")) / 1024
        faults, rss = [], []
        for _ in range(6):
            before = resource.getrusage(resource.RUSAGE_SELF).ru_minflt
            backend.compute(pair[0], pair[1])
            faults.append(resource.getrusage(resource.RUSAGE_SELF).ru_minflt - before)
            rss.append(rss_mib())
        print(json.dumps(dict(faults=faults, rss=rss)))
    """)
    run = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True, timeout=600,
                         check=True)
    result = json.loads(run.stdout.splitlines()[-1])
    # Medians and a loose bound: the kernel may reclaim an idle page now and then (a combined run once failed
    # the strict form); without retention every forward faults ~100 000 times.
    assert sorted(result["faults"][2:])[1] < 2000, result
    assert result["rss"][-1] - result["rss"][2] < 50, result
