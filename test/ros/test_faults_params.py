"""Fault catalogue, parameters (issue 23): params files, masks, weights and calibration against REAL node
processes and the command-line tools.

Which issue item each test covers:
- item 3 (no blocking read of a user path):
  test_fifo_mask_at_start_is_one_error_line (mask_image a FIFO, node start),
  test_live_changes_revalidate_only_what_they_change (mask_image a FIFO, live: refused, depth goes on),
  test_node_refuses_an_unreadable_params_file[fifo] (--params-file FIFO, node),
  test_tools_refuse_a_fifo_params_file (ccnext-bag process, ccnext-eval, the demo),
  test_weights_that_are_not_a_regular_file_are_named (weights a FIFO: build_config and load_model)
- item 4 (a live change re-validates only what it changes):
  test_live_changes_revalidate_only_what_they_change (mask overwritten with a wrong size on disk, then
  point_stride set: accepted, depth goes on; mask_image set again: refused, the running mask stays)
- item 10 (a params file the node cannot read is an error):
  test_node_refuses_an_unreadable_params_file[garbage] and [text] (text started the node on defaults),
  test_bag_process_names_a_garbage_params_file
  test_params_file_for_another_node_is_warned (no section applies: the node would run on defaults)
- bounded (masks get the topic size guard before decoding; nothing kept):
  test_huge_mask_is_refused_from_its_header
- clear (ROS typing on --param; no ZeroDivisionError for tiny values):
  test_bag_process_types_param_values_as_ros_and_refuses_tiny_alpha
- clear (all-invalid depth from an absurd calibration is warned): test_absurd_calibration_is_warned

The pure parser's cases are in test/bags/test_faults_params_file.py.
"""

from __future__ import annotations

import os
import subprocess
import sys
import textwrap
import time
import zlib
from pathlib import Path

import cv2
import numpy as np
import pytest

rclpy = pytest.importorskip("rclpy")

import depth_node_scene as scene  # noqa: E402
from fault_harness import SECOND, NodeProcess, StereoRig  # noqa: E402

from ccnext_ros.conversions import image_to_array  # noqa: E402

ROOT = Path(__file__).resolve().parents[2]
SAMPLE = ROOT / "bags" / "synthetic_stereo"
NS = "/faults_params"
PARAMS = {"disparity_range": scene.SGBM_RANGE, "correlation_window_size": 5,
          "image_qos_reliability": "reliable", "warning_throttle_s": 1.0, "status_period_s": 0.0}
START_S = 90   # a node process's start-up (imports) on a loaded 2-core machine, with margin


@pytest.fixture(scope="module")
def context():
    context = rclpy.context.Context()
    rclpy.init(context=context)
    yield context
    rclpy.try_shutdown(context=context)


def _mask(path: Path, width: int = scene.WIDTH, height: int = scene.HEIGHT) -> Path:
    keep = np.full((height, width), 255, np.uint8)
    keep[:, -40:] = 0                       # the robot's body: the right 40 columns
    assert cv2.imwrite(str(path), keep)
    return path


def _error_lines(text: str) -> list[str]:
    return [line for line in text.splitlines() if line.startswith("error:")]


def _one_error_line(result: subprocess.CompletedProcess, *fragments: str) -> str:
    assert "Traceback" not in result.stderr, result.stderr[-3000:]
    lines = _error_lines(result.stderr)
    assert len(lines) == 1, result.stderr[-3000:]
    for fragment in fragments:
        assert fragment in lines[0], lines[0]
    return lines[0]


def _node(*ros_args: str, timeout: float = START_S) -> subprocess.CompletedProcess:
    """`python -m ccnext_ros.depth_node --ros-args ...` that must END by itself (a hang fails)."""
    return subprocess.run([sys.executable, "-m", "ccnext_ros.depth_node", "--ros-args", *ros_args],
                          capture_output=True, text=True, timeout=timeout, cwd=ROOT)


