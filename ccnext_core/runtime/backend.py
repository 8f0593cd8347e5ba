"""Disparity backends behind one interface: images of any size in, disparity px at image size out.

`CCNeXtBackend` wraps a loaded CCNeXt network: it resizes the pair to the network input size with a
plain (non aspect-preserving) resize, runs the network, converts the full-resolution sigmoid to
disparity at the network width with the model's training convention, and resizes the disparity
back to the image size. Because the resize is plain, a disparity of d px at network width w is
d * W / w px at image width W (ccnext_core.stereo.geometry.resize_disparity applies that factor); rows
need no factor since disparity is horizontal. Plain resize keeps every network pixel on image
content (no padding the network never saw in training) at the cost of a small aspect change
for sizes like KITTI's 1242x375 -> 640x192.

`make_backend(BackendConfig)` builds either backend; the classical `SgbmMatcher` lives in sgbm.py.
"""

from __future__ import annotations

import contextlib
from dataclasses import dataclass, field
from typing import Any

import cv2
import numpy as np

from ccnext_core.errors import CCNeXtError, ModelInputError
from ccnext_core.stereo.images import resize_rgb
from ccnext_core.stereo.sgbm import SgbmConfig, SgbmMatcher

from .memory import retain_freed_memory

BACKENDS = ("ccnext", "sgbm")
DEVICES = ("auto", "cpu", "cuda")
PRECISIONS = ("auto", "fp32", "bf16", "fp16")


class BackendError(CCNeXtError, ValueError):
    """A backend cannot be built as configured (device, precision, input size)."""


@dataclass(frozen=True)
class BackendConfig:
    """Which backend to build and how.

    name: "ccnext" or "sgbm". weights: checkpoint file or release directory (ccnext).
    device: "auto" | "cpu" | "cuda". precision: "auto" | "fp32" | "bf16" | "fp16" (fp16 on CUDA only;
    auto: see ccnext_core.runtime.hardware.choose_precision).
    input_width, input_height: network input size px, positive multiples of 32.
    num_threads: CPU threads for torch / OpenCV, 0 leaves the library default.
    runtime: "torch" | "onnxruntime" | "openvino" | "auto" (ccnext; see ccnext_core.runtime.exported).
    """

    name: str = "sgbm"
    weights: str = ""
    device: str = "auto"
    precision: str = "auto"
    input_width: int = 640
    input_height: int = 192
    num_threads: int = 0
    runtime: str = "torch"
    sgbm: SgbmConfig = field(default_factory=SgbmConfig)


def resolve_device(device: str) -> str:
    """"auto" -> "cuda" when available else "cpu"; raises BackendError for unknown or absent devices."""
    import torch

    if device not in DEVICES:
        raise BackendError(f"device must be one of {', '.join(DEVICES)}, got {device!r}")
    if device == "auto":
        return "cuda" if torch.cuda.is_available() else "cpu"
    if device == "cuda" and not torch.cuda.is_available():
        raise BackendError("device 'cuda' was requested but torch sees no CUDA device")
    return device


