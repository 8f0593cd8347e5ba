"""CCNeXt stereo depth: network, stereo geometry, losses, training and evaluation.

Pure PyTorch/numpy; nothing here imports ROS. Heavy names are imported lazily so that
geometry-only users do not pay for importing torch.
"""

from importlib import import_module
from typing import Any

from .errors import (
    BagError,
    CalibrationError,
    CCNeXtError,
    CheckpointError,
    DatasetError,
    ImageEncodingError,
    ModelInputError,
)

__version__ = "0.1.0"

_LAZY = {
    "load_model": "ccnext_core.checkpoint",
    "save_model": "ccnext_core.checkpoint",
    "CCNeXt": "ccnext_core.network",
    "to_single_view": "ccnext_core.network",
    "fast_inference_copy": "ccnext_core.network",
    "DisparityConvention": "ccnext_core.convention",
    "sigmoid_to_disparity": "ccnext_core.convention",
    "CCNeXtConfig": "ccnext_core.config",
    "StereoCamera": "ccnext_core.geometry",
    "CameraInfoData": "ccnext_core.geometry",
}

__all__ = [
    "BagError",
    "CalibrationError",
    "CCNeXtError",
    "CheckpointError",
    "DatasetError",
    "ImageEncodingError",
    "ModelInputError",
    *_LAZY,
]


def __getattr__(name: str) -> Any:
    if name in _LAZY:
        return getattr(import_module(_LAZY[name]), name)
    raise AttributeError(f"module 'ccnext_core' has no attribute {name!r}")
