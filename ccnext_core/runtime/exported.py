"""Inference runtimes for the CCNeXt backend, and ``runtime: auto`` = the fastest one, measured.

* ``torch``: the network in torch (faithful, fused fast path or autocast: see hardware.py);
* ``onnxruntime``: the ONNX export (export.py) in ONNX Runtime, CPU EP; the CUDA and TensorRT EPs
  come first when the installed build has them and the device is cuda;
* ``openvino``: the ONNX export compiled by OpenVINO for its CPU device.

Every runner is a callable ``(left, right) -> {0: sigma}`` on (1, 3, H, W) float tensors in [0, 1]
at its fixed size, with the model's ``convention``, like the torch module it replaces. The exported
runtimes compute in fp32. ``auto`` times each available runner on a synthetic pair at the configured
size (one warm-up, then ``AUTO_RUNS`` interleaved runs, median) and keeps the fastest; the choice is
written to ``runtime-choice.json`` in the export cache directory, keyed by CPU, device, size,
precision and the runtime versions, and read from there on the next start.
"""

from __future__ import annotations

import importlib.metadata
import json
import statistics
import time
from collections.abc import Callable
from pathlib import Path
from typing import Any

import numpy as np
import torch

from ccnext_core.errors import CCNeXtError

RUNTIMES = ("torch", "onnxruntime", "openvino", "auto")
EXPORTED = ("onnxruntime", "openvino")
AUTO_RUNS = 3
_MODULES = {"onnxruntime": "onnxruntime", "openvino": "openvino"}


class RuntimeSelectionError(CCNeXtError, ValueError):
    """A runtime is unknown, not installed, or cannot run the configured model."""


def installed(runtime: str) -> bool:
    """True when the runtime's Python package can be imported (torch always)."""
    if runtime == "torch":
        return True
    try:
        __import__(_MODULES[runtime])
    except ImportError:
        return False
    return True


def versions() -> dict[str, str]:
    """Installed versions of torch and of the exported runtimes (absent ones left out)."""
    found = {"torch": torch.__version__}
    for name in ("onnxruntime", "openvino", "onnx"):
        try:
            found[name] = importlib.metadata.version(name)
        except importlib.metadata.PackageNotFoundError:
            continue
    return found


class _ExportedRunner:
    """Common part: fixed (1, 3, H, W) inputs, numpy in, {0: torch tensor} out."""

    name = ""

    def __init__(self, model: Any, width: int, height: int) -> None:
        self.convention = model.convention
        self.width, self.height = width, height

    def _check(self, left: torch.Tensor, right: torch.Tensor) -> tuple[np.ndarray, np.ndarray]:
        from ccnext_core.errors import ModelInputError

        want = (1, 3, self.height, self.width)
        for side, t in (("left", left), ("right", right)):
            if tuple(t.shape) != want:
                raise ModelInputError(f"{self.name} runs the export at {want}; {side} is {tuple(t.shape)}")
        return (np.ascontiguousarray(left.detach().float().cpu().numpy()),
                np.ascontiguousarray(right.detach().float().cpu().numpy()))

    def eval(self) -> _ExportedRunner:  # the backend calls model.eval(); nothing to switch
        return self


class OnnxRuntimeRunner(_ExportedRunner):
    name = "onnxruntime"

    def __init__(self, model: Any, path: Path, width: int, height: int, device: str = "cpu",
                 threads: int = 0) -> None:
        import onnxruntime as ort

        super().__init__(model, width, height)
        options = ort.SessionOptions()
        options.graph_optimization_level = ort.GraphOptimizationLevel.ORT_ENABLE_ALL
        if threads > 0:
            options.intra_op_num_threads = threads
        available = ort.get_available_providers()
        wanted = ["CPUExecutionProvider"]
        if device == "cuda":
            gpu = ("TensorrtExecutionProvider", "CUDAExecutionProvider")
            wanted = [p for p in gpu if p in available] + wanted
        self.providers = [p for p in wanted if p in available]
        self.session = ort.InferenceSession(str(path), options, providers=self.providers)

    def __call__(self, left: torch.Tensor, right: torch.Tensor) -> dict[int, torch.Tensor]:
        l_np, r_np = self._check(left, right)
        (sigma,) = self.session.run(None, {"left": l_np, "right": r_np})
        return {0: torch.from_numpy(sigma)}