class CCNeXtBackend:
    """CCNeXt network as a disparity backend.

    model: a CCNeXt in eval mode with a `convention` attribute
    (ccnext_core.model.convention.DisparityConvention);
    model(left, right) with (B,3,h,w) float in [0,1] returns {0: sigma_0 (B,1,h,w), ...}.
    input_width, input_height: network size px (multiples of 32). device: "cpu" | "cuda" | "auto".
    precision: "fp32" (the faithful network) | "bf16" (on the CPU: the fused channels_last bf16
    copy from network.fast_inference_copy; on CUDA: autocast) | "fp16" (autocast, CUDA only) |
    "auto" (hardware.choose_precision: fused bf16 where the CPU has native bf16, else fused fp32;
    fp16 autocast on CUDA). ``choice`` (hardware.PrecisionChoice) and ``cpu`` (hardware.CpuInfo)
    say what was picked and why; ``describe()`` is the start-up log line.
    runtime: "torch" (the above) | "onnxruntime" | "openvino" (the cached ONNX export, fp32) | "auto"
    (the fastest of those installed, timed at start-up on the input size, or read from the cache;
    ``runtime_timings`` holds the medians in seconds). num_threads: for the exported runtimes, 0 =
    their default. Raises BackendError for bad settings and hardware.UnsupportedPrecisionError where
    precision bf16 cannot run on this CPU (at construction, never per frame).
    """

    name = "ccnext"
    # Smallest disparity step reported in stereo_msgs/DisparityImage: the output is continuous,
    # so this is the KITTI disparity-PNG quantum, a harmless positive value for consumers dividing by it.
    delta_d = 1.0 / 256.0

    def __init__(self, model: Any, input_width: int = 640, input_height: int = 192, device: str = "auto",
                 precision: str = "auto", runtime: str = "torch", num_threads: int = 0) -> None:
        import torch

        from .exported import RUNTIMES
        from .hardware import choose_precision, cpu_info, ensure_runs

        for name, value in (("input_width", input_width), ("input_height", input_height)):
            if int(value) <= 0 or int(value) % 32:
                raise BackendError(f"{name} must be a positive multiple of 32, got {value}")
        if precision not in PRECISIONS:
            raise BackendError(f"precision must be one of {', '.join(PRECISIONS)}, got {precision!r}")
        self.device = resolve_device(device)
        if precision == "fp16" and self.device != "cuda":
            raise BackendError("precision fp16 needs a CUDA device; use bf16 or fp32 on the CPU")
        if runtime not in RUNTIMES:
            raise BackendError(f"runtime must be one of {', '.join(RUNTIMES)}, got {runtime!r}")
        if not hasattr(model, "convention"):
            raise BackendError("the model has no `convention` attribute (load it with "
                               "ccnext_core.model.checkpoint.load_model)")
        self.input_width, self.input_height = int(input_width), int(input_height)
        try:
            self.cpu = cpu_info()
        except ValueError as err:
            raise BackendError(str(err)) from err
        if precision == "auto" and runtime not in ("torch", "auto"):
            # an exported runtime computes fp32 only: auto means fp32 there, even where the CPU has bf16
            precision = "fp32"
        self.choice = choose_precision(precision, self.device, self.cpu, torch.backends.mkldnn.is_available())
        if runtime in ("torch", "auto"):  # an exported runtime refuses bf16 itself (it computes fp32)
            ensure_runs(self.choice, self.cpu)
        self.precision = self.choice.precision
        if self.device == "cpu":  # each forward's large buffers reused, not faulted in afresh (memory.py)
            retain_freed_memory()
        self.model = model.to(self.device).eval()
        # On the CPU the fused copy beats autocast (weights cast and packed once, attention in fp32).
        self._fused = self.choice.fused
        if self._fused:
            from ccnext_core.model.network import fast_inference_copy

            dtype = torch.bfloat16 if self.precision == "bf16" else torch.float32
            self.model = fast_inference_copy(self.model, dtype)
        self._torch = torch
        self.runtime, self.runtime_timings = "torch", {}
        if runtime != "torch":
            self._use_runtime(model, runtime, num_threads)

    def _use_runtime(self, model: Any, runtime: str, num_threads: int) -> None:
        """Replace the torch model by the exported runtime asked for, or by the fastest (auto)."""
        from .export import cache_dir
        from .exported import (
            EXPORTED,
            build_exported,
            choice_key,
            installed,
            read_choice,
            time_runners,
            write_choice,
        )

        if runtime != "auto" and self.precision != "fp32":
            raise BackendError(f"runtime {runtime} computes fp32; use precision fp32 or auto "
                               f"(got {self.choice.requested})")
        if runtime != "auto":
            try:
                self.model = build_exported(runtime, model, self.input_width, self.input_height,
                                            self.device, num_threads)
            except CCNeXtError as err:
                raise BackendError(f"runtime {runtime}: {err}") from err
            self.runtime = runtime
            return
        if self.precision != "fp32":  # the exported runtimes compute fp32 only
            return
        directory = cache_dir()
        key = choice_key(self.cpu.describe(), self.device, self.input_width, self.input_height,
                         self.choice.describe())
        cached = read_choice(directory, key)
        names = [cached] if cached in EXPORTED else [] if cached == "torch" else [
            n for n in EXPORTED if installed(n)]
        runners: dict[str, Any] = {"torch": self.model}
        for name in names:
            try:
                runners[name] = build_exported(name, model, self.input_width, self.input_height, self.device,
                                               num_threads, directory)
            except CCNeXtError as err:
                self.runtime_timings[f"{name} unavailable: {err}"] = float("nan")
        if cached is None:
            self.runtime_timings.update(time_runners(runners, self.input_width, self.input_height))
            timed = {n: t for n, t in self.runtime_timings.items() if n in runners}
            best = min(timed, key=timed.get)
            write_choice(directory, key, best, timed)
        else:
            best = cached if cached in runners else "torch"
        self.runtime, self.model = best, runners[best]

    def describe(self) -> str:
        """One line for the start-up log: device, precision choice and, on the CPU, the CPU found."""
        if self.runtime == "torch":
            line = f"{self.device}, {self.choice.describe()}, runtime torch"
        else:
            line = (f"{self.device}, runtime {self.runtime} (fp32 ONNX export; "
                    f"precision {self.choice.requested})")
        if self.runtime_timings:
            line += " (" + ", ".join(f"{n} {t * 1e3:.0f} ms" if t == t else n
                                     for n, t in self.runtime_timings.items()) + ")"
        return line + (f"; {self.cpu.describe()}" if self.device == "cpu" else "")

    def disparity_search_range(self, width: int) -> tuple[float, float]:
        """(smallest, largest) disparity px the trained convention can produce for images `width` px wide."""
        return self.model.convention.disparity_range(width)

    def _autocast(self) -> contextlib.AbstractContextManager:
        torch = self._torch
        if self.precision == "fp32" or self._fused:
            return contextlib.nullcontext()
        dtype = torch.bfloat16 if self.precision == "bf16" else torch.float16
        return torch.autocast(device_type=self.device, dtype=dtype)

    def _to_tensor(self, image: np.ndarray) -> Any:
        torch = self._torch
        small = resize_rgb(image, self.input_width, self.input_height)
        tensor = torch.from_numpy(np.ascontiguousarray(small)).permute(2, 0, 1)[None]
        return tensor.to(self.device, non_blocking=True).float().div_(255.0)

    def compute(self, left: np.ndarray, right: np.ndarray) -> np.ndarray:
        """(H, W, 3) uint8 RGB pair -> (H, W) float32 disparity px of the left view at (H, W), > 0."""
        from ccnext_core.model.convention import sigmoid_to_disparity
        from ccnext_core.stereo.geometry import resize_disparity

        _check_pair(left, right)
        torch = self._torch
        with torch.inference_mode():
            left_t, right_t = self._to_tensor(left), self._to_tensor(right)
            with self._autocast():
                sigma = self.model(left_t, right_t)[0]
            disparity = sigmoid_to_disparity(sigma.float(), self.input_width, self.model.convention)
            small = disparity[0, 0].cpu().numpy().astype(np.float32)
        return resize_disparity(small, left.shape[1], left.shape[0])

    def compute_batch(self, lefts: list[np.ndarray], rights: list[np.ndarray]) -> list[np.ndarray]:
        """Several pairs (each (H_i, W_i, 3) uint8 RGB; sizes may differ between pairs) in one forward
        of batch len(lefts) at the network input size -> [(H_i, W_i) float32 disparity px]. Exported
        runtimes are fixed at batch 1: there one forward per pair (what `compute` gives)."""
        from ccnext_core.model.convention import sigmoid_to_disparity
        from ccnext_core.stereo.geometry import resize_disparity

        if self.runtime != "torch" or len(lefts) == 1:
            return [self.compute(left, right) for left, right in zip(lefts, rights, strict=True)]
        for left, right in zip(lefts, rights, strict=True):
            _check_pair(left, right)
        torch = self._torch
        with torch.inference_mode():
            left_t = torch.cat([self._to_tensor(left) for left in lefts])
            right_t = torch.cat([self._to_tensor(right) for right in rights])
            with self._autocast():
                sigma = self.model(left_t, right_t)[0]
            disparity = sigmoid_to_disparity(sigma.float(), self.input_width, self.model.convention)
            small = disparity[:, 0].cpu().numpy().astype(np.float32)
        return [resize_disparity(small[i], left.shape[1], left.shape[0]) for i, left in enumerate(lefts)]


