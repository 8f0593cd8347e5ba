"""Every depth_node parameter, defined once: declared on the rclpy node and read from YAML files.

`PARAMETERS` is the single table (name, default, description, range or choices). The node
declares it with ParameterDescriptors (`declare_parameters`); offline tools read the same names
from a ROS 2 params file (`load_params_file`). Both paths end in `build_config`, which validates
everything at once and returns the frozen `DepthNodeConfig` or raises `ParameterError` with one
line naming the parameter and the problem.
"""

from __future__ import annotations

import difflib
import math
import re
import reprlib
from collections.abc import Iterable, Mapping
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

from ccnext_core.bags.params_file import read_params_file
from ccnext_core.cli import printable
from ccnext_core.errors import MaskError, ParamsFileError
from ccnext_core.paths import check_file_or_directory
from ccnext_core.runtime.backend import BackendConfig
from ccnext_core.stereo.sgbm import PARAMETER_NAMES as SGBM_PARAMETER_NAMES
from ccnext_core.stereo.sgbm import SgbmConfig

_SGBM_DEFAULTS = SgbmConfig()
MIN_STATUS_PERIOD_S = 0.1   # a shorter period floods the log and takes a core (0.001: 800 lines/s)
# A smaller weight would let a new frame in only after millions of frames; below ~1e-16, 1 - alpha is
# 1.0 and the warm-up of a split run divided by log(1) = 0.
MIN_TEMPORAL_ALPHA = 1e-3
# Several rigs with ccnext: one pair per forward by default. Measured on a 2-core AMD EPYC, 3 rigs of
# 640x192, fp32: peak RSS ... (docs/BENCHMARKS.md, "Several rigs").
MAX_BATCH_DEFAULT = 1
MAX_RIGS = 16   # rigs one node serves (parameter rigs)


class ParameterError(ValueError):
    """A node parameter (or params file) is unusable; the message is one line for the user."""


@dataclass(frozen=True)
class ParamSpec:
    """One parameter: its type is the type of `default` (bool, int, float or str)."""

    name: str
    default: bool | int | float | str
    description: str
    choices: tuple[str, ...] = ()
    min: float | None = None          # inclusive
    max: float | None = None          # inclusive
    multiple_of: int = 1              # ints only
    live: bool = False                # settable at run time (`ros2 param set`), applied between pairs

    @property
    def type(self) -> type:
        return type(self.default)


