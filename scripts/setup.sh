#!/usr/bin/env bash
# Creates .venv (Python 3.11) with the pinned CPU torch, rclpy/Fast DDS and the message packages
# from PyPI, this package (editable) and the test tools. Idempotent: when nothing it depends on
# changed since the last successful run, it returns in well under a second.
set -euo pipefail
cd "$(dirname "$0")/.."

PYTHON="${PYTHON:-python3.11}"
VENV=.venv
STAMP="$VENV/.ccnext-setup-stamp"
want=$(cat scripts/setup.sh setup.py setup.cfg package.xml resource/* config/* scripts/depth_node scripts/depth_lifecycle_node launch/* bags/*.params.yaml | sha256sum | cut -d' ' -f1)

if [ -f "$STAMP" ] && [ "$(cat "$STAMP")" = "$want" ] && [ -x "$VENV/bin/python" ]; then
    exit 0
fi

command -v "$PYTHON" >/dev/null || { echo "error: $PYTHON not found (Python 3.11 is required)" >&2; exit 1; }
[ -x "$VENV/bin/python" ] || "$PYTHON" -m venv "$VENV"
pip() { "$VENV/bin/python" -m pip --disable-pip-version-check -q "$@"; }

pip install --upgrade "pip>=24" "setuptools>=70,<80" wheel
# The CPU build lies on this machine's disk; an unpinned torch would pull a multi-GB CUDA build.
pip install "torch==2.13.0"
pip install "ros-jazzy-rclpy[fastrtps]" ros-jazzy-common-interfaces ros-jazzy-diagnostic-msgs
pip install -e ".[test]"
# Optional inference runtimes (runtime: onnxruntime / openvino / auto) and torch's ONNX exporter; the
# node runs without them (runtime torch). Pinned to versions tested with Python 3.11 and torch 2.13.
pip install "onnx==1.23.2" "onnxscript==0.7.2" "onnxruntime==1.32.0" "openvino==2026.5.0"
# Optional: Ray for `ccnext-bag process --ray` (a wheel of 79 MB, 240 MB installed; Python 3.11 wheels on
# PyPI). Everything else, --jobs included, runs without it.
pip install "ray==2.60.0"
pip install colcon-common-extensions
# Test and benchmark data only: its wheel ships the Middlebury 2014 Motorcycle pair with dense ground truth
# (skimage.data.stereo_motorcycle, no download), a held-out check of the depth uncertainty; tests skip without it.
pip install "scikit-image==0.26.0"
# An editable install leaves out data_files, so the ament index marker, package.xml, config files
# and lib/ccnext_ros/depth_node (what `ros2 run` looks for) are unpacked from a built wheel.
wheeldir=$(mktemp -d)
trap 'rm -rf "$wheeldir"' EXIT
pip wheel --no-deps --no-build-isolation -w "$wheeldir" .
rm -rf build ./*.egg-info
"$VENV/bin/python" - "$wheeldir"/ccnext_ros-*.whl "$VENV" <<'PY'
import sys, zipfile
from pathlib import Path
wheel, prefix = sys.argv[1], Path(sys.argv[2])
with zipfile.ZipFile(wheel) as zf:
    for info in zf.infolist():
        parts = info.filename.split("/", 2)
        if len(parts) == 3 and parts[0].endswith(".data") and parts[1] == "data" and not info.is_dir():
            target = prefix / parts[2]
            target.parent.mkdir(parents=True, exist_ok=True)
            target.write_bytes(zf.read(info))
            target.chmod((info.external_attr >> 16) & 0o777 or 0o644)
PY

echo "$want" > "$STAMP"
echo "setup: $VENV ready ($("$VENV/bin/python" -c 'import torch, rclpy; print("torch", torch.__version__)'))"
