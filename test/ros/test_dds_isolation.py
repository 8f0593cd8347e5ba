"""The localhost-only DDS settings are really in force, not just exported.

Fast DDS ignores a profile it cannot parse, and ignores an environment variable name it does not
know, without failing; so this checks the sockets a participant actually opens.
"""

import os
import subprocess
import sys
import time
from pathlib import Path

import pytest

PARTICIPANT = (
    "import rclpy, time\n"
    "rclpy.init()\n"
    "node = rclpy.create_node('isolation_probe')\n"
    "print('up', flush=True)\n"
    "time.sleep(30)\n"
)


def _udp_sockets(pid: int) -> list[tuple[str, int]]:
    """(local address, port) of every UDPv4 socket the process holds."""
    inodes = set()
    for fd in Path(f"/proc/{pid}/fd").iterdir():
        try:
            target = os.readlink(fd)
        except OSError:
            continue
        if target.startswith("socket:["):
            inodes.add(target[8:-1])
    sockets = []
    for line in Path(f"/proc/{pid}/net/udp").read_text().splitlines()[1:]:
        fields = line.split()
        if fields[9] in inodes:
            address_hex, port_hex = fields[1].split(":")
            octets = bytes.fromhex(address_hex)[::-1]
            sockets.append((".".join(str(b) for b in octets), int(port_hex, 16)))
    return sockets


@pytest.mark.timeout(60)
def test_participant_listens_on_loopback_only():
    if not Path("/proc/self/net/udp").exists():
        pytest.skip("needs Linux /proc")
    pytest.importorskip("rclpy")
    proc = subprocess.Popen([sys.executable, "-c", PARTICIPANT], stdout=subprocess.PIPE, text=True)
    try:
        assert proc.stdout.readline().strip() == "up"
        time.sleep(1.0)
        sockets = _udp_sockets(proc.pid)
    finally:
        proc.kill()
        proc.wait()
    domain = int(os.environ["ROS_DOMAIN_ID"])
    # RTPS well-known ports: 7400 + 250 * domain, +10 metatraffic unicast, +11 user unicast
    # (participant 0; later participants add 2 each).
    base = 7400 + 250 * domain
    rtps_unicast = [(a, p) for a, p in sockets if base + 10 <= p < base + 250]
    assert rtps_unicast, f"no RTPS unicast socket for domain {domain}: {sockets}"
    assert all(a == "127.0.0.1" for a, _ in rtps_unicast), (
        f"RTPS receivers not restricted to loopback (profile not applied?): {rtps_unicast}"
    )