PARAMETERS: tuple[ParamSpec, ...] = (
    # backend
    ParamSpec("backend", "auto", "disparity backend: ccnext (network, needs weights), sgbm (OpenCV "
              "StereoSGBM) or auto (ccnext when weights is set, else sgbm)",
              choices=("auto", "ccnext", "sgbm")),
    ParamSpec("weights", "", "CCNeXt weights: a project checkpoint file or a directory with the authors' "
              "release files (encoder.pth + decoder_reduced.pt / decoder.pth)"),
    ParamSpec("device", "auto", "torch device for ccnext: cpu, cuda or auto (cuda when available)",
              choices=("auto", "cpu", "cuda")),
    ParamSpec("precision", "auto",
              "ccnext arithmetic: auto (CPU: fused bf16 fast path where the CPU has native bf16 "
              "(AMX/AVX512-BF16), else fused fp32 fast path; CUDA: fp16 autocast), fp32 (faithful "
              "network), bf16 (CPU: fused bf16 fast path, refused at start where torch cannot run bf16, e.g. "
              "AVX2-only CPUs; CUDA: autocast) or fp16 (CUDA only)",
              choices=("auto", "fp32", "bf16", "fp16")),
    ParamSpec("runtime", "torch",
              "ccnext inference runtime: torch, onnxruntime or openvino (the ONNX export, fp32, exported on "
              "the fly and cached by weights hash) or auto (the fastest installed one, timed at start-up "
              "on the input size; the choice is cached)",
              choices=("torch", "onnxruntime", "openvino", "auto")),
    ParamSpec("backend_process", "auto",
              "where the ccnext backend runs: child (a separate process: a lifecycle cleanup gives all of "
              "its memory back, and a crashed backend is restarted with the next pair; each pair and its "
              "disparity are copied through shared memory), inline (in the node's process) or auto (child in "
              "depth_lifecycle_node, inline in depth_node); sgbm always runs inline",
              choices=("auto", "child", "inline")),
    # At 32 px the network's H/32 map is one pixel and the decoder's reflection padding fails.
    ParamSpec("input_width", 640, "network input width px (images are resized to it; multiple of 32, >= 64)",
              min=64, max=4096, multiple_of=32),
    ParamSpec("input_height", 192,
              "network input height px (images are resized to it; multiple of 32, >= 64)",
              min=64, max=4096, multiple_of=32),
    ParamSpec("num_threads", 0, "CPU threads for torch / OpenCV; 0 leaves the library default",
              min=0, max=256),
    ParamSpec("max_batch", MAX_BATCH_DEFAULT,
              "several rigs (rigs) with ccnext: the most rigs' pairs in one forward of the shared network; "
              "1: the rigs take turns, one pair per forward in the order the pairs came (a pair waits at "
              "most one forward per other rig); a batch of B holds B pairs' activations at once; 0: every "
              "rig ready (no cap)", min=0, max=MAX_RIGS),
    # pairing
    ParamSpec("approximate_sync", False, "pair left/right images by nearest stamp within sync_slop instead "
              "of exactly equal stamps"),
    ParamSpec("sync_slop", 0.02, "approximate sync: largest left/right stamp difference in seconds",
              min=0.0, max=10.0),
    ParamSpec("queue_size", 5, "images kept per camera while waiting for the other camera", min=1, max=1000),
    # depth
    ParamSpec("min_depth", 0.1, "depths below this (metres) are published as invalid", min=1e-6, max=1e6,
              live=True),
    ParamSpec("max_depth", 100.0, "depths above this (metres) are published as invalid", min=1e-6, max=1e6,
              live=True),
    ParamSpec("baseline", 0.0, "stereo baseline in metres; 0 computes it from the camera_info P matrices",
              min=0.0, max=1e3),
    ParamSpec("depth_encoding", "32FC1", "depth image encoding: 32FC1 metres, NaN invalid (REP 118) or "
              "16UC1 millimetres, 0 invalid", choices=("32FC1", "16UC1"), live=True),
    ParamSpec("publish_colour_cloud", True, "add the packed rgb field (left image colours) to points2",
              live=True),
    ParamSpec("point_stride", 1, "points2 keeps every point_stride-th pixel in each direction",
              min=1, max=64, live=True),
    # confidence
    ParamSpec("confidence_method", "lr_check", "per-pixel confidence on the confidence topic: lr_check "
              "(left-right consistency with the right view's disparity from a second backend pass on the "
              "mirrored, swapped pair; computed only while confidence has subscribers or min_confidence "
              "> 0) or none", choices=("lr_check", "none"), live=True),
    ParamSpec("min_confidence", 0.0, "depth, disparity and points with a confidence below this are "
              "published as invalid; 0 off (needs confidence_method lr_check)", min=0.0, max=1.0, live=True),
    ParamSpec("post_process", False, "ccnext: average with the prediction on the mirrored pair "
              "(monodepth2's flip post-processing; a second network pass)", live=True),
    # depth filters: hole filling and temporal filter (ccnext_core.stereo.holes, ccnext_core.stereo.temporal)
    ParamSpec("fill_holes_max_px", 0, "fill invalid runs of at most this many pixels along a row that have "
              "valid pixels on both sides, inside the searched area: interpolated where the sides agree, the "
              "farther (left) side's disparity where the run is an occlusion band (as wide as the jump to a "
              "nearer right side), else left invalid; filled pixels get a confidence <= 0.5; 0 off",
              min=0, max=4096, live=True),
    ParamSpec("temporal_alpha", 0.0, "temporal filter: weight of the new frame in a per-pixel moving "
              "average of the disparity, [0.001, 1]; 0 off", min=0.0, max=1.0, live=True),
    ParamSpec("temporal_delta", 0.25, "temporal filter: a disparity change larger than this (px) is taken "
              "at once instead of averaged", min=0.0, max=1e4, live=True),
    ParamSpec("temporal_hold_frames", 0, "temporal filter: an invalid pixel keeps its last valid disparity "
              "for up to this many frames; 0 off", min=0, max=1000, live=True),
    # inputs
    ParamSpec("rectify", False, "rectify both images in the node from their camera_infos (K, D, R, P; "
              "for a raw stereo camera); false expects rectified images"),
    ParamSpec("max_image_pixels", 16_777_216, "images with more pixels (width x height) are dropped with "
              "a warning before decoding", min=1, max=2**31 - 1),
    # QoS and status
    ParamSpec("image_qos_reliability", "auto", "reliability of the image and camera_info "
              "subscriptions: auto (each takes what its publishers offer: reliable when all offer "
              "reliable, else best effort), best_effort or reliable; qos_overrides win",
              choices=("auto", "best_effort", "reliable")),
    ParamSpec("image_qos_depth", 5, "history depth of the image and camera_info subscriptions",
              min=1, max=1000),
    ParamSpec("image_transport", "raw", "image transport of the inputs (image_transport's name): raw "
              "(<image topic>, sensor_msgs/Image) or compressed (<image topic>/compressed, jpeg/png "
              "sensor_msgs/CompressedImage)", choices=("raw", "compressed")),
    ParamSpec("status_period_s", 5.0, f"seconds between status lines (>= {MIN_STATUS_PERIOD_S:g}); 0 turns "
              "them off", min=0.0, max=3600.0, live=True),
    ParamSpec("warning_throttle_s", 5.0,
              "a repeated input warning is logged at most once per this many seconds",
              min=0.0, max=3600.0, live=True),
    # sgbm (stereo_image_proc names)
    ParamSpec("min_disparity", int(_SGBM_DEFAULTS.min_disparity), "sgbm: smallest disparity searched, px",
              min=-2048, max=2048, live=True),
    ParamSpec("disparity_range", int(_SGBM_DEFAULTS.disparity_range), "sgbm: number of disparities "
              "searched, px (multiple of 16)", min=16, max=2048, multiple_of=16, live=True),
    ParamSpec("correlation_window_size", int(_SGBM_DEFAULTS.correlation_window_size),
              "sgbm: matching block size, px (odd)", min=1, max=255, live=True),
    ParamSpec("uniqueness_ratio", float(_SGBM_DEFAULTS.uniqueness_ratio),
              "sgbm: margin in % by which the best cost must beat the second best", min=0.0, max=100.0,
              live=True),
    ParamSpec("speckle_size", int(_SGBM_DEFAULTS.speckle_size),
              "sgbm: largest disparity blob treated as speckle and removed, px; 0 off", min=0, max=100000,
              live=True),
    ParamSpec("speckle_range", int(_SGBM_DEFAULTS.speckle_range),
              "sgbm: largest disparity variation within one connected blob, px", min=0, max=1000, live=True),
    ParamSpec("disp12_max_diff", int(_SGBM_DEFAULTS.disp12_max_diff),
              "sgbm: largest left-right check difference, px (OpenCV always checks; <= 1 means 1 px)",
              min=0, max=1000, live=True),
    ParamSpec("P1", float(_SGBM_DEFAULTS.p1), "sgbm: penalty for a disparity change of 1 between neighbours",
              min=0.0, max=1e8, live=True),
    ParamSpec("P2", float(_SGBM_DEFAULTS.p2), "sgbm: penalty for larger disparity changes (>= P1)",
              min=0.0, max=1e8, live=True),
    ParamSpec("full_dp", bool(_SGBM_DEFAULTS.full_dp), "sgbm: full 8-direction dynamic programming (slower)",
              live=True),
    ParamSpec("prefilter_cap", int(_SGBM_DEFAULTS.prefilter_cap), "sgbm: clip of the prefiltered image "
              "derivatives", min=1, max=63, live=True),
    # clouds, calibration health, robot mask
    ParamSpec("points_voxel_size", 0.0, "points2 as an unorganised voxel-grid cloud: one point per occupied "
              "voxel of this edge (metres) at the centroid of its points, with their mean rgb; 0 keeps "
              "the organised cloud", min=0.0, max=100.0, live=True),
    ParamSpec("points_period_s", 0.0, "least time between two points2 clouds by message stamp, seconds "
              "(depth and the other outputs keep the input rate); 0 publishes a cloud for every pair",
              min=0.0, max=3600.0, live=True),
    ParamSpec("calibration_check_period_s", 10.0, "seconds of message time between calibration health "
              "checks (baseline, intrinsics, sizes, row alignment of feature matches; /diagnostics and "
              "the log); each new calibration is checked at once; 0 turns the periodic re-check off",
              min=0.0, max=86400.0, live=True),
    ParamSpec("mask_image", "", "robot mask: path to a PNG of the left image's size whose zero pixels "
              "are invalid in depth, disparity, points2 and the other outputs; empty for none",
              live=True),
)

