"""Portability check of the CCNeXt core, run natively (x86) and under qemu-aarch64 by scripts/arm64_check.sh.

``run OUT``: on this machine, with seeded inputs and random (untrained, seeded) weights, compute
  - the faithful network's sigma_0 at 64x128 (a numerics check, never a depth estimate);
  - what ``precision: auto`` picks (``CCNeXtBackend``), and the max |diff| of its sigma_0 to the
    faithful one (must be <= 1e-4) and of its ``compute()`` disparity to the fp32 backend's;
  - SGBM depth on the sample bag the way DepthProcessor computes it (its params file, the bag's
    camera_info, min/max depth), through the ROS-free core: bagio frames -> make_backend -> StereoCamera;
and write OUT/result.json (figures) and OUT/arrays.npz (the outputs). Exits 1 if a same-machine check fails.

``compare NATIVE EMULATED``: prints both result sets side by side and exits 1 when the emulated outputs
differ from the native ones beyond the tolerances below.

Under qemu-user there are no ROS message wheels for aarch64 (PyPI's ros-* wheels are x86_64 only), so
DepthProcessor itself cannot be imported there; this script uses only ccnext_core and ccnext_ros.params.
"""

from __future__ import annotations

import argparse
import hashlib
import json
import platform
import statistics
import sys
import time
from collections.abc import Callable
from pathlib import Path
from typing import Any

import numpy as np

REPO = Path(__file__).resolve().parent.parent
SAMPLE_BAG = REPO / "bags" / "synthetic_stereo"
SAMPLE_PARAMS = REPO / "bags" / "synthetic_stereo.params.yaml"
NET_W, NET_H = 128, 64
SEED = 0
# auto vs faithful on one machine: the bound. Native vs emulated faithful: the same bound, as
# both are fp32 on different kernels (oneDNN AVX-512 here, NEON/ACL there).
SAME_MACHINE_ATOL = 1e-4
CROSS_ISA_ATOL = 1e-4
# bf16 keeps 8 mantissa bits (relative step 2^-8 = 0.4 %); a sigmoid output in (0, 1) after a deep
# network of such steps stays well within 1e-2 (measured 2.4e-4 on an AMD EPYC Zen 4 with random weights).
BF16_SIGMA_ATOL = 1e-2
# SGBM is integer arithmetic (disparity in 1/16 px), so the ISAs may differ only by whole steps on a few
# pixels; this bounds the share of pixels whose depth differs (validity or value) between the two.
SGBM_MAX_DIFFERING_SHARE = 1e-3
DEPTH_RTOL = 1e-6


def _timed(function: Callable[[], Any], repeats: int) -> tuple[Any, float]:
    """(the first call's result, median ms of ``repeats`` calls); under emulation each call is slow, so
    the first call is one of the timed ones (it includes one-time work such as weight packing)."""
    times, result = [], None
    for index in range(repeats):
        start = time.perf_counter()
        value = function()
        times.append(time.perf_counter() - start)
        result = value if index == 0 else result
    return result, statistics.median(times) * 1e3


def _seeded_pair() -> tuple[np.ndarray, np.ndarray]:
    """(NET_H, NET_W, 3) uint8 RGB left image and its right view (left shifted by 4 px)."""
    left = np.random.default_rng(SEED).integers(0, 256, (NET_H, NET_W + 4, 3), dtype=np.uint8)
    return np.ascontiguousarray(left[:, 4:]), np.ascontiguousarray(left[:, :-4])


def network_checks(repeats: int) -> tuple[dict, dict]:
    """Faithful network, the ``auto`` choice and CCNeXtBackend at NET_W x NET_H; (figures, arrays)."""
    import torch

    from ccnext_core.model.network import CCNeXt
    from ccnext_core.runtime.backend import CCNeXtBackend

    torch.manual_seed(SEED)
    model = CCNeXt().eval()
    digest = hashlib.sha256()
    for tensor in model.state_dict().values():
        digest.update(tensor.detach().contiguous().numpy().tobytes())
    left_rgb, right_rgb = _seeded_pair()
    left, right = (torch.from_numpy(a).permute(2, 0, 1)[None].float().div(255) for a in (left_rgb, right_rgb))

    with torch.inference_mode():
        faithful, faithful_ms = _timed(lambda: model(left, right)[0], repeats)
        auto = CCNeXtBackend(model, NET_W, NET_H, device="cpu", precision="auto")
        fused, auto_ms = _timed(lambda: auto.model(left, right)[0], repeats)
    reference = CCNeXtBackend(model, NET_W, NET_H, device="cpu", precision="fp32")
    with torch.inference_mode():
        fused_fp32 = reference.model(left, right)[0]
    disparity_fp32 = reference.compute(left_rgb, right_rgb)
    disparity_auto, compute_ms = _timed(lambda: auto.compute(left_rgb, right_rgb), repeats)
    figures = {
        "weights_sha256": digest.hexdigest(),
        "auto_choice": auto.choice.describe(),
        "auto_precision": auto.precision,
        "auto_fused": auto.choice.fused,
        "cpu": auto.cpu.describe(),
        "auto_vs_faithful_sigma_max_abs": float((fused - faithful).abs().max()),
        "fp32_vs_faithful_sigma_max_abs": float((fused_fp32 - faithful).abs().max()),
        "auto_vs_fp32_disparity_max_abs": float(np.abs(disparity_auto - disparity_fp32).max()),
        "disparity_finite": bool(np.isfinite(disparity_auto).all()),
        "faithful_ms": faithful_ms,
        "auto_ms": auto_ms,
        "backend_compute_ms": compute_ms,
    }
    arrays = {"faithful_sigma": faithful.numpy(), "auto_sigma": fused.numpy(),
              "disparity_auto": disparity_auto}
    return figures, arrays


