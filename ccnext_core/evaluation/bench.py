"""``ccnext-bench``: CPU latency and memory of the network and of its cross-attention.

    ccnext-bench model [--sizes 640x192,1280x384] [--runs 10] [--checkpoint PATH] [--profile]
    ccnext-bench attention [--runs 10] [--widths 160,320,640] [--fraction 0.26]

``model`` times, at batch 1 and ``--threads`` (default 2) intra-op threads, the reference-faithful path
(dense masked attention, fp32, contiguous) and the fast path (``fast_inference_copy``: fused modules of
fastpath.py, banded attention, channels_last, bf16 backbone/decoder convolutions where the CPU has bf16,
attention, stem input conv, residual stream and heads fp32) *interleaved* in one process,
so that load from other processes hits both alike; it prints median/min latency, their ratio, the max
|sigma difference| between the paths, and OpenCV StereoSGBM on the same size. Peak memory is the
high-water resident set of a fresh child process that builds one path
and runs two forwards: the kernel's high-water mark (VmHWM) reset once the model is built, so it is the
peak while running. Without ``--checkpoint`` the weights are random with every parameter and BN
statistic randomised (fresh init makes the attention and skip blocks identities, hiding their cost in
the sigma comparison).

Each size also measures the machine's matrix-multiply peaks (``roofline.matmul_peak``: fp32 sgemm,
bf16 and int8 where torch runs them, 2048^2, best of 3, same threads) and counts the network's MACs
(``roofline.count_macs`` on the faithful weights with banded attention); every CCNeXt row prints its
effective GMAC/s (network MACs / median latency) and its share of the peak of the precision it runs,
by the median (by the minimum). ``--profile`` adds the torch.profiler op table and a per-part
breakdown (stem, stages, cross-attention, decoder: MACs, ms, GMAC/s, share) of faithful vs fused.
"""

from __future__ import annotations

import argparse
import dataclasses
import gc
import multiprocessing
import os
import resource
import statistics
import sys
import time
from collections.abc import Callable

import numpy as np
import torch

from ccnext_core.cli import parse_sizes, quiet_closed_pipe
from ccnext_core.errors import CCNeXtError
from ccnext_core.model.config import CCNeXtConfig
from ccnext_core.model.network import CCNeXt, fast_inference_copy

from .roofline import PEAK_SIZE, Peak, count_macs, matmul_peak, product_call, share_of_peak

SGBM_DISPARITIES = 128
SGBM_BLOCK = 5


def randomise_parameters(model: torch.nn.Module, seed: int = 0) -> torch.nn.Module:
    """Give every parameter and BatchNorm statistic well-conditioned random values (in place)."""
    gen = torch.Generator().manual_seed(seed)
    with torch.no_grad():
        for name, p in model.named_parameters():
            if p.dim() == 1:
                centre = 1.0 if name.endswith("weight") else 0.0
                p.copy_(centre + 0.2 * torch.randn(p.shape, generator=gen))
            else:
                p.copy_(torch.randn(p.shape, generator=gen) / p[0].numel() ** 0.5)
        for m in model.modules():
            if isinstance(m, torch.nn.BatchNorm2d):
                m.running_mean.copy_(0.1 * torch.randn(m.running_mean.shape, generator=gen))
                m.running_var.copy_(0.5 + torch.rand(m.running_var.shape, generator=gen))
    return model