SPECS: dict[str, ParamSpec] = {spec.name: spec for spec in PARAMETERS}
# Several stereo rigs in one node (docs/DEPTH_NODE.md, "Several cameras"): `rigs` names them (a string
# array, outside the table: it selects the topics, it configures no camera); `<rig>.<name>` overrides a
# per-camera parameter for one rig. The shared model's parameters and the node's status line are node-wide.
RIGS = "rigs"
RIGS_DESCRIPTION = ("stereo rigs served by this node, one per name: inputs <rig>/left/image_rect ..., "
                    "outputs <rig>/depth ...; <rig>.<parameter> overrides a per-camera parameter for one "
                    "rig; empty: one rig on the plain topics")
NODE_WIDE = ("backend", "weights", "device", "precision", "runtime", "input_width", "input_height",
             "backend_process", "num_threads", "max_batch", "status_period_s", "warning_throttle_s")
PER_RIG = tuple(spec.name for spec in PARAMETERS if spec.name not in NODE_WIDE)
_RIG_NAME = re.compile(r"[A-Za-z][A-Za-z0-9_]{0,63}\Z")
# Names the ROS tooling itself puts into params files; accepted and ignored (qos_overrides.* too).
_ROS_OWN = ("use_sim_time", "qos_overrides", "start_type_description_service")
_UNKNOWN_NAMED = 5   # unknown names an error lists (a file may hold thousands)

