"""ccnext-bag info / process / convert and its error handling (no DDS needed)."""

import shutil
import subprocess
import sys
from pathlib import Path

import cv2
import numpy as np
import pytest

from ccnext_core.bags.io import BagReader, header_stamp_ns, iter_stereo_frames, read_images, stereo_rigs
from ccnext_core.stereo.geometry import StereoCamera
from ccnext_ros.bag.cli import main

REPO = Path(__file__).resolve().parents[2]
SAMPLE = REPO / "bags" / "synthetic_stereo"
BARE = REPO / "bags" / "synthetic_kitti_bare.mcap"
PARAMS = REPO / "bags" / "synthetic_stereo.params.yaml"
# A calib_cam_to_cam.txt in the KITTI raw format (values of the 2011_09_26 colour pair, shortened).
EMBEDDED_CALIB = "\n".join([
    "calib_time: 09-Jan-2012 13:57:47",
    "S_rect_02: 1.242000e+03 3.750000e+02",
    "R_rect_02: 9.998817e-01 1.511453e-02 -2.841595e-03 -1.511724e-02 9.998853e-01 -9.338510e-04 "
    "2.827154e-03 9.766976e-04 9.999955e-01",
    "P_rect_02: 7.215377e+02 0.000000e+00 6.095593e+02 4.485728e+01 0.000000e+00 7.215377e+02 "
    "1.728540e+02 2.163791e-01 0.000000e+00 0.000000e+00 1.000000e+00 2.745884e-03",
    "S_rect_03: 1.242000e+03 3.750000e+02",
    "R_rect_03: 9.998321e-01 -7.193136e-03 1.685599e-02 7.232804e-03 9.999712e-01 -2.293585e-03 "
    "-1.683901e-02 2.415116e-03 9.998553e-01",
    "P_rect_03: 7.215377e+02 0.000000e+00 6.095593e+02 -3.395242e+02 0.000000e+00 7.215377e+02 "
    "1.728540e+02 2.199936e+00 0.000000e+00 0.000000e+00 1.000000e+00 2.729905e-03",
]) + "\n"


def _error_line(capsys) -> str:
    err = capsys.readouterr().err.strip().splitlines()
    assert err and err[-1].startswith("error: ")
    return err[-1]


def test_info_lists_topics_and_rig(capsys):
    assert main(["info", str(SAMPLE)]) == 0
    out = capsys.readouterr().out
    assert "/stereo/left/image_rect" in out and "sensor_msgs/msg/Image" in out and "1.900 s" in out
    assert "ground-truth depth /stereo/left/depth_gt" in out
    assert "-r left/image_rect:=/stereo/left/image_rect" in out


def test_process_writes_depth_for_every_pair(tmp_path, capsys):
    out = tmp_path / "out"
    assert main(["process", str(SAMPLE), "-o", str(out), "--params-file", str(PARAMS), "--outputs",
                 "depth,disparity", "--quiet"]) == 0
    text = capsys.readouterr().out
    assert "pairs processed: 20" in text and "median latency" in text and "pairs/s" in text
    with BagReader(out) as reader:
        counts = {t.topic: t.count for t in reader.topics}
    assert counts == {"/stereo/depth": 20, "/stereo/depth/camera_info": 20, "/stereo/disparity": 20}
    depth = read_images(out, "/stereo/depth")
    truth = read_images(SAMPLE, "/stereo/left/depth_gt")
    assert depth.keys() == truth.keys()
    stamp = sorted(depth)[10]
    both = np.isfinite(depth[stamp]) & np.isfinite(truth[stamp])
    assert both.mean() > 0.6
    assert np.median(np.abs(depth[stamp][both] - truth[stamp][both]) / truth[stamp][both]) < 0.03


def test_process_bare_mcap_with_approximate_sync_processes_every_pair(tmp_path, capsys):
    out = tmp_path / "out"
    assert main(["process", str(BARE), "-o", str(out), "--params-file", str(PARAMS), "--approximate-sync",
                 "--outputs", "depth", "--include-input", "--quiet"]) == 0
    assert "pairs processed: 8 (from 16 images)" in capsys.readouterr().out
    depth = read_images(out, "/kitti/depth")
    left = read_images(out, "/kitti/camera_color_left/image_raw")  # copied input
    assert len(depth) == 8 and depth.keys() == left.keys()


