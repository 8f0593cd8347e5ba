"""Int8 post-training static quantization of the ONNX export with ONNX Runtime, calibrated on a bag.

    ccnext-export onnx --weights W --size WxH --int8 --calibration BAG [--calibration-pairs N] -o m.onnx

The fp32 export (export.py) is quantized in ONNX Runtime's QDQ format: the weights of the
convolutions and matrix products per output channel to int8, their input activations per tensor to
uint8 with ranges from min/max calibration over N stereo pairs of the bag (resized to the network
size like the node does). Only ``Conv`` and ``MatMul`` are quantized (the exporter's ``Gemm``
nodes have non-constant biases): softmax, layer norm,
the sigmoid heads and the disparity arithmetic stay fp32. ``reduce_range`` (7-bit weights) is on
because CPUs without VNNI run u8 x s8 products with VPMADDUBSW, whose int16 sums can saturate at
8 bits. The result keeps the ``ccnext.*`` metadata of the fp32 export plus ``ccnext.quantization``.

How it compares with fp32, in speed and in disparity, is measured (docs/BENCHMARKS.md), not assumed.
"""

from __future__ import annotations

import os
import tempfile
from collections.abc import Iterator, Sequence
from pathlib import Path

import numpy as np

from ccnext_core.errors import CCNeXtError

QUANTIZED_OPS = ("Conv", "MatMul")
DEFAULT_CALIBRATION_PAIRS = 8
FALLBACK_SLOP_S = 0.02   # per-camera stamps (KITTI raw): nearest partner within this, as the node's sync_slop
QUANTIZATION_NOTE = ("int8 QDQ (onnxruntime static, per-channel int8 weights with reduce_range, uint8 "
                     "activations, min/max calibration); ops: " + ", ".join(QUANTIZED_OPS))


class QuantizationError(CCNeXtError):
    """Int8 quantization cannot be done (no calibration pairs, onnxruntime missing, quantizer failure)."""


def network_input(rgb: np.ndarray, width: int, height: int) -> np.ndarray:
    """(H, W, 3) uint8 RGB -> (1, 3, height, width) float32 in [0, 1], resized as the backend does."""
    from ccnext_core.stereo.images import resize_rgb

    small = resize_rgb(rgb, width, height)
    return np.ascontiguousarray(small.transpose(2, 0, 1)[None], dtype=np.float32) / np.float32(255.0)


def calibration_inputs(bag: str | os.PathLike, width: int, height: int,
                       count: int = DEFAULT_CALIBRATION_PAIRS) -> list[dict[str, np.ndarray]]:
    """Up to ``count`` stereo pairs of ``bag`` spread over its length, as {"left", "right"} arrays.

    The pairs are the bag's detected rig (bagio.iter_stereo_frames), paired by equal stamps, or by
    the nearest stamp within FALLBACK_SLOP_S when no stamps are equal (cameras stamped one by one);
    when the bag holds more than ``count`` pairs every k-th is taken so the calibration sees the
    whole recording.
    Raises QuantizationError when the bag has no stereo pair.
    """
    from ccnext_core.bags.io import iter_stereo_frames
    from ccnext_core.errors import BagError

    if count <= 0:
        raise QuantizationError(f"calibration pairs must be positive, got {count}")
    try:
        frames = [(f.left, f.right) for f in iter_stereo_frames(bag)]
        if not frames:
            frames = [(f.left, f.right) for f in iter_stereo_frames(bag, approximate=True,
                                                                   slop_s=FALLBACK_SLOP_S)]
    except (BagError, OSError) as err:
        raise QuantizationError(f"calibration bag {bag}: {err}") from err
    if not frames:
        raise QuantizationError(f"calibration bag {bag} has no stereo pair")
    picked = [frames[i] for i in np.linspace(0, len(frames) - 1, min(count, len(frames))).round().astype(int)]
    return [{"left": network_input(left, width, height), "right": network_input(right, width, height)}
            for left, right in picked]


class _Feeds:
    """onnxruntime.quantization.CalibrationDataReader over a list of input feeds."""

    def __init__(self, feeds: Sequence[dict[str, np.ndarray]]) -> None:
        self._feeds: Iterator[dict[str, np.ndarray]] = iter(feeds)

    def get_next(self) -> dict[str, np.ndarray] | None:
        return next(self._feeds, None)


def quantize_onnx(fp32_path: str | os.PathLike, out_path: str | os.PathLike,
                  feeds: Sequence[dict[str, np.ndarray]]) -> Path:
    """Write the int8 QDQ model of the fp32 ONNX file ``fp32_path`` to ``out_path``, calibrated on
    ``feeds`` (each {"left", "right"}: (1, 3, H, W) float32 in [0, 1] at the export's size)."""
    try:
        import onnx
        from onnxruntime.quantization import CalibrationMethod, QuantFormat, QuantType, quantize_static
        from onnxruntime.quantization.shape_inference import quant_pre_process
    except ImportError as err:
        raise QuantizationError(f"int8 quantization needs onnxruntime and onnx ({err}); "
                                "run scripts/setup.sh") from err
    if not feeds:
        raise QuantizationError("no calibration pairs")
    out_path = Path(out_path)
    out_path.parent.mkdir(parents=True, exist_ok=True)
    metadata = {p.key: p.value for p in onnx.load(str(fp32_path), load_external_data=False).metadata_props}
    with tempfile.TemporaryDirectory() as tmp:
        prepared = Path(tmp) / "prepared.onnx"
        quantized = Path(tmp) / "int8.onnx"
        try:
            quant_pre_process(str(fp32_path), str(prepared), skip_symbolic_shape=True)
            quantize_static(str(prepared), str(quantized), _Feeds(feeds), quant_format=QuantFormat.QDQ,
                            op_types_to_quantize=list(QUANTIZED_OPS), per_channel=True, reduce_range=True,
                            activation_type=QuantType.QUInt8, weight_type=QuantType.QInt8,
                            calibrate_method=CalibrationMethod.MinMax)
        except Exception as err:  # the quantizer raises many types; one clear error for the caller
            raise QuantizationError(f"onnxruntime quantization failed: {err}") from err
        proto = onnx.load(str(quantized))
    del proto.metadata_props[:]
    for key, value in {**metadata, "ccnext.quantization": QUANTIZATION_NOTE}.items():
        entry = proto.metadata_props.add()
        entry.key, entry.value = key, value
    tmp_out = out_path.with_suffix(out_path.suffix + ".tmp")
    onnx.save(proto, str(tmp_out))
    tmp_out.replace(out_path)
    return out_path
