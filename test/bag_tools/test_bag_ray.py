"""`ccnext-bag process --ray` on a local Ray instance (started once for the module, 2 CPUs, 127.0.0.1)."""

import json
import os
import shutil
import subprocess

import pytest
from fleet_bags import SAMPLE, SGBM_PARAMS, bag_messages, write_long_bag

pytest.importorskip("rclpy")
os.environ["RAY_ENABLE_WINDOWS_OR_OSX_CLUSTER"] = "0"   # as ray_runner does for a local instance
ray = pytest.importorskip("ray", reason="ray is not installed (scripts/setup.sh installs it)")

from ccnext_ros.bag.cli import main  # noqa: E402


@pytest.fixture(scope="module")
def local_ray():
    import logging

    ray.init(num_cpus=2, include_dashboard=False, logging_level=logging.ERROR, log_to_driver=False)
    try:
        yield ray
    finally:
        ray.shutdown()


def test_local_instance_listens_on_loopback_only(local_ray):
    assert ray.util.get_node_ip_address() == "127.0.0.1"
    if shutil.which("ss") is None:
        pytest.skip("ss (iproute2) is not installed")
    listening = subprocess.run(["ss", "-Hltnp"], capture_output=True, text=True).stdout.splitlines()
    ours = [line for line in listening if any(name in line for name in ('"raylet"', '"gcs_server"', "ray::"))]
    loopback = ("127.0.0.1:", "[::ffff:127.0.0.1]:", "[::1]:")
    assert ours and all(line.split()[3].startswith(loopback) for line in ours), ours


@pytest.fixture(scope="module")
def weights(tmp_path_factory):
    torch = pytest.importorskip("torch")
    from ccnext_core.model.checkpoint import save_model
    from ccnext_core.model.network import CCNeXt

    torch.manual_seed(0)
    path = tmp_path_factory.mktemp("weights") / "random.pt"
    save_model(CCNeXt(), path, note="randomly initialised, untrained (test only)")
    return path


def test_ray_tasks_equal_the_serial_run_for_sgbm_and_ccnext(tmp_path, local_ray, weights, capsys):
    inputs = tmp_path / "in"
    write_long_bag(inputs / "long")
    shutil.copytree(SAMPLE, inputs / "sample")
    net = ["--weights", str(weights), "--param", "input_width=128", "--param", "input_height=64",
           "--param", "precision=fp32", "--outputs", "disparity"]
    for name, options in (("sgbm", SGBM_PARAMS), ("ccnext", net)):
        out = tmp_path / name
        assert main(["process", str(inputs), "-o", str(out), *options, "--ray", "--threads-per-job", "1",
                     "--quiet"]) == 0, capsys.readouterr().err
        table = capsys.readouterr().out
        assert "2 inputs: 2 ok" in table
        lines = [json.loads(line) for line in (out / "manifest.jsonl").read_text().splitlines()]
        assert len(lines) == 2 and all(e["pairs_out"] > 0 for e in lines)
        for bag in ("long", "sample"):
            serial = tmp_path / f"serial_{name}_{bag}"
            assert main(["process", str(inputs / bag), "-o", str(serial), *options,
                         "--param", "num_threads=1", "--quiet"]) == 0
            assert bag_messages(out / bag) == bag_messages(serial), (name, bag)
    digest = {json.loads(line)["weights_digest"] for line in (tmp_path / "ccnext" / "manifest.jsonl").open()}
    assert len(digest) == 1 and len(digest.pop()) == 64


def test_ray_split_ranges_and_a_failing_bag(tmp_path, local_ray, capsys):
    inputs = tmp_path / "in"
    write_long_bag(inputs / "long")
    from ccnext_core.bags.io import TYPESTORE, BagWriter

    with BagWriter(inputs / "no_camera") as writer:   # opens, but the task finds no stereo topics
        writer.write_msg("/chatter", 1, TYPESTORE.types["std_msgs/msg/String"](data="hello"))
    out = tmp_path / "out"
    code = main(["process", str(inputs), "-o", str(out), *SGBM_PARAMS, "--ray", "--split-seconds", "7",
                 "--quiet"])
    captured = capsys.readouterr()
    assert code == 1
    assert [line for line in captured.err.splitlines() if line.startswith("error:")][0].startswith(
        "error: no_camera: ")
    serial = tmp_path / "serial"
    assert main(["process", str(inputs / "long"), "-o", str(serial), *SGBM_PARAMS, "--quiet"]) == 0
    assert bag_messages(out / "long") == bag_messages(serial)