@dataclass(frozen=True)
class DepthNodeConfig:
    """Validated node configuration; `backend` is what ccnext_core.runtime.backend.make_backend takes."""

    backend: BackendConfig
    backend_auto_selected: bool = False   # backend was "auto" and resolved to sgbm: tell how to load weights
    backend_process: str = "auto"         # "auto" | "child" | "inline": the node resolves auto
    approximate_sync: bool = False
    sync_slop: float = 0.02
    queue_size: int = 5
    min_depth: float = 0.1
    max_depth: float = 100.0
    baseline: float = 0.0
    depth_encoding: str = "32FC1"
    publish_colour_cloud: bool = True
    point_stride: int = 1
    image_qos_reliability: str = "auto"
    image_qos_depth: int = 5
    image_transport: str = "raw"
    status_period_s: float = 5.0
    warning_throttle_s: float = 5.0
    rectify: bool = False
    max_image_pixels: int = 16_777_216
    confidence_method: str = "lr_check"
    min_confidence: float = 0.0
    post_process: bool = False
    fill_holes_max_px: int = 0
    temporal_alpha: float = 0.0
    temporal_delta: float = 0.25
    temporal_hold_frames: int = 0
    values: Mapping[str, Any] = field(default_factory=dict, compare=False, repr=False)  # every raw value
    # The robot mask read when mask_image was set: (H, W) bool, True = keep; None without one. A live
    # change of another parameter carries it over unread (live_update), so an edited file on disk never
    # changes a running node.
    mask: Any = field(default=None, compare=False, repr=False)

    # Clouds, calibration health and robot mask (read from values: see the parameter table).
    @property
    def max_batch(self) -> int:
        """Several rigs with ccnext: the most pairs in one forward (0: no cap)."""
        return self.values.get("max_batch", MAX_BATCH_DEFAULT)

    @property
    def points_voxel_size(self) -> float:
        return self.values.get("points_voxel_size", 0.0)

    @property
    def points_period_s(self) -> float:
        return self.values.get("points_period_s", 0.0)

    @property
    def calibration_check_period_s(self) -> float:
        return self.values.get("calibration_check_period_s", 10.0)

    @property
    def mask_image(self) -> str:
        """Expanded path of the robot mask, "" for none."""
        path = self.values.get("mask_image", "").strip()
        return str(Path(path).expanduser()) if path else ""


def default_values() -> dict[str, Any]:
    """{name: default} of every parameter."""
    return {spec.name: spec.default for spec in PARAMETERS}


def _check_value(spec: ParamSpec, value: Any) -> Any:
    """Type, choice and range check of one value; returns it unchanged or raises ParameterError."""
    expected = spec.type
    # bool is an int subclass in Python, and an int is not a double for ROS: both stay errors here.
    if type(value) is not expected:
        hint = f" (write {float(value)!r})" if expected is float and type(value) is int else ""
        raise ParameterError(f"parameter '{spec.name}' must be {expected.__name__}, got "
                             f"{type(value).__name__} {shown(value)}{hint}")
    if spec.choices and value not in spec.choices:
        raise ParameterError(
            f"parameter '{spec.name}' must be one of {', '.join(spec.choices)}; got {shown(value)}")
    if expected is float and not math.isfinite(value):
        raise ParameterError(f"parameter '{spec.name}' must be finite, got {value!r}")
    if spec.min is not None and value < spec.min or spec.max is not None and value > spec.max:
        raise ParameterError(f"parameter '{spec.name}' = {value!r} is outside [{spec.min}, {spec.max}]")
    if expected is int and spec.multiple_of > 1 and value % spec.multiple_of:
        raise ParameterError(
            f"parameter '{spec.name}' = {value} must be a positive multiple of {spec.multiple_of}")
    return value


def shown(value: Any, limit: int = 80) -> str:
    """`repr(value)` for an error line, escaped and cut to `limit` characters: a value from a file may be
    megabytes long, or a list nested in itself many times, so the repr itself is bounded (reprlib)."""
    bounded = reprlib.Repr()   # attributes, not keywords: Python 3.11
    bounded.maxlevel, bounded.maxlist, bounded.maxtuple, bounded.maxdict = 3, 6, 6, 6
    bounded.maxstring = bounded.maxother = limit
    text = bounded.repr(value)
    more = f" ({len(value)} characters)" if isinstance(value, str) and len(value) > limit else ""
    return printable(text, limit) + more


def is_ros_own(name: str) -> bool:
    """Parameters rclpy / the ROS tooling define themselves (use_sim_time, qos_overrides.<topic>...)."""
    return name in _ROS_OWN or name.startswith("qos_overrides.")


def check_rig_names(rigs: Iterable[Any]) -> tuple[str, ...]:
    """The rig names of parameter `rigs`, checked: ROS name tokens, unique, no parameter's name, at most
    MAX_RIGS. Raises ParameterError naming the first bad one."""
    names = tuple(rigs)
    if len(names) > MAX_RIGS:
        raise ParameterError(f"parameter 'rigs' names {len(names)} rigs; at most {MAX_RIGS}")
    for name in names:
        if not isinstance(name, str) or not _RIG_NAME.match(name):
            raise ParameterError(f"parameter 'rigs': {shown(name)} is not a rig name (a letter, then "
                                 "letters, digits or _; it becomes a topic namespace)")
        if name in SPECS or name == RIGS or is_ros_own(name):
            raise ParameterError(f"parameter 'rigs': {name!r} is a parameter's name; name the rig otherwise")
    if len(set(names)) != len(names):
        twice = sorted({n for n in names if names.count(n) > 1})
        raise ParameterError(f"parameter 'rigs' names {', '.join(twice)} more than once")
    return names