def sgbm_bag_depth(bag: Path = SAMPLE_BAG, params: Path = SAMPLE_PARAMS) -> tuple[dict, np.ndarray]:
    """SGBM depth of every stereo pair of ``bag`` as DepthProcessor computes it with ``params``
    (no rectify, post_process or confidence there); (figures, (N, H, W) float32 metres, NaN invalid)."""
    from ccnext_core.bags.io import iter_stereo_frames
    from ccnext_core.runtime.backend import make_backend
    from ccnext_core.stereo.geometry import StereoCamera
    from ccnext_ros.params import load_params_file

    config = load_params_file(params)
    if config.rectify or config.post_process or config.min_confidence > 0:
        raise SystemExit(f"error: {params} enables a step this check does not mirror")
    backend = make_backend(config.backend)
    depths, times = [], []
    for frame in iter_stereo_frames(bag):
        camera = StereoCamera.from_camera_infos(frame.left_info, frame.right_info)
        start = time.perf_counter()
        disparity = np.asarray(backend.compute(frame.left, frame.right), dtype=np.float32)
        times.append(time.perf_counter() - start)
        frame_depth = camera.disparity_to_depth(disparity, config.min_depth, config.max_depth)
        depths.append(frame_depth.astype(np.float32))
    depth = np.stack(depths)
    finite = np.isfinite(depth)
    figures = {"backend": backend.name, "pairs": len(depths), "valid_pixels": int(finite.sum()),
               "depth_sum_m": float(depth[finite].astype(np.float64).sum()),
               "sgbm_ms_per_pair": statistics.median(times) * 1e3}
    return figures, depth


def run(out: Path, repeats: int) -> int:
    import torch

    start = time.perf_counter()
    result = {"machine": platform.machine(), "python": platform.python_version(), "torch": torch.__version__,
              "capability": torch.backends.cpu.get_cpu_capability(), "threads": torch.get_num_threads()}
    network, arrays = network_checks(repeats)
    sgbm, depth = sgbm_bag_depth()
    result.update(network=network, sgbm=sgbm, check_s=time.perf_counter() - start)
    out.mkdir(parents=True, exist_ok=True)
    (out / "result.json").write_text(json.dumps(result, indent=1))
    np.savez_compressed(out / "arrays.npz", depth=depth, **arrays)
    failures = same_machine_failures(result)
    for line in failures:
        print(f"error: {result['machine']}: {line}", file=sys.stderr)
    return 1 if failures else 0


def same_machine_failures(result: dict) -> list[str]:
    net = result["network"]
    failures = []
    # A CPU with native bf16 (Zen 4, Sapphire Rapids) makes auto the bf16 path, which is not the faithful
    # network to fp32 rounding: there the fused fp32 copy is held to the fp32 bound and auto to bf16's.
    auto_atol = BF16_SIGMA_ATOL if net.get("auto_precision") == "bf16" else SAME_MACHINE_ATOL
    if net["auto_vs_faithful_sigma_max_abs"] > auto_atol:
        failures.append(f"auto ({net['auto_choice']}) differs from faithful by "
                        f"{net['auto_vs_faithful_sigma_max_abs']:.2e} > {auto_atol:g}")
    if net.get("fp32_vs_faithful_sigma_max_abs", 0.0) > SAME_MACHINE_ATOL:
        failures.append(f"fused fp32 differs from faithful by "
                        f"{net['fp32_vs_faithful_sigma_max_abs']:.2e} > {SAME_MACHINE_ATOL:g}")
    if not net["disparity_finite"]:
        failures.append("CCNeXtBackend.compute returned non-finite disparity")
    if result["sgbm"]["pairs"] == 0:
        failures.append("no stereo pair was read from the sample bag")
    return failures


