"""Several rigs through one backend: batched ccnext equals unbatched, and the shared backend's
scheduling (one forward for the calls that wait together, errors kept per call)."""

import threading
import time

import numpy as np
import pytest

from ccnext_core.runtime.batching import BatchingBackend


class _SlowBatcher:
    """A backend whose forward takes `delay_s`; disparity = left's mean per pixel (tells the calls apart)."""

    name = "fake"
    delta_d = 0.5

    def __init__(self, delay_s=0.2):
        self.delay_s, self.batches = delay_s, []

    def compute(self, left, right):
        return self.compute_batch([left], [right])[0]

    def compute_batch(self, lefts, rights):
        if any(left.shape[0] == 1 for left in lefts):
            raise ValueError("a one-row image")
        self.batches.append(len(lefts))
        time.sleep(self.delay_s)
        return [left.mean(axis=2).astype(np.float32) for left in lefts]


def _pair(value, rows=4):
    left = np.full((rows, 6, 3), value, dtype=np.uint8)
    return left, left.copy()


def _in_threads(backend, pairs):
    """compute() of each pair in its own thread, all started together -> results / errors by index."""
    results, errors = {}, {}
    start = threading.Barrier(len(pairs))

    def call(i, pair):
        start.wait()
        try:
            results[i] = backend.compute(*pair)
        except Exception as err:
            errors[i] = err

    threads = [threading.Thread(target=call, args=(i, p)) for i, p in enumerate(pairs)]
    for thread in threads:
        thread.start()
    for thread in threads:
        thread.join(10.0)
    return results, errors


def test_calls_waiting_together_share_one_forward_and_each_gets_its_own_result():
    inner = _SlowBatcher()
    shared = BatchingBackend(inner)
    results, errors = _in_threads(shared, [_pair(10 * (i + 1)) for i in range(4)])
    assert not errors
    assert [float(results[i][0, 0]) for i in range(4)] == [10.0, 20.0, 30.0, 40.0]
    # the first call runs alone at once; the three that came during it go through one forward
    assert sorted(inner.batches) == [1, 3] and shared.forwards == 2
    assert shared.name == "fake" and shared.delta_d == 0.5   # the wrapped backend's attributes


def test_one_rigs_bad_pair_fails_that_call_only():
    inner = _SlowBatcher(delay_s=0.1)
    shared = BatchingBackend(inner)
    pairs = [_pair(1), _pair(2), _pair(3, rows=1), _pair(4)]
    results, errors = _in_threads(shared, pairs)
    assert set(errors) == {2} and "one-row" in str(errors[2])
    assert {i: float(r[0, 0]) for i, r in results.items()} == {0: 1.0, 1: 2.0, 3: 4.0}


def test_a_backend_without_batches_runs_the_waiting_calls_one_after_another():
    class Serial:
        name = "serial"

        def __init__(self):
            self.inside, self.most = 0, 0

        def compute(self, left, right):
            self.inside += 1
            self.most = max(self.most, self.inside)
            time.sleep(0.05)
            self.inside -= 1
            return left[..., 0].astype(np.float32)

    inner = Serial()
    results, errors = _in_threads(BatchingBackend(inner), [_pair(i) for i in range(3)])
    assert not errors and inner.most == 1 and sorted(float(r[0, 0]) for r in results.values()) == [0, 1, 2]


def test_batched_ccnext_disparity_is_within_1e_5_px_of_unbatched(random_checkpoint):
    pytest.importorskip("torch")
    from ccnext_core.model.checkpoint import load_model
    from ccnext_core.runtime.backend import CCNeXtBackend

    # The goal's size (640x192): oneDNN picks the same kernels for batch 1 and 3 there (bit-identical
    # here); at 128x64 they differ by ~2 float32 ulps, still within 1e-5 px at the same size.
    backend = CCNeXtBackend(load_model(random_checkpoint), 640, 192, device="cpu", precision="fp32")
    rng = np.random.default_rng(3)
    sizes = [(192, 640), (240, 800), (192, 640)]   # rigs of different resolutions share one input size
    lefts = [rng.integers(0, 256, (h, w, 3), dtype=np.uint8) for h, w in sizes]
    rights = [np.ascontiguousarray(np.roll(left, -5, axis=1)) for left in lefts]
    batched = backend.compute_batch(lefts, rights)
    for left, right, together in zip(lefts, rights, batched, strict=True):
        alone = backend.compute(left, right)
        assert together.shape == alone.shape == left.shape[:2] and together.dtype == np.float32
        assert np.max(np.abs(together - alone)) <= 1e-5
    assert np.max(np.abs(batched[0] - batched[2])) > 0   # different pairs: different disparities


def test_gathering_waits_for_every_thread_of_the_round():
    inner = _SlowBatcher(delay_s=0.05)
    shared = BatchingBackend(inner)
    results = {}

    def call(i, leave, delay):
        time.sleep(delay)   # the second starts late: without gathering the first would run alone
        try:
            results[i] = shared.compute(*_pair(i + 1))
        finally:
            leave()

    with shared.gathering(2) as leave:
        threads = [threading.Thread(target=call, args=(i, leave, 0.2 * i)) for i in range(2)]
        for thread in threads:
            thread.start()
        for thread in threads:
            thread.join(10.0)
    assert inner.batches == [2] and sorted(float(r[0, 0]) for r in results.values()) == [1.0, 2.0]
    assert float(shared.compute(*_pair(7))[0, 0]) == 7.0 and inner.batches == [2, 1]   # immediate again


