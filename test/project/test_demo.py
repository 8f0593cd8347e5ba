"""`make demo` (python -m ccnext_ros.demo) on the bundled sample bag, into a temporary folder."""

import re
import subprocess
import sys
from pathlib import Path

import cv2

REPO = Path(__file__).resolve().parents[2]


def test_demo_writes_depth_png_bag_and_summary(tmp_path):
    out = tmp_path / "demo"
    result = subprocess.run([sys.executable, "-m", "ccnext_ros.demo", "--out-dir", str(out)], cwd=REPO,
                            capture_output=True, text=True, timeout=180)
    assert result.returncode == 0, result.stderr
    summary = (out / "summary.txt").read_text()
    assert summary.strip() == result.stdout.strip()
    assert "backend: sgbm" in summary and "--weights" in summary
    assert "pairs processed: 20" in summary
    abs_rel = float(re.search(r"AbsRel (\d+\.\d+)", summary).group(1))
    delta = float(re.search(r"delta<1\.25 (\d+\.\d+)", summary).group(1))
    assert abs_rel < 0.05 and delta > 0.95
    png = cv2.imread(str(out / "depth_0010.png"))
    assert png is not None and png.shape[1] == 640 and png.shape[0] > 2 * 192
    assert (out / "depth_bag" / "metadata.yaml").exists()
    # the video beside the picture: one frame per processed pair, the left image beside its depth
    video = cv2.VideoCapture(str(out / "depth.mp4"))
    assert video.isOpened()
    assert int(video.get(cv2.CAP_PROP_FRAME_COUNT)) == 20
    assert int(video.get(cv2.CAP_PROP_FRAME_WIDTH)) == 2 * 640
    assert f"depth video: {out / 'depth.mp4'} (20 frames at 10 fps" in summary


def _demo(tmp_path, *args):
    command = [sys.executable, "-m", "ccnext_ros.demo", "--out-dir", str(tmp_path / "demo"), *args]
    return subprocess.run(command, cwd=REPO, capture_output=True, text=True, timeout=180)


def test_demo_on_the_compressed_sample_bag(tmp_path):
    """It used to end in AttributeError ('CompressedImage' object has no attribute 'height')."""
    result = _demo(tmp_path, "--bag", "bags/synthetic_stereo_compressed", "--frame", "0")
    assert result.returncode == 0 and "Traceback" not in result.stderr, result.stderr
    assert "pairs processed: 6" in result.stdout and "AbsRel" in result.stdout
    assert cv2.imread(str(tmp_path / "demo" / "depth_0000.png")) is not None


def test_demo_on_the_bare_kitti_bag_needs_and_takes_approximate_sync(tmp_path):
    """Per-camera stamps: without --approximate-sync one error line says what to add (was an IndexError)."""
    result = _demo(tmp_path, "--bag", "bags/synthetic_kitti_bare.mcap", "--frame", "0")
    assert result.returncode == 1 and "Traceback" not in result.stderr, result.stderr
    errors = [line for line in result.stderr.splitlines() if line.startswith("error:")]
    assert len(errors) == 1 and "add --approximate-sync" in errors[0], result.stderr
    result = _demo(tmp_path, "--bag", "bags/synthetic_kitti_bare.mcap", "--frame", "0", "--approximate-sync")
    assert result.returncode == 0, result.stderr
    assert "pairs processed: 8" in result.stdout and "no ground-truth depth topic" in result.stdout
    assert cv2.imread(str(tmp_path / "demo" / "depth_0000.png")) is not None


def test_the_readme_lists_every_demo_option():
    """--approximate-sync / --sync-slop, which the demo's own error asks for, were missing (issue 26)."""
    from ccnext_ros.demo import build_parser

    readme = (REPO / "README.md").read_text()
    start = readme.index("`make demo` runs `python -m ccnext_ros.demo` (options:")
    paragraph = readme[start:readme.index("\n\n", start)]
    options = [o for action in build_parser()._actions for o in action.option_strings if o.startswith("--")]
    missing = [o for o in options if o != "--help" and f"`{o}" not in paragraph]
    assert not missing, f"README's demo options lack {missing}"
