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
    "load_model": "ccnext_core.model.checkpoint",
    "save_model": "ccnext_core.model.checkpoint",
    "CCNeXt": "ccnext_core.model.network",
    "to_single_view": "ccnext_core.model.network",
    "fast_inference_copy": "ccnext_core.model.network",
    "DisparityConvention": "ccnext_core.model.convention",
    "sigmoid_to_disparity": "ccnext_core.model.convention",
    "CCNeXtConfig": "ccnext_core.model.config",
    "StereoCamera": "ccnext_core.stereo.geometry",
    "CameraInfoData": "ccnext_core.stereo.geometry",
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