def split_rig_values(values: Mapping[str, Any], rigs: Iterable[str]) -> tuple[dict[str, Any],
                                                                               dict[str, dict[str, Any]]]:
    """(node-wide values, {rig: {parameter: value}}) of `values`, whose `<rig>.<parameter>` names are
    one rig's overrides (the ROS 2 YAML `front: {max_depth: 40.0}` -> `front.max_depth`).

    Raises ParameterError with one line for a node-wide parameter set for one rig, and for an unknown
    parameter (of a rig too, with the closest valid name); `rigs` itself is left out of both.
    """
    rigs = tuple(rigs)
    plain: dict[str, Any] = {}
    per_rig: dict[str, dict[str, Any]] = {rig: {} for rig in rigs}
    for name, value in values.items():
        rig, dot, parameter = name.partition(".")
        if name == RIGS:
            continue
        if dot and rig in per_rig:
            if parameter in NODE_WIDE:
                raise ParameterError(
                    f"parameter '{printable(name, 80)}': {parameter} belongs to the shared model or the "
                    f"node and is node-wide; set it once, without '{rig}.'")
            if parameter not in SPECS:
                close = difflib.get_close_matches(parameter, list(PER_RIG), n=1, cutoff=0.6)
                hint = f" (did you mean '{rig}.{close[0]}'?)" if close else ""
                raise ParameterError(f"unknown parameter '{printable(name, 80)}'{hint}")
            per_rig[rig][parameter] = value
        else:
            plain[name] = value
    check_known(plain)
    return plain, per_rig


def rig_config(node_values: Mapping[str, Any], overrides: Mapping[str, Any], rig: str) -> DepthNodeConfig:
    """The config of one rig: the node-wide values with the rig's overrides; ParameterError names the
    rig's parameter (`front.max_depth`) when an override is the problem."""
    try:
        return build_config({**node_values, **overrides})
    except ParameterError as err:
        if not overrides:
            raise
        text = str(err)
        for parameter in overrides:
            text = text.replace(f"'{parameter}'", f"'{rig}.{parameter}'")
        raise ParameterError(f"rig {rig}: {text}") from err


def check_known(names: Iterable[str]) -> None:
    """Raise ParameterError naming every unknown parameter with the closest valid name."""
    unknown = sorted(name for name in set(names)
                     if name not in SPECS and name != RIGS and not is_ros_own(name))
    if not unknown:
        return
    described = []
    for name in unknown[:_UNKNOWN_NAMED]:
        close = difflib.get_close_matches(name, list(SPECS), n=1, cutoff=0.6)
        described.append(f"'{printable(name, 80)}'" + (f" (did you mean '{close[0]}'?)" if close else ""))
    more = f" and {len(unknown) - _UNKNOWN_NAMED} more" if len(unknown) > _UNKNOWN_NAMED else ""
    raise ParameterError(f"unknown parameter{'s' if len(unknown) > 1 else ''}: {', '.join(described)}{more}")


