"""ONNX export of a CCNeXt network, and the on-disk cache of exports keyed by the weights' content.

    ccnext-export onnx --weights W --size WxH -o model.onnx [--opset N]
    ccnext-export onnx --weights W --size WxH --int8 --calibration BAG -o model-int8.onnx

``--int8`` writes the int8 post-training quantization of the export instead (quantize.py), calibrated
on ``--calibration-pairs`` stereo pairs of the bag.

The exported graph is the single-decoder network in eval mode with the banded attention kernel (the
band is fixed by the input size, so the graph has a fixed input size): inputs ``left``, ``right``
(1, 3, H, W) float32 RGB in [0, 1]; output ``sigma`` (1, 1, H, W), the scale-0 sigmoid of the left view.
The disparity convention (ccnext_core.model.convention.DisparityConvention), the network configuration and
the input size are stored as model metadata (``ccnext.*`` keys), so a consumer can turn sigma into
disparity px without the checkpoint: ``disparity = sigmoid_to_disparity(sigma, W, convention)``.

``cached_onnx`` exports on the fly into a cache directory (``$CCNEXT_CACHE_DIR``, default
``~/.cache/ccnext``) under a name made of the SHA-256 of the weights' tensors, the size and the torch
version: changed weights get a new export, the same weights reuse it. Needs ``onnx`` and
``onnxscript`` (torch's exporter); ExportError says so when they are missing.
"""

from __future__ import annotations

import argparse
import contextlib
import dataclasses
import hashlib
import json
import logging
import os
import sys
import tempfile
import types
import warnings
from collections.abc import Iterator
from pathlib import Path

import torch
from torch import nn

from ccnext_core.cli import quiet_closed_pipe
from ccnext_core.errors import CCNeXtError
from ccnext_core.model.attention import band_mask, tile_masks

INPUT_NAMES = ("left", "right")
OUTPUT_NAME = "sigma"
METADATA_PREFIX = "ccnext."
DEFAULT_OPSET = 18


class ExportError(CCNeXtError):
    """The network cannot be exported (missing exporter packages, bad size, exporter failure)."""


class _ScaleZero(nn.Module):
    """(left, right) -> the scale-0 sigma only (what the backends use; heads 1-3 are dropped)."""

    def __init__(self, model: nn.Module) -> None:
        super().__init__()
        self.model = model

    def forward(self, left: torch.Tensor, right: torch.Tensor) -> torch.Tensor:
        return self.model(left, right)[0]


@contextlib.contextmanager
def _quiet_exporter() -> Iterator[None]:
    """torch.onnx's warnings and log lines off while it runs (they bury ``make bench``'s tables)."""
    logger = logging.getLogger("torch.onnx")
    level = logger.level
    logger.setLevel(logging.ERROR)
    try:
        with warnings.catch_warnings():
            warnings.simplefilter("ignore", UserWarning)
            warnings.simplefilter("ignore", FutureWarning)
            warnings.simplefilter("ignore", DeprecationWarning)
            yield
    finally:
        logger.setLevel(level)


def exportable_copy(model: nn.Module) -> nn.Module:
    """An fp32 eval-mode CPU copy of a single-decoder ``model`` with the banded attention kernel (plain
    modules: the fused oneDNN ops of fastpath.py have no ONNX form; the runtimes fuse themselves)."""
    from ccnext_core.model.network import CCNeXt

    if model.config.decoder != "single":
        raise ExportError("export needs a single-decoder model (load it with checkpoint.load_model)")
    with torch.inference_mode(False), torch.no_grad():
        copy = CCNeXt(dataclasses.replace(model.config, banded_attention=True), model.convention)
        copy.load_state_dict({k: v.detach().float().cpu() for k, v in model.state_dict().items()})
    return copy.eval().requires_grad_(False)


def weights_digest(model: nn.Module) -> str:
    """SHA-256 (hex) of the state dict's names, dtypes, shapes and bytes, plus the configuration."""
    digest = hashlib.sha256(repr(model.config).encode())
    for name, tensor in sorted(model.state_dict().items()):
        t = tensor.detach().cpu().contiguous().reshape(-1)
        digest.update(f"{name}:{t.dtype}:{tuple(t.shape)}".encode())
        digest.update(t.view(torch.uint8).numpy().tobytes() if t.numel() else b"")
    return digest.hexdigest()


def metadata(model: nn.Module, width: int, height: int) -> dict[str, str]:
    """The ``ccnext.*`` metadata of an export: convention, config, size, weights digest."""
    return {METADATA_PREFIX + "convention": json.dumps(dataclasses.asdict(model.convention)),
            METADATA_PREFIX + "config": json.dumps(dataclasses.asdict(model.config), default=str),
            METADATA_PREFIX + "input_size": f"{width}x{height}",
            METADATA_PREFIX + "output": "sigma: scale-0 sigmoid of the left view, (1, 1, H, W); "
                                        "disparity = convention.sigmoid_to_disparity(sigma, W)",
            METADATA_PREFIX + "weights_sha256": weights_digest(model)}


