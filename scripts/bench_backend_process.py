#!/usr/bin/env python3
"""What running the backend in a child process costs per pair: `compute` through
ChildProcessBackend against the same backend in this process, interleaved round by round.

Uses a randomly initialised, untrained CCNeXt (written to a temporary file; its speed is that of
any weights of this configuration) at the network size, or with --backend sgbm a small SGBM search
(fast, so that the copies show), and images of each --image-sizes. Prints
the median per pair of each, their difference, and the hand-over alone (the child's `compute` call
minus the backend's own time measured in the child: the copies through the shared buffer and the
socket round trip), with the CPU and load average: the figures move on a shared machine.

    python scripts/bench_backend_process.py --rounds 7 --image-sizes 640x192 1242x375
    python scripts/bench_backend_process.py --backend sgbm --rounds 21
"""

from __future__ import annotations

import argparse
import os
import statistics
import sys
import tempfile
import time

from ccnext_core.runtime.hardware import read_cpuinfo  # noqa: E402


def main(argv: list[str] | None = None) -> int:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--rounds", type=int, default=7)
    parser.add_argument("--network-size", default="640x192", help="network input WxH")
    parser.add_argument("--image-sizes", nargs="+", default=["640x192", "1242x375"], help="image WxH")
    parser.add_argument("--threads", type=int, default=0, help="torch threads in both, 0: default")
    parser.add_argument("--backend", default="ccnext", choices=("ccnext", "sgbm"),
                        help="sgbm (16 disparities, 3 px window): a fast backend, where the copies show")
    args = parser.parse_args(argv)
    net_w, net_h = (int(v) for v in args.network_size.split("x"))

    import numpy as np

    from ccnext_core.model.checkpoint import save_model
    from ccnext_core.model.network import CCNeXt
    from ccnext_core.runtime.backend import BackendConfig, make_backend
    from ccnext_core.runtime.isolated import ChildProcessBackend
    from ccnext_core.stereo.sgbm import SgbmConfig

    cpu = read_cpuinfo()[0]
    with tempfile.TemporaryDirectory() as tmp:
        weights = os.path.join(tmp, "random_untrained.pt")
        save_model(CCNeXt(), weights, note="randomly initialised, untrained: for timings only")
        config = BackendConfig(name=args.backend, weights=weights, device="cpu", input_width=net_w,
                               input_height=net_h, num_threads=args.threads,
                               sgbm=SgbmConfig(disparity_range=16, correlation_window_size=3))
        inline = make_backend(config)
        child = ChildProcessBackend(config)
        try:
            describe = inline.describe() if args.backend == "ccnext" else "sgbm 16 disparities, 3 px window"
            print(f"CPU: {cpu}; {os.cpu_count()} cores; network {net_w}x{net_h}; {describe}")
            for size in args.image_sizes:
                width, height = (int(v) for v in size.split("x"))
                left = np.random.default_rng(0).integers(0, 256, (height, width, 3), dtype=np.uint8)
                right = np.ascontiguousarray(np.roll(left, -8, axis=1))
                times: dict[str, list[float]] = {"inline": [], "child": [], "hand-over": []}
                for backend in (inline, child):   # warm-up: first-call allocations, the child's caches
                    backend.compute(left, right)
                for _ in range(args.rounds):
                    for name, backend in (("inline", inline), ("child", child)):
                        start = time.perf_counter()
                        backend.compute(left, right)
                        times[name].append(time.perf_counter() - start)
                    times["hand-over"].append(times["child"][-1] - child.last_compute_s)
                a, b, c = (statistics.median(times[n]) * 1e3 for n in ("inline", "child", "hand-over"))
                print(f"images {width}x{height}: inline {a:.1f} ms, child {b:.1f} ms per pair (median of "
                      f"{args.rounds}); child - inline {b - a:+.1f} ms ({100 * (b / a - 1):+.1f} %); "
                      f"hand-over (child's call minus the backend's time in the child) {c:.2f} ms")
        finally:
            child.close()
    print(f"load average: {' '.join(f'{v:.2f}' for v in os.getloadavg())}")
    return 0


if __name__ == "__main__":
    sys.exit(main())
