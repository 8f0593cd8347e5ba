"""Test harness: DDS stays on this machine, on a domain of this run's own.

These variables are set before anything imports rclpy, and every subprocess a test starts
inherits them.
"""

import os
from pathlib import Path

import pytest

REPO = Path(__file__).resolve().parents[1]
SHARED = REPO.parent / "shared"

os.environ["ROS_AUTOMATIC_DISCOVERY_RANGE"] = "LOCALHOST"
os.environ["FASTDDS_DEFAULT_PROFILES_FILE"] = str(REPO / "config" / "fastdds_localhost.xml")
# Fast DDS 2.14 (Jazzy) reads only the older name; both point at the same profile.
os.environ["FASTRTPS_DEFAULT_PROFILES_FILE"] = os.environ["FASTDDS_DEFAULT_PROFILES_FILE"]
os.environ["RMW_IMPLEMENTATION"] = "rmw_fastrtps_cpp"
# A domain per test process, so concurrent runs on one machine never see each other's topics.
os.environ["ROS_DOMAIN_ID"] = os.environ.get("CCNEXT_ROS_DOMAIN_ID") or str(10 + os.getpid() % 80)
_venv = REPO / ".venv"
if _venv.is_dir() and str(_venv) not in os.environ.get("AMENT_PREFIX_PATH", "").split(os.pathsep):
    os.environ["AMENT_PREFIX_PATH"] = os.pathsep.join(
        p for p in (str(_venv), os.environ.get("AMENT_PREFIX_PATH", "")) if p
    )


@pytest.fixture(scope="session")
def shared_dir() -> Path:
    """../shared beside the checkout; tests that read it skip cleanly where it is absent."""
    if not SHARED.is_dir():
        pytest.skip("../shared (sample data) is not present")
    return SHARED


@pytest.fixture
def ros_context():
    """A fresh rclpy context for one test, shut down afterwards whatever happens."""
    rclpy = pytest.importorskip("rclpy")
    context = rclpy.context.Context()
    rclpy.init(context=context)
    try:
        yield context
    finally:
        rclpy.try_shutdown(context=context)
