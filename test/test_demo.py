"""`make demo` (python -m ccnext_ros.demo) on the bundled sample bag, into a temporary folder."""

import re
import subprocess
import sys
from pathlib import Path

import cv2

REPO = Path(__file__).resolve().parents[1]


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