def depth_differences(native: np.ndarray, emulated: np.ndarray) -> tuple[int, float]:
    """(pixels whose validity or depth differ beyond DEPTH_RTOL, max |diff| m over pixels valid in both)."""
    valid_n, valid_e = np.isfinite(native), np.isfinite(emulated)
    both = valid_n & valid_e
    diff = np.abs(native[both] - emulated[both])
    value_differs = diff > DEPTH_RTOL * np.abs(native[both])
    return int((valid_n != valid_e).sum() + value_differs.sum()), float(diff.max()) if diff.size else 0.0


def compare(native_dir: Path, emulated_dir: Path) -> int:
    results = [json.loads((d / "result.json").read_text()) for d in (native_dir, emulated_dir)]
    arrays = [np.load(d / "arrays.npz") for d in (native_dir, emulated_dir)]
    native, emulated = results
    failures = [f"{r['machine']}: {line}" for r in results for line in same_machine_failures(r)]
    rows = [("machine", "machine"), ("torch", "torch"), ("capability", "capability"), ("threads", "threads"),
            ("auto picked", ("network", "auto_choice")),
            ("max |sigma auto - faithful|", ("network", "auto_vs_faithful_sigma_max_abs")),
            ("max |disp auto - fp32| px", ("network", "auto_vs_fp32_disparity_max_abs")),
            ("faithful ms (64x128)", ("network", "faithful_ms")),
            ("auto ms (64x128)", ("network", "auto_ms")),
            ("CCNeXtBackend.compute ms", ("network", "backend_compute_ms")),
            ("bag pairs (sgbm)", ("sgbm", "pairs")), ("valid depth px", ("sgbm", "valid_pixels")),
            ("depth checksum (sum m)", ("sgbm", "depth_sum_m")),
            ("sgbm ms/pair", ("sgbm", "sgbm_ms_per_pair")),
            ("whole check s", "check_s")]
    for label, key in rows:
        values = [r[key[0]][key[1]] if isinstance(key, tuple) else r[key] for r in results]
        shown = [f"{v:.4g}" if isinstance(v, float) else str(v) for v in values]
        print(f"{label:30s} native: {shown[0]:<12s} emulated: {shown[1]}")

    if native["network"]["weights_sha256"] != emulated["network"]["weights_sha256"]:
        failures.append("the seeded weights differ between the machines")
    faithful_diff = float(np.abs(arrays[0]["faithful_sigma"] - arrays[1]["faithful_sigma"]).max())
    auto_diff = float(np.abs(arrays[0]["faithful_sigma"] - arrays[1]["auto_sigma"]).max())
    print(f"{'max |faithful x86 - aarch64|':30s} {faithful_diff:.2e} (tolerance {CROSS_ISA_ATOL:g})")
    print(f"{'max |faithful x86 - auto aarch64|':30s} {auto_diff:.2e} (tolerance {CROSS_ISA_ATOL:g})")
    for what, diff in (("faithful", faithful_diff), ("auto", auto_diff)):
        if diff > CROSS_ISA_ATOL:
            failures.append(f"aarch64 {what} sigma differs from native faithful by {diff:.2e}")
    depth_n, depth_e = arrays[0]["depth"], arrays[1]["depth"]
    if depth_n.shape != depth_e.shape:
        failures.append(f"sgbm depth shapes differ: {depth_n.shape} vs {depth_e.shape}")
    else:
        differing, max_diff = depth_differences(depth_n, depth_e)
        share = differing / depth_n.size
        print(f"{'sgbm depth px differing':30s} {differing} of {depth_n.size} ({share:.2e}; tolerance "
              f"{SGBM_MAX_DIFFERING_SHARE:g}), max |diff| {max_diff:.3g} m")
        if share > SGBM_MAX_DIFFERING_SHARE:
            failures.append(f"sgbm depth differs on {share:.2e} of the pixels")
    for line in failures:
        print(f"error: {line}", file=sys.stderr)
    print("arm64 check: " + ("FAILED" if failures else "ok"))
    return 1 if failures else 0


def main(argv: list[str] | None = None) -> int:
    parser = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    commands = parser.add_subparsers(dest="command", required=True)
    run_parser = commands.add_parser("run", help="compute this machine's figures into OUT")
    run_parser.add_argument("out", type=Path)
    run_parser.add_argument("--repeats", type=int, default=3, help="timed repeats per figure (median)")
    compare_parser = commands.add_parser("compare", help="compare two result folders")
    compare_parser.add_argument("native", type=Path)
    compare_parser.add_argument("emulated", type=Path)
    args = parser.parse_args(argv)
    if args.command == "run":
        return run(args.out, max(1, args.repeats))
    for folder in (args.native, args.emulated):
        if not (folder / "result.json").is_file():
            parser.error(f"{folder} has no result.json (run `run` first)")
    return compare(args.native, args.emulated)


if __name__ == "__main__":
    sys.path.insert(0, str(REPO))
    sys.exit(main())
