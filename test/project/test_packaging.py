"""The package installs the way users install it, and `ros2 run ccnext_ros depth_node` finds it.

`ros2 run PKG EXE` resolves PKG through the ament index under AMENT_PREFIX_PATH and runs
<prefix>/lib/PKG/EXE; these tests assert exactly that for a plain pip install into a prefix and
for a colcon build, then start the installed executable and wait for the node on the graph.
"""

import os
import re
import shutil
import signal
import subprocess
import sys
import time
import xml.etree.ElementTree as ET
from pathlib import Path

import pytest

REPO = Path(__file__).resolve().parents[2]
SKIP_COPY = shutil.ignore_patterns(
    ".venv", ".git", "build", "install", "log", "out", "__pycache__", "*.egg-info",
    ".pytest_cache", ".ruff_cache",
)


def _source_copy(dst: Path) -> Path:
    """A copy of the working tree, so builds never write into the checkout."""
    return Path(shutil.copytree(REPO, dst, ignore=SKIP_COPY))


def _site_packages(prefix: Path) -> Path:
    return prefix / "lib" / f"python{sys.version_info.major}.{sys.version_info.minor}" / "site-packages"


def test_package_xml_is_format_3_ament_python_with_ros_dependencies():
    root = ET.parse(REPO / "package.xml").getroot()
    assert root.get("format") == "3"
    assert root.findtext("name") == "ccnext_ros"
    assert root.findtext("export/build_type") == "ament_python"
    exec_deps = {e.text for e in root.findall("exec_depend")}
    assert {"rclpy", "sensor_msgs", "stereo_msgs", "std_msgs", "python3-numpy", "python3-opencv"} <= exec_deps
    assert "python3-pytest" in {e.text for e in root.findall("test_depend")}
    setup_version = re.search(r'version="([^"]+)"', (REPO / "setup.py").read_text()).group(1)
    assert root.findtext("version") == setup_version


def test_fastdds_profile_allows_only_loopback_udp_and_shared_memory():
    ns = {"f": "http://www.eprosima.com/XMLSchemas/fastRTPS_Profiles"}
    root = ET.parse(REPO / "config" / "fastdds_localhost.xml").getroot()
    kinds = {d.findtext("f:type", namespaces=ns): d for d in root.iterfind(".//f:transport_descriptor", ns)}
    assert set(kinds) == {"UDPv4", "SHM"}
    whitelist = [a.text for a in kinds["UDPv4"].iterfind(".//f:address", ns)]
    assert whitelist == ["127.0.0.1"]
    participant = root.find(".//f:participant", ns)
    assert participant.get("is_default_profile") == "true"
    assert participant.findtext(".//f:useBuiltinTransports", namespaces=ns) == "false"
    assert os.environ["FASTDDS_DEFAULT_PROFILES_FILE"].endswith("config/fastdds_localhost.xml")
    assert os.environ["ROS_AUTOMATIC_DISCOVERY_RANGE"] == "LOCALHOST"


PARAMS_FILES = ("config/depth_node.yaml", "config/kitti.yaml", "config/multi_rig.yaml",
                "bags/synthetic_stereo.params.yaml")
LAUNCH_FILES = ("launch/depth.launch.py", "launch/kitti_bag.launch.py", "launch/multi_rig.launch.py")
SAMPLE_BAG_FILES = ("bags/synthetic_stereo/metadata.yaml", "bags/synthetic_stereo/synthetic_stereo.mcap",
                    "bags/synthetic_stereo_compressed/metadata.yaml",
                    "bags/synthetic_stereo_compressed/synthetic_stereo_compressed.mcap",
                    "bags/synthetic_kitti_bare.mcap")
TOOLS = ("ccnext-bag", "ccnext-eval", "ccnext-train", "ccnext-bench", "ccnext-depth-node",
         "ccnext-depth-lifecycle-node")


def test_every_params_and_launch_file_of_the_checkout_is_checked_below():
    found = {str(p.relative_to(REPO)) for pattern in ("config/*.yaml", "bags/*.params.yaml", "launch/*.py")
             for p in REPO.glob(pattern)}
    assert found == set(PARAMS_FILES + LAUNCH_FILES)


def _assert_ros2_run_layout(prefix: Path) -> Path:
    marker = prefix / "share" / "ament_index" / "resource_index" / "packages" / "ccnext_ros"
    assert marker.is_file(), f"ament index marker missing under {prefix}"
    share = prefix / "share" / "ccnext_ros"
    assert (share / "package.xml").is_file()
    assert (share / "config" / "fastdds_localhost.xml").is_file()
    assert (share / "config" / "depth.rviz").read_bytes() == (REPO / "config" / "depth.rviz").read_bytes()
    # `ros2 launch ccnext_ros depth.launch.py` and the params files the README and docs/DEPTH_NODE.md name.
    for name in PARAMS_FILES + LAUNCH_FILES:
        assert (share / name).read_bytes() == (REPO / name).read_bytes(), f"{share / name} not installed"
    # the sample bags docs/INSTALLING.md names under share/ccnext_ros/bags/ (issue 26: none were installed)
    for name in SAMPLE_BAG_FILES:
        assert (share / name).is_file() and (share / name).stat().st_size == (REPO / name).stat().st_size, (
            f"{share / name} not installed")
    exe = prefix / "lib" / "ccnext_ros" / "depth_node"
    assert exe.is_file() and os.access(exe, os.X_OK), f"{exe} is not an executable file"
    lifecycle = prefix / "lib" / "ccnext_ros" / "depth_lifecycle_node"
    assert lifecycle.is_file() and os.access(lifecycle, os.X_OK), f"{lifecycle} is not an executable file"
    return exe


