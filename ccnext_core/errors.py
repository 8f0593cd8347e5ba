"""Error classes, one per subsystem, so callers can catch exactly what they can handle."""


class CCNeXtError(Exception):
    """Base class of every error raised on purpose by ccnext_core."""


class CalibrationError(CCNeXtError, ValueError):
    """A camera calibration (CameraInfo, calibration file) is missing, inconsistent or degenerate."""


class CheckpointError(CCNeXtError):
    """A weights file cannot be read or does not match the network it is loaded into."""


class ModelInputError(CCNeXtError, ValueError):
    """A tensor handed to the network has an unusable shape, dtype or range."""


class ImageEncodingError(CCNeXtError, ValueError):
    """An image buffer has an unsupported encoding or does not hold the data its header claims."""


class BagError(CCNeXtError):
    """A bag is missing, truncated, corrupt or lacks a requested topic."""


class DatasetError(CCNeXtError):
    """A dataset folder or split file is missing or malformed."""


class ParamsFileError(CCNeXtError, ValueError):
    """A ROS 2 parameter file is missing, not YAML, or has no section for the node."""


class MaskError(CCNeXtError, ValueError):
    """A robot mask image is missing, unreadable or of the wrong size."""
