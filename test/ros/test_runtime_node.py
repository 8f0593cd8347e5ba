"""The depth node starts with each ccnext runtime (random weights, 128x64) and computes with it."""

import numpy as np
import pytest

pytest.importorskip("rclpy")
torch = pytest.importorskip("torch")

from rclpy.parameter import Parameter  # noqa: E402

from ccnext_core.evaluation.bench import randomise_parameters  # noqa: E402
from ccnext_core.model.checkpoint import save_model  # noqa: E402
from ccnext_core.model.network import CCNeXt  # noqa: E402
from ccnext_core.runtime import exported as runtime  # noqa: E402
from ccnext_ros.depth_node import DepthNode  # noqa: E402

pytestmark = [pytest.mark.ros, pytest.mark.slow]  # the first exported runtime exports (~10-30 s)


@pytest.fixture(scope="module")
def weights(tmp_path_factory):
    path = tmp_path_factory.mktemp("weights") / "random.pt"
    save_model(randomise_parameters(CCNeXt(), seed=5), path, note="random weights (test only)")
    return path


@pytest.fixture(scope="module")
def cache(tmp_path_factory):
    return tmp_path_factory.mktemp("ccnext_cache")  # shared: one export serves every runtime


@pytest.mark.parametrize("name", runtime.RUNTIMES)
def test_node_starts_with_runtime(name, weights, cache, ros_context, monkeypatch):
    if name in runtime.EXPORTED and not runtime.installed(name):
        pytest.skip(f"{name} not installed")
    if name != "torch":
        pytest.importorskip("onnxscript")
    monkeypatch.setenv("CCNEXT_CACHE_DIR", str(cache))
    params = {"backend": "ccnext", "weights": str(weights), "input_width": 128, "input_height": 64,
              "device": "cpu", "runtime": name, "num_threads": 1, "status_period_s": 0.0}
    overrides = [Parameter(k, value=v) for k, v in params.items()]
    node = DepthNode(context=ros_context, parameter_overrides=overrides)
    try:
        backend = node.processor.backend
        assert backend.runtime == name if name != "auto" else backend.runtime in runtime.RUNTIMES
        left = np.random.default_rng(0).integers(0, 256, (64, 128, 3), dtype=np.uint8)
        disparity = backend.compute(left, np.roll(left, -2, axis=1))
        assert disparity.shape == (64, 128) and np.isfinite(disparity).all()
    finally:
        node.destroy_node()
