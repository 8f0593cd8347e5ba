"""depth_node on the DDS set-up a user has: default Fast DDS shared memory, no tuned profile.

test/fastdds_default_transports.xml keeps UDPv4 on 127.0.0.1 and shared memory at Fast DDS's
defaults (512 KiB segments, no heartbeat or buffer tuning). The node runs as its own process with
default parameters (sgbm: no weights exist here); test/stereo_load_publisher.py, another
process, publishes KITTI-size rgb8 pairs (1242x375, 1.4 MB per image) with camera_infos at 5 Hz.

- reliable publisher: >= 90 % of the pairs the backend could take (those not replaced in the
  one-slot queue while it was busy, counted by the node) are answered with depth;
- best-effort publisher: the pairs arrive, or the node says within 10 s that they are lost in
  transport and how to fix it.

On the old default (best-effort subscription) the reliable case answered 20 of 100 pairs.
"""

import json
import os
import re
import signal
import subprocess
import sys
from pathlib import Path

import pytest

pytest.importorskip("rclpy")

pytestmark = [pytest.mark.ros, pytest.mark.slow]
TEST_DIR = Path(__file__).resolve().parents[1]
PROFILE = TEST_DIR / "fastdds_default_transports.xml"
RATE_HZ = 5.0
TOTALS = re.compile(r"totals: (\d+) pairs received, (\d+) published, (\d+) dropped \(newer arrived\)")
DIAGNOSIS = re.compile(r"\[WARN\] \[(\d+\.\d+)\] \[[\w.]*depth_node\]: .*images lost in transport")


def _env(profile=PROFILE):
    env = dict(os.environ)
    env["FASTDDS_DEFAULT_PROFILES_FILE"] = env["FASTRTPS_DEFAULT_PROFILES_FILE"] = str(profile)
    env["ROS_AUTOMATIC_DISCOVERY_RANGE"] = "LOCALHOST"
    # Its own domain: 90-100, outside the 10-89 that conftest gives the other test processes.
    env["ROS_DOMAIN_ID"] = str(90 + os.getpid() % 11)
    return env


def run_node_and_camera(reliability, duration_s, node_args=(), node_profile=PROFILE, camera_profile=PROFILE):
    """(publisher summary, node stderr, (received, published, dropped)) of one run.

    The profiles are the Fast DDS XML files of the two processes (measurements use others).
    """
    env = _env(camera_profile)
    # A namespace of this run's own: another run of this test on the machine may share the domain.
    namespace = f"/default_transports_{os.getpid()}"
    node = subprocess.Popen([sys.executable, "-m", "ccnext_ros.depth_node", "--ros-args",
                             "-r", f"__ns:={namespace}", *node_args],
                            stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True,
                            env=_env(node_profile))
    try:
        camera = subprocess.run(
            [sys.executable, str(TEST_DIR / "stereo_load_publisher.py"), "--reliability", reliability,
             "--rate", str(RATE_HZ), "--duration", str(duration_s), "--namespace", namespace],
            capture_output=True, text=True, env=env, timeout=duration_s + 60)
        node.send_signal(signal.SIGINT)
        _, stderr = node.communicate(timeout=20)
    finally:
        if node.poll() is None:
            node.kill()
            node.communicate()
    assert camera.returncode == 0, camera.stdout + camera.stderr
    summary = json.loads(camera.stdout.strip().splitlines()[-1])
    totals = TOTALS.search(stderr)
    assert totals, stderr
    return summary, stderr, tuple(int(v) for v in totals.groups())


@pytest.mark.timeout(240)
def test_reliable_camera_on_default_shared_memory_gets_depth():
    summary, stderr, (received, published, dropped) = run_node_and_camera("reliable", 20.0)
    if received < 0.95 * summary["sent"]:
        # Measured: 86 of 100 pairs twice in full-suite runs on 2 cores (Ray's idle workers and earlier
        # tests' processes beside it), 100 of 100 alone each time; one second run tells that load from a
        # lost sample the transport set-up itself loses (which loses in both runs).
        print(f"reliable, first run: node received {received} of {summary['sent']}; running again")
        summary, stderr, (received, published, dropped) = run_node_and_camera("reliable", 20.0)
    assert summary["sent"] == 100 and summary["image_bytes"] == 1242 * 375 * 3
    takeable = summary["sent"] - dropped
    print(f"reliable: sent {summary['sent']}, node received {received}, dropped {dropped} "
          f"(newer arrived), published {published}, answered {summary['answered']} of {takeable}")
    assert "subscription reliability best_effort -> reliable" in stderr
    assert received >= 0.95 * summary["sent"], stderr[-3000:]
    assert summary["answered"] >= 0.9 * takeable, stderr[-3000:]


@pytest.mark.timeout(120)
def test_best_effort_camera_gets_depth_or_a_transport_diagnosis():
    summary, stderr, (received, published, dropped) = run_node_and_camera("best_effort", 10.0)
    takeable = summary["sent"] - dropped
    diagnosis = DIAGNOSIS.search(stderr)
    print(f"best effort: sent {summary['sent']}, node received {received}, answered "
          f"{summary['answered']} of {takeable}; diagnosed: {bool(diagnosis)}")
    if summary["answered"] >= 0.9 * takeable:
        return
    assert diagnosis, stderr[-3000:]
    assert float(diagnosis.group(1)) - summary["start_wall"] <= 10.0
    line = stderr[diagnosis.start():].splitlines()[0]
    assert "FASTDDS_BUILTIN_TRANSPORTS=LARGE_DATA" in line and "Large images and DDS" in line
