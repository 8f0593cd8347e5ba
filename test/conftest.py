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


def _bf16_missing() -> str:
    """Why this torch cannot run the fused bf16 path on this CPU ("" where it can)."""
    import torch

    from ccnext_core.model.fastpath import probe_onednn_bf16
    from ccnext_core.runtime.hardware import CpuInfo

    return CpuInfo(capability=torch.backends.cpu.get_cpu_capability(),
                   onednn_bf16=probe_onednn_bf16()).bf16_missing()


def pytest_configure(config) -> None:
    """Under scripts/test_cpu_class.sh: stop at once where torch does not see the emulated CPU class."""
    expected = os.environ.get("CCNEXT_EXPECT_CPU_CAPABILITY")
    if expected:
        import torch

        seen = torch.backends.cpu.get_cpu_capability()
        if seen != expected:
            raise pytest.UsageError(f"torch sees CPU capability {seen}, not the emulated {expected}")


def pytest_report_header(config) -> str:
    """The CPU class the suite runs as (under QEMU, the emulated one), first in every log."""
    try:
        import torch
    except ImportError:
        return "cpu class: torch not installed"
    missing = _bf16_missing()
    return (f"cpu class: torch capability {torch.backends.cpu.get_cpu_capability()}; fused bf16 "
            f"{'runs' if not missing else 'cannot run (requires_bf16 tests skip)'}")


def pytest_runtest_setup(item) -> None:
    """``@pytest.mark.requires_bf16``: skip, naming the missing capability, where bf16 cannot run."""
    if item.get_closest_marker("requires_bf16") is not None:
        missing = _bf16_missing()
        if missing:
            pytest.skip(f"needs the fused bf16 path: {missing}")


@pytest.fixture(scope="session")
def shared_dir() -> Path:
    """../shared beside the checkout; tests that read it skip cleanly where it is absent."""
    if not SHARED.is_dir():
        pytest.skip("../shared (sample data) is not present")
    return SHARED


@pytest.fixture(scope="session")
def random_checkpoint(tmp_path_factory) -> Path:
    """A project checkpoint of a randomly initialised (seed 0), untrained CCNeXt: for shapes, equality
    and memory, never accuracy."""
    torch = pytest.importorskip("torch")
    from ccnext_core.model.checkpoint import save_model
    from ccnext_core.model.network import CCNeXt

    torch.manual_seed(0)
    path = tmp_path_factory.mktemp("weights") / "random_untrained.pt"
    save_model(CCNeXt(), path, note="randomly initialised, untrained (test only)")
    return path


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