def export_onnx(model: nn.Module, width: int, height: int, path: str | os.PathLike,
                opset: int = DEFAULT_OPSET) -> Path:
    """Write ``model`` (single decoder) at the fixed input size to ``path``; returns the path."""
    from ccnext_core.model.network import SIZE_MULTIPLE

    if width % SIZE_MULTIPLE or height % SIZE_MULTIPLE or min(width, height) < 64:
        raise ExportError(f"size {width}x{height}: both must be multiples of {SIZE_MULTIPLE} and >= 64")
    try:
        import onnx
        import onnxscript  # noqa: F401  (torch's exporter needs it)
    except ImportError as err:
        raise ExportError(f"ONNX export needs the onnx and onnxscript packages ({err}); "
                          "run scripts/setup.sh") from err
    copy = exportable_copy(model)
    example = tuple(torch.rand(1, 3, height, width, generator=torch.Generator().manual_seed(0)) for _ in "lr")
    path = Path(path)
    path.parent.mkdir(parents=True, exist_ok=True)
    try:
        # The exporter's own chatter (torchvision ops it skips, pytree deprecations) says nothing about
        # this model; errors still raise.
        with torch.inference_mode(False), torch.no_grad(), _quiet_exporter():
            program = torch.onnx.export(_ScaleZero(copy).eval(), example, input_names=list(INPUT_NAMES),
                                        output_names=[OUTPUT_NAME], opset_version=opset, dynamo=True,
                                        verbose=False)
    except Exception as err:  # the exporter raises many types; one clear error for the caller
        raise ExportError(f"torch.onnx.export failed at {width}x{height}: {err}") from err
    finally:
        # The exporter traces with fake tensors, and the attention's lru-cached band masks made during
        # the trace would be fake: later real forwards at this size would return fake tensors.
        band_mask.cache_clear()
        tile_masks.cache_clear()
    proto = program.model_proto
    for key, value in metadata(copy, width, height).items():
        entry = proto.metadata_props.add()
        entry.key, entry.value = key, value
    tmp = path.with_suffix(path.suffix + ".tmp")
    onnx.save(proto, str(tmp))
    tmp.replace(path)  # atomic: a concurrent reader never sees half a file
    return path


def read_metadata(path: str | os.PathLike) -> dict[str, str]:
    """The ``ccnext.*`` metadata of an exported file (prefix stripped)."""
    import onnx

    proto = onnx.load(str(path), load_external_data=False)
    return {p.key[len(METADATA_PREFIX):]: p.value for p in proto.metadata_props
            if p.key.startswith(METADATA_PREFIX)}


def cache_dir() -> Path:
    """$CCNEXT_CACHE_DIR, else ~/.cache/ccnext (falls back to the temp dir without a home)."""
    env = os.environ.get("CCNEXT_CACHE_DIR")
    if env:
        return Path(env).expanduser()
    home = Path.home() if "HOME" in os.environ else Path(tempfile.gettempdir())
    return home / ".cache" / "ccnext"


def cached_onnx(model: nn.Module, width: int, height: int, directory: Path | None = None) -> Path:
    """The export of ``model`` at width x height from the cache, exporting it first if absent."""
    directory = directory or cache_dir()
    name = f"ccnext-{weights_digest(model)[:16]}-{width}x{height}-torch{torch.__version__.split('+')[0]}.onnx"
    path = directory / name
    if not path.exists():
        export_onnx(model, width, height, path)
    return path


@quiet_closed_pipe
def main(argv: list[str] | None = None) -> int:
    parser = argparse.ArgumentParser(prog="ccnext-export", description=__doc__.split("\n")[0])
    sub = parser.add_subparsers(dest="command", required=True)
    onnx_cmd = sub.add_parser("onnx", help="export the network to ONNX at a fixed input size")
    onnx_cmd.add_argument("--weights", required=True, help="checkpoint file or release directory")
    onnx_cmd.add_argument("--size", default="640x192", help="network input WIDTHxHEIGHT (multiples of 32)")
    onnx_cmd.add_argument("-o", "--output", required=True, help="ONNX file to write")
    onnx_cmd.add_argument("--opset", type=int, default=DEFAULT_OPSET)
    onnx_cmd.add_argument("--int8", action="store_true",
                          help="write the int8 static quantization (onnxruntime QDQ) of the export")
    onnx_cmd.add_argument("--calibration", default="", help="bag whose stereo pairs calibrate --int8")
    onnx_cmd.add_argument("--calibration-pairs", type=int, default=None,
                          help="pairs of the bag used for calibration (default 8, spread over the bag)")
    args = parser.parse_args(argv)
    from ccnext_core.cli import parse_sizes
    from ccnext_core.model.checkpoint import load_model

    from . import quantize

    try:
        sizes = parse_sizes(args.size)
        if len(sizes) != 1:
            raise ExportError(f"--size takes one WIDTHxHEIGHT, got {args.size!r}")
        ((width, height),) = sizes
        if args.int8 != bool(args.calibration):
            raise ExportError("--int8 and --calibration BAG go together")
        model = load_model(args.weights)
        if args.int8:
            path = _export_int8(model, width, height, args, quantize)
        else:
            path = export_onnx(model, width, height, args.output, args.opset)
    except (CCNeXtError, OSError, ValueError) as err:
        print(f"error: {err}", file=sys.stderr)
        return 2
    kind = f"int8, calibrated on {args.calibration}" if args.int8 else "fp32"
    print(f"wrote {path} ({width}x{height}, {kind}, opset {args.opset}, weights sha256 "
          f"{weights_digest(model)[:16]})")
    return 0


def _export_int8(model: nn.Module, width: int, height: int, args: argparse.Namespace,
                 quantize: types.ModuleType) -> Path:
    count = args.calibration_pairs or quantize.DEFAULT_CALIBRATION_PAIRS
    feeds = quantize.calibration_inputs(args.calibration, width, height, count)
    with tempfile.TemporaryDirectory() as tmp:
        fp32 = export_onnx(model, width, height, Path(tmp) / "fp32.onnx", args.opset)
        return quantize.quantize_onnx(fp32, args.output, feeds)


if __name__ == "__main__":
    sys.exit(main())