def _bag_cli(*args: str, timeout: float = 120) -> subprocess.CompletedProcess:
    return subprocess.run([sys.executable, "-m", "ccnext_ros.bag.cli", *args], capture_output=True, text=True,
                          timeout=timeout, cwd=ROOT)


# -- masks -----------------------------------------------------------------------------------------

@pytest.mark.timeout(2 * START_S)
def test_fifo_mask_at_start_is_one_error_line(tmp_path):
    fifo = tmp_path / "mask.png"
    os.mkfifo(fifo)
    result = _node("-p", f"mask_image:={fifo}")
    assert result.returncode == 1, result.stderr[-3000:]
    _one_error_line(result, "error: parameter 'mask_image': ", str(fifo), "is a FIFO, not a regular file")


@pytest.mark.timeout(240)
def test_live_changes_revalidate_only_what_they_change(context, tmp_path):
    mask = _mask(tmp_path / "mask.png")
    process = NodeProcess("depth_node_params", NS, {**PARAMS, "mask_image": str(mask)})
    rig = StereoRig(context, NS)
    try:
        assert rig.wait_connected(process, timeout=START_S), process.output()[-3000:]
        assert rig.recovery_s(timeout=30.0) is not None, process.output()[-3000:]

        # The mask file is overwritten with a wrong-size image; an unrelated change must not read it.
        _mask(mask, 80, 32)
        result = rig.set_parameters(process.fqn, {"point_stride": 2})
        assert result[0].successful, result[0].reason
        first = rig.stamp
        rig.stream(2.0)
        depth, _ = rig.outputs_since(first)
        assert len(depth) >= 5, process.output()[-3000:]          # 20 pairs sent at 10 Hz
        assert np.isnan(image_to_array(depth[-1])[:, -40:]).all()   # the running mask still applies

        # Setting mask_image (even to the same path) reads the file: refused, the running mask stays.
        result = rig.set_parameters(process.fqn, {"mask_image": str(mask)})
        assert not result[0].successful and "is 80x32 but the left images are 160x64" in result[0].reason
        assert rig.recovery_s(timeout=3.0) is not None, process.output()[-3000:]

        # A FIFO is refused at once, without opening it: services and depth go on.
        fifo = tmp_path / "mask.fifo"
        os.mkfifo(fifo)
        start = time.monotonic()
        result = rig.set_parameters(process.fqn, {"mask_image": str(fifo)}, timeout=20.0)
        assert time.monotonic() - start < 10.0
        assert not result[0].successful and str(fifo) in result[0].reason and "FIFO" in result[0].reason
        assert rig.recovery_s(timeout=3.0) is not None, process.output()[-3000:]
        assert rig.set_parameters(process.fqn, {"point_stride": 1})[0].successful
        assert process.alive() and not process.tracebacks(), process.output()[-3000:]
    finally:
        rig.close()
        process.stop()


