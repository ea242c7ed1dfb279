"""No packet leaves loopback: a node started the way our entry points start it sends nothing on another interface.

The test gives a private network namespace a second interface (one end of a veth pair), listens on it with a raw
packet socket for TCP and UDP, and starts a ROS node twice: once as our code configures it (expect silence) and
once without localhost-only discovery (expect Fast DDS's multicast discovery), which proves the listener would
have seen packets. Needs root, util-linux `unshare` and iproute2; skipped elsewhere. Nothing leaves the namespace:
both ends of the pair live in it.
"""

from __future__ import annotations

import os
import shutil
import subprocess
import sys
import textwrap

import pytest

pytestmark = pytest.mark.skipif(os.geteuid() != 0 or shutil.which("unshare") is None or shutil.which("ip") is None,
                                reason="needs root, unshare and ip to make a private network namespace")

NODE = textwrap.dedent("""
    import os, sys, time
    if sys.argv[1] == "ours":
        from abf_ros.ros.network import configure_network
        configure_network(int(os.environ["ROS_DOMAIN_ID"]))
    else:
        os.environ.pop("ROS_AUTOMATIC_DISCOVERY_RANGE", None)
        os.environ.pop("ROS_LOCALHOST_ONLY", None)
    import rclpy
    from geometry_msgs.msg import PoseStamped
    rclpy.init()
    node = rclpy.create_node("probe_talker")
    pub = node.create_publisher(PoseStamped, "/abf/pose", 10)
    end = time.monotonic() + 3.0
    while time.monotonic() < end:
        pub.publish(PoseStamped())
        rclpy.spin_once(node, timeout_sec=0.05)
    node.destroy_node()
    rclpy.shutdown()
""")

CAPTURE = textwrap.dedent("""
    import socket, subprocess, sys, time
    s = socket.socket(socket.AF_PACKET, socket.SOCK_RAW, socket.htons(3))
    s.bind(("abfdummy0", 0))
    s.settimeout(0.1)
    talker = subprocess.Popen([sys.executable, "-c", sys.argv[2], sys.argv[1]])
    count = 0
    end = time.monotonic() + 5.0
    while time.monotonic() < end and (talker.poll() is None or time.monotonic() < end - 1.0):
        try:
            frame = s.recv(65535)
        except socket.timeout:
            continue
        ethertype = int.from_bytes(frame[12:14], "big")
        proto = frame[23] if ethertype == 0x0800 else frame[20] if ethertype == 0x86DD else None
        count += proto in (6, 17)  # TCP or UDP: what DDS speaks (the kernel's own ICMPv6 chatter is not ours)
    talker.wait()
    print(count)
""")


def _packets_on_other_interface(mode: str) -> int:
    setup = ("ip link set lo up && ip link add abfdummy0 type veth peer name abfdummy1 && ip link set abfdummy1 up && "
             "ip addr add 169.254.77.1/16 dev abfdummy0 && "
             "ip link set abfdummy0 up multicast on && ip route add 224.0.0.0/4 dev abfdummy0 && exec \"$@\"")
    out = subprocess.run(["unshare", "-n", "sh", "-c", setup, "sh", sys.executable, "-c", CAPTURE, mode, NODE],
                         capture_output=True, text=True, timeout=60)
    if out.returncode != 0 and "Operation not permitted" in out.stderr:
        pytest.skip(f"cannot make a network namespace here: {out.stderr.strip()[:200]}")
    assert out.returncode == 0, out.stderr[-2000:]
    return int(out.stdout.strip().splitlines()[-1])


def test_our_configuration_sends_nothing_off_loopback():
    assert _packets_on_other_interface("ours") == 0


def test_the_listener_does_see_unconfigured_dds_traffic():
    assert _packets_on_other_interface("default") > 0