def build_config(values: Mapping[str, Any], running: DepthNodeConfig | None = None,
                 changed: Iterable[str] = ()) -> DepthNodeConfig:
    """Validate `values` (missing names take their defaults) -> DepthNodeConfig; raises ParameterError.

    running, changed: a live change to the config in use: the files `running` read (mask_image, the
    weights check) are kept as they are, unread, unless their parameter is in `changed`. Without
    `running` every file named is checked and read (start, params files, the bag tools).
    """
    check_known(values)
    v = default_values()
    for name, value in values.items():
        if name in SPECS:
            v[name] = _check_value(SPECS[name], value)
    changed = set(changed)

    def read_again(name: str) -> bool:
        return running is None or name in changed or v[name] != running.values.get(name)

    mask = _read_mask(v["mask_image"], v["max_image_pixels"]) if read_again("mask_image") else running.mask

    backend = v["backend"]
    weights = v["weights"].strip()
    auto = backend == "auto"
    if auto:
        backend = "ccnext" if weights else "sgbm"
    if backend == "ccnext":
        if not weights:
            raise ParameterError("backend 'ccnext' needs the 'weights' parameter (a checkpoint file or the "
                                 "directory of the authors' release files)")
        if read_again("weights"):   # a file or a release folder; a FIFO or device would block the load
            check_file_or_directory(Path(weights).expanduser(), "parameter 'weights':", ParameterError)
        if v["precision"] == "fp16" and v["device"] == "cpu":
            raise ParameterError("precision fp16 needs device cuda; use bf16 or fp32 on the CPU")
    if 0 < v["temporal_alpha"] < MIN_TEMPORAL_ALPHA:
        raise ParameterError(f"parameter 'temporal_alpha' must be 0 (off) or >= {MIN_TEMPORAL_ALPHA:g}, got "
                             f"{v['temporal_alpha']!r} (a smaller weight never lets a new frame in)")
    if 0 < v["status_period_s"] < MIN_STATUS_PERIOD_S:
        raise ParameterError(f"parameter 'status_period_s' must be 0 (off) or >= {MIN_STATUS_PERIOD_S:g} s, "
                             f"got {v['status_period_s']}")
    if v["min_depth"] >= v["max_depth"]:
        raise ParameterError(f"min_depth ({v['min_depth']}) must be < max_depth ({v['max_depth']})")
    if v["correlation_window_size"] % 2 == 0:
        raise ParameterError(
            f"parameter 'correlation_window_size' must be odd, got {v['correlation_window_size']}")
    if v["P2"] < v["P1"]:
        raise ParameterError(f"sgbm needs P2 >= P1, got P1={v['P1']} P2={v['P2']}")
    if v["min_confidence"] > 0 and v["confidence_method"] == "none":
        raise ParameterError("min_confidence > 0 needs confidence_method lr_check")
    if v["post_process"] and backend != "ccnext":
        raise ParameterError("post_process needs the ccnext backend (it relies on the network's flip "
                             "training; sgbm searches the wrong way on a mirrored pair)")

    try:
        sgbm = SgbmConfig(**{field_name: v[param] for param, field_name in SGBM_PARAMETER_NAMES.items()})
    except (TypeError, ValueError) as err:
        raise ParameterError(f"sgbm parameters: {err}") from err
    backend_config = BackendConfig(
        name=backend, weights=str(Path(weights).expanduser()) if weights else "", device=v["device"],
        precision=v["precision"], input_width=v["input_width"], input_height=v["input_height"],
        num_threads=v["num_threads"], runtime=v["runtime"], sgbm=sgbm)
    return DepthNodeConfig(
        backend=backend_config, backend_auto_selected=auto and backend == "sgbm",
        backend_process=v["backend_process"],
        approximate_sync=v["approximate_sync"], sync_slop=v["sync_slop"], queue_size=v["queue_size"],
        min_depth=v["min_depth"], max_depth=v["max_depth"], baseline=v["baseline"],
        depth_encoding=v["depth_encoding"], publish_colour_cloud=v["publish_colour_cloud"],
        point_stride=v["point_stride"], image_qos_reliability=v["image_qos_reliability"],
        image_qos_depth=v["image_qos_depth"], image_transport=v["image_transport"],
        status_period_s=v["status_period_s"],
        warning_throttle_s=v["warning_throttle_s"], rectify=v["rectify"],
        max_image_pixels=v["max_image_pixels"], confidence_method=v["confidence_method"],
        min_confidence=v["min_confidence"], post_process=v["post_process"],
        fill_holes_max_px=v["fill_holes_max_px"], temporal_alpha=v["temporal_alpha"],
        temporal_delta=v["temporal_delta"], temporal_hold_frames=v["temporal_hold_frames"],
        values=dict(v), mask=mask)


def _read_mask(path: str, max_pixels: int) -> Any:
    """The (H, W) bool robot mask of `path` (None for ""), read once; its size against the images is
    checked when they come. Over `max_pixels` it is refused from its header, before decoding."""
    if not path.strip():
        return None
    from ccnext_core.stereo.mask import load_mask

    try:
        return load_mask(Path(path.strip()).expanduser(), max_pixels)
    except MaskError as err:
        raise ParameterError(f"parameter 'mask_image': {err}") from err


def load_params_file(path: str | Path, node_name: str = "depth_node") -> DepthNodeConfig:
    """Read a ROS 2 params file (`depth_node:` / `/**:` -> `ros__parameters:`) -> DepthNodeConfig.

    Later sections override earlier ones, node-specific ones override wildcards, as with
    `--ros-args --params-file`. Raises ParameterError (missing file, bad YAML, bad values).
    """
    return load_rig_configs(path, node_name)[0]


def load_rig_configs(path: str | Path, node_name: str = "depth_node") -> tuple[DepthNodeConfig,
                                                                                dict[str, DepthNodeConfig]]:
    """(node-wide config, {rig: its config}) of a params file, as `load_params_file` reads it: with
    `rigs` each named rig's config has its `<rig>.<name>` overrides; without, {} . Raises ParameterError."""
    try:
        values = read_params_file(path, node_name)
    except ParamsFileError as err:
        raise ParameterError(str(err)) from err
    try:
        rigs = check_rig_names(values.get(RIGS) or ())
        plain, per_rig = split_rig_values(values, rigs)
        config = build_config(plain)
        return config, {rig: rig_config(plain, per_rig[rig], rig) if per_rig[rig] else config for rig in rigs}
    except ParameterError as err:
        raise ParameterError(f"{path}: {err}") from err