class _Recording(_SlowBatcher):
    """A _SlowBatcher that keeps the rigs (the pairs' values) of each forward, in order."""

    def __init__(self, delay_s=0.03):
        super().__init__(delay_s)
        self.forwards = []

    def compute_batch(self, lefts, rights):
        self.forwards.append(tuple(int(left[0, 0, 0]) for left in lefts))
        return super().compute_batch(lefts, rights)


def _rigs_always_ready(shared, rigs=3, passes=8):
    """Each rig's worker thread calls compute again as soon as its last call returned (a rig whose
    newest pair is always waiting) -> {rig: results}."""
    results = {rig: [] for rig in range(1, rigs + 1)}
    start = threading.Barrier(rigs)

    def worker(rig):
        start.wait()
        for _ in range(passes):
            results[rig].append(float(shared.compute(*_pair(rig))[0, 0]))

    threads = [threading.Thread(target=worker, args=(rig,)) for rig in results]
    for thread in threads:
        thread.start()
    for thread in threads:
        thread.join(30.0)
    assert not any(thread.is_alive() for thread in threads)
    return results


@pytest.mark.parametrize("max_batch", [1, 2])
def test_a_batch_cap_takes_the_rigs_in_turn_and_none_starves(max_batch):
    inner = _Recording()
    shared = BatchingBackend(inner, max_batch=max_batch)
    results = _rigs_always_ready(shared)
    assert results == {rig: [float(rig)] * 8 for rig in (1, 2, 3)}   # every pass done, its own result
    assert max(len(batch) for batch in inner.forwards) == max_batch   # the cap, and it is used
    assert all(len(set(batch)) == len(batch) for batch in inner.forwards)
    # The rule: calls go in the order they came, none overtaken (and each rig has at most one waiting),
    # so a rig's pair waits for at most one forward of each other rig.
    tickets = [t for batch in shared.batch_tickets for t in batch]
    assert tickets == list(range(24)), list(shared.batch_tickets)
    assert len(shared.batch_tickets) == shared.forwards == len(inner.forwards)


def test_gathering_with_a_cap_ends_every_round():
    inner = _Recording(delay_s=0.02)
    shared = BatchingBackend(inner, max_batch=2)
    results = {}

    def call(i, leave):
        try:
            results[i] = float(shared.compute(*_pair(i + 1))[0, 0])
        finally:
            leave()

    with shared.gathering(3) as leave:
        threads = [threading.Thread(target=call, args=(i, leave)) for i in range(3)]
        for thread in threads:
            thread.start()
        for thread in threads:
            thread.join(10.0)
    assert results == {0: 1.0, 1: 2.0, 2: 3.0}
    assert sorted(len(batch) for batch in inner.forwards) == [1, 2]


def test_a_negative_cap_is_refused():
    with pytest.raises(ValueError, match="max_batch"):
        BatchingBackend(_SlowBatcher(), max_batch=-1)


def test_capped_ccnext_disparity_equals_the_uncapped_within_1e_5_px(random_checkpoint):
    pytest.importorskip("torch")
    from ccnext_core.model.checkpoint import load_model
    from ccnext_core.runtime.backend import CCNeXtBackend

    backend = CCNeXtBackend(load_model(random_checkpoint), 128, 64, device="cpu", precision="fp32")
    rng = np.random.default_rng(5)
    lefts = [rng.integers(0, 256, (64, 128, 3), dtype=np.uint8) for _ in range(3)]
    pairs = [(left, np.ascontiguousarray(np.roll(left, -4, axis=1))) for left in lefts]
    outputs = {}
    for max_batch in (0, 1, 2):
        shared = BatchingBackend(backend, max_batch=max_batch)
        results, errors = _in_threads(shared, pairs)
        assert not errors and max(shared.batch_sizes) <= (max_batch or 3)
        outputs[max_batch] = [results[i] for i in range(3)]
    for capped in (1, 2):
        for uncapped, together in zip(outputs[0], outputs[capped], strict=True):
            assert together.shape == uncapped.shape == (64, 128)
            assert np.max(np.abs(together - uncapped)) <= 1e-5


def test_every_forward_runs_in_one_thread_and_close_ends_it():
    class Where(_SlowBatcher):
        def __init__(self):
            super().__init__(delay_s=0.02)
            self.threads, self.closed = set(), 0

        def compute_batch(self, lefts, rights):
            self.threads.add(threading.get_ident())
            return super().compute_batch(lefts, rights)

        def close(self):
            self.closed += 1

    inner = Where()
    shared = BatchingBackend(inner, max_batch=1)
    # Forwards led by three workers in turn would take their activations from up to three malloc
    # arenas (measured: 759 against 617 MiB peak for ccnext fp32 at 640x192); one thread runs them all.
    _rigs_always_ready(shared, passes=3)
    assert len(inner.threads) == 1 and threading.get_ident() not in inner.threads
    forwarder = [t for t in threading.enumerate() if t.ident in inner.threads]
    shared.close()
    assert inner.closed == 1
    forwarder[0].join(5.0)
    assert not forwarder[0].is_alive()
    assert float(shared.compute(*_pair(9))[0, 0]) == 9.0   # a forward after close starts it again