def _wait_for_node(context, name: str, proc: subprocess.Popen, timeout_s: float) -> bool:
    import rclpy

    probe = rclpy.create_node("packaging_probe", context=context)
    try:
        deadline = time.monotonic() + timeout_s
        while time.monotonic() < deadline:
            if proc.poll() is not None:
                return False
            if name in probe.get_node_names():
                return True
            time.sleep(0.2)
        return False
    finally:
        probe.destroy_node()


def _start_and_stop(exe: Path, env: dict, context) -> None:
    proc = subprocess.Popen(
        [str(exe), "--ros-args", "-p", "backend:=sgbm"],
        env=env,
        stdout=subprocess.PIPE,
        stderr=subprocess.STDOUT,
        text=True,
    )
    try:
        up = _wait_for_node(context, "depth_node", proc, timeout_s=30.0)
    finally:
        if proc.poll() is None:
            proc.send_signal(signal.SIGINT)
        try:
            out, _ = proc.communicate(timeout=15)
        except subprocess.TimeoutExpired:
            proc.kill()
            out, _ = proc.communicate()
    assert up, f"{exe} did not bring up a node named depth_node; output:\n{out}"
    assert proc.returncode == 0, f"depth_node exited {proc.returncode} on SIGINT; output:\n{out}"


@pytest.mark.slow
@pytest.mark.timeout(240)
def test_pip_install_into_prefix_gives_what_ros2_run_needs(tmp_path, monkeypatch, ros_context):
    src = _source_copy(tmp_path / "src")
    prefix = tmp_path / "prefix"
    # --ignore-installed: without it pip uninstalls the checkout's editable install from the venv.
    subprocess.run(
        [sys.executable, "-m", "pip", "install", "-q", "--no-deps", "--no-build-isolation",
         "--ignore-installed", "--disable-pip-version-check", "--prefix", str(prefix), str(src)],
        check=True,
        cwd=tmp_path,
    )
    exe = _assert_ros2_run_layout(prefix)
    # pip puts the console tools on PATH (bin/), not where `ros2 run` looks.
    assert all((prefix / "bin" / tool).is_file() for tool in TOOLS)

    from ament_index_python.packages import get_package_prefix

    monkeypatch.setenv("AMENT_PREFIX_PATH", str(prefix))
    assert Path(get_package_prefix("ccnext_ros")) == prefix

    env = dict(os.environ, AMENT_PREFIX_PATH=str(prefix), PYTHONPATH=str(_site_packages(prefix)))
    env["PATH"] = os.pathsep.join([str(Path(sys.executable).parent), env.get("PATH", "")])
    # The import must come from the prefix, not from the checkout's editable install.
    check = subprocess.run(
        [sys.executable, "-c", "import ccnext_ros, sys; sys.stdout.write(ccnext_ros.__file__)"],
        env=env, capture_output=True, text=True, check=True, cwd=tmp_path,
    )
    assert check.stdout.startswith(str(prefix))
    _start_and_stop(exe, env, ros_context)


@pytest.mark.slow
@pytest.mark.timeout(240)
def test_colcon_build_installs_an_ament_python_package(tmp_path, ros_context):
    colcon = shutil.which("colcon") or str(Path(sys.executable).parent / "colcon")
    if not Path(colcon).exists():
        pytest.skip("colcon is not installed")
    _source_copy(tmp_path / "ws" / "src" / "ccnext_ros")
    subprocess.run(
        [colcon, "--log-base", "log", "build", "--base-paths", "src", "--build-base", "build",
         "--install-base", "install"],
        check=True,
        cwd=tmp_path / "ws",
        capture_output=True,
    )
    prefix = tmp_path / "ws" / "install" / "ccnext_ros"
    exe = _assert_ros2_run_layout(prefix)
    # colcon installs the other console tools beside it, as `ros2 run ccnext_ros <tool>` expects.
    assert all(os.access(prefix / "lib" / "ccnext_ros" / tool, os.X_OK) for tool in TOOLS)
    env = dict(os.environ, AMENT_PREFIX_PATH=str(prefix), PYTHONPATH=str(_site_packages(prefix)))
    env["PATH"] = os.pathsep.join([str(Path(sys.executable).parent), env.get("PATH", "")])
    _start_and_stop(exe, env, ros_context)