def test_process_bare_mcap_with_exact_sync_fails_and_suggests_approximate_sync(tmp_path, capsys):
    code = main(["process", str(BARE), "-o", str(tmp_path / "out"), "--params-file", str(PARAMS), "--outputs",
                 "depth", "--quiet"])
    assert code == 1
    line = _error_line(capsys)
    assert "no stereo pairs were formed from 8 left and 8 right images with exact stamp matching" in line
    assert "the stamps differ by up to 2.1 ms" in line  # right camera 2.000-2.055 ms after the left
    assert "--approximate-sync" in line and "--sync-slop" in line


def test_process_truncated_bag_keeps_what_it_read(tmp_path, capsys):
    bag = tmp_path / "cut"
    shutil.copytree(SAMPLE, bag)
    mcap = next(bag.glob("*.mcap"))
    mcap.write_bytes(mcap.read_bytes()[: mcap.stat().st_size // 2])
    out = tmp_path / "out"
    assert main(["process", str(bag), "-o", str(out), "--params-file", str(PARAMS), "--outputs", "depth",
                 "--quiet"]) == 1
    err = capsys.readouterr().err.strip().splitlines()
    assert any(line.startswith("warning: skipped") and "truncated" in line for line in err), err
    written = len(read_images(out, "/stereo/depth"))
    assert 3 <= written < 20 and err[-1].startswith(f"error: {bag}: skipped")
    assert f"holds the {written} intact pairs" in err[-1]


def test_process_unknown_topic_lists_camera_topics(tmp_path, capsys):
    code = main(["process", str(SAMPLE), "-o", str(tmp_path / "o"), "--left-image", "/cam/left",
                 "--right-image", "/stereo/right/image_rect", "--left-info", "/stereo/left/camera_info",
                 "--right-info", "/stereo/right/camera_info"])
    assert code == 2
    line = _error_line(capsys)
    assert "/cam/left not in the bag" in line
    assert "image topics: /stereo/left/depth_gt, /stereo/left/image_rect" in line


def test_missing_bag_is_one_error_line_without_traceback(tmp_path):
    result = subprocess.run([sys.executable, "-m", "ccnext_ros.bag.cli", "info", str(tmp_path / "none")],
                            capture_output=True, text=True, cwd=REPO, timeout=60)
    assert result.returncode == 1
    assert result.stderr.strip().splitlines() == [f"error: {tmp_path / 'none'}: no such bag "
                                                  "(expected a rosbag2 directory or a .mcap/.db3 file)"]


def test_bad_params_file_is_an_error(tmp_path, capsys):
    params = tmp_path / "p.yaml"
    params.write_text("depth_node:\n  ros__parameters:\n    disparity_range: 100\n")
    assert main(["process", str(SAMPLE), "-o", str(tmp_path / "o"), "--params-file", str(params)]) == 2
    assert "disparity_range" in _error_line(capsys)


def _fake_kitti_drive(root: Path, calib_text: str | None, calib_file: Path | None, frames: int = 3) -> None:
    date = root / "2011_09_26"
    drive = date / "2011_09_26_drive_0001_sync"
    rng = np.random.default_rng(0)
    for camera, offset_us in (("image_02", 0), ("image_03", 1500), ("image_00", 700), ("image_01", 900)):
        (drive / camera / "data").mkdir(parents=True)
        lines = []
        for i in range(frames):
            image = rng.integers(0, 255, (375, 1242, 3), dtype=np.uint8)
            cv2.imwrite(str(drive / camera / "data" / f"{i:010d}.png"), image)
            lines.append(f"2011-09-26 13:02:{25 + i // 10}.{(i % 10) * 100000 + offset_us:06d}123")
        (drive / camera / "timestamps.txt").write_text("\n".join(lines) + "\n")
    if calib_file is not None:
        shutil.copy(calib_file, date / "calib_cam_to_cam.txt")
    else:
        (date / "calib_cam_to_cam.txt").write_text(calib_text)


def _check_kitti_bag(out: Path, gray: bool) -> None:
    with BagReader(out) as reader:
        topics = {t.topic: t.count for t in reader.topics}
    kinds = ("color", "gray") if gray else ("color",)
    expected = {f"/kitti/camera_{c}_{s}/{k}": 3 for c in kinds for s in ("left", "right")
                for k in ("image_raw", "camera_info")}
    assert topics == expected
    base = "/kitti/camera_color_"
    frames = list(iter_stereo_frames(out, f"{base}left/image_raw", f"{base}right/image_raw",
                                     f"{base}left/camera_info", f"{base}right/camera_info",
                                     approximate=True, slop_s=0.005))
    assert len(frames) == 3
    first = frames[0]
    assert first.stamp_ns == 1317042145_000000123  # 2011-09-26 13:02:25.000000123 UTC
    assert first.left_info.frame_id == "camera_color_left"
    assert first.right_info.frame_id == "camera_color_right"
    assert first.left_info.p[0, 3] == pytest.approx(44.85728)
    assert first.left_info.r[0, 1] == pytest.approx(1.511453e-02)  # R_rect_02
    assert StereoCamera.from_camera_infos(first.left_info, first.right_info).baseline == pytest.approx(
        (44.85728 + 339.5242) / 721.5377, rel=1e-5)
    # each camera keeps its own stamps: the right one is 1.5 ms late
    with BagReader(out) as reader:
        right = [header_stamp_ns(m) for m in reader.messages(["/kitti/camera_color_right/image_raw"])]
    assert right[0] - first.stamp_ns == 1_500_000


def test_convert_kitti_with_embedded_calibration(tmp_path, capsys):
    _fake_kitti_drive(tmp_path / "kitti", EMBEDDED_CALIB, None)
    out = tmp_path / "bag"
    assert main(["convert", "kitti", "--kitti-dir", str(tmp_path / "kitti"), "--date", "2011_09_26",
                 "--drive", "0001", "-o", str(out)]) == 0
    _check_kitti_bag(out, gray=False)


def test_convert_kitti_with_the_real_calibration_and_gray(tmp_path, shared_dir):
    calib = shared_dir / "data" / "kitti_calib" / "2011_09_26" / "calib_cam_to_cam.txt"
    _fake_kitti_drive(tmp_path / "kitti", None, calib)
    out = tmp_path / "bag"
    assert main(["convert", "kitti", "--kitti-dir", str(tmp_path / "kitti"), "--date", "2011_09_26",
                 "--drive", "1", "-o", str(out), "--gray"]) == 0
    _check_kitti_bag(out, gray=True)


def test_convert_kitti_missing_drive_is_an_error(tmp_path, capsys):
    assert main(["convert", "kitti", "--kitti-dir", str(tmp_path), "--date", "2011_09_26", "--drive", "0005",
                 "-o", str(tmp_path / "o")]) == 1
    assert "2011_09_26_drive_0005_sync: no such drive folder" in _error_line(capsys)


@pytest.mark.parametrize("layout", ["suffix", "folders"])
@pytest.mark.parametrize("calib_kind", ["yaml", "middlebury"])
def test_convert_pairs(tmp_path, layout, calib_kind, capsys):
    folder = tmp_path / "pairs"
    rng = np.random.default_rng(1)
    for i in range(3):
        for side in ("left", "right"):
            path = folder / side / f"{i:03d}.png" if layout == "folders" else folder / f"{i:03d}_{side}.png"
            path.parent.mkdir(parents=True, exist_ok=True)
            cv2.imwrite(str(path), rng.integers(0, 255, (48, 64, 3), dtype=np.uint8))
    calib = tmp_path / "calib"
    if calib_kind == "yaml":
        calib.write_text("fx: 50.0\ncx: 31.5\ncy: 23.5\nbaseline: 0.12\n")
    else:
        calib.write_text("cam0=[50 0 31.5; 0 50 23.5; 0 0 1]\ncam1=[50 0 33.5; 0 50 23.5; 0 0 1]\n"
                         "doffs=2\nbaseline=120\nwidth=64\nheight=48\n")
    out = tmp_path / "bag"
    assert main(["convert", "pairs", str(folder), "--calib", str(calib), "-o", str(out), "--rate", "5"]) == 0
    frames = list(iter_stereo_frames(out))
    assert len(frames) == 3 and frames[1].stamp_ns - frames[0].stamp_ns == 200_000_000
    camera = StereoCamera.from_camera_infos(frames[0].left_info, frames[0].right_info)
    assert camera.baseline == pytest.approx(0.12) and camera.fx == 50.0
    assert camera.doffs == (2.0 if calib_kind == "middlebury" else 0.0)
    name = "left/001.png" if layout == "folders" else "001_left.png"
    original = cv2.cvtColor(cv2.imread(str(folder / name)), cv2.COLOR_BGR2RGB)
    assert np.array_equal(frames[1].left, original)


def test_info_reports_damage(tmp_path, capsys):
    bag = tmp_path / "cut"
    shutil.copytree(SAMPLE, bag)
    mcap = next(bag.glob("*.mcap"))
    mcap.write_bytes(mcap.read_bytes()[: mcap.stat().st_size // 3])
    assert main(["info", str(bag)]) == 1
    captured = capsys.readouterr()
    assert "truncated" in captured.out + captured.err and "/stereo/left/image_rect" in captured.out
    assert captured.err.strip().splitlines()[-1].startswith("error: ")


COMPRESSED = REPO / "bags" / "synthetic_stereo_compressed"
COMPRESSED_TOPICS = ("/stereo/left/image_rect/compressed", "/stereo/right/image_rect/compressed")


@pytest.fixture(scope="module")
def processed_sample(tmp_path_factory) -> Path:
    """The undamaged sample bag processed once (depth only): the reference for the runs below."""
    out = tmp_path_factory.mktemp("reference") / "out"
    assert main(["process", str(SAMPLE), "-o", str(out), "--params-file", str(PARAMS), "--outputs", "depth",
                 "--quiet"]) == 0
    return out


def test_param_with_invalid_yaml_is_a_usage_error(tmp_path, capsys):
    out = tmp_path / "o"
    assert main(["process", str(SAMPLE), "-o", str(out), "--param", "disparity_range=[64"]) == 2
    line = _error_line(capsys)
    assert "--param disparity_range=[64: the value is not valid YAML" in line
    assert not out.exists()


def test_camera_info_given_as_image_is_refused_before_any_output(tmp_path, capsys):
    out = tmp_path / "o"
    code = main(["process", str(SAMPLE), "-o", str(out), "--left-image", "/stereo/left/camera_info",
                 "--right-image", "/stereo/right/image_rect", "--left-info", "/stereo/left/camera_info",
                 "--right-info", "/stereo/right/image_rect"])
    assert code == 2
    line = _error_line(capsys)
    assert ("/stereo/left/camera_info is sensor_msgs/msg/CameraInfo, not sensor_msgs/msg/Image or "
            "sensor_msgs/msg/CompressedImage") in line
    assert "/stereo/right/image_rect is sensor_msgs/msg/Image, not sensor_msgs/msg/CameraInfo" in line
    assert not out.exists()  # checked before the output bag was created


def test_existing_output_is_a_usage_error(tmp_path, capsys):
    (tmp_path / "o").mkdir()
    assert main(["process", str(SAMPLE), "-o", str(tmp_path / "o"), "--quiet"]) == 2
    assert _error_line(capsys) == f"error: {tmp_path / 'o'}: output exists already, not overwriting"


def test_info_detects_a_compressed_rig(capsys):
    assert main(["info", str(COMPRESSED)]) == 0
    out = capsys.readouterr().out
    assert "sensor_msgs/msg/CompressedImage" in out
    assert f"left {COMPRESSED_TOPICS[0]} + /stereo/left/camera_info" in out
    assert "ground-truth depth /stereo/left/depth_gt" in out
    # the node's compressed transport subscribes <image>/compressed itself
    assert ("-r left/image_rect:=/stereo/left/image_rect -r right/image_rect:=/stereo/right/image_rect "
            in out and "-p image_transport:=compressed" in out)


def test_process_compressed_bag_gives_the_raw_bags_depth(tmp_path, capsys, processed_sample):
    out = tmp_path / "out"
    assert main(["process", str(COMPRESSED), "-o", str(out), "--params-file", str(PARAMS), "--outputs",
                 "depth", "--quiet"]) == 0
    assert "pairs processed: 6 (from 12 images)" in capsys.readouterr().out
    depth, reference = read_images(out, "/stereo/depth"), read_images(processed_sample, "/stereo/depth")
    assert len(depth) == 6
    for stamp, image in depth.items():
        assert np.array_equal(image, reference[stamp], equal_nan=True)  # png is lossless


@pytest.mark.parametrize("codec", ["png", "jpeg"])
def test_convert_pairs_compressed(tmp_path, codec, capsys):
    folder = tmp_path / "pairs"
    folder.mkdir()
    rows, cols = np.mgrid[0:48, 0:64]
    smooth = np.stack([rows * 4, cols * 3, (rows + cols) * 2], axis=2).astype(np.uint8)  # jpeg-friendly
    for i in range(2):
        for side in ("left", "right"):
            cv2.imwrite(str(folder / f"{i:03d}_{side}.png"), np.roll(smooth, 3 * i, axis=1))
    calib = tmp_path / "calib.yaml"
    calib.write_text("fx: 50.0\ncx: 31.5\ncy: 23.5\nbaseline: 0.12\n")
    out = tmp_path / "bag"
    assert main(["convert", "pairs", str(folder), "--calib", str(calib), "-o", str(out),
                 "--compress", codec]) == 0
    assert "/stereo/left|right/image_rect/compressed" in capsys.readouterr().out
    with BagReader(out) as reader:
        types = {t.topic: t.msgtype for t in reader.topics}
    assert types[COMPRESSED_TOPICS[0]] == types[COMPRESSED_TOPICS[1]] == "sensor_msgs/msg/CompressedImage"
    frames = list(iter_stereo_frames(out))  # the rig is detected from the compressed topics
    assert len(frames) == 2
    original = cv2.cvtColor(cv2.imread(str(folder / "001_left.png")), cv2.COLOR_BGR2RGB)
    error = np.abs(frames[1].left.astype(int) - original).mean()
    assert error == 0 if codec == "png" else 0 < error < 3


def test_convert_stops_at_a_requested_stop_with_the_bag_closed(tmp_path):
    from ccnext_ros.bag.convert import convert_pairs
    from ccnext_ros.bag.signals import StopRequest

    folder = tmp_path / "pairs"
    folder.mkdir()
    for i in range(3):
        for side in ("left", "right"):
            cv2.imwrite(str(folder / f"{i:03d}_{side}.png"), np.full((8, 8, 3), i, np.uint8))
    calib = tmp_path / "calib.yaml"
    calib.write_text("fx: 5.0\ncx: 3.5\ncy: 3.5\nbaseline: 0.1\n")
    stop = StopRequest()
    stop.signum = 2  # as if SIGINT had arrived
    assert convert_pairs(folder, calib, tmp_path / "bag", stop=stop) == 0
    with BagReader(tmp_path / "bag") as reader:
        assert reader.topics == [] and reader.damage is None


def _flipped_copy(tmp_path: Path, fraction: float) -> tuple[Path, int]:
    """A copy of the sample bag with one byte flipped at ``fraction`` of its MCAP file."""
    bag = tmp_path / "flipped"
    shutil.copytree(SAMPLE, bag)
    mcap = next(bag.glob("*.mcap"))
    data = bytearray(mcap.read_bytes())
    offset = int(len(data) * fraction)
    data[offset] ^= 0xFF
    mcap.write_bytes(bytes(data))
    return bag, offset


@pytest.mark.slow
def test_process_skips_a_damaged_chunk_and_writes_every_intact_pair(tmp_path, capsys, processed_sample):
    bag, offset = _flipped_copy(tmp_path, 0.5)
    out = tmp_path / "out"
    assert main(["process", str(bag), "-o", str(out), "--params-file", str(PARAMS), "--outputs", "depth",
                 "--quiet"]) == 1
    err = capsys.readouterr().err.strip().splitlines()
    warnings = [line for line in err if line.startswith("warning: skipped")]
    assert warnings and "bytes" in warnings[0], err
    assert err[-1].startswith(f"error: {bag}: skipped {len(warnings)} damaged piece")
    assert not any("Traceback" in line for line in err)
    depth, reference = read_images(out, "/stereo/depth"), read_images(processed_sample, "/stereo/depth")
    assert 0 < len(depth) < len(reference)
    for stamp, image in depth.items():  # what was written is what the undamaged bag gives
        assert np.array_equal(image, reference[stamp], equal_nan=True)
    assert f"holds the {len(depth)} intact pairs" in err[-1]


def test_strict_stops_at_the_first_damage(tmp_path, capsys):
    bag, _ = _flipped_copy(tmp_path, 0.5)
    out = tmp_path / "out"
    assert main(["process", str(bag), "-o", str(out), "--params-file", str(PARAMS), "--outputs", "depth",
                 "--quiet", "--strict"]) == 1
    line = _error_line(capsys)
    assert "pairs processed before it" in line
    written = len(read_images(out, "/stereo/depth"))
    assert written < 12 and f"holds the {written} pairs" in line


def test_info_lists_damaged_chunks_with_byte_ranges(tmp_path, capsys):
    assert main(["info", str(SAMPLE)]) == 0
    assert "integrity: no damage found" in capsys.readouterr().out
    bag, offset = _flipped_copy(tmp_path, 0.5)
    assert main(["info", str(bag)]) == 1
    captured = capsys.readouterr()
    damaged = [line for line in captured.out.splitlines() if line.startswith("damaged:")]
    assert len(damaged) == 1 and "skipped chunk" in damaged[0], damaged
    line = damaged[0]
    start, end = (int(x) for x in line.split(" at bytes ")[1].split()[0].split("-"))
    assert start <= offset < end and "messages" in line
    assert captured.err.strip().startswith(f"error: {bag}: skipped 1 damaged piece")


def test_reindex_makes_a_bag_whose_writer_died_readable(tmp_path, capsys):
    from rosbags.rosbag2 import Reader

    bag = tmp_path / "died"
    shutil.copytree(SAMPLE, bag)
    (bag / "metadata.yaml").unlink()
    mcap = next(bag.glob("*.mcap"))
    mcap.write_bytes(mcap.read_bytes()[: int(mcap.stat().st_size * 0.7)])  # no summary, no footer
    assert main(["reindex", str(bag)]) == 0
    assert capsys.readouterr().out.strip()  # the one-line summary
    with Reader(bag) as reader:
        assert 0 < reader.message_count < 100
    assert main(["reindex", str(tmp_path / "none")]) in (1, 2)
    _error_line(capsys)


@pytest.mark.slow
@pytest.mark.parametrize("command", ["info", "process", "play"])
def test_unreadable_bags_are_one_error_line(tmp_path, command):
    magic_only = tmp_path / "magic.mcap"
    magic_only.write_bytes(b"\x89MCAP0\r\n")
    not_sqlite = tmp_path / "bad.db3"
    not_sqlite.write_bytes(bytes(range(256)) * 8)
    for bag in (magic_only, not_sqlite):
        extra = ["-o", str(tmp_path / f"out_{bag.stem}")] if command == "process" else []
        result = subprocess.run([sys.executable, "-m", "ccnext_ros.bag.cli", command, str(bag), *extra],
                                capture_output=True, text=True, cwd=REPO, timeout=60)
        lines = result.stderr.strip().splitlines()
        assert result.returncode == 1 and lines[-1].startswith("error: "), result.stderr
        assert "Traceback" not in result.stderr


def test_info_lists_chunks_without_crc_as_unchecked(tmp_path, capsys):
    from rosbags.rosbag2 import StoragePlugin, Writer

    from ccnext_core.bags.io import TYPESTORE, serialize

    bag = tmp_path / "rosbags_written"  # rosbags' writer leaves every chunk CRC 0
    with Writer(bag, version=8, storage_plugin=StoragePlugin.MCAP) as writer:
        connection = writer.add_connection("/chatter", "std_msgs/msg/String", typestore=TYPESTORE)
        writer.write(connection, 1, serialize(TYPESTORE.types["std_msgs/msg/String"](data="hi")))
    assert main(["info", str(bag)]) == 0
    out = capsys.readouterr().out
    unchecked = [line for line in out.splitlines() if line.startswith("unchecked:")]
    assert len(unchecked) == 1 and unchecked[0].endswith("(CRC unchecked)") and " at bytes " in unchecked[0]
    assert "integrity: no damage found, 1 chunk without CRC" in out


def test_convert_kitti_compressed_keeps_grey_images_raw(tmp_path, capsys):
    _fake_kitti_drive(tmp_path / "kitti", EMBEDDED_CALIB, None, frames=2)
    calib = tmp_path / "kitti" / "2011_09_26" / "calib_cam_to_cam.txt"
    calib.write_text(EMBEDDED_CALIB.replace("_02", "_00").replace("_03", "_01") + EMBEDDED_CALIB)
    out = tmp_path / "bag"
    assert main(["convert", "kitti", "--kitti-dir", str(tmp_path / "kitti"), "--date", "2011_09_26",
                 "--drive", "0001", "-o", str(out), "--gray", "--compress", "png"]) == 0
    with BagReader(out) as reader:
        types = {t.topic: t.msgtype for t in reader.topics}
        rig = stereo_rigs(reader)[0]
    assert types["/kitti/camera_color_left/image_raw/compressed"] == "sensor_msgs/msg/CompressedImage"
    assert types["/kitti/camera_gray_left/image_raw"] == "sensor_msgs/msg/Image"
    assert rig.left_image == "/kitti/camera_color_left/image_raw/compressed"
    assert rig.left_info == "/kitti/camera_color_left/camera_info"
    frames = list(iter_stereo_frames(out, rig.left_image, rig.right_image, rig.left_info, rig.right_info,
                                     approximate=True, slop_s=0.005))
    source = tmp_path / "kitti" / "2011_09_26" / "2011_09_26_drive_0001_sync" / "image_02" / "data"
    original = cv2.cvtColor(cv2.imread(str(source / "0000000001.png")), cv2.COLOR_BGR2RGB)
    assert len(frames) == 2 and np.array_equal(frames[1].left, original)