def close_backend(backend: Any) -> None:
    """Release what a backend holds outside Python objects (a child process); a no-op for the others."""
    close = getattr(backend, "close", None)
    if close is not None:
        close()


def _check_pair(left: np.ndarray, right: np.ndarray) -> None:
    """ModelInputError unless left and right are (H, W, 3) uint8 RGB of one size."""
    for side, image in (("left", left), ("right", right)):
        if image.ndim != 3 or image.shape[2] != 3 or image.dtype != np.uint8:
            raise ModelInputError(
                f"{side} image must be (H, W, 3) uint8 RGB, got {image.shape} {image.dtype}")
    if left.shape != right.shape:
        raise ModelInputError(f"left and right images differ in size: {left.shape} vs {right.shape}")


def set_num_threads(num_threads: int, torch_too: bool = True) -> None:
    """CPU threads for OpenCV and (`torch_too`) torch; 0 leaves them at their defaults.

    sgbm passes torch_too False: importing torch only to set its threads cost every sgbm worker of
    `ccnext-bag process --jobs` seconds and ~190 MiB for nothing.
    """
    if num_threads > 0:
        cv2.setNumThreads(int(num_threads))
        if torch_too:
            import torch

            torch.set_num_threads(int(num_threads))


def make_backend(config: BackendConfig) -> CCNeXtBackend | SgbmMatcher:
    """Build the configured backend; raises BackendError or CheckpointError (bad weights)."""
    if config.name not in BACKENDS:
        raise BackendError(f"backend must be one of {', '.join(BACKENDS)}, got {config.name!r}")
    set_num_threads(config.num_threads, torch_too=config.name == "ccnext")
    if config.name == "sgbm":
        return SgbmMatcher(config.sgbm)
    if not config.weights:
        raise BackendError("backend ccnext needs weights (a checkpoint file or the authors' "
                           "release directory)")
    from ccnext_core.model.checkpoint import load_model

    device = resolve_device(config.device)
    model = load_model(config.weights, device=device)
    return CCNeXtBackend(model, config.input_width, config.input_height, device, config.precision,
                         config.runtime, config.num_threads)