def stereo_pair(width: int, height: int, shift: int = 16, seed: int = 0) -> tuple[np.ndarray, np.ndarray]:
    """A textured (H, W, 3) uint8 pair, the right view the left one shifted ``shift`` px leftwards."""
    rng = np.random.default_rng(seed)
    coarse = rng.integers(0, 256, (height // 4 + 1, (width + shift) // 4 + 1, 3)).astype(np.uint8)
    texture = np.repeat(np.repeat(coarse, 4, axis=0), 4, axis=1)[:height, : width + shift]
    noise = rng.integers(0, 32, texture.shape)
    texture = np.clip(texture.astype(np.int32) + noise, 0, 255).astype(np.uint8)
    return np.ascontiguousarray(texture[:, shift:]), np.ascontiguousarray(texture[:, :width])


def to_tensor(image: np.ndarray) -> torch.Tensor:
    """(H, W, 3) uint8 -> (1, 3, H, W) float in [0, 1]."""
    return torch.from_numpy(image).permute(2, 0, 1)[None].float() / 255.0


def time_call(fn: Callable[..., object], *args: object) -> float:
    """Seconds one ``fn(*args)`` takes."""
    start = time.perf_counter()
    fn(*args)
    return time.perf_counter() - start


def summary(times: list[float]) -> str:
    return f"{statistics.median(times) * 1e3:8.1f} / {min(times) * 1e3:8.1f} ms"


def auto_dtype() -> tuple[torch.dtype, str]:
    """The fused path's dtype that ``precision: auto`` picks on this CPU, and the CPU's description."""
    from ccnext_core.runtime.hardware import choose_precision, cpu_info

    cpu = cpu_info()
    choice = choose_precision("auto", "cpu", cpu, torch.backends.mkldnn.is_available())
    return (torch.bfloat16 if choice.precision == "bf16" else torch.float32), cpu.describe()


def build_paths(checkpoint: str | None, seed: int = 0) -> tuple[CCNeXt, CCNeXt]:
    """(faithful, fast) models with the same weights; fast = what precision auto runs here."""
    if checkpoint:
        from ccnext_core.model.checkpoint import load_model

        loaded = load_model(checkpoint)
        faithful = CCNeXt(dataclasses.replace(loaded.config, banded_attention=False), loaded.convention)
        faithful.load_state_dict(loaded.state_dict())
        faithful.eval()
    else:
        faithful = randomise_parameters(CCNeXt(CCNeXtConfig(banded_attention=False)), seed).eval()
    return faithful, fast_inference_copy(faithful, auto_dtype()[0])


def _status_kib(field: str) -> int | None:
    """A ``VmRSS``/``VmHWM`` value of /proc/self/status in KiB (None where /proc is unavailable)."""
    try:
        with open("/proc/self/status") as status:
            for line in status:
                if line.startswith(field + ":"):
                    return int(line.split()[1])
    except OSError:
        return None
    return None


def _reset_peak_rss() -> bool:
    """Reset the kernel's RSS high-water mark (Linux >= 4.0: write 5 to clear_refs)."""
    try:
        with open("/proc/self/clear_refs", "w") as refs:
            refs.write("5")
    except OSError:
        return False
    return True


def _peak_rss_child(queue: multiprocessing.Queue, path: str, width: int, height: int, threads: int,
                    checkpoint: str | None) -> None:
    torch.set_num_threads(threads)
    faithful, fast = build_paths(checkpoint)
    model = fast if path == "fast" else faithful
    del faithful, fast
    gc.collect()
    left, right = (to_tensor(v) for v in stereo_pair(width, height))
    built = _status_kib("VmRSS")
    reset = _reset_peak_rss()
    with torch.inference_mode():
        for _ in range(2):
            model(left, right)
    peak = _status_kib("VmHWM") if reset else None
    if peak is None or built is None:  # no /proc: the process-lifetime high-water mark
        built = peak = resource.getrusage(resource.RUSAGE_SELF).ru_maxrss
    queue.put((built, peak))


def peak_rss_mib(path: str, width: int, height: int, threads: int,
                 checkpoint: str | None = None) -> tuple[float, float]:
    """(RSS with ``path`` built, RSS high-water during two forwards) in MiB, in a fresh process."""
    context = multiprocessing.get_context("spawn")
    queue = context.Queue()
    child = context.Process(target=_peak_rss_child, args=(queue, path, width, height, threads, checkpoint))
    child.start()
    built, peak = queue.get(timeout=600)
    child.join()
    return built / 1024, peak / 1024


def sgbm_timer(left: np.ndarray, right: np.ndarray, threads: int) -> tuple[str, Callable[[], object]]:
    """(description, call) for OpenCV StereoSGBM on the pair."""
    try:
        from ccnext_core.stereo.sgbm import SgbmConfig, SgbmMatcher

        matcher = SgbmMatcher(SgbmConfig())
        name = "ccnext_core.stereo.sgbm.SgbmMatcher (default SgbmConfig)"
        return name, lambda: matcher.compute(left, right)
    except ImportError:
        import cv2

        cv2.setNumThreads(threads)
        sgbm = cv2.StereoSGBM_create(minDisparity=0, numDisparities=SGBM_DISPARITIES, blockSize=SGBM_BLOCK,
                                     P1=8 * 3 * SGBM_BLOCK**2, P2=32 * 3 * SGBM_BLOCK**2,
                                     mode=cv2.STEREO_SGBM_MODE_SGBM_3WAY)
        left_bgr, right_bgr = left[..., ::-1].copy(), right[..., ::-1].copy()
        return (f"cv2.StereoSGBM 3WAY, {SGBM_DISPARITIES} disparities, block {SGBM_BLOCK}",
                lambda: sgbm.compute(left_bgr, right_bgr))


def _candidate_paths(faithful: CCNeXt, fast: CCNeXt, width: int, height: int, threads: int,
                     runtimes: bool) -> tuple[dict[str, Callable], list[str], dict[str, str]]:
    """Every path to time at one size: {label: call(left, right)}, notes on paths left out, and
    {label: reason} for the paths this CPU cannot run (printed as rows, never run)."""
    from ccnext_core.runtime.exported import EXPORTED, build_exported, installed
    from ccnext_core.runtime.hardware import cpu_info

    fast_dtype = next(fast.decoder.parameters()).dtype
    other = torch.float32 if fast_dtype == torch.bfloat16 else torch.bfloat16
    paths: dict[str, Callable] = {"faithful fp32 (dense attn)": faithful,
                                  f"torch fused {_dtype_name(fast_dtype)} (auto)": fast}
    missing = cpu_info().bf16_missing() if other == torch.bfloat16 else ""
    unsupported = {f"torch fused {_dtype_name(other)}": missing} if missing else {}
    if not missing:
        paths[f"torch fused {_dtype_name(other)}"] = fast_inference_copy(faithful, other)
    notes = []
    for name in EXPORTED if runtimes else ():
        if not installed(name):
            notes.append(f"{name}: not installed")
            continue
        try:
            paths[f"{name} fp32 (ONNX)"] = build_exported(name, faithful, width, height, threads=threads)
        except CCNeXtError as err:
            notes.append(f"{name}: {err}")
    return paths, notes, unsupported


def measure_peaks(size: int = PEAK_SIZE,
                  precisions: tuple[str, ...] = ("fp32", "bf16", "int8")) -> dict[str, Peak]:
    """The matmul peaks (size x size products) at the current torch thread count, printed on one line.
    bf16 on a CPU without native bf16 is "unsupported" (torch would time an emulation)."""
    from ccnext_core.runtime.hardware import cpu_info

    missing = cpu_info().bf16_missing()
    peaks = {p: Peak(p, None, size, missing) if p == "bf16" and missing else matmul_peak(p, size)
             for p in precisions}
    print("  matmul peak: " + "; ".join(peak.describe() for peak in peaks.values()))
    return peaks


def network_macs(faithful: CCNeXt, width: int, height: int) -> int:
    """MACs of one stereo forward at (width, height), counted on the faithful weights with the banded
    attention the fused path computes (the dense form adds the out-of-band scores it masks)."""
    counted = CCNeXt(dataclasses.replace(faithful.config, banded_attention=True), faithful.convention).eval()
    counted.load_state_dict(faithful.state_dict())
    left, right = (to_tensor(v) for v in stereo_pair(width, height))
    return count_macs(counted, left, right)


def _path_precision(label: str) -> str | None:
    """The arithmetic a benchmark row runs ("fp32" / "bf16"), None for SGBM (no MACs counted)."""
    if label == "sgbm":
        return None
    return "bf16" if "bf16" in label.split() else "fp32"


def interleaved_peaks(peaks: dict[str, Peak], fp32_product_s: list[float],
                      size: int) -> tuple[dict[str, Peak], dict[str, Peak]]:
    """(peaks for the rows' medians, peaks for their minima): the fp32 one from the sgemm timed in
    every interleaved round (its median rate, and its best rate or the one measured before, whichever
    is higher), so a row and its peak see the same load; bf16 / int8 as measured before the rows."""
    by_median, by_min = dict(peaks), dict(peaks)
    if fp32_product_s:
        rate = size**3 / 1e9
        engine = peaks["fp32"].engine
        by_median["fp32"] = Peak("fp32", rate / statistics.median(fp32_product_s), size, engine=engine)
        best = max(rate / min(fp32_product_s), peaks["fp32"].gmacs or 0.0)
        by_min["fp32"] = Peak("fp32", best, size, engine=engine)
    return by_median, by_min


def roofline_cells(label: str, median_s: float, min_s: float, macs: int,
                   peaks: dict[str, Peak], peaks_min: dict[str, Peak] | None = None) -> tuple[str, str, dict]:
    """("GMAC/s" cell, "share of peak" cell, record fields) of one row: effective GMAC/s by the median
    and the share of the matmul peak of the row's precision by the median against ``peaks`` (by the
    minimum against ``peaks_min``, default ``peaks``)."""
    precision = _path_precision(label)
    if precision is None:
        return "-", "-", {}
    peak, peak_min = peaks[precision], (peaks_min or peaks)[precision]
    gmacs = macs / median_s / 1e9
    share, share_min = share_of_peak(macs, median_s, peak), share_of_peak(macs, min_s, peak_min)
    fields = {"gmacs": gmacs, "share_of_peak": share, "share_of_peak_min": share_min}
    if share is None:
        return f"{gmacs:.1f}", f"no {precision} peak", fields
    return f"{gmacs:.1f}", f"{share:.0%} ({share_min:.0%}) of {precision}", fields


def _component_macs(faithful: CCNeXt, left: torch.Tensor, right: torch.Tensor) -> dict[str, int]:
    """MACs per network part (stem, stages 0-3, cross-attention, decoder), torch's FLOP counter per
    module on the faithful weights with banded attention."""
    from torch.utils.flop_counter import FlopCounterMode

    counted = CCNeXt(dataclasses.replace(faithful.config, banded_attention=True), faithful.convention).eval()
    counted.load_state_dict(faithful.state_dict())
    counter = FlopCounterMode(display=False)
    with torch.no_grad(), counter:
        counted(left, right)
    flops = {name: sum(ops.values()) for name, ops in counter.get_flop_counts().items()}
    backbone = "CCNeXt.encoder.backbone."
    parts = {"stem": flops.get(backbone + "stem", 0)}
    stages = range(len(counted.encoder.backbone.stages))
    parts.update({f"stage {i}": flops.get(f"{backbone}stages.{i}", 0) for i in stages})
    parts["cross-attention"] = flops.get("CCNeXt.encoder", 0) - sum(parts.values())
    parts["decoder"] = flops.get("CCNeXt.decoder", 0)
    return {name: value // 2 for name, value in parts.items()}


def _timed_parts(model: CCNeXt) -> tuple[dict[str, list[float]], Callable[[], None]]:
    """Wrap the parts of ``model`` so each call adds its seconds to {part: [seconds]}; returns the
    dict and a function that removes the wrappers."""
    seconds: dict[str, list[float]] = {}
    restore = []

    def wrap(owner: object, attribute: str, part: str) -> None:
        inner = getattr(owner, attribute)

        def timed(*args: object, **kwargs: object) -> object:
            start = time.perf_counter()
            out = inner(*args, **kwargs)
            seconds.setdefault(part, []).append(time.perf_counter() - start)
            return out

        setattr(owner, attribute, timed)
        restore.append((owner, attribute))

    backbone = model.encoder.backbone
    wrap(backbone.stem, "forward", "stem")
    for i, stage in enumerate(backbone.stages):
        wrap(stage, "forward", f"stage {i}")
    for attention in model.encoder.attention:
        wrap(attention, "forward_stacked", "cross-attention")
    wrap(model.decoder, "forward", "decoder")
    return seconds, lambda: [delattr(owner, attribute) for owner, attribute in restore]


def print_breakdown(faithful: CCNeXt, paths: dict[str, CCNeXt], left: torch.Tensor, right: torch.Tensor,
                    peak: Peak, runs: int = 3) -> dict[str, dict[str, float]]:
    """Per part of the network (stem, stages, cross-attention, decoder, the rest): mean seconds per
    forward of each path in ``paths`` (interleaved, ``runs`` forwards each, after one warm-up), the
    part's MACs, and its GMAC/s and share of ``peak``. Returns {path: {part: mean seconds}}."""
    macs = _component_macs(faithful, left, right)
    wrapped = {label: _timed_parts(model) for label, model in paths.items()}
    totals: dict[str, list[float]] = {label: [] for label in paths}
    with torch.inference_mode():
        for model in paths.values():
            model(left, right)
        for seconds, _ in wrapped.values():
            seconds.clear()
        for _ in range(runs):
            for label, model in paths.items():
                totals[label].append(time_call(model, left, right))
    for _, restore in wrapped.values():
        restore()
    medians: dict[str, dict[str, float]] = {}
    for label, (seconds, _) in wrapped.items():
        per_forward = {part: sum(v) / runs for part, v in seconds.items()}
        per_forward["rest (input normalisation, cat, slicing)"] = max(
            0.0, statistics.fmean(totals[label]) - sum(per_forward.values()))
        medians[label] = per_forward
    print(f"\nbreakdown per part ({runs} interleaved forwards per path; ms = mean per forward; "
          f"share of the {peak.describe()})")
    print("| part | GMAC | " + " | ".join(f"{label} ms | GMAC/s | share" for label in paths) + " |")
    print("|---|---|" + "---|---|---|" * len(paths))
    for part in medians[next(iter(paths))]:
        part_macs = macs.get(part)
        cells = [f"{part_macs / 1e9:.2f}" if part_macs is not None else "-"]
        for label in paths:
            t = medians[label].get(part, 0.0)
            if part_macs is None or t <= 0:
                cells += [f"{t * 1e3:.0f}", "-", "-"]
            else:
                share = share_of_peak(part_macs, t, peak)
                cells += [f"{t * 1e3:.0f}", f"{part_macs / t / 1e9:.1f}",
                          "-" if share is None else f"{share:.0%}"]
        print(f"| {part} | " + " | ".join(cells) + " |")
    return medians


def _progress(message: str) -> None:
    """What the benchmark is doing now, on stderr (the tables stay on stdout), at once."""
    print(f"... {message}", file=sys.stderr, flush=True)


def _dtype_name(dtype: torch.dtype) -> str:
    return str(dtype).replace("torch.", "").replace("bfloat16", "bf16").replace("float32", "fp32")


def bench_model(sizes: list[tuple[int, int]], runs: int, threads: int, checkpoint: str | None = None,
                warmup: int = 2, memory: bool = True, profile: bool = False,
                runtimes: bool = True, peak_size: int = PEAK_SIZE) -> list[dict]:
    """Print one table per size (every path interleaved with SGBM) and return one record per size
    (latencies in seconds, memory in MiB). ``fast`` = the path precision auto picks on this CPU.
    Each size also measures the matmul peaks (``peak_size`` square) and counts the network's MACs,
    for every row's GMAC/s and share of the peak of its precision. The C heap keeps freed blocks, as
    in every CPU backend (``runtime.memory.retain_freed_memory``), so every path is timed as it runs there."""
    from ccnext_core.runtime.memory import retain_freed_memory

    retained = retain_freed_memory()
    torch.set_num_threads(threads)
    faithful, fast = build_paths(checkpoint)
    fast_dtype, cpu = auto_dtype()
    print(cpu)
    print(f"precision auto -> torch fused {_dtype_name(fast_dtype)}; threads {threads}, batch 1, weights "
          f"{'from ' + checkpoint if checkpoint else 'random'}; freed blocks "
          f"{'retained' if retained else 'given back (not glibc)'}; load average "
          f"{' '.join(f'{v:.1f}' for v in _load_average())} at start")
    records = []
    for index, (width, height) in enumerate(sizes, start=1):
        _progress(f"[{index}/{len(sizes)}] {width}x{height}, threads {threads}: matmul peaks, MACs and the "
                  f"paths ({'with' if runtimes else 'without'} the exported runtimes)")
        left_np, right_np = stereo_pair(width, height)
        left, right = to_tensor(left_np), to_tensor(right_np)
        sgbm_name, sgbm_call = sgbm_timer(left_np, right_np, threads)
        macs = network_macs(faithful, width, height)
        peaks = measure_peaks(peak_size)
        # The faster fp32 GEMM engine is timed in every round, beside the rows.
        sgemm, sgemm_s = product_call("fp32", peak_size, peaks["fp32"].engine), []
        paths, notes, unsupported = _candidate_paths(faithful, fast, width, height, threads, runtimes)
        labels = list(paths)
        _progress(f"[{index}/{len(sizes)}] {width}x{height}: {warmup} warm-up and {runs} timed rounds of "
                  f"{len(labels)} paths, SGBM and the GEMM")
        with torch.inference_mode():
            for _ in range(warmup):
                for call in paths.values():
                    call(left, right)
                sgbm_call()
            times: dict[str, list[float]] = {label: [] for label in [*labels, "sgbm"]}
            for _ in range(runs):  # interleaved: a load spike from elsewhere hits all paths alike
                for label, call in paths.items():
                    times[label].append(time_call(call, left, right))
                times["sgbm"].append(time_call(sgbm_call))
                sgemm_s.append(time_call(sgemm))
            want = faithful(left, right)
            diffs = {label: _sigma_differences(want, paths[label](left, right)) for label in labels[1:]}
        medians = {k: statistics.median(v) for k, v in times.items()}
        fast_label = labels[1]
        per_scale, tail = diffs[fast_label]
        record = {"size": f"{width}x{height}", "threads": threads, "runs": runs,
                  "sigma_max_abs_diff": max(per_scale),
                  "sigma_max_abs_diff_per_scale": per_scale, "sigma_p999_abs_diff_per_scale": tail,
                  "faithful_median_s": medians[labels[0]], "fast_median_s": medians[fast_label],
                  "sgbm_median_s": medians["sgbm"], "faithful_min_s": min(times[labels[0]]),
                  "fast_min_s": min(times[fast_label]), "sgbm_min_s": min(times["sgbm"]),
                  "paths": {label: {"median_s": medians[label], "min_s": min(times[label]),
                                    "sigma_max_abs_diff": max(diffs[label][0]) if label in diffs else 0.0,
                                    "sigma0_max_abs_diff": diffs[label][0][0] if label in diffs else 0.0}
                            for label in labels}, "unsupported": unsupported}
        record["speedup_median"] = record["faithful_median_s"] / record["fast_median_s"]
        record["gmac"] = macs / 1e9
        peaks, peaks_min = interleaved_peaks(peaks, sgemm_s, peak_size)
        record["peak_gmacs"] = {p: peak.gmacs for p, peak in peaks.items()}
        print(f"\n{width}x{height}, threads {threads}, {runs} interleaved runs (median / min ms; ratios of "
              f"medians); network {macs / 1e9:.2f} GMAC per pair; share of peak by the median (by the min): "
              f"fp32 GEMM ({peaks['fp32'].engine}) timed in every round: median "
              f"{peaks['fp32'].gmacs:.0f}, "
              f"best {peaks_min['fp32'].gmacs:.0f} GMAC/s")
        print("| path | median ms | min ms | speed-up vs faithful | time vs SGBM "
              "| max abs sigma diff (scale 0) | GMAC/s | share of peak |")
        print("|---|---|---|---|---|---|---|---|")
        for label in [*labels, "sgbm"]:
            name = f"SGBM: {sgbm_name}" if label == "sgbm" else label
            diff = "oracle" if label == labels[0] else "-" if label == "sgbm" else (
                f"{max(diffs[label][0]):.1e} ({diffs[label][0][0]:.1e})")
            gmacs, share, fields = roofline_cells(label, medians[label], min(times[label]), macs, peaks,
                                                  peaks_min)
            if label in record["paths"]:
                record["paths"][label].update(fields)
            print(f"| {name} | {medians[label] * 1e3:.0f} | {min(times[label]) * 1e3:.0f} | "
                  f"{medians[labels[0]] / medians[label]:.2f}x | {medians[label] / medians['sgbm']:.1f}x | "
                  f"{diff} | {gmacs} | {share} |")
        for label, reason in unsupported.items():
            print(f"| {label} | unsupported on this CPU: {reason} | | | | | | |")
        print(f"  max |sigma_fast - sigma_faithful| {record['sigma_max_abs_diff']:10.2e} "
              "for the auto path "
              "(per scale 0..3: " + ", ".join(f"{d:.1e}" for d in per_scale) + "; 99.9th percentile: "
              + ", ".join(f"{d:.1e}" for d in tail) + ")")
        for note in notes:
            print(f"  left out: {note}")
        print(f"  load average {' '.join(f'{v:.1f}' for v in _load_average())} after this size")
        if memory:
            _progress(f"[{index}/{len(sizes)}] {width}x{height}: peak memory, one fresh process per path")
            for path in ("faithful", "fast"):
                built, peak = peak_rss_mib(path, width, height, threads, checkpoint)
                record[f"{path}_peak_rss_mib"] = peak
                print(f"  peak RSS {path:8s} {peak:7.0f} MiB during 2 forwards (fresh process; "
                      f"{built:.0f} MiB with the model built, before them)")
        records.append(record)
    if profile:
        width, height = sizes[0]
        left, right = (to_tensor(v) for v in stereo_pair(width, height))
        print_profile(fast, left, right, f"fast path at {width}x{height}")
        with torch.inference_mode():
            peak = matmul_peak(_path_precision(_dtype_name(fast_dtype)) or "fp32", peak_size)
        print_breakdown(faithful, {"faithful": faithful, f"fused {_dtype_name(fast_dtype)} (auto)": fast},
                        left, right, peak)
    return records


MAX_THREADS = 256   # the node's num_threads bound; torch.set_num_threads(100000) dies of SIGSEGV


def parse_thread_counts(text: str) -> list[int]:
    """"1,2" -> [1, 2]; each count from 1 to MAX_THREADS."""
    try:
        counts = [int(v) for v in text.split(",") if v.strip()]
    except ValueError as err:
        raise ValueError(f"--threads must be a list of whole numbers, got {text!r}") from err
    if not counts or min(counts) < 1 or max(counts) > MAX_THREADS:
        raise ValueError(f"--threads must be whole numbers from 1 to {MAX_THREADS}, got {text!r}")
    return counts


def print_thread_summary(records: list[dict]) -> None:
    """One table over the thread counts: each torch path's median ms and share of its peak."""
    labels = [label for label in records[0]["paths"] if label.startswith("torch fused")]
    print("\nby thread count (median ms, share of the peak of its precision by the median):")
    print("| size | threads | fp32 GEMM peak GMAC/s | " + " | ".join(labels) + " |")
    print("|---|---|---|" + "---|" * len(labels))
    for r in records:
        cells = []
        for label in labels:
            path = r["paths"].get(label)
            share = path.get("share_of_peak") if path else None
            cells.append("-" if path is None else f"{path['median_s'] * 1e3:.0f} ms"
                         + ("" if share is None else f", {share:.0%}"))
        print(f"| {r['size']} | {r['threads']} | {r['peak_gmacs']['fp32']:.0f} | " + " | ".join(cells) + " |")


def _sigma_differences(want: dict, got: dict) -> tuple[list[float], list[float]]:
    """(max |diff| per scale, 99.9th percentile |diff| per scale) of the sigmoid maps present in both."""
    scales = [s for s in sorted(want) if s in got]
    diffs = [(want[s] - got[s].float()).abs().flatten() for s in scales]
    return [d.max().item() for d in diffs], [torch.quantile(d, 0.999).item() for d in diffs]


def _load_average() -> tuple[float, float, float]:
    try:
        return os.getloadavg()
    except OSError:
        return (float("nan"),) * 3


def print_profile(model: CCNeXt, left: torch.Tensor, right: torch.Tensor, title: str, rows: int = 15) -> None:
    """torch.profiler table of the ops that take the most self CPU time over three forwards."""
    from torch.profiler import ProfilerActivity, profile

    with torch.inference_mode():
        model(left, right)
        with profile(activities=[ProfilerActivity.CPU]) as prof:
            for _ in range(3):
                model(left, right)
    print(f"\nprofile ({title}, 3 forwards, torch.profiler, self CPU time):")
    print(prof.key_averages().table(sort_by="self_cpu_time_total", row_limit=rows))


def bench_attention(widths: list[int], runs: int, threads: int, fraction: float = 0.26,
                    channels: int = 64, height: int = 144, warmup: int = 2) -> list[dict]:
    """Dense (reference) vs banded CrossAttention, fp32, eval, on (1, C, H, w) pairs; prints a table."""
    from ccnext_core.model.attention import CrossAttention

    torch.set_num_threads(threads)
    dense = randomise_parameters(CrossAttention(channels, banded=False)).eval()
    banded = CrossAttention(channels, banded=True).eval()
    banded.load_state_dict(dense.state_dict())
    config = CCNeXtConfig(window_fraction=fraction)
    print(f"CrossAttention C={channels} H={height}, window fraction {fraction}, fp32, threads {threads}, "
          f"{runs} interleaved runs, median / min")
    records = []
    gen = torch.Generator().manual_seed(0)
    for width in widths:
        x1 = torch.randn(1, channels, height, width, generator=gen)
        x2 = torch.randn(1, channels, height, width, generator=gen)
        radius = config.window_radius(width, 4 * width, 2)
        with torch.inference_mode():
            for _ in range(warmup):
                dense(x1, x2, radius)
                banded(x1, x2, radius)
            t_dense, t_banded = [], []
            for _ in range(runs):
                t_dense.append(time_call(dense, x1, x2, radius))
                t_banded.append(time_call(banded, x1, x2, radius))
            diff = max((a - b).abs().max().item() for a, b in zip(dense(x1, x2, radius),
                                                                   banded(x1, x2, radius), strict=True))
        ratio = statistics.median(t_dense) / statistics.median(t_banded)
        band = (2 * radius + 1) / width
        flops = attention_macs(channels, height, width, radius)
        records.append({"width": width, "radius": radius, "dense_median_s": statistics.median(t_dense),
                        "banded_median_s": statistics.median(t_banded), "ratio": ratio, "max_abs_diff": diff,
                        "dense_gmac": flops[0] / 1e9, "band_gmac": flops[1] / 1e9})
        print(f"  w={width:4d} |k-j|<={radius:3d} (band {band:4.0%} of row): dense {summary(t_dense)}, "
              f"banded {summary(t_banded)}, ratio {ratio:5.2f} x (MAC bound {flops[0] / flops[1]:.2f} x: "
              f"{flops[0] / 1e9:.2f} vs {flops[1] / 1e9:.2f} GMAC), max |diff| {diff:.1e}")
    for a, b in zip(records, records[1:], strict=False):
        print(f"  w {a['width']} -> {b['width']}: dense x{b['dense_median_s'] / a['dense_median_s']:.2f}, "
              f"banded x{b['banded_median_s'] / a['banded_median_s']:.2f}")
    return records


def attention_macs(channels: int, height: int, width: int, radius: int) -> tuple[int, int]:
    """Multiply-adds of one CrossAttention call at batch 1: (dense form, in-band scores only).

    Projections: Q, K, V, W on both views (8 C x C per pixel); scores and weighted sums: 2 products per
    direction, C per (query, key) pair, over all w keys (dense) or the in-band keys (banded)."""
    projections = 8 * height * width * channels * channels
    keys = sum(min(width, j + radius + 1) - max(0, j - radius) for j in range(width))
    return (projections + 4 * height * width * width * channels,
            projections + 4 * height * keys * channels)


@quiet_closed_pipe
def main(argv: list[str] | None = None) -> int:
    parser = argparse.ArgumentParser(prog="ccnext-bench", description=__doc__.split("\n")[0])
    sub = parser.add_subparsers(dest="command", required=True)
    model = sub.add_parser("model", help="faithful vs fast network, and StereoSGBM")
    model.add_argument("--sizes", default="640x192,1280x384", help="WIDTHxHEIGHT list (multiples of 32)")
    model.add_argument("--runs", type=int, default=10)
    model.add_argument("--threads", default="2",
                       help="intra-op threads; a list (1,2) runs every size at each, one after another")
    model.add_argument("--checkpoint", help="weights to time instead of random ones (load_model path)")
    model.add_argument("--no-memory", dest="memory", action="store_false", help="skip the peak-RSS children")
    model.add_argument("--profile", action="store_true", help="torch.profiler table of the fast path")
    model.add_argument("--no-runtimes", dest="runtimes", action="store_false",
                       help="skip the exported runtimes (ONNX Runtime, OpenVINO)")
    attention = sub.add_parser("attention", help="dense vs banded cross-attention")
    attention.add_argument("--widths", default="160,320,640")
    attention.add_argument("--runs", type=int, default=10)
    attention.add_argument("--threads", type=int, default=2)
    attention.add_argument("--fraction", type=float, default=0.26)
    args = parser.parse_args(argv)
    if hasattr(sys.stdout, "reconfigure"):
        sys.stdout.reconfigure(line_buffering=True)   # each table line as it comes, also through a pipe
    try:
        if args.runs < 1:
            raise ValueError("--runs must be >= 1")
        if args.command == "model":
            thread_counts = parse_thread_counts(args.threads)
            records = []
            for threads in thread_counts:
                records += bench_model(parse_sizes(args.sizes), args.runs, threads, args.checkpoint,
                                       memory=args.memory, profile=args.profile, runtimes=args.runtimes)
            if len(thread_counts) > 1:
                print_thread_summary(records)
        else:
            bench_attention([int(w) for w in args.widths.split(",")], args.runs, args.threads, args.fraction)
    except (CCNeXtError, ValueError) as err:
        print(f"error: {err}", file=sys.stderr)
        return 2
    return 0


if __name__ == "__main__":
    sys.exit(main())
