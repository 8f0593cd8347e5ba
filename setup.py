"""One distribution, two Python packages: ccnext_core (no ROS) and ccnext_ros (rclpy front end).

Builds with colcon (ament_python) and installs with plain pip. The ROS client libraries are not
install_requires: a ROS install provides them (package.xml), a venv gets them from scripts/setup.sh.
"""

from glob import glob
from pathlib import Path

from setuptools import find_packages, setup

PACKAGE = "ccnext_ros"

setup(
    name=PACKAGE,
    version="0.1.0",
    description="CCNeXt self-supervised stereo depth for ROS 2: network, geometry, depth_node, bag tools",
    license="MIT",
    packages=find_packages(include=["ccnext_core", "ccnext_core.*", "ccnext_ros", "ccnext_ros.*"]),
    python_requires=">=3.10",
    install_requires=[
        "numpy>=1.24",
        "opencv-python-headless>=4.8",
        "torch>=2.2",
        "rosbags>=0.11",
        "pyyaml>=6",
        "scipy>=1.10",
    ],
    extras_require={"test": ["pytest>=7", "pytest-timeout", "ruff", "mcap", "mcap-ros2-support"],
                    "runtimes": ["onnx", "onnxscript", "onnxruntime", "openvino"],
                    "ray": ["ray"]},
    data_files=[
        ("share/ament_index/resource_index/packages", [f"resource/{PACKAGE}"]),
        (f"share/{PACKAGE}", ["package.xml"]),
        (f"share/{PACKAGE}/config",
         sorted(glob("config/*.yaml") + glob("config/*.xml") + glob("config/*.rviz"))),
        # the sample bags (rosbag2 folders and a bare .mcap) beside their params file, so that
        # `ros2 run ccnext_ros ccnext-bag info $(ros2 pkg prefix ccnext_ros)/share/ccnext_ros/bags/...`
        # works from a workspace (docs/INSTALLING.md)
        (f"share/{PACKAGE}/bags", sorted(glob("bags/*.params.yaml") + glob("bags/*.mcap"))),
        *((f"share/{PACKAGE}/{Path(meta).parent}", sorted(glob(f"{Path(meta).parent}/*")))
          for meta in sorted(glob("bags/*/metadata.yaml"))),
        # `ros2 launch ccnext_ros depth.launch.py` looks in share/ccnext_ros/launch.
        (f"share/{PACKAGE}/launch", sorted(glob("launch/*.launch.py"))),
        # `ros2 run ccnext_ros depth_node` runs <prefix>/lib/ccnext_ros/depth_node; pip ignores
        # setup.cfg's install_scripts, so the launcher is shipped as data with its exec bit.
        (f"lib/{PACKAGE}", ["scripts/depth_node", "scripts/depth_lifecycle_node"]),
    ],
    entry_points={
        "console_scripts": [
            "ccnext-depth-node = ccnext_ros.start:depth_node",
            "ccnext-depth-lifecycle-node = ccnext_ros.start:depth_lifecycle_node",
            "ccnext-bag = ccnext_ros.bag.cli:main",
            "ccnext-train = ccnext_core.training.train:main",
            "ccnext-eval = ccnext_core.evaluation.evaluate:main",
            "ccnext-bench = ccnext_core.evaluation.bench:main",
            "ccnext-synth = ccnext_core.scenes.flyingthings:main",
            "ccnext-export = ccnext_core.runtime.export:main",
        ],
    },
)