def _one_bit_png(width: int, height: int) -> bytes:
    """A real (decodable) all-zero 1-bit grey PNG of width x height: tiny on disk, huge decoded."""
    def chunk(kind: bytes, data: bytes) -> bytes:
        return (len(data).to_bytes(4, "big") + kind + data
                + zlib.crc32(kind + data).to_bytes(4, "big"))

    row = b"\x00" * (1 + (width + 7) // 8)
    packer = zlib.compressobj(9)
    body = b"".join(packer.compress(row) for _ in range(height)) + packer.flush()
    header = width.to_bytes(4, "big") + height.to_bytes(4, "big") + bytes((1, 0, 0, 0, 0))
    return b"\x89PNG\r\n\x1a\n" + chunk(b"IHDR", header) + chunk(b"IDAT", body) + chunk(b"IEND", b"")


@pytest.mark.timeout(300)
def test_huge_mask_is_refused_from_its_header(tmp_path):
    path = tmp_path / "huge_mask.png"
    path.write_bytes(_one_bit_png(30000, 30000))
    assert path.stat().st_size < 200_000
    # Peak RSS of a fresh process around build_config: the old loader decoded 900 MP (1.8 GB peak).
    script = textwrap.dedent(f"""
        import resource, sys
        from ccnext_ros.params import ParameterError, build_config
        import cv2, numpy
        before = resource.getrusage(resource.RUSAGE_SELF).ru_maxrss
        try:
            build_config({{"mask_image": {str(path)!r}}})
            print("accepted")
        except ParameterError as err:
            print("refused:", err)
        after = resource.getrusage(resource.RUSAGE_SELF).ru_maxrss
        print("grown_mb", (after - before) / 1024)
    """)
    result = subprocess.run([sys.executable, "-c", script], capture_output=True, text=True, timeout=240)
    lines = result.stdout.splitlines()
    assert lines and lines[0].startswith("refused:"), result.stdout + result.stderr[-2000:]
    assert "30000x30000 = 900.0 MP, over max_image_pixels (16.8 MP); refused without decoding" in lines[0]
    grown_mb = float(lines[-1].split()[1])
    print(f"peak RSS growth refusing the 30000x30000 mask: {grown_mb:.1f} MB")
    assert grown_mb < 100, result.stdout


# -- params files ----------------------------------------------------------------------------------

def _garbage(path: Path) -> Path:
    path.write_bytes(bytes(range(128, 256)) * 24)
    return path


@pytest.mark.timeout(2 * START_S)
@pytest.mark.parametrize("kind", ["fifo", "garbage", "text"])
def test_node_refuses_an_unreadable_params_file(tmp_path, kind):
    path = tmp_path / "params.yaml"
    if kind == "fifo":
        os.mkfifo(path)
        expected = "is a FIFO, not a regular file"
    elif kind == "garbage":   # rcl refused it too, without saying what is wrong
        _garbage(path)
        expected = "is not UTF-8 text"
    else:   # one YAML scalar: rcl started the node on all defaults without a word
        path.write_text("GIF89a;;; not a params file at all\n")
        expected = "must hold a mapping of node names (found str)"
    result = _node("--params-file", str(path))
    assert result.returncode == 1, result.stderr[-3000:]
    _one_error_line(result, str(path), expected)


@pytest.mark.timeout(2 * START_S)
def test_params_file_for_another_node_is_warned(tmp_path):
    # A bare `depth_node:` section matches /depth_node only: in a namespace rcl ignored it silently.
    path = tmp_path / "params.yaml"
    path.write_text("depth_node:\n  ros__parameters:\n    point_stride: 3\n")
    process = NodeProcess("depth_node", NS, PARAMS, extra_args=("--params-file", str(path)))
    try:
        text = f"params file {path} has no section for {NS}/depth_node (its sections: 'depth_node')"
        assert process.wait_line(text, timeout=START_S), process.output()[-3000:]
        warning = next(line for line in process.lines if text in line)
        assert "WARN" in warning and "Use '/**/depth_node:'" in warning
        assert process.alive() and not process.tracebacks()
    finally:
        process.stop()


@pytest.mark.timeout(2 * START_S)
@pytest.mark.parametrize("tool", ["bag process", "eval", "demo"])
def test_tools_refuse_a_fifo_params_file(tmp_path, tool):
    fifo = tmp_path / "params.yaml"
    os.mkfifo(fifo)
    command = {"bag process": ["-m", "ccnext_ros.bag.cli", "process", str(SAMPLE), "-o", str(tmp_path / "o")],
               "eval": ["-m", "ccnext_core.evaluation.evaluate", "--bag", str(SAMPLE)],
               "demo": ["-m", "ccnext_ros.demo", "--out-dir", str(tmp_path / "demo")]}[tool]
    result = subprocess.run([sys.executable, *command, "--params-file", str(fifo)], capture_output=True,
                            text=True, timeout=START_S, cwd=ROOT)
    assert result.returncode != 0
    _one_error_line(result, str(fifo), "FIFO")


@pytest.mark.timeout(120)
def test_bag_process_names_a_garbage_params_file(tmp_path):
    path = _garbage(tmp_path / "garbage.yaml")
    result = _bag_cli("process", str(SAMPLE), "-o", str(tmp_path / "o"), "--params-file", str(path))
    assert result.returncode == 2
    _one_error_line(result, f"params file {path} is not UTF-8 text")


@pytest.mark.timeout(300)
def test_bag_process_types_param_values_as_ros_and_refuses_tiny_alpha(tmp_path):
    # 1e-2 is a float to ROS (PyYAML's YAML 1.1 read it as the string '1e-2').
    result = _bag_cli("process", str(SAMPLE), "-o", str(tmp_path / "ok"), "--quiet", "--outputs", "depth",
                      "--param", "temporal_alpha=1e-2")
    assert result.returncode == 0, result.stderr[-3000:]
    # A tiny weight is refused with one clear line (it ended in ZeroDivisionError with --split-seconds).
    for value in ("1e-20", "1.0e-20"):
        result = _bag_cli("process", str(SAMPLE), "-o", str(tmp_path / f"tiny{value}"), "--quiet",
                          "--split-seconds", "0.5", "--param", f"temporal_alpha={value}")
        assert result.returncode == 2, result.stderr[-3000:]
        _one_error_line(result, "parameter 'temporal_alpha' must be 0 (off) or >= 0.001, got 1e-20")


# -- weights ----------------------------------------------------------------------------------------

@pytest.mark.timeout(60)
def test_weights_that_are_not_a_regular_file_are_named(tmp_path):
    from ccnext_core.errors import CheckpointError
    from ccnext_core.model.checkpoint import load_model
    from ccnext_ros.params import ParameterError, build_config

    fifo = tmp_path / "ccnext.pt"
    os.mkfifo(fifo)
    with pytest.raises(ParameterError, match=f"parameter 'weights': {fifo} is a FIFO, not a file or folder"):
        build_config({"weights": str(fifo)})
    start = time.monotonic()
    with pytest.raises(CheckpointError, match=f"weights {fifo} is a FIFO, not a regular file"):
        load_model(fifo)
    with pytest.raises(CheckpointError, match="weights /dev/null is a character device"):
        load_model("/dev/null")
    assert time.monotonic() - start < 10


# -- calibration ------------------------------------------------------------------------------------

def test_absurd_calibration_is_warned():
    from ccnext_ros.params import build_config
    from ccnext_ros.processor import DepthProcessor

    notes = []
    processor = DepthProcessor(build_config({"disparity_range": scene.SGBM_RANGE}), notify=notes.append)
    for k in range(3):   # said once per calibration, not once a pair
        stamp = (k + 1) * SECOND
        for side, info in zip(("left", "right"), scene.camera_info_msgs(stamp, fx=1e300), strict=True):
            processor.add_info(side, info)
        left, right = scene.pair_msgs(stamp)
        processor.add_image("left", left)
        pair = processor.add_image("right", right)
        out = processor.process(pair)
        assert not np.isfinite(image_to_array(out.depth)).any()
    said = [n for n in notes if "all depth is invalid" in n]
    assert len(said) == 1, notes
    assert "fx 1e+300 px" in said[0] and "outside min_depth..max_depth (0.1..100 m)" in said[0]
    # a sane calibration says nothing of the kind
    notes.clear()
    stamp = 10 * SECOND
    for side, info in zip(("left", "right"), scene.camera_info_msgs(stamp), strict=True):
        processor.add_info(side, info)
    left, right = scene.pair_msgs(stamp)
    processor.add_image("left", left)
    assert np.isfinite(image_to_array(processor.process(processor.add_image("right", right)).depth)).any()
    assert not [n for n in notes if "all depth is invalid" in n]