def load_rig_overrides(path: str | Path, node_name: str = "depth_node") -> dict[str, dict[str, Any]]:
    """{rig: {parameter: value}} of the `<rig>.<parameter>` names of a params file with `rigs` ({}
    without); raises ParameterError like `load_params_file`."""
    try:
        values = read_params_file(path, node_name)
        return split_rig_values(values, check_rig_names(values.get(RIGS) or ()))[1]
    except ParamsFileError as err:
        raise ParameterError(str(err)) from err
    except ParameterError as err:
        raise ParameterError(f"{path}: {err}") from err


def ros_params_files(argv: Iterable[str]) -> list[str]:
    """The paths of the `--params-file PATH` arguments inside the `--ros-args ... [--]` parts of `argv`."""
    paths, in_ros_args, args = [], False, list(argv)
    for i, arg in enumerate(args):
        if arg == "--ros-args":
            in_ros_args = True
        elif arg == "--":
            in_ros_args = False
        elif in_ros_args and arg == "--params-file" and i + 1 < len(args):
            paths.append(args[i + 1])
    return paths


def check_params_files(argv: Iterable[str]) -> dict[str, Any]:
    """Read every `--params-file` of a node's command line as the project reads params files, before rcl
    does: rcl would block on a FIFO and start on defaults from a file it cannot make sense of.

    Returns {path: document}. Raises ParameterError (one line naming the file): not a regular file,
    unreadable, not UTF-8, not YAML within the limits (ccnext_core.bags.params_file), not a mapping of
    node names.
    """
    from ccnext_core.bags.params_file import check_params_file

    documents = {}
    for path in ros_params_files(argv):
        try:
            documents[path] = check_params_file(path)
        except ParamsFileError as err:
            raise ParameterError(str(err)) from err
    return documents


def unused_params_files(documents: Mapping[str, Any], node_fqn: str) -> list[str]:
    """A warning line for each params file none of whose sections applies to the node `node_fqn`: the
    node would run on the defaults of everything that file meant to set (e.g. a bare `depth_node:`
    section, which matches `/depth_node` only, while the node runs in a namespace)."""
    from ccnext_core.bags.params_file import section_applies, section_names

    lines = []
    for path, document in documents.items():
        names = section_names(document)
        if not any(section_applies(name, node_fqn) for name in names):
            listed = ", ".join(f"'{printable(name, 60)}'" for name in names[:5]) or "none"
            any_namespace = "/**/" + node_fqn.rsplit("/", 1)[-1]
            lines.append(f"params file {path} has no section for {node_fqn} (its sections: {listed}); "
                         f"none of its parameters apply. Use '{any_namespace}:' to match the node in any "
                         "namespace")
    return lines


def declare_parameters(node, configure_time_writable: bool = False) -> DepthNodeConfig:
    """Declare every parameter on the rclpy `node` (descriptions, ranges) and build the config.

    Parameters with `live` are declared writable (see `live_update`), the others read-only unless
    `configure_time_writable` (a lifecycle node: they are set while unconfigured and read at
    configure; the node refuses them while configured). A parameter the node has already is read,
    not declared again (lifecycle: configure after cleanup). `rigs` is declared too (`declared_rigs`
    reads it) and the user's `<rig>.<name>` names are checked (`declare_rig_parameters` declares them).
    Raises ParameterError for any value rclpy or build_config rejects, and for a parameter the
    user set (params file, `-p`, parameter_overrides) that the node does not have.
    """
    from rclpy.exceptions import InvalidParameterTypeException, ParameterException

    rigs = declared_rigs(node, configure_time_writable)
    # rclpy keeps every override meant for this node (params file sections matching its name, -p)
    # and silently ignores the undeclared ones; it has no public accessor for them.
    split_rig_values(getattr(node, "_parameter_overrides", {}), rigs)
    values = {}
    for spec in PARAMETERS:
        if node.has_parameter(spec.name):  # a lifecycle node configured again: declared already
            values[spec.name] = node.get_parameter(spec.name).value
            continue
        try:
            values[spec.name] = node.declare_parameter(
                spec.name, spec.default, _descriptor(spec, configure_time_writable)).value
        except InvalidParameterTypeException as err:
            hint = " (write a decimal point, e.g. 1.0)" if spec.type is float else ""
            expected = spec.type.__name__
            raise ParameterError(f"parameter '{spec.name}' must be {expected}{hint}: {err}") from err
        except ParameterException as err:
            raise ParameterError(f"parameter '{spec.name}': {err}") from err
    return build_config(values)


def _descriptor(spec: ParamSpec, configure_time_writable: bool) -> Any:
    """The rclpy ParameterDescriptor of `spec`."""
    from rcl_interfaces.msg import FloatingPointRange, IntegerRange, ParameterDescriptor

    descriptor = ParameterDescriptor(description=spec.description,
                                     read_only=not (spec.live or configure_time_writable))
    if spec.choices:
        descriptor.additional_constraints = "one of: " + ", ".join(spec.choices)
    if spec.type is float and spec.min is not None:
        descriptor.floating_point_range = [FloatingPointRange(
            from_value=float(spec.min), to_value=float(spec.max), step=0.0)]
    elif spec.type is int and spec.min is not None:
        step = spec.multiple_of if spec.multiple_of > 1 else 0
        descriptor.integer_range = [
            IntegerRange(from_value=int(spec.min), to_value=int(spec.max), step=step)]
    return descriptor