class OpenVinoRunner(_ExportedRunner):
    name = "openvino"

    def __init__(self, model: Any, path: Path, width: int, height: int, threads: int = 0) -> None:
        import openvino as ov

        super().__init__(model, width, height)
        config = {"INFERENCE_PRECISION_HINT": "f32"}  # else OpenVINO runs bf16 on AMX CPUs
        if threads > 0:
            config["INFERENCE_NUM_THREADS"] = threads
        self.compiled = ov.Core().compile_model(str(path), "CPU", config)
        self.request = self.compiled.create_infer_request()

    def __call__(self, left: torch.Tensor, right: torch.Tensor) -> dict[int, torch.Tensor]:
        l_np, r_np = self._check(left, right)
        result = self.request.infer({"left": l_np, "right": r_np})
        return {0: torch.from_numpy(np.array(next(iter(result.values()))))}


def build_exported(runtime: str, model: Any, width: int, height: int, device: str = "cpu",
                   threads: int = 0, directory: Path | None = None) -> _ExportedRunner:
    """The ONNX runner ``runtime`` for ``model`` at width x height (export cached on disk)."""
    from .export import cached_onnx

    if runtime not in EXPORTED:
        raise RuntimeSelectionError(f"runtime must be one of {', '.join(EXPORTED)}, got {runtime!r}")
    if not installed(runtime):
        raise RuntimeSelectionError(f"runtime {runtime!r} is not installed (pip package {runtime}; "
                                    "scripts/setup.sh installs it)")
    path = cached_onnx(model, width, height, directory)
    if runtime == "onnxruntime":
        return OnnxRuntimeRunner(model, path, width, height, device, threads)
    if device != "cpu":
        raise RuntimeSelectionError("runtime openvino runs on the CPU here; use device cpu")
    return OpenVinoRunner(model, path, width, height, threads)


def time_runners(runners: dict[str, Callable], width: int, height: int,
                 runs: int = AUTO_RUNS) -> dict[str, float]:
    """Median seconds per forward of each runner on one synthetic pair, interleaved."""
    gen = torch.Generator().manual_seed(0)
    left, right = (torch.rand(1, 3, height, width, generator=gen) for _ in range(2))
    times: dict[str, list[float]] = {name: [] for name in runners}
    with torch.inference_mode():
        for runner in runners.values():
            runner(left, right)
        for _ in range(runs):
            for name, runner in runners.items():
                start = time.perf_counter()
                runner(left, right)
                times[name].append(time.perf_counter() - start)
    return {name: statistics.median(t) for name, t in times.items()}


def choice_key(cpu_describe: str, device: str, width: int, height: int, precision: str) -> str:
    runtime_versions = ",".join(f"{k}={v}" for k, v in sorted(versions().items()))
    return f"{cpu_describe}|{device}|{width}x{height}|{precision}|{runtime_versions}"


def read_choice(directory: Path, key: str) -> str | None:
    try:
        cached = json.loads((directory / "runtime-choice.json").read_text())
    except (OSError, ValueError):
        return None
    entry = cached.get(key) if isinstance(cached, dict) else None
    return entry.get("runtime") if isinstance(entry, dict) else None


def write_choice(directory: Path, key: str, runtime: str, timings: dict[str, float]) -> None:
    path = directory / "runtime-choice.json"
    try:
        cached = json.loads(path.read_text())
        cached = cached if isinstance(cached, dict) else {}
    except (OSError, ValueError):
        cached = {}
    cached[key] = {"runtime": runtime, "median_s": timings}
    directory.mkdir(parents=True, exist_ok=True)
    tmp = path.with_suffix(".tmp")
    tmp.write_text(json.dumps(cached, indent=1, sort_keys=True))
    tmp.replace(path)
