"""Bags and comparisons for the fleet tests (`ccnext-bag process` over many bags, ranges, Ray)."""

from pathlib import Path

import numpy as np

from ccnext_core.bags.io import BagReader, deserialize
from ccnext_core.scenes.sample import SceneConfig, write_sample_bag

REPO = Path(__file__).resolve().parents[1]
SAMPLE = REPO / "bags" / "synthetic_stereo"
# A "long" recording kept small: 20 s at 1 Hz of 128x64 frames (divisible by 32 for the network).
LONG = SceneConfig(width=128, height=64, fx=72.15, fy=72.15, cx=63.5, cy=31.5, frames=20, rate_hz=1.0,
                   supersample=1)
SGBM_PARAMS = ["--param", "disparity_range=32", "--param", "correlation_window_size=5",
               "--outputs", "depth,disparity"]


def write_long_bag(path: Path) -> Path:
    write_sample_bag(path, LONG)
    return path


def _fields(value):
    """A message as nested tuples, arrays as (dtype, shape, bytes): equal exactly when every field
    is bit-identical (CDR padding bytes, which rclpy leaves uninitialised, are not compared)."""
    if isinstance(value, np.ndarray):
        return ("array", value.dtype.str, value.shape, value.tobytes())
    if isinstance(value, (list, tuple)):
        return tuple(_fields(v) for v in value)
    if hasattr(value, "__dataclass_fields__"):
        return tuple((name, _fields(getattr(value, name))) for name in value.__dataclass_fields__)
    return value


def bag_messages(path: Path) -> list:
    """(topic, log time, fields) of every message of a bag, in log-time order."""
    with BagReader(path) as reader:
        return [(m.topic, m.log_time_ns, _fields(deserialize(m))) for m in reader.messages()]
