"""`precision: bf16` where torch cannot run it (an AVX2-only CPU): one `error:` line at start, never an
error per frame. The CPU is simulated by patching torch's probe (fastpath.probe_onednn_bf16), so these
run on every CPU class; nothing here runs a bf16 kernel."""

from pathlib import Path

import cv2
import numpy as np
import pytest

torch = pytest.importorskip("torch")

from ccnext_core.model import fastpath  # noqa: E402
from ccnext_core.model.checkpoint import load_model, save_model  # noqa: E402
from ccnext_core.model.network import CCNeXt  # noqa: E402
from ccnext_core.runtime.backend import CCNeXtBackend  # noqa: E402
from ccnext_core.runtime.hardware import UnsupportedPrecisionError  # noqa: E402

REPO = Path(__file__).resolve().parents[2]
SAMPLE = REPO / "bags" / "synthetic_stereo"
PARAMS = REPO / "bags" / "synthetic_stereo.params.yaml"
NET_W, NET_H = 128, 64


@pytest.fixture(scope="module")
def weights(tmp_path_factory):
    path = tmp_path_factory.mktemp("weights") / "random_untrained.pt"
    save_model(CCNeXt(), path, note="randomly initialised, untrained (test only)")
    return path


@pytest.fixture
def no_bf16(monkeypatch):
    """This torch, as on an AVX2-only CPU: oneDNN says it cannot run bf16."""
    monkeypatch.setattr(fastpath, "probe_onednn_bf16", lambda: False)


def _is_the_refusal(line: str) -> bool:
    return ("precision bf16 cannot run here" in line and "_is_mkldnn_bf16_supported() is False" in line
            and line.endswith("use precision auto or fp32"))


def test_backend_refuses_bf16_at_construction_and_auto_runs(weights, no_bf16):
    with pytest.raises(UnsupportedPrecisionError) as raised:
        CCNeXtBackend(load_model(weights), NET_W, NET_H, device="cpu", precision="bf16")
    assert len(str(raised.value).splitlines()) == 1 and _is_the_refusal(str(raised.value))
    auto = CCNeXtBackend(load_model(weights), NET_W, NET_H, device="cpu", precision="auto")
    assert (auto.precision, auto.choice.fused) == ("fp32", True)
    assert next(auto.model.decoder.parameters()).dtype == torch.float32
    assert "bf16 runs no" in auto.describe()
    left = np.random.default_rng(0).integers(0, 256, (NET_H, NET_W, 3), dtype=np.uint8)
    assert np.isfinite(auto.compute(left, np.roll(left, -2, axis=1))).all()


def test_bag_process_exits_2_with_one_error_line(weights, no_bf16, tmp_path, capsys):
    from ccnext_ros.bag.cli import main

    code = main(["process", str(SAMPLE), "-o", str(tmp_path / "out"), "--params-file", str(PARAMS),
                 "--backend", "ccnext", "--weights", str(weights), "--device", "cpu",
                 "--param", "precision=bf16", "--quiet"])
    err = capsys.readouterr().err.strip().splitlines()
    assert code == 2 and len(err) == 1 and err[0].startswith("error: ") and _is_the_refusal(err[0]), err


def test_eval_exits_2_with_one_error_line(weights, no_bf16, tmp_path, capsys):
    from ccnext_core.evaluation.evaluate import main

    image = np.random.default_rng(1).integers(0, 256, (NET_H, NET_W, 3), dtype=np.uint8)
    files = {name: tmp_path / f"{name}.png" for name in ("left", "right", "gt")}
    cv2.imwrite(str(files["left"]), image)
    cv2.imwrite(str(files["right"]), image)
    cv2.imwrite(str(files["gt"]), np.full((NET_H, NET_W), 10 * 256, np.uint16))
    code = main(["--weights", str(weights), "--precision", "bf16", "--size", f"{NET_W}x{NET_H}",
                 "--left", str(files["left"]), "--right", str(files["right"]), "--gt", str(files["gt"]),
                 "--out", str(tmp_path / "eval"), "--no-pictures"])
    err = capsys.readouterr().err.strip().splitlines()
    assert code == 2 and len(err) == 1 and err[0].startswith("error: ") and _is_the_refusal(err[0]), err


@pytest.mark.ros
def test_lifecycle_node_fails_configure_with_the_line(weights, no_bf16, ros_context):
    pytest.importorskip("rclpy")
    from rclpy.lifecycle import TransitionCallbackReturn
    from rclpy.parameter import Parameter

    from ccnext_ros.depth_lifecycle_node import DepthLifecycleNode

    # inline: the simulated CPU is a patch of this process, which a backend process would not see (there
    # the same refusal comes back through ChildProcessBackend with its class, as every build error does).
    params = {"backend": "ccnext", "weights": str(weights), "input_width": NET_W, "input_height": NET_H,
              "device": "cpu", "precision": "bf16", "status_period_s": 0.0, "backend_process": "inline"}
    node = DepthLifecycleNode(context=ros_context,
                              parameter_overrides=[Parameter(k, value=v) for k, v in params.items()])
    try:
        assert node.trigger_configure() == TransitionCallbackReturn.FAILURE
        assert _is_the_refusal(node.last_error)
        assert node.trigger_configure() == TransitionCallbackReturn.FAILURE  # again: same cause
    finally:
        node.destroy_node()