def declared_rigs(node, configure_time_writable: bool = False) -> tuple[str, ...]:
    """Declare `rigs` (a string array, read-only unless `configure_time_writable`) and return its
    checked names; () for the single-rig node. Raises ParameterError."""
    from rcl_interfaces.msg import ParameterDescriptor, ParameterType
    from rclpy.exceptions import InvalidParameterTypeException, ParameterException
    from rclpy.parameter import Parameter

    try:
        if not node.has_parameter(RIGS):
            # Declared by type: an empty list has no ROS type of its own.
            node.declare_parameter(RIGS, Parameter.Type.STRING_ARRAY, ParameterDescriptor(
                description=RIGS_DESCRIPTION, type=ParameterType.PARAMETER_STRING_ARRAY,
                read_only=not configure_time_writable))
        value = node.get_parameter(RIGS).value
    except InvalidParameterTypeException as err:
        raise ParameterError(f"parameter 'rigs' must be a list of names: {err}") from err
    except ParameterException as err:   # uninitialized: not given
        if type(err).__name__ != "ParameterUninitializedException":
            raise ParameterError(f"parameter 'rigs': {err}") from err
        value = None
    return check_rig_names(value or ())


def declare_rig_parameters(node, rigs: Iterable[str],
                           configure_time_writable: bool = False) -> dict[str, dict[str, Any]]:
    """Declare each `<rig>.<name>` the user gave (ranges and live-ness of `<name>`) -> {rig: {name:
    value}}; only given ones exist, so a rig without one follows the node-wide value, live changes
    too. Raises ParameterError (a node-wide parameter per rig, an unknown name, a bad value)."""
    from rclpy.exceptions import InvalidParameterTypeException, ParameterException

    given = getattr(node, "_parameter_overrides", {})
    _, per_rig = split_rig_values(given, rigs)
    values: dict[str, dict[str, Any]] = {}
    for rig, names in per_rig.items():
        values[rig] = {}
        for parameter in names:
            name, spec = f"{rig}.{parameter}", SPECS[parameter]
            try:
                if node.has_parameter(name):
                    values[rig][parameter] = node.get_parameter(name).value
                    continue
                values[rig][parameter] = node.declare_parameter(
                    name, spec.default, _descriptor(spec, configure_time_writable)).value
            except InvalidParameterTypeException as err:
                raise ParameterError(f"parameter '{name}' must be {spec.type.__name__}: {err}") from err
            except ParameterException as err:
                raise ParameterError(f"parameter '{name}': {err}") from err
    return values


LIVE_PARAMETERS = tuple(spec.name for spec in PARAMETERS if spec.live)


def live_update(config: DepthNodeConfig, changes: Mapping[str, Any],
                fixed_when: str = "at start (read-only)") -> DepthNodeConfig:
    """The config with `changes` (name -> value) applied, validated as at start; raises ParameterError.

    Files are read again only for the parameters in `changes` (setting mask_image to its own path
    reads the edited file); the rest keep what `config` read.

    Only `live` parameters may change: the rest (backend, weights, device, sizes, QoS, ...) are read
    at start only; `fixed_when` says when they can be set, in the error.
    """
    fixed = sorted(name for name in changes if name in SPECS and not SPECS[name].live)
    if fixed:
        raise ParameterError(f"parameter{'s' if len(fixed) > 1 else ''} {', '.join(fixed)} can only be set "
                             f"{fixed_when}")
    # Only what changes is validated against the disk again: the running mask stays as it was read.
    return build_config({**config.values, **{k: v for k, v in changes.items() if k in SPECS}}, config,
                        changes)


_TYPE_NAMES = {bool: "bool", int: "int", float: "double", str: "string"}


def markdown_table() -> str:
    """The parameter table of docs/DEPTH_NODE.md (name, ROS type, default, allowed, description),
    one row per spec."""
    def default(spec: ParamSpec) -> str:
        value = spec.default
        if isinstance(value, bool):
            return "`true`" if value else "`false`"
        return f"`{value}`" if value != "" else '`""`'

    def allowed(spec: ParamSpec) -> str:
        if spec.choices:
            return ", ".join(spec.choices)
        if spec.min is None:
            return ""
        return f"[{spec.min:g}, {spec.max:g}]" + (f" x{spec.multiple_of}" if spec.multiple_of > 1 else "")

    rows = ["| name | type | default | allowed | description |", "|---|---|---|---|---|"]
    rows += [f"| `{s.name}` | {_TYPE_NAMES[s.type]} | {default(s)} | {allowed(s)} | {s.description} |"
             for s in PARAMETERS]
    return "\n".join(rows)
