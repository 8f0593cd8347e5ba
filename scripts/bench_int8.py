#!/usr/bin/env python3
"""Int8 (onnxruntime static quantization) against the fp32 export: speed and disparity difference.

Exports the network at --size, quantizes it calibrated on --calibration BAG (quantize.py), then in one
process, interleaved: ONNX Runtime fp32, ONNX Runtime int8 and, when installed, OpenVINO fp32 and
OpenVINO on the int8 QDQ model (median of --runs each). Then the disparity of each int8 runtime
against ONNX Runtime fp32 on the shared KITTI 2015 000005 and FlyingThings3D pairs
(/work/shared/data, or --shared): mean / p99 / max |difference| px at the image size and the share
of pixels off by > 1 px.

    python scripts/bench_int8.py                       # random weights, bags/synthetic_stereo
    python scripts/bench_int8.py --weights model.pt --calibration my.mcap

With no --weights a randomly initialised, untrained network is used: its speed is that of any
weights, but its disparity difference only indicates how quantization treats this architecture.
"""

from __future__ import annotations

import argparse
import os
import sys
import tempfile
import time
from pathlib import Path

REPO = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(REPO))

import cv2  # noqa: E402
import numpy as np  # noqa: E402
import torch  # noqa: E402


def _pairs(shared: Path) -> list[tuple[str, np.ndarray, np.ndarray]]:
    files = [("kitti2015_000005", shared / "kitti_stereo2015_000005" / "stereo_left.png",
              shared / "kitti_stereo2015_000005" / "stereo_right.png")]
    files += [(f"flyingthings3d_{n}", shared / "flyingthings3d" / f"{n}_left.png",
               shared / "flyingthings3d" / f"{n}_right.png") for n in ("0006", "0007", "0008")]
    pairs = []
    for name, left, right in files:
        if left.exists() and right.exists():
            pairs.append((name, cv2.cvtColor(cv2.imread(str(left)), cv2.COLOR_BGR2RGB),
                          cv2.cvtColor(cv2.imread(str(right)), cv2.COLOR_BGR2RGB)))
    return pairs


def main(argv: list[str] | None = None) -> int:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--weights", default="", help="checkpoint (default: random, untrained)")
    parser.add_argument("--size", default="640x192")
    parser.add_argument("--calibration", default=str(REPO / "bags" / "synthetic_stereo"))
    parser.add_argument("--calibration-pairs", type=int, default=8)
    parser.add_argument("--runs", type=int, default=7)
    parser.add_argument("--threads", type=int, default=2)
    parser.add_argument("--shared", default="/work/shared/data")
    args = parser.parse_args(argv)
    width, height = (int(v) for v in args.size.lower().split("x"))

    from ccnext_core.model.checkpoint import load_model
    from ccnext_core.model.convention import sigmoid_to_disparity
    from ccnext_core.model.network import CCNeXt
    from ccnext_core.runtime.export import export_onnx
    from ccnext_core.runtime.exported import OnnxRuntimeRunner, OpenVinoRunner, installed, time_runners
    from ccnext_core.runtime.hardware import cpu_info
    from ccnext_core.runtime.quantize import calibration_inputs, network_input, quantize_onnx
    from ccnext_core.stereo.geometry import resize_disparity

    torch.set_num_threads(args.threads)
    if args.weights:
        model = load_model(args.weights)
        label = args.weights
    else:
        torch.manual_seed(0)
        model = CCNeXt().eval()
        label = "random, untrained weights (difference only indicative)"
    with tempfile.TemporaryDirectory() as tmp:
        fp32 = export_onnx(model, width, height, Path(tmp) / "fp32.onnx")
        start = time.perf_counter()
        feeds = calibration_inputs(args.calibration, width, height, args.calibration_pairs)
        int8 = quantize_onnx(fp32, Path(tmp) / "int8.onnx", feeds)
        quant_s = time.perf_counter() - start
        runners = {"onnxruntime fp32": OnnxRuntimeRunner(model, fp32, width, height, threads=args.threads),
                   "onnxruntime int8": OnnxRuntimeRunner(model, int8, width, height, threads=args.threads)}
        if installed("openvino"):
            runners["openvino fp32"] = OpenVinoRunner(model, fp32, width, height, threads=args.threads)
            runners["openvino int8 (QDQ)"] = OpenVinoRunner(model, int8, width, height, threads=args.threads)
        timings = time_runners(runners, width, height, args.runs)
        sizes = {"fp32": os.path.getsize(fp32), "int8": os.path.getsize(int8)}

        rows = []
        for name, left, right in _pairs(Path(args.shared)):
            tl, tr = (torch.from_numpy(network_input(im, width, height)) for im in (left, right))
            disp = {}
            for runner_name, runner in runners.items():
                sigma = runner(tl, tr)[0]
                small = sigmoid_to_disparity(sigma.float(), width, model.convention)[0, 0].numpy()
                disp[runner_name] = resize_disparity(small.astype(np.float32), left.shape[1], left.shape[0])
            reference = disp["onnxruntime fp32"]
            for runner_name in (n for n in disp if "int8" in n):
                diff = np.abs(disp[runner_name] - reference)
                size = f"{left.shape[1]}x{left.shape[0]}"
                rows.append((name, size, runner_name, float(np.median(reference)), float(diff.mean()),
                             float(np.percentile(diff, 99)), float(diff.max()),
                             float((diff > 1.0).mean())))

    cpu = cpu_info()
    print(f"int8 vs fp32 at {width}x{height}, {args.threads} threads; weights: {label}")
    print(f"CPU: {cpu.describe()}; load average {os.getloadavg()[0]:.2f} on {os.cpu_count()} CPUs")
    print(f"calibration: {len(feeds)} pairs of {args.calibration}; quantization took {quant_s:.0f} s; "
          f"files fp32 {sizes['fp32'] / 1e6:.1f} MB, int8 {sizes['int8'] / 1e6:.1f} MB")
    base = timings["onnxruntime fp32"]
    print("| runtime | median ms | vs onnxruntime fp32 |\n|---|---|---|")
    for name, seconds in timings.items():
        print(f"| {name} | {seconds * 1e3:.0f} | {base / seconds:.2f}x |")
    if not rows:
        print(f"(no shared pairs under {args.shared}: disparity difference not measured)")
        return 0
    print("| pair | size | int8 runtime | fp32 median disparity px | mean abs diff px | p99 px | max px "
          "| > 1 px |\n|---|---|---|---|---|---|---|---|")
    for name, size, runner_name, median, mean, p99, worst, over in rows:
        print(f"| {name} | {size} | {runner_name} | {median:.2f} | {mean:.3f} | {p99:.3f} | {worst:.3f} "
              f"| {100 * over:.2f} % |")
    return 0


if __name__ == "__main__":
    sys.exit(main())
